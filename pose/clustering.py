"""Euclidean cluster extraction: connected components of the radius graph, largest first.

PCL's `EuclideanClusterExtraction` semantics: two points are connected when they lie within
`tolerance`; clusters with fewer than `min_size` or more than `max_size` points are dropped
whole; the rest come out sorted by size, largest first (ties: the cluster with the lowest
point index first). With `min_size = 1` this is also Open3D's `cluster_dbscan(eps, 1)`.

The radius graph comes from `pose.neighbours.radius_neighbours` and the components from
label propagation with pointer jumping (`pose._components`), all jit-compiled with static
capacities: `max_clusters` output slots, `max_neighbours` per point.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Int

from checks import check_positive
from pose._components import connected_components
from pose.cloud import Cloud
from pose.neighbours import Neighbours, default_table_size, radius_neighbours

__all__ = ["Clusters", "euclidean_clusters", "labels_from_roots"]

_ONE_BLOCK = 4096  # clouds of at most this many slots query their neighbours in one block


class Clusters(eqx.Module):
    """Clusters of a cloud.

    **Fields:**

    - `labels`: `int32[N]`, the cluster of each point, `0` the largest; `-1` for invalid
        points, points of dropped clusters, and clusters beyond `max_clusters`.
    - `sizes`: `int32[C]`, points per kept cluster in decreasing order (0 in unused slots).
    - `valid`: `bool[C]`, which slots hold a cluster.
    - `count`: `int32[]`, clusters that passed the size limits (may exceed `C`).
    - `overflow`: `bool[]`, a capacity ran out: `count > C`, or the neighbour search
        (`max_neighbours`, `max_candidates`) may have missed edges.
    - `converged`: `bool[]`, whether label propagation reached its fixed point.
    """

    labels: Int[Array, " N"]
    sizes: Int[Array, " C"]
    valid: Bool[Array, " C"]
    count: Int[Array, ""]
    overflow: Bool[Array, ""]
    converged: Bool[Array, ""]


def labels_from_roots(
    root: Int[Array, " N"],
    member: Bool[Array, " N"],
    *,
    min_size: int,
    max_size: int,
    max_clusters: int,
) -> tuple[Int[Array, " N"], Int[Array, " C"], Bool[Array, " C"], Int[Array, ""]]:
    """Number the components `root` (a member index per node) by decreasing size.

    **Returns:** `(labels, sizes, valid, count)` as in `Clusters`.
    """
    n = root.shape[0]
    size = jnp.zeros((n,), jnp.int32).at[jnp.where(member, root, n)].add(1, mode="drop")
    is_root = member & (root == jnp.arange(n)) & (size >= min_size) & (size <= max_size)
    count = jnp.sum(is_root, dtype=jnp.int32)
    neg_size = jnp.where(is_root, -size, 1)
    _, idx = lax.sort((neg_size, jnp.arange(n, dtype=jnp.int32)), num_keys=2)
    top = idx[:max_clusters]
    kept = jnp.arange(max_clusters) < jnp.minimum(count, max_clusters)
    rank_of_root = (
        jnp.full((n,), -1, jnp.int32)
        .at[jnp.where(kept, top, n)]
        .set(jnp.arange(max_clusters, dtype=jnp.int32), mode="drop")
    )
    labels = jnp.where(member, rank_of_root[root], -1)
    sizes = jnp.where(kept, size[top], 0)
    return labels, sizes, kept, count


@functools.partial(
    jax.jit,
    static_argnames=(
        "max_clusters",
        "max_neighbours",
        "max_candidates",
        "table_size",
        "max_iterations",
        "slots",
    ),
)
def _euclidean_clusters(
    points,
    valid,
    tolerance,
    min_size,
    max_size,
    max_clusters,
    max_neighbours,
    max_candidates,
    table_size,
    max_iterations,
    slots,
):
    n = points.shape[0]
    # The whole cloud's cell table for the compacted one too: a smaller table would coarsen
    # the cells and lengthen every query's candidate runs.
    table_size = default_table_size(n) if table_size is None else table_size

    def clusters_of(points, valid):
        nb: Neighbours = radius_neighbours(
            points,
            valid,
            tolerance,
            max_neighbours=max_neighbours,
            max_candidates=max_candidates,
            table_size=table_size,
            # a few thousand queries in one block: the CPU's per-block loop costs more than
            # its caches save at this size (measured: 1.3 against 2.2 ms at 2048 slots)
            chunk=None if points.shape[0] <= _ONE_BLOCK else -1,
            with_distance=False,
        )
        root, converged, _ = connected_components(
            jnp.maximum(nb.index, 0), nb.mask, symmetric=True, max_iterations=max_iterations
        )
        labels, sizes, kept, count = labels_from_roots(
            root, valid, min_size=min_size, max_size=max_size, max_clusters=max_clusters
        )
        return Clusters(
            labels=labels,
            sizes=sizes,
            valid=kept,
            count=count,
            overflow=nb.overflow | (count > max_clusters),
            converged=converged,
        )

    if slots is None or slots >= n:
        return clusters_of(points, valid)

    def compacted(_):
        # The valid points in index order in `slots` slots: the same graph, components and
        # (index-ordered) tie-breaks, at a fraction of the work when few points are valid.
        pos = jnp.cumsum(valid, dtype=jnp.int32) - 1
        where = jnp.where(valid & (pos < slots), pos, slots)
        idx = jnp.full((slots,), n, jnp.int32).at[where].set(jnp.arange(n, dtype=jnp.int32),
                                                             mode="drop")
        used = idx < n
        sub = jnp.where(used[:, None], points[jnp.minimum(idx, n - 1)], 0)
        c = clusters_of(sub, used)
        labels = jnp.full((n,), -1, jnp.int32).at[idx].set(c.labels, mode="drop")
        return eqx.tree_at(lambda t: t.labels, c, labels)

    return lax.cond(
        jnp.sum(valid) <= slots, compacted, lambda _: clusters_of(points, valid), None
    )


def euclidean_clusters(
    cloud: Cloud,
    tolerance,
    *,
    min_size: int = 1,
    max_size: int = 2**31 - 1,
    max_clusters: int = 64,
    max_neighbours: int = 32,
    max_candidates: int = 256,
    table_size: int | None = None,
    max_iterations: int = 64,
    slots: int | None = None,
) -> Clusters:
    """Euclidean clusters of the valid points of `cloud` (PCL semantics, module docstring).

    **Arguments:**

    - `cloud`: the points.
    - `tolerance`: the connection radius (traced), cloud units.
    - `min_size`, `max_size`: size limits (traced; clusters outside are dropped whole).
    - `max_clusters`: static number of output slots.
    - `max_neighbours`, `max_candidates`, `table_size`: neighbour-search capacities; a point
        with more than `max_neighbours` points within `tolerance` keeps only some of its edges
        (`overflow`; clusters may then split).
    - `max_iterations`: static bound on the label-propagation rounds.
    - `slots`: static; when at most this many points are valid, they are clustered in a
        compacted cloud of `slots` slots (the same clusters and labels, less work for a sparse
        cloud: a `lax.cond`, so under `vmap` both branches run). `None`: never compact.

    **Returns:** `Clusters`. An empty cloud gives no cluster (`count = 0`).
    """
    concrete = not isinstance(min_size, jax.core.Tracer) and not isinstance(
        max_size, jax.core.Tracer
    )
    if concrete and (min_size < 1 or max_size < min_size):
        raise ValueError(f"need 1 <= min_size <= max_size, got {min_size}, {max_size}")
    if max_clusters < 1:
        raise ValueError(f"max_clusters must be >= 1, got {max_clusters}")
    if slots is not None and slots < 1:
        raise ValueError(f"slots must be >= 1 or None, got {slots}")
    return _euclidean_clusters(
        cloud.points,
        cloud.valid,
        check_positive(jnp.asarray(tolerance, cloud.points.dtype),
                       "euclidean_clusters: tolerance"),
        jnp.asarray(min_size, jnp.int32),
        jnp.asarray(max_size, jnp.int32),
        int(max_clusters),
        int(max_neighbours),
        int(max_candidates),
        None if table_size is None else int(table_size),
        int(max_iterations),
        None if slots is None else int(slots),
    )
