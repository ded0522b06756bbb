"""A closer ring of candidates when no view of the regular ring has a known brick in reach."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from nbv import status
from nbv.episode import AgentState, EpisodeSpec, plan, thesis_loop
from nbv.grid import GroundGrid, cell_centres
from nbv.mapview import MapView
from nbv.robot import arm_base
from nbv.utility import BrickBelief, FailureMemory, UtilityWeights

GRID = GroundGrid.around([0.0, 0.0], 3.0, 0.1)
SPEC = thesis_loop(EpisodeSpec(grid=GRID, laser=None))  # the regular ring; each test adds its own


def wide_block(brick_xy) -> tuple[MapView, AgentState]:
    """A mapped 1 m square block at the origin, 0.4 m high, with one known brick on it."""
    xy = np.asarray(cell_centres(GRID))
    inside = (np.abs(xy[..., 0]) < 0.5) & (np.abs(xy[..., 1]) < 0.5)
    height = jnp.asarray(np.where(inside, 0.4, 0.0))
    view = MapView(GRID, height, jnp.full(GRID.shape, 0.05), jnp.zeros(GRID.shape))
    belief = BrickBelief(jnp.asarray([[*brick_xy, 0.3]]), jnp.ones(1, bool))
    state = AgentState(
        None,
        jnp.array([-2.5, 0.0, 0.0]),
        belief,
        FailureMemory.empty(SPEC.failure_capacity),
        None,
        None,
        jnp.zeros(GRID.shape, bool),
    )
    return view, state


def reach(pose, brick_xy) -> float:
    return float(np.hypot(*(np.asarray(arm_base(pose, SPEC.robot)) - np.asarray(brick_xy))))


@pytest.mark.parametrize("jit", [False, True])
def test_a_brick_deep_inside_gets_a_closer_view(jit):
    brick = (0.0, 0.0)  # 0.5 m inside every edge: beyond the arm from the 0.85 m ring
    view, state = wide_block(brick)
    go = eqx.filter_jit(plan) if jit else plan
    far, far_cands, _ = go(view, state, UtilityWeights(), SPEC)
    assert bool(jnp.any(far_cands.valid))
    assert min(reach(p, brick) for p in np.asarray(far_cands.pose)[far_cands.valid]) > 0.85
    close_spec = dataclasses.replace(SPEC, close_in=(0.7, 0.5))
    near, near_cands, _ = go(view, state, UtilityWeights(), close_spec)
    assert bool(near.valid) and int(near.status) == status.OK
    # 0.7 m is not close enough either; at 0.5 m the chosen view has the brick in reach.
    assert reach(near.pose, brick) <= SPEC.robot.reach_max
    rel = np.asarray(near_cands.pose)[:, :2] - np.asarray(near_cands.midpoint)
    np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), 0.5, atol=1e-5)


def test_the_regular_ring_stays_while_it_offers_a_brick():
    brick = (0.35, 0.0)  # near the east edge: the 0.85 m ring reaches it
    view, state = wide_block(brick)
    _, cands, _ = plan(view, state, UtilityWeights(), SPEC)
    _, same, _ = plan(view, state, UtilityWeights(), dataclasses.replace(SPEC, close_in=(0.5,)))
    np.testing.assert_array_equal(np.asarray(cands.pose), np.asarray(same.pose))
    np.testing.assert_array_equal(np.asarray(cands.valid), np.asarray(same.valid))


def test_no_known_brick_keeps_the_regular_ring():
    view, state = wide_block((0.0, 0.0))
    state = eqx.tree_at(lambda s: s.belief.valid, state, jnp.zeros(1, bool))
    _, cands, _ = plan(view, state, UtilityWeights(), SPEC)
    _, same, _ = plan(view, state, UtilityWeights(), dataclasses.replace(SPEC, close_in=(0.5,)))
    np.testing.assert_array_equal(np.asarray(cands.pose), np.asarray(same.pose))


def test_a_ring_that_reaches_only_covered_bricks_gives_way_to_one_that_reaches_the_top():
    # Brick A near the east edge (the regular ring reaches it) holds up brick B, which lies
    # 0.5 m inside: with footprints (`pick_uncovered`) A counts as covered, and the 0.5 m ring,
    # whose views reach B, replaces the regular one; without them the regular ring stays.
    view, state = wide_block((0.35, 0.0))
    position = jnp.asarray([[0.35, 0.0, 0.3], [0.0, 0.0, 0.5]])
    half_axis = jnp.asarray([[0.0, 0.2], [0.3, 0.0]])
    with_feet = BrickBelief(position, jnp.ones(2, bool), half_axis, jnp.full(2, 0.1))
    spec = dataclasses.replace(SPEC, close_in=(0.5,))
    bare = eqx.tree_at(lambda s: s.belief, state, BrickBelief(position, jnp.ones(2, bool)))
    _, regular, _ = plan(view, bare, UtilityWeights(), SPEC)
    _, same, _ = plan(view, bare, UtilityWeights(), spec)
    np.testing.assert_array_equal(np.asarray(regular.pose), np.asarray(same.pose))
    covered = eqx.tree_at(lambda s: s.belief, state, with_feet)
    for go in (plan, eqx.filter_jit(plan)):
        near, near_cands, _ = go(view, covered, UtilityWeights(), spec)
        rel = np.asarray(near_cands.pose)[:, :2] - np.asarray(near_cands.midpoint)
        np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), 0.5, atol=1e-5)
        assert bool(near.valid)
        assert reach(near.pose, (0.0, 0.0)) <= SPEC.robot.reach_max
