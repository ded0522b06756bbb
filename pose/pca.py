"""Principal component analysis of point sets (thesis eqs. 5.7-5.12), single and per cluster.

`pca` returns the mean, the covariance eigenvalues in decreasing order (`C = D D^T / (n - 1)`,
eq. 5.10) and the principal axes as the columns of a right-handed rotation: axis 0 the
direction of largest spread, axis 2 the normal of a planar patch. Each axis's sign is fixed so
that its largest-magnitude component is positive (axis 2 then follows from the cross product);
`orient_towards` turns the frame by pi about axis 0 so that axis 2 points along a chosen
direction (System 1: away from the camera). Eigenvectors come from `jnp.linalg.eigh`, so the
result is differentiable where the eigenvalues are distinct.

Masked results: fewer than 3 points, or points without two independent directions (all on a
line), give `valid = False` with the identity as axes; the mean of whatever points there are
(zeros for none) stays finite.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import is_concrete

__all__ = ["PCAFrame", "orient_towards", "pca", "pca_per_label"]


class PCAFrame(eqx.Module):
    """The principal frame of a point set.

    **Fields:** `mean` (`float[3]`), `axes` (`float[3, 3]`, columns = principal axes,
    right-handed), `eigenvalues` (`float[3]`, decreasing; `lambda_1 >= lambda_2 >= lambda_3`),
    `count` (`int32[]`, points used), `valid` (`bool[]`).
    """

    mean: Float[Array, "*batch 3"]
    axes: Float[Array, "*batch 3 3"]
    eigenvalues: Float[Array, "*batch 3"]
    count: Int[Array, "*batch"]
    valid: Bool[Array, "*batch"]


def _fix_signs(vecs: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Columns 0 and 1 with their largest-magnitude component positive; column 2 = 0 x 1."""
    cols = []
    for i in range(2):
        v = vecs[:, i]
        big = v[jnp.argmax(jnp.abs(v))]
        cols.append(jnp.where(big < 0, -v, v))
    cols.append(jnp.cross(cols[0], cols[1]))
    return jnp.stack(cols, axis=1)


def _frame_from_moments(total, s1, s2) -> PCAFrame:
    """PCA from the weight total, first moment `s1 (3,)` and centred scatter `s2 (3, 3)`."""
    dtype = s1.dtype
    n_ok = total >= 3
    mean = jnp.where(total > 0, s1 / jnp.where(total > 0, total, 1), 0)
    cov = s2 / jnp.where(n_ok, total - 1, 1)
    cov = jnp.where(n_ok, cov, jnp.eye(3, dtype=dtype))
    lam, vecs = jnp.linalg.eigh(cov)
    lam, vecs = lam[::-1], vecs[:, ::-1]
    axes = _fix_signs(vecs)
    scale = jnp.maximum(lam[0], jnp.finfo(dtype).tiny)
    planar = lam[1] > 64 * jnp.finfo(dtype).eps * scale
    valid = n_ok & planar & (lam[0] > 0)
    axes = jnp.where(valid, axes, jnp.eye(3, dtype=dtype))
    lam = jnp.where(n_ok, jnp.maximum(lam, 0), 0)
    return PCAFrame(
        mean=mean, axes=axes, eigenvalues=lam, count=jnp.round(total).astype(jnp.int32), valid=valid
    )


def pca(
    points: Float[ArrayLike, "N 3"], weights: Bool[ArrayLike, " N"] | Float[ArrayLike, " N"]
) -> PCAFrame:
    """PCA of the points with nonzero `weights` (a validity mask, or weights).

    **Arguments:**

    - `points`: `float[N, 3]`.
    - `weights`: `bool[N]` mask or `float[N]` non-negative weights (a negative or NaN one
        is a `ValueError`, also under `jit`); rows of zero weight are ignored, even non-finite.

    **Returns:** a `PCAFrame` (see the module docstring for masked results).
    """
    points = jnp.asarray(points)
    weights = jnp.asarray(weights)
    if weights.dtype != jnp.bool_:
        if is_concrete(weights):
            if not np.all(np.asarray(weights) >= 0):  # NaN fails too
                raise ValueError("pca: weights must be >= 0 (and not NaN)")
        else:
            weights = eqx.error_if(weights, ~jnp.all(weights >= 0),
                                   "pca: weights must be >= 0 (and not NaN)")
    w = weights.astype(points.dtype)
    # a row of zero weight does not count, whatever it holds (NaN, inf: a masked slot)
    points = jnp.where(w[:, None] > 0, points, 0)
    total = jnp.sum(w)
    mean = jnp.where(total > 0, jnp.sum(w[:, None] * points, 0) / jnp.where(total > 0, total, 1), 0)
    d = (points - mean[None, :]) * jnp.sqrt(w)[:, None]
    return _frame_from_moments(total, mean * total, d.T @ d)


def pca_per_label(
    points: Float[ArrayLike, "N 3"], labels: Int[ArrayLike, " N"], n_labels: int
) -> PCAFrame:
    """PCA of each group `labels == c` for `c` in `0..n_labels-1` (label `-1`: no group).

    Two passes of segment sums (means, then centred scatter), then a batched `eigh`.
    **Returns:** a `PCAFrame` with a leading axis of size `n_labels`.
    """
    points = jnp.asarray(points)
    labels = jnp.asarray(labels)
    seg = jnp.where(labels >= 0, labels, n_labels)
    w = (labels >= 0).astype(points.dtype)
    total = jax.ops.segment_sum(w, seg, num_segments=n_labels + 1)[:n_labels]
    s1 = jax.ops.segment_sum(points * w[:, None], seg, num_segments=n_labels + 1)[:n_labels]
    mean = jnp.where(total[:, None] > 0, s1 / jnp.where(total > 0, total, 1)[:, None], 0)
    d = (points - mean[jnp.clip(seg, 0, n_labels - 1)]) * w[:, None]
    outer = d[:, :, None] * d[:, None, :]
    s2 = jax.ops.segment_sum(outer, seg, num_segments=n_labels + 1)[:n_labels]
    return jax.vmap(_frame_from_moments)(total, s1, s2)


def orient_towards(frame: PCAFrame, direction: Float[ArrayLike, " 3"]) -> PCAFrame:
    """The frame turned by pi about its axis 0 when axis 2 points against `direction`.

    Thesis section 5.2.2.3: with `direction = (0, 0, 1)` (the camera's optical axis) the
    surface's z axis points away from the camera. Right-handedness is kept (y and z flip).
    """
    direction = jnp.asarray(direction, frame.axes.dtype)
    flip = jnp.einsum("...i,i->...", frame.axes[..., :, 2], direction) < 0
    turn = jnp.broadcast_to(jnp.asarray([1.0, -1.0, -1.0], frame.axes.dtype), flip.shape + (3,))
    sign = jnp.where(flip[..., None], turn, 1.0)
    return eqx.tree_at(lambda f: f.axes, frame, frame.axes * sign[..., None, :])
