"""Vectorised, jit-compiled frontier detection on 2D and 3D occupancy grids.

Every function here is pure, runs on the device (CPU or GPU) and can be `jax.vmap`-ed over a
batch of grids. The frontier definition is the one of `frontiers.definition`:

- `frontier_mask`: the frontier cells, by shifted copies of the grid (no Python loop over cells);
- `reachable_free`: the robot's connected component of free cells;
- `label_components`: connected-component labels of any mask;
- `group_frontiers` / `detect_frontiers`: frontier groups with their size, centroid and the cell
  nearest to the robot, as a `FrontierGroups`.

**Labelling algorithm.** Masks are first packed into 32-bit words along the last grid axis. The
set cells are then compacted, in raster order, into a list of static capacity (a popcount and a
cumulative sum over the *words*, not the cells), and each listed cell finds the list positions of
its `connectivity` neighbours through the packed words. Components are found on this list by
label propagation with hooking and pointer jumping (in the manner of FastSV: every cell points to
a smaller cell of its component; each round takes the minimum grandparent over the neighbours,
hooks the cell's root to it with a scatter-min, and jumps `f = f[f]`), inside one
`lax.while_loop` that stops when no pointer changes. Pointer jumping makes the number of rounds
grow with the logarithm of a component's diameter, not with the diameter itself, which matters for
frontiers: long thin curves thousands of cells across. The root of a component is its first cell
in raster order, so groups come out in the order `scipy.ndimage.label` numbers them.

**Capacity.** The work of the labelling is proportional to the capacity of the cell list, a
static size. By default (`max_cells=None`) results are always exact: the capacity is the smallest
of a few sizes (the grid size, then quarters of it down to 4096 cells) that holds every set cell.
Called eagerly on the CPU, the count of set cells is read back and only that size is compiled
and run; on an accelerator, and under `jax.jit`, every size is compiled (the first call takes a
few seconds) and `lax.switch` picks one on the device, without a round trip to the host. Under
`jax.vmap` one size serves the whole batch: the one its fullest grid needs. A fixed `max_cells`
compiles only that size; set cells past the first `max_cells` in raster order are then left out
(labelled `-1`) and `FrontierGroups.cell_overflow` says so.

**Cost.** Besides the frontier mask (a few passes over the grid), the work is proportional to
the number of frontier cells times the number of rounds (about 7-8 on real maps). On an H100 a
4000 x 4000 map-like grid takes about 0.6-0.8 ms inside `jax.jit` (an eager call adds about half
a millisecond of Python dispatch); on a CPU, XLA's serial gathers and scatters leave it only a
few times faster than `scipy.ndimage` on large grids, and no faster on small ones. Squared
distances to the robot are int32: sides up to 32767 cells (2D) or 26754 cells (3D).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Int8, Int32

from frontiers.definition import FrontierSpec, neighbour_offsets, valid_neighbourhoods
from frontiers.grid import FREE, OCCUPIED, UNKNOWN

__all__ = [
    "FrontierGroups",
    "detect_frontiers",
    "frontier_mask",
    "group_frontiers",
    "label_components",
    "reachable_free",
]

_WORD = 32
_SMALLEST_BUCKET = 4096
_INT32_MAX = np.iinfo(np.int32).max


class FrontierGroups(eqx.Module):
    """Frontier groups of one grid (or of a batch, with a leading axis on every field).

    **Fields:**

    - `labels`: `int32[*spatial]`, the group of each cell, `0..count-1` in the order of the
        groups' first cells in raster order (the order of `scipy.ndimage.label`); `-1` for
        cells that are no frontier or whose group was dropped for being too small.
    - `count`: `int32[]`, the number of groups kept (it may exceed `max_groups`).
    - `overflow`: `bool[]`, whether `count > max_groups`: the per-group arrays then hold only
        the first `max_groups` groups (`labels` still numbers all of them).
    - `cell_overflow`: `bool[]`, whether a fixed `max_cells` was too small for the frontier
        cells (never with the default `max_cells=None`); the cells past it are left out.
    - `valid`: `bool[G]`, which of the `G = max_groups` slots hold a group.
    - `size`: `int32[G]`, cells per group (`0` in unused slots).
    - `centroid`: `float[G, ndim]`, mean cell index, row-major order (`0` in unused slots).
    - `nearest`: `int32[G, ndim]`, the group's cell nearest to the robot cell (Euclidean, in
        cells; ties go to the smallest linear index); `-1` in unused slots.
    - `distance`: `float[G]`, the distance in cells from the robot cell to `nearest` (`inf` in
        unused slots).
    """

    labels: Int32[Array, "*spatial"]
    count: Int32[Array, ""]
    overflow: Bool[Array, ""]
    cell_overflow: Bool[Array, ""]
    valid: Bool[Array, " G"]
    size: Int32[Array, " G"]
    centroid: Float[Array, "G ndim"]
    nearest: Int32[Array, "G ndim"]
    distance: Float[Array, " G"]


# --------------------------------------------------------------------------------------------
# Eager input checks (thin wrappers; nothing here looks at every cell).


def _check_grid(cells, what: str = "occupancy cells") -> tuple[int, ...]:
    dtype = np.dtype(jnp.result_type(cells))
    if dtype == np.bool_ or not np.issubdtype(dtype, np.integer):
        raise TypeError(
            f"{what} must be an integer array of states FREE=0, OCCUPIED=100, UNKNOWN=-1 "
            f"(int8); got dtype {dtype}"
        )
    shape = tuple(np.shape(cells))
    if len(shape) not in (2, 3) or 0 in shape:
        raise ValueError(f"{what} must be a non-empty 2D or 3D array, got shape {shape}")
    if not isinstance(cells, jax.core.Tracer):
        # concrete cells hold only the three states (inside a caller's jit they are not
        # checked: see the module notes); raw map_server pixels are the usual mistake
        a = np.asarray(cells)
        bad = (a != FREE) & (a != OCCUPIED) & (a != UNKNOWN)
        if bad.any():
            values = np.unique(a[bad])[:8].tolist()
            raise ValueError(
                f"{what} hold values other than FREE=0, OCCUPIED=100, UNKNOWN=-1: {values} "
                f"({int(bad.sum())} cells); map them first (a ROS map_server image: "
                f"`frontiers.load_map_image` / `load_map_yaml`)"
            )
    return shape


def _check_mask(mask) -> tuple[int, ...]:
    dtype = np.dtype(jnp.result_type(mask))
    if dtype != np.bool_:
        raise TypeError(f"mask must be a bool array, got dtype {dtype}")
    shape = tuple(np.shape(mask))
    if len(shape) not in (2, 3) or 0 in shape:
        raise ValueError(f"mask must be a non-empty 2D or 3D array, got shape {shape}")
    return shape


def _check_capacities(max_groups: int, max_cells: int | None = None) -> None:
    if int(max_groups) < 1:
        raise ValueError(f"max_groups must be >= 1, got {max_groups}")
    if max_cells is not None and int(max_cells) < 1:
        raise ValueError(f"max_cells must be >= 1 or None, got {max_cells}")


def _check_connectivity(connectivity: int, ndim: int) -> None:
    if connectivity not in valid_neighbourhoods(ndim):
        raise ValueError(
            f"connectivity={connectivity} does not suit a {ndim}D grid; "
            f"use one of {valid_neighbourhoods(ndim)}"
        )


def _check_robot(robot, shape: tuple[int, ...]):
    """The robot cell as int32, checked eagerly when concrete; else also a traced error flag."""
    if isinstance(robot, (tuple, list)):  # a plain (row, col) from a user
        robot = np.asarray(robot)
    dtype = np.dtype(jnp.result_type(robot))
    if dtype == np.bool_ or not np.issubdtype(dtype, np.integer):
        raise TypeError(f"robot must be an integer cell index, got dtype {dtype}")
    if tuple(np.shape(robot)) != (len(shape),):
        raise ValueError(
            f"robot must be a cell index of shape ({len(shape)},) for a grid of shape {shape}, "
            f"got shape {tuple(np.shape(robot))}"
        )
    if not isinstance(robot, jax.core.Tracer):
        index = np.asarray(robot)
        if np.any(index < 0) or np.any(index >= np.asarray(shape)):
            raise ValueError(f"robot cell {index.tolist()} lies outside the grid of shape {shape}")
        return index.astype(np.int32), None
    robot = jnp.asarray(robot)
    outside = jnp.any((robot < 0) | (robot >= jnp.asarray(shape, robot.dtype)))
    return robot.astype(jnp.int32), outside


def _raise_if_outside(out, outside, shape: tuple[int, ...]):
    """Attach the traced robot bounds check to every output (so it cannot be optimised away)."""
    if outside is None:
        return out
    return eqx.error_if(out, outside, f"robot cell lies outside the grid of shape {shape}")


# --------------------------------------------------------------------------------------------
# Frontier mask by shifted copies.


def _shifted(padded: Array, offset, shape: tuple[int, ...]) -> Array:
    """The view of a 1-padded array shifted by `offset`: `out[i] = padded[i + offset + 1]`."""
    return padded[tuple(slice(1 + d, 1 + d + n) for d, n in zip(offset, shape, strict=True))]


def _dilate(a: Bool[Array, "*spatial"], offsets: np.ndarray) -> Bool[Array, "*spatial"]:
    """Cells with a set neighbour among `offsets`; cells beyond the edge count as unset."""
    padded = jnp.pad(a.astype(jnp.uint8), 1)
    out = jnp.zeros(a.shape, jnp.uint8)
    for offset in offsets:
        out = out | _shifted(padded, offset, a.shape)
    return out.astype(bool)


def _frontier_mask(cells: Int[Array, "*spatial"], spec: FrontierSpec) -> Bool[Array, "*spatial"]:
    free, unknown = cells == FREE, cells == UNKNOWN
    offsets = spec.offsets(cells.ndim)
    if spec.side == "free":
        return free & _dilate(unknown, offsets)
    return unknown & _dilate(free, offsets)


@functools.partial(jax.jit, static_argnames=("side", "neighbourhood"))
def _frontier_mask_jit(cells, side: str, neighbourhood: int):
    return _frontier_mask(cells, FrontierSpec(side=side, neighbourhood=neighbourhood))


def frontier_mask(
    cells: Int8[ArrayLike, "*spatial"], spec: FrontierSpec = FrontierSpec()
) -> Bool[Array, "*spatial"]:
    """The frontier cells of an occupancy grid, as `frontiers.definition` defines them.

    **Arguments:**

    - `cells`: `int8[H, W]` or `int8[D, H, W]` of states `FREE`, `OCCUPIED`, `UNKNOWN` (any
        integer dtype; values are not checked here, see `frontiers.grid.check_cells`).
    - `spec`: the options; `spec.side` and `spec.neighbourhood` are used.

    **Returns:** `bool[*spatial]`, true on frontier cells. Cells beyond the map edge are neither
    free nor unknown.
    """
    shape = _check_grid(cells)
    spec.check_ndim(len(shape))
    return _frontier_mask_jit(jnp.asarray(cells), spec.side, spec.neighbourhood)


# --------------------------------------------------------------------------------------------
# Bit packing along the last axis, and compaction of the set cells.


def _pack(mask: Bool[Array, "*spatial"]) -> Int[Array, "*lead words"]:
    """Pack a mask into uint32 words along its last axis (bit `j` of word `w` = cell `32w+j`)."""
    width = mask.shape[-1]
    words = -(-width // _WORD)
    pad = [(0, 0)] * (mask.ndim - 1) + [(0, words * _WORD - width)]
    bits = jnp.pad(mask, pad).reshape(mask.shape[:-1] + (words, _WORD)).astype(jnp.uint32)
    weights = jnp.arange(_WORD, dtype=jnp.uint32).reshape((1,) * mask.ndim + (_WORD,))
    return jnp.sum(bits << weights, axis=-1, dtype=jnp.uint32)


def _popcount(x: Array) -> Int32[Array, "..."]:
    return lax.population_count(x).astype(jnp.int32)


def _below(bit: Array) -> Array:
    """Word with the bits below `bit` set."""
    return (jnp.uint32(1) << bit.astype(jnp.uint32)) - jnp.uint32(1)


def _select_bit(word: Array, rank: Array) -> Int32[Array, "..."]:
    """Position of the `rank`-th set bit (from 0) of each `word`, by binary search."""
    pos = jnp.zeros(rank.shape, jnp.int32)
    for step in (16, 8, 4, 2, 1):
        low = _popcount(word & jnp.uint32((1 << step) - 1))
        up = rank >= low
        rank = jnp.where(up, rank - low, rank)
        word = jnp.where(up, word >> step, word)
        pos = jnp.where(up, pos + step, pos)
    return pos


def _shift_words(words: Array, lead_offset) -> Array:
    """`out[i] = words[i + lead_offset]` over the leading axes, zero beyond the grid."""
    pad = [(max(-d, 0), max(d, 0)) for d in lead_offset] + [(0, 0)]
    padded = jnp.pad(words, pad)
    index = tuple(
        slice(max(d, 0), max(d, 0) + n) for d, n in zip(lead_offset, words.shape[:-1], strict=True)
    )
    return padded[index]


def _dilate_words(words: Array, offsets: np.ndarray) -> Array:
    """`_dilate` on packed words; bits past the last column may come out set."""
    zero = jnp.zeros(words.shape[:-1] + (1,), jnp.uint32)
    before = jnp.concatenate([zero, words[..., :-1]], axis=-1)
    after = jnp.concatenate([words[..., 1:], zero], axis=-1)
    # bit j of by_dx[dx]: cell j + dx is set
    by_dx = {
        -1: (words << 1) | (before >> (_WORD - 1)),
        0: words,
        1: (words >> 1) | (after << (_WORD - 1)),
    }
    rows = {}
    for offset in offsets:
        rows.setdefault(tuple(int(d) for d in offset[:-1]), set()).add(int(offset[-1]))
    out = jnp.zeros_like(words)
    for lead, dxs in rows.items():
        row = functools.reduce(jnp.bitwise_or, [by_dx[dx] for dx in sorted(dxs)])
        out = out | _shift_words(row, lead)
    return out


def _frontier_words(cells: Int[Array, "*spatial"], spec: FrontierSpec) -> Array:
    """The frontier mask, packed (bits past the last column unset)."""
    free, unknown = _pack(cells == FREE), _pack(cells == UNKNOWN)
    offsets = spec.offsets(cells.ndim)
    if spec.side == "free":
        return free & _dilate_words(unknown, offsets)
    return unknown & _dilate_words(free, offsets)


_IN_BOUNDS = lax.GatherScatterMode.PROMISE_IN_BOUNDS


def _take(x: Array, index: Array) -> Array:
    """`x[index]` for a 1D `x` and indices known to be in bounds (no wrapping or clamping)."""
    dims = lax.GatherDimensionNumbers(
        offset_dims=(), collapsed_slice_dims=(0,), start_index_map=(0,)
    )
    return lax.gather(x, index[..., None], dims, slice_sizes=(1,), mode=_IN_BOUNDS)


def _take_rows(x: Array, index: Array) -> Array:
    """`x[index]` for a 2D `x`: whole rows, indices known to be in bounds."""
    dims = lax.GatherDimensionNumbers(
        offset_dims=(index.ndim,), collapsed_slice_dims=(0,), start_index_map=(0,)
    )
    return lax.gather(x, index[..., None], dims, slice_sizes=(1, x.shape[1]), mode=_IN_BOUNDS)


def _scatter_min(x: Array, index: Array, values: Array) -> Array:
    """`x.at[index].min(values)` for a 1D `x` and in-bounds indices."""
    dims = lax.ScatterDimensionNumbers(
        update_window_dims=(), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,)
    )
    return lax.scatter_min(x, index[..., None], values, dims, mode=_IN_BOUNDS)


class _Packed(eqx.Module):
    """A packed mask, as rows `(set, left set, right set, set cells before)` per word.

    Bit `j` of `table[w, 0]` is cell `32w + j` of the word's grid row, of `table[w, 1]` the cell
    left of it and of `table[w, 2]` the cell right of it (unset beyond the grid); `table[w, 3]`
    counts the set cells of all earlier words.
    """

    table: Array  # uint32[n_words, 4]
    total: Int32[Array, ""]
    shape: tuple[int, ...] = eqx.field(static=True)

    @property
    def row_words(self) -> int:
        return -(-self.shape[-1] // _WORD)


def _packed(mask: Bool[Array, "*spatial"]) -> _Packed:
    return _packed_words(_pack(mask), mask.shape)


def _packed_words(words: Array, shape: tuple[int, ...]) -> _Packed:
    zero = jnp.zeros(words.shape[:-1] + (1,), jnp.uint32)
    before = jnp.concatenate([zero, words[..., :-1]], axis=-1)
    after = jnp.concatenate([words[..., 1:], zero], axis=-1)
    left = (words << 1) | (before >> (_WORD - 1))
    right = (words >> 1) | (after << (_WORD - 1))
    count = _popcount(words.reshape(-1))
    upto = jnp.cumsum(count, dtype=jnp.int32)
    table = jnp.stack(
        [words.reshape(-1), left.reshape(-1), right.reshape(-1), (upto - count).astype(jnp.uint32)],
        axis=1,
    )
    return _Packed(table, upto[-1], shape)


class _Cells(eqx.Module):
    """The first `capacity` set cells of a mask, in raster order."""

    coords: Int32[Array, "ndim capacity"]
    linear: Int32[Array, " capacity"]  # linear index; n + slot beyond `total` (sorted, unique)
    valid: Bool[Array, " capacity"]
    word: Int32[Array, " capacity"]
    bit: Array  # uint32[capacity]


def _compact(packed: _Packed, capacity: int) -> _Cells:
    slot = jnp.arange(capacity, dtype=jnp.int32)
    count = _popcount(packed.table[:, 0])
    upto = packed.table[:, 3].astype(jnp.int32) + count
    # word of each slot = number of words whose running count ends at or before it
    marks = jnp.zeros(capacity, jnp.int32).at[upto].add(1, mode="drop")
    word = jnp.minimum(jnp.cumsum(marks, dtype=jnp.int32), packed.table.shape[0] - 1)
    row = _take_rows(packed.table, word)
    bit = _select_bit(row[:, 0], slot - row[:, 3].astype(jnp.int32))
    valid = slot < packed.total
    row_words = packed.row_words
    lead, col = word // row_words, (word % row_words) * _WORD + bit
    coords = [col]
    for n in reversed(packed.shape[:-1]):
        coords.append(lead % n)
        lead = lead // n
    coords = jnp.where(valid[None], jnp.stack(coords[::-1]), 0)
    linear = jnp.zeros(capacity, jnp.int32)
    for axis, n in enumerate(packed.shape):
        linear = linear * n + coords[axis]
    linear = jnp.where(valid, linear, math.prod(packed.shape) + slot)
    return _Cells(coords, linear, valid, word, bit.astype(jnp.uint32))


def _rank(packed: _Packed, coords: Int32[Array, " ndim"]):
    """Whether one (in-grid) cell is set, and its position among the set cells."""
    lead = jnp.zeros((), jnp.int32)
    for axis, n in enumerate(packed.shape[:-1]):
        lead = lead * n + coords[axis]
    row = packed.table[lead * packed.row_words + (coords[-1] >> 5)]
    bit = (coords[-1] & (_WORD - 1)).astype(jnp.uint32)
    is_set = ((row[0] >> bit) & jnp.uint32(1)) == 1
    return is_set, row[3].astype(jnp.int32) + _popcount(row[0] & _below(bit))


def _neighbours(packed: _Packed, cells: _Cells, offsets: list) -> tuple[Array, Array]:
    """Whether each cell's neighbour at each of `offsets` is set, and its list position.

    A neighbour row (an offset of the leading axes) costs one gather of packed rows; the column
    offsets `-1, 0, 1` are read from the same row's `left`, `set` and `right` words.

    **Returns:** `is_set` and `position`, lists over `offsets` of `[capacity]` arrays.
    """
    capacity = cells.valid.shape[0]
    lead_shape = packed.shape[:-1]
    leads = sorted({o[:-1] for o in offsets})
    strides = np.asarray([math.prod(lead_shape[a + 1 :]) for a in range(len(lead_shape))], int)
    slot = jnp.arange(capacity, dtype=jnp.int32)
    if len(leads) <= 3:  # 2D: one gather per row, each neighbour on its own (fast on CPU)
        per_lead = {lead: _neighbour_row(packed, cells, lead, strides, slot) for lead in leads}
        is_set, position = [], []
        for o in offsets:
            inside, row, here = per_lead[o[:-1]]
            centre = ((row[:, 0] >> cells.bit) & jnp.uint32(1)).astype(jnp.int32)
            position.append(here + {-1: -1, 0: 0, 1: centre}[o[-1]])
            bits = row[:, {-1: 1, 0: 0, 1: 2}[o[-1]]]
            is_set.append(inside & (((bits >> cells.bit) & jnp.uint32(1)) == 1))
        return [a & (p < capacity) for a, p in zip(is_set, position, strict=True)], position
    # 3D: all rows in one batched gather (much less to compile)
    step = np.asarray(leads, np.int32)
    moved = cells.coords[None, :-1] + jnp.asarray(step)[:, :, None]
    bounds = jnp.asarray(lead_shape, jnp.int32)[None, :, None]
    inside = cells.valid[None] & jnp.all((moved >= 0) & (moved < bounds), axis=1)
    shift = jnp.asarray((step @ strides) * packed.row_words, jnp.int32)[:, None]
    rows = _take_rows(packed.table, jnp.where(inside, cells.word[None] + shift, 0))
    ranked = rows[..., 3].astype(jnp.int32) + _popcount(rows[..., 0] & _below(cells.bit[None]))
    here = jnp.where(jnp.asarray([not any(lead) for lead in leads])[:, None], slot, ranked)
    lead = np.asarray([leads.index(o[:-1]) for o in offsets])
    dx = np.asarray([o[-1] for o in offsets])
    rows = rows[lead]  # [k, capacity, 4]
    bit = cells.bit[None]
    centre = ((rows[..., 0] >> bit) & jnp.uint32(1)).astype(jnp.int32)
    position = here[lead] + jnp.where(jnp.asarray(dx == 1)[:, None], centre, 0)
    position = position + jnp.asarray(np.minimum(dx, 0), jnp.int32)[:, None]
    column = jnp.take_along_axis(rows, jnp.asarray((1, 0, 2), jnp.int32)[dx + 1][:, None, None], 2)
    is_set = inside[lead] & (((column[..., 0] >> bit) & jnp.uint32(1)) == 1)
    return list(is_set & (position < capacity)), list(position)


def _neighbour_row(packed: _Packed, cells: _Cells, lead, strides, slot):
    """Inside-grid flags, packed rows and rank of the cell at offset `lead` (leading axes)."""
    inside = cells.valid
    for axis, d in enumerate(lead):
        if d:
            moved = cells.coords[axis] + d
            inside = inside & (moved >= 0) & (moved < packed.shape[axis])
    shift = int(np.dot(lead, strides)) * packed.row_words
    row = _take_rows(packed.table, jnp.where(inside, cells.word + shift, 0))
    if not any(lead):
        return inside, row, slot
    return inside, row, row[:, 3].astype(jnp.int32) + _popcount(row[:, 0] & _below(cells.bit))


def _neighbour_table(
    packed: _Packed, cells: _Cells, connectivity: int
) -> Int32[Array, "k capacity"]:
    """Positions of the neighbours each cell links to; the cell itself in unused columns.

    In 2D with 8-connectivity only a spanning subset of the links is kept (5 columns, not 8):
    a link to an earlier neighbour is dropped when another kept earlier neighbour touches it,
    which keeps the components (the rule of raster-scan labelling's decision tables).
    """
    ndim = len(packed.shape)
    offsets = [tuple(int(d) for d in o) for o in neighbour_offsets(connectivity, ndim)]
    is_set, position = _neighbours(packed, cells, offsets)
    slot = jnp.arange(cells.valid.shape[0], dtype=jnp.int32)
    if not (ndim == 2 and connectivity == 8):
        return jnp.where(jnp.stack(is_set), jnp.stack(position), slot[None])
    nb = {o: (is_set[i], position[i]) for i, o in enumerate(offsets)}

    def link(*choices):
        out = slot
        for condition, key in reversed(choices):
            out = jnp.where(condition, nb[key][1], out)
        return out

    n, nw, ne, w = (nb[key][0] for key in ((-1, 0), (-1, -1), (-1, 1), (0, -1)))
    e, sw, s, se = (nb[key][0] for key in ((0, 1), (1, -1), (1, 0), (1, 1)))
    return jnp.stack(
        [
            link((n, (-1, 0)), (w, (0, -1)), (nw, (-1, -1))),
            link((ne & ~n, (-1, 1))),
            link((s, (1, 0)), (se & ~e, (1, 1))),
            link((e & ~ne, (0, 1))),
            link((sw & ~w, (1, -1))),
        ]
    )


# --------------------------------------------------------------------------------------------
# Label propagation with hooking and pointer jumping.


def _rounds_per_check() -> int:
    # On accelerators a loop trip costs a host round-trip: do two rounds per check there.
    return 1 if jax.default_backend() == "cpu" else 2


def _union_find(neighbours: Int32[Array, "k capacity"]) -> Int32[Array, " capacity"]:
    """Root (smallest list position) of every cell's component.

    Invariant: `f[u] <= u` and `f[u]` lies in the component of `u`. A round takes the smallest
    grandparent `m[u]` over `u` and its neighbours, hooks the root of `u` to it (scatter-min),
    lowers `f[u]` to it and jumps `f = f[f]`. A round that changes nothing leaves a star of the
    components' smallest cells, so the loop stops there.
    """
    rounds = _rounds_per_check()

    def one_round(f):
        # The barrier keeps XLA from recomputing `grand` inside every neighbour gather.
        grand = lax.optimization_barrier(_take(f, f))
        if len(neighbours) > 8:  # one batched gather: much less to compile for 3D
            low = jnp.minimum(grand, _take(grand, neighbours).min(axis=0))
        else:  # column by column: faster on CPU
            low = functools.reduce(jnp.minimum, [_take(grand, c) for c in neighbours], grand)
        f = jnp.minimum(_scatter_min(f, f, low), low)
        return _take(f, f)

    def body(state):
        f, _ = state
        new = f
        for _ in range(rounds):
            new = one_round(new)
        return new, jnp.any(new != f)

    # Start from the smallest neighbour: each cell hooks to it at once.
    start = jnp.minimum(jnp.arange(neighbours.shape[1], dtype=jnp.int32), neighbours.min(axis=0))
    roots, _ = lax.while_loop(lambda state: state[1], body, (start, jnp.bool_(True)))
    return roots


# --------------------------------------------------------------------------------------------
# Capacity: a fixed one, or the smallest compiled bucket that holds every set cell.


def _buckets(size: int) -> list[int]:
    """Compiled capacities: the grid size, then quarters of it down to 4096 cells.

    Sizes are rounded up to multiples of 1024 (odd sizes make XLA's CPU loops much slower).
    """
    if size <= _SMALLEST_BUCKET:
        return [size]
    caps = [-(-size // 1024) * 1024]
    while caps[-1] // 4 >= _SMALLEST_BUCKET:
        caps.append(-(-caps[-1] // 4096) * 1024)
    return caps[::-1]


def _adaptive(branch, total: Int32[Array, ""], size: int, operands):
    """Run `branch(capacity, *operands)` with the smallest bucket capacity >= `total`."""
    caps = _buckets(size)
    if len(caps) == 1:
        return branch(caps[0], *operands)
    index = jnp.searchsorted(jnp.asarray(caps[:-1], jnp.int32), total, side="left")
    return lax.switch(index, [functools.partial(branch, cap) for cap in caps], *operands)


def _solve(branch, packed: _Packed, capacity: int | None, *operands):
    """`branch(capacity, packed, *operands)` at a fixed capacity or at the smallest bucket.

    `branch` must return the same shapes for every capacity. Under `jax.vmap` the bucket is the
    one the fullest grid of the batch needs (a `custom_vmap` rule), so `lax.switch` runs one
    branch for the batch instead of every branch for every grid.
    """
    size = math.prod(packed.shape)
    if capacity is not None:
        return branch(capacity, packed, *operands)

    @jax.custom_batching.custom_vmap
    def run(packed, *operands):
        return _adaptive(branch, packed.total, size, (packed, *operands))

    @run.def_vmap
    def run_batched(axis_size, in_batched, packed, *operands):
        in_axes = jax.tree.map(lambda batched: 0 if batched else None, tuple(in_batched))

        def batched_branch(capacity, *args):
            single = functools.partial(branch, capacity)
            return jax.vmap(single, in_axes=in_axes, axis_size=axis_size)(*args)

        out = _adaptive(batched_branch, jnp.max(packed.total), size, (packed, *operands))
        return out, jax.tree.map(lambda _: True, out)

    return run(packed, *operands)


# --------------------------------------------------------------------------------------------
# Branches: labelling at a given capacity, with capacity-free outputs.


def _scatter_image(cells: _Cells, values: Array, fill, shape: tuple[int, ...]) -> Array:
    size = math.prod(shape)
    image = jnp.full(size, fill, values.dtype)
    image = image.at[cells.linear].set(
        values, mode="drop", unique_indices=True, indices_are_sorted=True
    )
    return image.reshape(shape)


def _roots(capacity: int, packed: _Packed, connectivity: int):
    cells = _compact(packed, capacity)
    return cells, _union_find(_neighbour_table(packed, cells, connectivity))


def _label_branch(capacity: int, packed: _Packed, connectivity: int) -> Int32[Array, "*spatial"]:
    cells, roots = _roots(capacity, packed, connectivity)
    return _scatter_image(cells, cells.linear[roots], -1, packed.shape)


def _reach_branch(
    capacity: int, packed: _Packed, robot: Int32[Array, " ndim"], connectivity: int
) -> Bool[Array, "*spatial"]:
    cells, roots = _roots(capacity, packed, connectivity)
    robot_set, position = _rank(packed, robot)
    robot_set = robot_set & (position < capacity)
    robot_root = roots[jnp.clip(position, 0, capacity - 1)]
    member = cells.valid & robot_set & (roots == robot_root)
    return _scatter_image(cells, member, False, packed.shape)


def _groups_branch(
    capacity: int,
    packed: _Packed,
    robot: Int32[Array, " ndim"],
    connectivity: int,
    min_group_size: int,
    max_groups: int,
) -> FrontierGroups:
    cells, roots = _roots(capacity, packed, connectivity)
    slot = jnp.arange(capacity, dtype=jnp.int32)
    sizes = jnp.zeros(capacity, jnp.int32).at[roots].add(cells.valid.astype(jnp.int32))
    keep = cells.valid & (roots == slot) & (sizes >= min_group_size)
    rank = jnp.cumsum(keep, dtype=jnp.int32) - 1
    count = rank[-1] + 1
    group = jnp.where(cells.valid & keep[roots], rank[roots], -1)
    labels = _scatter_image(cells, group, -1, packed.shape)
    stats = _group_stats(cells, roots, group, keep, rank, robot, max_groups)
    return FrontierGroups(
        labels=labels,
        count=count,
        overflow=count > max_groups,
        cell_overflow=packed.total > capacity,
        **stats,
    )


def _group_stats(cells: _Cells, roots, group, keep, rank, robot, max_groups: int) -> dict:
    """Size, centroid and the cell nearest to the robot of the first `max_groups` groups."""
    capacity = group.shape[0]
    slot = jnp.arange(capacity, dtype=jnp.int32)
    index = jnp.where(group >= 0, group, max_groups)  # dropped beyond the slots
    size = jnp.zeros(max_groups, jnp.int32).at[index].add(1, mode="drop")
    valid = size > 0
    # Centroids: offsets from the group's first cell keep the float sums small.
    coords = cells.coords.T
    offsets = (coords - coords[roots]).astype(float)
    sums = jnp.zeros((max_groups, coords.shape[1]), float).at[index].add(offsets, mode="drop")
    first = (
        jnp.zeros_like(sums)
        .at[jnp.where(keep, rank, max_groups)]
        .set(coords.astype(float), mode="drop")
    )
    centroid = jnp.where(valid[:, None], first + sums / jnp.maximum(size, 1)[:, None], 0.0)
    # Nearest cell: the smallest squared distance, then the smallest list position.
    d2 = jnp.sum((coords - robot[None]) ** 2, axis=1, dtype=jnp.int32)
    best_d2 = jnp.full(max_groups, _INT32_MAX, jnp.int32).at[index].min(d2, mode="drop")
    is_best = d2 == best_d2[jnp.minimum(index, max_groups - 1)]
    best = (
        jnp.full(max_groups, capacity, jnp.int32)
        .at[index]
        .min(jnp.where(is_best, slot, capacity), mode="drop")
    )
    nearest = jnp.where(valid[:, None], coords[jnp.minimum(best, capacity - 1)], -1)
    distance = jnp.where(valid, jnp.sqrt(best_d2.astype(float)), jnp.inf)
    return dict(valid=valid, size=size, centroid=centroid, nearest=nearest, distance=distance)


@jax.jit
def _count_jit(words):
    return jnp.sum(_popcount(words))


def _capacity(words, shape: tuple[int, ...], max_cells: int | None) -> int | None:
    """The static capacity to compile, or `None` to pick a bucket on the device (`lax.switch`).

    `max_cells` if given. Else, for arrays on the CPU outside of tracing, the smallest bucket
    that holds every set cell, read back to the host: only that size compiles and runs, and XLA's
    CPU runtime executes the branches of a `lax.switch` markedly slower. On accelerators, and
    under `jit` or `vmap`, `None`: the read-back would stall the device queue.
    """
    size = math.prod(shape)
    if max_cells is not None:
        return min(int(max_cells), size)
    if isinstance(words, jax.core.Tracer):
        return None
    if any(device.platform != "cpu" for device in words.devices()):
        return None
    total = int(_count_jit(words))
    return next(cap for cap in _buckets(size) if cap >= total)


# --------------------------------------------------------------------------------------------
# Jitted cores. Each takes only the static options it uses, so that calls with other options
# (and `group_frontiers` and `detect_frontiers`) share compiled code.


@functools.partial(jax.jit, static_argnames=("side", "neighbourhood"))
def _frontier_words_jit(cells, side: str, neighbourhood: int):
    return _frontier_words(cells, FrontierSpec(side=side, neighbourhood=neighbourhood))


@jax.jit
def _free_words_jit(cells):
    return _pack(cells == FREE)


_pack_jit = jax.jit(_pack)


@functools.partial(jax.jit, static_argnames=("shape", "connectivity", "capacity"))
def _label_jit(words, shape, connectivity, capacity):
    branch = functools.partial(_label_branch, connectivity=connectivity)
    return _solve(branch, _packed_words(words, shape), capacity)


@functools.partial(jax.jit, static_argnames=("shape", "connectivity", "capacity"))
def _reach_jit(words, robot, shape, connectivity, capacity):
    branch = functools.partial(_reach_branch, connectivity=connectivity)
    return _solve(branch, _packed_words(words, shape), capacity, robot)


@functools.partial(
    jax.jit, static_argnames=("shape", "connectivity", "min_group_size", "max_groups", "capacity")
)
def _groups_jit(words, robot, shape, connectivity, min_group_size, max_groups, capacity):
    branch = functools.partial(
        _groups_branch,
        connectivity=connectivity,
        min_group_size=min_group_size,
        max_groups=max_groups,
    )
    return _solve(branch, _packed_words(words, shape), capacity, robot)


@functools.partial(jax.jit, static_argnames=("shape", "neighbourhood"))
def _restrict_jit(words, reach_words, shape, neighbourhood):
    """Frontier words restricted to the cells in or (with `neighbourhood`) next to `reach`."""
    if neighbourhood:
        reach_words = _dilate_words(reach_words, neighbour_offsets(neighbourhood, len(shape)))
    return words & reach_words


def _groups(words, robot, shape, spec: FrontierSpec, max_groups, capacity):
    return _groups_jit(
        words, robot, shape, spec.connectivity, int(spec.min_group_size), max_groups, capacity
    )


# --------------------------------------------------------------------------------------------
# Pipelines. On the CPU they run step by step (so that `_capacity` can read counts back); on an
# accelerator, or when traced, as one jitted program (no host round trip, one dispatch).


def _label_steps(mask, connectivity: int, max_cells):
    words = _pack_jit(mask)
    return _label_jit(words, mask.shape, connectivity, _capacity(words, mask.shape, max_cells))


def _reach_steps(cells, robot, options: tuple, max_cells):
    spec = FrontierSpec(*options)
    words = _free_words_jit(cells)
    capacity = _capacity(words, cells.shape, max_cells)
    return _reach_jit(words, robot, cells.shape, spec.connectivity, capacity)


def _group_steps(mask, robot, options: tuple, max_groups: int, max_cells):
    spec = FrontierSpec(*options)
    words = _pack_jit(mask)
    capacity = _capacity(words, mask.shape, max_cells)
    return _groups(words, robot, mask.shape, spec, max_groups, capacity)


def _detect_steps(cells, robot, options: tuple, max_groups: int, reachable: bool, max_cells):
    spec = FrontierSpec(*options)
    words = _frontier_words_jit(cells, spec.side, spec.neighbourhood)
    if reachable:
        reach = _reach_steps(cells, robot, options, max_cells)
        nearby = spec.neighbourhood if spec.side == "unknown" else 0
        words = _restrict_jit(words, _pack_jit(reach), cells.shape, nearby)
    capacity = _capacity(words, cells.shape, max_cells)
    return _groups(words, robot, cells.shape, spec, max_groups, capacity)


# Static options travel as plain tuples: cheap to hash and compare on every call.
_PROGRAMS = {
    steps: jax.jit(steps, static_argnames=names)
    for steps, names in [
        (_label_steps, ("connectivity", "max_cells")),
        (_reach_steps, ("options", "max_cells")),
        (_group_steps, ("options", "max_groups", "max_cells")),
        (_detect_steps, ("options", "max_groups", "reachable", "max_cells")),
    ]
}


def _options(spec: FrontierSpec) -> tuple:
    return (spec.side, spec.neighbourhood, spec.connectivity, int(spec.min_group_size))


def _run(steps, array, *args, **static):
    """`steps` eagerly for CPU arrays, else its one-program jitted form."""
    stepwise = not isinstance(array, jax.core.Tracer) and all(
        device.platform == "cpu" for device in array.devices()
    )
    return (steps if stepwise else _PROGRAMS[steps])(array, *args, **static)


# --------------------------------------------------------------------------------------------
# Public functions: eager checks, then the jitted cores.


def label_components(
    mask: Bool[ArrayLike, "*spatial"], connectivity: int, *, max_cells: int | None = None
) -> Int32[Array, "*spatial"]:
    """Connected-component labels of a mask, computed on the device.

    **Arguments:**

    - `mask`: `bool[H, W]` or `bool[D, H, W]`.
    - `connectivity`: 4 or 8 in 2D; 6, 18 or 26 in 3D.
    - `max_cells`: static capacity of the cell list; `None` (default) is always exact (see the
        module docstring). With a fixed capacity, set cells past the first `max_cells` in raster
        order are labelled `-1`.

    **Returns:** `int32[*spatial]`: each component's cells hold the linear (row-major) index of
    its first cell in raster order; `-1` outside the mask.
    """
    shape = _check_mask(mask)
    _check_connectivity(connectivity, len(shape))
    _check_capacities(1, max_cells)
    return _run(_label_steps, jnp.asarray(mask), connectivity=connectivity, max_cells=max_cells)


def reachable_free(
    cells: Int8[ArrayLike, "*spatial"],
    robot: Int[ArrayLike, " ndim"],
    spec: FrontierSpec = FrontierSpec(),
    *,
    max_cells: int | None = None,
) -> Bool[Array, "*spatial"]:
    """The connected component of free cells (under `spec.connectivity`) holding the robot.

    **Arguments:**

    - `cells`: `int8[*spatial]` occupancy grid.
    - `robot`: `int[ndim]`, the robot's cell index, row-major (`(row, col)` or `(z, row, col)`).
    - `spec`: the options; `spec.connectivity` is used.
    - `max_cells`: static capacity for the free cells, as in `label_components`.

    **Returns:** `bool[*spatial]`; all false if the robot cell is not free.
    """
    shape = _check_grid(cells)
    spec.check_ndim(len(shape))
    robot, outside = _check_robot(robot, shape)
    _check_capacities(1, max_cells)
    out = _run(_reach_steps, jnp.asarray(cells), robot, options=_options(spec), max_cells=max_cells)
    return _raise_if_outside(out, outside, shape)


def group_frontiers(
    mask: Bool[ArrayLike, "*spatial"],
    robot: Int[ArrayLike, " ndim"],
    spec: FrontierSpec = FrontierSpec(),
    *,
    max_groups: int = 1024,
    max_cells: int | None = None,
) -> FrontierGroups:
    """Group frontier cells into connected components and summarise each group.

    **Arguments:**

    - `mask`: `bool[*spatial]` frontier cells (e.g. from `frontier_mask`).
    - `robot`: `int[ndim]`, the robot's cell index, row-major.
    - `spec`: the options; `spec.connectivity` groups the cells and groups smaller than
        `spec.min_group_size` are dropped.
    - `max_groups`: static number of per-group slots.
    - `max_cells`: static capacity for the frontier cells, as in `label_components`.

    **Returns:** a `FrontierGroups`, groups in the order of their first cell in raster order.
    """
    shape = _check_mask(mask)
    spec.check_ndim(len(shape))
    robot, outside = _check_robot(robot, shape)
    _check_capacities(max_groups, max_cells)
    out = _run(
        _group_steps,
        jnp.asarray(mask),
        robot,
        options=_options(spec),
        max_groups=int(max_groups),
        max_cells=max_cells,
    )
    return _raise_if_outside(out, outside, shape)


def detect_frontiers(
    cells: Int8[ArrayLike, "*spatial"],
    robot: Int[ArrayLike, " ndim"],
    spec: FrontierSpec = FrontierSpec(),
    *,
    max_groups: int = 1024,
    reachable: bool = False,
    max_cells: int | None = None,
) -> FrontierGroups:
    """Frontier cells of a grid, grouped: `frontier_mask` then `group_frontiers`.

    **Arguments:**

    - `cells`: `int8[*spatial]` occupancy grid.
    - `robot`: `int[ndim]`, the robot's cell index, row-major.
    - `spec`: the frontier options.
    - `max_groups`: static number of per-group slots.
    - `reachable`: keep only the frontier a search through free space from the robot meets:
        for `side="free"` the frontier cells in `reachable_free`, for `side="unknown"` those with
        a neighbour (`spec.neighbourhood`) in it.
    - `max_cells`: static capacity for frontier (and free) cells, as in `label_components`.

    **Returns:** a `FrontierGroups`.
    """
    shape = _check_grid(cells)
    spec.check_ndim(len(shape))
    robot, outside = _check_robot(robot, shape)
    _check_capacities(max_groups, max_cells)
    out = _run(
        _detect_steps,
        jnp.asarray(cells),
        robot,
        options=_options(spec),
        max_groups=int(max_groups),
        reachable=bool(reachable),
        max_cells=max_cells,
    )
    return _raise_if_outside(out, outside, shape)
