"""Point clouds from decoded RGB-D frames: the pinhole model and colour registration.

All functions are pure and jit-compiled; a batch of frames of one shape is `jax.vmap`-ed.

**Depth to points** (thesis eq. 6.1, in this project's convention: pixel ``(u, v)`` = (column,
row), OpenCV camera frame): a pixel with depth ``z`` becomes

    X = (u - c_x^d) / f_x^d * z,   Y = (v - c_y^d) / f_y^d * z,   Z = z.

Depth 0, negative or NaN is no return: the point is masked out (`valid` false) and set to 0.

**Colour registration** (eq. 6.2): a point is moved into the colour camera's frame,
``p_c = T_colour_depth p``, projected with the colour intrinsics,

    u_c = f_x^c X_c / Z_c + c_x^c,   v_c = f_y^c Y_c / Z_c + c_y^c,

and takes the colour of the nearest pixel ``(round(u_c), round(v_c))``. Points that fall outside
the colour image (the colour camera's field of view is smaller than the depth camera's: 69 x 42
against 85 x 58 degrees on the thesis' D435) or behind it have no colour (`has_colour` false).

**Subsampling** to a share of the points (Table 6.2's 100 %, 50 %, 33 %): every ``k``-th pixel
of the lattice ``(row + col) mod k == 0``, ``k = round(1 / share)``, so the kept points spread
evenly over the image (a checkerboard for 50 %), not in stripes.

**Fusion** of calibrated cameras: each cloud is moved to the world frame by its camera's pose
``T_world_depth`` and the clouds are concatenated, masks kept.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt8

from checks import (
    check_count,
    check_intrinsics,
    check_pose,
    check_positive,
    clear_errors,
    is_concrete,
    known_valid,
    remember_valid,
)
from stream.camera import RGBDCamera

__all__ = [
    "ColouredCloud",
    "depth_from_units",
    "depth_to_points",
    "every_for_share",
    "fuse_clouds",
    "lattice_indices",
    "project_points",
    "reconstruct",
    "reconstruct_world",
    "register_colour",
    "subsample",
    "to_world",
    "transform_points",
]


class ColouredCloud(eqx.Module):
    """A point cloud with validity and colour masks, organised `(H, W)` or flat `(N,)`.

    **Fields:**

    - `points`: `float[*shape, 3]`, metres (0 where not valid).
    - `valid`: `bool[*shape]`, the pixel had a depth return.
    - `colours`: `uint8[*shape, 3]`, RGB from the colour image (0 where `has_colour` is false).
    - `has_colour`: `bool[*shape]`, valid and seen by the colour camera.
    """

    points: Float[Array, "*shape 3"]
    valid: Bool[Array, "*shape"]
    colours: UInt8[Array, "*shape 3"]
    has_colour: Bool[Array, "*shape"]

    def flatten(self) -> ColouredCloud:
        """The same cloud as `(N,)` arrays, raster order."""
        n = self.valid.size
        return ColouredCloud(
            self.points.reshape(n, 3),
            self.valid.reshape(n),
            self.colours.reshape(n, 3),
            self.has_colour.reshape(n),
        )

    @property
    def count(self) -> Array:
        """The number of valid points."""
        return jnp.sum(self.valid)


def _check_image(array, ndim: int, what: str) -> None:
    shape = jnp.shape(array)
    if len(shape) != ndim:
        raise ValueError(f"{what} must have {ndim} dimensions, got shape {shape}")


def _traced(*values) -> bool:
    """Whether a check must go inside the compiled program (some value is a tracer of the
    caller's `jit`); concrete values are checked eagerly, before it runs, at no cost to it."""
    return not all(is_concrete(v) for v in jax.tree.leaves(values))


@functools.partial(jax.jit, static_argnames="traced_checks")
def _depth_from_units(depth_units, depth_scale, traced_checks):
    scale = jnp.asarray(depth_scale, jnp.float32)
    if traced_checks:
        scale = check_positive(scale, "depth_scale")
    return depth_units.astype(jnp.float32) / scale


@clear_errors
def depth_from_units(depth_units: Array, depth_scale: Float[Array, ""]) -> Float[Array, "H W"]:
    """Metres from 16-bit depth units: ``d / depth_scale``, float32 (0 stays 0: no return).
    **Raises:** `ValueError` unless `depth_scale` is finite and > 0 (eagerly, or when the
    compiled program runs for a traced scale)."""
    traced = _traced(depth_scale)
    if not traced:
        check_positive(depth_scale, "depth_scale")
    return _depth_from_units(depth_units, depth_scale, traced)


@clear_errors
def depth_to_points(
    depth: Float[Array, "H W"], K: Float[Array, "3 3"]
) -> tuple[Float[Array, "H W 3"], Bool[Array, "H W"]]:
    """Eq. 6.1: the organised cloud of a z-depth image (metres) with intrinsics `K`.

    **Returns:** `points` `(H, W, 3)` in the depth camera's frame, 0 where invalid, and
    `valid` `(H, W)`: the depth is finite and positive. Differentiable in `depth` and `K`.

    **Raises:** `ValueError` for a depth that is not 2-D, or a `K` that is not a finite
    ``3 x 3`` with ``fx, fy > 0`` (eagerly; inside a caller's `jit`, when it runs).
    """
    _check_image(depth, 2, "depth")
    traced = _traced(K)
    if not traced:
        check_intrinsics(K, np.float64, convert=False)
    return _depth_to_points_jit(depth, K, traced)


def _depth_to_points(depth, K, traced_checks):
    _check_image(depth, 2, "depth")
    dtype = jnp.result_type(depth, K, jnp.float32)
    K = check_intrinsics(K, dtype) if traced_checks else jnp.asarray(K, dtype)
    height, width = depth.shape
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype),
                        indexing="ij")
    valid = jnp.isfinite(depth) & (depth > 0)
    z = jnp.where(valid, depth, 0).astype(dtype)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return jnp.stack([x, y, z], axis=-1), valid


