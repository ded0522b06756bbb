"""The frontier baseline's views avoid where the base has looked from (`plan(unvisited=True)`)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from nbv import status
from nbv.baselines import FRONTIER_ONLY
from nbv.episode import AgentState, EpisodeSpec, plan
from nbv.grid import GroundGrid, cell_centres
from nbv.mapview import MapView
from nbv.utility import BrickBelief, FailureMemory

GRID = GroundGrid.around([0.0, 0.0], 3.0, 0.1)
SPEC = EpisodeSpec(grid=GRID, laser=None)


def half_known_block() -> MapView:
    """A mapped 1 m block whose west half is well observed and east half barely: a frontier
    runs across it."""
    xy = np.asarray(cell_centres(GRID))
    inside = (np.abs(xy[..., 0]) < 0.5) & (np.abs(xy[..., 1]) < 0.5)
    height = jnp.asarray(np.where(inside, 0.4, 0.0))
    variance = jnp.asarray(np.where(xy[..., 0] < 0.0, 0.05, 0.9))
    return MapView.from_arrays(GRID, height, variance)  # the frontier: the variance's gradient


def state_with(visited: np.ndarray) -> AgentState:
    memory = FailureMemory.empty(max(len(visited), 1))
    for xy in visited:
        memory = memory.add(jnp.asarray(xy, memory.position.dtype), jnp.bool_(True))
    return AgentState(
        None,
        jnp.array([-2.5, 0.0, 0.0]),
        BrickBelief(jnp.zeros((1, 3)), jnp.zeros(1, bool)),
        FailureMemory.empty(SPEC.failure_capacity),
        None,
        None,
        jnp.zeros(GRID.shape, bool),
        memory,
    )


def distance_to(xy, points) -> np.ndarray:
    """The distance of each of `xy` ``(N, 2)`` (or one ``(2,)``) to the nearest of `points`."""
    gaps = np.asarray(points)[:, None, :2] - np.asarray(xy).reshape(-1, 2)[None]
    return np.min(np.linalg.norm(gaps, axis=-1), 0)


@pytest.mark.parametrize("jit", [False, True])
def test_the_frontier_baseline_goes_on_to_a_view_it_has_not_looked_from(jit):
    view = half_known_block()
    go = eqx.filter_jit(plan) if jit else plan
    first, cands, _ = go(view, state_with(np.zeros((0, 2))), FRONTIER_ONLY, SPEC, move_on=True)
    assert bool(first.valid) and float(first.utility) > 0.0  # chosen for its frontier
    been = np.asarray(first.pose[:2])[None]
    # Without the rule it would choose the same view again.
    again, _, _ = go(view, state_with(been), FRONTIER_ONLY, SPEC, move_on=True)
    assert int(again.index) == int(first.index)
    on, on_cands, _ = go(view, state_with(been), FRONTIER_ONLY, SPEC, move_on=True, unvisited=True)
    assert bool(on.valid) and int(on.status) == status.OK
    assert float(distance_to(on.pose[:2], been)[0]) > float(SPEC.min_move)
    # Only the candidates near the visited view were left out.
    near = distance_to(np.asarray(cands.pose)[:, :2], been) <= float(SPEC.min_move)
    np.testing.assert_array_equal(np.asarray(on_cands.valid), np.asarray(cands.valid) & ~near)


def test_with_every_view_visited_it_chooses_as_without_the_rule():
    view = half_known_block()
    _, cands, _ = plan(view, state_with(np.zeros((0, 2))), FRONTIER_ONLY, SPEC, move_on=True)
    everywhere = np.asarray(cands.pose)[:, :2]
    plain, _, _ = plan(view, state_with(everywhere), FRONTIER_ONLY, SPEC, move_on=True)
    fallback, fb_cands, _ = plan(
        view, state_with(everywhere), FRONTIER_ONLY, SPEC, move_on=True, unvisited=True
    )
    assert bool(fallback.valid)
    assert int(fallback.index) == int(plain.index)
    np.testing.assert_array_equal(np.asarray(fb_cands.valid), np.asarray(cands.valid))
