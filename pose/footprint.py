"""Gravity-aligned boxes of objects resting on a plane: plane normal up, footprint rectangle.

An object standing on a plane `n . p + d = 0` (unit `n`) is boxed in a frame whose third axis
is the plane's normal turned to the cameras' side, `u = sigma n` with
`sigma = sign(mean_k (n . c_k + d))` over the camera centres `c_k` (so `h(p) = u . p + sigma d`
is a point's height above the plane, positive where the cameras are). With `(e_1, e_2)` an
orthonormal basis of the plane (`e_1 x e_2 = u`), a point's footprint is
`q = ((p - m) . e_1, (p - m) . e_2)`, `m` the projection of its cluster's mean on the plane
(centring keeps float32 coordinates small); the cluster's footprint is that of its points with
`h >= min_height` (default 0: all).

**Footprint rectangle.** For an angle `theta` in `[0, pi/2)` the rectangle with axes
`a_1 = (cos theta, sin theta)`, `a_2 = (-sin theta, cos theta)` spans the extremes of `q . a_1`
and `q . a_2`, sides `w = max q.a_1 - min q.a_1`, `v = max q.a_2 - min q.a_2` (`theta + pi/2`
gives the same rectangle). The objective `A(theta)` is the area `w v` (`criterion="area"`) or
the half perimeter `w + v` (`"perimeter"`, the gravity box's default: two faces of a box seen
as an L have a right-triangle hull, whose rectangle along the hypotenuse has the same area as
the one along the legs, twice the triangle's, but a longer perimeter, so only the perimeter
tells the object's edges). `A` is continuous and its minima lie where a side is collinear with
an edge of the footprint's convex hull, which a grid cannot hit exactly, so the search is
coarse to fine:
`coarse` equally spaced angles, then around each of the `candidates` best of them (distinct
local basins are kept apart so a near tie elsewhere is not lost), `levels` rounds of
`2 subdivisions + 1` angles spanning the previous spacing, each round dividing the spacing by
`subdivisions`. With the defaults (90, 4, 8, 5) the final spacing is
`(pi/2) / 90 / 8^5 ~ 5e-7` rad, and the objective found exceeds the minimum by at most
`|dA/dtheta| * spacing` inside the basin found. All per cluster at once: per-point
projections `(N, T)` reduced by segment min/max over cluster labels, static shapes throughout.

**Seen faces.** A side of the rectangle at `lo` along axis `a` (outward normal `-a`) is *seen*
when some camera's footprint `c` lies in front of its line within 60 degrees of the normal,
`-(c_a - lo) > 0.5 |c - s|` (`s` the side's midpoint; the same with `+a` at `hi`): a face seen
edge-on, or a side cut by an occluder, is not a face. Depth noise along the rays puts a seen
face's outermost points a few standard deviations in front of it, so with a `bandwidth` `h`
the seen side moves to the density mode of the points' coordinates along `a`: mean shift
`t <- sum_i w_i x_i / sum_i w_i`, `w_i = exp(-(x_i - t)^2 / 2 h^2)`, from the extreme, 12
steps. It is kept only where the density is a peak, `f(t) > 2 f(t + 3 h)` inwards (a plane
face, a cylinder's tangent), not for a flat profile (a sphere's side projects uniformly, by
Archimedes, and keeps its extreme); unseen sides (edges, cuts) keep their extremes.

**Box.** Height from the plane to the cluster's highest point, `H = max_i h(p_i)`; the box's
bottom face lies on the plane. Axes (columns of `rotation`): the footprint rectangle's longer
side, its shorter side, `u` (right-handed). Centre `m + e (c_1, c_2) + u H / 2`, `(c_1, c_2)`
the rectangle's centre (after the seen faces' modes). Without `bandwidth` the box holds every
point of its cluster.

**Known class extents** `(L, W, H_c)` (metres; `L, W` horizontal, `H_c` vertical): the box keeps
them, the longer of `L, W` along the rectangle's longer side, bottom on the plane. Along each
footprint axis `a` with visible span `[lo, hi]` (the rectangle's sides, seen faces at their
modes), the visible faces are the near faces, so the box
extends away from the cameras: only `lo` seen -> the box spans `[lo, lo + E_a]`; only `hi`
seen -> `[hi - E_a, hi]`; both or neither (the span is then the object's whole width, or no
face along `a` faces a camera) -> centred on the span. When `E_a >= hi - lo` the box covers
the visible points; a span wider than the class extent (a bigger object, noise) cannot be
covered and the box is centred on it. With several cameras this is the union of what each
sees: a face is near if any camera sees it.

**Masked results** (`valid = False`, box zeros, never NaN): a label with no point, or none
at least `min_height` above the plane (the footprint's points); non-finite
points (ignored, as if unlabelled); a cluster whose highest point is not above the plane; a
degenerate footprint (one point, or collinear points: the rectangle's shorter side below
`(1024 eps + 8 delta) s`, `delta` the search's last angle spacing and `s` the footprint's
size plus its distance from the origin). A non-unit-normalisable plane or non-finite plane or
camera raises (`eqx.error_if`, also under `jit`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_true
from pose.boxes import OrientedBox
from pose.cloud import compaction_index

__all__ = [
    "FootprintRectangles",
    "gravity_boxes",
    "footprint_rectangle",
    "footprint_rectangles",
    "plane_basis",
]


_COARSE, _CANDIDATES, _SUBDIVISIONS, _LEVELS = 90, 4, 8, 5  # the search's default sizes
_SHIFTS = 12  # mean-shift steps of a seen face
_HULL_DIRECTIONS = 16  # support directions of the hull prefilter's inscribed polygon
_PEAK = 2.0  # a seen face's density mode is at least this many times the density 3 h inside
_GRAZING = 0.5  # a face is seen by a camera within 60 degrees of its outward normal
_CHUNK_ELEMENTS = 2**20  # projections (points x 4 x angles) evaluated at once


def _final_spacing(coarse=_COARSE, subdivisions=_SUBDIVISIONS, levels=_LEVELS) -> float:
    """The angle spacing (rad) of the search's last round."""
    return math.pi / 2 / coarse / subdivisions**levels


