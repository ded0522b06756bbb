"""System 2's gravity-aligned boxes: footprint rectangles against a rotating-calipers oracle,
boxes of partial views (two faces of a box on a plane) against the analytic centre, known
class extents on the far side, bad input, float32, jit and vmap, and System 2 end to end."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from pose import (
    System2Config,
    footprint_rectangle,
    footprint_rectangles,
    gravity_boxes,
    make_cloud,
    system2,
    system2_fused,
)


def calipers(q: np.ndarray, criterion: str) -> float:
    """Oracle: the smallest area (or half perimeter) over rectangles with a side along an edge
    of the convex hull (where the optimum lies), numpy + scipy."""
    hull = q[ConvexHull(q).vertices]
    best = np.inf
    for k in range(len(hull)):
        e = hull[(k + 1) % len(hull)] - hull[k]
        e /= np.linalg.norm(e)
        a, b = hull @ e, hull @ np.array([-e[1], e[0]])
        w, h = np.ptp(a), np.ptp(b)
        best = min(best, w * h if criterion == "area" else w + h)
    return best


def rect_value(rect, criterion):
    w, h = np.asarray(rect.extent)
    return w * h if criterion == "area" else w + h


def contains(rect, q, tol):
    t = float(rect.angle)
    a = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
    local = (q - np.asarray(rect.center)) @ a.T
    return bool((np.abs(local) <= np.asarray(rect.extent) / 2 + tol).all())


def random_footprint(rng, n=200):
    kind = rng.integers(3)
    if kind == 0:  # a blob
        q = rng.normal(size=(n, 2)) * rng.uniform(0.05, 1.0, 2)
    elif kind == 1:  # an L of two noisy segments
        u = rng.uniform(0, 1, n)
        half = n // 2
        q = np.r_[
            np.c_[u[:half] * rng.uniform(0.3, 1.5), np.zeros(half)],
            np.c_[np.zeros(n - half), u[half:] * rng.uniform(0.3, 1.5)],
        ]
        q += rng.normal(0, 0.003, q.shape)
    else:  # points on an arc (a sphere's or cylinder's visible side)
        t = rng.uniform(0, rng.uniform(1.0, 5.0), n)
        q = np.c_[np.cos(t), np.sin(t)] * 0.5
    c, s = np.cos(rng.uniform(0, 6.3)), np.sin(rng.uniform(0, 6.3))
    return q @ np.array([[c, -s], [s, c]]).T + rng.normal(size=2) * 3


@pytest.mark.parametrize("criterion", ["area", "perimeter"])
def test_footprint_rectangle_equals_calipers_oracle(x64, criterion):
    rng = np.random.default_rng(0)
    fit = jax.jit(lambda q: footprint_rectangle(q, criterion=criterion))
    for trial in range(30):
        q = random_footprint(rng)
        rect = fit(q) if trial % 2 else footprint_rectangle(q, criterion=criterion)
        best = calipers(q, criterion)
        assert rect_value(rect, criterion) == pytest.approx(best, rel=1e-6, abs=1e-9)
        assert contains(rect, q, 1e-9)
        assert 0 <= float(rect.angle) < np.pi / 2


def test_footprint_per_label_and_vmap_equal_loop(x64):
    rng = np.random.default_rng(1)
    qs = [random_footprint(rng, 60) for _ in range(5)]
    q = np.concatenate(qs)
    labels = np.repeat(np.arange(5), 60)
    labels[::7] = -1  # unlabelled points belong to no group
    q[3] = np.nan  # a non-finite point is ignored
    batched = jax.jit(footprint_rectangles, static_argnums=2)(q, labels, 6)
    for c in range(5):
        one = footprint_rectangle(q, labels == c)
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(np.asarray(b)[c], np.asarray(a), atol=1e-9)
    assert int(batched.count[5]) == 0 and float(batched.area[5]) == 0.0
    stack = np.stack(qs)
    masks = rng.uniform(size=stack.shape[:2]) < 0.8
    vm = jax.vmap(footprint_rectangle)(stack, masks)
    for i in range(5):
        one = footprint_rectangle(stack[i], masks[i])
        np.testing.assert_allclose(np.asarray(vm.extent)[i], np.asarray(one.extent), atol=1e-9)
        np.testing.assert_allclose(np.asarray(vm.center)[i], np.asarray(one.center), atol=1e-9)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_hull_prefilter_keeps_every_hull_vertex_and_the_same_rectangles(dtype):
    """`hull_slots` searches only the possible hull vertices: every vertex scipy's hull names
    survives the prefilter, and the rectangles are bitwise those of the full search (and of
    its fallback when the survivors do not fit)."""
    from pose.footprint import _hull_candidates

    rng = np.random.default_rng(7)
    fit = {
        s: jax.jit(
            lambda q, l, s=s: footprint_rectangles(q, l, 5, criterion="perimeter", hull_slots=s)
        )
        for s in (None, 800, 200, 8)
    }
    dropped = 0
    for _ in range(12):
        qs = [random_footprint(rng, int(rng.integers(40, 300))) for _ in range(4)]
        q = np.concatenate(qs).astype(dtype)
        labels = np.repeat(np.arange(4), [len(x) for x in qs])
        labels[rng.uniform(size=len(q)) < 0.1] = -1
        order = np.argsort(np.where(labels >= 0, labels, 5), kind="stable")
        seg = np.where(labels >= 0, labels, 5)[order]
        keep = np.asarray(_hull_candidates(jnp.asarray(q[order]), jnp.asarray(seg), 5))
        for c in range(4):
            own = q[order][seg == c].astype(np.float64)
            vertices = ConvexHull(own).vertices
            assert keep[seg == c][vertices].all()
            dropped += int((~keep[seg == c]).sum())
        ref = fit[None](q, labels)
        for s in (800, 200, 8):
            got = fit[s](q, labels)
            for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got), strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert dropped > 0.5 * 12 * 4 * 40  # the filter removes most interior points


def box_frame(yaw, tilt=(0.0, 0.0, 0.0)):
    """World-from-box rotation: `yaw` about the plane's normal, the plane tilted by `tilt`."""
    T = Rotation.from_rotvec(tilt).as_matrix()
    return T @ Rotation.from_rotvec([0, 0, yaw]).as_matrix(), T


