"""Pile candidates: the star-shaped contour against marching squares, poses, bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nbv import status
from nbv.candidates import CandidateSpec, contour_reference, pile_candidates, scene_candidates
from nbv.grid import GroundGrid, bilinear, cell_centres

GRID = GroundGrid.around([0.5, -0.25], 2.0, 0.05)
SPEC = CandidateSpec(num_segments=24, ray_samples=80, max_radius=1.9, standoff=0.6)
CANDIDATES = jax.jit(lambda h, k: pile_candidates(GRID, h, k, spec=SPEC))
pile_candidates_2 = jax.jit(lambda h, k: scene_candidates(GRID, h, k, max_piles=2, spec=SPEC))


def ellipse_heights(cx, cy, a, b, top=0.4, angle=0.0):
    xy = np.asarray(cell_centres(GRID))
    dx, dy = xy[..., 0] - cx, xy[..., 1] - cy
    c, s = np.cos(angle), np.sin(angle)
    u, v = c * dx + s * dy, -s * dx + c * dy
    return np.clip(top * (1.0 - (u / a) ** 2 - (v / b) ** 2), 0.0, None)


def polyline_distance(points, line):
    """Distance of each point to a polyline (its segments)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.einsum("pkd,kd->pk", points[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("kd,kd->k", ab, ab), 1e-300
    )
    closest = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)


def test_bilinear_interpolates_between_cell_centres(x64):
    field = np.arange(GRID.shape[0] * GRID.shape[1], dtype=float).reshape(GRID.shape)
    centres = np.asarray(cell_centres(GRID))
    p = 0.25 * centres[3, 4] + 0.75 * centres[3, 5]
    assert float(bilinear(GRID, jnp.asarray(field), jnp.asarray(p))) == pytest.approx(
        0.25 * field[3, 4] + 0.75 * field[3, 5]
    )


def test_circle_gives_radial_candidates_facing_the_pile(x64):
    radius, centre = 0.8, np.array([0.5, -0.25])
    h = ellipse_heights(*centre, radius, radius)
    c = CANDIDATES(h, np.ones(GRID.shape))
    assert int(c.status) == status.OK
    assert bool(jnp.all(c.valid)) and not bool(jnp.any(c.imaginary))
    np.testing.assert_allclose(np.asarray(c.centre), np.tile(centre, (24, 1)), atol=1e-6)
    # The level (0.03 of 0.4) is crossed at r = radius * sqrt(1 - 0.03 / 0.4).
    r_level = radius * np.sqrt(1 - 0.03 / 0.4)
    r = np.linalg.norm(np.asarray(c.contour) - centre, axis=1)
    np.testing.assert_allclose(r, r_level, atol=0.01)
    # Bases stand off along the (radial) normal and face the centre.
    base = np.asarray(c.pose[:, :2])
    r_mid = np.linalg.norm(np.asarray(c.midpoint) - centre, axis=1)
    np.testing.assert_allclose(np.linalg.norm(base - centre, axis=1), r_mid + 0.6, atol=1e-3)
    to_centre = np.arctan2(centre[1] - base[:, 1], centre[0] - base[:, 0])
    np.testing.assert_allclose(np.cos(np.asarray(c.pose[:, 2]) - to_centre), 1.0, atol=1e-3)


@settings(max_examples=15, deadline=None)
@given(
    a=st.floats(0.4, 1.0),
    b=st.floats(0.3, 0.8),
    angle=st.floats(0.0, np.pi),
    dx=st.floats(-0.2, 0.2),
)
def test_contour_lies_on_the_marching_squares_contour(a, b, angle, dx):
    h = ellipse_heights(0.5 + dx, -0.25, a, b, angle=angle)
    c = CANDIDATES(h, np.ones(GRID.shape))
    reference = contour_reference(GRID, h, 0.03)[0]
    distance = polyline_distance(np.asarray(c.contour), reference)
    assert distance.max() < 0.25 * float(GRID.resolution)


def test_unknown_side_gives_imaginary_segments(x64):
    h = ellipse_heights(0.5, -0.25, 0.8, 0.6)
    known = np.ones(GRID.shape)
    x = np.asarray(cell_centres(GRID))[..., 0]
    known[x > 0.9] = 0.0  # the pile's +x end is unseen
    c = CANDIDATES(h * known, known)
    mid_x = np.asarray(c.midpoint[:, 0])
    imaginary = np.asarray(c.imaginary)
    assert imaginary[mid_x > 1.0].all() and not imaginary[mid_x < 0.5].any()
    # Imaginary points sit where the ray enters unknown ground (x = 0.9, to a ray sample).
    outer = np.asarray(c.contour)[np.asarray(c.contour[:, 0]) > 0.85]
    assert np.all(np.abs(outer[:, 0] - 0.9) < 0.06)


def test_empty_map_has_no_candidate():
    c = CANDIDATES(np.zeros(GRID.shape), np.zeros(GRID.shape))
    assert int(c.status) == status.EMPTY_MAP
    assert not bool(jnp.any(c.valid))
    assert np.all(np.isfinite(np.asarray(c.pose)))