_depth_to_points_jit = jax.jit(_depth_to_points, static_argnames="traced_checks")


def transform_points(T: Float[Array, "4 4"], points: Float[Array, "*shape 3"]) -> Array:
    """``R p + t`` for every point of `points` (any leading shape)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    # Three fused multiply-adds per coordinate: XLA runs this faster than a (N, 3) x (3, 3) dot.
    return jnp.stack([T[i, 0] * x + T[i, 1] * y + T[i, 2] * z + T[i, 3] for i in range(3)],
                     axis=-1)


def project_points(
    points: Float[Array, "*shape 3"], K: Float[Array, "3 3"]
) -> tuple[Float[Array, "*shape 2"], Bool[Array, "*shape"]]:
    """Pixel coordinates ``(u, v)`` of camera-frame points and whether each is in front
    (``Z > 0``). Behind-camera points get ``(u, v) = (c_x, c_y)`` and finite gradients (the
    double-`where`). `K` is checked as in `depth_to_points`."""
    if jnp.shape(points)[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {jnp.shape(points)}")
    return _project(points, check_intrinsics(K, jnp.result_type(points, K, jnp.float32)))


def _project(points, K):
    z = points[..., 2]
    in_front = z > 0
    z_safe = jnp.where(in_front, z, 1)
    u = jnp.where(in_front, K[0, 0] * points[..., 0] / z_safe + K[0, 2], K[0, 2])
    v = jnp.where(in_front, K[1, 1] * points[..., 1] / z_safe + K[1, 2], K[1, 2])
    return jnp.stack([u, v], axis=-1), in_front


@clear_errors
def register_colour(
    points: Float[Array, "*shape 3"],
    valid: Bool[Array, "*shape"],
    colour: UInt8[Array, "Hc Wc 3"],
    K_colour: Float[Array, "3 3"],
    T_colour_depth: Float[Array, "4 4"],
) -> tuple[UInt8[Array, "*shape 3"], Bool[Array, "*shape"]]:
    """Eq. 6.2: the colour of each depth-frame point, from the nearest colour pixel.

    **Returns:** `colours` (same dtype as `colour`, 0 where uncoloured) and `has_colour`: the
    point is valid, in front of the colour camera and projects inside the colour image.

    **Raises:** `ValueError` for a colour image that is not `(H, W, 3)` uint8, `K_colour` as
    `depth_to_points`' `K`, a `T_colour_depth` that is not finite and rigid.
    """
    if jnp.shape(valid) != jnp.shape(points)[:-1]:
        raise ValueError(f"valid must have the points' shape {jnp.shape(points)[:-1]}, got "
                         f"{jnp.shape(valid)}")
    traced = _traced(K_colour, T_colour_depth)
    if not traced:
        check_intrinsics(K_colour, np.float64, what="K_colour", convert=False)
        check_pose(T_colour_depth, np.float64, what="T_colour_depth", convert=False)
    return _register_colour_jit(points, valid, colour, K_colour, T_colour_depth, traced)


def _register_colour(points, valid, colour, K_colour, T_colour_depth, traced_checks):
    _check_image(colour, 3, "colour")
    if colour.shape[-1] != 3 or colour.dtype != jnp.uint8:
        raise ValueError(f"colour must be an (H, W, 3) uint8 image, got {colour.dtype} "
                         f"{colour.shape}")
    height, width = colour.shape[:2]
    dtype = jnp.result_type(points, K_colour, jnp.float32)
    if traced_checks:
        K_colour = check_intrinsics(K_colour, dtype, what="K_colour")
        T_colour_depth = check_pose(T_colour_depth, dtype, what="T_colour_depth")
    uv, in_front = _project(transform_points(T_colour_depth, points), K_colour)
    col = jnp.floor(uv[..., 0] + 0.5)
    row = jnp.floor(uv[..., 1] + 0.5)
    inside = (col >= 0) & (col <= width - 1) & (row >= 0) & (row <= height - 1)
    has_colour = valid & in_front & inside
    col = jnp.clip(col, 0, width - 1).astype(jnp.int32)
    row = jnp.clip(row, 0, height - 1).astype(jnp.int32)
    colours = colour[row, col]
    return jnp.where(has_colour[..., None], colours, jnp.zeros_like(colours)), has_colour


_register_colour_jit = jax.jit(_register_colour, static_argnames="traced_checks")


def _check_camera(camera: RGBDCamera, pose: bool) -> bool:
    """Eager checks of a concrete camera's calibration; whether they must be traced instead."""
    rule = "camera with pose" if pose else "camera"
    if known_valid(rule, camera):  # the same camera as a frame before
        return False
    arrays = (camera.K_depth, camera.K_colour, camera.T_colour_depth, camera.depth_scale,
              *((camera.T_world_depth,) if pose else ()))
    if _traced(*arrays):
        return True
    check_intrinsics(camera.K_depth, np.float64, what="K_depth", convert=False)
    check_intrinsics(camera.K_colour, np.float64, what="K_colour", convert=False)
    check_pose(camera.T_colour_depth, np.float64, what="T_colour_depth", convert=False)
    check_positive(camera.depth_scale, "depth_scale")
    if pose:
        check_pose(camera.T_world_depth, np.float64, what="T_world_depth", convert=False)
    remember_valid(rule, camera)
    return False


