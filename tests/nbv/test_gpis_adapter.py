"""The GPIS map as NBV reads it: top surface, variance and frontier against direct map queries;
the dynamic update clears a removed box."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpis_jax.map import query_map
from nbv.gpis_adapter import (
    GPISMapSpec,
    create_gpis_map,
    forget_box,
    gpis_map_view,
    in_object_box,
    update_gpis_map,
)
from nbv.grid import GroundGrid, cell_centres

GRID = GroundGrid.around([0.0, 0.0], 1.0, 0.1)
SPEC = GPISMapSpec(max_points=2048, max_clusters=256, cluster_points=8, height=0.6)
HEIGHT = 1.2  # a camera 1.2 m above the ground, looking straight down
K = jnp.asarray([[40.0, 0.0, 23.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
T = jnp.asarray(
    [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, HEIGHT], [0.0, 0.0, 0.0, 1.0]]
)


def depth_image(box: bool) -> np.ndarray:
    """z-depth of the ground (and a 0.4 m square box top 0.2 m high) seen from above."""
    v, u = np.mgrid[0:48, 0:48].astype(float)
    x = (u - 23.5) / 40.0 * HEIGHT  # ground coordinates of the pixels' rays
    y = -(v - 23.5) / 40.0 * HEIGHT
    depth = np.full((48, 48), HEIGHT)
    if box:
        on = (np.abs(x) < 0.2) & (np.abs(y) < 0.2)
        depth[on] = HEIGHT - 0.2
    return depth


@pytest.fixture(scope="module")
def maps():
    update = jax.jit(lambda m, d: update_gpis_map(m, d, K, T, SPEC))
    empty = create_gpis_map(GRID, SPEC)
    with_box = update(empty, jnp.asarray(depth_image(True)))
    cleared = update(with_box, jnp.asarray(depth_image(False)))
    return with_box, cleared, jax.jit(lambda m: gpis_map_view(m, GRID))


def test_view_reads_top_surface_variance_and_frontier(maps):
    m, _, view_of = maps
    view = view_of(m)
    height = np.asarray(view.height)
    # Top surface: the highest mapped point over each cell (numpy oracle).
    pts = np.asarray(m.points)[np.asarray(m.valid & ~m.virtual)]
    col = np.floor((pts[:, 0] - float(GRID.origin[0])) / 0.1).astype(int)
    row = np.floor((pts[:, 1] - float(GRID.origin[1])) / 0.1).astype(int)
    ok = (col >= 0) & (col < 20) & (row >= 0) & (row < 20)
    oracle = np.zeros(GRID.shape)
    np.maximum.at(oracle, (row[ok], col[ok]), pts[ok, 2])
    np.testing.assert_allclose(height, np.maximum(oracle, 0.0), atol=1e-6)
    xy = np.asarray(cell_centres(GRID))
    box = (np.abs(xy[..., 0]) < 0.15) & (np.abs(xy[..., 1]) < 0.15)
    np.testing.assert_allclose(height[box], 0.2, atol=0.01)
    # Variance and frontier: the map's own query at those surface points.
    surface = np.concatenate([xy, height[..., None]], -1).reshape(-1, 3)
    sample = query_map(m, jnp.asarray(surface))
    prior = float(m.kernel.evaluate(jnp.zeros(3), jnp.zeros(3)))
    np.testing.assert_allclose(
        np.asarray(view.variance).ravel(),
        np.clip(np.asarray(sample.variance) / prior, 0, 1),
        atol=1e-9,
    )
    np.testing.assert_allclose(
        np.asarray(view.frontier).ravel(),
        np.linalg.norm(np.asarray(sample.grad_variance), axis=-1) / prior,
        atol=1e-9,
    )
    # Seen cells (under the camera, 0.7 m around the centre) are known, the corners are not.
    seen = np.max(np.abs(xy), axis=-1) < 0.6
    assert np.asarray(view.variance)[seen].max() < 0.3
    assert np.asarray(view.variance)[np.min(np.abs(xy), axis=-1) > 0.85].min() > 0.9


def test_dynamic_update_clears_the_removed_box(maps):
    with_box, cleared, view_of = maps
    before, after = np.asarray(view_of(with_box).height), np.asarray(view_of(cleared).height)
    assert before.max() > 0.15
    assert after.max() < 0.05
    assert int(cleared.num_points) > 0


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("jit", [False, True])
def test_object_box_takes_the_brick_but_not_what_it_rested_on(jit):
    # A 0.4 x 0.2 x 0.1 brick lying on another, turned 30 degrees about z.
    rotation = yaw_rotation(np.pi / 6)
    centre = np.array([0.3, -0.2, 0.15])
    extents = np.array([0.4, 0.2, 0.1])
    fn = jax.jit(in_object_box) if jit else in_object_box

    def world(local):  # object-frame points to the world
        return centre + np.asarray(local, float) @ rotation.T

    points = world(
        [
            [0.0, 0.0, 0.05],  # the top face: taken
            [0.19, 0.09, 0.02],  # near a corner of the top: taken
            [0.21, 0.0, 0.0],  # a side face point measured 1 cm out: taken
            [0.0, 0.0, 0.1],  # 5 cm above the top: kept
            [0.0, 0.0, -0.05],  # the top of the brick below: kept
            [0.0, 0.17, 0.05],  # the top of a neighbour 7 cm beside it: kept
        ]
    )
    got = np.asarray(
        fn(
            jnp.asarray(points),
            jnp.asarray(centre),
            jnp.asarray(rotation),
            jnp.asarray(extents),
            0.03,
        )
    )
    np.testing.assert_array_equal(got, [True, True, True, False, False, False])
    # Turning the whole scene about z changes nothing.
    turn = yaw_rotation(1.1)
    again = np.asarray(
        fn(
            jnp.asarray(points @ turn.T),
            jnp.asarray(turn @ centre),
            jnp.asarray(turn @ rotation),
            jnp.asarray(extents),
            0.03,
        )
    )
    np.testing.assert_array_equal(again, got)


def test_object_box_of_a_brick_on_its_side_keeps_its_support():
    # Rolled 90 degrees about x: 0.2 m tall; its lowest point is 0.1 below the centre.
    rotation = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    centre = np.array([0.0, 0.0, 0.1])
    points = np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 0.01], [0.0, 0.0, 0.05]])
    got = in_object_box(
        jnp.asarray(points),
        jnp.asarray(centre),
        jnp.asarray(rotation),
        jnp.asarray([0.4, 0.2, 0.1]),
        0.03,
    )
    np.testing.assert_array_equal(np.asarray(got), [True, False, True])


def test_forget_box_removes_the_picked_box_only_when_asked(maps):
    with_box, _, view_of = maps
    forget = jax.jit(forget_box)
    box = (jnp.asarray([0.0, 0.0, 0.1]), jnp.eye(3), jnp.asarray([0.4, 0.4, 0.2]))
    gone = forget(with_box, *box, jnp.asarray(True))
    kept = forget(with_box, *box, jnp.asarray(False))
    np.testing.assert_array_equal(np.asarray(kept.valid), np.asarray(with_box.valid))
    before, after = np.asarray(view_of(with_box).height), np.asarray(view_of(gone).height)
    assert before.max() > 0.15 and after.max() < 0.03
    # Only the box's points went: the ground (mapped around it) stays.
    lost = np.asarray(with_box.valid & ~gone.valid)
    assert lost.any()
    assert np.all(np.asarray(with_box.points)[lost, 2] > 0.03)
    ground = np.asarray(with_box.valid) & (np.asarray(with_box.points)[:, 2] < 0.03)
    assert np.all(np.asarray(gone.valid)[ground])