class FootprintRectangles(eqx.Module):
    """Minimum-area rectangles of 2D point groups.

    **Fields:** `angle` (`float[C]`, in `[0, pi/2)`: the first side's direction
    `(cos, sin)`), `center` (`float[C, 2]`), `extent` (`float[C, 2]`, full side lengths along
    `(cos, sin)` and `(-sin, cos)`), `area` (`float[C]`), `count` (`int32[C]`, points).
    Empty groups give zeros.
    """

    angle: Float[Array, "*batch"]
    center: Float[Array, "*batch 2"]
    extent: Float[Array, "*batch 2"]
    area: Float[Array, "*batch"]
    count: Int[Array, "*batch"]


def plane_basis(up: Float[ArrayLike, " 3"]) -> tuple[Float[Array, " 3"], Float[Array, " 3"]]:
    """An orthonormal basis `(e_1, e_2)` of the plane normal to the unit `up`, `e_1 x e_2 = up`.

    `e_1` is `up x a` normalised, `a` the coordinate axis least aligned with `up` (never
    parallel, so the basis is well conditioned and depends smoothly on `up` near a given one).
    **Raises:** `ValueError` (under `jit`, when it runs) for an `up` that is zero or not finite.
    """
    up = jnp.asarray(up)
    up = check_true(jnp.all(jnp.isfinite(up)) & (jnp.sum(up * up) > 0),
                    "plane_basis: up must be a finite, non-zero vector", up)
    return _plane_basis(up)


