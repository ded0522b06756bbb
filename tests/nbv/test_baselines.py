"""The OctoMap baseline against pyoctomap itself, its dynamic updates, and its NBV weights."""

from __future__ import annotations

import numpy as np
import pytest

from nbv.baselines import FRONTIER_ONLY, OctoMapMapper
from nbv.grid import GroundGrid
from nbv.mapview import grid_gradient_norm
from nbv.utility import FACTORS

GRID = GroundGrid.around([0.0, 0.0], 1.0, 0.1)
SENSOR = np.array([-1.5, 0.0, 0.8])


def scan(with_box: bool, seed=0, n=60000, x_max=0.5):
    """Points of the ground and (optionally) a box top, seen from SENSOR (x < x_max only)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1.0, 1.0, size=(n, 2))
    xy = xy[xy[:, 0] < x_max]
    on_box = (np.abs(xy[:, 0]) < 0.3) & (np.abs(xy[:, 1]) < 0.1)
    z = np.where(on_box & with_box, 0.2, 0.0)
    return np.c_[xy, z]


def test_view_heights_and_knowledge_match_the_octree():
    pytest.importorskip("pyoctomap")
    m = OctoMapMapper(0.03)
    m.insert(scan(True), SENSOR)
    view = m.view(GRID)
    height, variance = np.asarray(view.height), np.asarray(view.variance)
    centres = (
        np.asarray(GRID.origin) + (np.indices(GRID.shape)[::-1].transpose(1, 2, 0) + 0.5) * 0.1
    )
    x, y = centres[..., 0], centres[..., 1]
    box = (np.abs(x) < 0.25) & (np.abs(y) < 0.05)
    # The top of the highest occupied voxel: 0.2 m lies in the voxel [0.18, 0.21).
    np.testing.assert_allclose(height[box], 0.21, atol=1e-6)
    assert np.all(height[(np.abs(x) > 0.4) & (x < 0.45)] == 0)
    assert np.all(variance[x > 0.6] == 1.0)  # never seen
    assert np.all(variance[(x < 0.4) & (x > -0.9)] < 0.2)  # seen densely
    # The octree holds an occupied leaf at the top the view reads for the box's cells.
    for i, j in zip(*np.nonzero(box & (height > 0.1)), strict=True):
        node = m.tree.search(np.array([x[i, j], y[i, j], height[i, j] - 0.015]))
        assert node is not None and m.tree.isNodeOccupied(node)


def test_rays_clear_a_removed_box():
    pytest.importorskip("pyoctomap")
    m = OctoMapMapper(0.03)
    m.insert(scan(True), SENSOR)
    assert np.asarray(m.view(GRID).height).max() > 0.15
    for seed in range(1, 4):  # the box is gone: the same view now sees the ground there
        m.insert(scan(False, seed), np.array([0.0, 0.0, 1.5]))
    assert np.asarray(m.view(GRID).height).max() < 0.05


def test_frontier_baseline_weights_and_discrete_gradient():
    w = np.asarray(FRONTIER_ONLY.as_array())
    assert w[FACTORS.index("frontier")] == 1.0 and w.sum() == 1.0
    step = np.zeros((10, 10))
    step[:, 5:] = 1.0  # unknown on the right half
    g = np.asarray(grid_gradient_norm(step, 0.1))
    np.testing.assert_allclose(g[:, 4:6], 5.0)  # central difference of a unit step, per metre
    assert np.all(g[:, :4] == 0) and np.all(g[:, 6:] == 0)


def test_forget_box_deletes_the_voxels_the_gpis_rule_takes():
    pytest.importorskip("pyoctomap")
    from nbv.gpis_adapter import in_object_box

    m = OctoMapMapper(0.03)
    m.insert(scan(True), SENSOR)
    centres, _, occupied = m.voxels()
    centre, rotation, extents = np.array([0.0, 0.0, 0.1]), np.eye(3), np.array([0.6, 0.2, 0.2])
    rule = np.asarray(in_object_box(centres[occupied], centre, rotation, extents, 0.03))
    deleted = m.forget_box(centre, rotation, extents, margin=0.03)
    assert deleted == int(rule.sum()) > 0
    after, _, still = m.voxels()
    kept = {tuple(np.round(c, 4)) for c in after[still]}
    expected = {tuple(np.round(c, 4)) for c in centres[occupied][~rule]}
    assert kept == expected
    height = np.asarray(m.view(GRID).height)
    assert height.max() < 0.05  # the box top went; the ground beside it stays


def test_rays_without_a_return_clear_the_lifted_box():
    pytest.importorskip("pyoctomap")
    m = OctoMapMapper(0.03, max_range=3.5)
    m.insert(scan(True), SENSOR)
    assert np.asarray(m.view(GRID).height).max() > 0.15
    # Level rays, 0.2 m up (the box top's voxels span 0.18-0.21 m), from beside the box.
    origin = np.array([-1.5, 0.0, 0.195])
    y = np.linspace(-0.4, 0.4, 81)  # fanning out: they span |y| < 0.19 where the box begins
    targets = np.stack([np.full_like(y, 1.0), y, np.full_like(y, 0.195)], -1)
    for _ in range(3):  # a hit weighs about two misses in OctoMap's log-odds
        m.clear_rays(origin, targets - origin)
    centres, _, occupied = m.voxels()
    box_top = occupied & (centres[:, 2] > 0.15)
    assert not box_top.any()
    # Nothing was marked occupied where the rays were cut off (3.5 m out).
    assert not np.any(occupied & (np.linalg.norm(centres - origin, axis=1) > 3.0))
