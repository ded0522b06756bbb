"""Surface normals and curvature from the covariance of each point's neighbourhood.

For a point with neighbours `q_1..q_k` (itself included), `C = (1/k) sum (q_j - m)(q_j - m)^T`
(thesis eq. 5.18, PCL's `computeMeanAndCovarianceMatrix`); the normal is the eigenvector of
the smallest eigenvalue `l0`, turned towards the `viewpoint` (PCL's
`flipNormalTowardsViewpoint`), and the curvature is `l0 / (l0 + l1 + l2)` (PCL's surface
variation). Points with fewer than 3 neighbours, or neighbours that do not span a plane
(identical or collinear), get no normal (`valid = False`, normal and
curvature 0: a masked result rather than PCL's NaN).

Three ways to get the neighbourhoods:

- `estimate_normals(cloud, radius)`: all neighbours within `radius` (PCL `setRadiusSearch`,
  Open3D `KDTreeSearchParamRadius`); moments are summed straight over the cell-list
  candidates, no neighbour list is built (the fast path on the CPU).
- `estimate_normals(cloud, radius, k=k)`: the `k` nearest within `radius` (PCL `setKSearch`
  when `radius` exceeds the k-th distance; Open3D `KDTreeSearchParamHybrid`).
- `organised_normals(cloud, window)`: for organised clouds, the valid pixels of a square image
  window whose depth is close to the centre's, by shifted copies of the image (no search).

Coordinates are centred on the query point before the moments are summed, so float32 keeps
the precision of the local geometry. Eigenvectors come from the closed-form 3x3 solver.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from pose._linalg import eigh3
from pose.cloud import Cloud
from pose.neighbours import (
    _candidates,
    _check_static,
    build_grid,
    check_radius,
    default_chunk,
    default_table_size,
    knn,
    over_valid_points,
)

__all__ = ["Normals", "estimate_normals", "normals_from_neighbours", "organised_normals"]


class Normals(eqx.Module):
    """Per-point normals.

    **Fields:** `normals` (`float[N, 3]`, unit, towards the viewpoint; zeros where invalid),
    `curvature` (`float[N]`, `l0 / (l0 + l1 + l2)` in `[0, 1/3]`), `valid` (`bool[N]`: a valid
    point with at least 3 neighbours), `count` (`int32[N]`, neighbours used), `overflow`
    (`bool[]`, the neighbour search ran out of room somewhere).
    """

    normals: Float[Array, "N 3"]
    curvature: Float[Array, " N"]
    valid: Bool[Array, " N"]
    count: Int[Array, " N"]
    overflow: Bool[Array, ""]


def _from_moments(s, sx, sy, sz, sxx, sxy, sxz, syy, syz, szz, points, ok, viewpoint):
    """Normals from neighbour sums of centred coordinates (first and second moments)."""
    dtype = points.dtype
    k = jnp.where(s > 0, s, 1).astype(dtype)
    mx, my, mz = sx / k, sy / k, sz / k
    cxx, cxy, cxz = sxx / k - mx * mx, sxy / k - mx * my, sxz / k - mx * mz
    cyy, cyz, czz = syy / k - my * my, syz / k - my * mz, szz / k - mz * mz
    cov = jnp.stack(
        [
            jnp.stack([cxx, cxy, cxz], -1),
            jnp.stack([cxy, cyy, cyz], -1),
            jnp.stack([cxz, cyz, czz], -1),
        ],
        -2,
    )
    lam, vec = eigh3(cov)
    n = vec[..., :, 0]
    lam = jnp.maximum(lam, 0)
    total = jnp.sum(lam, axis=-1)
    curvature = jnp.where(total > 0, lam[..., 0] / jnp.where(total > 0, total, 1), 0)
    to_view = jnp.asarray(viewpoint, dtype)[None, :] - points
    n = jnp.where(jnp.sum(n * to_view, axis=-1, keepdims=True) < 0, -n, n)
    # a normal needs neighbours that span a plane: identical or collinear ones leave the two
    # largest eigenvalues not both above rounding, and no normal is defined
    spread = lam[..., 1] > 64 * jnp.finfo(dtype).eps * jnp.maximum(lam[..., 2],
                                                                    jnp.finfo(dtype).tiny)
    ok = ok & (s >= 3) & spread
    return jnp.where(ok[:, None], n, 0), jnp.where(ok, curvature, 0), ok


def _sums(dx, dy, dz, w):
    return (
        jnp.sum(w, 1),
        jnp.sum(w * dx, 1),
        jnp.sum(w * dy, 1),
        jnp.sum(w * dz, 1),
        jnp.sum(w * dx * dx, 1),
        jnp.sum(w * dx * dy, 1),
        jnp.sum(w * dx * dz, 1),
        jnp.sum(w * dy * dy, 1),
        jnp.sum(w * dy * dz, 1),
        jnp.sum(w * dz * dz, 1),
    )


def normals_from_neighbours(
    points: Float[Array, "N 3"],
    valid: Bool[Array, " N"],
    index: Int[Array, "N K"],
    *,
    viewpoint: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
) -> Normals:
    """Normals from explicit neighbour lists (`index[i]`: neighbours of `i`, `-1` unused)."""
    w = ((index >= 0) & valid[jnp.maximum(index, 0)]).astype(points.dtype)
    j = jnp.maximum(index, 0)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    dx, dy, dz = x[j] - x[:, None], y[j] - y[:, None], z[j] - z[:, None]
    n, c, ok = _from_moments(*_sums(dx, dy, dz, w), points, valid, viewpoint)
    return Normals(
        normals=n,
        curvature=c,
        valid=ok,
        count=jnp.sum(w > 0, axis=1, dtype=jnp.int32),
        overflow=jnp.asarray(False),
    )


@functools.partial(jax.jit, static_argnames=("max_candidates", "table_size", "chunk"))
def _radius_normals(points, valid, radius, viewpoint, max_candidates, table_size, chunk):
    grid = build_grid(points, valid, radius, table_size)

    def block(q, qv):
        pos, ok, overflow = _candidates(grid, q, max_candidates)
        dx = grid.xs[pos] - q[:, 0:1]
        dy = grid.ys[pos] - q[:, 1:2]
        dz = grid.zs[pos] - q[:, 2:3]
        inside = ok & (dx * dx + dy * dy + dz * dz <= radius * radius) & qv[:, None]
        sums = _sums(dx, dy, dz, inside.astype(q.dtype))
        n, c, good = _from_moments(*sums, q, qv, viewpoint)
        count = jnp.sum(inside, axis=1, dtype=jnp.int32)
        return n, c, good, count, jnp.broadcast_to(overflow & jnp.any(qv), qv.shape)

    fill = (0.0, 0.0, False, 0, False)
    n, c, good, count, over = over_valid_points(grid, block, fill, chunk)
    return Normals(normals=n, curvature=c, valid=good, count=count, overflow=jnp.any(over))


@functools.partial(jax.jit, static_argnames=("k", "max_candidates", "table_size", "chunk"))
def _knn_normals(points, valid, radius, viewpoint, k, max_candidates, table_size, chunk):
    nb = knn(
        points, valid, k, radius, max_candidates=max_candidates, table_size=table_size, chunk=chunk
    )
    out = normals_from_neighbours(points, valid, nb.index, viewpoint=viewpoint)
    return eqx.tree_at(lambda o: o.overflow, out, nb.overflow)


def estimate_normals(
    cloud: Cloud,
    radius,
    *,
    k: int | None = None,
    viewpoint: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
    max_candidates: int = 256,
    table_size: int | None = None,
    chunk: int | None = -1,
) -> Normals:
    """Normals and curvature of an unorganised cloud (module docstring).

    **Arguments:**

    - `cloud`: the points (any frame; `viewpoint` in the same frame, the sensor origin by
        default).
    - `radius`: neighbourhood radius, or the search bound for `k`.
    - `k`: static; if given, the `k` nearest neighbours within `radius` are used.
    - `max_candidates`, `table_size`, `chunk`: cell-list capacities (`pose.neighbours`).

    **Returns:** `Normals`.
    """
    vp = jnp.asarray(viewpoint, cloud.points.dtype)
    r = jnp.asarray(check_radius(radius, "estimate_normals: radius"), cloud.points.dtype)
    mc = _check_static("max_candidates", max_candidates)
    ts = (
        default_table_size(cloud.capacity)
        if table_size is None
        else _check_static("table_size", table_size)
    )
    ch = default_chunk() if chunk == -1 else chunk
    if k is None:
        return _radius_normals(cloud.points, cloud.valid, r, vp, mc, ts, ch)
    return _knn_normals(cloud.points, cloud.valid, r, vp, _check_static("k", k), mc, ts, ch)


@functools.partial(jax.jit, static_argnames=("window", "shape"))
def _organised_normals(points, valid, viewpoint, max_depth_change, window, shape):
    h, w = shape
    half = window // 2
    p = points.reshape(h, w, 3)
    ok = valid.reshape(h, w)
    pad = ((half, half), (half, half))
    x, y, z = (jnp.pad(p[..., a], pad) for a in range(3))
    okp = jnp.pad(ok, pad)
    cx, cy, cz = p[..., 0], p[..., 1], p[..., 2]
    acc = [jnp.zeros((h, w), points.dtype) for _ in range(10)]
    for i in range(window):
        for j in range(window):
            sl = (slice(i, i + h), slice(j, j + w))
            dx, dy, dz = x[sl] - cx, y[sl] - cy, z[sl] - cz
            m = okp[sl] & (jnp.abs(dz) <= max_depth_change * jnp.abs(cz))
            wt = m.astype(points.dtype)
            terms = (
                wt,
                wt * dx,
                wt * dy,
                wt * dz,
                wt * dx * dx,
                wt * dx * dy,
                wt * dx * dz,
                wt * dy * dy,
                wt * dy * dz,
                wt * dz * dz,
            )
            acc = [a + t for a, t in zip(acc, terms, strict=True)]
    flat = [a.reshape(h * w) for a in acc]
    n, c, good = _from_moments(*flat, points, valid, viewpoint)
    return Normals(
        normals=n,
        curvature=c,
        valid=good,
        count=flat[0].astype(jnp.int32),
        overflow=jnp.asarray(False),
    )


def organised_normals(
    cloud: Cloud,
    *,
    window: int = 7,
    max_depth_change: float = 0.02,
    viewpoint: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
) -> Normals:
    """Normals of an organised cloud from square image windows (module docstring).

    **Arguments:**

    - `cloud`: an organised `Cloud` (`image_shape` set), camera frame.
    - `window`: static odd window side in pixels.
    - `max_depth_change`: a neighbour counts when `|z_j - z_i| <= max_depth_change * z_i`
        (keeps windows from straddling depth discontinuities).
    - `viewpoint`: the sensor origin.

    **Returns:** `Normals` (one per pixel).
    """
    if cloud.image_shape is None:
        raise ValueError(
            "organised_normals needs an organised cloud (image_shape set); "
            "use estimate_normals for unorganised clouds"
        )
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be odd and >= 3, got {window}")
    return _organised_normals(
        cloud.points,
        cloud.valid,
        jnp.asarray(viewpoint, cloud.points.dtype),
        jnp.asarray(max_depth_change, cloud.points.dtype),
        int(window),
        cloud.image_shape,
    )
