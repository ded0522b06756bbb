"""System 1's pose accuracy on synthetic bricks whose centre is known, its averaging rules and
its degraded flag.

The clouds are analytic: the faces of a 0.6 x 0.2 x 0.2 box that look at the camera, sampled
on a grid with Gaussian noise, in the camera frame (OpenCV axes, metres), in float32 and
float64.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pose import (
    FramePose,
    System1Config,
    average_poses,
    detect_surfaces,
    make_cloud,
    matrix_to_quaternion,
    rotation_angle,
    system1,
)

DIMS = np.array([0.6, 0.2, 0.2])
GREEN = (0.15, 0.62, 0.22)
CONFIG = System1Config(
    use_hue=True,
    hue_low=100.0,
    hue_high=160.0,
    min_saturation=0.3,
    capacity=8192,
)


def _brick(
    rng, centre, R, *, spacing=0.006, noise=0.001, dtype=np.float64, keep=None, density=None
):
    """Samples of the faces of a `DIMS` box (centre `centre`, axes the columns of `R`) that
    face the camera at the origin. `keep(face_axis, side, u, v) -> bool mask` drops samples
    (a hidden part); `density(u) -> [0, 1]` thins samples along the box's x axis."""
    pts = []
    for k in range(3):
        a, b = (j for j in range(3) if j != k)
        for side in (-1.0, 1.0):
            n = side * R[:, k]
            face = centre + n * DIMS[k] / 2
            if n @ face >= 0:
                continue
            ga = np.arange(-DIMS[a] / 2, DIMS[a] / 2 + 1e-9, spacing)
            gb = np.arange(-DIMS[b] / 2, DIMS[b] / 2 + 1e-9, spacing)
            u, v = (x.ravel() for x in np.meshgrid(ga, gb))
            m = np.ones(u.size, bool)
            if keep is not None:
                m &= keep(k, side, u, v)
            if density is not None:
                x = u if a == 0 else (v if b == 0 else np.zeros_like(u))
                m &= rng.random(u.size) < density(x)
            p = face + u[m, None] * R[:, a] + v[m, None] * R[:, b]
            pts.append(p)
    p = np.concatenate(pts)
    p = p + rng.normal(0, noise, p.shape)
    return p.astype(dtype)


def _cloud(points, extra=None, dtype=np.float64):
    """Green brick points, plus optional grey points, as a `Cloud` of `dtype`."""
    col = np.tile(GREEN, (len(points), 1))
    if extra is not None:
        points = np.vstack([points, extra])
        col = np.vstack([col, np.full((len(extra), 3), 0.5)])
    return make_cloud(points.astype(dtype), col.astype(dtype))


def _pose(yaw, pitch, distance=1.6, offset=(0.1, -0.05)):
    """A brick lying across the view: its x axis roughly along the camera's x, turned by
    `yaw` about the camera's y axis and tilted by `pitch` about its x axis."""
    R = (
        Rotation.from_rotvec([0, yaw, 0]).as_matrix()
        @ Rotation.from_rotvec([pitch, 0, 0]).as_matrix()
    )
    return np.array([offset[0], offset[1], distance]), R


def _true_faces(centre, R):
    """The centres and inward normals of the box's six faces."""
    out = []
    for k in range(3):
        for side in (-1.0, 1.0):
            n = side * R[:, k]
            out.append((centre + n * DIMS[k] / 2, -n, k))
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("yaw, pitch", [(0.35, 0.5), (-0.5, 0.3), (0.2, -0.4)])
def test_object_centre_of_a_noisy_brick(dtype, yaw, pitch):
    rng = np.random.default_rng(7)
    centre, R = _pose(yaw, pitch)
    frame = detect_surfaces(_cloud(_brick(rng, centre, R), dtype=dtype), CONFIG)
    best = frame.best
    assert bool(best.found) and not bool(best.degraded) and not bool(frame.degraded)
    assert best.object_centre.dtype == jnp.dtype(dtype)
    # the object centre, not the surface's: a face offset (D/2 along the normal, or the
    # wrong model depth) is 0.1 m or more away
    np.testing.assert_allclose(np.asarray(best.object_centre), centre, atol=0.012)
    # the face it stands on: its centre and inward normal
    fc, n, k = min(_true_faces(centre, R), key=lambda f: np.linalg.norm(f[0] - best.face_centre))
    np.testing.assert_allclose(np.asarray(best.face_centre), fc, atol=0.012)
    Rb = np.asarray(best.rotation, np.float64)
    assert Rb[:, 2] @ n > 0.999  # z into the brick
    assert np.linalg.det(Rb) == pytest.approx(1.0, abs=1e-4)
    # the matched face's edge lengths
    a, b = sorted(np.delete(DIMS, k), reverse=True)
    assert float(best.width) == pytest.approx(a, abs=0.02)
    assert float(best.height) == pytest.approx(b, abs=0.02)