def visible_faces(rng, dims, centre, R, cams, spacing=0.01, noise=0.001):
    """Points on the vertical faces (and top) of a box standing on the plane that some camera
    sees (outward normal towards the camera), with Gaussian noise."""
    dims = np.asarray(dims, float)
    pts = []
    for axis in range(3):
        for sign in (-1, 1):
            if axis == 2 and sign < 0:
                continue  # the bottom rests on the plane
            normal = R[:, axis] * sign
            face_c = centre + normal * dims[axis] / 2
            if not any((np.asarray(c) - face_c) @ normal > 0 for c in cams):
                continue
            o = [a for a in range(3) if a != axis]
            u = np.arange(-dims[o[0]] / 2, dims[o[0]] / 2 + 1e-9, spacing)
            v = np.arange(-dims[o[1]] / 2, dims[o[1]] / 2 + 1e-9, spacing)
            uu, vv = np.meshgrid(u, v)
            local = np.zeros((uu.size, 3))
            local[:, axis] = sign * dims[axis] / 2
            local[:, o[0]], local[:, o[1]] = uu.ravel(), vv.ravel()
            pts.append(local)
    p = np.concatenate(pts) @ R.T + centre
    return p + rng.normal(0, noise, p.shape)


def plane_of(T, offset=(0.0, 0.0, 0.0)):
    """`(n, d)` of the plane through `offset` with normal `T`'s z axis."""
    n = T[:, 2]
    return np.r_[n, -n @ np.asarray(offset)]


