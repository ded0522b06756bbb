"""The loop's knowledge of bricks comes through its perceiver's frames only.

Two green bricks 3 m apart on the ground; the robot stands between them. Looking at one, only
that one may enter the belief; turning round shows the other. A pick aims at the believed pose
and lifts a brick only where that lands on its true top face.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbv.episode import EpisodeSpec, init_agent, perceive_bricks, pick_brick, see
from nbv.grid import GroundGrid
from nbv.perceivers import System1Perceiver, TagPerceiver
from nbv.tracks import tracks_belief
from scenes.bricks import GREEN
from scenes.physics import init_state, object_positions
from scenes.piles import build_piles

BRICKS = np.array([[0.0, 0.0, 0.1], [0.0, -3.0, 0.1]])
FACING_0 = jnp.asarray([0.0, -1.5, np.pi / 2])  # brick 0 ahead, brick 1 behind
FACING_1 = jnp.asarray([0.0, -1.5, -np.pi / 2])


@pytest.fixture(scope="module")
def model_and_sim():
    model, _ = build_piles([([GREEN], (0.0, 0.0)), ([GREEN], (0.0, -3.0))])
    q = np.asarray(model.qpos0(), float).copy()
    for adr, xyz in zip(model.qpos_adr, BRICKS, strict=True):
        q[adr : adr + 7] = [*xyz, 1.0, 0.0, 0.0, 0.0]
    return model, init_state(model, jnp.asarray(q))


def spec_for(perceiver):
    return EpisodeSpec(grid=GroundGrid.around([0.0, -1.5], 2.5, 0.1), perceiver=perceiver)


def with_tracks(state, tracks, spec):
    """`state` believing `tracks` (its belief their confirmed part)."""
    belief = tracks_belief(tracks, spec.tracking, spec.pick_uncovered)
    return eqx.tree_at(lambda s: (s.tracks, s.belief), state, (tracks, belief))


def near(belief, xyz, radius=0.1):
    d = np.linalg.norm(np.asarray(belief.position) - np.asarray(xyz)[None], axis=-1)
    return np.asarray(belief.valid) & (d <= radius)


@pytest.mark.parametrize("perceiver", [TagPerceiver(), System1Perceiver()], ids=["tag", "system1"])
def test_a_brick_no_frame_showed_never_enters_the_belief(model_and_sim, perceiver):
    model, sim = model_and_sim
    spec = spec_for(perceiver)
    look = jax.jit(lambda st, k: perceive_bricks(model, st, k, spec))
    state = init_agent(model, sim, FACING_0, spec)
    assert not np.asarray(state.belief.valid).any()
    state = look(state, jax.random.PRNGKey(0))
    belief = state.belief
    assert near(belief, BRICKS[0]).any()  # the brick ahead is seen
    assert not near(belief, BRICKS[1], radius=1.0).any()  # the one behind is not
    # every believed brick is the one the frame showed
    assert near(belief, BRICKS[0]).sum() == np.asarray(belief.valid).sum()
    # turning round shows the other; the first stays believed (not in view: no miss)
    state = eqx.tree_at(lambda s: s.pose, state, FACING_1)
    state = look(state, jax.random.PRNGKey(1))
    assert near(state.belief, BRICKS[1]).any() and near(state.belief, BRICKS[0]).any()


def test_the_oracle_is_the_object_id_image_and_a_labelled_option(model_and_sim):
    model, sim = model_and_sim
    spec = spec_for(None)
    from nbv.episode import observe

    state = init_agent(model, sim, FACING_0, spec)
    assert state.tracks is None
    frame = observe(model, sim, FACING_0, jax.random.PRNGKey(0), spec)
    state = see(model, state, frame, jax.random.PRNGKey(0), spec)
    # the oracle's slots are the bricks, at their exact poses
    np.testing.assert_array_equal(np.asarray(state.belief.valid), [True, False])
    np.testing.assert_allclose(np.asarray(state.belief.position[0]), BRICKS[0], atol=1e-6)


def test_a_pick_lands_where_the_belief_says(model_and_sim):
    model, sim = model_and_sim
    spec = spec_for(TagPerceiver())
    # stand within reach of brick 0: the arm base 0.3 m ahead, reach 0.25-0.85 m
    pose = jnp.asarray([0.0, -0.9, np.pi / 2])
    state = init_agent(model, sim, pose, spec)
    state = perceive_bricks(model, state, jax.random.PRNGKey(0), spec)
    slot = int(np.flatnonzero(near(state.belief, BRICKS[0]))[0])
    picker = jax.jit(lambda st: pick_brick(model, st, spec))
    good = picker(state)
    assert bool(good.success) and int(good.brick) == 0 and bool(good.attempted)
    assert bool(good.state.sim.removed[0])
    assert not bool(good.state.tracks.alive[slot]) and bool(good.state.picked[0])
    assert bool(good.forget) and not bool(good.grasp.early)  # its box leaves the map
    # the same belief 0.2 m off along the brick: the magnet lands off centre and lifts nothing
    moved = state.tracks.position.at[slot].add(jnp.asarray([0.2, 0.0, 0.0]))
    wrong = with_tracks(state, eqx.tree_at(lambda t: t.position, state.tracks, moved), spec)
    bad = picker(wrong)
    assert bool(bad.attempted) and not bool(bad.success) and int(bad.brick) == -1
    assert float(bad.grasp.offset) > 0.15
    assert not bool(bad.state.sim.removed[0]) and not bool(bad.state.picked.any())
    np.testing.assert_allclose(
        np.asarray(object_positions(model, bad.state.sim.qpos)),
        np.asarray(object_positions(model, sim.qpos)),
        atol=1e-3,
    )
    assert not bool(bad.state.tracks.alive[slot])  # a failed pick forgets the brick


def test_a_brick_met_early_is_lifted_and_the_believed_one_kept(model_and_sim):
    # the belief puts brick 0's top face 0.25 m under the true one (as under a brick lying on
    # it): the guarded move meets the true face early, near its centre, and lifts it; the
    # robot knows it holds another brick than it aimed at, so it keeps the believed one and
    # leaves its map alone
    model, sim = model_and_sim
    spec = spec_for(TagPerceiver())
    pose = jnp.asarray([0.0, -0.9, np.pi / 2])
    state = init_agent(model, sim, pose, spec)
    state = perceive_bricks(model, state, jax.random.PRNGKey(0), spec)
    slot = int(np.flatnonzero(near(state.belief, BRICKS[0]))[0])
    low = state.tracks.position.at[slot].add(jnp.asarray([0.0, 0.0, -0.25]))
    state = with_tracks(state, eqx.tree_at(lambda t: t.position, state.tracks, low), spec)
    out = jax.jit(lambda st: pick_brick(model, st, spec))(state)
    assert bool(out.success) and int(out.brick) == 0 and bool(out.grasp.early)
    assert bool(out.state.tracks.alive[slot]) and not bool(out.forget)