def test_face_centre_is_the_box_centre_under_uneven_sampling():
    # an oblique view samples the near end more densely: the PCA mean slides towards it,
    # the centre of the points' extent box does not
    rng = np.random.default_rng(3)
    centre, R = _pose(0.0, 0.0, offset=(0.0, 0.0))
    pts = _brick(rng, centre, R, spacing=0.004, density=lambda x: 0.15 + 0.85 * (x + 0.3) / 0.6)
    best = detect_surfaces(_cloud(pts), CONFIG).best
    assert bool(best.found)
    mean_shift = np.linalg.norm(np.asarray(best.centroid) - np.asarray(best.face_centre))
    assert mean_shift > 0.02  # the PCA mean is biased here
    np.testing.assert_allclose(np.asarray(best.object_centre), centre, atol=0.012)


def test_partly_hidden_face_is_not_a_rectangle():
    # the front long face hidden beyond x = 0.1 (0.4 m of 0.6 seen): its points' centre is
    # 0.1 m off the face centre, so it must not be used; the whole end face is
    rng = np.random.default_rng(5)
    centre, R = _pose(0.6, 0.0, offset=(0.0, 0.0))

    def keep(k, side, u, v):
        return (u <= 0.1) if k == 2 else np.ones(u.size, bool)

    frame = detect_surfaces(_cloud(_brick(rng, centre, R, keep=keep)), CONFIG)
    s = frame.surfaces
    long_face = int(np.argmax(np.where(np.asarray(s.valid), np.asarray(s.width), 0)))
    assert float(s.width[long_face]) == pytest.approx(0.4, abs=0.02)
    assert not bool(s.is_rectangle[long_face]) and bool(s.partial[long_face])
    best = frame.best
    assert bool(best.found) and int(best.index) != long_face
    np.testing.assert_allclose(np.asarray(best.object_centre), centre, atol=0.012)


def _ray_cast(boxes, h=240, w=320, f=300.0, noise=0.001, rng=None, dtype=np.float64):
    """An organised cloud of oriented boxes `(centre, R, size, colour)` seen by a pinhole
    camera at the origin (OpenCV axes): the nearest hit per pixel, range noise `noise` m."""
    v, u = np.mgrid[0:h, 0:w]
    d = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones((h, w))], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    best = np.full(len(d), np.inf)
    col = np.zeros((len(d), 3))
    for centre, R, size, colour in boxes:
        o, dl = -np.asarray(centre) @ R, d @ R
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-np.asarray(size) / 2 - o) / dl, (np.asarray(size) / 2 - o) / dl
        near = np.nanmax(np.minimum(t1, t2), axis=1)
        far = np.nanmin(np.maximum(t1, t2), axis=1)
        t = np.where((far >= near) & (near > 0), near, np.inf)
        closer = t < best
        best = np.where(closer, t, best)
        col[closer] = colour
    best = best + (rng.normal(0, noise, best.shape) if rng is not None else 0)
    p = d * best[:, None]
    p[~np.isfinite(best)] = np.nan
    return make_cloud(p.astype(dtype), col.astype(dtype), image_shape=(h, w))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_partly_hidden_face_placed_by_its_unoccluded_edge(dtype, side):
    # a grey box in front hides one end of the brick (a third of its long face); a wall
    # behind. Rejected, nothing is found; placed from the unoccluded edge, the centre is
    # right (the visible part's centre is 0.1 m off)
    rng = np.random.default_rng(8)
    R = Rotation.from_rotvec([0, 0.5 * side, 0]).as_matrix()
    R = R @ Rotation.from_rotvec([0.4, 0, 0]).as_matrix()
    centre = np.array([0.0, 0.05, 1.6])
    grey = (0.5, 0.5, 0.5)
    scene = [
        (centre, R, DIMS, GREEN),
        (np.array([0.215 * side, 0.05, 1.0]), np.eye(3), [0.37, 0.6, 0.1], grey),
        (np.array([0.0, 0.0, 3.0]), np.eye(3), [6.0, 6.0, 0.05], grey),
    ]
    cloud = _ray_cast(scene, rng=rng, dtype=dtype)
    rejected = detect_surfaces(cloud, CONFIG)
    assert not bool(rejected.best.found) and bool(np.asarray(rejected.surfaces.partial).any())
    frame = detect_surfaces(cloud, dataclasses.replace(CONFIG, partial_faces="visibility"))
    best = frame.best
    assert bool(best.found) and bool(frame.surfaces.placed[int(best.index)])
    assert float(best.width) == pytest.approx(0.4, abs=0.03)  # the visible extent
    np.testing.assert_allclose(np.asarray(best.object_centre), centre, atol=0.012)
    assert np.linalg.norm(np.asarray(best.centroid) + 0.1 * R[:, 2] - centre) > 0.07
    # the same scene without the occluder's returns (a hole, not an occluder): undecided
    p = np.asarray(cloud.points)
    grey_near = np.all(np.asarray(cloud.colors) == np.float32(0.5), axis=1) & (p[:, 2] < 2)
    holed = make_cloud(
        np.where(grey_near[:, None], np.nan, p), np.asarray(cloud.colors), image_shape=(240, 320)
    )
    none = detect_surfaces(holed, dataclasses.replace(CONFIG, partial_faces="visibility"))
    assert not bool(none.best.found)