@clear_errors
def reconstruct(
    camera: RGBDCamera, depth_units: Array, colour: UInt8[Array, "Hc Wc 3"] | None = None
) -> ColouredCloud:
    """The organised coloured cloud of one decoded frame, in the depth camera's frame.

    **Arguments:** `camera`; `depth_units` `(H, W)` depth in `camera.depth_scale` units per
    metre (uint16 as decoded, or float; 0 or NaN is no return); `colour`
    `(Hc, Wc, 3)` uint8 RGB, or None for a mono-coloured cloud (MC-PC: `has_colour` all false).

    **Returns:** a `ColouredCloud` of shape `camera.depth_shape`.

    **Raises:** `ValueError` for images of other shapes than the camera's, and a calibration
    that is not one (the rules of `depth_to_points`, `register_colour`, a positive depth
    scale), eagerly, or inside a caller's `jit` when it runs.
    """
    return _reconstruct_jit(camera, depth_units, colour, _check_camera(camera, False))


def _reconstruct(camera, depth_units, colour, traced_checks):
    if tuple(jnp.shape(depth_units)) != tuple(camera.depth_shape):
        raise ValueError(f"depth shape {jnp.shape(depth_units)} is not the camera's "
                         f"{camera.depth_shape}")
    depth = depth_units.astype(jnp.result_type(camera.K_depth, jnp.float32))
    scale = camera.depth_scale.astype(depth.dtype)
    if traced_checks:
        scale = check_positive(scale, "depth_scale")
    depth = depth / scale
    points, valid = _depth_to_points(depth, camera.K_depth, traced_checks)
    if colour is None:
        colours = jnp.zeros((*valid.shape, 3), jnp.uint8)
        has_colour = jnp.zeros_like(valid)
    else:
        if tuple(jnp.shape(colour))[:2] != tuple(camera.colour_shape):
            raise ValueError(f"colour shape {jnp.shape(colour)} is not the camera's "
                             f"{camera.colour_shape}")
        colours, has_colour = _register_colour(
            points, valid, colour, camera.K_colour, camera.T_colour_depth, traced_checks
        )
    return ColouredCloud(points, valid, colours, has_colour)


