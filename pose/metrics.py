"""Pose and segmentation metrics: the thesis' errors (eqs. 5.29-5.30) and per-object scores.

- `centroid_error`: `||c - c_gt||` (eq. 5.29).
- `axis_angle_error`: `acos(u . u_gt)` between two axes (eq. 5.30); `sign_free=True` takes
  `|u . u_gt|`, for axes defined up to sign (a surface normal versus a box axis).
- `euler_z_axis`: the z axis of `Rz(gamma) Ry(beta) Rx(alpha)` (eq. 5.31).
- `mosd_objects`: mOSD ground-truth labels to object ids (the README's merge rule).
- `object_scores`: per ground-truth object, the predicted cluster of highest IoU and its
  precision, recall and IoU over points (numpy, for evaluation).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from checks import check_true

__all__ = [
    "axis_angle_error",
    "centroid_error",
    "euler_z_axis",
    "mosd_objects",
    "object_scores",
]


def centroid_error(c: Float[ArrayLike, "*b 3"], c_gt: Float[ArrayLike, "*b 3"]):
    """Eq. 5.29: Euclidean distance between estimated and true centroids."""
    d = jnp.asarray(c) - jnp.asarray(c_gt)
    sq = jnp.sum(d * d, axis=-1)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1)), 0)


def axis_angle_error(
    u: Float[ArrayLike, "*b 3"], u_gt: Float[ArrayLike, "*b 3"], *, sign_free: bool = True
) -> Float[Array, "*b"]:
    """Eq. 5.30: the angle between two axes (normalised first), radians.

    Computed as `atan2(|u x v|, u . v)`, accurate near 0 and pi with finite gradients.
    **Raises:** `ValueError` (under `jit`, when it runs) for an axis that is zero or not finite.
    """
    u = jnp.asarray(u)
    v = jnp.asarray(u_gt, u.dtype)
    # a zero axis has no direction: atan2(0, 0) would report a perfect 0
    u = check_true(jnp.all(jnp.sum(u * u, -1) > 0) & jnp.all(jnp.sum(v * v, -1) > 0)
                   & jnp.all(jnp.isfinite(u)) & jnp.all(jnp.isfinite(v)),
                   "axis_angle_error: an axis is zero or not finite", u)
    cross = jnp.cross(u, v)
    s = jnp.sum(cross * cross, axis=-1)
    s = jnp.where(s > 0, jnp.sqrt(jnp.where(s > 0, s, 1)), 0)
    c = jnp.sum(u * v, axis=-1)
    if sign_free:
        c = jnp.abs(c)
    return jnp.arctan2(s, c)


def euler_z_axis(alpha, beta, gamma) -> Float[Array, "... 3"]:
    """Eq. 5.31: the third column of `Rz(gamma) Ry(beta) Rx(alpha)` (roll, pitch, yaw)."""
    a, b, g = jnp.asarray(alpha), jnp.asarray(beta), jnp.asarray(gamma)
    return jnp.stack(
        [
            jnp.cos(a) * jnp.sin(b) * jnp.cos(g) + jnp.sin(a) * jnp.sin(g),
            jnp.cos(a) * jnp.sin(b) * jnp.sin(g) - jnp.sin(a) * jnp.cos(g),
            jnp.cos(a) * jnp.cos(b),
        ],
        axis=-1,
    )


def mosd_objects(labels: ArrayLike) -> np.ndarray:
    """mOSD per-point labels to objects: `-1` NaN points (label 0), `0` the table (1-9),
    `k >= 1` the k-th object (labels `10 (k + 1) .. 10 (k + 1) + 9`), as the README merges."""
    labels = np.asarray(labels).astype(np.int64)
    out = np.where(labels >= 10, labels // 10 - 1, 0)
    return np.where(labels == 0, -1, out)


def object_scores(predicted: ArrayLike, truth: ArrayLike, *, objects: list[int] | None = None):
    """Per ground-truth object: the best predicted cluster by IoU, and its point scores.

    **Arguments:** `predicted` (`int[N]` cluster per point, `-1` none), `truth` (`int[N]`
    object per point, `-1`/`0` for background unless listed in `objects`), `objects` (the
    truth ids to score; default every id `>= 1`).

    **Returns:** a list of dicts `{object, cluster, points, precision, recall, iou}` (cluster
    `-1` and zeros when no cluster overlaps the object).
    """
    pred = np.asarray(predicted)
    gt = np.asarray(truth)
    ids = sorted(int(i) for i in np.unique(gt) if i >= 1) if objects is None else objects
    rows = []
    for obj in ids:
        g = gt == obj
        best = dict(object=obj, cluster=-1, points=int(g.sum()), precision=0.0, recall=0.0, iou=0.0)
        for c in np.unique(pred[g & (pred >= 0)]):
            p = pred == c
            inter = float(np.sum(p & g))
            union = float(np.sum(p | g))
            iou = inter / union
            if iou > best["iou"]:
                best.update(
                    cluster=int(c),
                    precision=inter / float(p.sum()),
                    recall=inter / float(g.sum()),
                    iou=iou,
                )
        rows.append(best)
    return rows
