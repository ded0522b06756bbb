"""Dynamic scenes: the frame-level 2.5D free-space test and the virtual wall.

**Removal test (thesis §2.1.3, §4.2.1).** GPisMap keeps every training point it has ever
added, so an object lifted out of the scene stays in the map. The thesis adds a frame-level
2.5D map -- the depth image itself -- as a detector of removed points. A mapped point `p`
(world) is seen by the camera of pose `T_world_cam` at camera-frame depth `z = (Rᵀ(p - t))_z`
and pixel `(u, v) = π(K, Rᵀ(p - t))`. If the pixel lies in the image and the camera measured
depth `D` there, the ray of that pixel travelled through free space up to `D`. So `p` has gone
(or was never there) when

    z  <  D_min(u, v) - (margin + relative · D_min + quadratic · D_min²),

where `D_min` is the smallest valid depth in a `(2 window + 1)²` pixel neighbourhood (a point
at a depth edge, projected a fraction of a pixel off, must not be judged by the background
behind the edge; any pixel without a return in the window makes the test abstain). Points
behind the camera, outside the image, occluded (`z ≥ D`), or within the margin of the measured
surface are kept. Removal happens in the same update that integrates the frame
(`gpis_jax.fusion.integrate`), before the frame's own points are added.

*The tolerance* is the sensor's: a point within it of the measured surface cannot be told from
that surface in one frame. For a depth noise `σ(D) = σ₀ + σ₂ D²` (stereo cameras; a
time-of-flight camera's is nearly flat), `sensor_margins` gives `k σ(D)` plus a floor, so the
test removes what lies more than `k` standard deviations in front of the measurement (the
window's minimum of `(2 window + 1)²` noisy depths already sits about 1.5 σ below the surface,
so a static point is removed only if its own error exceeds about `(k + 1.5) σ`). With exact
frames (simulated without noise) only the floor is left, and everything that the frame shows
to be gone by more than the floor goes.

*Rays without a return, over known ground (optional, `ground_z`).* A camera low beside a pile
sees its upper layers against the sky or against ground beyond its range: those rays return
nothing, the test abstains, and what was lifted off the top stays mapped. Where the scene
stands on a known ground plane ``z = ground_z`` (world), a ray without a return crossed free
space at least until it would have met that plane, or until `max_depth`, whichever is nearer:
nothing within range lay on it (a surface there would have returned). So with `ground_z` set,
a pixel without a return counts as having measured ``D = min(s, max_depth)``, with ``s`` the
z-depth at which its ray meets the plane (``max_depth`` for a ray that never does), and the
window's minimum runs over measured and such pixels alike (past the image border it still
abstains). A sensor dropout on a real surface (a grazing face) is then taken for free space:
with a window of one pixel, it takes a 3 x 3 patch of dropouts to do so.

**Virtual wall (Liu et al., RA-L 2021).** Away from its training points a GPIS reverts to its
prior mean, which reads as free space: the occluded space behind an object and the space outside
the camera frustum would look empty. The virtual wall closes the observed free space with
pseudo-surface points on its boundary with unobserved space, in two places:

- *shadow walls*, at occlusion edges: where a valid pixel `p` (depth `z_p`) has a 4-neighbour `q`
  whose depth `z_q > z_p (1 + max_slope / f)` (`p` is the foreground edge; the step of
  `gpis_jax.fusion.frame_normals`, focal length `f` in pixels) and `z_q - z_p > min_gap` (so
  that a floor seen at a grazing angle makes no wall), the ray of `p` between `z_p`
  and `z_q` separates the free space seen along `q` from the shadow behind `p`. `samples` points
  are placed evenly on that segment, `z_p + (z_q - z_p) s / (samples + 1)`, `s = 1..samples`,
  with the normal orthogonal to the ray and pointing towards `q` (into observed free space);
- *frustum walls* (optional), on the image border: the border pixel's ray from `near` to its
  measured depth separates the view from the unobserved space beside it; the normal points into
  the image.

Edge pixels are thinned to those with `(u + v) % stride == 0` (one wall ray per few pixels;
the map keeps one point per leaf voxel anyway) and at most `max_edges` rays are kept, in raster
order (`VirtualWall.overflow` says when some were dropped). Wall points carry a large noise
(`gpis_jax.fusion.FusionConfig.wall_noise`), so the map reads uncertain there, and a
`virtual` flag: a real measurement in the same voxel replaces them, and they are removed like
any other point when a later frame sees through them.

This is our formulation of the wall: the thesis and Liu et al. describe it by its purpose
(pseudo points on the boundary of explored space, so that the GPIS mesh closes around unknown
regions and its "imaginary" segments carry high uncertainty). Its effect on the classic field:
without walls the shadow behind a box reads the prior (distance `bias`, i.e. free); with them
the zero level set runs along the wall, the shadow reads near-surface, and the wall's posterior
variance is several times a real surface's (`tests/gpis_jax/test_dynamic.py`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_count, check_nonnegative
from gpis_jax._camera import (
    backproject,
    check_depth,
    check_intrinsics,
    check_pose,
    pixel_rays,
    project,
    rotate_to_world,
    to_camera,
    to_world,
)

__all__ = [
    "VirtualWall",
    "free_space_test",
    "ground_fill",
    "min_depth_window",
    "sensor_margins",
    "virtual_wall",
]

# 4-neighbours (dv, du): right, left, down, up.
_NEIGHBOURS = ((0, 1), (0, -1), (1, 0), (-1, 0))


def min_depth_window(
    depth: Float[Array, "H W"],
    valid: Bool[Array, "H W"],
    window: int,
    fill: Float[Array, "H W"] | None = None,
) -> Float[Array, "H W"]:
    """The smallest depth over each `(2 window + 1)²` neighbourhood; 0 if any pixel there (or
    past the image border) has no return, so that the free-space test abstains. With `fill`
    (positive, or 0 to abstain), a pixel without a return counts as having measured `fill`
    (the module docstring's rays over known ground)."""
    d = jnp.where(valid, depth, 0 if fill is None else fill)
    if window == 0:
        return d
    d = jnp.pad(d, window, constant_values=0)
    size = 2 * window + 1
    # A min over the window in which any 0 wins: the min of the depths, forced to 0 by a max
    # over the invalid indicator.
    dmin = lax.reduce_window(
        jnp.where(d > 0, d, jnp.inf), jnp.inf, lax.min, (size, size), (1, 1), "VALID"
    )
    any_invalid = lax.reduce_window(
        (d <= 0).astype(depth.dtype), jnp.zeros((), depth.dtype), lax.max, (size, size), (1, 1),
        "VALID",
    )
    return jnp.where(any_invalid > 0, 0, dmin)


def free_space_test(
    points: Float[ArrayLike, "N 3"],
    valid: Bool[ArrayLike, " N"],
    depth: Float[ArrayLike, "H W"],
    K: Float[ArrayLike, "3 3"],
    T_world_cam: Float[ArrayLike, "4 4"],
    *,
    margin: ArrayLike = 0.01,
    relative: ArrayLike = 0.01,
    window: int = 1,
    min_depth: ArrayLike = 0.0,
    max_depth: ArrayLike = jnp.inf,
    ground_z: ArrayLike | None = None,
    quadratic: ArrayLike = 0.0,
) -> Bool[Array, " N"]:
    """Which mapped points the depth image shows to lie in free space (module docstring).

    **Arguments:**

    - `points`: `float[N, 3]` world points; `valid`: `bool[N]`, the slots in use.
    - `depth`: `float[H, W]` z-depth image (0 / NaN / inf or outside `(min_depth, max_depth)`:
        no return, the test abstains there).
    - `K`: `float[3, 3]` intrinsics; `T_world_cam`: `float[4, 4]` camera-to-world pose.
    - `margin` (metres), `relative` (fraction of the measured depth `D`) and `quadratic`
        (per metre, times `D²`): how far in front of the measured surface a point must lie to
        be removed (`sensor_margins` derives them from a depth-noise model).
    - `window`: static pixel radius of the neighbourhood whose smallest depth is compared.
    - `ground_z`: height of a known ground plane (world z, metres): pixels without a return
        then count as free up to it or to `max_depth` (module docstring). None: they abstain.

    **Returns:** `bool[N]`, True for valid points to remove.
    """
    points = jnp.asarray(points)
    dtype = points.dtype
    depth = check_depth(depth, dtype)
    K = check_intrinsics(K, dtype)
    T = check_pose(T_world_cam, dtype)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if jnp.shape(valid) != points.shape[:1]:
        raise ValueError(f"valid must have shape {points.shape[:1]}, got {jnp.shape(valid)}")
    window = check_count(window, "free_space_test: window", 0)
    # a negative tolerance removes points that lie behind the measured surface: real ones
    margin = check_nonnegative(margin, "free_space_test: margin")
    relative = check_nonnegative(relative, "free_space_test: relative")
    quadratic = check_nonnegative(quadratic, "free_space_test: quadratic")
    return _free_test(points, jnp.asarray(valid, bool), depth, K, T, margin, relative, window,
                      min_depth, max_depth, ground_z, quadratic)


@eqx.filter_jit
def _free_test(points, valid, depth, K, T, margin, relative, window, min_depth, max_depth,
               ground_z, quadratic):
    _, ok = backproject(depth, K, min_depth=min_depth, max_depth=max_depth)
    dtype = points.dtype
    margin, relative = jnp.asarray(margin, dtype), jnp.asarray(relative, dtype)
    if ground_z is not None:
        ground_z, max_depth = jnp.asarray(ground_z, dtype), jnp.asarray(max_depth, dtype)
    return _free(points, valid, depth, ok, K, T, margin, relative, window, ground_z, max_depth,
                 jnp.asarray(quadratic, dtype))


def sensor_margins(
    sigma_0: float, sigma_z2: float, *, sigmas: float = 2.0, floor: float = 0.002
) -> dict:
    """The removal test's tolerance for a depth sensor of noise `σ(D) = σ₀ + σ₂ D²` (metres;
    `scenes.DepthNoise`'s `sigma_0`, `sigma_z2`): `floor + sigmas · σ(D)` (module docstring).

    **Returns:** the keywords `margin`, `relative` and `quadratic` of `free_space_test` and of
    `gpis_jax.FusionConfig`, e.g. `FusionConfig(**sensor_margins(0.001, 0.01))` for the D435
    model (1.7 cm at 0.8 m, 8.4 cm at 2 m), `sensor_margins(0, 0)` for exact frames (the 2 mm
    floor).
    """
    if not all(math.isfinite(v) and v >= 0 for v in (sigma_0, sigma_z2, sigmas, floor)):
        raise ValueError(
            f"sensor_margins needs finite non-negative values, got sigma_0={sigma_0}, "
            f"sigma_z2={sigma_z2}, sigmas={sigmas}, floor={floor}"
        )
    return dict(margin=floor + sigmas * sigma_0, relative=0.0, quadratic=sigmas * sigma_z2)


def ground_fill(
    K: Float[Array, "3 3"],
    T: Float[Array, "4 4"],
    shape: tuple[int, int],
    ground_z: Float[Array, ""],
    max_depth: Float[Array, ""],
) -> Float[Array, "H W"]:
    """Per pixel, the z-depth ``min(s, max_depth)`` up to which a ray without a return crossed
    free space over the ground plane ``z = ground_z`` (module docstring); 0 (abstain) for a
    camera at or below the plane, or where `max_depth` is not finite and the ray never meets
    the plane."""
    rays = rotate_to_world(T, pixel_rays(K, shape))  # unit camera z: s is the z-depth
    down = rays[..., 2]
    height = T[2, 3] - ground_z
    meets = down < 0
    s = height / jnp.where(meets, -down, 1.0)
    fill = jnp.where(meets, jnp.minimum(s, max_depth), max_depth)
    return jnp.where((height > 0) & jnp.isfinite(fill), fill, 0.0)


def _free(points, valid, depth, depth_ok, K, T, margin, relative, window, ground_z=None,
          max_depth=None, quadratic=0.0):
    h, w = depth.shape
    fill = None if ground_z is None else ground_fill(K, T, depth.shape, ground_z, max_depth)
    dmin = min_depth_window(depth, depth_ok, window, fill)
    p_cam = to_camera(T, points)
    uv, front = project(K, p_cam, min_z=jnp.asarray(1e-6, points.dtype))
    pix = jnp.round(uv)
    inside = front & (pix[:, 0] >= 0) & (pix[:, 0] <= w - 1) & (pix[:, 1] >= 0)
    inside = inside & (pix[:, 1] <= h - 1)
    u = jnp.clip(pix[:, 0], 0, w - 1).astype(jnp.int32)
    v = jnp.clip(pix[:, 1], 0, h - 1).astype(jnp.int32)
    d = dmin[v, u]
    tol = (jnp.asarray(margin, points.dtype) + jnp.asarray(relative, points.dtype) * d
           + jnp.asarray(quadratic, points.dtype) * d * d)
    return valid & inside & (d > 0) & (p_cam[:, 2] < d - tol)


class VirtualWall(eqx.Module):
    """Pseudo-surface points on the boundary of a frame's observed free space (world frame).

    **Fields:** `points` `float[E·S, 3]`, `normals` `float[E·S, 3]` (unit, pointing into the
    observed free space), `valid` `bool[E·S]`, `count` `int32[]` (wall rays found, before the
    `max_edges` cap), `overflow` `bool[]` (`count > max_edges`). `E = max_edges`,
    `S = samples`.
    """

    points: Float[Array, "P 3"]
    normals: Float[Array, "P 3"]
    valid: Bool[Array, " P"]
    count: Int[Array, ""]
    overflow: Bool[Array, ""]


def _edge_candidates(depth, ok, jump, min_gap, stride, frustum):
    # `jump` is the relative step `max_slope / f`.
    """Per pixel and neighbour direction: is it a wall ray, and the far depth of its segment."""
    h, w = depth.shape
    v, u = jnp.mgrid[0:h, 0:w]
    thin = ((u + v) % stride) == 0
    z = jnp.where(ok, depth, 0)
    flags, far = [], []
    for dv, du in _NEIGHBOURS:
        zq = jnp.pad(z, 1)[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        okq = jnp.pad(ok, 1)[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        flags.append(ok & okq & thin & (zq > (1 + jump) * z) & (zq - z > min_gap))
        far.append(zq)
    if frustum:
        border = ((u == w - 1, u == 0, v == h - 1, v == 0))
        # On the border the neighbour is off the image: its "far" depth is the near plane and
        # the segment runs from near to the pixel's own depth (see `virtual_wall`).
        flags = [f | (ok & thin & b) for f, b in zip(flags, border, strict=True)]
        far = [jnp.where(b, -1, fq) for fq, b in zip(far, border, strict=True)]
    return jnp.stack(flags, -1), jnp.stack(far, -1)


def virtual_wall(
    depth: Float[ArrayLike, "H W"],
    K: Float[ArrayLike, "3 3"],
    T_world_cam: Float[ArrayLike, "4 4"],
    *,
    max_slope: ArrayLike = 8.0,
    min_gap: ArrayLike = 0.05,
    min_depth: ArrayLike = 0.0,
    max_depth: ArrayLike = jnp.inf,
    near: ArrayLike = 0.1,
    stride: int = 4,
    max_edges: int = 4096,
    samples: int = 8,
    frustum: bool = False,
    dtype=None,
) -> VirtualWall:
    """Virtual-wall points of one depth frame (module docstring).

    **Arguments:**

    - `depth`, `K`, `T_world_cam`: the frame, as `free_space_test`.
    - `max_slope`: the depth step `z_q - z_p > max_slope z_p / f` that makes an occlusion
        edge; `min_gap`: the smallest such step in metres.
    - `near`: where frustum walls start (metres along z).
    - `stride`, `max_edges`, `samples`: static sizes (module docstring).
    - `frustum`: static, whether to add frustum walls on the image border.

    **Returns:** a `VirtualWall` of fixed size `max_edges · samples`.
    """
    dtype = dtype or jnp.result_type(float)
    depth = check_depth(depth, dtype)
    K = check_intrinsics(K, dtype)
    T = check_pose(T_world_cam, dtype)
    stride = check_count(stride, "virtual_wall: stride")
    max_edges = check_count(max_edges, "virtual_wall: max_edges")
    samples = check_count(samples, "virtual_wall: samples")
    return _virtual_wall_jit(
        depth, K, T, jnp.asarray(max_slope, dtype), jnp.asarray(min_gap, dtype),
        jnp.asarray(min_depth, dtype),
        jnp.asarray(max_depth, dtype), jnp.asarray(near, dtype),
        stride=stride, max_edges=max_edges, samples=samples, frustum=frustum,
    )


def _virtual_wall(depth, K, T, max_slope, min_gap, min_depth, max_depth, near, *, stride,
                  max_edges, samples, frustum):
    dtype = depth.dtype
    _, ok = backproject(depth, K, min_depth=min_depth, max_depth=max_depth)
    jump = max_slope * 2 / (K[0, 0] + K[1, 1])
    flags, far = _edge_candidates(depth, ok, jump, min_gap, stride, frustum)
    flat = flags.reshape(-1)
    count = jnp.sum(flat, dtype=jnp.int32)
    (index,) = jnp.nonzero(flat, size=max_edges, fill_value=0)
    used = jnp.arange(max_edges) < count
    pixel, direction = index // 4, index % 4
    h, w = depth.shape
    v, u = pixel // w, pixel % w
    z_p = jnp.where(ok, depth, 0)[v, u]
    z_q = far.reshape(-1, 4)[pixel, direction]
    border = z_q < 0
    z0 = jnp.where(border, near, z_p)
    z1 = jnp.where(border, z_p, z_q)
    ray = pixel_rays(K, depth.shape)[v, u]  # (E, 3), unit z
    offsets = jnp.asarray(_NEIGHBOURS, dtype)  # (4, 2): (dv, du)
    dv, du = offsets[direction, 0], offsets[direction, 1]
    # Towards the neighbour in the image plane; on the border (neighbour off-image) inwards.
    sign = jnp.where(border, -1, 1).astype(dtype)
    e = jnp.stack([sign * du / K[0, 0], sign * dv / K[1, 1], jnp.zeros_like(du)], -1)
    r_hat = ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)
    n = e - jnp.sum(e * r_hat, -1, keepdims=True) * r_hat
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    frac = jnp.arange(1, samples + 1, dtype=dtype) / (samples + 1)
    zs = z0[:, None] + (z1 - z0)[:, None] * frac[None, :]  # (E, S)
    points = ray[:, None, :] * zs[..., None]
    normals = jnp.broadcast_to(n[:, None, :], points.shape)
    valid = jnp.broadcast_to((used & (z1 > z0))[:, None], zs.shape)
    return VirtualWall(
        points=to_world(T, points.reshape(-1, 3)),
        normals=rotate_to_world(T, normals.reshape(-1, 3)),
        valid=valid.reshape(-1),
        count=count,
        overflow=count > max_edges,
    )


_virtual_wall_jit = eqx.filter_jit(_virtual_wall)