def _plane_basis(up):
    """`plane_basis` without its check (`gravity_boxes`: a failed plane is flagged there)."""
    a = jnp.eye(3, dtype=up.dtype)[jnp.argmin(jnp.abs(up))]
    e1 = jnp.cross(up, a)
    e1 = e1 / jnp.linalg.norm(e1)
    return e1, jnp.cross(up, e1)


def _spans(q, seg, has, n_labels, angles):
    """Rectangle sides for per-label angles `(C, T)`: `(lo, hi)` along `a_1` and `a_2`.

    `seg` sorted (the caller orders the points by label), so the four extremes are one
    sorted segment max of `(u, -u, v, -v)`; the trigonometry is per label and angle, not per
    point.
    """
    t = angles.shape[1]
    own = jnp.clip(seg, 0, n_labels - 1)
    cos, sin = jnp.cos(angles)[own], jnp.sin(angles)[own]  # (N, T)
    u = q[:, :1] * cos + q[:, 1:] * sin
    v = -q[:, :1] * sin + q[:, 1:] * cos
    big = jnp.asarray(jnp.finfo(q.dtype).max, q.dtype)
    member = (seg < n_labels)[:, None]
    stacked = jnp.where(member, jnp.concatenate([u, -u, v, -v], axis=1), -big)
    ext = jax.ops.segment_max(stacked, seg, n_labels + 1, indices_are_sorted=True)[:n_labels]
    # empty labels: zeros, so no `big - (-big)` overflow reaches an area
    ext = jnp.where(has[:, None], ext, 0)
    hi1, lo1, hi2, lo2 = ext[:, :t], -ext[:, t : 2 * t], ext[:, 2 * t : 3 * t], -ext[:, 3 * t :]
    return lo1, hi1, lo2, hi2


