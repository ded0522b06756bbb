"""One map-% definition for both maps: the same frames give the GPIS map and the OctoMap the
same coverage, where each map's own notion of known (variance, hit voxel columns) did not."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbv.episode import EpisodeSpec, observe, true_height
from nbv.gpis_adapter import GPISMapSpec
from nbv.grid import GroundGrid
from nbv.mappers import GPISMapper, OctoMapHostMapper
from nbv.metrics import observed_cells, surface_covered
from scenes.bricks import GREEN
from scenes.noise import D435
from scenes.physics import init_state
from scenes.piles import build_piles

C, S = np.cos(np.pi / 4), np.sin(np.pi / 4)
# two bricks side by side, one across them on top, one apart and turned
SPOTS = [
    ([-0.15, 0.0, 0.1], [1.0, 0.0, 0.0, 0.0]),
    ([0.15, 0.0, 0.1], [1.0, 0.0, 0.0, 0.0]),
    ([0.0, 0.0, 0.3], [C, 0.0, 0.0, S]),
    ([0.8, 0.5, 0.1], [np.cos(np.pi / 8), 0.0, 0.0, np.sin(np.pi / 8)]),
]
VIEWS = (-np.pi / 2, 0.4, 2.5)  # base bearings about the pile, 1.5 m out, facing it


def test_observed_cells_bins_the_returns_of_a_frame():
    grid = GroundGrid.around([0.0, 0.0], 1.0, 0.1)
    K = jnp.asarray([[10.0, 0.0, 1.5], [0.0, 10.0, 1.5], [0.0, 0.0, 1.0]])
    T = jnp.eye(4).at[:3, 3].set(jnp.asarray([0.05, -0.35, 2.0]))  # looking straight down
    depth = jnp.zeros((4, 4)).at[1, 2].set(2.0).at[3, 3].set(2.0)
    cells = np.asarray(observed_cells(grid, depth, K, T))
    assert cells.sum() == 2
    # pixel (u, v) at depth 2 lands at x = 0.05 + 2 (u - 1.5) / 10, y = -0.35 + 2 (v - 1.5) / 10
    for u, v in ((2, 1), (3, 3)):
        x, y = 0.05 + 0.2 * (u - 1.5), -0.35 + 0.2 * (v - 1.5)
        col, row = int((x + 1.0) // 0.1), int((y + 1.0) // 0.1)
        assert cells[row, col], (u, v)


def test_both_maps_agree_on_identical_observations():
    pytest.importorskip("pyoctomap")
    model, _ = build_piles([([GREEN] * 4, (0.0, 0.0))])
    q = np.asarray(model.qpos0(), float).copy()
    for adr, (xyz, quat) in zip(model.qpos_adr, SPOTS, strict=True):
        q[adr : adr + 7] = [*xyz, *quat]
    sim = init_state(model, jnp.asarray(q))
    spec = EpisodeSpec(
        grid=GroundGrid.around([0.0, 0.0], 2.0, 0.1),
        noise=D435,
        gpis=GPISMapSpec(max_points=4096, max_clusters=512, cluster_points=8, height=0.8),
        perceiver=None,
    )
    gpis, octo = GPISMapper(), OctoMapHostMapper()
    gm, om = gpis.create(spec, jnp.float64), octo.create(spec, 1)
    observed = jnp.zeros(spec.grid.shape, bool)
    truth = true_height(model, sim, spec.grid)
    level = spec.candidates.level
    own_gaps = []
    for i, a in enumerate(VIEWS):
        pose = jnp.asarray([1.5 * np.cos(a), 1.5 * np.sin(a), a + np.pi])
        frame = observe(model, sim, pose, jax.random.PRNGKey(i), spec)
        gm = gpis.update(gm, frame, spec)
        octo.update(om, jax.tree.map(lambda x: x[None], frame), spec)
        observed = observed | observed_cells(spec.grid, frame.depth, frame.K, frame.T_world_cam)
        views = (gpis.view(gm, spec), jax.tree.map(lambda x: x[0], octo.views(om, spec)))
        shared = [surface_covered(v, truth, level=level, observed=observed) for v in views]
        pile = np.asarray(shared[0][1])
        (g, _), (o, _) = shared
        g, o = np.asarray(g), np.asarray(o)
        # coverage within 10 points, and the cells one map holds and the other not at most
        # 20 % of the pile (a brick's edge cell: 3 cm voxels against the GPIS points)
        assert abs(int(g.sum()) - int(o.sum())) <= 0.1 * pile.sum(), (i, g.sum(), o.sum())
        assert (g ^ o).sum() <= 0.2 * pile.sum(), (i, (g ^ o).sum(), pile.sum())
        assert g.sum() >= 0.8 * pile.sum() and o.sum() >= 0.8 * pile.sum()
        own = [np.asarray(surface_covered(v, truth, level=level)[0]).sum() for v in views]
        own_gaps.append(abs(own[0] - own[1]) / pile.sum())
    # each map's own notion of known disagreed by far more on the same frames
    assert max(own_gaps) > 0.25, own_gaps