_reconstruct_jit = jax.jit(_reconstruct, static_argnames="traced_checks")


@clear_errors
def to_world(cloud: ColouredCloud, T_world_cam: Float[Array, "4 4"]) -> ColouredCloud:
    """`cloud` moved from its camera frame to the world frame by the pose `T_world_cam`;
    invalid points stay 0. **Raises:** `ValueError` unless `T_world_cam` is a finite rigid
    transform (eagerly, or inside a caller's `jit` when it runs)."""
    traced = _traced(T_world_cam)
    if not traced:
        check_pose(T_world_cam, np.float64, convert=False)
    return _to_world_jit(cloud, T_world_cam, traced)


def _to_world(cloud, T_world_cam, traced_checks):
    if np.shape(T_world_cam) != (4, 4):
        raise ValueError(f"T_world_cam must be a 4x4 rigid transform, got shape "
                         f"{np.shape(T_world_cam)}")
    if traced_checks:
        T_world_cam = check_pose(T_world_cam, cloud.points.dtype)
    points = transform_points(T_world_cam, cloud.points)
    points = jnp.where(cloud.valid[..., None], points, 0)
    return eqx.tree_at(lambda c: c.points, cloud, points)


_to_world_jit = jax.jit(_to_world, static_argnames="traced_checks")


@functools.partial(jax.jit, static_argnames="traced_checks")
def _reconstruct_world(camera, depth_units, colour, traced_checks):
    cloud = _reconstruct(camera, depth_units, colour, traced_checks)
    return _to_world(cloud, camera.T_world_depth, traced_checks)


@clear_errors
def reconstruct_world(
    camera: RGBDCamera, depth_units: Array, colour: UInt8[Array, "Hc Wc 3"] | None = None
) -> ColouredCloud:
    """`reconstruct` then `to_world` with the camera's own pose `camera.T_world_depth` (its
    checks, and the pose's)."""
    return _reconstruct_world(camera, depth_units, colour, _check_camera(camera, True))


def fuse_clouds(*clouds: ColouredCloud) -> ColouredCloud:
    """One flat cloud from clouds already in the world frame (each flattened, concatenated in
    order; a cloud with a leading camera axis from a vmapped `reconstruct_world` counts as one
    per camera)."""
    if not clouds:
        raise ValueError("fuse_clouds needs at least one cloud")
    for i, c in enumerate(clouds):
        if not isinstance(c, ColouredCloud):
            raise ValueError(f"fuse_clouds takes ColouredCloud arguments; argument {i} is a "
                             f"{type(c).__name__}")
    flat = [c.flatten() for c in clouds]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *flat)


def every_for_share(share: float) -> int:
    """The lattice step ``k = round(1 / share)`` for a share of the points in (0, 1]:
    1.0 -> 1, 0.5 -> 2, 0.33 -> 3."""
    if not 0 < share <= 1:
        raise ValueError(f"share must be in (0, 1], got {share}")
    return max(1, round(1 / share))


@functools.lru_cache(maxsize=32)
def lattice_indices(shape: tuple[int, int], every: int) -> np.ndarray:
    """Raster indices of the pixels with ``(row + col) mod every == 0`` (static, numpy)."""
    if every < 1:
        raise ValueError(f"every must be a positive integer, got {every}")
    rows, cols = np.indices(shape)
    index = np.flatnonzero((rows + cols) % every == 0).astype(np.int32)
    index.setflags(write=False)
    return index


@functools.partial(jax.jit, static_argnames="every")
def subsample(cloud: ColouredCloud, *, every: int) -> ColouredCloud:
    """The flat cloud of every `every`-th pixel of the lattice of an organised `cloud`
    (``every=1``: all of it); `every_for_share` turns 50 % into 2."""
    if cloud.valid.ndim != 2:
        raise ValueError(f"subsample needs an organised (H, W) cloud, got {cloud.valid.shape}")
    try:
        every = check_count(every, "every")  # 2.5 would silently be 2
    except ValueError:
        raise ValueError(f"subsample: every must be a positive integer, got {every!r}") from None
    index = jnp.asarray(lattice_indices(tuple(cloud.valid.shape), every))
    return jax.tree.map(lambda x: x[index], cloud.flatten())
