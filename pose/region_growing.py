"""Region growing segmentation by normals (thesis section 5.2.1.1, PCL's `RegionGrowing`).

Two forms on the same inputs (neighbour lists, normals, curvature):

**Reference** (`region_growing_reference`, numba, sequential), PCL's rules exactly: points are
visited as seeds by ascending curvature (a stable sort; PCL's `std::sort` leaves ties in an
unspecified order); a region grows breadth-first from its seed: for the current point `c`,
every unlabelled neighbour `n` among its first `n_neighbours` with `|n_c . n_n| >= cos(theta)`
(smooth mode: the angle test is against the current point, not the seed) joins the region; a
joining point is queued to grow further only if its curvature is at most the curvature
threshold. When the queue empties the next unlabelled point in curvature order seeds a new
region. Regions with fewer than `min_size` or more than `max_size` points are dropped whole.
Output regions are numbered in the order they were grown.

**Vectorised** (`region_growing`, JAX), exact for the regions grown from seed points:

1. edges `i -> j` for `j` in the list of `i` that pass the angle test, out of points under the
   curvature threshold ("seed points");
2. in curvature-rank order, each point gets the lowest rank among the points that reach it
   along these edges (`pose._components.min_ancestor`: label propagation with scatter-min and
   pointer jumping). This is the reference's answer: the first seed claims everything it
   reaches; a later seed cannot reach through a claimed seed point (what lies beyond is the
   earlier seed's too), so each region is the set of points whose lowest-ranked ancestor is
   its seed;
3. the size limits, and numbering by seed rank as the reference numbers regions.

The one difference: points over the curvature threshold that no seed point reaches. The
reference visits them last, as seeds of regions of at most `1 + n_neighbours` points that do
not grow further; here each stays a region of its own (dropped unless `min_size <= 1`). Ties
in curvature are ordered by index in both forms.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numba as nb
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_nonnegative, is_concrete
from pose._components import min_ancestor

__all__ = ["Segments", "agreement", "region_growing", "region_growing_reference"]


# --------------------------------------------------------------------------------------------
# Reference (numba).


@nb.njit(cache=True, nogil=True)
def _grow_reference(
    order, nbr, normals, curvature, cos_theta, curv_thr, use_curvature, smooth, n_neighbours
):
    n = nbr.shape[0]
    k = min(nbr.shape[1], n_neighbours)
    labels = np.full(n, -1, np.int64)
    queue = np.empty(n, np.int64)
    sizes = np.zeros(n, np.int64)
    n_points = order.shape[0]
    segmented = 0
    segment = 0
    seed_counter = 0
    while segmented < n_points and seed_counter < n_points:
        seed = order[seed_counter]
        # grow a region from `seed` (PCL's growRegion)
        head = 0
        tail = 0
        queue[tail] = seed
        tail += 1
        labels[seed] = segment
        count = 1
        while head < tail:
            cur = queue[head]
            head += 1
            for t in range(k):
                j = nbr[cur, t]
                if j < 0 or labels[j] != -1:
                    continue
                ref = cur if smooth else seed
                dot = (
                    normals[ref, 0] * normals[j, 0]
                    + normals[ref, 1] * normals[j, 1]
                    + normals[ref, 2] * normals[j, 2]
                )
                if abs(dot) < cos_theta:
                    continue
                labels[j] = segment
                count += 1
                if not (use_curvature and curvature[j] > curv_thr):
                    queue[tail] = j
                    tail += 1
        sizes[segment] = count
        segmented += count
        segment += 1
        # the next unlabelled point in curvature order seeds the next region
        seed_counter += 1
        while seed_counter < n_points and labels[order[seed_counter]] != -1:
            seed_counter += 1
    return labels, sizes[:segment]


def region_growing_reference(
    neighbours: np.ndarray,
    normals: np.ndarray,
    curvature: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    smoothness: float = np.deg2rad(30.0),
    curvature_threshold: float = 0.05,
    min_size: int = 1,
    max_size: int = 2**31 - 1,
    n_neighbours: int = 30,
    smooth_mode: bool = True,
    curvature_test: bool = True,
) -> np.ndarray:
    """PCL's region growing, sequential (module docstring). Defaults are PCL's.

    **Arguments:**

    - `neighbours`: `int[N, K]` neighbour lists (PCL's `nearestKSearch`, the point itself
        first), `-1` in unused slots; only the first `n_neighbours` columns are read.
    - `normals`, `curvature`: `float[N, 3]`, `float[N]` (e.g. `pose.normals`).
    - `valid`: `bool[N]`, points to segment (PCL's finite points); others get no label and
        are never entered.
    - `smoothness`: angle threshold `theta`, radians.
    - `curvature_threshold`: points above it join regions but do not grow them.
    - `min_size`, `max_size`: regions outside are dropped.

    **Returns:** `int64[N]` region of each point, `0..M-1` in growth order; `-1` for invalid
    points and points of dropped regions.
    """
    nbr = np.asarray(neighbours, np.int64)
    n = nbr.shape[0]
    normals = np.ascontiguousarray(normals, np.float64)
    curvature = np.ascontiguousarray(curvature, np.float64)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    nbr = np.where((nbr >= 0) & valid[np.maximum(nbr, 0)], nbr, -1)
    key = np.where(valid, curvature, np.inf)
    order = np.argsort(key, kind="stable")[: int(valid.sum())]
    labels, sizes = _grow_reference(
        order,
        nbr,
        normals,
        curvature,
        float(np.cos(smoothness)),
        float(curvature_threshold),
        bool(curvature_test),
        bool(smooth_mode),
        int(n_neighbours),
    )
    keep = (sizes >= min_size) & (sizes <= max_size)
    new_id = np.where(keep, np.cumsum(keep) - 1, -1)
    return np.where(labels >= 0, new_id[np.maximum(labels, 0)], -1)


# --------------------------------------------------------------------------------------------
# Vectorised (JAX).


class Segments(eqx.Module):
    """Regions of a region-growing segmentation.

    **Fields:** `labels` (`int32[N]`: region `0..` in seed-curvature order, `-1` for none),
    `sizes` (`int32[C]`, points per region for the first `C = max_segments` regions), `valid`
    (`bool[C]`), `count` (`int32[]`, regions kept), `converged` (`bool[]`, label propagation
    reached its fixed point within `max_iterations`).
    """

    labels: Int[Array, " N"]
    sizes: Int[Array, " C"]
    valid: Bool[Array, " C"]
    count: Int[Array, ""]
    converged: Bool[Array, ""]


@functools.partial(
    jax.jit,
    static_argnames=(
        "min_size",
        "max_size",
        "n_neighbours",
        "curvature_test",
        "max_segments",
        "max_iterations",
    ),
)
def _region_growing(
    neighbours,
    normals,
    curvature,
    valid,
    cos_theta,
    curvature_threshold,
    min_size,
    max_size,
    n_neighbours,
    curvature_test,
    max_segments,
    max_iterations,
):
    n = neighbours.shape[0]
    nbr = neighbours[:, :n_neighbours]
    has = (nbr >= 0) & valid[:, None]
    nbr = jnp.where(has, nbr, 0)
    has = has & valid[nbr]
    # work in curvature-rank space, so that "smallest index" means "lowest curvature"
    key = jnp.where(valid, curvature, jnp.inf)
    order = jnp.argsort(key, stable=True).astype(jnp.int32)
    rank = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    nr = rank[nbr[order]]  # (N, K) neighbour ranks of the point at each rank
    has_r = has[order]
    n_r = normals[order]
    ok_r = valid[order]
    dot = jnp.abs(jnp.sum(n_r[:, None, :] * n_r[nr], axis=-1))
    passes = has_r & (dot >= cos_theta)
    if curvature_test:
        seed = ok_r & (curvature[order] <= curvature_threshold)
    else:
        seed = ok_r
    # labels flow along the edges out of seed points: each point gets its lowest-ranked
    # ancestor, the seed whose region claims it in the reference
    root, converged, _ = min_ancestor(nr, passes & seed[:, None], max_iterations=max_iterations)
    # sizes and limits; regions numbered by seed rank (the reference's growth order)
    size = jnp.zeros((n,), jnp.int32).at[jnp.where(ok_r, root, n)].add(1, mode="drop")
    is_root = ok_r & (root == jnp.arange(n)) & (size >= min_size) & (size <= max_size)
    number = jnp.cumsum(is_root, dtype=jnp.int32) - 1
    label_r = jnp.where(ok_r & is_root[root], number[root], -1)
    labels = jnp.zeros((n,), jnp.int32).at[order].set(label_r)
    count = jnp.sum(is_root, dtype=jnp.int32)
    slot = jnp.where(is_root & (number < max_segments), number, max_segments)
    sizes = jnp.zeros((max_segments,), jnp.int32).at[slot].set(size, mode="drop")
    return Segments(
        labels=labels,
        sizes=sizes,
        valid=jnp.arange(max_segments) < count,
        count=count,
        converged=converged,
    )


def region_growing(
    neighbours: Int[ArrayLike, "N K"],
    normals: Float[ArrayLike, "N 3"],
    curvature: Float[ArrayLike, " N"],
    valid: Bool[ArrayLike, " N"] | None = None,
    *,
    smoothness: float = float(np.deg2rad(30.0)),
    curvature_threshold: float = 0.05,
    min_size: int = 1,
    max_size: int = 2**31 - 1,
    n_neighbours: int = 30,
    curvature_test: bool = True,
    max_segments: int = 256,
    max_iterations: int = 64,
) -> Segments:
    """Region growing as connected components (module docstring); PCL's smooth mode.

    **Arguments:** as `region_growing_reference` (neighbour lists `int[N, K]`, `-1` unused;
    `smoothness` and `curvature_threshold` traced), plus the static `max_segments` (slots of
    `sizes`) and `max_iterations` (label-propagation rounds).

    **Returns:** `Segments`.
    """
    neighbours = jnp.asarray(neighbours, jnp.int32)
    if neighbours.ndim != 2:
        raise ValueError(f"neighbours must have shape (N, K), got {neighbours.shape}")
    n = neighbours.shape[0]
    # concrete options and lists are checked (inside a caller's `jit`, as System 1's, whose
    # config checks its numbers when made, they are not: the hot program stays as it is)
    if is_concrete(neighbours):
        nb = np.asarray(neighbours)
        if nb.size and (nb.min() < -1 or nb.max() >= n):
            raise ValueError(f"region_growing: neighbours must index the {n} points (or be -1 "
                             f"for unused), got values in [{nb.min()}, {nb.max()}]")
    if is_concrete(smoothness) and not 0 <= float(smoothness) <= np.pi:  # NaN fails too
        raise ValueError(f"region_growing: smoothness must be an angle in [0, pi], got "
                         f"{smoothness}")
    if is_concrete(curvature_threshold):
        check_nonnegative(curvature_threshold, "region_growing: curvature_threshold")
    if np.shape(normals) != (n, 3) or np.shape(curvature) != (n,):
        raise ValueError(f"normals and curvature must have shapes ({n}, 3) and ({n},), got "
                         f"{np.shape(normals)} and {np.shape(curvature)}")
    valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
    normals = jnp.asarray(normals)
    valid = valid & jnp.all(jnp.isfinite(normals), axis=1) & jnp.isfinite(jnp.asarray(curvature))
    normals = jnp.where(valid[:, None], normals, 0)
    curvature = jnp.where(valid, jnp.asarray(curvature, normals.dtype), 0)
    return _region_growing(
        neighbours,
        normals,
        curvature,
        valid,
        jnp.cos(jnp.asarray(smoothness, normals.dtype)),
        jnp.asarray(curvature_threshold, normals.dtype),
        int(min_size),
        int(max_size),
        int(n_neighbours),
        bool(curvature_test),
        int(max_segments),
        int(max_iterations),
    )


def agreement(labels_a: ArrayLike, labels_b: ArrayLike) -> float:
    """Share of points on which two segmentations agree, after matching their regions.

    Regions are matched one to one, greedily by largest overlap; a point agrees when its two
    regions are matched to each other, or when neither segmentation labels it (`-1`).
    """
    a = np.asarray(labels_a)
    b = np.asarray(labels_b)
    if a.shape != b.shape:
        raise ValueError("the two labellings must have the same shape")
    both = (a >= 0) & (b >= 0)
    agree = int(np.sum((a < 0) & (b < 0)))
    if both.any():
        pairs, counts = np.unique(np.stack([a[both], b[both]]), axis=1, return_counts=True)
        used_a, used_b = set(), set()
        for idx in np.argsort(-counts, kind="stable"):
            i, j = int(pairs[0, idx]), int(pairs[1, idx])
            if i not in used_a and j not in used_b:
                used_a.add(i)
                used_b.add(j)
                agree += int(counts[idx])
    return agree / a.size