def test_scores_rank_in_the_unit_range():
    # eq. 5.22's sigmoids mapped to (0, 1): the product of two poor scores is not a good one
    rng = np.random.default_rng(2)
    centre, R = _pose(0.35, 0.5)
    s = detect_surfaces(_cloud(_brick(rng, centre, R)), CONFIG).surfaces
    sc = np.asarray(s.scores)[np.asarray(s.valid)]
    assert ((sc > 0) & (sc < 1)).all()
    np.testing.assert_allclose(sc[:, 3], np.prod(sc[:, :3], axis=1), rtol=1e-6)


def test_system1_averages_object_centres_over_frames():
    rng = np.random.default_rng(11)
    centre, R = _pose(0.35, 0.5)
    frames = [_cloud(_brick(rng, centre, R)) for _ in range(3)]
    clouds = jax.tree.map(lambda *x: jnp.stack(x), *frames)
    avg, per = system1(clouds, CONFIG)
    assert bool(avg.found) and not bool(avg.degraded)
    assert np.asarray(per.best.found).all()
    np.testing.assert_allclose(np.asarray(avg.object_centre), centre, atol=0.012)
    np.testing.assert_allclose(
        np.asarray(avg.object_centre), np.asarray(per.best.object_centre).mean(0), atol=1e-6
    )


def _frame_poses(rotations, face_centres, found, depth=0.2, degraded=None):
    """Per-frame poses of a face whose object centre is `depth / 2` behind its face centre
    and whose PCA mean is 3 cm off the face centre along x (partial views)."""
    Rs = np.stack(rotations)
    fc = np.asarray(face_centres, np.float64)
    t = len(fc)
    z = jnp.zeros(t)
    return FramePose(
        centroid=jnp.asarray(fc + 0.03 * Rs[:, :, 0]),
        face_centre=jnp.asarray(fc),
        rotation=jnp.asarray(Rs),
        quaternion=matrix_to_quaternion(jnp.asarray(Rs)),
        object_centre=jnp.asarray(fc + depth / 2 * Rs[:, :, 2]),
        width=z + 0.6,
        height=z + 0.2,
        score=z + 0.5,
        index=jnp.zeros(t, jnp.int32),
        found=jnp.asarray(found),
        degraded=jnp.zeros(t, bool) if degraded is None else jnp.asarray(degraded),
    )


