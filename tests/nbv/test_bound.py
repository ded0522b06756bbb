"""The perfect-knowledge pick bound (`nbv.bound`): what the magnet and the arm allow."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from nbv.bound import pick_bound, pickable_now
from nbv.candidates import CandidateSpec
from nbv.episode import EpisodeSpec
from nbv.grid import GroundGrid
from nbv.robot import RobotSpec
from scenes.bricks import GREEN, ORANGE
from scenes.physics import init_state
from scenes.piles import build_piles

SPEC = EpisodeSpec(
    grid=GroundGrid.around([0.0, 0.5], 2.5, 0.1),
    candidates=CandidateSpec(num_segments=16, ray_samples=32, max_radius=2.0),
    max_piles=2,
    cycles=4,
    pick_steps=40,
    perceiver=None,
)


def scene(poses):
    """Two green bricks and an orange one (sorted by class: green, green, orange) at
    `poses` ``[(x, y, z, yaw)]``, at rest."""
    model, _ = build_piles([([GREEN, GREEN, ORANGE], (0.0, 0.0))])
    q = np.asarray(model.qpos0(), float).copy()
    for adr, (x, y, z, yaw) in zip(model.qpos_adr, poses, strict=True):
        q[adr : adr + 7] = [x, y, z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    return model, init_state(model, jnp.asarray(q))


# the orange brick (1.8 m, along y) across both greens (along x), far from its centre over
# the first one: the magnet aimed at that green meets the orange 0.6 m off its centre
ACROSS = [(0.0, 0.0, 0.1, 0.0), (0.0, 1.2, 0.1, 0.0), (0.0, 0.6, 0.3, np.pi / 2)]
APART = [(-0.35, 0.0, 0.1, 0.0), (0.35, 0.0, 0.1, 0.0), (0.0, 1.5, 0.1, 0.0)]


def test_a_brick_under_another_is_not_pickable_until_that_one_is_gone():
    model, sim = scene(ACROSS)
    ok = np.asarray(pickable_now(model, sim, SPEC))
    assert ok.tolist() == [False, False, True]
    bound = pick_bound(model, sim, SPEC)
    brick = np.asarray(bound.brick)
    assert brick[0] == 2  # the orange first, then both greens
    assert sorted(brick[1:3].tolist()) == [0, 1] and brick[3] == -1
    assert np.asarray(bound.pickable).tolist()[:2] == [1, 2]
    assert float(bound.bricks_percent) == 100.0
    assert bool(np.all(bound.healthy))


def test_a_brick_out_of_every_ring_s_reach_stays():
    model, sim = scene(APART)
    # an arm of 0.3 m reaches no brick's centre from a ring 0.7 m out
    short = dataclasses.replace(
        SPEC, cycles=2, robot=RobotSpec(reach_min=0.05, reach_max=0.3), close_in=()
    )
    assert not np.any(np.asarray(pickable_now(model, sim, short)))
    assert float(pick_bound(model, sim, short).bricks_percent) == 0.0
    assert np.all(np.asarray(pickable_now(model, sim, SPEC)))


def test_vmap_matches_a_loop():
    scenes = [scene(ACROSS), scene(APART)]
    model = scenes[0][0]
    sims = jax.tree.map(lambda *a: jnp.stack(a), *[s for _, s in scenes])
    batched = jax.vmap(lambda s: pickable_now(model, s, SPEC))(sims)
    for i, (_, s) in enumerate(scenes):
        np.testing.assert_array_equal(np.asarray(batched[i]),
                                      np.asarray(pickable_now(model, s, SPEC)))
