"""Perceivers and the belief over tracks: the AR-tag sensor model (resolution, view angle,
occlusion, noise) and the association, averaging and fading of tracks."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nbv.perceivers import BrickDetections, SensorWorld, TagPerceiver
from nbv.tracks import Tracks, TrackSpec, remove_track, update_tracks
from scenes import build_scene, look_at, primitive, quat_to_matrix, realsense_d435, render
from scenes.physics import object_positions, object_quaternions

EYE = np.array([0.0, 0.0, 0.6])


def _qz(a):
    return (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))


def _scene(bricks):
    """Static bricks `(centre, yaw)`, 0.6 x 0.2 x 0.2 m; the model and its `SensorWorld`."""
    m = build_scene([primitive("box", (0.6, 0.2, 0.2), (1, 0, 0, 1), c, _qz(a)) for c, a in bricks])
    q = m.qpos0()
    world = SensorWorld(
        object_positions(m, q),
        quat_to_matrix(object_quaternions(m, q)),
        m.extents,
        jnp.ones(len(bricks), bool),
    )
    return m, q, world


def _red_box(size, centre, yaw):
    """One static red box; the model, its rest pose and its `SensorWorld`."""
    m = build_scene([primitive("box", size, (1, 0, 0, 1), centre, _qz(yaw))])
    q = m.qpos0()
    world = SensorWorld(
        object_positions(m, q), quat_to_matrix(object_quaternions(m, q)), m.extents,
        jnp.ones(1, bool),
    )
    return m, q, world


def _red_system1(dims):
    """System 1 for one red class of `dims`, the distance limit at 3 m, small faces kept."""
    import dataclasses

    from nbv.perceivers import BrickClass, System1Perceiver

    return System1Perceiver(
        classes=(BrickClass(dims, 340.0, 20.0),),
        config=dataclasses.replace(System1Perceiver().config, z_limit=3.0, min_surface_points=20),
    )


def _camera(target, height=480, width=640, eye=EYE):
    return realsense_d435(height=height, width=width, T_world_cam=look_at(eye, target))


def _read(bricks, target, **kw):
    m, q, world = _scene(bricks)
    cam = _camera(target, **{k: v for k, v in kw.items() if k in ("height", "width", "eye")})
    frame = render(m, q, cam)
    return np.asarray(TagPerceiver().readable(frame, cam, world)), frame, cam, world


def test_a_facing_tag_is_read_at_the_d435_resolution_not_at_the_loops():
    # the brick's -x end (0.2 x 0.2 m, a 0.15 m tag... at most 0.8 of 0.2 = 0.16) faces the
    # camera 2 m away: 447 px focal at 480 rows gives it ~30 px a side; 72 px focal ~5 px
    bricks = [((2.0, 0.0, 0.1), 0.0)]
    read, *_ = _read(bricks, (2.0, 0.0, 0.1))
    assert read[0].tolist() == [False, True, False, False, False, False]
    small, *_ = _read(bricks, (2.0, 0.0, 0.1), height=72, width=96)
    assert not small.any()


def test_an_occluded_or_oblique_tag_is_not_read():
    # a second brick across the line of sight hides the first one's end face
    read, *_ = _read([((2.0, 0.0, 0.1), 0.0), ((1.2, 0.0, 0.1), math.pi / 2)], (2.0, 0.0, 0.1))
    assert not read[0].any()
    assert read[1].any()  # the occluder's own long face is read
    # half hidden (the occluder shifted sideways by about half the tag): not read either
    read, *_ = _read([((2.0, 0.0, 0.1), 0.0), ((1.2, 0.3, 0.1), math.pi / 2)], (2.0, 0.0, 0.1))
    assert not read[0].any()
    # the end face turned 70 degrees away from the camera: too oblique
    read, *_ = _read([((2.0, 0.0, 0.1), math.radians(70))], (2.0, 0.0, 0.1))
    assert not read[0, :2].any()
    # at 50 degrees it is read
    read, *_ = _read([((2.0, 0.0, 0.1), math.radians(50))], (2.0, 0.0, 0.1))
    assert read[0, 1]


def test_detections_carry_the_stated_noise():
    m, q, world = _scene([((2.0, 0.0, 0.1), 0.3)])
    cam = _camera((2.0, 0.0, 0.1))
    frame = render(m, q, cam)
    p = TagPerceiver(position_sigma=0.01, rotation_sigma=0.02)
    keys = jax.random.split(jax.random.key(0), 400)
    det = jax.jit(jax.vmap(lambda k: p.perceive(frame, cam, world, k)))(keys)
    assert bool(det.valid.all()) and (np.asarray(det.ident) == 0).all()
    err = np.asarray(det.centre[:, 0]) - np.asarray(world.position[0])
    # per-axis standard deviation 0.01 m: a 400-sample estimate within 10 %
    np.testing.assert_allclose(err.std(0), 0.01, rtol=0.1)
    np.testing.assert_allclose(err.mean(0), 0.0, atol=0.002)
    rel = Rotation.from_matrix(
        np.einsum("ji,njk->nik", np.asarray(world.rotation[0]), np.asarray(det.rotation[:, 0]))
    ).as_rotvec()
    np.testing.assert_allclose(rel.std(0), 0.02, rtol=0.1)
    # jit and eager agree; the valid mask rules the placeholders
    one = p.perceive(frame, cam, world, keys[0])
    np.testing.assert_allclose(np.asarray(one.centre), np.asarray(det.centre[0]), atol=1e-12)


def _det(centres, rotations=None, extents=(0.6, 0.2, 0.2), ident=None, score=None):
    n = len(centres)
    rotations = np.broadcast_to(np.eye(3), (n, 3, 3)) if rotations is None else rotations
    return BrickDetections(
        centre=jnp.asarray(centres, float),
        rotation=jnp.asarray(rotations, float),
        extents=jnp.asarray(np.broadcast_to(extents, (n, 3)), float),
        ident=jnp.asarray(np.full(n, -1) if ident is None else ident, jnp.int32),
        score=jnp.asarray(np.ones(n) if score is None else score, float),
        valid=jnp.ones(n, bool),
    )


def _far_camera():
    # looks away from every track (nothing should have been seen: no misses)
    return _camera((-5.0, 0.0, 0.0), eye=np.array([-4.0, 0.0, 0.5]))


def test_tracks_average_positions_and_rotations_with_scores():
    rng = np.random.default_rng(0)
    base = Rotation.from_rotvec([0.1, -0.2, 0.7])
    turns = [Rotation.from_rotvec(rng.normal(0, 0.05, 3)) for _ in range(4)]
    # the second and fourth are the same box described by a half turn about its z or x axis
    flips = [np.eye(3), np.diag([-1.0, -1.0, 1.0]), np.eye(3), np.diag([1.0, -1.0, -1.0])]
    Rs = [(base * t).as_matrix() @ f for t, f in zip(turns, flips, strict=True)]
    cs = np.array([1.0, 2.0, 0.1]) + rng.normal(0, 0.01, (4, 3))
    w = np.array([1.0, 0.5, 0.8, 0.2])
    cam = _far_camera()
    depth = jnp.zeros((480, 640))
    tr = Tracks.empty(4, jnp.float64)
    for i in range(4):
        tr = update_tracks(tr, _det(cs[i : i + 1], Rs[i][None], score=w[i : i + 1]), cam, depth)
    assert np.asarray(tr.alive).tolist() == [True, False, False, False]
    assert int(tr.hits[0]) == 4
    np.testing.assert_allclose(np.asarray(tr.position[0]), (w[:, None] * cs).sum(0) / w.sum())
    # oracle: scipy's weighted quaternion mean (the chordal L2 mean) of the unflipped rotations
    ref = Rotation.from_matrix([(base * t).as_matrix() for t in turns]).mean(weights=w)
    got = Rotation.from_matrix(np.asarray(tr.rotation[0]))
    assert (got.inv() * ref).magnitude() < 1e-9


def test_tracks_gate_classes_identities_and_overflow():
    cam, depth = _far_camera(), jnp.zeros((480, 640))
    tr = Tracks.empty(3, jnp.float64)
    tr = update_tracks(tr, _det([[0.0, 0.0, 0.1], [1.0, 0.0, 0.1]]), cam, depth)
    assert np.asarray(tr.alive).tolist() == [True, True, False]
    # 0.05 m from the first: joins it; 0.5 m from both: a new track; another class near the
    # second: a new track, and no slot is left for it
    tr = update_tracks(tr, _det([[0.05, 0.0, 0.1]]), cam, depth)
    assert int(tr.hits[0]) == 2 and not bool(tr.alive[2])
    tr = update_tracks(tr, _det([[0.5, 0.5, 0.1]]), cam, depth)
    assert bool(tr.alive[2]) and not bool(tr.overflow)
    tr = update_tracks(tr, _det([[1.0, 0.05, 0.1]], extents=(1.2, 0.2, 0.2)), cam, depth)
    assert bool(tr.overflow) and int(tr.hits[1]) == 1
    # two bricks side by side (centres 0.2 m apart) stay two tracks; two faces of one brick
    # seen in the same frame (centres 1 cm apart) are one
    pair = update_tracks(
        Tracks.empty(3, jnp.float64), _det([[0, 0, 0.1], [0, 0.2, 0.1]]), cam, depth
    )
    assert np.asarray(pair.alive).tolist() == [True, True, False]
    faces = update_tracks(
        Tracks.empty(3, jnp.float64), _det([[0, 0, 0.1], [0, 0.01, 0.1]]), cam, depth
    )
    assert np.asarray(faces.alive).tolist() == [True, False, False] and int(faces.hits[0]) == 2
    # identities: a tag's code joins its own track wherever it is seen
    tr = Tracks.empty(2, jnp.float64)
    tr = update_tracks(tr, _det([[0.0, 0.0, 0.1]], ident=[7]), cam, depth)
    tr = update_tracks(tr, _det([[0.0, 0.0, 0.1], [2.0, 0.0, 0.1]], ident=[3, 7]), cam, depth)
    assert np.asarray(tr.ident).tolist() == [7, 3]
    np.testing.assert_allclose(np.asarray(tr.position[0]), [1.0, 0.0, 0.1])
    assert not bool(remove_track(tr, 0).alive[0]) and bool(remove_track(tr, -1).alive[0])


def test_a_track_fades_when_it_should_be_seen_and_is_not():
    target = np.array([2.0, 0.0, 0.1])
    cam = _camera(target)
    spec = TrackSpec(max_misses=2)
    tr = update_tracks(
        Tracks.empty(2, jnp.float64), _det([target]), _far_camera(), jnp.zeros((480, 640)), spec
    )
    empty = jnp.zeros((480, 640))  # nothing there: it should have been seen
    hidden = jnp.full((480, 640), 1.0)  # a wall 1 m in front: it could not be
    behind = update_tracks(tr, _det(np.zeros((0, 3))), cam, hidden, spec)
    assert bool(behind.alive[0]) and int(behind.misses[0]) == 0
    once = update_tracks(tr, _det(np.zeros((0, 3))), cam, empty, spec)
    assert bool(once.alive[0]) and int(once.misses[0]) == 1
    # a detection resets the count; two misses in a row drop it
    again = update_tracks(once, _det([target]), cam, empty, spec)
    assert int(again.misses[0]) == 0
    twice = update_tracks(once, _det(np.zeros((0, 3))), cam, empty, spec)
    assert not bool(twice.alive[0])


def test_a_brick_no_frame_showed_never_enters_the_belief():
    # brick 1 stands behind a wall of bricks from every camera of the sequence
    bricks = [
        ((2.0, 0.0, 0.1), 0.0),
        ((3.2, 0.0, 0.1), 0.0),
        ((2.6, 0.0, 0.1), math.pi / 2),
        ((2.6, 0.0, 0.3), math.pi / 2),
        ((2.6, 0.0, 0.5), math.pi / 2),
    ]
    m, q, world = _scene(bricks)
    p = TagPerceiver()
    tr = Tracks.empty(8, jnp.float64)
    for i, y in enumerate((-0.2, 0.0, 0.2)):
        cam = _camera((2.0, y, 0.1))
        frame = render(m, q, cam)
        det = p.perceive(frame, cam, world, jax.random.key(i))
        tr = update_tracks(tr, det, cam, frame.depth)
    known = set(np.asarray(tr.ident)[np.asarray(tr.alive)].tolist())
    assert 0 in known and 1 not in known


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_update_tracks_vmaps_like_a_loop(dtype):
    cam, depth = _far_camera(), jnp.zeros((480, 640))
    rng = np.random.default_rng(2)
    dets = [_det(rng.uniform(0, 2, (3, 3))) for _ in range(3)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *dets)
    batched = jax.jit(jax.vmap(lambda d: update_tracks(Tracks.empty(4, dtype), d, cam, depth)))(
        stacked
    )
    for i, d in enumerate(dets):
        one = update_tracks(Tracks.empty(4, dtype), d, cam, depth)
        np.testing.assert_allclose(
            np.asarray(batched.position[i]), np.asarray(one.position), atol=1e-6
        )
        assert batched.position.dtype == dtype


def test_system1_perceiver_finds_bricks_from_depth_alone():
    import dataclasses

    from nbv.perceivers import BrickClass, System1Perceiver

    DEFAULT_S1 = System1Perceiver().config

    m, q, world = _scene([((2.0, 0.0, 0.1), 0.4), ((2.2, 0.8, 0.1), -0.3)])
    cam = realsense_d435(
        height=240, width=320, T_world_cam=look_at([0.3, 0.2, 1.6], [2.0, 0.4, 0.1])
    )
    frame = render(m, q, cam)
    # red bricks, seen from 2.3 m in a noise-free frame: a red class, the distance limit at 3 m
    red = BrickClass((0.6, 0.2, 0.2), 340.0, 20.0)
    p = System1Perceiver(classes=(red,), config=dataclasses.replace(DEFAULT_S1, z_limit=3.0))
    det = jax.jit(p.perceive)(frame, cam, world, jax.random.key(0))
    # the thesis' classes (green, blue, orange) filter red out; the default 1.5 m limit drops them
    for other in (System1Perceiver(), dataclasses.replace(p, config=DEFAULT_S1)):
        assert not np.asarray(
            jax.jit(other.perceive)(frame, cam, world, jax.random.key(0)).valid
        ).any()
    # it reads no ground truth: a world of NaNs gives the same detections
    nan_world = jax.tree.map(
        lambda a: jnp.full_like(a, jnp.nan) if a.dtype.kind == "f" else a, world
    )
    same = jax.jit(p.perceive)(frame, cam, nan_world, jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(same.centre), np.asarray(det.centre))
    # every surface it keeps is a face of one of the two bricks, placed at that brick's centre;
    # the tracks merge the faces of a brick into one
    v = np.asarray(det.valid)
    assert v.sum() >= 2
    truth = np.asarray(world.position)
    err = np.linalg.norm(np.asarray(det.centre)[v][:, None] - truth[None], axis=2).min(1)
    assert (err < 0.02).all()
    tr = update_tracks(Tracks.empty(8, det.centre.dtype), det, cam, frame.depth)
    alive = np.asarray(tr.alive)
    assert alive.sum() == 2
    pos = np.asarray(tr.position)[alive]
    for t in truth:
        assert np.linalg.norm(pos - t, axis=1).min() < 0.02


def test_system1_perceiver_rejects_a_reading_below_the_ground():
    import dataclasses

    from nbv.perceivers import BrickClass

    # a 0.2 m red cube on the ground, seen from above: its square top matches the end face
    # of a 1.2 m brick class, read as a brick standing upright with its centre 0.6 m under
    # that face, 0.4 m under the ground; the robot knows it stands on the ground
    m, q, world = _red_box((0.2, 0.2, 0.2), (1.6, 0.0, 0.1), 0.3)
    cam = realsense_d435(height=240, width=320, T_world_cam=look_at([0.9, 0.0, 1.0], [1.6, 0, 0]))
    frame = render(m, q, cam)
    p = _red_system1((1.2, 0.2, 0.2))
    naive = jax.jit(dataclasses.replace(p, ground_z=None).perceive)(
        frame, cam, world, jax.random.key(0)
    )
    v = np.asarray(naive.valid)
    under = v & (np.asarray(naive.centre)[:, 2] < -0.3)  # the upright reading
    assert under.any()
    # (its side faces read as end faces of a lying brick, whose box stays above the ground)
    det = jax.jit(p.perceive)(frame, cam, world, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(det.valid), v & ~under)
    # a real brick lying on the ground stays
    m2, q2, world2 = _scene([((1.6, 0.0, 0.1), 0.3)])
    frame2 = render(m2, q2, cam)
    green_red = BrickClass((0.6, 0.2, 0.2), 340.0, 20.0)
    p2 = dataclasses.replace(p, classes=(green_red,))
    det2 = jax.jit(p2.perceive)(frame2, cam, world2, jax.random.key(0))
    v2 = np.asarray(det2.valid)
    assert v2.any()
    err = np.linalg.norm(np.asarray(det2.centre)[v2] - np.asarray(world2.position)[0], axis=1)
    assert (err < 0.03).all()


def test_system2_perceiver_boxes_bricks_apart_on_the_ground():
    from nbv.perceivers import System2Perceiver

    m, q, world = _scene([((1.2, -0.3, 0.1), 0.3), ((1.3, 0.4, 0.1), -0.4)])
    cam = realsense_d435(
        height=240, width=320, T_world_cam=look_at([0.0, 0.0, 0.9], [1.25, 0.0, 0.1])
    )
    frame = render(m, q, cam)
    p = System2Perceiver()
    det = jax.jit(p.perceive)(frame, cam, world, jax.random.key(0))
    v = np.asarray(det.valid)
    assert v.sum() == 2
    truth = np.asarray(world.position)
    err = np.linalg.norm(np.asarray(det.centre)[v][:, None] - truth[None], axis=2).min(1)
    assert (err < 0.05).all(), err
    # the boxes are about the bricks' size, in the world frame
    ext = np.sort(np.asarray(det.extents)[v], axis=1)
    np.testing.assert_allclose(ext, [[0.2, 0.2, 0.6]] * 2, atol=0.06)
    # it reads no ground truth
    nan_world = jax.tree.map(
        lambda a: jnp.full_like(a, jnp.nan) if a.dtype.kind == "f" else a, world
    )
    same = jax.jit(p.perceive)(frame, cam, nan_world, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(same.centre), np.asarray(det.centre))


def test_system1_perceiver_places_a_long_brick_that_runs_out_of_the_image():
    import dataclasses

    # a 1.2 m red brick on the ground, seen from 0.9 m: its far end runs out of the image's
    # left edge, so no face of it passes the rectangle test; its near end shows where it ends
    m, q, world = _red_box((1.2, 0.2, 0.2), (0.0, 0.0, 0.1), 0.0)
    cam = realsense_d435(
        height=240, width=320, T_world_cam=look_at([0.0, -0.9, 0.6], [0.4, 0.0, 0.1])
    )
    frame = render(m, q, cam)
    assert (np.asarray(frame.object)[:, 0] == 0).any()  # the brick reaches the image's edge
    p = _red_system1((1.2, 0.2, 0.2))
    plain = jax.jit(dataclasses.replace(p, edges=False).perceive)(
        frame, cam, world, jax.random.key(0)
    )
    assert not np.asarray(plain.valid).any()
    det = jax.jit(p.perceive)(frame, cam, world, jax.random.key(0))
    v = np.asarray(det.valid)
    assert v.any()
    truth = np.asarray(world.position)[0]
    err = np.linalg.norm(np.asarray(det.centre)[v] - truth, axis=1)
    assert (err < 0.02).all(), err
    # the brick's long axis is world x (a half turn is the same box)
    axis = np.asarray(det.rotation)[v][:, :, 0]
    np.testing.assert_allclose(np.abs(axis[:, 0]), 1.0, atol=0.02)
    np.testing.assert_allclose(np.sort(np.asarray(det.extents)[v], 1), [[0.2, 0.2, 1.2]] * v.sum())
