"""Driving round a pile: the base's laser stops it short of an obstacle the map has not seen."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from nbv import status
from nbv.candidates import Candidates
from nbv.episode import AgentState, EpisodeSpec, drive, thesis_loop
from nbv.grid import GroundGrid, cell_centres
from nbv.metrics import base_collides, base_overlap
from nbv.select import Selection
from nbv.utility import FailureMemory

GRID = GroundGrid.around([0.0, 0.0], 3.0, 0.1)
SPEC = thesis_loop(EpisodeSpec(grid=GRID))  # the direct path only; detours by default


def hidden_block() -> np.ndarray:
    """The true heights: a small mapped pile at the origin and a block north-east of it that
    the map has not seen, on the way round from west to east."""
    xy = np.asarray(cell_centres(GRID))
    h = np.where(np.hypot(xy[..., 0], xy[..., 1]) < 0.4, 0.3, 0.0)
    block = (np.abs(xy[..., 0] - 0.9) < 0.3) & (np.abs(xy[..., 1] - 0.9) < 0.3)
    return np.where(block, 0.2, h)


def round_trip():
    k = 8
    angles = np.arange(k) * 2 * np.pi / k
    contour = 0.5 * np.stack([np.cos(angles), np.sin(angles)], -1)
    target = jnp.array([1.5, 0.0, np.pi])
    cands = Candidates(
        pose=jnp.tile(target, (k, 1)),
        contour=jnp.asarray(contour),
        midpoint=jnp.asarray(contour),
        normal=jnp.asarray(contour / 0.5),
        imaginary=jnp.zeros(k, bool),
        exists=jnp.ones(k, bool),
        valid=jnp.ones(k, bool),
        centre=jnp.zeros((k, 2)),
        pile=jnp.zeros(k, jnp.int32),
        status=jnp.int32(status.OK),
    )
    # From the west, the shortest way round to the east candidate passes north (+0.1 rad).
    start = jnp.array([-1.5, 0.01, 0.0])
    sel = Selection(jnp.int32(0), target, jnp.float32(1.0), jnp.bool_(True), jnp.int32(status.OK))
    failures = FailureMemory.empty(SPEC.failure_capacity)
    visited = FailureMemory.empty(3).add(start[:2], jnp.bool_(True))
    state = AgentState(
        None, start, None, failures, None, None, jnp.zeros(GRID.shape, bool), visited
    )
    return state, sel, cands


@pytest.mark.parametrize("jit", [False, True])
def test_laser_stops_the_base_short_of_an_unseen_block(jit):
    state, sel, cands = round_trip()
    truth = jnp.asarray(hidden_block())
    go = eqx.filter_jit(drive) if jit else drive
    blind, blind_hit = go(state, sel, cands, truth, dataclasses.replace(SPEC, laser=None))
    assert bool(blind_hit)  # without a laser it drives through the block to the target
    np.testing.assert_allclose(np.asarray(blind.pose), np.asarray(sel.pose), atol=1e-6)
    moved, hit = go(state, sel, cands, truth, SPEC)
    assert not bool(hit)
    pose = np.asarray(moved.pose)
    assert np.hypot(*(pose[:2] - np.asarray(sel.pose[:2]))) > 0.5  # stopped short
    assert not bool(base_collides(GRID, truth, jnp.asarray(pose[:2]), SPEC.robot.base_radius))
    # It faces the pile centre, and its laser has seen the block.
    np.testing.assert_allclose(pose[2], np.arctan2(-pose[1], -pose[0]), atol=1e-5)
    xy = np.asarray(cell_centres(GRID))
    block = (np.abs(xy[..., 0] - 0.9) < 0.3) & (np.abs(xy[..., 1] - 0.9) < 0.3)
    assert np.asarray(moved.obstacles)[block].any()
    # The view it could not reach is remembered as failed (and only with the laser's stop).
    assert int(moved.failures.count) == 1 and int(blind.failures.count) == 0
    np.testing.assert_allclose(np.asarray(moved.failures.position[0]), np.asarray(sel.pose[:2]))
    # Where it stopped and the view it could not reach count as visited (the frontier
    # baseline goes on from both); the blind base reached its view.
    assert int(moved.visited.count) == 3 and int(blind.visited.count) == 2
    np.testing.assert_allclose(np.asarray(moved.visited.position[1]), pose[:2], atol=1e-6)
    np.testing.assert_allclose(np.asarray(moved.visited.position[2]), np.asarray(sel.pose[:2]))
    np.testing.assert_allclose(
        np.asarray(blind.visited.position[1]), np.asarray(sel.pose[:2]), atol=1e-6
    )


@pytest.mark.parametrize("jit", [False, True])
def test_a_base_on_a_seen_obstacle_can_step_off_it(jit):
    """A brick that rolled against the base (the laser sees it under the disc) must not pin
    the base: it moves on along its path and ends clear of the true pile. (That a clear base
    still stops at a block is `test_laser_stops_the_base_short_of_an_unseen_block`.)"""
    state, sel, cands = round_trip()
    xy = np.asarray(cell_centres(GRID))
    rolled = np.hypot(xy[..., 0] + 1.5, xy[..., 1] - 0.2) < 0.15  # under the start disc
    assert bool(base_collides(GRID, jnp.asarray(rolled, float), state.pose[:2], 0.3, level=0.5))
    pinned = eqx.tree_at(lambda s: s.obstacles, state, jnp.asarray(rolled))
    truth = jnp.asarray(np.where(rolled, 0.2, np.asarray(hidden_block())))
    go = eqx.filter_jit(drive) if jit else drive
    moved, _ = go(pinned, sel, cands, truth, SPEC)
    pose = np.asarray(moved.pose)
    assert np.hypot(*(pose[:2] - np.asarray(state.pose[:2]))) > 0.5  # it got away
    assert not bool(base_collides(GRID, truth, jnp.asarray(pose[:2]), SPEC.robot.base_radius))


def test_base_overlap_counts_disc_samples():
    flat = jnp.zeros(GRID.shape)
    assert int(base_overlap(GRID, flat, jnp.zeros(2), 0.3)) == 0
    full = jnp.ones(GRID.shape)
    assert int(base_overlap(GRID, full, jnp.zeros(2), 0.3)) == 33
    half = jnp.asarray(np.where(np.asarray(cell_centres(GRID))[..., 0] > 0.05, 1.0, 0.0))
    n = int(base_overlap(GRID, half, jnp.zeros(2), 0.3))
    assert 0 < n < 33
    assert bool(base_collides(GRID, half, jnp.zeros(2), 0.3)) == (n > 0)


def test_no_selection_does_not_move():
    state, sel, cands = round_trip()
    none = dataclasses.replace(sel, valid=jnp.bool_(False), index=jnp.int32(-1))
    moved, hit = drive(state, none, cands, jnp.asarray(hidden_block()), SPEC)
    assert not bool(hit)
    np.testing.assert_array_equal(np.asarray(moved.pose), np.asarray(state.pose))


def north_wall() -> np.ndarray:
    """The mapped pile at the origin and a wall north of it out to the grid's edge: the
    shortest way round from west to east, and any bulge of it, runs into the wall."""
    xy = np.asarray(cell_centres(GRID))
    h = np.where(np.hypot(xy[..., 0], xy[..., 1]) < 0.4, 0.3, 0.0)
    wall = (np.abs(xy[..., 0]) < 0.3) & (xy[..., 1] > 0.5)
    return np.where(wall, 0.2, h)


@pytest.mark.parametrize("jit", [False, True])
def test_detours_take_the_open_way_round_a_seen_wall(jit):
    state, sel, cands = round_trip()
    truth = jnp.asarray(north_wall())
    seen = eqx.tree_at(lambda s: s.obstacles, state, truth > 0.1)  # the laser has seen it
    go = eqx.filter_jit(drive) if jit else drive
    direct, _ = go(seen, sel, cands, truth, SPEC)
    assert np.hypot(*(np.asarray(direct.pose[:2]) - np.asarray(sel.pose[:2]))) > 0.5
    assert int(direct.failures.count) == 1  # stopped at the wall: the view failed
    spec = EpisodeSpec(grid=GRID)  # the default: detours of 0.5 and 1.0 m
    assert spec.detours == (0.5, 1.0)
    moved, hit = go(seen, sel, cands, truth, spec)
    assert not bool(hit) and int(moved.failures.count) == 0
    np.testing.assert_allclose(np.asarray(moved.pose), np.asarray(sel.pose), atol=1e-5)


def test_detours_keep_the_direct_path_when_it_is_open():
    state, sel, cands = round_trip()
    truth = jnp.asarray(np.where(np.asarray(hidden_block()) == 0.3, 0.3, 0.0))  # no block
    direct, _ = drive(state, sel, cands, truth, SPEC)
    spec = dataclasses.replace(SPEC, detours=(0.5, 1.0))
    moved, _ = drive(state, sel, cands, truth, spec)
    np.testing.assert_allclose(np.asarray(moved.pose), np.asarray(direct.pose), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(moved.obstacles), np.asarray(direct.obstacles))