def test_average_poses_keeps_object_centres_and_weights():
    base = Rotation.from_rotvec([0.2, -0.1, 0.3])
    angles = [0.0, 0.1, 0.2, 0.9, -0.9]  # about the face normal
    Rs = [(base * Rotation.from_rotvec([0, 0, a])).as_matrix() for a in angles]
    fc = np.array([[0.5, 0.1, 2.0]] * 5) + np.array(
        [[0, 0, 0], [0.004, 0, 0], [0, 0.004, 0], [1.0, 0, 0], [0.002, 0, 0]]
    )
    # frame 3 picked another surface (1 m away), frame 4 found nothing
    poses = _frame_poses(Rs, fc, [True, True, True, True, False])
    avg = average_poses(poses)
    assert bool(avg.found) and not bool(avg.degraded)
    used = np.array([0, 1, 2])
    for name in ("object_centre", "face_centre", "centroid"):
        np.testing.assert_allclose(
            np.asarray(getattr(avg, name)),
            np.asarray(getattr(poses, name))[used].mean(0),
            atol=1e-9,
            err_msg=name,
        )
    # the object centre sits D/2 behind the face centre, not at the surface's PCA mean
    assert np.linalg.norm(np.asarray(avg.object_centre) - np.asarray(avg.centroid)) > 0.09
    # the chordal mean of 0, 0.1 and 0.2 about the normal is 0.1 (a wrong weight that lets
    # in frames 3 or 4 moves it by 0.2 rad or more)
    want = (base * Rotation.from_rotvec([0, 0, 0.1])).as_quat()
    err = float(rotation_angle(avg.quaternion, jnp.asarray(np.roll(want, 1))))
    assert err < 1e-6
    # a degraded frame marks the average
    flagged = _frame_poses(Rs, fc, [True] * 4 + [False], degraded=[False] * 4 + [True])
    assert bool(average_poses(flagged).degraded)
    assert not bool(average_poses(_frame_poses(Rs, fc, [False] * 5)).found)


def test_degraded_when_capacity_overflows_or_growing_stops():
    rng = np.random.default_rng(4)
    centre, R = _pose(0.35, 0.5)
    pts = _brick(rng, centre, R)
    # a grey ground under the brick: it fills the voxel grid unless the hue filter runs
    gu, gv = np.meshgrid(np.arange(-1.5, 1.5, 0.01), np.arange(0.5, 3.5, 0.01))
    ground = np.c_[gu.ravel(), np.full(gu.size, 0.25), gv.ravel()]
    cloud = _cloud(pts, ground)
    ok = detect_surfaces(cloud, CONFIG)
    assert not bool(ok.degraded) and not bool(ok.best.degraded) and bool(ok.segments.converged)
    # no hue filter: the ground's 90000 voxels overflow 8192 slots
    full = detect_surfaces(cloud, dataclasses.replace(CONFIG, use_hue=False))
    assert bool(full.cloud.overflow) and bool(full.degraded) and bool(full.best.degraded)
    # region growing stopped after one round of label propagation
    short = detect_surfaces(cloud, dataclasses.replace(CONFIG, max_iterations=1))
    assert not bool(short.segments.converged) and not bool(short.cloud.overflow)
    assert bool(short.degraded) and bool(short.best.degraded)


def test_default_capacity_holds_a_full_d435_frame():
    # 640 x 480 pixels with the ground at 1 cm voxels: up to about 100000 occupied voxels
    assert System1Config().capacity >= 131072


def _two_faces(rng, dtype, noise=0.004, spacing=0.01):
    """A frontal 0.6 x 0.2 face (normal towards the camera) and the brick's top face seen
    obliquely, meeting at an edge, with range noise along the camera rays: points, the face
    of each point (0 front, 1 top), the front face's in-plane coordinates."""
    centre = np.array([0.0, 0.3, 2.0])
    u = np.arange(-0.3 + spacing / 2, 0.3, spacing)
    v = np.arange(-0.1 + spacing / 2, 0.1, spacing)
    a, b = (x.ravel() for x in np.meshgrid(u, v))
    front = centre + np.stack([a, b, np.full_like(a, -0.1)], 1)
    top = centre + np.stack([a, np.full_like(a, -0.1), b], 1)
    p = np.vstack([front, top])
    face = np.repeat([0, 1], len(a))
    r = np.linalg.norm(p, axis=1, keepdims=True)
    p = p * (1 + rng.normal(0, noise, (len(p), 1)) / r)
    return p.astype(dtype), face


