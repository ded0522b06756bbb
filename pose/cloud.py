"""Fixed-capacity point clouds with a validity mask, and the operations every system shares.

A `Cloud` holds `N` slots; `valid[i]` says whether slot `i` holds a point. Invalid slots keep
finite placeholder coordinates (zeros), so nothing downstream ever meets a NaN: a non-finite
input point is masked where the cloud is made. An organised cloud (one point per pixel of a
`H x W` image, in row-major pixel order) keeps `image_shape = (H, W)`; operations that reorder
points drop it. Operations that can run out of room take a static `capacity` and set the
cloud's `overflow` flag when points had to be left out, so the flag travels down a pipeline.

Frames: points are in whatever frame the caller says (camera frame, OpenCV axes, for clouds
made from depth images); `transform` moves them with a 4x4 homogeneous matrix.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_intrinsics, check_pose, check_positive, is_concrete

__all__ = [
    "Cloud",
    "compact",
    "concatenate",
    "count",
    "from_depth",
    "from_organised",
    "make_cloud",
    "select",
    "to_numpy",
    "transform",
]


class Cloud(eqx.Module):
    """A fixed-capacity point cloud.

    **Fields:**

    - `points`: `float[N, 3]`, coordinates (zeros in invalid slots).
    - `valid`: `bool[N]`, which slots hold a point.
    - `colors`: `float[N, 3]`, RGB in `[0, 1]` (zeros where the source had no colour).
    - `overflow`: `bool[]`, true when an operation upstream had to drop points for lack of
        capacity (the cloud is then incomplete, not wrong).
    - `image_shape`: static `(H, W)` for an organised cloud (`N == H * W`, row-major pixels),
        else `None`.
    """

    points: Float[Array, "N 3"]
    valid: Bool[Array, " N"]
    colors: Float[Array, "N 3"]
    overflow: Bool[Array, ""]
    image_shape: tuple[int, int] | None = eqx.field(static=True, default=None)

    @property
    def capacity(self) -> int:
        return int(self.points.shape[-2])

    @property
    def organised(self) -> bool:
        return self.image_shape is not None


def make_cloud(
    points: Float[ArrayLike, "N 3"],
    colors: Float[ArrayLike, "N 3"] | None = None,
    valid: Bool[ArrayLike, " N"] | None = None,
    *,
    image_shape: tuple[int, int] | None = None,
) -> Cloud:
    """A `Cloud` from arrays; non-finite points are masked and zeroed.

    **Arguments:**

    - `points`: `float[N, 3]`.
    - `colors`: optional `float[N, 3]` RGB in `[0, 1]` (or `uint8[N, 3]`, divided by 255).
    - `valid`: optional `bool[N]`; ANDed with the finiteness of each point.
    - `image_shape`: `(H, W)` if the points are an organised image in row-major order.

    **Returns:** a `Cloud` with `overflow = False`.
    """
    points = jnp.asarray(points)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(jnp.result_type(float))
    n = points.shape[0]
    if image_shape is not None and image_shape[0] * image_shape[1] != n:
        raise ValueError(f"image_shape {image_shape} does not hold {n} points")
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    ok = finite if valid is None else finite & jnp.asarray(valid, bool).reshape(n)
    if colors is None:
        colors = jnp.zeros_like(points)
    else:
        colors = jnp.asarray(colors)
        if colors.shape != (n, 3):
            raise ValueError(f"colors must have shape ({n}, 3), got {colors.shape}")
        if jnp.issubdtype(colors.dtype, jnp.integer):
            colors = colors.astype(points.dtype) / 255
        elif is_concrete(colors):  # 0..255 floats would saturate every colour (and hue)
            c = np.asarray(colors)
            if np.any((c < 0) | (c > 1)):
                raise ValueError(f"float colors must lie in [0, 1] (uint8 for 0..255), got "
                                 f"values in [{np.nanmin(c)}, {np.nanmax(c)}]")
        colors = jnp.where(jnp.isfinite(colors), colors, 0).astype(points.dtype)
    return Cloud(
        points=jnp.where(ok[:, None], points, 0),
        valid=ok,
        colors=colors,
        overflow=jnp.asarray(False),
        image_shape=None if image_shape is None else (int(image_shape[0]), int(image_shape[1])),
    )


def from_organised(
    points: Float[ArrayLike, "H W 3"],
    mask: Bool[ArrayLike, "H W"] | None = None,
    colors: Float[ArrayLike, "H W 3"] | None = None,
) -> Cloud:
    """An organised `Cloud` from an `(H, W, 3)` point image and optional `(H, W)` mask."""
    points = jnp.asarray(points)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"organised points must have shape (H, W, 3), got {points.shape}")
    h, w = points.shape[:2]
    if mask is not None and jnp.shape(mask) != (h, w):
        raise ValueError(f"mask must have shape {(h, w)}, got {jnp.shape(mask)}")
    if colors is not None and jnp.shape(colors) != (h, w, 3):
        raise ValueError(f"colors must have shape {(h, w, 3)}, got {jnp.shape(colors)}")
    return make_cloud(
        points.reshape(h * w, 3),
        None if colors is None else jnp.asarray(colors).reshape(h * w, 3),
        None if mask is None else jnp.asarray(mask).reshape(h * w),
        image_shape=(h, w),
    )


def from_depth(
    depth: Float[ArrayLike, "H W"],
    K: Float[ArrayLike, "3 3"],
    colors: Float[ArrayLike, "H W 3"] | None = None,
    *,
    depth_scale: float = 1.0,
    max_depth: float | None = None,
) -> Cloud:
    """Back-project a z-depth image into an organised cloud in the camera (OpenCV) frame.

    `x = (u - cx) z / fx`, `y = (v - cy) z / fy` with `u` the column and `v` the row, pixel
    centres at integer coordinates. Depth `0`, NaN or beyond `max_depth` is no return (masked).

    **Arguments:**

    - `depth`: `float[H, W]` (or integer, divided by `depth_scale`), z-depth.
    - `K`: `float[3, 3]` intrinsics `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    - `colors`: optional `[H, W, 3]` RGB (`uint8` or `[0, 1]` floats).
    - `depth_scale`: raw units per metre (1000 for millimetre PNGs, 5000 for TUM).
    - `max_depth`: optional truncation, metres.

    **Returns:** an organised `Cloud` with `image_shape = (H, W)`.

    **Raises:** `ValueError` (also under `jit`) for `K` not finite with ``fx, fy > 0`` or a
    `depth_scale` not finite and > 0.
    """
    depth = jnp.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    dtype = depth.dtype if jnp.issubdtype(depth.dtype, jnp.floating) else jnp.float32
    z = depth.astype(dtype) / check_positive(jnp.asarray(depth_scale, dtype), "depth_scale")
    K = check_intrinsics(K, dtype)
    h, w = depth.shape
    v, u = jnp.meshgrid(jnp.arange(h, dtype=dtype), jnp.arange(w, dtype=dtype), indexing="ij")
    ok = jnp.isfinite(z) & (z > 0)
    if max_depth is not None:
        ok = ok & (z <= max_depth)
    z = jnp.where(ok, z, 0)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    points = jnp.stack([x, y, z], axis=-1)
    return from_organised(points, ok, colors)


def count(cloud: Cloud) -> Int[Array, ""]:
    """The number of valid points."""
    return jnp.sum(cloud.valid, dtype=jnp.int32)


def select(cloud: Cloud, keep: Bool[ArrayLike, " N"]) -> Cloud:
    """The cloud with only the slots where `keep` holds left valid (layout unchanged)."""
    keep = jnp.asarray(keep, bool)
    if keep.shape != cloud.valid.shape:
        raise ValueError(f"keep must have the cloud's shape {cloud.valid.shape}, got {keep.shape}")
    return eqx.tree_at(lambda c: c.valid, cloud, cloud.valid & keep)


def transform(cloud: Cloud, T: Float[ArrayLike, "4 4"]) -> Cloud:
    """Points moved by the homogeneous matrix `T` (`p' = R p + t`); invalid slots stay zero.
    **Raises:** `ValueError` (also under `jit`) unless `T` is a finite rigid transform."""
    T = check_pose(T, cloud.points.dtype, what="transform T")
    moved = cloud.points @ T[:3, :3].T + T[:3, 3][None, :]
    return eqx.tree_at(lambda c: c.points, cloud, jnp.where(cloud.valid[:, None], moved, 0))


def concatenate(clouds: list[Cloud]) -> Cloud:
    """All slots of several clouds one after the other (for fusing calibrated cameras).

    Transform each cloud into the common frame first (`transform`). The result is unorganised.
    """
    if not clouds:
        raise ValueError("concatenate needs at least one cloud")
    return Cloud(
        points=jnp.concatenate([c.points for c in clouds]),
        valid=jnp.concatenate([c.valid for c in clouds]),
        colors=jnp.concatenate([c.colors for c in clouds]),
        overflow=jnp.any(jnp.stack([c.overflow for c in clouds])),
    )


def compaction_index(
    valid: Bool[Array, " N"], capacity: int
) -> tuple[Int[Array, " N"], Int[Array, ""]]:
    """Target slot of each valid element when they are packed, in order, into `capacity`.

    **Returns:** `(slot, count)`: `slot[i]` in `0..capacity-1`, or `capacity` (out of range,
    dropped by `mode="drop"` scatters) for invalid elements and for valid ones past the end;
    `count` is the number of valid elements (it may exceed `capacity`).
    """
    rank = jnp.cumsum(valid, dtype=jnp.int32) - 1
    slot = jnp.where(valid & (rank < capacity), rank, capacity)
    return slot, jnp.sum(valid, dtype=jnp.int32)


def compact(cloud: Cloud, capacity: int) -> Cloud:
    """The valid points packed, in their order, into the first slots of a `capacity` cloud.

    Points past `capacity` are dropped and `overflow` is set. Jit-compatible (no sort: a
    cumulative sum and a scatter).
    """
    capacity = int(capacity)
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    slot, n = compaction_index(cloud.valid, capacity)

    def pack(x):
        out = jnp.zeros((capacity,) + x.shape[1:], x.dtype)
        return out.at[slot].set(x, mode="drop")

    return Cloud(
        points=pack(cloud.points),
        valid=jnp.arange(capacity) < n,
        colors=pack(cloud.colors),
        overflow=cloud.overflow | (n > capacity),
    )


def to_numpy(cloud: Cloud) -> tuple[np.ndarray, np.ndarray]:
    """The valid points and their colours as numpy arrays `(M, 3)`, `(M, 3)` (eager)."""
    valid = np.asarray(cloud.valid)
    return np.asarray(cloud.points)[valid], np.asarray(cloud.colors)[valid]


def masked_mean(x: Float[Array, "N D"], w: Float[Array, " N"]) -> Float[Array, " D"]:
    """`sum_i w_i x_i / sum_i w_i`, or zeros when the weights sum to zero (no NaN)."""
    total = jnp.sum(w)
    safe = jnp.where(total > 0, total, 1)
    return jnp.where(total > 0, jnp.sum(w[:, None] * x, axis=0) / safe, 0)
