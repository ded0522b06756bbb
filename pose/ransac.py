"""RANSAC plane fitting with PCL's semantics (`SACSegmentation`, `SACMODEL_PLANE`, `SAC_RANSAC`).

PCL's loop: draw three distinct points; a degenerate (collinear) sample is skipped without
counting as an iteration (at most `10 * max_iterations` skips); count the points with
`|n . p + d| < threshold`; when a hypothesis beats the best so far, keep it and update the
adaptive bound `k = log(1 - probability) / log(1 - w^3)`, `w` the best inlier fraction; stop
when `iterations >= k` or `iterations > max_iterations`. Then (`refine=True`, PCL's default
`optimize_coefficients`) the plane is refitted by least squares to the inliers (the smallest
eigenvector of their covariance) and the inliers are selected again with the refined plane.

Here hypotheses are drawn and scored `batch` at a time (a `(batch, N)` distance matrix), and a
`lax.scan` over each batch replays PCL's sequential bookkeeping exactly, so the result is the
one PCL's loop would give for the same sample sequence. The random stream is JAX's, so single
runs differ from PCL's; their distribution does not.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from checks import check_positive
from pose._linalg import eigh3
from pose.cloud import Cloud

__all__ = ["Plane", "plane_distances", "ransac_plane", "refit_plane"]


class Plane(eqx.Module):
    """A fitted plane `n . p + d = 0` and its inliers.

    **Fields:**

    - `coefficients`: `float[4]` `(a, b, c, d)` with `(a, b, c)` a unit normal.
    - `inliers`: `bool[N]`, the points with `|n . p + d| < threshold`.
    - `n_inliers`: `int32[]`.
    - `iterations`: `int32[]`, hypotheses scored (PCL's `iterations_`).
    - `success`: `bool[]`; false when fewer than 3 valid points or no usable sample was found
        (then `coefficients = (0, 0, 1, 0)` and no inliers: a masked result, never NaN).
    """

    coefficients: Float[Array, " 4"]
    inliers: Bool[Array, " N"]
    n_inliers: Int[Array, ""]
    iterations: Int[Array, ""]
    success: Bool[Array, ""]


def plane_distances(coefficients: Float[Array, " 4"], points: Float[Array, "N 3"]):
    """Signed distances `n . p + d` of `points` to the plane."""
    return points @ coefficients[:3] + coefficients[3]


def _plane_from_samples(p0, p1, p2):
    """Plane through three points (`(..., 3)` each) and whether the sample is usable."""
    n = jnp.cross(p1 - p0, p2 - p0)
    norm = jnp.linalg.norm(n, axis=-1)
    scale = jnp.linalg.norm(p1 - p0, axis=-1) * jnp.linalg.norm(p2 - p0, axis=-1)
    eps = jnp.finfo(p0.dtype).eps
    good = norm > 16 * eps * scale
    n = n / jnp.where(good, norm, 1)[..., None]
    d = -jnp.sum(n * p0, axis=-1)
    return jnp.concatenate([n, d[..., None]], axis=-1), good


def refit_plane(points, weights, reference):
    """Least-squares plane through the weighted points (PCL's `optimizeModelCoefficients`),
    its normal turned to agree with `reference`'s; `reference` itself if fewer than 3 points."""
    w = weights.astype(points.dtype)
    total = jnp.sum(w)
    ok = total >= 3
    mean = jnp.sum(w[:, None] * points, axis=0) / jnp.where(ok, total, 1)
    d = (points - mean[None, :]) * jnp.sqrt(w)[:, None]
    cov = d.T @ d / jnp.where(ok, total, 1)
    _, vecs = eigh3(cov)
    n = vecs[:, 0]
    n = jnp.where(jnp.dot(n, reference[:3]) < 0, -n, n)
    refined = jnp.concatenate([n, -jnp.dot(n, mean)[None]])
    return jnp.where(ok, refined, reference)


@functools.partial(jax.jit, static_argnames=("max_iterations", "batch", "refine"))
def _ransac_plane(key, points, valid, threshold, probability, max_iterations, batch, refine):
    n = points.shape[0]
    dtype = points.dtype
    m = jnp.sum(valid, dtype=jnp.int32)
    # index of the r-th valid point
    rank = jnp.cumsum(valid, dtype=jnp.int32) - 1
    by_rank = (
        jnp.zeros((n,), jnp.int32)
        .at[jnp.where(valid, rank, n)]
        .set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    )
    log_p = jnp.log1p(
        -jnp.asarray(probability, jnp.float64 if dtype == jnp.float64 else jnp.float32)
    )
    inv_m = 1.0 / jnp.maximum(m, 1).astype(log_p.dtype)
    max_skip = 10 * max_iterations
    eps = jnp.finfo(log_p.dtype).eps

    def draw(k):
        ka, kb, kc = jax.random.split(k, 3)
        a = jax.random.randint(ka, (batch,), 0, jnp.maximum(m, 1))
        b = jax.random.randint(kb, (batch,), 0, jnp.maximum(m - 1, 1))
        c = jax.random.randint(kc, (batch,), 0, jnp.maximum(m - 2, 1))
        b = jnp.where(b >= a, b + 1, b)
        lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
        c = jnp.where(c >= lo, c + 1, c)
        c = jnp.where(c >= hi, c + 1, c)
        idx = by_rank[jnp.clip(jnp.stack([a, b, c], axis=1), 0, n - 1)]
        return idx

    def score(idx):
        p = points[idx]  # (B, 3, 3)
        model, good = _plane_from_samples(p[:, 0], p[:, 1], p[:, 2])
        dist = jnp.abs(points @ model[:, :3].T + model[None, :, 3])  # (N, B)
        count = jnp.sum((dist < threshold) & valid[:, None], axis=0, dtype=jnp.int32)
        return model, good, count

    def replay(carry, x):
        best, best_model, k, it, skipped, done = carry
        model, good, count = x
        active = ~done & (it.astype(k.dtype) < k) & (skipped < max_skip)
        skip = active & ~good
        use = active & good
        better = use & (count > best)
        w = count.astype(k.dtype) * inv_m
        p_no = jnp.clip(1 - w**3, eps, 1 - eps)
        k = jnp.where(better, log_p / jnp.log(p_no), k)
        best = jnp.where(better, count, best)
        best_model = jnp.where(better, model, best_model)
        it = it + use.astype(jnp.int32)
        skipped = skipped + skip.astype(jnp.int32)
        done = done | ~active | (use & (it > max_iterations))
        return (best, best_model, k, it, skipped, done), None

    def cond(state):
        return ~state[1][5]

    def body(state):
        k, carry = state
        k, sub = jax.random.split(k)
        carry, _ = lax.scan(replay, carry, score(draw(sub)))
        return k, carry

    init = (
        jnp.int32(0),
        jnp.asarray([0, 0, 1, 0], dtype),
        jnp.asarray(jnp.inf, log_p.dtype),
        jnp.int32(0),
        jnp.int32(0),
        m < 3,
    )
    _, (best, model, _, iterations, _, _) = lax.while_loop(cond, body, (key, init))
    success = (m >= 3) & (best > 0)
    inliers = valid & (jnp.abs(plane_distances(model, points)) < threshold)
    if refine:
        model = refit_plane(points, inliers, model)
        inliers = valid & (jnp.abs(plane_distances(model, points)) < threshold)
    model = jnp.where(success, model, jnp.asarray([0, 0, 1, 0], dtype))
    inliers = inliers & success
    return Plane(
        coefficients=model,
        inliers=inliers,
        n_inliers=jnp.sum(inliers, dtype=jnp.int32),
        iterations=iterations,
        success=success,
    )


def ransac_plane(
    key: PRNGKeyArray,
    cloud: Cloud,
    threshold,
    *,
    max_iterations: int = 1000,
    probability: float = 0.99,
    batch: int = 32,
    refine: bool = True,
) -> Plane:
    """The dominant plane of `cloud` by RANSAC, with PCL's semantics (module docstring).

    **Arguments:**

    - `key`: a `jax.random` key.
    - `cloud`: the points (invalid slots ignored).
    - `threshold`: inlier distance (PCL's `setDistanceThreshold`), traced.
    - `max_iterations`: PCL's `setMaxIterations` (default 1000, as PCL's `SACSegmentation`
        after `setMaxIterations`; PCL's own default is 50).
    - `probability`: PCL's `setProbability` (0.99).
    - `batch`: static number of hypotheses scored at once (does not change the result).
    - `refine`: least-squares refit and re-selection of the inliers (PCL's default).

    **Returns:** a `Plane`; `success` is false (with no inliers) when the cloud has fewer than
    3 valid points or only degenerate samples.
    """
    if max_iterations < 1 or batch < 1:
        raise ValueError("max_iterations and batch must be >= 1")
    if not isinstance(probability, jax.core.Tracer) and not 0 < probability < 1:
        raise ValueError(f"probability must lie in (0, 1), got {probability}")
    return _ransac_plane(
        key,
        cloud.points,
        cloud.valid,
        check_positive(jnp.asarray(threshold, cloud.points.dtype), "ransac_plane: threshold"),
        probability,
        int(max_iterations),
        int(batch),
        bool(refine),
    )