def _neighbours(points, radius=0.03, k=30):
    from pose.neighbours import knn

    valid = jnp.ones(points.shape[0], bool)
    return knn(jnp.asarray(points), valid, k, radius).index


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_refine_labels_moves_a_wrapped_strip_back_to_its_face(dtype):
    # region growing ran on round the edge: the top face's segment holds the front face's
    # 2 cm strip along it, which cuts the front face's minor variance H^2 / 12 by a third
    from pose.system1 import _refine_labels

    rng = np.random.default_rng(4)
    p, face = _two_faces(rng, dtype)
    strip = (face == 0) & (p[:, 1] - 0.3 < -0.08)
    labels = jnp.asarray(np.where(strip, 1, face).astype(np.int32))
    index = _neighbours(p)
    cfg = dataclasses.replace(CONFIG, max_segments=4)
    out = np.asarray(_refine_labels(jnp.asarray(p), jnp.ones(len(p), bool), index, labels, cfg))
    front = out == 0
    assert np.mean(out == face) > 0.97
    var_h = np.var(p[front, 1])
    assert var_h == pytest.approx(0.2**2 / 12, rel=0.05)
    # no rounds: the labels as given
    none = dataclasses.replace(cfg, refine_rounds=0)
    kept = _refine_labels(jnp.asarray(p), jnp.ones(len(p), bool), index, labels, none)
    np.testing.assert_array_equal(np.asarray(kept), np.asarray(labels))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_split_bent_parts_a_segment_round_an_edge(dtype):
    # one segment over both faces (an L in section, plane residual ~5 cm): split by normals
    # into the two faces; a flat noisy face stays whole
    from pose.pca import pca_per_label
    from pose.system1 import _split_bent

    rng = np.random.default_rng(6)
    p, face = _two_faces(rng, dtype)
    n = np.where(face[:, None] == 0, [0.0, 0.0, -1.0], [0.0, -1.0, 0.0])
    n = n + rng.normal(0, 0.1, n.shape)
    n = (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(dtype)
    cfg = dataclasses.replace(CONFIG, max_segments=4)
    labels = jnp.zeros(len(p), jnp.int32)
    frames = pca_per_label(jnp.asarray(p), labels, 4)
    out = np.asarray(_split_bent(jnp.asarray(n), jnp.ones(len(p), bool), labels, frames, cfg))
    assert set(np.unique(out)) == {0, 1}
    agree = max(np.mean(out == face), np.mean(out == 1 - face))
    assert agree > 0.99
    flat = face == 0
    frames = pca_per_label(jnp.asarray(p[flat]), labels[flat], 4)
    kept = _split_bent(jnp.asarray(n[flat]), jnp.ones(flat.sum(), bool), labels[flat], frames, cfg)
    assert (np.asarray(kept) == 0).all()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_trimmed_extents_of_a_face_with_noisy_edge_points(dtype):
    # a uniform 0.6 x 0.2 rectangle whose edge points (1 %, fewer than the 2 x 1 % trimmed)
    # scatter up to 3 cm past its long edges: max - min is 0.05 m too tall, the trimmed
    # range is the rectangle's
    from pose.pca import pca_per_label
    from pose.system1 import _extents

    rng = np.random.default_rng(9)
    n_pts = 4000
    x = rng.uniform(-0.3, 0.3, n_pts)
    y = rng.uniform(-0.1, 0.1, n_pts)
    edge = rng.random(n_pts) < 0.01
    y = np.where(edge, np.sign(y) * (0.1 + rng.uniform(0, 0.03, n_pts)), y)
    p = np.stack([x, y, np.full(n_pts, 1.5)], 1).astype(dtype)
    labels = jnp.zeros(n_pts, jnp.int32)
    frames = pca_per_label(jnp.asarray(p), labels, 2)
    _, lo, hi, w, h, off = _extents(jnp.asarray(p), labels, frames, 2, "box", 45, 0.01)
    assert float(w[0]) == pytest.approx(0.6, abs=0.01)
    assert float(h[0]) == pytest.approx(0.2, abs=0.01)
    _, _, _, _, h_max, _ = _extents(jnp.asarray(p), labels, frames, 2, "box", 45, 0.0)
    assert float(h_max[0]) > 0.24
