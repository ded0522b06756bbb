"""Fixed-radius and k-nearest neighbours on a uniform grid (cell lists), jit-compiled.

The points are binned into cubic cells of edge `h >= radius`; the cells are numbered
`(ix * ny + iy) * nz + iz` (z fastest) and the points sorted by cell number, so the three cells
`(ix, iy, iz - 1 .. iz + 1)` are one contiguous run of the sorted points. A dense table of
per-cell counts and its cumulative sum give each run's start and end in two lookups, so a
query reads 9 runs (its 27 neighbouring cells), laid end to end into `max_candidates` slots:
every point within `radius` is among these candidates unless the runs hold more points, which
sets `overflow`. Coordinates are gathered one axis at a time (three 1-D gathers are an order
of magnitude faster on the CPU than gathering rows of an `(N, 3)` array).

The dense table has a static size (`table_size` cells; by default about 8 per point, at most
2^20). When the cloud's extent needs more cells, the cell edge grows until the grid fits:
results stay exact (the 27 cells still cover the ball), only the runs get longer, so a
too-small `max_candidates` shows as `overflow`.

**Work proportional to the valid points.** Invalid slots sort last, so the valid points are
the first `n_valid` sorted points. Self-queries (a cloud's neighbours among its own points) run
on a prefix of the sorted points whose length is the smallest of a few static sizes (the
capacity, then eighths of it; at most three) that holds every valid point; `lax.switch` picks
it at run time, so a mostly empty fixed-capacity cloud costs little. (Under `jax.vmap` every
branch runs.) Queries are processed `chunk` at a time (small blocks keep the CPU's caches
warm).

- `radius_neighbours`: every neighbour within `radius` (PCL/Open3D radius search), packed into
  `max_neighbours` slots in candidate order (not sorted by distance).
- `knn`: the `k` nearest within `radius`, sorted by distance (Open3D's hybrid search; with a
  `radius` beyond the `k`-th neighbour distance it is PCL's `nearestKSearch`).
- `nearest`: the nearest data point to each of a set of query points (for ICP).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from checks import check_positive, is_concrete

__all__ = [
    "Grid",
    "Neighbours",
    "build_grid",
    "default_chunk",
    "knn",
    "nearest",
    "nearest_in_grid",
    "over_valid_points",
    "radius_neighbours",
]

_OFFSETS = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
_SMALLEST_BUCKET = 256


class Grid(eqx.Module):
    """A cell list of a point set (see the module docstring).

    **Fields:** `order` (`int32[N]`, point indices sorted by cell, valid points first), `xs,
    ys, zs` (`float[N]`, the sorted coordinates), `lower` (`int32[T + 2]`: number of sorted
    points in cells before each cell number), `origin` (`float[3]`), `cell` (`float[]`, the
    edge used), `dims` (`int32[3]`), `n_valid` (`int32[]`).
    """

    order: Int[Array, " N"]
    xs: Float[Array, " N"]
    ys: Float[Array, " N"]
    zs: Float[Array, " N"]
    lower: Int[Array, " T2"]
    origin: Float[Array, " 3"]
    cell: Float[Array, ""]
    dims: Int[Array, " 3"]
    n_valid: Int[Array, ""]


class Neighbours(eqx.Module):
    """Neighbour lists of fixed width `K`.

    **Fields:**

    - `index`: `int32[Q, K]` indices into the data points; `-1` in unused slots.
    - `distance`: `float[Q, K]` Euclidean distances (`inf` in unused slots).
    - `count`: `int32[Q]` neighbours found within the radius (can exceed `K`).
    - `overflow`: `bool[]`, whether some neighbour may be missing: more candidates than
        `max_candidates`, or (radius search) more than `K` neighbours within the radius.
    """

    index: Int[Array, "Q K"]
    distance: Float[Array, "Q K"]
    count: Int[Array, " Q"]
    overflow: Bool[Array, ""]

    @property
    def mask(self) -> Bool[Array, "Q K"]:
        return self.index >= 0


def default_table_size(n: int) -> int:
    """About 8 cells per point, a power of two in `[2^12, 2^20]`."""
    t = 1 << max(12, min(20, (8 * max(n, 1) - 1).bit_length()))
    return t


def default_chunk() -> int | None:
    """Queries per block: small blocks keep the CPU's caches warm; accelerators take all."""
    return 1024 if jax.default_backend() == "cpu" else None


def _dims(lo, hi, cell):
    return jnp.floor((hi - lo) / cell).astype(jnp.int32) + 1


