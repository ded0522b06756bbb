"""Selection and bad input: the maximum over valid candidates, and defined results with reasons."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from nbv import status
from nbv.candidates import CandidateSpec, pile_candidates
from nbv.grid import GroundGrid, cell_centres
from nbv.mapview import MapView
from nbv.robot import RobotSpec, arm_base
from nbv.select import choose_brick, liftable, select_nbv, select_random
from nbv.utility import BrickBelief, FailureMemory, Utility, UtilitySpec, utility

GRID = GroundGrid.around([0.0, 0.0], 1.5, 0.1)
XY = np.asarray(cell_centres(GRID))
ROBOT = RobotSpec()
CSPEC = CandidateSpec(num_segments=10, ray_samples=32, max_radius=1.4, standoff=0.7)
USPEC = UtilitySpec(occlusion_steps=2, annulus_samples=16)


@jax.jit
def pipeline(height, variance, blocked, bricks, failures, current):
    view = MapView.from_arrays(GRID, height, variance)
    cands = pile_candidates(GRID, view.height, view.known, blocked=blocked, spec=CSPEC)
    util = utility(view, cands, current, bricks, failures, robot=ROBOT, spec=USPEC)
    return cands, util, select_nbv(util, cands, current)


def pile(height=0.3):
    d = (XY[..., 0] / 0.6) ** 2 + (XY[..., 1] / 0.5) ** 2
    return np.clip(height * (1 - d), 0, None)


def no_bricks(n=3):
    return BrickBelief(jnp.zeros((n, 3)), jnp.zeros(n, bool))


CURRENT = jnp.asarray([-1.4, 0.0, 0.0])


def _fake_utility(total, valid, failure=None):
    raw = jnp.ones((len(total), 6))
    if failure is not None:
        raw = raw.at[:, 5].set(failure)
    return Utility(jnp.asarray(total), raw, raw, jnp.asarray(valid))


def test_select_takes_the_best_valid_candidate():
    _, util, _ = pipeline(
        pile(),
        np.zeros(GRID.shape),
        np.zeros(GRID.shape, bool),
        no_bricks(),
        FailureMemory.empty(),
        CURRENT,
    )
    cands, _, _ = pipeline(
        pile(),
        np.zeros(GRID.shape),
        np.zeros(GRID.shape, bool),
        no_bricks(),
        FailureMemory.empty(),
        CURRENT,
    )
    total = np.linspace(0.1, 1.0, 10)
    valid = np.ones(10, bool)
    valid[-1] = False  # the largest utility is invalid
    sel = select_nbv(_fake_utility(total, valid), cands, CURRENT)
    assert int(sel.index) == 8 and bool(sel.valid) and int(sel.status) == status.OK
    np.testing.assert_allclose(np.asarray(sel.pose), np.asarray(cands.pose[8]))
    assert float(sel.utility) == total[8]
    failed = select_nbv(_fake_utility(total, valid, failure=0.0), cands, CURRENT)
    assert int(failed.status) == status.ALL_FAILED and int(failed.index) == 8


def test_empty_map_gives_no_nbv_with_a_reason():
    cands, util, sel = pipeline(
        np.zeros(GRID.shape),
        np.ones(GRID.shape),
        np.zeros(GRID.shape, bool),
        no_bricks(),
        FailureMemory.empty(),
        CURRENT,
    )
    assert not bool(sel.valid) and int(sel.index) == -1
    assert int(sel.status) == status.EMPTY_MAP and status.reason(sel.status) == "empty map"
    np.testing.assert_array_equal(np.asarray(sel.pose), np.asarray(CURRENT))
    for leaf in jax.tree.leaves((util, sel)):
        assert np.all(np.isfinite(np.asarray(leaf, float)))


def test_no_candidate_outside_obstacles_gives_no_nbv():
    blocked = np.abs(XY[..., 0]) > -1.0  # everything is an obstacle
    cands, util, sel = pipeline(
        pile(), np.zeros(GRID.shape), blocked, no_bricks(), FailureMemory.empty(), CURRENT
    )
    assert int(sel.status) == status.NO_CANDIDATE and not bool(sel.valid)
    assert status.reason(sel.status) == "no candidate outside obstacles"
    assert np.all(np.isfinite(np.asarray(util.total)))


def test_no_reachable_brick_keeps_a_view_and_names_the_reason():
    far = BrickBelief(jnp.asarray([[5.0, 5.0, 0.2]] * 3), jnp.ones(3, bool))  # beyond any reach
    cands, util, sel = pipeline(
        pile(),
        np.zeros(GRID.shape),
        np.zeros(GRID.shape, bool),
        far,
        FailureMemory.empty(),
        CURRENT,
    )
    assert bool(sel.valid) and int(sel.status) == status.OK  # still a view to explore
    np.testing.assert_allclose(np.asarray(util.normalised[:, 3]), 1.0)  # neutral pick order
    choice = choose_brick(sel.pose, far, ROBOT)
    assert not bool(choice.valid) and int(choice.index) == -1
    assert status.reason(choice.status) == "no reachable brick"


def test_choose_brick_takes_the_highest_reachable():
    pose = jnp.asarray([0.0, 0.0, 0.0])
    arm = np.asarray(arm_base(pose, ROBOT))
    bricks = BrickBelief(
        jnp.asarray(
            [
                [arm[0] + 0.5, 0.0, 0.1],
                [arm[0] + 0.6, 0.2, 0.3],
                [arm[0] + 2.0, 0.0, 0.9],
                [arm[0] + 0.4, -0.2, 0.5],
            ]
        ),
        jnp.asarray([True, True, True, False]),
    )
    choice = choose_brick(pose, bricks, ROBOT)
    assert int(choice.index) == 1 and int(choice.status) == status.OK


def test_random_selection_draws_only_valid_candidates():
    cands, _, _ = pipeline(
        pile(),
        np.zeros(GRID.shape),
        np.zeros(GRID.shape, bool),
        no_bricks(),
        FailureMemory.empty(),
        CURRENT,
    )
    valid = np.zeros(10, bool)
    valid[[2, 5, 7]] = True
    cands = eqx_set_valid(cands, valid)
    keys = jax.random.split(jax.random.PRNGKey(0), 300)
    draw = jax.jit(jax.vmap(lambda k, c: select_random(k, c, CURRENT).index, in_axes=(0, None)))
    picks = np.asarray(draw(keys, cands))
    assert set(picks.tolist()) == {2, 5, 7}
    assert min(np.bincount(picks)[[2, 5, 7]]) > 60  # about uniform (100 each)
    none = select_random(keys[0], eqx_set_valid(cands, np.zeros(10, bool)), CURRENT)
    assert int(none.index) == -1 and not bool(none.valid)


def eqx_set_valid(cands, valid):
    import equinox as eqx

    return eqx.tree_at(lambda c: c.valid, cands, jnp.asarray(valid))


def test_liftable_leaves_out_a_brick_under_one_the_magnet_meets_off_centre():
    # a green brick in reach with a 1.8 m brick across its top face whose centre lies beyond
    # the arm's reach: the magnet aimed at the green one meets the long one 0.8 m from its
    # centre (a failed pick, cycle after cycle) and the fallback to covered bricks aims at it
    from nbv.grasp import GraspSpec
    from pose.rotation_averaging import quaternion_exp, quaternion_to_matrix

    pose = jnp.asarray([0.0, 0.0, 0.0])
    x = float(np.asarray(arm_base(pose, ROBOT))[0])
    along_y = quaternion_to_matrix(quaternion_exp(jnp.asarray([0.0, 0.0, np.pi / 2])))
    bricks = BrickBelief.from_poses(
        jnp.asarray([[x + 0.5, 0.0, 0.1], [x + 1.3, 0.0, 0.3]]),
        jnp.stack([along_y, jnp.eye(3)]),
        jnp.asarray([[0.6, 0.2, 0.2], [1.8, 0.2, 0.2]]),
        jnp.ones(2, bool),
    )
    fallback = choose_brick(pose, bricks, ROBOT)
    assert bool(fallback.valid) and int(fallback.index) == 0
    # without the fallback the covered green one is not picked either: the cycle only looks
    strict = jax.jit(lambda b: choose_brick(pose, b, ROBOT, fallback=False))(bricks)
    assert not bool(strict.valid) and int(strict.index) == -1
    assert int(strict.status) == status.ALL_COVERED
    # an uncovered brick in reach is picked all the same
    alone = eqx.tree_at(lambda b: b.valid, bricks, jnp.asarray([True, False]))
    strict = choose_brick(pose, alone, ROBOT, fallback=False)
    assert int(strict.index) == 0 and int(strict.status) == status.OK
    kept = jax.jit(lambda b: liftable(b, GraspSpec()))(bricks)
    np.testing.assert_array_equal(np.asarray(kept.valid), [False, True])  # the long one stays
    predicted = choose_brick(pose, kept, ROBOT)
    assert not bool(predicted.valid) and int(predicted.index) == -1
    # the long brick gone: the green one is predicted to lift again
    np.testing.assert_array_equal(np.asarray(liftable(alone, GraspSpec()).valid), [True, False])
    assert liftable(bricks, None) is bricks