def _search(q, seg, has, n_labels, criterion, coarse, candidates, subdivisions, levels):
    """The coarse-to-fine angle search on label-sorted points: `(theta, lo1, hi1, lo2, hi2)`."""
    dtype = q.dtype

    def direct(angles):
        lo1, hi1, lo2, hi2 = _spans(q, seg, has, n_labels, angles)
        if criterion == "area":
            return (hi1 - lo1) * (hi2 - lo2)
        return (hi1 - lo1) + (hi2 - lo2)

    # at most `_CHUNK_ELEMENTS` projections at once: a large cloud's angles are evaluated in
    # chunks (`lax.map`), so the program's working memory stays small (on the CPU a working
    # set beyond the allocator's mmap threshold is mapped afresh, and page-faulted, on every
    # call)
    per = max(1, _CHUNK_ELEMENTS // (4 * max(q.shape[0], 1)))

    def objective(angles):
        t = angles.shape[1]
        if t <= per:
            return direct(angles)
        chunks = -(-t // per)
        padded = jnp.concatenate(
            [angles, jnp.broadcast_to(angles[:, -1:], (n_labels, chunks * per - t))], axis=1
        )
        out = lax.map(direct, padded.reshape(n_labels, chunks, per).transpose(1, 0, 2))
        return out.transpose(1, 0, 2).reshape(n_labels, chunks * per)[:, :t]

    step = jnp.pi / 2 / coarse
    grid = jnp.arange(coarse, dtype=dtype) * step
    a0 = objective(jnp.broadcast_to(grid, (n_labels, coarse)))  # (C, G)
    # local minima of the sampled (periodic) area first, so candidates are distinct basins
    is_min = (a0 <= jnp.roll(a0, 1, axis=1)) & (a0 <= jnp.roll(a0, -1, axis=1))
    scale = jnp.max(a0, axis=1, keepdims=True) + 1
    k = min(candidates, coarse)
    _, idx = lax.top_k(-(a0 + jnp.where(is_min, 0, 2 * scale)), k)
    best = grid[idx]  # (C, k)
    j = jnp.arange(-subdivisions, subdivisions + 1, dtype=dtype) / subdivisions
    for _ in range(levels):
        trial = (best[:, :, None] + step * j[None, None, :]).reshape(n_labels, -1)
        a = objective(trial).reshape(n_labels, k, -1)
        pick = jnp.argmin(a, axis=2)
        best = jnp.take_along_axis(trial.reshape(n_labels, k, -1), pick[..., None], 2)[..., 0]
        step = step / subdivisions
    final = objective(best)  # (C, k)
    theta = jnp.take_along_axis(best, jnp.argmin(final, axis=1)[:, None], 1)[:, 0]
    theta = jnp.mod(theta, jnp.pi / 2)
    lo1, hi1, lo2, hi2 = (x[:, 0] for x in _spans(q, seg, has, n_labels, theta[:, None]))
    return theta, lo1, hi1, lo2, hi2


def _hull_tiers(hull_slots: int) -> tuple[int, ...]:
    """The packed sizes for the hull candidates, ascending: `hull_slots // 4` and
    `hull_slots // 2` (those of at least 32 slots) and `hull_slots`."""
    sizes = {s for s in (hull_slots // 4, hull_slots // 2) if s >= 32} | {hull_slots}
    return tuple(sorted(sizes))


def _hull_candidates(q, seg, n_labels, directions=_HULL_DIRECTIONS):
    """Whether each point may be a vertex of its group's convex hull (Akl-Toussaint).

    The group's support points along `directions` equally spaced directions (the first point,
    in order, attaining each maximum of `q . d_k`), taken in the directions' counterclockwise
    order, are vertices of a convex polygon inscribed in the group's hull. A point strictly
    inside it, `cross(v_{k+1} - v_k, q - v_k) > tol |v_{k+1} - v_k|` for every edge of nonzero
    length (`tol` 64 eps times the group's size), is interior to the hull, so it attains no
    extreme of any projection `q . a` and no rectangle depends on it. `bool[N]`: members
    not so excluded (every hull vertex among them).
    """
    dtype = q.dtype
    n = q.shape[0]
    ang = jnp.arange(directions, dtype=dtype) * (2 * jnp.pi / directions)
    d = jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=1)  # (D, 2)
    proj = q @ d.T  # (N, D)
    member = seg < n_labels
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    top = jax.ops.segment_max(
        jnp.where(member[:, None], proj, -big), seg, n_labels + 1, indices_are_sorted=True
    )  # (C + 1, D)
    at_top = member[:, None] & (proj == top[seg])
    first = jax.ops.segment_min(
        jnp.where(at_top, jnp.arange(n)[:, None], n), seg, n_labels + 1, indices_are_sorted=True
    )[:n_labels]
    v = q[jnp.clip(first, 0, n - 1)]  # (C, D, 2) the inscribed polygon, counterclockwise
    e = jnp.roll(v, -1, axis=1) - v
    length = jnp.sqrt(jnp.sum(e**2, axis=2))  # (C, D)
    # the group's size: its largest support value (a member reaches it, so it is finite)
    scale = jnp.max(jnp.abs(jnp.where(top > -big, top, 0)), axis=1)[:n_labels]
    tol = 64 * jnp.finfo(dtype).eps * scale  # (C,)
    own = jnp.clip(seg, 0, n_labels - 1)
    rel = q[:, None, :] - v[own]  # (N, D, 2)
    eo = e[own]
    cross = eo[..., 0] * rel[..., 1] - eo[..., 1] * rel[..., 0]
    inside = jnp.all((length[own] == 0) | (cross > tol[own][:, None] * length[own]), axis=1)
    return member & ~inside


def footprint_rectangles(
    q: Float[ArrayLike, "N 2"],
    labels: Int[ArrayLike, " N"],
    n_labels: int,
    *,
    criterion: str = "area",
    coarse: int = _COARSE,
    candidates: int = _CANDIDATES,
    subdivisions: int = _SUBDIVISIONS,
    levels: int = _LEVELS,
    hull_slots: int | None = None,
) -> FootprintRectangles:
    """The minimum-area (or minimum-perimeter) enclosing rectangle of each group `labels == c`.

    Coarse-to-fine search over the angle (module docstring); label `-1`, labels `>= n_labels`
    and non-finite points belong to no group.

    **Arguments:** `q` (`float[N, 2]`, any planar frame, metres), `labels` (`int[N]`),
    `n_labels` (static), static `criterion` (`"area"`: `w h`; `"perimeter"`: `w + h`), the
    search's static sizes `coarse`, `candidates`, `subdivisions`, `levels`, and static
    `hull_slots`: `None` searches over every point; an int first drops the points that are
    no group's hull vertex (an inscribed polygon's interior, Akl-Toussaint) and searches
    over the rest only, packed into the smallest of `hull_slots // 4`, `hull_slots // 2`
    and `hull_slots` slots that holds them (all points when none does; a `lax.switch`, so
    under `vmap` every search runs): the same rectangles, in less time when the groups are
    dense.

    **Returns:** `FootprintRectangles` with a leading axis of `n_labels`, in `q`'s frame.
    """
    q = jnp.asarray(q)
    labels = jnp.asarray(labels)
    dtype = q.dtype
    ok = (labels >= 0) & (labels < n_labels) & jnp.all(jnp.isfinite(q), axis=1)
    seg = jnp.where(ok, labels, n_labels)
    q = jnp.where(ok[:, None], q, 0)
    # ordered by label: every angle's extremes are then sorted segment reductions
    order = jnp.argsort(seg, stable=True)
    seg, q = seg[order], q[order]
    count = jax.ops.segment_sum(
        (seg < n_labels).astype(jnp.int32), seg, n_labels + 1, indices_are_sorted=True
    )[:n_labels]
    has = count > 0

    if criterion not in ("area", "perimeter"):
        raise ValueError(f"criterion must be 'area' or 'perimeter', got {criterion!r}")

    search = (criterion, coarse, candidates, subdivisions, levels)
    if hull_slots is None or hull_slots >= q.shape[0]:
        theta, lo1, hi1, lo2, hi2 = _search(q, seg, has, n_labels, *search)
    else:
        # only the hull's vertices bound a rectangle: the search runs on the points that may
        # be one, packed in order into `hull_slots` slots, when they fit (the same extremes,
        # so the same rectangles)
        keep = _hull_candidates(q, seg, n_labels)
        tiers = _hull_tiers(hull_slots)
        kept = jnp.sum(keep, dtype=jnp.int32)

        def packed(slots):
            def run():
                slot, _ = compaction_index(keep, slots)
                q_k = jnp.zeros((slots, 2), dtype).at[slot].set(q, mode="drop")
                seg_k = jnp.full((slots,), n_labels, seg.dtype).at[slot].set(seg, mode="drop")
                return _search(q_k, seg_k, has, n_labels, *search)

            return run

        branches = [packed(s) for s in tiers] + [lambda: _search(q, seg, has, n_labels, *search)]
        tier = sum((kept > s).astype(jnp.int32) for s in tiers)
        theta, lo1, hi1, lo2, hi2 = lax.switch(tier, branches)

    cos, sin = jnp.cos(theta), jnp.sin(theta)
    m1, m2 = (lo1 + hi1) / 2, (lo2 + hi2) / 2
    center = jnp.stack([m1 * cos - m2 * sin, m1 * sin + m2 * cos], axis=1)
    extent = jnp.stack([hi1 - lo1, hi2 - lo2], axis=1)
    theta = jnp.where(has, theta, 0)
    return FootprintRectangles(
        angle=theta, center=center, extent=extent, area=extent[:, 0] * extent[:, 1], count=count
    )


def footprint_rectangle(
    q: Float[ArrayLike, "N 2"], mask: Bool[ArrayLike, " N"] | None = None, **search
) -> FootprintRectangles:
    """The minimum-area (or -perimeter) enclosing rectangle of the selected 2D points
    (`footprint_rectangles` with one group; same keywords); unbatched fields."""
    q = jnp.asarray(q)
    mask = jnp.ones(q.shape[0], bool) if mask is None else jnp.asarray(mask, bool)
    rect = footprint_rectangles(q, jnp.where(mask, 0, -1), 1, **search)
    return jax.tree.map(lambda x: x[0], rect)


def gravity_boxes(
    points: Float[ArrayLike, "N 3"],
    labels: Int[ArrayLike, " N"],
    n_labels: int,
    coefficients: Float[ArrayLike, " 4"],
    cameras: Float[ArrayLike, "K 3"] | Float[ArrayLike, " 3"],
    extents: Float[ArrayLike, " 3"] | None = None,
    *,
    criterion: str = "perimeter",
    bandwidth: float | Float[ArrayLike, ""] | None = None,
    min_height: float | Float[ArrayLike, ""] = 0.0,
    hull_slots: int | None = None,
) -> tuple[OrientedBox, Bool[Array, " C"]]:
    """A gravity-aligned box for each label `0..n_labels-1` (module docstring).

    **Arguments:**

    - `points`: `float[N, 3]`, in any frame (metres); `labels`: `int[N]` (`-1` none).
    - `n_labels`: static number of box slots `C`.
    - `coefficients`: `float[4]`, the supporting plane `(n, d)` in the points' frame (`n` need
      not be unit).
    - `cameras`: `float[K, 3]` (or `float[3]`), camera centres in the points' frame.
    - `extents`: optional `float[3]` `(L, W, H)` known class extents (metres); `None` fits the
      extents to the points.
    - `criterion`: static, the footprint rectangle's objective, `"perimeter"` or `"area"`.
    - `bandwidth`: `None` (the sides at the footprint's extremes) or the mean-shift kernel's
      width `h` (m, traced) for the seen faces (module docstring).
    - `min_height`: the footprint takes the points at least this high above the plane (m,
      traced; the height `H` takes them all).
    - `hull_slots`: static, passed to `footprint_rectangles` (the same boxes).

    **Returns:** `(boxes, valid)`: `OrientedBox` with leading axis `C` (axes: footprint long
    side, short side, up) and `bool[C]`; invalid slots are zero boxes.
    """
    points = jnp.asarray(points)
    dtype = points.dtype
    labels = jnp.asarray(labels)
    coefficients = jnp.asarray(coefficients, dtype)
    cameras = jnp.atleast_2d(jnp.asarray(cameras, dtype))
    norm = jnp.linalg.norm(coefficients[:3])
    coefficients = eqx.error_if(
        coefficients,
        ~jnp.all(jnp.isfinite(coefficients)) | ~(norm > 0),
        "gravity_boxes: the plane coefficients must be finite with a nonzero normal",
    )
    cameras = eqx.error_if(
        cameras, ~jnp.all(jnp.isfinite(cameras)), "gravity_boxes: non-finite camera centre"
    )
    n = coefficients[:3] / norm
    d = coefficients[3] / norm
    sigma = jnp.where(jnp.mean(cameras @ n + d) < 0, -1, 1).astype(dtype)
    up, d_up = sigma * n, sigma * d
    e1, e2 = _plane_basis(up)

    ok = (labels >= 0) & (labels < n_labels) & jnp.all(jnp.isfinite(points), axis=1)
    seg = jnp.where(ok, labels, n_labels)
    # ordered by label, so every per-label reduction below is a sorted segment reduction
    order = jnp.argsort(seg, stable=True)
    ok, seg, points, labels = ok[order], seg[order], points[order], labels[order]
    pts = jnp.where(ok[:, None], points, 0)
    w = ok.astype(dtype)
    count = jax.ops.segment_sum(w, seg, n_labels + 1, indices_are_sorted=True)[:n_labels]
    has = count > 0
    mean = jax.ops.segment_sum(pts, seg, n_labels + 1, indices_are_sorted=True)[:n_labels]
    mean = mean / jnp.where(has, count, 1)[:, None]
    m = mean - (mean @ up + d_up)[:, None] * up[None, :]  # the mean's foot on the plane
    own = jnp.clip(seg, 0, n_labels - 1)
    rel = pts - m[own]
    q = jnp.stack([rel @ e1, rel @ e2], axis=1)
    heights = rel @ up  # m lies on the plane, so this is h(p)
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    top = jax.ops.segment_max(
        jnp.where(ok, heights, -big), seg, n_labels + 1, indices_are_sorted=True
    )[:n_labels]
    top = jnp.where(has, top, 0)

    # the footprint: points at least `min_height` above the plane (ground noise that the
    # plane fit left over, clustered with an object, would widen it)
    foot = ok & (heights >= jnp.asarray(min_height, dtype))
    wf = foot.astype(dtype)
    rect = footprint_rectangles(
        q, jnp.where(foot, labels, -1), n_labels, criterion=criterion, hull_slots=hull_slots
    )
    cos, sin = jnp.cos(rect.angle), jnp.sin(rect.angle)
    a1 = cos[:, None] * e1[None, :] + sin[:, None] * e2[None, :]  # (C, 3)
    a2 = -sin[:, None] * e1[None, :] + cos[:, None] * e2[None, :]
    axes2 = jnp.stack([a1, a2], axis=1)  # (C, 2, 3)
    centre2 = rect.center[:, 0:1] * e1[None, :] + rect.center[:, 1:2] * e2[None, :]  # from m
    half = rect.extent / 2  # (C, 2): the sides at -half and +half along a_1, a_2
    # camera coordinates along a_1, a_2 relative to the rectangle's centre: a side is seen by
    # a camera in front of its line
    cam = (
        jnp.einsum("kj,caj->cka", cameras, axes2)
        - jnp.einsum("cj,caj->ca", m + centre2, axes2)[:, None, :]
    )  # (C, K, 2)
    # ... and within `acos(_GRAZING)` of its outward normal (a face seen edge-on, or whose
    # rectangle side is an occluded cut rather than the face, gives no face)
    other = cam[..., ::-1]  # the coordinate along the side's line
    out_lo = -(cam + half[:, None, :])
    out_hi = cam - half[:, None, :]
    seen_lo = jnp.any(out_lo > _GRAZING * jnp.sqrt(out_lo**2 + other**2), axis=1)
    seen_hi = jnp.any(out_hi > _GRAZING * jnp.sqrt(out_hi**2 + other**2), axis=1)

    lo, hi = -half, half
    if bandwidth is not None:
        # seen faces: from the noisy extreme, mean shift up to the face's density mode
        h = jnp.asarray(bandwidth, dtype)
        x = jnp.einsum("nj,naj->na", rel - centre2[own], axes2[own])  # (N, 2)
        xs = jnp.concatenate([x, x], axis=1)  # (N, 4): lo_1, lo_2, hi_1, hi_2
        t = jnp.concatenate([lo, hi], axis=1)  # (C, 4)
        for _ in range(_SHIFTS):
            wgt = jnp.exp(-0.5 * ((xs - t[own]) / h) ** 2) * wf[:, None]
            num = jax.ops.segment_sum(
                wgt * xs, seg, n_labels + 1, indices_are_sorted=True
            )[:n_labels]
            den = jax.ops.segment_sum(wgt, seg, n_labels + 1, indices_are_sorted=True)[:n_labels]
            t = jnp.where(den > 0, num / jnp.where(den > 0, den, 1), t)
        # a face is a peak: the density at the mode well above the density `3 h` further in
        # (a sphere's side, whose projected density is flat, keeps its extreme)
        inward = jnp.concatenate([jnp.ones_like(lo), -jnp.ones_like(hi)], axis=1) * 3 * h

        def density(at):
            k = jnp.exp(-0.5 * ((xs - at[own]) / h) ** 2) * wf[:, None]
            return jax.ops.segment_sum(k, seg, n_labels + 1, indices_are_sorted=True)[:n_labels]

        peaked = density(t) > _PEAK * density(t + inward)
        lo_m, hi_m = t[:, :2], t[:, 2:]
        lo = jnp.where(seen_lo & peaked[:, :2], jnp.clip(lo_m, lo, hi), lo)
        hi = jnp.where(seen_hi & peaked[:, 2:], jnp.clip(hi_m, lo, hi), hi)
        # a thin footprint whose two seen faces' modes cross keeps its extremes
        crossed = lo >= hi
        lo, hi = jnp.where(crossed, -half, lo), jnp.where(crossed, half, hi)
    mid, span = (lo + hi) / 2, hi - lo
    centre2 = centre2 + jnp.einsum("ca,caj->cj", mid, axes2)

    long_first = span[:, 0] >= span[:, 1]
    # the longer side first; (a_2, -a_1, u) keeps the frame right-handed
    ax1 = jnp.where(long_first[:, None], a1, a2)
    ax2 = jnp.where(long_first[:, None], a2, -a1)

    def ordered(v):  # (C, 2) along (a_1, a_2) -> along (ax1, ax2)
        return jnp.where(long_first[:, None], v, v[:, ::-1])

    span = ordered(span)
    seen_lo, seen_hi = ordered(seen_lo), ordered(seen_hi)
    # (ax1, ax2) = (a_2, -a_1) when swapped: the second axis's sides trade places
    swap = ~long_first[:, None] & (jnp.arange(2) == 1)[None, :]
    seen_lo, seen_hi = jnp.where(swap, seen_hi, seen_lo), jnp.where(swap, seen_lo, seen_hi)
    axes2 = jnp.stack([ax1, ax2], axis=1)

    eps = jnp.finfo(dtype).eps
    size = jnp.max(rect.extent, axis=1)
    scale = size + jnp.linalg.norm(mean, axis=1) + jnp.abs(d_up)
    # a collinear footprint's thin side is its length times the angle's error, at most half
    # the search's last spacing; float rounding adds a few eps of the coordinates' scale
    tol = (1024 * eps + 8 * _final_spacing()) * scale
    valid = (
        has & (rect.count > 0) & (top > tol) & (jnp.min(rect.extent, axis=1) > tol) & (size > tol)
    )

    if extents is None:
        ext = jnp.concatenate([span, top[:, None]], axis=1)
        centre = m + centre2 + up[None, :] * (top / 2)[:, None]
    else:
        extents = jnp.asarray(extents, dtype)
        extents = eqx.error_if(
            extents,
            ~jnp.all(jnp.isfinite(extents) & (extents > 0)),
            "gravity_boxes: class extents must be finite and positive",
        )
        horiz = jnp.stack(
            [jnp.maximum(extents[0], extents[1]), jnp.minimum(extents[0], extents[1])]
        )
        half = span / 2
        offset = jnp.where(
            seen_lo & ~seen_hi,
            -half + horiz[None, :] / 2,
            jnp.where(seen_hi & ~seen_lo, half - horiz[None, :] / 2, 0),
        )  # (C, 2)
        ext = jnp.concatenate(
            [jnp.broadcast_to(horiz, span.shape), jnp.broadcast_to(extents[2], top.shape)[:, None]],
            axis=1,
        )
        centre = (
            m + centre2 + jnp.einsum("ca,caj->cj", offset, axes2) + up[None, :] * (extents[2] / 2)
        )
    rotation = jnp.stack([ax1, ax2, jnp.broadcast_to(up, ax1.shape)], axis=2)
    box = OrientedBox(
        center=jnp.where(valid[:, None], centre, 0),
        rotation=jnp.where(valid[:, None, None], rotation, jnp.eye(3, dtype=dtype)),
        extent=jnp.where(valid[:, None], ext, 0),
    )
    return box, valid
