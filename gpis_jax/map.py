"""The clustered GPIS map: overlapped local GPs on a spatial grid, with fixed capacities.

**Points.** The map stores at most `max_points` surface points (position, normal, value and
gradient noise variances, a `virtual` flag for virtual-wall points), one per *leaf voxel* of
side `leaf = cell / leaf_per_cell`, as GPisMap's octree keeps one point per leaf. A dense voxel
grid holds the index of the point in each voxel (`-1` if none): it is how new measurements find
the point they merge with, and how clusters find their training points. Points that arrive in
the same update and voxel are reduced to one (`insert_points`).

**Clusters.** The space is cut into cubic cells of side `cell` (GPisMap's cluster size).
The cluster of cell `c` trains one exact GP (`gpis_jax.gp.fit`, values and normals as gradient
observations) on the points inside the box *twice its size* centred on the cell, as GPisMap,
so that neighbouring clusters overlap by half a cell on each side; a point lies in the boxes
of 2 x 2 x 2 clusters and a query point in the boxes of the same 8, the ones whose centres are
within one cell of it (Chebyshev distance). A cluster holds at most `cluster_points`
training points, the ones nearest to its centre when its box holds more
(`GPISMap.cluster_overflow` counts such clusters). Clusters with points live in a pool of
`max_clusters` slots (`cluster_slot` maps a cell to its slot, `-1` for none), so memory grows
with the surface, not the volume; every pool slot is one vmapped `GPPosterior`.

**Updates.** Adding, merging or removing a point marks its 8 clusters dirty; `refit` refits
dirty clusters, `refit_batch` at a time (a gather of their training sets, a vmapped `fit`, a
scatter back into the pool), inside one `lax.while_loop` until none is dirty. So an update
costs the changed points plus their clusters: linear in the number of surface points touched.

**Queries.** A query point lies in the boxes of (up to) 8 clusters; `query_map` blends the
`blend` of them with the smallest posterior variance, with weights proportional to the inverse
variances (GPisMap takes the nearest cluster and falls back on the best two of three by
variance). Gradients blend with the same weights (the weights' own gradients are left out, as
in GPisMap). A point with no cluster reads the prior: mean `m`, variance `k(x, x)`, zero
gradients. Two stages keep the cost at `blend` full predictions a query rather than 8:
(1) the queries are sorted by their 2 x 2 x 2 cluster group and cut into blocks of
`query_block` queries of one group; a block gathers its 8 clusters once and scores each by the
variance its *value* observations alone give (`(d+1)²` times cheaper than the full variance
and an upper bound on it; `gpis_jax._cluster_gp.value_variance`), and each query keeps the
`blend` lowest; (2) the (query, cluster) pairs are sorted by cluster into blocks of one
cluster, predicted in full (mean, variance and both gradients) with matrix products, and
blended by their full variances.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from gpis_jax import fields
from gpis_jax._camera import lift
from gpis_jax._cluster_gp import (
    ClusterGP,
    from_posterior,
    predict_block,
    prior_at,
    value_variance,
)
from gpis_jax.kernels import Kernel

__all__ = [
    "ClassicField",
    "GPISMap",
    "LogField",
    "MapSample",
    "add_points",
    "create_map",
    "insert_points",
    "query_map",
    "refit",
    "remove_points",
]

_EMPTY = -1
_INT_MAX = np.iinfo(np.int32).max


class ClassicField(eqx.Module):
    """The classic GPisMap field for the map's clusters (`gpis_jax.fields.fit_classic`).

    Values 0 and the normals as gradients at the surface points, prior mean `bias`; the
    distance is the posterior mean. **Fields:** `bias` (GPisMap3: 0.2).
    """

    bias: Float[Array, ""]

    def __init__(self, bias: ArrayLike = fields.GPISMAP_BIAS):
        self.bias = jnp.asarray(bias, float)


class LogField(eqx.Module):
    """Log-GPIS for the map's clusters (`gpis_jax.fields.fit_log`): values 1 at the surface,
    `|d| = -ln(μ)/λ`, signed by the regressed normal field when `signed`.

    **Fields:** `lam` (λ; None: from the kernel), `max_distance` (None: `50/λ`), static
    `signed`.
    """

    lam: Float[Array, ""] | None = None
    max_distance: Float[Array, ""] | None = None
    signed: bool = eqx.field(static=True, default=True)


class GPISMap(eqx.Module):
    """The clustered GPIS map (module docstring). Build it with `create_map`.

    **Fields** (`N = max_points`, `C = max_clusters`, grids in cells / padded voxels):

    - `kernel`, `field`: the covariance and the GPIS formulation (`ClassicField`, `LogField`).
    - `origin` `float[3]`, `cell` `float[]`: the grid's lower corner and cell side (metres).
    - `points`, `normals` `float[N, 3]`; `noise`, `grad_noise` `float[N]` (variances);
      `valid`, `virtual` `bool[N]`; `voxel` `int32[N]` (flat index into `voxel_index`).
    - `voxel_index` `int32[Vx, Vy, Vz]`: point index per leaf voxel, padded by half a cell on
      every side so that every cluster box is an in-bounds window.
    - `cluster_slot` `int32[Cx, Cy, Cz]`, `slot_cell` `int32[C]`: cell to pool slot and back.
    - `clusters`: the fitted GPs (`ClusterGP`, a leading `C` axis), one per pool slot.
    - `dirty` `bool[Cx, Cy, Cz]`: clusters awaiting a refit (none after a public update).
    - `dropped` `int32[]`: points lost so far for want of a free point slot, for lying
      outside the grid or for a non-finite value or non-positive noise; `pool_overflow`
      `int32[]`: clusters that found no pool slot; `cluster_overflow` `int32[]`: refitted
      clusters whose box held more than `cluster_points` points (the farthest were left out).
    - static: `grid` (cells per axis), `leaf_per_cell` (even), `cluster_points`,
      `refit_batch`, `query_block`.
    """

    kernel: Kernel
    field: ClassicField | LogField
    origin: Float[Array, " 3"]
    cell: Float[Array, ""]
    points: Float[Array, "N 3"]
    normals: Float[Array, "N 3"]
    noise: Float[Array, " N"]
    grad_noise: Float[Array, " N"]
    valid: Bool[Array, " N"]
    virtual: Bool[Array, " N"]
    voxel: Int[Array, " N"]
    voxel_index: Int[Array, "Vx Vy Vz"]
    cluster_slot: Int[Array, "Cx Cy Cz"]
    slot_cell: Int[Array, " C"]
    clusters: ClusterGP
    dirty: Bool[Array, "Cx Cy Cz"]
    dropped: Int[Array, ""]
    pool_overflow: Int[Array, ""]
    cluster_overflow: Int[Array, ""]
    grid: tuple[int, int, int] = eqx.field(static=True)
    leaf_per_cell: int = eqx.field(static=True)
    cluster_points: int = eqx.field(static=True)
    refit_batch: int = eqx.field(static=True)
    query_block: int = eqx.field(static=True)

    @property
    def dtype(self):
        return self.points.dtype

    @property
    def leaf(self) -> Float[Array, ""]:
        return self.cell / self.leaf_per_cell

    @property
    def max_points(self) -> int:
        return self.points.shape[0]

    @property
    def max_clusters(self) -> int:
        return self.slot_cell.shape[0]

    @property
    def num_points(self) -> Int[Array, ""]:
        return jnp.sum(self.valid)

    @property
    def num_clusters(self) -> Int[Array, ""]:
        return jnp.sum(self.slot_cell >= 0)

    @property
    def upper(self) -> Float[Array, " 3"]:
        return self.origin + self.cell * jnp.asarray(self.grid, self.dtype)


class MapSample(NamedTuple):
    """The map's field at query points (a leading `Q` axis on every field).

    As `gpis_jax.fields.FieldSample` -- `distance` (signed, positive in free space),
    `unsigned`, `gradient` `(Q, 3)` (of the signed distance), `normal` `(Q, 3)` (outward,
    unit; for signed log-GPIS, on the surface itself where `μ ≥ 1` clamps the distance to 0
    and `FieldSample.normal` is 0, the regressed normal field `k*ᵀ K⁻¹ N`), `variance` (of the
    underlying GP),
    `distance_variance` -- plus `grad_variance`
    `(Q, 3)`, the gradient of the GP variance (the frontier score's ingredient), and
    `clusters` `int32[Q]`, how many clusters' boxes hold the query (0: the prior was returned).
    """

    distance: Float[Array, " Q"]
    unsigned: Float[Array, " Q"]
    gradient: Float[Array, "Q 3"]
    normal: Float[Array, "Q 3"]
    variance: Float[Array, " Q"]
    distance_variance: Float[Array, " Q"]
    grad_variance: Float[Array, "Q 3"]
    clusters: Int[Array, " Q"]


# --------------------------------------------------------------------------------------------
# Construction.


def _resolve_field(field, kernel, dtype):
    if isinstance(field, ClassicField):
        return ClassicField(jnp.asarray(field.bias, dtype))
    if isinstance(field, LogField):
        lam = fields.log_gpis_lambda(kernel) if field.lam is None else field.lam
        lam = jnp.asarray(lam, dtype)
        d_max = 50 / lam if field.max_distance is None else field.max_distance
        return LogField(lam, jnp.asarray(d_max, dtype), field.signed)
    raise TypeError(f"field must be a ClassicField or a LogField, got {type(field).__name__}")


def _empty_cluster(field, m: int, dtype) -> ClusterGP:
    """The prediction data of a cluster with no point (what `_fit_cluster` gives for one):
    everything 0 but the prior mean, so that it predicts the prior."""
    with_grad = isinstance(field, ClassicField)
    n = m * 4 if with_grad else m
    return ClusterGP(
        x=jnp.zeros((m, 3), dtype),
        alpha=jnp.zeros(n, dtype),
        k_inv=jnp.zeros((n, n), dtype),
        mean=jnp.asarray(field.bias if with_grad else 0, dtype),
        normal_weights=None if with_grad or not field.signed else jnp.zeros((n, 3), dtype),
        value_k_inv=jnp.zeros((m, m), dtype) if with_grad else None,
        with_grad=with_grad,
    )


def _fit_cluster(field, kernel, x, normals, noise, grad_noise, valid) -> ClusterGP:
    """One cluster's GP through `gpis_jax.fields`, reduced to its prediction data."""
    if isinstance(field, ClassicField):
        f = fields.fit_classic(
            kernel, x, normals, noise, valid, normal_noise=grad_noise, bias=field.bias
        )
        return from_posterior(f.posterior)
    f = fields.fit_log(
        kernel, x, noise, valid, normals=normals if field.signed else None,
        lam=field.lam, max_distance=field.max_distance,
    )
    return from_posterior(f.posterior, f.normal_weights)


def create_map(
    lower: Float[ArrayLike, " 3"],
    upper: Float[ArrayLike, " 3"],
    *,
    kernel: Kernel,
    field: eqx.Module,
    cell: float = 0.05,
    leaf_per_cell: int = 4,
    max_points: int = 65536,
    max_clusters: int = 2048,
    cluster_points: int = 32,
    refit_batch: int = 64,
    query_block: int = 64,
    dtype=None,
) -> GPISMap:
    """An empty clustered map over the box `[lower, upper]` (world frame, metres).

    **Arguments:**

    - `lower`, `upper`: the mapped box; it is rounded outwards to whole cells.
    - `kernel`: the GP covariance (e.g. `Matern32(scale=0.04)`, GPisMap's).
    - `field`: the GPIS formulation of every cluster, `ClassicField()` (GPisMap) or
        `LogField()` (log-GPIS).
    - `cell`: cluster cell side (GPisMap3: 0.05 m); `leaf_per_cell`: leaf voxels per cell side,
        even (GPisMap3: 4, leaf 0.0125 m).
    - `max_points`, `max_clusters`, `cluster_points`: fixed capacities (module docstring).
    - `refit_batch`: clusters refitted together; `query_block`: queries per block.
    - `dtype`: float32 or float64 (default: jax's default float).

    **Returns:** a `GPISMap` with no point.
    """
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    lower_np = np.asarray(lower, np.float64)
    upper_np = np.asarray(upper, np.float64)
    if lower_np.shape != (3,) or upper_np.shape != (3,) or not np.all(upper_np > lower_np) or (
            not np.all(np.isfinite(lower_np) & np.isfinite(upper_np))):
        raise ValueError(f"need finite lower < upper, both of shape (3,); got {lower_np}, "
                         f"{upper_np}")
    if not (np.isfinite(cell) and cell > 0 and leaf_per_cell >= 2 and leaf_per_cell % 2 == 0):
        raise ValueError(
            f"need a finite cell > 0 and an even leaf_per_cell >= 2, got {cell}, {leaf_per_cell}"
        )
    for name, value in (
        ("max_points", max_points),
        ("max_clusters", max_clusters),
        ("cluster_points", cluster_points),
        ("refit_batch", refit_batch),
        ("query_block", query_block),
    ):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    grid = tuple(int(g) for g in np.maximum(np.ceil((upper_np - lower_np) / cell - 1e-9), 1))
    r = leaf_per_cell
    voxels = tuple(g * r + r for g in grid)  # half a cell of padding on both sides
    if math.prod(voxels) >= _INT_MAX:
        raise ValueError(f"voxel grid {voxels} too large for int32 indices; use larger cells")
    field = _resolve_field(field, kernel, dtype)
    empty = _empty_cluster(field, cluster_points, dtype)
    pool = jax.tree.map(lambda a: jnp.broadcast_to(a, (max_clusters, *a.shape)), empty)
    zeros3 = jnp.zeros((max_points, 3), dtype)
    return GPISMap(
        kernel=kernel,
        field=field,
        origin=jnp.asarray(lower_np, dtype),
        cell=jnp.asarray(cell, dtype),
        points=zeros3,
        normals=zeros3,
        noise=jnp.ones(max_points, dtype),
        grad_noise=jnp.ones(max_points, dtype),
        valid=jnp.zeros(max_points, bool),
        virtual=jnp.zeros(max_points, bool),
        voxel=jnp.full(max_points, _EMPTY, jnp.int32),
        voxel_index=jnp.full(voxels, _EMPTY, jnp.int32),
        cluster_slot=jnp.full(grid, _EMPTY, jnp.int32),
        slot_cell=jnp.full(max_clusters, _EMPTY, jnp.int32),
        clusters=pool,
        dirty=jnp.zeros(grid, bool),
        dropped=jnp.zeros((), jnp.int32),
        pool_overflow=jnp.zeros((), jnp.int32),
        cluster_overflow=jnp.zeros((), jnp.int32),
        grid=grid,
        leaf_per_cell=r,
        cluster_points=int(cluster_points),
        refit_batch=int(refit_batch),
        query_block=int(query_block),
    )


# --------------------------------------------------------------------------------------------
# Indexing.


def _voxel_coords(m: GPISMap, x: Float[Array, "... 3"]) -> tuple[Int[Array, "... 3"], Array]:
    """Padded integer voxel coordinates of world points, and whether they lie in the grid."""
    r = m.leaf_per_cell
    g = jnp.floor((x - lift(m.origin, x)) / m.leaf).astype(jnp.int32) + r // 2
    hi = lift(jnp.asarray(m.voxel_index.shape, jnp.int32) - r // 2, g)
    inside = jnp.all((g >= r // 2) & (g < hi) & jnp.isfinite(x), axis=-1)
    return jnp.where(inside[..., None], g, 0), inside


def _flat(shape, coords: Int[Array, "... 3"]) -> Int[Array, "..."]:
    return (coords[..., 0] * shape[1] + coords[..., 1]) * shape[2] + coords[..., 2]


def _unflat(shape, index: Int[Array, "..."]) -> Int[Array, "... 3"]:
    i, rest = index // (shape[1] * shape[2]), index % (shape[1] * shape[2])
    return jnp.stack([i, rest // shape[2], rest % shape[2]], -1)


def _voxel_clusters(m: GPISMap, g: Int[Array, "... 3"]) -> tuple[Array, Array]:
    """The 8 clusters whose boxes hold padded voxel `g`: cells `(…, 8, 3)` and in-grid mask.

    Cluster `c`'s box spans padded voxels `[c r, c r + 2r)`, so `c ∈ {⌊g/r⌋ - 1, ⌊g/r⌋}`.
    """
    base = g // m.leaf_per_cell - 1
    corners = jnp.asarray(np.indices((2, 2, 2)).reshape(3, -1).T, jnp.int32)  # (8, 3)
    cells = base[..., None, :] + corners.reshape((1,) * (base.ndim - 1) + (8, 3))
    ok = jnp.all((cells >= 0) & (cells < lift(jnp.asarray(m.grid, jnp.int32), cells)), axis=-1)
    return jnp.where(ok[..., None], cells, 0), ok


def _mark_dirty(m: GPISMap, voxel_flat: Int[Array, " P"], changed: Bool[Array, " P"]):
    g = _unflat(m.voxel_index.shape, voxel_flat)
    cells, ok = _voxel_clusters(m, g)
    flat = _flat(m.grid, cells)
    size = math.prod(m.grid)
    flat = jnp.where(ok & changed[:, None], flat, size)  # out of bounds: dropped
    dirty = m.dirty.reshape(-1).at[flat.reshape(-1)].set(True, mode="drop")
    return dirty.reshape(m.grid)


# --------------------------------------------------------------------------------------------
# Point updates.


def _fuse(p_old, n_old, s_old, g_old, p_new, n_new, s_new, g_new, min_noise, min_grad_noise):
    """GPisMap's inverse-variance fusion of a mapped point with a new measurement of it.

    Position `(σ_new p_old + σ_old p_new)/(σ_old + σ_new)`; variance `σ_old σ_new/(σ_old +
    σ_new)` plus half the distance moved (so that disagreeing measurements do not grow
    overconfident), floored at `min_noise`; the normal is the weighted mean by the gradient
    noise, renormalised, and its variance fuses the same way.
    """
    total = s_old + s_new
    p = (s_new[:, None] * p_old + s_old[:, None] * p_new) / total[:, None]
    moved = 0.5 * jnp.linalg.norm(p - p_old, axis=-1)
    s = jnp.maximum(s_old * s_new / total + moved, min_noise)
    g_total = g_old + g_new
    n = g_new[:, None] * n_old + g_old[:, None] * n_new
    norm = jnp.linalg.norm(n, axis=-1, keepdims=True)
    n = jnp.where(norm > 0, n / jnp.where(norm > 0, norm, 1), n_new)
    g = jnp.maximum(g_old * g_new / g_total, min_grad_noise)
    return p, n, s, g


def insert_points(
    m: GPISMap,
    points: Float[ArrayLike, "P 3"],
    normals: Float[ArrayLike, "P 3"],
    noise: Float[ArrayLike, " P"],
    grad_noise: Float[ArrayLike, " P"],
    valid: Bool[ArrayLike, " P"],
    virtual: Bool[ArrayLike, " P"] | None = None,
    *,
    min_noise: ArrayLike = 1e-4,
    min_grad_noise: ArrayLike = 1e-3,
    min_move: ArrayLike = 1e-4,
    min_change: ArrayLike = 0.05,
) -> GPISMap:
    """Merge measured surface points into the map, without refitting (see `add_points`).

    Points in the same leaf voxel are first reduced to one (by scatter-min over the voxel grid,
    no sort): the real one nearest to the voxel centre (virtual points only where no real one
    is), with its own normal (a voxel's normals differ by its angle on curved surfaces, so a
    mean would not belong to the point kept). It then merges with the voxel's mapped point by
    `_fuse` (both real), replaces it (a real measurement over a virtual point, or virtual over
    virtual), leaves it (virtual over real), or takes a free point slot. Points outside the
    grid, points with a non-finite value, a normal shorter than 1/2 (a zero normal: no
    orientation) or a noise variance that is not positive, and points finding no free slot are
    counted in `dropped`. A fusion that would move
    the point by at most `min_move` (metres), turn its normal by at most `min_move / leaf`
    radians and change its noise variances by at most the fraction `min_change` is skipped:
    the point and its clusters stay as they are, so that re-observing a converged surface
    costs no refit. The clusters of every changed voxel are marked dirty.
    """
    dtype = m.dtype
    x = jnp.asarray(points, dtype)
    n = jnp.asarray(normals, dtype)
    s = jnp.asarray(noise, dtype)
    g = jnp.asarray(grad_noise, dtype)
    ok = jnp.asarray(valid, bool)
    virt = jnp.zeros(ok.shape, bool) if virtual is None else jnp.asarray(virtual, bool)
    if x.ndim != 2 or x.shape[1] != 3 or n.shape != x.shape:
        raise ValueError(f"points and normals must have shape (P, 3), got {x.shape}, {n.shape}")
    p_count = x.shape[0]
    for name, a in (("noise", s), ("grad_noise", g), ("valid", ok), ("virtual", virt)):
        if a.shape != (p_count,):
            raise ValueError(f"{name} must have shape ({p_count},), got {a.shape}")
    finite = jnp.all(jnp.isfinite(x) & jnp.isfinite(n), -1) & jnp.isfinite(s) & jnp.isfinite(g)
    # a zero (or nearly zero) normal is no surface orientation: the fit would read it as a
    # vanishing gradient of the field
    oriented = jnp.sum(n * n, -1) > 0.25
    usable = finite & oriented & (s > 0) & (g > 0)
    coords, inside = _voxel_coords(m, x)
    outside = ok & ~(usable & inside)  # counted in `dropped`, not lost silently
    ok = ok & usable & inside
    size = m.voxel_index.size
    key = jnp.where(ok, _flat(m.voxel_index.shape, coords), size)  # size: dropped by scatters
    # Priority inside a voxel: real before virtual, then nearest to the voxel centre; ties to
    # the lowest index. Scatter-min over the voxel grid (no sort: linear in the points).
    centre = (coords - m.leaf_per_cell // 2 + 0.5).astype(dtype) * m.leaf + lift(m.origin, x)
    prio = jnp.sum((x - centre) ** 2, -1) / (m.leaf * m.leaf) + virt.astype(dtype)  # < 2
    best = jnp.full(size, jnp.inf, dtype).at[key].min(prio, mode="drop")
    cand = ok & (prio == best[jnp.minimum(key, size - 1)])
    index = jnp.arange(p_count, dtype=jnp.int32)
    first = jnp.full(size, p_count, jnp.int32).at[jnp.where(cand, key, size)].min(
        index, mode="drop"
    )
    r_ok = cand & (first[jnp.minimum(key, size - 1)] == index)
    r_key = jnp.where(r_ok, key, 0)
    r_x, r_n = x, n
    r_s, r_g, r_virt = s, g, virt

    flat_index = m.voxel_index.reshape(-1)
    existing = jnp.where(r_ok, flat_index[r_key], _EMPTY)
    has = existing >= 0
    e = jnp.where(has, existing, 0)
    e_virt = m.virtual[e]
    fuse = r_ok & has & ~r_virt & ~e_virt
    replace = r_ok & has & e_virt
    fx, fn, fs, fg = _fuse(
        m.points[e], m.normals[e], m.noise[e], m.grad_noise[e], r_x, r_n, r_s, r_g,
        jnp.asarray(min_noise, dtype), jnp.asarray(min_grad_noise, dtype),
    )
    turned = 1 - jnp.sum(fn * m.normals[e], -1)  # ≈ angle² / 2
    limit = jnp.asarray(min_move, dtype) / m.leaf
    change = jnp.asarray(min_change, dtype)
    significant = (
        (jnp.linalg.norm(fx - m.points[e], axis=-1) > jnp.asarray(min_move, dtype))
        | (turned > 0.5 * limit * limit)
        | (jnp.abs(fs - m.noise[e]) > change * m.noise[e])
        | (jnp.abs(fg - m.grad_noise[e]) > change * m.grad_noise[e])
    )
    fuse = fuse & significant
    new_x = jnp.where(fuse[:, None], fx, r_x)
    new_n = jnp.where(fuse[:, None], fn, r_n)
    new_s = jnp.where(fuse, fs, r_s)
    new_g = jnp.where(fuse, fg, r_g)
    # Fresh voxels take free slots, in index order.
    fresh = r_ok & ~has
    n_slots = min(p_count, m.max_points)
    (free,) = jnp.nonzero(~m.valid, size=n_slots, fill_value=m.max_points)
    free = free.astype(jnp.int32)
    rank = jnp.cumsum(fresh, dtype=jnp.int32) - 1
    slot = jnp.where(fresh & (rank < n_slots), free[jnp.clip(rank, 0, n_slots - 1)], m.max_points)
    placed = fresh & (slot < m.max_points)
    target = jnp.where(fuse | replace, e, jnp.where(placed, slot, m.max_points))
    write = fuse | replace | placed

    def put(a, value):
        return a.at[target].set(value, mode="drop")

    voxel_of = jnp.where(placed, r_key, m.voxel_index.size)
    m = eqx.tree_at(
        lambda t: (
            t.points, t.normals, t.noise, t.grad_noise, t.valid, t.virtual, t.voxel,
            t.voxel_index, t.dropped,
        ),
        m,
        (
            put(m.points, new_x),
            put(m.normals, new_n),
            put(m.noise, new_s),
            put(m.grad_noise, new_g),
            put(m.valid, jnp.ones_like(write)),
            put(m.virtual, r_virt),
            put(m.voxel, r_key),
            flat_index.at[voxel_of].set(slot, mode="drop").reshape(m.voxel_index.shape),
            m.dropped + jnp.sum(outside | fresh & ~placed, dtype=jnp.int32),
        ),
    )
    dirty = _mark_dirty(m, jnp.where(write, r_key, 0), write)
    return eqx.tree_at(lambda t: t.dirty, m, dirty)


def _remove(m: GPISMap, remove: Bool[Array, " N"]) -> GPISMap:
    """Drop the points flagged in `remove` (and valid) and mark their clusters dirty."""
    gone = remove & m.valid
    index = jnp.where(gone, m.voxel, m.voxel_index.size)
    voxel_index = m.voxel_index.reshape(-1).at[index].set(_EMPTY, mode="drop")
    m = eqx.tree_at(
        lambda t: (t.valid, t.voxel, t.voxel_index),
        m,
        (
            m.valid & ~gone,
            jnp.where(gone, _EMPTY, m.voxel),
            voxel_index.reshape(m.voxel_index.shape),
        ),
    )
    dirty = _mark_dirty(m, jnp.where(gone, index, 0), gone)
    return eqx.tree_at(lambda t: t.dirty, m, dirty)


# --------------------------------------------------------------------------------------------
# Cluster refits.


def _window_order(r: int) -> np.ndarray:
    """Voxels of a `(2r)³` cluster box, nearest to its centre first (ties in raster order)."""
    c = np.indices((2 * r,) * 3).reshape(3, -1).T + 0.5 - r
    d = np.sum(c * c, axis=1)
    return np.argsort(d, kind="stable")


def _training_sets(m: GPISMap, cells: Int[Array, " T"], use: Bool[Array, " T"]):
    """Point indices `(T, M)`, their mask and the in-box point counts of clusters `cells`."""
    r = m.leaf_per_cell
    cc = _unflat(m.grid, cells)
    order = jnp.asarray(_window_order(r))

    def window(c):
        w = lax.dynamic_slice(m.voxel_index, c * r, (2 * r, 2 * r, 2 * r))
        return w.reshape(-1)[order]

    ids = jax.vmap(window)(cc)  # (T, 8r³)
    ok = (ids >= 0) & use[:, None]
    count = jnp.sum(ok, axis=1, dtype=jnp.int32)
    length = ids.shape[1]
    score = jnp.where(ok, length - jnp.arange(length, dtype=jnp.int32), 0)
    top, pos = lax.top_k(score, m.cluster_points)
    chosen = jnp.take_along_axis(ids, pos, axis=1)
    return jnp.where(top > 0, chosen, 0), top > 0, count


def _fit_clusters(m: GPISMap, pid: Int[Array, "T M"], ok: Bool[Array, "T M"]) -> ClusterGP:
    def one(p, v):
        return _fit_cluster(
            m.field, m.kernel, m.points[p], m.normals[p], m.noise[p], m.grad_noise[p], v
        )

    return jax.vmap(one)(pid, ok)


def _refit_batch(m: GPISMap) -> GPISMap:
    t = m.refit_batch
    n_cells = math.prod(m.grid)
    dirty = m.dirty.reshape(-1)
    (cells,) = jnp.nonzero(dirty, size=t, fill_value=0)
    cells = cells.astype(jnp.int32)
    use = jnp.arange(t) < jnp.sum(dirty, dtype=jnp.int32)
    pid, ok, count = _training_sets(m, cells, use)
    post = _fit_clusters(m, pid, ok)
    # Slots: release emptied clusters, then give fresh ones the lowest free slots.
    slot_flat = m.cluster_slot.reshape(-1)
    current = jnp.where(use, slot_flat[cells], _EMPTY)
    release = use & (count == 0) & (current >= 0)
    slot_cell = m.slot_cell.at[jnp.where(release, current, m.max_clusters)].set(
        _EMPTY, mode="drop"
    )
    need = use & (count > 0) & (current < 0)
    (free,) = jnp.nonzero(slot_cell < 0, size=t, fill_value=m.max_clusters)
    free = free.astype(jnp.int32)
    rank = jnp.cumsum(need, dtype=jnp.int32) - 1
    fresh = jnp.where(need, free[jnp.clip(rank, 0, t - 1)], m.max_clusters)
    keep = use & (count > 0) & (current >= 0)
    slot = jnp.where(keep, current, jnp.where(need & (fresh < m.max_clusters), fresh, _EMPTY))
    target = jnp.where(slot >= 0, slot, m.max_clusters)
    pool = jax.tree.map(lambda a, b: a.at[target].set(b, mode="drop"), m.clusters, post)
    slot_cell = slot_cell.at[target].set(cells, mode="drop")
    cell_target = jnp.where(use, cells, n_cells)
    slot_flat = slot_flat.at[cell_target].set(slot, mode="drop")
    return eqx.tree_at(
        lambda s: (
            s.clusters, s.slot_cell, s.cluster_slot, s.dirty, s.pool_overflow,
            s.cluster_overflow,
        ),
        m,
        (
            pool,
            slot_cell,
            slot_flat.reshape(m.grid),
            dirty.at[cell_target].set(False, mode="drop").reshape(m.grid),
            m.pool_overflow + jnp.sum(need & (slot < 0), dtype=jnp.int32),
            m.cluster_overflow + jnp.sum(use & (count > m.cluster_points), dtype=jnp.int32),
        ),
    )


def refit(m: GPISMap) -> GPISMap:
    """Refit every dirty cluster, `refit_batch` at a time, until none is dirty."""
    return lax.while_loop(lambda s: jnp.any(s.dirty), _refit_batch, m)


@eqx.filter_jit
def add_points(
    m: GPISMap,
    points: Float[ArrayLike, "P 3"],
    normals: Float[ArrayLike, "P 3"],
    noise: Float[ArrayLike, " P"],
    grad_noise: Float[ArrayLike, " P"],
    valid: Bool[ArrayLike, " P"] | None = None,
    virtual: Bool[ArrayLike, " P"] | None = None,
) -> GPISMap:
    """`insert_points` then `refit`: surface points with outward unit normals and their noise
    variances (value and gradient) merged into the map, touched clusters refitted."""
    valid = jnp.ones(jnp.shape(points)[0], bool) if valid is None else valid
    return refit(insert_points(m, points, normals, noise, grad_noise, valid, virtual))


@eqx.filter_jit
def remove_points(m: GPISMap, remove: Bool[ArrayLike, " N"]) -> GPISMap:
    """Remove the mapped points flagged in `remove` (`bool[max_points]`) and refit."""
    remove = jnp.asarray(remove, bool)
    if remove.shape != m.valid.shape:
        raise ValueError(f"remove must have shape {m.valid.shape}, got {remove.shape}")
    return refit(_remove(m, remove))


# --------------------------------------------------------------------------------------------
# Queries.


def _group_keys(m: GPISMap, x: Float[Array, "Q 3"]) -> tuple[Int[Array, " Q"], Int[Array, "Q 3"]]:
    """Each query's 2x2x2 cluster group (its lower corner cell) as a flat key; outside: max."""
    rel = (x - lift(m.origin, x)) / m.cell
    corner = jnp.floor(rel + 0.5).astype(jnp.int32) - 1
    grid = lift(jnp.asarray(m.grid, jnp.int32), corner)
    inside = jnp.all((corner >= -1) & (corner < grid) & jnp.isfinite(x), axis=-1)
    corner = jnp.where(inside[:, None], corner, 0)
    shape = tuple(g + 1 for g in m.grid)
    return jnp.where(inside, _flat(shape, corner + 1), _INT_MAX), corner


def _block_layout(keys: Int[Array, " Q"], block: int, n_blocks: int):
    """Sort queries by key into blocks of `block` that never mix keys.

    Returns the sort order, each sorted query's (block, lane), the key of every block and the
    number of blocks used.
    """
    q = keys.shape[0]
    order = jnp.argsort(keys, stable=True).astype(jnp.int32)
    skeys = keys[order]
    start = jnp.concatenate([jnp.ones(1, bool), skeys[1:] != skeys[:-1]])
    pos = jnp.arange(q, dtype=jnp.int32)
    run_start = lax.cummax(jnp.where(start, pos, 0))
    rank = pos - run_start
    # Blocks before each query's run: a new block at every run start and every `block` queries.
    new_block = start | (rank % block == 0)
    blk = jnp.cumsum(new_block, dtype=jnp.int32) - 1
    lane = rank % block
    block_key = jnp.full(n_blocks, _INT_MAX, jnp.int32).at[blk].set(skeys, mode="drop")
    return order, blk, lane, block_key, blk[-1] + 1


def _quarter_octave(n: int) -> int:
    """The smallest of 1, 2, 3 and `m · 2^k` (m = 4, 5, 6, 7) that is at least `n`."""
    if n <= 4:
        return max(n, 1)
    k = max(n.bit_length() - 3, 0)
    return next(m << k for m in (4, 5, 6, 7, 8) if m << k >= n)


def _count_blocks(keys: Int[Array, " Q"], block: int) -> Int[Array, ""]:
    """Blocks of `block` that `_block_layout` makes of `keys` (runs of one key, cut every
    `block`)."""
    skeys = jnp.sort(keys)
    start = jnp.concatenate([jnp.ones(1, bool), skeys[1:] != skeys[:-1]])
    pos = jnp.arange(keys.shape[0], dtype=jnp.int32)
    rank = pos - lax.cummax(jnp.where(start, pos, 0))
    return jnp.sum(start | (rank % block == 0), dtype=jnp.int32)


@eqx.filter_jit
def _blocks_needed(m: GPISMap, x: Float[Array, "Q 3"]) -> Int[Array, ""]:
    """Blocks the queries need, counted on the device (only this scalar goes to the host)."""
    keys, _ = _group_keys(m, x)
    return _count_blocks(keys, m.query_block)


def _select_block(m: GPISMap, key, xb: Float[Array, "B 3"], blend: int):
    """Stage 1 of a query: of the 8 clusters of one group, the `blend` with the lowest value
    variance (`gpis_jax._cluster_gp.value_variance`) per query of a block.

    **Returns:** pool slots `(B, blend)`, whether each holds a cluster with data `(B, blend)`,
    and how many of the 8 clusters have data.
    """
    shape = tuple(g + 1 for g in m.grid)
    corner = _unflat(shape, jnp.minimum(key, math.prod(shape) - 1)) - 1
    corners = jnp.asarray(np.indices((2, 2, 2)).reshape(3, -1).T, jnp.int32)
    cells = corner[None, :] + corners
    in_grid = jnp.all((cells >= 0) & (cells < jnp.asarray(m.grid, jnp.int32)[None, :]), -1)
    slot = m.cluster_slot[tuple(jnp.where(in_grid[:, None], cells, 0).T)]
    have = in_grid & (slot >= 0) & (key < _INT_MAX)
    gathered = jax.tree.map(lambda a: a[jnp.where(have, slot, 0)], m.clusters)
    prior = prior_at(m.kernel, xb)[:, 0]
    var = jax.vmap(lambda c: value_variance(m.kernel, c, xb, prior))(gathered)  # (8, B)
    var = jnp.where(have[:, None], var, jnp.inf).T
    _, idx = lax.top_k(-var, blend)  # ties: the lower corner index, as a stable sort
    ok = jnp.isfinite(jnp.take_along_axis(var, idx, 1))
    count = jnp.broadcast_to(jnp.sum(have, dtype=jnp.int32), (xb.shape[0],))
    return slot[idx], ok, count


def _unit(v: Array) -> Array:
    """Rows of `v` normalised, 0 where a row is 0 (finite gradients: double `where`)."""
    n2 = jnp.sum(v * v, -1, keepdims=True)
    ok = n2 > 0
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1)), 0)


def _to_sample(field, mean, var, grad_mean, grad_var, normal, clusters) -> MapSample:
    """GP quantities to distances, as `gpis_jax.fields` reads its two fields (but for the
    log-GPIS normal on the surface itself, see below)."""
    if isinstance(field, ClassicField):
        return MapSample(
            mean, jnp.abs(mean), grad_mean, _unit(grad_mean), var, var, grad_var, clusters
        )
    lam, d_max = field.lam, field.max_distance
    floor = jnp.exp(-lam * d_max)
    inside = (mean > floor) & (mean < 1)
    mu = jnp.clip(mean, floor, 1)
    unsigned = -jnp.log(mu) / lam
    grad = jnp.where(inside[:, None], -grad_mean / (lam * mu)[:, None], 0)
    if field.signed:
        sign = jnp.where(jnp.sum(grad * normal, -1) < 0, -1, 1).astype(mean.dtype)
    else:
        sign = jnp.ones_like(mean)
    gradient = sign[:, None] * grad
    # The normal is the direction of growing distance; on the surface itself, where μ ≥ 1
    # clamps the distance (μ peaks there, so ∇μ has no direction), the regressed normal field.
    at_surface = (~inside)[:, None] & (mean >= 1)[:, None]
    surface_normal = normal if field.signed else jnp.zeros_like(grad)
    normal = _unit(jnp.where(at_surface, surface_normal, gradient))
    return MapSample(
        sign * unsigned, unsigned, gradient, normal, var, var / (lam * mu) ** 2, grad_var,
        clusters,
    )


def _blend(m: GPISMap, pred, have, x: Float[Array, "Q 3"], count) -> MapSample:
    """Blend each query's chosen clusters (axis 1 of `pred` and `have`) by inverse variance."""
    dtype = m.dtype
    var = jnp.where(have, pred.var, jnp.inf)  # (Q, blend)
    tiny = jnp.sqrt(jnp.finfo(dtype).tiny)
    w = jnp.where(have, 1 / jnp.maximum(jnp.where(have, var, 1), tiny), 0)
    total = jnp.sum(w, 1, keepdims=True)
    any_ = total[:, 0] > 0
    w = w / jnp.where(any_[:, None], total, 1)

    def mix(a):
        return jnp.sum(w.reshape(w.shape + (1,) * (a.ndim - 2)) * a, 1)

    prior_mean, prior_var = _prior(m, x)
    mean = jnp.where(any_, mix(pred.mean), prior_mean)
    v = jnp.where(any_, mix(jnp.where(have, pred.var, 0)), prior_var)
    gm = jnp.where(any_[:, None], mix(pred.grad_mean), 0)
    gv = jnp.where(any_[:, None], mix(pred.grad_var), 0)
    normal = None if pred.normal is None else jnp.where(any_[:, None], mix(pred.normal), 0)
    return _to_sample(m.field, mean, v, gm, gv, normal, count)


def _prior(m: GPISMap, x):
    mean = m.clusters.mean[0]
    var = jax.vmap(lambda xq: m.kernel.evaluate(xq, xq))(x)
    return jnp.broadcast_to(mean, var.shape), var


@eqx.filter_jit
def _select(m: GPISMap, x, blend: int, n_blocks: int, chunk: int):
    """Stage 1 over all queries: sorted by group into blocks, each query's chosen pool slots.

    **Returns:** the sort `order`, the pair keys `(Q·blend,)` (a slot, or `_INT_MAX` where no
    cluster was chosen; in sorted query order), the clusters with data per sorted query, the
    blocks used and the blocks the pairs need in stage 2 (one scalar for the host)."""
    b = m.query_block
    keys, _ = _group_keys(m, x)
    order, blk, lane, block_key, used = _block_layout(keys, b, n_blocks)
    xb = jnp.zeros((n_blocks, b, 3), x.dtype).at[blk, lane].set(x[order], mode="drop")
    slot, ok, count = lax.map(
        lambda a: _select_block(m, a[0], a[1], blend), (block_key, xb), batch_size=chunk
    )
    pair_key = jnp.where(ok[blk, lane], slot[blk, lane], _INT_MAX).reshape(-1)
    return order, pair_key, count[blk, lane], used, _count_blocks(pair_key, b)


@eqx.filter_jit
def _predict_pairs(m: GPISMap, x, selected, blend: int, n_blocks: int, n_pair_blocks: int,
                   chunk: int) -> MapSample:
    """Stage 2: the full posterior of every (query, chosen cluster) pair, the pairs sorted by
    cluster into blocks of one cluster each, then blended and put back in query order."""
    order, pair_key, count, used, _ = selected
    q, b = x.shape[0], m.query_block
    xs = x[order]
    p = q * blend
    porder, pblk, plane, pblock_key, pused = _block_layout(pair_key, b, n_pair_blocks)
    xb = jnp.zeros((n_pair_blocks, b, 3), x.dtype).at[pblk, plane].set(
        jnp.repeat(xs, blend, axis=0)[porder], mode="drop"
    )

    def per_block(args):
        key, xq = args
        c = jax.tree.map(lambda a: a[jnp.minimum(key, m.max_clusters - 1)], m.clusters)
        return predict_block(m.kernel, c, xq)

    pred = lax.map(per_block, (pblock_key, xb), batch_size=chunk)
    back = jnp.zeros(p, jnp.int32).at[porder].set(jnp.arange(p, dtype=jnp.int32))
    pred = jax.tree.map(lambda a: a[pblk, plane][back].reshape(q, blend, *a.shape[2:]), pred)
    have = (pair_key < _INT_MAX).reshape(q, blend)
    out = _blend(m, pred, have, xs, count)
    inverse = jnp.zeros(q, jnp.int32).at[order].set(jnp.arange(q, dtype=jnp.int32))
    out = jax.tree.map(lambda a: a[inverse], out)
    return eqx.error_if(
        out, (used > n_blocks) | (pused > n_pair_blocks),
        "gpis_jax.map.query_map: max_blocks is too small for these queries (their 2x2x2 "
        "cluster groups need more blocks); leave it None",
    )


def _whole(n_blocks: int, chunk: int) -> tuple[int, int]:
    """`(blocks, chunk)` with the blocks a whole number of chunks: `lax.map` would compile a
    second program for a remainder."""
    chunk = max(1, min(int(chunk), int(n_blocks)))
    return -(-int(n_blocks) // chunk) * chunk, chunk


def query_map(
    m: GPISMap,
    x: Float[ArrayLike, "Q 3"],
    *,
    blend: int = 2,
    max_blocks: int | None = None,
    chunk: int | None = None,
) -> MapSample:
    """The map's field at query points (module docstring).

    **Arguments:**

    - `m`: the map; `x`: `float[Q, 3]` world points.
    - `blend`: static, how many of the clusters holding a query to blend (1 to 8): those with
        the lowest value variance (module docstring).
    - `max_blocks`: static number of the first stage's query blocks. By default it is counted
        exactly on the host when `x` is concrete (rounded up to the next of 4, 5, 6, 7 times a
        power of two, so few sizes compile and at most a quarter of the blocks is padding),
        and under `jit` the safe bound `⌈Q / query_block⌉ + min(Q, groups)`; the second
        stage's blocks are counted the same way (bound `⌈Q·blend / query_block⌉ +
        min(Q·blend, max_clusters + 1)`). Too small a value raises a run-time error rather
        than returning wrong values.
    - `chunk`: first-stage blocks evaluated together (memory: `chunk · 8` gathered cluster
        GPs; the second stage takes `8 · chunk` blocks of one cluster). By default 128 on the
        CPU and 512 on accelerators, where each `lax.map` step costs a few kernel launches.

    **Returns:** a `MapSample`: signed distance, gradient, normal, variances and the gradient
    of the variance at every query. Queries outside every cluster (or non-finite) read the
    prior: distance `bias` (classic) or `max_distance` (log), variance `k(x, x)`.
    """
    x = jnp.asarray(x, m.dtype)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"query points must have shape (Q, 3), got {x.shape}")
    if not 1 <= blend <= 8:
        raise ValueError(f"blend must be between 1 and 8, got {blend}")
    q = x.shape[0]
    if q == 0:
        z, z3 = jnp.zeros((0,), m.dtype), jnp.zeros((0, 3), m.dtype)
        return MapSample(z, z, z3, z3, z, z, z3, jnp.zeros((0,), jnp.int32))
    traced = isinstance(x, jax.core.Tracer) or isinstance(m.cell, jax.core.Tracer)
    if max_blocks is None:
        groups = math.prod(g + 1 for g in m.grid) + 1
        bound = -(-q // m.query_block) + min(q, groups)
        if traced:
            max_blocks = bound
        else:
            need = int(_blocks_needed(m, x))
            max_blocks = min(_quarter_octave(need), bound)
    if chunk is None:
        chunk = 128 if jax.default_backend() == "cpu" else 512
    max_blocks, chunk = _whole(max_blocks, chunk)
    selected = _select(m, x, blend, max_blocks, chunk)
    # Stage 2 blocks hold one cluster each (stage 1's: eight), so eight times as many fit in
    # the same memory. Under `jit` the safe bound: every pair block full but one per cluster.
    pairs = q * blend
    pair_bound = -(-pairs // m.query_block) + min(pairs, m.max_clusters + 1)
    if traced:
        pair_blocks = pair_bound
    else:
        need = int(selected[4])
        pair_blocks = min(_quarter_octave(need), pair_bound)
    pair_blocks, pair_chunk = _whole(pair_blocks, 8 * chunk)
    return _predict_pairs(m, x, selected, blend, max_blocks, pair_blocks, pair_chunk)