def test_no_candidate_outside_obstacles():
    h = ellipse_heights(0.5, -0.25, 0.6, 0.6)
    blocked = np.ones(GRID.shape, bool)  # walls everywhere around the pile
    c = jax.jit(lambda h, b: pile_candidates(GRID, h, jnp.ones(GRID.shape), blocked=b, spec=SPEC))(
        h, blocked
    )
    assert int(c.status) == status.NO_CANDIDATE
    assert bool(jnp.all(c.exists)) and not bool(jnp.any(c.valid))


def test_scene_candidates_split_two_piles():
    h = np.maximum(ellipse_heights(-0.5, -0.25, 0.4, 0.4), ellipse_heights(1.5, -0.25, 0.4, 0.3))
    c = pile_candidates_2(h, np.ones(GRID.shape))
    assert c.pose.shape == (2 * 24, 3) and int(c.status) == status.OK
    centres = np.asarray(c.centre).reshape(2, 24, 2)[:, 0]
    assert sorted(np.round(centres[:, 0], 2)) == [-0.5, 1.5]
    pile = np.asarray(c.pile)
    for p in (0, 1):  # each pile's contour circles its own centre
        r = np.linalg.norm(np.asarray(c.contour)[pile == p] - centres[p], axis=1)
        assert r.max() < 0.45
    # Only one pile seen: the second slot is empty, not an error.
    one = pile_candidates_2(ellipse_heights(-0.5, -0.25, 0.4, 0.4), np.ones(GRID.shape))
    assert np.asarray(one.valid)[24:].sum() == 0 and np.asarray(one.valid)[:24].all()


def test_parts_of_one_pile_closer_than_the_join_are_one_pile():
    # Two bricks 0.2 m apart (4 cells): one pile to a robot whose base cannot enter the gap.
    h = np.maximum(ellipse_heights(0.0, -0.25, 0.4, 0.3), ellipse_heights(1.0, -0.25, 0.4, 0.3))
    apart = pile_candidates_2(h, np.ones(GRID.shape))
    assert set(np.asarray(apart.pile)[np.asarray(apart.exists)]) == {0, 1}
    join = CandidateSpec(
        num_segments=24, ray_samples=80, max_radius=1.9, standoff=0.6, join_cells=3
    )
    c = jax.jit(lambda h, k: scene_candidates(GRID, h, k, max_piles=2, spec=join))(
        h, np.ones(GRID.shape)
    )
    exists = np.asarray(c.exists)
    assert exists[:24].any() and not exists[24:].any()
    np.testing.assert_allclose(np.asarray(c.centre)[0], [0.5, -0.25], atol=0.03)
    # No valid base stands on either part.
    pile = np.asarray(h) > SPEC.level
    for x, y, _ in np.asarray(c.pose)[np.asarray(c.valid)]:
        i, j = (
            int((y - GRID.origin[1]) / GRID.resolution),
            int((x - GRID.origin[0]) / GRID.resolution),
        )
        assert not pile[i, j]
    # Piles farther apart than the join stay two.
    far = np.maximum(ellipse_heights(-0.5, -0.25, 0.4, 0.4), ellipse_heights(1.5, -0.25, 0.4, 0.3))
    two = jax.jit(lambda h, k: scene_candidates(GRID, h, k, max_piles=2, spec=join))(
        far, np.ones(GRID.shape)
    )
    assert set(np.asarray(two.pile)[np.asarray(two.exists)]) == {0, 1}


@given(st.integers(0, 3), st.integers(0, 2**31 - 1))
@settings(max_examples=20, deadline=None)
def test_dilate_matches_scipy(cells, seed):
    from scipy import ndimage

    from nbv.candidates import _dilate

    mask = np.random.default_rng(seed).random((17, 23)) < 0.05
    ours = np.asarray(_dilate(jnp.asarray(mask), cells))
    ref = ndimage.binary_dilation(mask, np.ones((2 * cells + 1,) * 2, bool)) if cells else mask
    np.testing.assert_array_equal(ours, ref)


def test_vmap_matches_a_loop():
    hs = np.stack([ellipse_heights(0.5, -0.25, a, 0.5) for a in (0.5, 0.7, 0.9)])
    known = np.ones((3, *GRID.shape))
    batched = jax.vmap(CANDIDATES)(hs, known)
    for i in range(3):
        one = CANDIDATES(hs[i], known[i])
        np.testing.assert_allclose(np.asarray(batched.pose[i]), np.asarray(one.pose), atol=1e-9)


def test_contour_gradient_matches_finite_differences(x64):
    h = ellipse_heights(0.5, -0.25, 0.7, 0.5)

    def mean_radius(scale):
        c = pile_candidates(GRID, h * scale, np.ones(GRID.shape), spec=SPEC)
        return jnp.mean(jnp.linalg.norm(c.contour - c.centre, axis=1))

    grad = jax.grad(mean_radius)(1.0)
    eps = 1e-5
    fd = (mean_radius(1.0 + eps) - mean_radius(1.0 - eps)) / (2 * eps)
    assert np.isfinite(float(grad)) and float(grad) > 0
    assert float(grad) == pytest.approx(float(fd), rel=1e-4)