@pytest.mark.parametrize(
    "yaw,tilt", [(0.0, (0, 0, 0)), (0.4, (0, 0, 0)), (1.3, (0, 0, 0)), (0.7, (0.25, -0.15, 0))]
)
def test_gravity_box_of_two_faces(x64, yaw, tilt):
    rng = np.random.default_rng(2)
    dims = np.array([1.0, 0.6, 0.8])
    R, T = box_frame(yaw, tilt)
    base = np.array([2.0, 0.3, 0.0])
    centre = base + R[:, 2] * dims[2] / 2
    cam = base + R @ np.array([-2.5, -2.0, 0.3])  # low: sees two vertical faces, not the top
    p = visible_faces(rng, dims, centre, R, [cam])
    labels = np.zeros(len(p), int)
    box, valid = jax.jit(gravity_boxes, static_argnums=2)(p, labels, 1, plane_of(T, base), cam)
    assert bool(valid[0])
    assert np.linalg.norm(np.asarray(box.center[0]) - centre) < 0.004
    np.testing.assert_allclose(np.asarray(box.extent[0]), dims, atol=0.01)  # noise: 3 sigma
    Rb = np.asarray(box.rotation[0])
    np.testing.assert_allclose(Rb[:, 2], R[:, 2], atol=1e-9)  # up: the plane's normal
    assert abs(Rb[:, 0] @ R[:, 0]) > 0.9999  # the long side along the box's length
    np.testing.assert_allclose(Rb.T @ Rb, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rb) == pytest.approx(1.0)
    # the plane given with its normal pointing away from the camera: up still faces the camera
    flipped, _ = gravity_boxes(p, labels, 1, -plane_of(T, base), cam)
    np.testing.assert_allclose(np.asarray(flipped.center), np.asarray(box.center), atol=1e-12)
    np.testing.assert_allclose(np.asarray(flipped.rotation), np.asarray(box.rotation), atol=1e-12)
    # the PCA box of the same points is off the centre (the reason for the gravity box)
    from pose.system2 import boxes_per_label

    pca_box, _ = boxes_per_label(jnp.asarray(p), jnp.asarray(labels), 1)
    assert np.linalg.norm(np.asarray(pca_box.center[0]) - centre) > 0.05


def test_gravity_box_float32_far_from_origin():
    rng = np.random.default_rng(3)
    dims = np.array([0.9, 0.5, 0.4])
    R, T = box_frame(0.9, (0.1, 0.05, 0.0))
    base = np.array([4.0, -3.0, 1.5])
    centre = base + R[:, 2] * dims[2] / 2
    cam = base + R @ np.array([-3.0, 2.5, 0.2])  # sees the -x and +y faces
    p = visible_faces(rng, dims, centre, R, [cam]).astype(np.float32)
    assert p.dtype == np.float32
    box, valid = jax.jit(gravity_boxes, static_argnums=2)(
        p,
        np.zeros(len(p), np.int32),
        1,
        plane_of(T, base).astype(np.float32),
        cam.astype(np.float32),
    )
    assert box.center.dtype == jnp.float32 and bool(valid[0])
    assert np.linalg.norm(np.asarray(box.center[0], float) - centre) < 0.005
    np.testing.assert_allclose(np.asarray(box.extent[0]), dims, atol=0.008)


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_known_extents_extend_away_from_the_camera(x64, side):
    # `side`: the camera in front of one long face or the other, so the seen face is the
    # footprint rectangle's low side in one case and its high side in the other
    rng = np.random.default_rng(4)
    dims = np.array([1.0, 0.6, 0.8])
    R, T = box_frame(0.3)
    centre = R[:, 2] * 0.4 + np.array([3.0, 1.0, 0.0])
    # straight in front of the box's long face: only that face (and no top) is seen
    cam = centre + side * R[:, 1] * 3.0 + np.array([0, 0, 0.1])
    p = visible_faces(rng, dims, centre, R, [cam])
    labels = np.zeros(len(p), int)
    fitted, ok = gravity_boxes(p, labels, 1, plane_of(T), cam)
    assert bool(ok[0])  # noisy points give the single face a (thin) footprint
    # without the extents the box is the visible face: half the box's width towards the camera
    assert np.linalg.norm(np.asarray(fitted.center[0])[:2] - centre[:2]) > 0.25
    known, ok = jax.jit(gravity_boxes, static_argnums=2)(
        p, labels, 1, plane_of(T), cam, np.array([0.6, 1.0, 0.8])
    )
    assert bool(ok[0])
    np.testing.assert_allclose(np.asarray(known.extent[0]), dims, atol=1e-12)
    assert np.linalg.norm(np.asarray(known.center[0]) - centre) < 0.005
    # two cameras a quarter turn apart see two faces; the box still sits on the far side
    cams = np.stack([cam, centre + side * R[:, 0] * 3.0 + np.array([0, 0, 0.1])])
    p2 = visible_faces(rng, dims, centre, R, cams)
    two, ok = gravity_boxes(p2, np.zeros(len(p2), int), 1, plane_of(T), cams, dims)
    assert bool(ok[0]) and np.linalg.norm(np.asarray(two.center[0]) - centre) < 0.005
    # the visible points lie inside the box
    local = (p2 - np.asarray(two.center[0])) @ np.asarray(two.rotation[0])
    assert (np.abs(local) <= dims / 2 + 0.01).all()  # the near faces sit at noisy extremes


