"""Voxel-grid downsampling: one point per occupied voxel, the centroid of the points in it.

Two grid conventions:

- `grid="pcl"` (PCL's `pcl::VoxelGrid`): with `inv = 1 / leaf` in float32, a point's voxel is
  `floor(p * inv) - floor(min_p * inv)` computed in float32, `min_p` the minimum over the valid
  points; voxels come out in increasing linear index `i + j * nx + k * nx * ny` (x fastest), as
  PCL emits them. Computing in float32 is what makes the voxel counts PCL's.
- `grid="open3d"` (Open3D's `voxel_down_sample`): the voxel is `floor((p - (min_p - leaf/2)) /
  leaf)` in the points' dtype (Open3D works in float64: enable x64 to match it exactly).

The occupied voxels are found with a hash table (open addressing, Fibonacci hashing, linear
probing done in parallel: each round the unplaced points claim free slots by a scatter-min;
rounds go on until every point is placed or the table is full), so no sort of the `N` input
points is needed (XLA's CPU sort of 3e5 keys costs as much as Open3D's whole voxel
grid); only the occupied voxels' keys are sorted, to emit them in PCL's order. Centroids and
mean colours are scatter-adds. Everything has static shapes: the output has `capacity` slots
(by default as many as the input); `overflow` is set exactly when more voxels (with at least
`min_points` points) are occupied, and then an unspecified subset of them is kept.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Int

from checks import clear_errors
from pose.cloud import Cloud

__all__ = ["Voxelised", "voxel_downsample", "voxel_keys"]

_GRIDS = ("pcl", "open3d")


class Voxelised(eqx.Module):
    """The result of `voxel_downsample`.

    **Fields:**

    - `cloud`: the downsampled `Cloud` (`capacity` slots; centroid and mean colour per voxel,
        valid slots first, in voxel-key order).
    - `counts`: `int32[capacity]`, input points per output voxel (0 in empty slots).
    - `index`: `int32[N]`, the output slot of each input point; `-1` for invalid points and
        for points whose voxel was dropped (capacity or `min_points`).
    - `n_voxels`: `int32[]`, occupied voxels kept (before truncation to `capacity`).
    """

    cloud: Cloud
    counts: Int[Array, " M"]
    index: Int[Array, " N"]
    n_voxels: Int[Array, ""]


def _key_dtype():
    return jnp.int64 if jax.config.jax_enable_x64 else jnp.int32


def _valid_bounds(cols, valid):
    """`(mins, maxs)` of each column over the valid entries (`inf`, `-inf` if none), in one
    variadic reduction: a single pass over `N` (six separate reductions cost twice as much
    on the CPU)."""
    ops = [jnp.where(valid, c, jnp.inf) for c in cols] + [
        jnp.where(valid, -c, jnp.inf) for c in cols
    ]
    inits = tuple(jnp.asarray(jnp.inf, c.dtype) for c in cols) * 2
    out = lax.reduce(
        tuple(ops),
        inits,
        lambda x, y: tuple(jnp.minimum(u, v) for u, v in zip(x, y, strict=True)),
        (0,),
    )
    k = len(cols)
    return out[:k], [-m for m in out[k:]]


def voxel_keys(
    points: Float[Array, "N 3"], valid, leaf, grid: str = "pcl"
) -> tuple[Int[Array, " N"], Array]:
    """Linear voxel key of each point (x fastest) and whether the grid's size overflows the key.

    Invalid points get the largest key. See the module docstring for the two grids. Works
    column by column (XLA's CPU code is far slower on the rows of an `(N, 3)` array). The
    cell index `f(c)` of a coordinate (`floor(c * inv)`, or `floor((c - lo) / leaf)`) is
    monotone in `c` (correctly rounded products, differences and quotients are), so the
    grid's bounds `min f(c) = f(min c)` and `max f(c) = f(max c)` come from the raw
    coordinates' bounds, all found in one pass.
    """
    if grid not in _GRIDS:
        raise ValueError(f"grid must be one of {_GRIDS}, got {grid!r}")
    key_dtype = _key_dtype()
    big = jnp.iinfo(key_dtype).max
    leaf3 = jnp.broadcast_to(jnp.asarray(leaf), (3,))
    if grid == "pcl":
        raw = [points[:, a].astype(jnp.float32) for a in range(3)]
    else:
        raw = [points[:, a].astype(jnp.result_type(float)) for a in range(3)]  # as Open3D
    mins, maxs = _valid_bounds(raw, valid)
    any_valid = mins[0] <= maxs[0]  # valid points are finite (`Cloud`)
    ijk, dims = [], []
    for a, c in enumerate(raw):
        if grid == "pcl":
            inv = jnp.float32(1) / leaf3[a].astype(jnp.float32)

            def cell(x, inv=inv):
                return jnp.floor(x * inv)
        else:
            size = leaf3[a].astype(c.dtype)
            lo = mins[a] - size / 2

            def cell(x, lo=lo, size=size):
                return jnp.floor((x - lo) / size)

        cmin = jnp.where(any_valid, cell(mins[a]), 0)
        cmax = jnp.where(any_valid, cell(maxs[a]), 0)
        dims.append((cmax - cmin + 1).astype(jnp.float32))
        ijk.append(jnp.where(valid, cell(c) - cmin, 0).astype(key_dtype))
    too_big = dims[0] * dims[1] * dims[2] >= float(big)
    d = [jnp.where(too_big, 1, x).astype(key_dtype) for x in dims]
    key = ijk[0] + d[0] * (ijk[1] + d[1] * ijk[2])
    return jnp.where(valid, key, big), too_big


def _home_slots(key, bits: int):
    """Each key's home slot in a table of `2**bits`: multiplicative (Fibonacci) hashing,
    `h(k) = (k * A mod 2**w) >> (w - bits)` with `A = floor(2**w / phi)` odd, `w` the key's
    width (32, or 64 under x64), keeping the HIGH bits of the product.

    The high bits depend on every bit of the key; the keys here are lattice indices
    `i + nx * (j + ny * k)`, and for arithmetic progressions of keys the golden ratio spreads
    the slots near-uniformly (three-distance theorem), so probe runs stay short. (The low bits
    of a product depend only on the key's low bits: keys equal modulo a power of two collide.)
    """
    if key.dtype == jnp.int64:
        h = key.astype(jnp.uint64) * jnp.uint64(0x9E3779B97F4A7C15)
        return (h >> jnp.uint64(64 - bits)).astype(jnp.int32)
    h = key.astype(jnp.uint32) * jnp.uint32(0x9E3779B1)
    return (h >> jnp.uint32(32 - bits)).astype(jnp.int32)


def _hash_slots(key, valid, table_size: int):
    """Open addressing: a table slot for each distinct valid key.

    Linear probing done in parallel: each round, every unplaced point bids for its current
    slot (a scatter-min: the smallest key wins an empty slot); points whose slot then holds
    their key are placed, the others step to the next slot. A key's probe sequence is the
    same for all its points, so they are placed together. The loop ends when every point is
    placed or the table is full: a non-full table always has a free slot within `table_size`
    steps, so no key is dropped while there is room.

    **Arguments:** `key` (`int[N]`, distinct values other than the dtype's maximum),
    `valid` (`bool[N]`), `table_size` (static power of two).

    **Returns:** `(table, slot, placed)`: `table` `int[T]` (the key in each slot, the dtype's
    maximum where empty), `slot` `int32[N]`, `placed` `bool[N]` (false only for invalid
    points, or when more than `table_size` distinct keys were given).
    """
    bits = table_size.bit_length() - 1
    empty = jnp.iinfo(key.dtype).max

    def body(state):
        table, slot, todo, filled, it = state
        # every unplaced point bids for its slot; bids for occupied slots are discarded
        # below, so no gather of the slots' owners is needed first
        claims = (
            jnp.full((table_size,), empty, key.dtype)
            .at[jnp.where(todo, slot, table_size)]
            .min(key, mode="drop")
        )
        new = (table == empty) & (claims != empty)
        table = jnp.where(new, claims, table)
        filled = filled + jnp.sum(new, dtype=jnp.int32)
        owner = table[slot]
        todo = todo & (owner != key)
        slot = jnp.where(todo, (slot + 1) & (table_size - 1), slot)
        return table, slot, todo, filled, it + 1

    def cond(state):
        _, _, todo, filled, it = state
        return jnp.any(todo) & (filled < table_size) & (it <= table_size)

    table0 = jnp.full((table_size,), empty, key.dtype)
    state = (table0, _home_slots(key, bits), valid, jnp.int32(0), jnp.int32(0))
    table, slot, todo, _, _ = lax.while_loop(cond, body, state)
    return table, slot, valid & ~todo


@functools.partial(jax.jit, static_argnames=("capacity", "grid", "min_points"))
def _voxel_downsample(cloud: Cloud, leaf, capacity: int, grid: str, min_points: int):
    n = cloud.capacity
    # the mask and the keys computed once: XLA's fusion would otherwise recompute them (and
    # an upstream filter's mask) inside each of their many consumers
    cloud = eqx.tree_at(lambda c: c.valid, cloud, lax.optimization_barrier(cloud.valid))
    key, too_big = voxel_keys(cloud.points, cloud.valid, leaf, grid)
    key = lax.optimization_barrier(key)
    big = jnp.iinfo(key.dtype).max
    # a table of at least 4 slots per possible kept voxel up to 2**17 slots, 2 beyond (load
    # <= 1/4 or 1/2 unless the capacity overflows): the probe runs, hence the rounds over all
    # N points, stay short; the extra slots cost table-sized work in every round. With
    # `min_points > 1` any number of sparse voxels may be dropped later, so the table must
    # hold every occupied voxel: size it for all N points
    room = min(capacity, n) if min_points == 1 else n
    table_size = 1 << max(10, (max(2 * room, min(4 * room, 2**17)) - 1).bit_length())
    table, slot, placed = _hash_slots(key, cloud.valid, table_size)
    # scatter-adds of the rows (x, y, z, 1) and (r, g, b, 0) into the table's slots give the
    # sums and counts of every voxel (passes over N; the rest is table-sized). Four-wide rows
    # scatter fastest on the CPU (faster than 3 or 8 wide, or one column at a time). Counts
    # accumulate in float: exact while a voxel holds fewer than 2**24 points (N < 2**24).
    dtype = cloud.points.dtype
    target = jnp.where(placed, slot, table_size)
    ones, zeros = jnp.ones((n, 1), dtype), jnp.zeros((n, 1), dtype)
    sums = (
        jnp.zeros((table_size, 4), dtype)
        .at[target]
        .add(jnp.concatenate([cloud.points, ones], axis=1), mode="drop")
    )
    colour_sums = (
        jnp.zeros((table_size, 4), dtype)
        .at[target]
        .add(jnp.concatenate([cloud.colors.astype(dtype), zeros], axis=1), mode="drop")
    )[:, :3]
    if n < 2**24:
        per_slot = sums[:, 3].astype(jnp.int32)
    else:
        per_slot = jnp.zeros((table_size,), jnp.int32).at[target].add(1, mode="drop")
    keep = (table != big) & (per_slot >= max(min_points, 1))
    n_kept = jnp.sum(keep, dtype=jnp.int32)
    # the kept voxels in increasing key (PCL's output order): gather the first `capacity`
    # kept slots (all of them unless the capacity overflows), sort those by key
    rank = jnp.cumsum(keep, dtype=jnp.int32) - 1
    take = (
        jnp.zeros((capacity,), jnp.int32)
        .at[jnp.where(keep & (rank < capacity), rank, capacity)]
        .set(jnp.arange(table_size, dtype=jnp.int32), mode="drop")
    )
    filled = jnp.arange(capacity) < jnp.minimum(n_kept, capacity)
    order_key = jnp.where(filled, table[take], big)
    _, by_key = lax.sort_key_val(order_key, take)
    out_of_slot = (
        jnp.full((table_size,), -1, jnp.int32)
        .at[jnp.where(filled, by_key, table_size)]
        .set(jnp.arange(capacity, dtype=jnp.int32), mode="drop")
    )
    index = jnp.where(placed, out_of_slot[slot], -1)
    counts = jnp.where(filled, per_slot[by_key], 0)
    got = counts > 0
    denom = jnp.maximum(counts, 1).astype(dtype)[:, None]
    points = jnp.where(got[:, None], sums[by_key, :3] / denom, 0)
    colors = jnp.where(got[:, None], colour_sums[by_key] / denom, 0).astype(cloud.colors.dtype)
    # points left unplaced: more distinct voxels than table slots (>= 2 capacity)
    unplaced = jnp.any(cloud.valid & ~placed)
    out = Cloud(
        points=points,
        valid=got,
        colors=colors,
        overflow=cloud.overflow | (n_kept > capacity) | unplaced,
    )
    result = Voxelised(cloud=out, counts=counts, index=index, n_voxels=n_kept)
    return eqx.error_if(
        result,
        too_big,
        "voxel_downsample: the leaf size is too small for this cloud's extent (the voxel "
        "index would overflow the integer key); use a larger leaf or enable x64",
    )


def voxel_downsample(
    cloud: Cloud,
    leaf: float | Float[ArrayLike, ""] | Float[ArrayLike, " 3"],
    *,
    capacity: int | None = None,
    grid: str = "pcl",
    min_points: int = 1,
) -> Voxelised:
    """Downsample `cloud` to the centroids of its occupied voxels.

    **Arguments:**

    - `cloud`: the input `Cloud` (`N` slots).
    - `leaf`: voxel edge length (scalar, or per axis `(3,)`), same units as the points.
    - `capacity`: static number of output slots (default `N`: never overflows).
    - `grid`: `"pcl"` or `"open3d"` (see the module docstring).
    - `min_points`: voxels with fewer input points are dropped (PCL's
        `setMinimumPointsNumberPerVoxel`).

    **Returns:** a `Voxelised` (the cloud, points per voxel, each input point's voxel slot).
    An empty cloud gives an empty (all-invalid) result. Raises (under jit, at run time) when
    the grid is too fine for the integer keys.
    """
    if grid not in _GRIDS:
        raise ValueError(f"grid must be one of {_GRIDS}, got {grid!r}")
    capacity = cloud.capacity if capacity is None else int(capacity)
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    if min_points < 1:
        raise ValueError(f"min_points must be >= 1, got {min_points}")
    if not isinstance(leaf, jax.core.Tracer) and not np.all(
            (np.asarray(leaf) > 0) & np.isfinite(np.asarray(leaf))):  # NaN too; inf: one voxel
        raise ValueError(f"leaf must be positive and finite, got {leaf}")
    return clear_errors(_voxel_downsample)(cloud, jnp.asarray(leaf), capacity, grid,
                                           int(min_points))
