"""System 1 (thesis section 5.2.2): the pose of a rectangular-prism object's best surface.

Per frame: z limit (eq. 5.16) -> hue filter (eq. 5.17) -> voxel grid -> normals (eq. 5.18) ->
region growing (section 5.2.2.2) -> surfaces with at least `min_surface_points` points (eq.
5.19) -> PCA per surface, its z axis turned away from the camera -> edge lengths and face
centre (eq. 5.20, or the extent box below) -> rectangle test against the model's faces ->
sigmoid scores and their product (eqs. 5.22-5.23) -> the best surface, and the object centre
half the model depth behind its face centre. Over frames: the mean of the positions (eq.
5.24) and the chordal L2 mean of the orientations (eqs. 5.25-5.28, `pose.rotation_averaging`).

Interpretations where the thesis leaves a choice (all options in `System1Config`):

- Order: the thesis voxelises first; here the z limit and hue filter (per-point masks) come
  first, so the fixed voxel capacity holds only surviving points. The results differ only in
  voxels straddling a filter boundary (whose centroid and mean colour mix kept and dropped
  points).
- Edge lengths and face centre (`extents`): eq. 5.20 doubles the farthest distance from the
  PCA mean, which equals the face's edges only when the mean is the face's centre. Camera
  sampling is uneven over an oblique face (more points at its near end), which moves the
  mean towards the near end and lengthens `2 max|x|`. The default `"box"` takes the extents
  `max - min` of the points along the face's in-plane axes, and the centre of that box as
  the face centre; the in-plane axes are the PCA axes turned to the least-area box, since PCA
  leaves them arbitrary on a square face. `"symmetric"` is eq. 5.20 as printed.
- Rectangle test: a surface matches a model face `(a, b)`, `a >= b`, when `|w - a| <= tol a`
  and `|h - b| <= tol b` (the closest match wins). A partly hidden face is not a rectangle:
  the centre of its visible part is not its centre, and nothing in one view says which end
  is hidden. Surfaces with one matching edge and the other short are flagged `partial`; they
  are left out of the selection, or (`partial_faces="visibility"`) placed from the end that
  the camera's rays show to be a real edge (rays through the strip past it see what lies
  behind the face plane) while past the other end an occluder hides the rest.
- Score inputs: `d` is the distance of the surface centroid from the origin of the robot's base
  (global) frame, `a` the angle between the surface normal and that frame's horizontal plane
  (0 for a vertical face, pi/2 for a horizontal one), `ptc` the surface's point count, with
  eq. 5.22's constants. Eq. 5.22's sigmoid spans `(-1, 1)` while the text maps each
  criterion to `[0, 1]`; with signed factors the product (eq. 5.23) ranks a surface poor in two
  criteria (two negative factors) above one poor in one. `score_range="unit"` (default) maps
  each to `(s + 1) / 2`, the logistic `1 / (1 + exp(6 (x0 - x) / scale))`; `"signed"` is eq.
  5.22 as printed.
- The object centre is the face centre plus `D / 2` along the surface's z axis, with `D` the
  model dimension behind the matched face.
- A rectangle's PCA frame is defined up to a half turn about its normal; frames are aligned
  to a reference frame's before averaging (eq. 5.28 needs rotations within pi/2 of each other).
- Degraded results: a capacity overflow (voxels, neighbours, normals) or a region growing
  that did not converge within `max_iterations` sets `degraded`; the answer is then computed
  from an incomplete cloud or an unfinished segmentation and may be wrong although `found`.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_count, check_options, check_pose, is_concrete
from pose.cloud import Cloud
from pose.filters import hue_filter, pass_through
from pose.neighbours import knn, radius_neighbours
from pose.normals import Normals, estimate_normals
from pose.pca import PCAFrame, orient_towards, pca_per_label
from pose.region_growing import Segments, region_growing
from pose.rotation_averaging import (
    masked_chordal_l2_mean,
    matrix_to_quaternion,
    quaternion_to_matrix,
)
from pose.voxel import voxel_downsample

__all__ = [
    "FramePose",
    "Surfaces",
    "System1Config",
    "System1Frame",
    "average_poses",
    "detect_surfaces",
    "sigmoid_score",
    "system1",
]


class System1Config(eqx.Module):
    """Options of System 1 (numbers traced; sizes, capacities and modes static).

    Filters: `leaf` (m), `z_limit` (m), `use_hue` with `hue_low`, `hue_high` (degrees,
    wrapping when `low > high`), `min_saturation`, `min_value`. Normals: `normal_radius` (m).
    Region growing: `neighbour_radius` (m), `n_neighbours` (PCL's 30), `neighbours`
    (`"knn"`: the nearest within the radius, PCL's semantics; `"radius"`: any within it),
    `smoothness` (rad), `curvature_threshold`, `min_segment_size`. Surfaces:
    `min_surface_points` (eq. 5.19's `N_th`), `dims` (the model's three edge lengths, m),
    `rect_tolerance` (relative), `extents` (`"box"`: a surface's edge lengths are the
    extents `max - min` of its points along its in-plane axes, the PCA x and y turned about
    z by the one of `box_angles` angles in `[-pi/4, pi/4]` that gives the least-area box
    (PCA leaves the in-plane axes of a square face arbitrary), and its face centre is the
    centre of that box; `"symmetric"`: eq. 5.20's `w = 2 max|x|`, `h = 2 max|y|` about the
    PCA mean along the PCA axes, the mean being the face centre). Scores (eq. 5.22):
    `d0, d_scale, a0, a_scale, n0, n_scale`, `score_range` (`"unit"`: each sigmoid mapped
    affinely from `(-1, 1)` to `(0, 1)` before the product, eq. 5.23; `"signed"`: eq. 5.22
    as printed), `T_base_cam` (camera-to-base 4x4). Partly hidden faces: `partial_faces`
    (`"reject"`: left out; `"visibility"`: the best `max_partial` are placed from their
    unoccluded edge by the camera rays of the raw cloud, `_place_partial`, with
    `visibility_margin` (m), `max_seen_through` (share of rays) and `min_rays`).
    Boundary refinement (`_refine_labels`): `refine_rounds` rounds (0: the region-growing
    labels as they are), `refine_distance` (m).
    Capacities: `capacity` (voxel slots; the default holds a full 640x480 frame at 1 cm
    voxels), `max_segments`, `max_iterations` (label-propagation rounds), `max_candidates`.
    """

    leaf: float = 0.01
    z_limit: float = 3.0
    hue_low: float = 0.0
    hue_high: float = 360.0
    min_saturation: float = 0.0
    min_value: float = 0.0
    normal_radius: float = 0.03
    neighbour_radius: float = 0.03
    smoothness: float = float(np.deg2rad(5.0))
    curvature_threshold: float = 0.05
    min_surface_points: int = 100
    dims: tuple[float, float, float] = (0.6, 0.2, 0.2)
    rect_tolerance: float = 0.15
    d0: float = 0.3
    d_scale: float = 3.0
    a0: float = 0.0
    a_scale: float = 1.0
    n0: float = 1000.0
    n_scale: float = 20000.0
    T_base_cam: tuple = tuple(map(tuple, np.eye(4).tolist()))
    visibility_margin: float = 0.02
    max_seen_through: float = 0.1
    min_rays: int = 10
    refine_distance: float = 0.02
    min_slant: float = 0.2
    box_trim: float = 0.01
    max_plane_rms: float = 0.015
    use_hue: bool = eqx.field(static=True, default=False)
    n_neighbours: int = eqx.field(static=True, default=30)
    neighbours: str = eqx.field(static=True, default="knn")
    extents: str = eqx.field(static=True, default="box")
    box_angles: int = eqx.field(static=True, default=45)
    partial_faces: str = eqx.field(static=True, default="reject")
    max_partial: int = eqx.field(static=True, default=4)
    score_range: str = eqx.field(static=True, default="unit")
    min_segment_size: int = eqx.field(static=True, default=50)
    capacity: int = eqx.field(static=True, default=131072)
    max_segments: int = eqx.field(static=True, default=64)
    max_iterations: int = eqx.field(static=True, default=256)
    max_candidates: int = eqx.field(static=True, default=256)
    refine_rounds: int = eqx.field(static=True, default=2)
    split_bent: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        # concrete numbers are checked when the config is made (traced ones, a config built
        # under `jit`, are not): System 1's compiled program then needs no checks of its own
        for name, allowed in (("neighbours", ("knn", "radius")), ("extents", ("box", "symmetric")),
                              ("partial_faces", ("reject", "visibility")),
                              ("score_range", ("unit", "signed"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"System1Config.{name} must be one of {allowed}, got "
                                 f"{getattr(self, name)!r}")
        positive = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        nonneg = (lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0")
        share = (lambda v: (v >= 0) & (v <= 1), "in [0, 1]")
        hue = (lambda v: (v >= 0) & (v <= 360), "a hue in [0, 360] degrees")
        check_options(
            "System1Config", leaf=(self.leaf, *positive), z_limit=(self.z_limit, *positive),
            normal_radius=(self.normal_radius, *positive),
            neighbour_radius=(self.neighbour_radius, *positive),
            smoothness=(self.smoothness, lambda v: (v >= 0) & (v <= np.pi), "in [0, pi]"),
            curvature_threshold=(self.curvature_threshold, *nonneg),
            hue_low=(self.hue_low, *hue), hue_high=(self.hue_high, *hue),
            min_saturation=(self.min_saturation, *share), min_value=(self.min_value, *share),
            dims=(self.dims, lambda v: (np.shape(v) == (3,)) & np.all(np.isfinite(v) & (v > 0)),
                  "3 finite lengths > 0"),
            rect_tolerance=(self.rect_tolerance, *nonneg), d_scale=(self.d_scale, *positive),
            a_scale=(self.a_scale, *positive), n_scale=(self.n_scale, *positive),
            visibility_margin=(self.visibility_margin, *nonneg),
            max_seen_through=(self.max_seen_through, *share),
            refine_distance=(self.refine_distance, *nonneg), box_trim=(self.box_trim, *nonneg),
            max_plane_rms=(self.max_plane_rms, *positive),
        )
        if all(is_concrete(v) for v in jax.tree.leaves(self.T_base_cam)):
            # a pose often computed in float32 and stored as Python floats: float32's tolerance
            check_pose(np.asarray(self.T_base_cam, np.float64), np.float32,
                       what="System1Config.T_base_cam", convert=False)
        for name in ("n_neighbours", "box_angles", "min_segment_size", "capacity",
                     "max_segments", "max_iterations", "max_candidates"):
            check_count(getattr(self, name), f"System1Config.{name}")
        for name in ("max_partial", "refine_rounds"):
            check_count(getattr(self, name), f"System1Config.{name}", 0)


class Surfaces(eqx.Module):
    """The candidate surfaces of one frame (`C = max_segments` slots, segment order).

    All in the camera frame (m). **Fields:** `frames` (`PCAFrame`, z away from the camera),
    `lower`, `upper` (`float[C, 2]`: the least and greatest coordinates of the surface's
    points along its PCA x and y axes, relative to the PCA mean), `width`, `height` (the edge
    lengths, `config.extents`), `centre` (`float[C, 3]`: the face centre, on the surface's
    plane through the PCA mean), `count` (points), `is_rectangle` (the edge lengths match a
    model face `(a, b)`: `|w - a| <= tol a` and `|h - b| <= tol b`), `partial` (not a
    rectangle, but one edge matches a model edge and the other is shorter than its model
    edge by more than `tol`: a face that may be partly hidden), `short_axis` (0: x, 1: y) and
    `short_model` (m) of a partial surface (its short extent and the model edge it stands
    for), `placed` (a partial surface whose face centre was placed from its unoccluded edge,
    `partial_faces="visibility"`; it then counts as a rectangle in the selection), `depth`
    (the model dimension behind the matched face), `scores` (`float[C, 4]`: `s_d, s_theta,
    s_N, s_f`), `valid` (a segment with at least `min_surface_points` points and a valid PCA
    frame).
    """

    frames: PCAFrame
    lower: Float[Array, "C 2"]
    upper: Float[Array, "C 2"]
    width: Float[Array, " C"]
    height: Float[Array, " C"]
    centre: Float[Array, "C 3"]
    count: Int[Array, " C"]
    is_rectangle: Bool[Array, " C"]
    partial: Bool[Array, " C"]
    short_axis: Int[Array, " C"]
    short_model: Float[Array, " C"]
    placed: Bool[Array, " C"]
    depth: Float[Array, " C"]
    scores: Float[Array, "C 4"]
    valid: Bool[Array, " C"]


class FramePose(eqx.Module):
    """The best surface's pose (camera frame, m), one frame or averaged over frames.

    **Fields:** `centroid` (`float[3]`, the surface's PCA mean: eq. 5.24's `c_t`),
    `face_centre` (`float[3]`, the centre of the matched face, `Surfaces.centre`), `rotation`
    (`float[3, 3]`, columns x along the longer edge, z away from the camera, into the
    object), `quaternion` (`float[4]`), `object_centre` (`float[3]`: `face_centre + D / 2 z`
    with `D` the model's dimension behind the face), `width`, `height`, `score`, `index` (its
    surface slot), `found` (`bool[]`: a surface passed the rectangle test; otherwise the other
    fields are finite placeholders: zeros, the identity, index -1), `degraded` (`bool[]`: a
    capacity overflowed (voxels, neighbours, normals) or region growing did not converge in
    `max_iterations`, so the result came from an incomplete or unfinished segmentation).
    """

    centroid: Float[Array, "*t 3"]
    face_centre: Float[Array, "*t 3"]
    rotation: Float[Array, "*t 3 3"]
    quaternion: Float[Array, "*t 4"]
    object_centre: Float[Array, "*t 3"]
    width: Float[Array, "*t"]
    height: Float[Array, "*t"]
    score: Float[Array, "*t"]
    index: Int[Array, "*t"]
    found: Bool[Array, "*t"]
    degraded: Bool[Array, "*t"]


class System1Frame(eqx.Module):
    """Everything System 1 computed on one frame: the filtered voxel `cloud` (its `overflow`
    covers the voxel grid, neighbour and normal capacities), its `normals`, the
    region-growing `segments`, the `surfaces`, the `best` surface's `FramePose` and
    `degraded` (`bool[]`, as `FramePose.degraded`)."""

    cloud: Cloud
    normals: Normals
    segments: Segments
    surfaces: Surfaces
    best: FramePose
    degraded: Bool[Array, ""]


def sigmoid_score(x, x0, scale):
    """Eq. 5.22: `2 / (1 + exp(6 (x0 - x) / scale)) - 1`, in `(-1, 1)`, 0 at `x = x0`."""
    return 2 / (1 + jnp.exp(6 * (x0 - x) / scale)) - 1


def _model_faces(dims):
    """The model's faces `(a, b)`, `a >= b`, and the depth behind each: `(3, 2)`, `(3,)`."""
    L, W, H = dims[0], dims[1], dims[2]
    pairs = [(L, W, H), (L, H, W), (W, H, L)]
    faces = jnp.stack([jnp.stack([jnp.maximum(a, b), jnp.minimum(a, b)]) for a, b, _ in pairs])
    depth = jnp.stack([d for _, _, d in pairs])
    return faces, depth


def _extents(points, labels, frames: PCAFrame, c: int, mode: str, n_angles: int, trim=0.0):
    """Per surface: the frame (its in-plane axes turned to the least-area box in `"box"`
    mode), `lower`, `upper` (`(C, 2)`), `width`, `height`, and the face centre's offset
    `(C, 2)` along the frame's x and y from the PCA mean."""
    inside = labels >= 0
    seg = jnp.where(inside, labels, c)
    own = jnp.clip(seg, 0, c - 1)
    local = jnp.einsum("nij,ni->nj", frames.axes[own], points - frames.mean[own])[:, :2]
    big = jnp.asarray(jnp.inf, points.dtype)
    some = (frames.count > 0)[:, None]

    def box(theta):
        cs, sn = jnp.cos(theta), jnp.sin(theta)
        u = jnp.stack([cs * local[:, 0] + sn * local[:, 1], cs * local[:, 1] - sn * local[:, 0]], 1)
        lo = jax.ops.segment_min(jnp.where(inside[:, None], u, big), seg, c + 1)[:c]
        hi = jax.ops.segment_max(jnp.where(inside[:, None], u, -big), seg, c + 1)[:c]
        return jnp.where(some, lo, 0), jnp.where(some, hi, 0)

    if mode == "symmetric":
        # eq. 5.20: twice the farthest point from the PCA mean, which is taken as the centre
        lo, hi = box(jnp.asarray(0.0, points.dtype))
        size, offset = 2 * jnp.maximum(-lo, hi), jnp.zeros_like(lo)
        return frames, lo, hi, size[:, 0], size[:, 1], offset
    if mode != "box":
        raise ValueError(f"extents must be 'box' or 'symmetric', got {mode!r}")
    # the PCA axes of a near-square face are any pair in its plane: turn them (within
    # +-pi/4, the PCA axes first so that ties keep them) to the least-area box, whose axes
    # follow the edges
    step = jnp.pi / 2 / n_angles
    k = jnp.arange(n_angles)
    theta = jnp.where(k % 2 == 1, 1, -1) * ((k + 1) // 2) * step
    lo_a, hi_a = jax.lax.map(box, theta.astype(points.dtype))  # (A, C, 2)
    area = jnp.prod(hi_a - lo_a, axis=-1)
    pick = jnp.argmin(area, axis=0)
    cols = jnp.arange(c)
    lo, hi, t = lo_a[pick, cols], hi_a[pick, cols], theta[pick].astype(points.dtype)
    cs, sn = jnp.cos(t)[:, None], jnp.sin(t)[:, None]
    ax, ay, az = frames.axes[:, :, 0], frames.axes[:, :, 1], frames.axes[:, :, 2]
    x, y = cs * ax + sn * ay, cs * ay - sn * ax
    # x along the longer edge: a quarter turn about z when the box is taller than wide
    tall = (hi[:, 1] - lo[:, 1]) > (hi[:, 0] - lo[:, 0])
    x, y = jnp.where(tall[:, None], y, x), jnp.where(tall[:, None], -x, y)
    lo, hi = (
        jnp.where(tall[:, None], jnp.stack([lo[:, 1], -hi[:, 0]], 1), lo),
        jnp.where(tall[:, None], jnp.stack([hi[:, 1], -lo[:, 0]], 1), hi),
    )
    frames = eqx.tree_at(lambda f: f.axes, frames, jnp.stack([x, y, az], axis=2))
    # the trimmed range along the box axes (`trim = 0`: `max - min`): depth noise moves the
    # points of a face's edge past it (an oblique ray carries the noise into the face's
    # plane), and a few of them widen `max - min` by several noise widths
    lo, hi = _trimmed_range(points, seg, frames, own, c, trim)
    lo, hi = jnp.where(some, lo, 0), jnp.where(some, hi, 0)
    size = hi - lo
    return frames, lo, hi, size[:, 0], size[:, 1], (lo + hi) / 2


def _trimmed_range(points, seg, frames: PCAFrame, own, c: int, trim):
    """Per surface and in-plane axis, the range of a uniform distribution from its quantiles.

    With `q_a`, `q_b` the surface's `a = trim` and `b = 1 - trim` quantiles (order statistics
    `floor(a (n - 1))`, `ceil(b (n - 1))`) of the coordinates `x . (p - mu)`, `y . (p - mu)`:
    a uniform distribution on `[lo, hi]` has `q_a = lo + a (hi - lo)`, so `hi - lo = (q_b -
    q_a) / (1 - 2 a)` about the centre `(q_a + q_b) / 2`. `seg` (`int[N]`, `c` for none);
    returns `lo`, `hi` (`(C, 2)`, relative to the PCA mean).
    """
    n_pts = points.shape[0]
    count = jax.ops.segment_sum(jnp.ones((n_pts,), jnp.int32), seg, c + 1)
    start = (jnp.cumsum(count) - count)[:c]
    n = count[:c]
    rel = points - frames.mean[own]
    out_lo, out_hi = [], []
    for k in range(2):
        v = jnp.sum(rel * frames.axes[own][:, :, k], axis=1)
        sorted_v = v[jnp.lexsort((v, seg))]
        last = jnp.maximum(n - 1, 0).astype(points.dtype)
        i_a = start + jnp.floor(trim * last).astype(jnp.int32)
        i_b = start + jnp.ceil((1 - trim) * last).astype(jnp.int32)
        q_a = sorted_v[jnp.clip(i_a, 0, n_pts - 1)]
        q_b = sorted_v[jnp.clip(i_b, 0, n_pts - 1)]
        half = (q_b - q_a) / (1 - 2 * trim) / 2
        mid = (q_a + q_b) / 2
        out_lo.append(mid - half)
        out_hi.append(mid + half)
    return jnp.stack(out_lo, 1), jnp.stack(out_hi, 1)


def _top_eigenvector(m):
    """The unit eigenvector of the largest eigenvalue of each symmetric `(..., 3, 3)`."""
    return jnp.linalg.eigh(m)[1][..., -1]


def _split_bent(normals, normal_valid, labels, frames: PCAFrame, config: System1Config):
    """Split a segment that runs round an edge into its two faces, by their normals.

    Region growing in smooth mode compares neighbours, not the seed: normals estimated over
    `normal_radius` turn gradually across an edge, and a segment can run on round it onto
    the next face. Such a segment is not flat: its plane residual `sqrt(lambda_3)` exceeds
    `max_plane_rms` (m). Its point normals `n` are parted by two rounds of 2-means on the
    axes `a`, `b` (unit, sign-free: `n` joins `b` when `|n . b| > |n . a|`): `a` the top
    eigenvector of `sum n n^T` over the segment, `b` that of the points more than 45 degrees
    from `a`, then each the top eigenvector of its own points. When `|a . b| <= cos(45 deg)`
    and `b` has at least `min_surface_points` points, those points take a free label slot
    (the `k`-th such segment the `k`-th unused slot; none left: unsplit). `normals`
    (`float[N, 3]`), `normal_valid` (`bool[N]`), `labels` (`int[N]`, `-1` none), `frames`
    (the segments' PCA). Returns the new `int[N]` labels.
    """
    c = config.max_segments
    inside = (labels >= 0) & normal_valid
    seg = jnp.where(inside, labels, c)
    own = jnp.clip(labels, 0, c - 1)
    nn = normals[:, :, None] * normals[:, None, :]
    cos45 = jnp.asarray(np.cos(np.pi / 4), normals.dtype)

    def axis(mask):
        m = jax.ops.segment_sum(jnp.where(mask[:, None, None], nn, 0), seg, c + 1)[:c]
        return _top_eigenvector(m)

    a = axis(inside)
    b = axis(inside & (jnp.abs(jnp.sum(normals * a[own], 1)) < cos45))
    def nearer_b(a, b):
        along = lambda u: jnp.abs(jnp.sum(normals * u[own], 1))  # noqa: E731
        return inside & (along(b) > along(a))

    for _ in range(2):
        to_b = nearer_b(a, b)
        a, b = axis(inside & ~to_b), axis(to_b)
    to_b = nearer_b(a, b)
    n_b = jax.ops.segment_sum(to_b.astype(jnp.int32), seg, c + 1)[:c]
    rms = jnp.sqrt(jnp.maximum(frames.eigenvalues[:, 2], 0))
    bent = (
        frames.valid
        & (rms > config.max_plane_rms)
        & (jnp.abs(jnp.sum(a * b, 1)) <= cos45)
        & (n_b >= config.min_surface_points)
    )
    free = jnp.argsort(frames.count > 0, stable=True)  # unused slots first
    n_free = jnp.sum(frames.count == 0)
    rank = jnp.cumsum(bent) - 1
    slot = jnp.where(bent & (rank < n_free), free[jnp.clip(rank, 0, c - 1)], -1)
    move = to_b & (slot[own] >= 0)
    return jnp.where(move, slot[own], labels)


def _refine_labels(points, valid, index, labels, config: System1Config):
    """Boundary refinement: each voxel joins the nearest plane among its neighbours' surfaces.

    Normals estimated over `normal_radius` turn gradually across a shared edge of two faces,
    so region growing (smooth mode) lets one face's segment run on around the edge and take a
    strip of the other (about a normal radius wide), and leaves other strips unlabelled; the
    strip shortens one face's edge and lengthens the other's. Per round: the PCA plane
    `(mu_s, n_s)` of every surface `s` with at least `min_surface_points` points; the
    candidates of voxel `i` are its own label and its neighbours' (`index`, `int[N, K]`,
    `-1` unused); `i` takes the candidate with the least plane distance `|n_s . (p_i - mu_s)|`
    if that is at most `refine_distance` (m), else keeps its label. Across a straight edge this
    is the assignment to the nearer of the two planes: the boundary moves to the bisector of
    the faces, the edge itself for noise-free points. `points` (`float[N, 3]`, m), `valid`
    (`bool[N]`), `labels` (`int[N]`, `-1` none); returns the refined `int[N]` labels.
    """
    c = config.max_segments
    n_pts = points.shape[0]
    rows = jnp.arange(n_pts)
    norm = jnp.linalg.norm(points, axis=1, keepdims=True)
    ray = points / jnp.where(norm > 0, norm, 1)
    for _ in range(config.refine_rounds):
        frames = pca_per_label(points, labels, c)
        usable = frames.valid & (frames.count >= config.min_surface_points)
        nb_labels = jnp.where(index >= 0, labels[jnp.clip(index, 0, n_pts - 1)], -1)
        cand = jnp.concatenate([labels[:, None], nb_labels], axis=1)  # (N, K + 1)
        own = jnp.clip(cand, 0, c - 1)
        normal, mean = frames.axes[own][..., 2], frames.mean[own]
        # the residual along the camera ray (the direction of the depth noise)
        off = jnp.abs(jnp.sum(normal * (points[:, None, :] - mean), axis=-1))
        slant = jnp.abs(jnp.sum(normal * ray[:, None, :], axis=-1))
        dist = off / jnp.maximum(slant, config.min_slant)
        ok = (cand >= 0) & usable[own] & (dist <= config.refine_distance)
        pick = jnp.argmin(jnp.where(ok, dist, jnp.inf), axis=1)
        new = jnp.where(jnp.any(ok, axis=1), cand[rows, pick], labels)
        labels = jnp.where(valid, new, -1)
    return labels


def _surfaces(points, labels, config: System1Config) -> Surfaces:
    c = config.max_segments
    dtype = points.dtype
    frames = orient_towards(pca_per_label(points, labels, c), jnp.asarray([0.0, 0.0, 1.0]))
    frames, lo, hi, width, height, offset = _extents(
        points, labels, frames, c, config.extents, config.box_angles, config.box_trim
    )
    centre = frames.mean + jnp.einsum("cij,cj->ci", frames.axes[:, :, :2], offset)
    faces, depths = _model_faces(jnp.asarray(config.dims, dtype))
    a, b = faces[None, :, 0], faces[None, :, 1]
    tol = config.rect_tolerance
    w, h = width[:, None], height[:, None]
    err_w, err_h = jnp.abs(w - a) / a, jnp.abs(h - b) / b
    match = (err_w <= tol) & (err_h <= tol)
    # a partly hidden face keeps one full-length edge; the other is short. Cases (the short
    # surface axis, the model edge it should have): a long face cut along x (x, a); cut
    # along y (y, b); cut along its long edge to less than its short one (y, a)
    cases = jnp.stack(
        [
            (err_h <= tol) & (w < (1 - tol) * a),
            (err_w <= tol) & (h < (1 - tol) * b),
            (jnp.abs(w - b) <= tol * b) & (h < (1 - tol) * a),
        ],
        axis=1,
    )  # (C, 3 cases, F faces)
    n_faces = faces.shape[0]
    first = jnp.argmax(cases.reshape(c, -1), axis=1)
    case, face_p = first // n_faces, first % n_faces
    short_axis = jnp.asarray([0, 1, 1])[case]
    short_model = jnp.where(case == 1, faces[face_p, 1], faces[face_p, 0])
    # the closest of the matching faces (faces of equal size give the same depth)
    cost = jnp.where(match, err_w + err_h, jnp.inf)
    is_rect = jnp.any(match, axis=1)
    depth = jnp.where(is_rect, depths[jnp.argmin(cost, axis=1)], depths[face_p])
    T = jnp.asarray(config.T_base_cam, dtype)
    centroid_base = frames.mean @ T[:3, :3].T + T[:3, 3][None, :]
    normal_base = jnp.einsum("ij,cj->ci", T[:3, :3], frames.axes[:, :, 2])
    d = jnp.linalg.norm(centroid_base, axis=1)
    angle = jnp.arcsin(jnp.clip(jnp.abs(normal_base[:, 2]), 0, 1))
    raw = [
        sigmoid_score(d, config.d0, config.d_scale),
        sigmoid_score(angle, config.a0, config.a_scale),
        sigmoid_score(frames.count.astype(dtype), config.n0, config.n_scale),
    ]
    if config.score_range == "unit":
        # the thesis maps each criterion to [0, 1] before the product (eq. 5.23); eq. 5.22's
        # sigmoid spans (-1, 1), and a product of signed scores would rank two poor criteria
        # (two negative factors) above one poor criterion
        s = [(x + 1) / 2 for x in raw]
    elif config.score_range == "signed":
        s = raw
    else:
        raise ValueError(f"score_range must be 'unit' or 'signed', got {config.score_range!r}")
    scores = jnp.stack([s[0], s[1], s[2], s[0] * s[1] * s[2]], axis=1)
    valid = frames.valid & (frames.count >= config.min_surface_points)
    return Surfaces(
        frames=frames,
        lower=lo,
        upper=hi,
        width=width,
        height=height,
        centre=centre,
        count=frames.count,
        is_rectangle=is_rect & valid,
        partial=jnp.any(cases, axis=(1, 2)) & ~is_rect & valid,
        short_axis=short_axis,
        short_model=short_model,
        placed=jnp.zeros((c,), bool),
        depth=depth,
        scores=scores,
        valid=valid,
    )


def _place_partial(
    raw: Cloud, points, labels, surfaces: Surfaces, config: System1Config
) -> Surfaces:
    """Place the best `max_partial` partial surfaces from their unoccluded edge.

    A partial surface (visible extent `[lo, hi]` along its short axis `k`, model edge `m`) is
    the face `[lo, lo + m]` or `[hi - m, hi]`: it continues, hidden, past one end. Each camera
    ray `p` (a return of the raw cloud, camera at the origin) meets the face plane `n . x =
    n . c` at `t p` with `t = (n . c) / (n . p)`; when that point lies in a hypothesised hidden
    strip (in-plane coordinates past the end by more than `visibility_margin`, within the
    other axis' extent), the return tells: `p` behind the plane (`(1 - t) |p| > margin`, the
    ray went through where the face would be) refutes the strip; `p` in front (an occluder)
    is consistent. A side is the hidden one when each side has at least `min_rays` decided
    rays (in front of or behind the plane; rays without a return decide nothing), at most
    `max_seen_through` of this side's see through and more than half of the other side's do;
    the face centre is then placed `m / 2` in from the unoccluded end.
    Both sides hidden or both refuted: the face stays unplaced (ambiguous, or not the model).
    The face's in-plane axes are first turned (within 10 degrees, in steps of 0.25) to the
    least extent across its full-length edges.

    **Arguments:** `raw` (the frame's cloud before any filter), `points`, `labels` (the voxels
    and their surface labels), `surfaces`, `config`.

    **Returns:** `surfaces` with `placed`, `centre` and `frames.axes` set for placed faces.
    """
    k_top = min(config.max_partial, surfaces.valid.shape[0])
    dtype = surfaces.centre.dtype
    score = jnp.where(surfaces.partial, surfaces.scores[:, 3], -jnp.inf)
    cand = jnp.argsort(-score)[:k_top]
    p = raw.points.astype(dtype)
    ok_p = raw.valid & jnp.all(jnp.isfinite(p), axis=1)
    p = jnp.where(ok_p[:, None], p, 0)
    rng = jnp.linalg.norm(p, axis=1)
    margin = jnp.asarray(config.visibility_margin, dtype)

    # the least-area box is within a few degrees of the face's edges: search +-10 degrees
    # finely (a 1 degree tilt moves a centre placed 0.3 m along the face by 5 mm)
    theta = jnp.linspace(-jnp.pi / 18, jnp.pi / 18, 81, dtype=dtype)

    def one(i):
        R0 = surfaces.frames.axes[i]
        c = surfaces.frames.mean[i]
        k = surfaces.short_axis[i]
        # the cut face's box: turned so that its extent across the full-length edges (two
        # parallel visible lines) is least, which aligns it with the face whatever the angle
        # of the occluder's outline (the least-area box of such a cut need not be)
        mine = labels == i
        loc = (points - c[None, :]) @ R0[:, :2]

        def extent(th):
            cs, sn = jnp.cos(th), jnp.sin(th)
            v = jnp.where(k == 0, cs * loc[:, 1] - sn * loc[:, 0], cs * loc[:, 0] + sn * loc[:, 1])
            return jnp.max(jnp.where(mine, v, -jnp.inf)) - jnp.min(jnp.where(mine, v, jnp.inf))

        th = theta[jnp.argmin(jax.lax.map(extent, theta))]
        cs, sn = jnp.cos(th), jnp.sin(th)
        R = jnp.stack([cs * R0[:, 0] + sn * R0[:, 1], cs * R0[:, 1] - sn * R0[:, 0], R0[:, 2]], 1)
        u_own = (points - c[None, :]) @ R[:, :2]
        lo = jnp.min(jnp.where(mine[:, None], u_own, jnp.inf), axis=0)
        hi = jnp.max(jnp.where(mine[:, None], u_own, -jnp.inf), axis=0)
        n = R[:, 2]
        dn = p @ n
        t = jnp.where(dn > 0, (n @ c) / jnp.where(dn > 0, dn, 1), -1.0)
        u = (t[:, None] * p - c[None, :]) @ R  # (N, 3) in the surface frame
        uk = jnp.where(k == 0, u[:, 0], u[:, 1])
        uj = jnp.where(k == 0, u[:, 1], u[:, 0])
        lo_k, hi_k = jnp.where(k == 0, lo[0], lo[1]), jnp.where(k == 0, hi[0], hi[1])
        lo_j, hi_j = jnp.where(k == 0, lo[1], lo[0]), jnp.where(k == 0, hi[1], hi[0])
        m = surfaces.short_model[i]
        across = ok_p & (t > 0) & (uj >= lo_j) & (uj <= hi_j)
        behind = (1 - t) * rng > margin
        front = (t - 1) * rng > margin
        up = across & (uk > hi_k + margin) & (uk <= lo_k + m)
        down = across & (uk < lo_k - margin) & (uk >= hi_k - m)

        def refuted(strip):
            seen = jnp.sum(strip & behind)
            decided = seen + jnp.sum(strip & front)
            return seen, decided

        s_up, d_up = refuted(up)
        s_dn, d_dn = refuted(down)
        frac_up = s_up / jnp.maximum(d_up, 1)
        frac_dn = s_dn / jnp.maximum(d_dn, 1)
        hidden_up = (frac_up <= config.max_seen_through) & (frac_dn > 0.5)
        hidden_dn = (frac_dn <= config.max_seen_through) & (frac_up > 0.5)
        # both sides need evidence: an occluder's returns on the hidden one (a hole in the
        # data is no evidence), returns behind the plane on the other
        enough = (d_up >= config.min_rays) & (d_dn >= config.min_rays)
        hidden_up &= enough
        hidden_dn &= enough
        centre_k = jnp.where(hidden_up, lo_k + m / 2, hi_k - m / 2)
        centre_j = (lo_j + hi_j) / 2
        off = jnp.where(k == 0, jnp.stack([centre_k, centre_j]), jnp.stack([centre_j, centre_k]))
        placed = surfaces.partial[i] & (hidden_up ^ hidden_dn)
        return placed, c + R[:, :2] @ off, R

    placed, centre, axes = jax.lax.map(one, cand)
    keep = placed[:, None]
    return eqx.tree_at(
        lambda s: (s.placed, s.centre, s.frames.axes),
        surfaces,
        (
            surfaces.placed.at[cand].set(placed),
            surfaces.centre.at[cand].set(jnp.where(keep, centre, surfaces.centre[cand])),
            surfaces.frames.axes.at[cand].set(
                jnp.where(keep[:, :, None], axes, surfaces.frames.axes[cand])
            ),
        ),
    )


def _best(surfaces: Surfaces, degraded) -> FramePose:
    ok = surfaces.is_rectangle | surfaces.placed
    score = jnp.where(ok, surfaces.scores[:, 3], -jnp.inf)
    i = jnp.argmax(score)
    found = jnp.any(ok)
    f = surfaces.frames
    dtype = f.mean.dtype
    R = jnp.where(found, f.axes[i], jnp.eye(3, dtype=dtype))
    face = jnp.where(found, surfaces.centre[i], 0)
    # the object's centre lies half the model depth behind the face centre, along the face
    # normal (z points into the object)
    centre = face + surfaces.depth[i] / 2 * R[:, 2]
    return FramePose(
        centroid=jnp.where(found, f.mean[i], 0),
        face_centre=face,
        rotation=R,
        quaternion=matrix_to_quaternion(R),
        object_centre=jnp.where(found, centre, 0),
        width=jnp.where(found, surfaces.width[i], 0),
        height=jnp.where(found, surfaces.height[i], 0),
        score=jnp.where(found, surfaces.scores[i, 3], 0),
        index=jnp.where(found, i, -1),
        found=found,
        degraded=jnp.asarray(degraded, bool),
    )


def _neighbour_lists(cloud: Cloud, config: System1Config):
    if config.neighbours == "knn":
        nb = knn(
            cloud.points,
            cloud.valid,
            config.n_neighbours,
            config.neighbour_radius,
            max_candidates=config.max_candidates,
        )
    elif config.neighbours == "radius":
        nb = radius_neighbours(
            cloud.points,
            cloud.valid,
            config.neighbour_radius,
            max_neighbours=config.n_neighbours,
            max_candidates=config.max_candidates,
        )
    else:
        raise ValueError(f"neighbours must be 'knn' or 'radius', got {config.neighbours!r}")
    return nb


@jax.jit
def _detect_surfaces(cloud: Cloud, config: System1Config) -> System1Frame:
    # the z limit and the hue filter are per-point masks, applied before the voxel grid so
    # that the voxel capacity holds only the points that survive them
    c = pass_through(cloud, "z", -jnp.inf, config.z_limit)
    if config.use_hue:
        c = hue_filter(
            c,
            config.hue_low,
            config.hue_high,
            min_saturation=config.min_saturation,
            min_value=config.min_value,
        )
    c = voxel_downsample(c, config.leaf, capacity=config.capacity).cloud
    normals = estimate_normals(c, config.normal_radius, max_candidates=config.max_candidates)
    nb = _neighbour_lists(c, config)
    segments = region_growing(
        nb.index,
        normals.normals,
        normals.curvature,
        normals.valid,
        smoothness=config.smoothness,
        curvature_threshold=config.curvature_threshold,
        min_size=config.min_segment_size,
        n_neighbours=config.n_neighbours,
        max_segments=config.max_segments,
        max_iterations=config.max_iterations,
    )
    labels = jnp.where(segments.labels < config.max_segments, segments.labels, -1)
    if config.split_bent:
        frames = pca_per_label(c.points, labels, config.max_segments)
        labels = _split_bent(normals.normals, normals.valid, labels, frames, config)
    labels = _refine_labels(c.points, c.valid, nb.index, labels, config)
    surfaces = _surfaces(c.points, labels, config)
    if config.partial_faces == "visibility":
        surfaces = _place_partial(cloud, c.points, labels, surfaces, config)
    elif config.partial_faces != "reject":
        raise ValueError(
            f"partial_faces must be 'reject' or 'visibility', got {config.partial_faces!r}"
        )
    overflow = c.overflow | normals.overflow | nb.overflow
    c = eqx.tree_at(lambda x: x.overflow, c, overflow)
    degraded = overflow | ~segments.converged
    return System1Frame(
        cloud=c,
        normals=normals,
        segments=segments,
        surfaces=surfaces,
        best=_best(surfaces, degraded),
        degraded=degraded,
    )


def detect_surfaces(cloud: Cloud, config: System1Config | None = None) -> System1Frame:
    """System 1 on one frame (camera frame, OpenCV axes): the surfaces and the best one.

    **Arguments:** `cloud` (a camera-frame `Cloud`, organised or not), `config` (default
    `System1Config()`). **Returns:** a `System1Frame`; `best.found` is false when no surface
    passed the rectangle test, and `best.degraded` is true when a capacity overflowed or region
    growing did not converge (the answer may then be wrong though `found` is true).
    """
    return _detect_surfaces(cloud, System1Config() if config is None else config)


def _half_turn_aligned(R, reference):
    """`R` or `R Rz(pi)` (the rectangle's symmetry), whichever is closer to `reference`."""
    flipped = R * jnp.asarray([-1.0, -1.0, 1.0], R.dtype)[None, :]
    closer = jnp.trace(reference.T @ flipped) > jnp.trace(reference.T @ R)
    return jnp.where(closer, flipped, R)


def average_poses(poses: FramePose, *, gate: float = 0.1) -> FramePose:
    """Average per-frame poses (a leading frame axis `T`) of the same surface (eqs. 5.24-5.28).

    The thesis assumes every frame selects the same surface. Frames that picked another one
    are left out: the reference is the found frame with the most found frames within `gate`
    metres of its face centre (ties: the first), and only the found frames within `gate` of
    it count (weights `w_t` in {0, 1}). Positions (centroid, face centre, object centre):
    `sum_t w_t x_t / sum_t w_t` (eq. 5.24 over the frames that count). Orientation: frames
    aligned to the reference within the rectangle's half-turn symmetry about z, then the
    chordal L2 mean of their quaternions, the top eigenvector of `sum_t w_t q_t q_t^T`
    (eqs. 5.25-5.28). With no frame found, `found` is false. `degraded` is true when any
    frame was (a degraded frame that found nothing may have missed the surface).
    """
    if is_concrete(gate) and not float(gate) >= 0:  # NaN fails too
        raise ValueError(f"average_poses: gate must be >= 0 (metres), got {gate}")
    found = poses.found
    c = poses.face_centre
    d2 = jnp.sum((c[:, None, :] - c[None, :, :]) ** 2, axis=-1)
    close = (d2 <= gate * gate) & found[:, None] & found[None, :]
    support = jnp.where(found, jnp.sum(close, axis=1), -1)
    ref = jnp.argmax(support)
    use = close[ref] & found
    w = use.astype(c.dtype)
    total = jnp.sum(w)
    safe = jnp.where(total > 0, total, 1)

    def mean(x):
        return jnp.sum(w.reshape((-1,) + (1,) * (x.ndim - 1)) * x, axis=0) / safe

    aligned = jax.vmap(_half_turn_aligned, in_axes=(0, None))(poses.rotation, poses.rotation[ref])
    q = masked_chordal_l2_mean(matrix_to_quaternion(aligned), w)
    R = quaternion_to_matrix(q)
    return FramePose(
        centroid=mean(poses.centroid),
        face_centre=mean(c),
        rotation=R,
        quaternion=q,
        object_centre=mean(poses.object_centre),
        width=mean(poses.width),
        height=mean(poses.height),
        score=mean(poses.score),
        index=poses.index[ref],
        found=total > 0,
        degraded=jnp.any(poses.degraded),
    )


@functools.partial(jax.jit)
def _system1(clouds: Cloud, config: System1Config):
    frames = jax.vmap(lambda c: _detect_surfaces(c, config))(clouds)
    return average_poses(frames.best), frames


def system1(clouds: Cloud, config: System1Config | None = None) -> tuple[FramePose, System1Frame]:
    """System 1 over `T` frames from a still camera (thesis section 5.2.2.5).

    **Arguments:** `clouds`: a `Cloud` with a leading frame axis on its arrays (e.g.
    `jax.tree.map(lambda *x: jnp.stack(x), *frames)`), `config`.

    **Returns:** `(averaged FramePose, per-frame System1Frame with a leading T axis)`.
    """
    return _system1(clouds, System1Config() if config is None else config)


_ = (ArrayLike,)