def test_known_extents_on_a_sphere_seen_by_two_cameras(x64):
    """A unit sphere seen from two cameras a quarter turn apart: the footprint is three
    quarters of a disc, its rectangle turned 45 degrees; the unit class box extends away."""
    rng = np.random.default_rng(5)
    c = np.array([0.0, 0.0, 0.5])
    cams = np.array([[-4.0, 0.0, 0.3], [0.0, -4.0, 0.3]])
    d = rng.normal(size=(20000, 3))
    s = c + 0.5 * d / np.linalg.norm(d, axis=1, keepdims=True)
    seen = np.zeros(len(s), bool)
    for cam in cams:  # points whose tangent plane faces the camera
        seen |= np.einsum("ij,ij->i", s - c, cam - s) > 0
    p = s[seen & (s[:, 2] > 0.01)]
    box, ok = gravity_boxes(p, np.zeros(len(p), int), 1, np.array([0, 0, 1.0, 0]), cams, (1, 1, 1))
    assert bool(ok[0]) and np.linalg.norm(np.asarray(box.center[0]) - c) < 0.01


def test_bad_input_gives_masked_boxes_or_errors(x64):
    cam = np.array([0.0, 0.0, 2.0])
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    rng = np.random.default_rng(6)
    blob = rng.uniform(-0.2, 0.2, (50, 3)) + [1.0, 0.0, 0.3]

    def check(points, labels, n=3, **kw):
        box, valid = gravity_boxes(points, labels, n, plane, cam, **kw)
        for leaf in jax.tree.leaves(box):
            assert np.isfinite(np.asarray(leaf)).all()
        return np.asarray(valid)

    # empty: no labelled point
    assert not check(blob, np.full(50, -1)).any()
    assert not check(np.zeros((0, 3)), np.zeros(0, int)).any()
    # no point at least `min_height` above the plane: no footprint
    assert not check(blob, np.zeros(50, int), min_height=1.0).any()
    assert check(blob, np.zeros(50, int), min_height=0.2)[0]
    # below the plane (not on the cameras' side)
    assert not check(blob - [0, 0, 1.0], np.zeros(50, int)).any()
    # one point, and collinear points (a vertical line, a line in the plane's direction)
    assert not check(np.array([[1.0, 0.0, 0.5]]), np.zeros(1, int)).any()
    line = np.c_[np.full(20, 1.0), np.full(20, 0.2), np.linspace(0.1, 0.9, 20)]
    assert not check(line, np.zeros(20, int)).any()
    flat = np.c_[np.linspace(0.5, 1.5, 20), np.linspace(0, 0.3, 20), np.linspace(0.1, 0.5, 20)]
    assert not check(flat, np.zeros(20, int)).any()
    assert not check(flat, np.zeros(20, int), extents=(1, 1, 1)).any()
    # NaN points are ignored; a cluster of only NaNs is empty
    with_nan = np.r_[blob, np.full((5, 3), np.nan)]
    labels = np.r_[np.zeros(50, int), np.zeros(5, int)]
    nan_labels = np.r_[labels, np.ones(3, int)]
    valid = check(np.r_[with_nan, np.full((3, 3), np.nan)], nan_labels)
    assert valid.tolist() == [True, False, False]
    a, _ = gravity_boxes(with_nan, labels, 1, plane, cam)
    b, _ = gravity_boxes(blob, np.zeros(50, int), 1, plane, cam)
    np.testing.assert_allclose(np.asarray(a.center), np.asarray(b.center), atol=1e-12)
    # a NaN or zero plane, a NaN camera, bad extents: errors, also under jit
    for bad in (np.array([np.nan, 0, 1, 0]), np.zeros(4)):
        with pytest.raises(eqx.EquinoxRuntimeError, match="plane coefficients"):
            eqx.filter_jit(gravity_boxes)(blob, np.zeros(50, int), 1, bad, cam)
    with pytest.raises(eqx.EquinoxRuntimeError, match="camera"):
        gravity_boxes(blob, np.zeros(50, int), 1, plane, np.array([np.nan, 0, 0]))
    with pytest.raises(eqx.EquinoxRuntimeError, match="extents"):
        gravity_boxes(blob, np.zeros(50, int), 1, plane, cam, np.array([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="box must be"):
        System2Config(box="obb")
    with pytest.raises(ValueError, match="extents"):
        System2Config(extents=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="gravity"):
        System2Config(box="pca", extents=(1.0, 1.0, 1.0))


def test_gravity_boxes_vmap_equals_loop(x64):
    rng = np.random.default_rng(7)
    dims = np.array([1.0, 0.6, 0.8])
    cam = np.array([-2.0, -2.5, 0.3])
    batch = []
    for yaw in (0.1, 0.6, 1.2):
        R, _ = box_frame(yaw)
        p = visible_faces(rng, dims, R[:, 2] * 0.4, R, [cam], spacing=0.05)[:300]
        batch.append(np.pad(p, ((0, 300 - len(p)), (0, 0))))
    pts = np.stack(batch)
    labels = np.zeros(pts.shape[:2], int)
    plane = np.array([0, 0, 1.0, 0])
    f = jax.vmap(lambda p, l: gravity_boxes(p, l, 2, plane, cam))
    boxes, valid = jax.jit(f)(pts, labels)
    for i in range(3):
        one, v = gravity_boxes(pts[i], labels[i], 2, plane, cam)
        np.testing.assert_array_equal(np.asarray(valid)[i], np.asarray(v))
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(boxes), strict=True):
            np.testing.assert_allclose(np.asarray(b)[i], np.asarray(a), atol=1e-10)


# System 2 end to end ---------------------------------------------------------------------


def ground_scene(rng, cams, yaw=0.5, dims=(1.0, 0.6, 0.8), centre_xy=(2.5, 0.3)):
    """A 4 m x 4 m ground (z = 0, 2 cm grid, 2 mm noise) with a box standing on it, in the
    world frame, as the cameras would see it (occluded ground is kept: it is on the plane)."""
    R, _ = box_frame(yaw)
    centre = np.array([*centre_xy, dims[2] / 2])
    box = visible_faces(rng, dims, centre, R, cams, spacing=0.01, noise=0.002)
    g = np.arange(0.5, 4.5, 0.02)
    gx, gy = np.meshgrid(g, g - 2.0)
    ground = np.c_[gx.ravel(), gy.ravel(), rng.normal(0, 0.002, gx.size)]
    local = (ground - centre) @ R
    ground = ground[~((np.abs(local[:, :2]) < np.asarray(dims[:2]) / 2 + 0.02).all(1))]
    return np.r_[ground, box], centre


KW = dict(leaf=0.02, max_distance=6.0, ransac_threshold=0.01, cluster_tolerance=0.05)
CFG = System2Config(**KW)


def test_system2_gravity_box_end_to_end(x64):
    rng = np.random.default_rng(8)
    R, _ = box_frame(0.5)
    cam = np.array([2.5, 0.3, 0.5]) + R @ np.array([-2.0, -1.6, 0.0])  # sees two faces
    pts, centre = ground_scene(rng, [cam])
    cloud = make_cloud(pts)
    results = {}
    for name, cfg in {
        "gravity": CFG,
        "pca": System2Config(**KW, box="pca"),
        "extents": System2Config(**KW, extents=(0.6, 1.0, 0.8)),
    }.items():
        det = system2(jax.random.key(0), cloud, cfg, camera=cam)
        assert int(det.count) == 1 and bool(det.valid[0])
        results[name] = np.linalg.norm(np.asarray(det.boxes.center[0]) - centre)
        assert np.isfinite(np.asarray(det.corners)).all()
    assert results["gravity"] < 0.02 and results["extents"] < 0.02
    assert results["pca"] > 0.05
    # all the object's points below the plane: nothing stands on it
    sunk = np.where(pts[:, 2:] > 0.01, pts - [0, 0, 1.0], pts)
    det = system2(jax.random.key(0), make_cloud(sunk), CFG, camera=cam)
    assert int(det.count) == 0 and not np.asarray(det.valid).any()
    assert np.isfinite(np.asarray(det.corners)).all()


def test_system2_fused_gravity_box_uses_both_cameras(x64):
    rng = np.random.default_rng(9)
    R, _ = box_frame(0.2)
    # each camera squarely in front of one face: only the fused cloud has both
    cams = [
        np.array([2.5, 0.3, 0.4]) + R @ np.array([-2.0, 0, 0]),
        np.array([2.5, 0.3, 0.4]) + R @ np.array([0, -2.0, 0]),
    ]
    pts, centre = ground_scene(rng, cams, yaw=0.2)
    clouds, Ts = [], []
    for i, eye in enumerate(cams):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([0.1 * i, 0.2, 0.3 * i]).as_matrix()
        T[:3, 3] = eye
        Ts.append(T)
        half = pts[i::2]  # each camera holds half of the points, in its own frame
        clouds.append(make_cloud((half - T[:3, 3]) @ T[:3, :3]))
    cfg = System2Config(**KW, extents=(1.0, 0.6, 0.8))
    for config in (CFG, cfg):
        det = system2_fused(jax.random.key(1), clouds, Ts, config)
        assert int(det.count) == 1
        assert np.linalg.norm(np.asarray(det.boxes.center[0]) - centre) < 0.02


def test_seen_faces_at_their_mode_under_depth_noise(x64):
    """Two faces seen by two cameras with 2 cm depth noise along the rays: the extremes sit
    about 3 sigma in front of the faces; the faces' density modes put the box on the object."""
    rng = np.random.default_rng(10)
    dims = np.array([1.0, 1.0, 1.0])
    R, _ = box_frame(0.35)
    centre = np.array([3.0, 0.5, 0.5])
    cams = np.stack([centre - 4.0 * R[:, 0], centre - 4.0 * R[:, 1]]) * [1, 1, 0] + [0, 0, 0.1]
    parts = []
    for cam in cams:
        p = visible_faces(rng, dims, centre, R, [cam], spacing=0.02, noise=0.0)
        ray = (p - cam) / np.linalg.norm(p - cam, axis=1, keepdims=True)
        parts.append(p + ray * rng.normal(0, 0.02, (len(p), 1)))
    p = np.concatenate(parts)
    labels = np.zeros(len(p), int)
    plane = np.array([0, 0, 1.0, 0])
    extreme, _ = gravity_boxes(p, labels, 1, plane, cams)
    mode, ok = jax.jit(gravity_boxes, static_argnums=2)(p, labels, 1, plane, cams, bandwidth=0.03)
    known, _ = gravity_boxes(p, labels, 1, plane, cams, dims, bandwidth=0.03)
    err = {
        name: np.linalg.norm(np.asarray(b.center[0])[:2] - centre[:2])
        for name, b in (("extreme", extreme), ("mode", mode), ("known", known))
    }
    assert bool(ok[0])
    assert err["extreme"] > 0.02  # both near faces' noise tails pull the centre to the cameras
    assert err["mode"] < 0.01 and err["known"] < 0.01
    np.testing.assert_allclose(np.asarray(mode.extent[0])[:2], dims[:2], atol=0.02)


def test_system2_mosd_mode_boxes_near_extreme_boxes(pcl_dir):
    """On the real mOSD scan (two boxes on a table) the default boxes (seen faces at their
    modes) stay within the sensor's noise of the boxes that hold every point."""
    from pose import load_pcd

    cloud = load_pcd(pcl_dir / "mOSD" / "learn0.pcd")
    kw = dict(max_distance=2.0, capacity=16384)
    a = system2(jax.random.key(0), cloud, System2Config(**kw))
    b = system2(jax.random.key(0), cloud, System2Config(**kw, faces="extreme"))
    assert int(a.count) == int(b.count) == 2
    va, vb = np.asarray(a.valid), np.asarray(b.valid)
    ca, cb = np.asarray(a.boxes.center)[va], np.asarray(b.boxes.center)[vb]
    assert np.abs(ca - cb).max() < 0.01
    ea, eb = np.asarray(a.boxes.extent)[va], np.asarray(b.boxes.extent)[vb]
    assert (ea <= eb + 1e-6).all() and (eb - ea).max() < 0.02
    up = np.asarray(a.boxes.rotation)[va][:, :, 2]
    n = np.asarray(a.plane.coefficients[:3])
    np.testing.assert_allclose(np.abs(up @ n), 1, atol=1e-5)  # up: the table's normal
