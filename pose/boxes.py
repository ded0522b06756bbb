"""Oriented bounding boxes from PCA (System 2's boxes) and their exact 3D IoU.

A box is a centre, a rotation whose columns are the box axes, and the full side lengths
along them. `box_from_pca` takes the points' extremes along the PCA axes (thesis section
5.2.3: min/max of the points in the PCA frame, corners mapped back to the input frame).
Corner `k` (0..7) is `center + R @ (s * extent / 2)` with `s_i = +1` if bit `i` of `k` is set,
else `-1` (x bit 0, y bit 1, z bit 2).

`box_iou` is exact: the intersection of two boxes is a convex polytope whose boundary is each
box's faces clipped by the other box's six half-spaces (Sutherland-Hodgman with a fixed number
of vertex slots); its volume follows from the divergence theorem, `V = (1/3) sum_f p_f . A_f`
over the clipped faces (`A_f` the face's area vector, `p_f` a point on it). A face of the
second box lying in a face plane of the first with the same outward normal is counted once.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from checks import check_rotation, check_true
from pose.pca import PCAFrame

__all__ = [
    "OrientedBox",
    "box_corners",
    "box_from_pca",
    "box_iou",
    "box_volume",
    "make_box",
]

_SIGNS = np.array([[1 if k & (1 << i) else -1 for i in range(3)] for k in range(8)], float)
# faces as corner indices, counter-clockwise seen from outside; outward normal axis and sign
_FACES = np.array(
    [[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]]
)
_FACE_AXIS = np.array([0, 0, 1, 1, 2, 2])
_FACE_SIGN = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
_SLOTS = 16  # vertex slots of a clipped face (a quad cut by 6 planes has at most 10)


class OrientedBox(eqx.Module):
    """An oriented box.

    **Fields:** `center` (`float[3]`), `rotation` (`float[3, 3]`, columns = box axes in the
    input frame), `extent` (`float[3]`, full side lengths along the axes, `>= 0`).
    """

    center: Float[Array, "*batch 3"]
    rotation: Float[Array, "*batch 3 3"]
    extent: Float[Array, "*batch 3"]


def make_box(center, rotation, extent) -> OrientedBox:
    """An `OrientedBox` from array-likes. **Raises:** `ValueError` for a centre or extent
    that is not finite, a negative extent, or a `rotation` that is not one (eagerly for
    concrete values, when the program runs for traced ones)."""
    center, rotation, extent = jnp.asarray(center), jnp.asarray(rotation), jnp.asarray(extent)
    if rotation.shape == (3, 3):
        rotation = check_rotation(rotation, jnp.result_type(rotation, jnp.float32),
                                  what="box rotation").astype(rotation.dtype)
    extent = check_true(jnp.all(jnp.isfinite(center)) & jnp.all(jnp.isfinite(extent))
                        & jnp.all(extent >= 0),
                        "box centre and extents must be finite, extents >= 0", extent)
    return OrientedBox(center, rotation, extent)


def box_corners(box: OrientedBox) -> Float[Array, "*batch 8 3"]:
    """The 8 corners (order in the module docstring)."""
    s = jnp.asarray(_SIGNS, box.center.dtype)  # (8, 3)
    s = jnp.broadcast_to(s, box.extent.shape[:-1] + (8, 3))
    local = s * box.extent[..., None, :] / 2  # (..., 8, 3)
    return box.center[..., None, :] + jnp.einsum("...ij,...kj->...ki", box.rotation, local)


def box_volume(box: OrientedBox) -> Float[Array, "*batch"]:
    return jnp.prod(box.extent, axis=-1)


def box_from_pca(
    points: Float[ArrayLike, "N 3"], weights: Bool[ArrayLike, " N"], frame: PCAFrame
) -> OrientedBox:
    """The box spanned by the extremes of the selected points along the PCA axes.

    **Arguments:** `points` (`float[N, 3]`), `weights` (`bool[N]`, which points), `frame`
    (their `PCAFrame`, e.g. from `pca`). An empty selection gives a zero box at the mean.
    """
    points = jnp.asarray(points)
    sel = jnp.asarray(weights).astype(bool)
    local = (points - frame.mean[None, :]) @ frame.axes  # coordinates along the axes
    big = jnp.asarray(jnp.finfo(points.dtype).max, points.dtype)
    lo = jnp.min(jnp.where(sel[:, None], local, big), axis=0)
    hi = jnp.max(jnp.where(sel[:, None], local, -big), axis=0)
    any_point = jnp.any(sel)
    lo = jnp.where(any_point, lo, 0)
    hi = jnp.where(any_point, hi, 0)
    center = frame.mean + frame.axes @ ((lo + hi) / 2)
    return OrientedBox(center=center, rotation=frame.axes, extent=hi - lo)


def _planes(box: OrientedBox):
    """Outward unit normals `(6, 3)` and offsets `(6,)`: inside is `n . x <= d`."""
    axes = box.rotation[:, _FACE_AXIS].T  # (6, 3)
    sign = jnp.asarray(_FACE_SIGN, box.center.dtype)
    n = axes * sign[:, None]
    d = n @ box.center + box.extent[_FACE_AXIS] / 2
    return n, d


def _face_polygons(box: OrientedBox):
    """The 6 faces as `(6, SLOTS, 3)` vertex arrays (4 used) and vertex counts."""
    c = box_corners(box)[jnp.asarray(_FACES)]  # (6, 4, 3)
    pad = jnp.zeros((6, _SLOTS - 4, 3), c.dtype)
    return jnp.concatenate([c, pad], axis=1), jnp.full((6,), 4, jnp.int32)


def _clip(poly, count, n, d, tol):
    """Sutherland-Hodgman: the convex polygon `poly[:count]` cut to `n . x <= d`."""
    idx = jnp.arange(_SLOTS)
    used = idx < count
    nxt = jnp.where(idx + 1 < count, idx + 1, 0)
    p, q = poly, poly[nxt]
    sp = poly @ n - d
    sq = sp[nxt]
    in_p = sp <= tol
    in_q = sq <= tol
    cross = used & (in_p != in_q)
    t = sp / jnp.where(cross, sp - sq, 1)
    hit = p + t[:, None] * (q - p)
    keep = jnp.stack([used & in_p, cross], axis=1).reshape(-1)  # (2 * SLOTS,)
    cand = jnp.stack([p, hit], axis=1).reshape(-1, 3)
    slot = jnp.cumsum(keep) - 1
    slot = jnp.where(keep & (slot < _SLOTS), slot, _SLOTS)
    out = jnp.zeros((_SLOTS, 3), poly.dtype).at[slot].set(cand, mode="drop")
    return out, jnp.minimum(jnp.sum(keep), _SLOTS).astype(jnp.int32)


def _clipped_faces_term(box: OrientedBox, other: OrientedBox, origin, tol, skip):
    """`sum_f p_f . A_f` over the faces of `box` clipped by `other` (faces in `skip` left out)."""
    polys, counts = _face_polygons(box)
    polys = polys - origin[None, None, :]
    n, d = _planes(other)
    d = d - n @ origin

    def one(poly, count):
        for k in range(6):
            poly, count = _clip(poly, count, n[k], d[k], tol)
        idx = jnp.arange(_SLOTS)
        used = idx < count
        nxt = jnp.where(idx + 1 < count, idx + 1, 0)
        area2 = jnp.sum(jnp.where(used[:, None], jnp.cross(poly, poly[nxt]), 0), axis=0)
        return jnp.where(count >= 3, jnp.dot(poly[0], area2) / 2, 0)

    terms = jax.vmap(one)(polys, counts)
    return jnp.sum(jnp.where(skip, 0, terms))


@jax.jit
def intersection_volume(a: OrientedBox, b: OrientedBox) -> Float[Array, ""]:
    """Exact volume of the intersection of two boxes (module docstring)."""
    dtype = a.center.dtype
    scale = jnp.maximum(jnp.max(a.extent), jnp.max(b.extent))
    scale = jnp.where(scale > 0, scale, 1)
    tol = scale * (1e-10 if dtype == jnp.float64 else 1e-5)
    origin = a.center
    na, da = _planes(a)
    nb, db = _planes(b)
    same = (nb @ na.T > 1 - 1e-9 if dtype == jnp.float64 else nb @ na.T > 1 - 1e-5) & (
        jnp.abs(db[:, None] - da[None, :]) <= tol
    )
    skip_b = jnp.any(same, axis=1)
    v = _clipped_faces_term(a, b, origin, tol, jnp.zeros((6,), bool))
    v = v + _clipped_faces_term(b, a, origin, tol, skip_b)
    return jnp.clip(v / 3, 0, jnp.minimum(box_volume(a), box_volume(b)))


@jax.jit
def box_iou(a: OrientedBox, b: OrientedBox) -> Float[Array, ""]:
    """Intersection over union of two oriented boxes (exact; 0 when both are flat)."""
    inter = intersection_volume(a, b)
    union = box_volume(a) + box_volume(b) - inter
    ok = union > 0
    return jnp.where(ok, inter / jnp.where(ok, union, 1), 0)