def build_grid(
    points: Float[Array, "N 3"], valid: Bool[Array, " N"], cell, table_size: int | None = None
) -> Grid:
    """Bin `points` into a cell list with cells of edge at least `cell` (module docstring)."""
    table_size = default_table_size(points.shape[0]) if table_size is None else table_size
    dtype = points.dtype
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    any_valid = jnp.any(valid)
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)

    def vmin(c):
        return jnp.where(any_valid, jnp.min(jnp.where(valid, c, big)), 0)

    def vmax(c):
        return jnp.where(any_valid, jnp.max(jnp.where(valid, c, -big)), 0)

    lo = jnp.stack([vmin(x), vmin(y), vmin(z)])
    hi = jnp.stack([vmax(x), vmax(y), vmax(z)])
    cell = jnp.asarray(cell, dtype)
    # grow the cell until the dense table holds the grid (repeated: floor effects, thin axes)
    for _ in range(3):
        d = _dims(lo, hi, cell).astype(jnp.float32)
        total = d[0] * d[1] * d[2]
        grow = jnp.maximum(1.0, (total / table_size) ** (1.0 / 3.0)) * jnp.where(
            total > table_size, 1.01, 1.0
        )
        cell = cell * grow.astype(dtype)
    dims = _dims(lo, hi, cell)
    ix = jnp.clip(jnp.floor((x - lo[0]) / cell).astype(jnp.int32), 0, dims[0] - 1)
    iy = jnp.clip(jnp.floor((y - lo[1]) / cell).astype(jnp.int32), 0, dims[1] - 1)
    iz = jnp.clip(jnp.floor((z - lo[2]) / cell).astype(jnp.int32), 0, dims[2] - 1)
    key = jnp.where(valid, (ix * dims[1] + iy) * dims[2] + iz, table_size)
    key = jnp.minimum(key, table_size)
    order = jnp.argsort(key).astype(jnp.int32)
    counts = jnp.zeros((table_size + 1,), jnp.int32).at[key].add(1)
    # an associative scan: XLA's CPU cumsum of a long array costs about twice as much
    running = lax.associative_scan(jnp.add, counts)
    lower = jnp.concatenate([jnp.zeros((1,), jnp.int32), running])
    return Grid(
        order=order,
        xs=x[order],
        ys=y[order],
        zs=z[order],
        lower=lower,
        origin=lo,
        cell=cell,
        dims=dims,
        n_valid=jnp.sum(valid, dtype=jnp.int32),
    )


def _runs(grid: Grid, queries: Float[Array, "Q 3"]):
    """Start (sorted position) and length `(Q, 9)` of the 9 cell runs around each query."""
    dims = grid.dims
    cq = jnp.floor((queries - grid.origin[None, :]) / grid.cell).astype(jnp.int32)
    ix, iy, iz = cq[:, 0], cq[:, 1], cq[:, 2]
    z0 = jnp.maximum(iz - 1, 0)
    z1 = jnp.minimum(iz + 1, dims[2] - 1)
    starts, lengths = [], []
    for dx, dy in _OFFSETS:
        cx, cy = ix + dx, iy + dy
        ok = (cx >= 0) & (cx < dims[0]) & (cy >= 0) & (cy < dims[1]) & (z0 <= z1)
        base = (jnp.clip(cx, 0, dims[0] - 1) * dims[1] + jnp.clip(cy, 0, dims[1] - 1)) * dims[2]
        s = grid.lower[base + jnp.clip(z0, 0, dims[2] - 1)]
        e = grid.lower[base + jnp.clip(z1, 0, dims[2] - 1) + 1]
        starts.append(jnp.where(ok, s, 0))
        lengths.append(jnp.where(ok, e - s, 0))
    return jnp.stack(starts, axis=1), jnp.stack(lengths, axis=1)


def _candidates(grid: Grid, queries: Float[Array, "Q 3"], max_candidates: int):
    """Sorted positions `(Q, C)` of each query's candidates (its 9 runs laid end to end),
    their mask, and whether some query has more than `C` candidates."""
    start, length = _runs(grid, queries)
    j = jnp.arange(max_candidates, dtype=jnp.int32)[None, :]
    pos = jnp.broadcast_to(j, (queries.shape[0], max_candidates))
    offset = jnp.zeros_like(length[:, 0])  # exclusive running sum of the run lengths
    previous = jnp.zeros_like(offset)
    for r in range(9):  # telescoping: add the base of each run from its first slot on
        base = start[:, r] - offset
        pos = pos + jnp.where(offset[:, None] <= j, (base - previous)[:, None], 0)
        previous = base
        offset = offset + length[:, r]
    total = offset
    ok = j < total[:, None]
    pos, ok = _materialise((jnp.where(ok, pos, 0), ok))
    return pos, ok, jnp.any(total > max_candidates)


