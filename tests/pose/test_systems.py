"""Systems 1 and 2 end to end: System 2 on the real mOSD scan against its labels, fused
cameras, Algorithm 1; System 1 on a synthetic brick face; pose averaging rules."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pose import (
    FramePose,
    System1Config,
    System2Config,
    average_poses,
    camera_side,
    detect_surfaces,
    load_pcd,
    make_cloud,
    matrix_to_quaternion,
    mosd_objects,
    object_scores,
    rotation_angle,
    system2,
    system2_fused,
)

CONFIG2 = System2Config(max_distance=2.0, capacity=16384)


@pytest.fixture(scope="module")
def learn0_cloud(pcl_dir):
    return load_pcd(pcl_dir / "mOSD" / "learn0.pcd")


def test_system2_on_mosd_matches_labels(learn0_cloud, learn0):
    # boxes at the footprint's extremes, so that they hold their clusters (checked below)
    extreme = System2Config(max_distance=2.0, capacity=16384, faces="extreme")
    det = system2(jax.random.key(0), learn0_cloud, extreme)
    assert int(det.count) == 2 and not bool(det.overflow)
    idx = np.asarray(det.index)
    pred = np.where(idx >= 0, np.asarray(det.labels)[np.maximum(idx, 0)], -1)
    scores = object_scores(pred, mosd_objects(learn0.fields["label"]))
    assert [s["object"] for s in scores] == [1, 2]
    for s in scores:
        assert s["precision"] > 0.99 and s["recall"] > 0.95 and s["iou"] > 0.95
    corners = np.asarray(det.corners)[np.asarray(det.valid)]
    assert corners.shape == (2, 8, 3) and np.isfinite(corners).all()
    # the boxes hold their clusters' voxels
    pts = np.asarray(det.cloud.points)
    for c in range(2):
        box = jax.tree.map(lambda x: np.asarray(x)[c], det.boxes)  # noqa: B023
        local = (pts[np.asarray(det.labels) == c] - box.center) @ box.rotation
        assert (np.abs(local) <= box.extent / 2 + 1e-5).all()


def test_system2_fused_cameras_equal_single(learn0_cloud):
    single = system2(jax.random.key(0), learn0_cloud, CONFIG2)
    p = np.asarray(learn0_cloud.points)
    v = np.asarray(learn0_cloud.valid)
    cols = np.arange(len(p)) % 640
    Ts = []
    parts = []
    for k, half in enumerate((cols < 320, cols >= 320)):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([0.1 * k, -0.2, 0.05]).as_matrix()
        T[:3, 3] = [0.3 * k, -0.1, 0.2]
        Ts.append(T)
        # each camera sees its half, in its own frame
        local = (p - T[:3, 3]) @ T[:3, :3]
        parts.append(make_cloud(local, valid=v & half))
    Ts[0] = np.eye(4)  # camera 1 is the sensor frame, where Algorithm 1 needs the centre
    parts[0] = make_cloud(p, valid=v & (cols < 320))
    fused = system2_fused(jax.random.key(0), parts, Ts, CONFIG2)
    assert int(fused.count) == int(single.count)
    np.testing.assert_allclose(
        np.sort(np.asarray(fused.sizes)), np.sort(np.asarray(single.sizes)), rtol=0.02, atol=5
    )
    a = np.asarray(single.boxes.center)[np.asarray(single.valid)]
    b = np.asarray(fused.boxes.center)[np.asarray(fused.valid)]
    assert np.abs(np.sort(a, 0) - np.sort(b, 0)).max() < 0.01


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**30))
def test_algorithm1_equals_sign_rule(seed):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    plane = jnp.asarray(np.r_[n, rng.normal()])
    cam = rng.normal(size=3) * 3
    pts = rng.normal(size=(200, 3)) * 3
    side = np.asarray(camera_side(jnp.asarray(pts), plane, jnp.asarray(cam)))
    s = pts @ n + float(plane[3])
    sc = cam @ n + float(plane[3])
    np.testing.assert_array_equal(side, s * sc > 0)


def test_system2_empty_and_no_plane():
    empty = system2(
        jax.random.key(0), make_cloud(np.full((64, 3), np.nan)), System2Config(capacity=64)
    )
    assert int(empty.count) == 0 and not np.asarray(empty.valid).any()
    assert np.isfinite(np.asarray(empty.corners)).all()
    assert not bool(empty.plane.success)


def _brick_scene(rng, yaw=0.3, distance=1.5):
    """A green 0.6 x 0.2 face (camera frame, facing the camera, turned by `yaw` about the
    view axis) in front of a grey wall, sampled every 5 mm with 1 mm noise."""
    u, v = np.meshgrid(np.arange(-0.3, 0.3, 0.005), np.arange(-0.1, 0.1, 0.005))
    R = (
        Rotation.from_rotvec([0, 0, yaw]).as_matrix()
        @ Rotation.from_rotvec([0.2, 0, 0]).as_matrix()
    )
    face = np.c_[u.ravel(), v.ravel(), np.zeros(u.size)] @ R.T + [0.05, 0.02, distance]
    wu, wv = np.meshgrid(np.arange(-1, 1, 0.01), np.arange(-1, 1, 0.01))
    wall = np.c_[wu.ravel(), wv.ravel(), np.full(wu.size, distance + 0.6)]
    pts = np.vstack([face, wall]) + rng.normal(0, 0.001, (len(face) + len(wall), 3))
    col = np.vstack(
        [np.tile([0.15, 0.62, 0.22], (len(face), 1)), np.tile([0.5, 0.5, 0.5], (len(wall), 1))]
    )
    return make_cloud(pts, col), R, np.array([0.05, 0.02, distance])


def test_system1_finds_the_brick_face():
    rng = np.random.default_rng(0)
    cloud, R, centre = _brick_scene(rng)
    cfg = System1Config(
        use_hue=True,
        hue_low=100.0,
        hue_high=160.0,
        min_saturation=0.3,
        capacity=8192,
        neighbours="radius",
    )
    frame = detect_surfaces(cloud, cfg)
    best = frame.best
    assert bool(best.found)
    np.testing.assert_allclose(np.asarray(best.centroid), centre, atol=0.01)
    assert float(best.width) == pytest.approx(0.6, abs=0.03)
    assert float(best.height) == pytest.approx(0.2, abs=0.03)
    Rb = np.asarray(best.rotation)
    assert abs(Rb[:, 0] @ R[:, 0]) > 0.999  # long edge
    assert Rb[2, 2] > 0 and abs(Rb[:, 2] @ R[:, 2]) > 0.999  # z away from the camera
    np.testing.assert_allclose(np.asarray(best.object_centre), centre + 0.1 * Rb[:, 2], atol=0.01)
    # nothing green: nothing found, and no NaN
    grey = make_cloud(np.asarray(cloud.points), np.full((cloud.capacity, 3), 0.5))
    none = detect_surfaces(grey, cfg).best
    assert not bool(none.found)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(none))


def _poses(R, centroids, found):
    t = len(centroids)
    Rs = np.stack(R)
    q = np.asarray(matrix_to_quaternion(Rs))
    z = jnp.zeros(t)
    return FramePose(
        centroid=jnp.asarray(centroids),
        face_centre=jnp.asarray(centroids),
        rotation=jnp.asarray(Rs),
        quaternion=jnp.asarray(q),
        object_centre=jnp.asarray(centroids),
        width=z + 0.6,
        height=z + 0.2,
        score=z,
        index=jnp.zeros(t, jnp.int32),
        found=jnp.asarray(found),
        degraded=jnp.zeros(t, bool),
    )


def test_average_poses_gates_and_aligns_half_turns():
    rng = np.random.default_rng(1)
    base = Rotation.from_rotvec([0.1, 0.2, 0.3])
    half = Rotation.from_rotvec([0, 0, np.pi])
    Rs, cs = [], []
    for t in range(6):
        r = base * Rotation.from_rotvec(rng.normal(0, 0.01, 3))
        if t % 2:
            r = r * half  # the same rectangle, PCA's other sign choice
        Rs.append(r.as_matrix())
        cs.append([0.5, 0.1, 2.0] + rng.normal(0, 0.005, 3))
    cs[5] = [1.5, 0.1, 2.0]  # a frame that picked another surface
    found = [True, True, True, True, False, True]
    avg = average_poses(_poses(Rs, np.asarray(cs), found))
    assert bool(avg.found)
    np.testing.assert_allclose(np.asarray(avg.centroid), np.mean(np.asarray(cs)[:4], 0), atol=1e-6)
    err = min(
        float(rotation_angle(avg.quaternion, np.roll(r.as_quat(), 1))) for r in (base, base * half)
    )
    assert err < 0.02
    nothing = average_poses(_poses(Rs, np.asarray(cs), [False] * 6))
    assert not bool(nothing.found)
