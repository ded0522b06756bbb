"""The magnet on the believed pose against the true bricks (`nbv.grasp`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbv.grasp import GraspSpec, grasp, top_face
from pose.rotation_averaging import quaternion_exp, quaternion_to_matrix

SPEC = GraspSpec()
BRICK = np.array([0.6, 0.2, 0.2])


def rot(v):
    return quaternion_to_matrix(quaternion_exp(jnp.asarray(v, float)))


def scene(*bricks):
    """`(centres, rotations, extents)` of bricks given as `(centre, rotation vector)`."""
    c = jnp.asarray([b[0] for b in bricks], float)
    r = jnp.stack([rot(b[1]) for b in bricks])
    e = jnp.asarray([BRICK] * len(bricks))
    return c, r, e


def attempt(aim_c, aim_r, world, reachable=None, present=None, spec=SPEC):
    c, r, e = world
    n = c.shape[0]
    present = jnp.ones(n, bool) if present is None else jnp.asarray(present)
    reachable = jnp.ones(n, bool) if reachable is None else jnp.asarray(reachable)
    return grasp(
        jnp.asarray(aim_c, float),
        aim_r,
        jnp.asarray(BRICK),
        c,
        r,
        e,
        present,
        reachable,
        jnp.bool_(True),
        spec,
    )


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_top_face_is_the_upward_face_whichever_axis_points_up(axis, sign):
    # a brick turned so that its `axis` points along sign * z
    turn = {0: [0.0, -sign * np.pi / 2, 0.0], 1: [sign * np.pi / 2, 0.0, 0.0]}.get(
        axis, [0.0, 0.0, 0.0] if sign > 0 else [np.pi, 0.0, 0.0]
    )
    R = rot(turn)
    assert np.isclose(float(R[2, axis]), sign, atol=1e-9)
    centre = jnp.asarray([1.0, 2.0, 0.5])
    top, normal, k = top_face(centre, R, jnp.asarray(BRICK))
    assert int(k) == axis
    np.testing.assert_allclose(np.asarray(normal), [0.0, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(top), [1.0, 2.0, 0.5 + BRICK[axis] / 2], atol=1e-9)


def test_an_aim_on_the_true_pose_lifts_that_brick():
    world = scene(([0.0, 0.0, 0.1], [0.0, 0.0, 0.3]), ([1.0, 0.0, 0.1], [0.0, 0.0, 0.0]))
    g = attempt(world[0][1], world[1][1], world)
    assert bool(g.success) and int(g.brick) == 1
    assert float(g.offset) < 1e-9 and float(g.tilt) < 1e-6


def test_an_aim_off_the_face_or_off_centre_fails_and_lifts_nothing():
    world = scene(([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]))
    R = world[1][0]
    # along the long axis, within the face but past the centre tolerance
    g = attempt([0.15, 0.0, 0.1], R, world)
    assert int(g.brick) == 0 and not bool(g.success)
    assert np.isclose(float(g.offset), 0.15)
    # across the short axis, off the face (the face is 0.2 m wide)
    g = attempt([0.0, 0.12, 0.1], R, world)
    assert int(g.brick) == -1 and not bool(g.success)
    # within the tolerance: lifted
    g = attempt([0.05, 0.02, 0.12], R, world)
    assert bool(g.success) and int(g.brick) == 0


def test_a_steep_top_face_an_unreachable_brick_or_a_wrong_height_fails():
    steep = scene(([0.0, 0.0, 0.3], [0.5, 0.0, 0.0]))  # tilted 0.5 rad about x
    g = attempt(steep[0][0], steep[1][0], steep)
    assert int(g.brick) == 0 and np.isclose(float(g.tilt), 0.5) and not bool(g.success)
    flat = scene(([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]))
    assert not bool(attempt(flat[0][0], flat[1][0], flat, reachable=[False]).success)
    # a belief 0.3 m too high: the guarded move meets the face far below where it expected
    assert not bool(attempt([0.0, 0.0, 0.4], flat[1][0], flat).success)
    assert bool(attempt([0.0, 0.0, 0.15], flat[1][0], flat).success)  # within 0.1 m


def test_the_magnet_meets_the_brick_lying_on_the_intended_one_first():
    # brick 0 on the ground, brick 1 across it on top (turned 90 degrees)
    world = scene(([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]), ([0.0, 0.0, 0.3], [0.0, 0.0, np.pi / 2]))
    g = attempt(world[0][0], world[1][0], world)  # aimed at the lower brick's pose
    assert int(g.brick) == 1  # but lands on the upper one, at its centre:
    assert bool(g.success) and bool(g.early)  # lifted, and the robot knows it met it early
    # the upper brick off to the side: met 0.25 m from its centre, it would swing and drop
    world = scene(([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]), ([0.0, 0.25, 0.3], [0.0, 0.0, np.pi / 2]))
    g = attempt(world[0][0], world[1][0], world)
    assert int(g.brick) == 1 and bool(g.early) and not bool(g.success)
    # without the upper brick the lower one is lifted, met where expected
    g = attempt(world[0][0], world[1][0], world, present=[True, False])
    assert bool(g.success) and int(g.brick) == 0 and not bool(g.early)


def test_a_surface_above_the_pre_grasp_pose_is_a_failed_pick():
    flat = scene(([0.0, 0.0, 0.5], [0.0, 0.0, 0.0]))  # top face at 0.6 m
    # the belief puts the face at 0.25 m: 0.35 m under the true one, past the 0.3 m approach
    assert not bool(attempt([0.0, 0.0, 0.15], flat[1][0], flat).success)
    # 0.25 m under it: met early on the approach, near its centre, lifted
    g = attempt([0.0, 0.0, 0.25], flat[1][0], flat)
    assert bool(g.success) and bool(g.early)
    spec = GraspSpec(approach_height=0.2)
    assert not bool(attempt([0.0, 0.0, 0.25], flat[1][0], flat, spec=spec).success)


def test_no_attempt_lifts_nothing_and_vmaps():
    world = scene(([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]), ([1.0, 0.0, 0.1], [0.0, 0.0, 0.0]))
    c, r, e = world
    aims = c + jnp.asarray([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])
    one = jax.jit(
        lambda a, ok: grasp(a, r[0], e[0], c, r, e, jnp.ones(2, bool), jnp.ones(2, bool), ok, SPEC)
    )
    batch = jax.vmap(one)(aims, jnp.asarray([True, False]))
    loop = [one(aims[i], jnp.asarray(i == 0)) for i in range(2)]
    for i in range(2):
        assert int(batch.brick[i]) == int(loop[i].brick)
        assert bool(batch.success[i]) == bool(loop[i].success)
    assert bool(batch.success[0]) and int(batch.brick[1]) == -1 and not bool(batch.success[1])


def test_the_failure_reason_names_the_first_rule_broken():
    from nbv.grasp import GRASP_REASONS

    world = scene(([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]))
    R = world[1][0]
    reason = lambda g: GRASP_REASONS[int(g.reason)]  # noqa: E731
    assert reason(attempt([0.0, 0.0, 0.1], R, world)) == "lifted"
    assert reason(attempt([0.0, 0.5, 0.1], R, world)) == "nothing met"
    assert reason(attempt([0.0, 0.0, 0.35], R, world)) == "met too low"
    assert reason(attempt([0.0, 0.0, -0.3], R, world)) == "met by the arm"
    assert reason(attempt([0.15, 0.0, 0.1], R, world)) == "off centre"
    assert reason(attempt([0.0, 0.0, 0.1], R, world, reachable=[False])) == "out of reach"
    tilted = scene(([0.0, 0.0, 0.1], [0.5, 0.0, 0.0]))
    assert reason(attempt([0.0, 0.0, 0.1], tilted[1][0], tilted)) == "tilted"
    none = grasp(jnp.zeros(3), R, jnp.asarray(BRICK), *world, jnp.ones(1, bool),
                 jnp.ones(1, bool), jnp.bool_(False), SPEC)
    assert reason(none) == "no attempt"