def _squared_distances(grid: Grid, queries, pos, ok):
    dx = grid.xs[pos] - queries[:, 0:1]
    dy = grid.ys[pos] - queries[:, 1:2]
    dz = grid.zs[pos] - queries[:, 2:3]
    d2 = dx * dx + dy * dy + dz * dz
    return jnp.where(ok, d2, jnp.inf)


def _map_queries(fn, args, chunk: int | None):
    """`fn(*args)` over the queries' leading axis, `chunk` queries at a time."""
    q = args[0].shape[0]
    if chunk is None or q <= chunk:
        return fn(*args)
    n = -(-q // chunk)
    pad = n * chunk - q

    def split(a):
        a = jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1))
        return a.reshape((n, chunk) + a.shape[1:])

    out = lax.map(lambda a: fn(*a), tuple(split(a) for a in args))
    return jax.tree_util.tree_map(lambda o: o.reshape((n * chunk,) + o.shape[2:])[:q], out)


def _bucket_sizes(n: int) -> tuple[int, ...]:
    """The capacity, then eighths of it, down to 256 (at most three sizes: compile time)."""
    sizes, b = [], n
    while b > _SMALLEST_BUCKET and len(sizes) < 3:
        sizes.append(b)
        b //= 8
    if not sizes:
        sizes.append(n)
    return tuple(sorted(set(sizes)))


def over_valid_points(grid: Grid, fn, fill, chunk: int | None):
    """Run `fn(queries, query_valid)` on the grid's valid points, in original order.

    The queries are the shortest static prefix of the sorted points that holds the valid ones
    (module docstring); results land at the points' original indices, and `fill` (a pytree of
    scalars matching `fn`'s outputs) everywhere else.
    """
    n = grid.order.shape[0]
    sizes = _bucket_sizes(n)

    def run(b, grid):
        q = jnp.stack([grid.xs[:b], grid.ys[:b], grid.zs[:b]], axis=1)
        qv = jnp.arange(b) < grid.n_valid
        out = _map_queries(fn, (q, qv), chunk)
        dest = jnp.where(qv, grid.order[:b], n)

        def place(o, f):
            full = jnp.full((n,) + o.shape[1:], f, o.dtype)
            return full.at[dest].set(o, mode="drop")

        return jax.tree_util.tree_map(place, out, fill)

    if len(sizes) == 1:
        return run(sizes[0], grid)
    index = sum((grid.n_valid > s).astype(jnp.int32) for s in sizes[:-1])
    return lax.switch(index, [functools.partial(run, b) for b in sizes], grid)


def _materialise(tree):
    """`tree` computed once, on the CPU: XLA's CPU fusion otherwise recomputes a cheap but
    wide producer (the candidate positions, the inside mask) inside each of its consumers,
    several times over. Accelerators keep their fusions."""
    if jax.default_backend() == "cpu":
        return lax.optimization_barrier(tree)
    return tree


