"""Pinhole camera geometry shared by fusion and the dynamic-scene tests (private numerics).

Conventions (the project's): OpenCV camera frame (x right, y down, z forward); `K` is the 3x3
intrinsic matrix; pixel `(u, v) = (column, row)` with centres at integer coordinates; depth
images hold z-depth in metres, 0 / NaN / inf = no return; `T_world_cam` is the 4x4
camera-to-world transform.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from checks import check_intrinsics as check_intrinsics  # re-exported for fusion, dynamic
from checks import check_pose as check_pose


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
