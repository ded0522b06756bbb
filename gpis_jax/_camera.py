"""Pinhole camera geometry shared by fusion and the dynamic-scene tests (private numerics).

Conventions (the project's): OpenCV camera frame (x right, y down, z forward); `K` is the 3x3
intrinsic matrix; pixel `(u, v) = (column, row)` with centres at integer coordinates; depth
images hold z-depth in metres, 0 / NaN / inf = no return; `T_world_cam` is the 4x4
camera-to-world transform.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_intrinsics(K: ArrayLike, dtype) -> Float[Array, "3 3"]:
    """`K` as a `(3, 3)` array of `dtype`; a clear error for a wrong shape or bad focal lengths
    (eagerly for a concrete `K`; at run time through `equinox.error_if` for a traced one, so
    that `fx <= 0` does not mirror or empty a frame under `jit`)."""
    if np.shape(K) != (3, 3):
        raise ValueError(f"intrinsics K must have shape (3, 3), got {np.shape(K)}")
    if _is_concrete(K):
        k = np.asarray(K, np.float64)
        if not (np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0):
            raise ValueError(f"intrinsics K must be finite with fx, fy > 0, got\n{k}")
        return jnp.asarray(K, dtype)
    K = jnp.asarray(K, dtype)
    bad = ~jnp.all(jnp.isfinite(K)) | (K[0, 0] <= 0) | (K[1, 1] <= 0)
    return eqx.error_if(K, bad, "intrinsics K must be finite with fx, fy > 0")


def _rigid_error(T):
    """How far `T` is from a rigid transform: the largest entry of ``|RᵀR - I|`` and of the
    bottom row's distance from ``(0, 0, 0, 1)``, and ``det R``."""
    xp = np if isinstance(T, np.ndarray) else jnp
    R = T[:3, :3]
    ortho = xp.max(xp.abs(R.T @ R - xp.eye(3, dtype=R.dtype)))
    row = xp.max(xp.abs(T[3] - xp.asarray([0, 0, 0, 1], dtype=T.dtype)))
    return xp.maximum(ortho, row), xp.linalg.det(R)


def _rigid_tolerance(dtype) -> float:
    # a float32 pose composed of a few products is rigid to ~1e-6; 1e-3 allows rounding and
    # refuses a scaled or sheared matrix
    return 1e-3 if np.dtype(dtype) == np.float32 else 1e-6


def check_pose(T_world_cam: ArrayLike, dtype, *, what: str = "T_world_cam") -> Float[Array, "4 4"]:
    """The pose as a `(4, 4)` array; a clear error when it is not finite or not rigid (a
    rotation, ``RᵀR = I`` and ``det R > 0`` within a tolerance of the dtype, over a bottom
    row ``(0, 0, 0, 1)``).

    Concrete poses are checked eagerly (ValueError); traced ones raise at run time through
    `equinox.error_if`, also under `jit`.
    """
    if np.shape(T_world_cam) != (4, 4):
        shape = np.shape(T_world_cam)
        raise ValueError(f"{what} must be a 4x4 camera-to-world matrix, got shape {shape}")
    given = getattr(T_world_cam, "dtype", np.float64)
    tol = max(_rigid_tolerance(dtype), _rigid_tolerance(given))
    if _is_concrete(T_world_cam):
        t = np.asarray(T_world_cam, np.float64)
        if not np.all(np.isfinite(t)):
            raise ValueError(f"{what} is not finite:\n{t}")
        err, det = _rigid_error(t)
        if err > tol or det <= 0:
            raise ValueError(
                f"{what} is not a rigid transform (max |R^T R - I| or bottom-row error "
                f"{err:.2e} > {tol:g}, or det R = {det:.3f} <= 0):\n{t}"
            )
    T = jnp.asarray(T_world_cam, dtype)
    T = eqx.error_if(T, ~jnp.all(jnp.isfinite(T)), f"{what} is not finite")
    err, det = _rigid_error(T)
    return eqx.error_if(T, (err > tol) | (det <= 0), f"{what} is not a rigid transform")


def check_depth(depth: ArrayLike, dtype) -> Float[Array, "H W"]:
    if np.ndim(depth) != 2 or 0 in np.shape(depth):
        raise ValueError(f"depth must be a non-empty (H, W) image, got shape {np.shape(depth)}")
    return jnp.asarray(depth, dtype)


def pixel_rays(K: Float[Array, "3 3"], shape: tuple[int, int]) -> Float[Array, "H W 3"]:
    """Camera-frame ray directions with unit z, `((u - cx)/fx, (v - cy)/fy, 1)`, per pixel."""
    h, w = shape
    u = jnp.arange(w, dtype=K.dtype)
    v = jnp.arange(h, dtype=K.dtype)
    x = jnp.broadcast_to(((u - K[0, 2]) / K[0, 0])[None, :], (h, w))
    y = jnp.broadcast_to(((v - K[1, 2]) / K[1, 1])[:, None], (h, w))
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


def valid_depth(depth: Float[Array, "H W"], min_depth, max_depth) -> Bool[Array, "H W"]:
    """Pixels with a return: finite and strictly inside `(min_depth, max_depth)`."""
    return jnp.isfinite(depth) & (depth > min_depth) & (depth < max_depth)


def backproject(
    depth: Float[Array, "H W"], K: Float[Array, "3 3"], *, min_depth=0.0, max_depth=jnp.inf
) -> tuple[Float[Array, "H W 3"], Bool[Array, "H W"]]:
    """Camera-frame points `z (x̃, ỹ, 1)` of every pixel and the mask of valid returns.

    Invalid pixels (0, NaN, inf or out of range) get the point 0 and `valid = False`.
    """
    valid = valid_depth(depth, min_depth, max_depth)
    z = jnp.where(valid, depth, 0)
    return pixel_rays(K, depth.shape) * z[..., None], valid


def lift(v: Array, like: Array) -> Array:
    """`v` (shape `(k,)`) with leading unit axes to broadcast against `like` (`(..., k)`)."""
    return v.reshape((1,) * (like.ndim - 1) + v.shape)


def to_world(T: Float[Array, "4 4"], p: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    return p @ T[:3, :3].T + lift(T[:3, 3], p)


def rotate_to_world(T: Float[Array, "4 4"], n: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    return n @ T[:3, :3].T


def to_camera(T: Float[Array, "4 4"], p: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """World points in the camera frame of the camera-to-world pose `T` (`Rᵀ (p - t)`)."""
    return (p - lift(T[:3, 3], p)) @ T[:3, :3]


def project(
    K: Float[Array, "3 3"], p_cam: Float[Array, "... 3"], *, min_z
) -> tuple[Float[Array, "... 2"], Bool[Array, "..."]]:
    """Pixel coordinates `(u, v)` of camera-frame points, and whether they lie in front
    (`z > min_z`).

    Points behind get finite dummy coordinates (the double `where` keeps gradients finite).
    """
    z = p_cam[..., 2]
    front = z > min_z
    zs = jnp.where(front, z, 1)
    u = K[0, 0] * p_cam[..., 0] / zs + K[0, 2]
    v = K[1, 1] * p_cam[..., 1] / zs + K[1, 2]
    return jnp.stack([u, v], axis=-1), front


def shift(a: Array, dv: int, du: int, fill) -> Array:
    """`out[v, u] = a[v + dv, u + du]` over the first two axes, `fill` outside the image."""
    h, w = a.shape[:2]
    pad = [(1, 1), (1, 1)] + [(0, 0)] * (a.ndim - 2)
    padded = jnp.pad(a, pad, constant_values=fill)
    return padded[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