def _pack_slots(mask, width: int):
    """Flat destination `q * width + k` of the `k`-th set entry of each row of `mask` (`k <
    width`), `Q * width` (dropped) for the others: the set entries packed in column order.

    The rank of an entry among its row's set entries, by bit counting: the row's mask as
    32-bit words `w`, and for column `32 a + b` the rank `sum_{a' < a} popcount(w_a') +
    popcount(w_a & (2^b - 1))`. All elementwise (XLA's CPU `cumsum` along a short row costs
    several times as much)."""
    q, c = mask.shape
    words = -(-c // 32)
    m = jnp.pad(mask, ((0, 0), (0, 32 * words - c))).reshape(q, words, 32)
    shift = jnp.arange(32, dtype=jnp.uint32)
    # a word's bits are disjoint: their sum is their OR
    w = jnp.sum(m.astype(jnp.uint32) << shift[None, None, :], axis=2, dtype=jnp.uint32)
    pc = lax.population_count(w).astype(jnp.int32)
    before = jnp.cumsum(pc, axis=1) - pc  # set entries in the row's earlier words
    below = (jnp.uint32(1) << shift) - jnp.uint32(1)
    ranked = lax.population_count(w[:, :, None] & below[None, None, :]).astype(jnp.int32)
    rank = before[:, :, None] + ranked
    rank = rank.reshape(q, 32 * words)[:, :c]
    row = jnp.arange(q, dtype=jnp.int32)[:, None] * width
    return jnp.where(mask & (rank < width), row + rank, q * width)


def _pack(dest, values, fill, width: int):
    """`values` (`(Q, C)`) scattered to the packed slots `dest` (from `_pack_slots`) of a
    `(Q, width)` array, `fill` elsewhere."""
    q = values.shape[0]
    out = jnp.full((q * width,), fill, values.dtype)
    return out.at[dest.ravel()].set(values.ravel(), mode="drop").reshape(q, width)


def _check_static(name: str, value: int) -> int:
    value = int(value)
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return value


def check_radius(radius, what: str):
    """A concrete search radius must be finite and > 0 (a ``ValueError`` naming `what`): 0 or
    a negative one finds nothing or garbage, NaN nothing. A traced one (a caller's `jit`, as
    System 1 and 2, whose configs check their numbers when made) is not checked, so the hot
    programs stay as they are."""
    if is_concrete(radius):
        check_positive(radius, what)
    return radius


def _queries(points, queries, query_valid):
    queries = jnp.asarray(queries, points.dtype)
    if queries.ndim != 2 or queries.shape[1] != 3:
        raise ValueError(f"queries must have shape (Q, 3), got {queries.shape}")
    if query_valid is None:
        query_valid = jnp.all(jnp.isfinite(queries), axis=1)
    return jnp.where(query_valid[:, None], queries, 0), jnp.asarray(query_valid, bool)


def _radius_block(grid, radius, max_neighbours, max_candidates, with_distance=True):
    def block(q, qv):
        pos, ok, overflow = _candidates(grid, q, max_candidates)
        d2 = _squared_distances(grid, q, pos, ok)
        inside = _materialise((d2 <= radius * radius) & qv[:, None])
        count = jnp.sum(inside, axis=1, dtype=jnp.int32)
        dest = _pack_slots(inside, max_neighbours)
        index = _pack(dest, grid.order[pos], -1, max_neighbours)
        if with_distance:
            dist = _pack(dest, jnp.sqrt(jnp.where(inside, d2, 0)), jnp.inf, max_neighbours)
        else:
            dist = jnp.zeros(index.shape, q.dtype)
        over = (overflow & qv) | (count > max_neighbours)
        return index, dist, count, over

    return block


def _knn_block(grid, radius, k, max_candidates):
    def block(q, qv):
        pos, ok, overflow = _candidates(grid, q, max_candidates)
        d2 = _squared_distances(grid, q, pos, ok)
        d2 = jnp.where((d2 <= radius * radius) & qv[:, None], d2, jnp.inf)
        count = jnp.sum(jnp.isfinite(d2), axis=1, dtype=jnp.int32)
        neg, slot = lax.top_k(-d2, k)
        found = jnp.isfinite(neg)
        index = jnp.where(found, grid.order[jnp.take_along_axis(pos, slot, axis=1)], -1)
        dist = jnp.where(found, jnp.sqrt(jnp.where(found, -neg, 0)), jnp.inf)
        return index, dist, count, overflow & qv

    return block


_STATIC = ("width", "max_candidates", "table_size", "chunk", "mode")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _search(
    points, valid, queries, query_valid, radius, width, max_candidates, table_size, chunk, mode
):
    grid = build_grid(points, valid, radius, table_size)
    if mode in ("radius", "radius_index"):
        block = _radius_block(grid, radius, width, max_candidates, mode == "radius")
    else:
        block = _knn_block(grid, radius, width, max_candidates)
    if queries is None:
        fill = (-1, jnp.inf, 0, False)
        index, dist, count, over = over_valid_points(grid, block, fill, chunk)
    else:
        index, dist, count, over = _map_queries(block, (queries, query_valid), chunk)
    return Neighbours(index=index, distance=dist, count=count, overflow=jnp.any(over))


def _search_api(
    points, valid, radius, queries, query_valid, width, max_candidates, table_size, chunk, mode
):
    points = jnp.asarray(points)
    check_radius(radius, f"{'knn' if mode == 'knn' else 'radius_neighbours'}: radius")
    if queries is not None:
        queries, query_valid = _queries(points, queries, query_valid)
    return _search(
        points,
        jnp.asarray(valid, bool),
        queries,
        query_valid,
        jnp.asarray(radius, points.dtype),
        width,
        _check_static("max_candidates", max_candidates),
        default_table_size(points.shape[0])
        if table_size is None
        else _check_static("table_size", table_size),
        default_chunk() if chunk == -1 else chunk,
        mode,
    )


def radius_neighbours(
    points: Float[Array, "N 3"],
    valid: Bool[Array, " N"],
    radius,
    *,
    queries: Float[Array, "Q 3"] | None = None,
    query_valid: Bool[Array, " Q"] | None = None,
    max_neighbours: int = 32,
    max_candidates: int = 256,
    table_size: int | None = None,
    chunk: int | None = -1,
    with_distance: bool = True,
) -> Neighbours:
    """Every valid point within `radius` of each query (the points themselves by default).

    **Arguments:**

    - `points`, `valid`: the data, `float[N, 3]` and `bool[N]`.
    - `radius`: search radius (traced).
    - `queries`, `query_valid`: optional `float[Q, 3]` query points (default: `points`; then
        invalid points get empty lists).
    - `max_neighbours`: static width `K` of the lists (a query's own point counts).
    - `max_candidates`, `table_size`: static capacities of the cell list (module docstring).
    - `chunk`: queries per block (`None`: all at once; `-1`: `default_chunk()`).
    - `with_distance`: static; `False` skips the distances (`distance` is then all zeros).

    **Returns:** `Neighbours` (unsorted within a row; `count` and `overflow` say what was cut).
    """
    return _search_api(
        points,
        valid,
        radius,
        queries,
        query_valid,
        _check_static("max_neighbours", max_neighbours),
        max_candidates,
        table_size,
        chunk,
        "radius" if with_distance else "radius_index",
    )


def knn(
    points: Float[Array, "N 3"],
    valid: Bool[Array, " N"],
    k: int,
    radius,
    *,
    queries: Float[Array, "Q 3"] | None = None,
    query_valid: Bool[Array, " Q"] | None = None,
    max_candidates: int = 256,
    table_size: int | None = None,
    chunk: int | None = -1,
) -> Neighbours:
    """The `k` nearest valid points within `radius` of each query, nearest first.

    The query's own point is its first neighbour (distance 0), as in PCL's `nearestKSearch`.
    Queries with fewer than `k` points within `radius` get `-1` slots. Exact unless
    `overflow`. Uses `lax.top_k` over the candidates: fast on accelerators, slow on the CPU
    (prefer `radius_neighbours` there).
    """
    k = _check_static("k", k)
    if k > max_candidates:
        raise ValueError(f"k={k} exceeds max_candidates={max_candidates}")
    return _search_api(
        points, valid, radius, queries, query_valid, k, max_candidates, table_size, chunk, "knn"
    )


def nearest_in_grid(
    grid: Grid, queries, query_valid, max_distance, max_candidates: int, chunk: int | None = None
):
    """`(index, distance, overflow)` of the nearest grid point within `max_distance` of each
    query (`-1`, `inf` where none). Build the grid once with `build_grid(..., max_distance)`
    and query it many times (ICP)."""

    def block(q, qv):
        pos, ok, overflow = _candidates(grid, q, max_candidates)
        d2 = _squared_distances(grid, q, pos, ok)
        d2 = jnp.where(qv[:, None], d2, jnp.inf)
        best = jnp.argmin(d2, axis=1)
        d2min = jnp.take_along_axis(d2, best[:, None], axis=1)[:, 0]
        found = d2min <= max_distance * max_distance
        hit = grid.order[jnp.take_along_axis(pos, best[:, None], axis=1)[:, 0]]
        index = jnp.where(found, hit, -1)
        dist = jnp.where(found, jnp.sqrt(jnp.where(found, d2min, 0)), jnp.inf)
        return index, dist, overflow & qv

    index, dist, over = _map_queries(block, (queries, query_valid), chunk)
    return index, dist, jnp.any(over)


@functools.partial(jax.jit, static_argnames=_STATIC[1:4])
def _nearest(points, valid, queries, query_valid, max_distance, max_candidates, table_size, chunk):
    grid = build_grid(points, valid, max_distance, table_size)
    return nearest_in_grid(grid, queries, query_valid, max_distance, max_candidates, chunk)


def nearest(
    points: Float[Array, "N 3"],
    valid: Bool[Array, " N"],
    queries: Float[Array, "Q 3"],
    max_distance,
    *,
    query_valid: Bool[Array, " Q"] | None = None,
    max_candidates: int = 256,
    table_size: int | None = None,
    chunk: int | None = -1,
) -> tuple[Int[Array, " Q"], Float[Array, " Q"], Bool[Array, ""]]:
    """The nearest valid point within `max_distance` of each query: `(index, distance,
    overflow)`, with `-1` / `inf` where there is none."""
    points = jnp.asarray(points)
    check_radius(max_distance, "nearest: max_distance")
    queries, query_valid = _queries(points, queries, query_valid)
    return _nearest(
        points,
        jnp.asarray(valid, bool),
        queries,
        query_valid,
        jnp.asarray(max_distance, points.dtype),
        _check_static("max_candidates", max_candidates),
        default_table_size(points.shape[0])
        if table_size is None
        else _check_static("table_size", table_size),
        default_chunk() if chunk == -1 else chunk,
    )
