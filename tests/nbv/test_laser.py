"""The base's laser scan: against a plain ray march, what it sees behind and in front of a wall."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from nbv.grid import GroundGrid
from nbv.laser import LaserSpec, laser_scan, update_obstacles

GRID = GroundGrid.around([0.0, 0.0], 2.0, 0.1)
SPEC = LaserSpec(height=0.2, max_range=3.0, rays=72, samples=60)
SCAN = jax.jit(lambda h, p: laser_scan(GRID, h, p, SPEC))


def marched(height: np.ndarray, pose: np.ndarray, spec: LaserSpec):
    """The scan by a Python loop over beams and samples (the oracle)."""
    ny, nx = height.shape
    origin, res = np.asarray(GRID.origin, float), float(GRID.resolution)
    hit, free = np.zeros((ny, nx), bool), np.zeros((ny, nx), bool)
    for k in range(spec.rays):
        a = pose[2] + k * 2 * np.pi / spec.rays
        for m in range(spec.samples):
            xy = pose[:2] + (m + 1) * float(spec.max_range) / spec.samples * np.array(
                [np.cos(a), np.sin(a)]
            )
            col, row = np.floor((xy - origin) / res).astype(int)
            if not (0 <= row < ny and 0 <= col < nx):
                break
            if height[row, col] > float(spec.height):
                hit[row, col] = True
                break
            free[row, col] = True
    return hit, free & ~hit


def boxes(rng, count=4):
    h = np.zeros(GRID.shape)
    for _ in range(count):
        i, j = rng.integers(0, 40, 2)
        h[i : i + rng.integers(1, 6), j : j + rng.integers(1, 6)] = rng.uniform(0.0, 0.6)
    return h


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=15, deadline=None)
def test_scan_matches_a_ray_march(seed):
    rng = np.random.default_rng(seed)
    h = boxes(rng)
    pose = np.array([*rng.uniform(-1.5, 1.5, 2), rng.uniform(-np.pi, np.pi)])
    h[h.shape[0] // 2, h.shape[1] // 2] = 0.0
    hit, free = SCAN(jnp.asarray(h, jnp.float32), jnp.asarray(pose, jnp.float32))
    ref_hit, ref_free = marched(h, pose, SPEC)
    # float32 sample positions may fall in the neighbouring cell exactly on a border: allow a few
    assert np.sum(np.asarray(hit) != ref_hit) <= 1
    assert np.sum(np.asarray(free) != ref_free) <= 2


def test_a_wall_hides_what_is_behind_it():
    h = np.zeros(GRID.shape)
    wall = (slice(10, 30), slice(25, 27))  # x = 0.5..0.7, y = -1..1
    h[wall] = 0.5
    h[18:22, 33:35] = 0.5  # a box behind the wall (x = 1.3..1.5)
    h[18:22, 5:7] = 0.1  # a low box in the open: under the scan plane
    fine = LaserSpec(height=0.2, max_range=3.0, rays=720, samples=60)  # a beam every cell
    hit, free = (np.asarray(a) for a in laser_scan(GRID, jnp.asarray(h), jnp.zeros(3), fine))
    assert hit[wall][:, 0].all()  # the wall's near face is seen
    assert not hit[18:22, 33:35].any()  # the box behind it is not
    assert not hit[18:22, 5:7].any() and free[18:22, 5:7].all()  # the low box is crossed
    assert not (hit & free).any()


def test_update_clears_what_left_and_keeps_what_is_hidden():
    h = np.zeros(GRID.shape)
    h[18:22, 30:32] = 0.5
    seen = np.asarray(
        update_obstacles(
            jnp.zeros(GRID.shape, bool), GRID, jnp.asarray(h), jnp.array([0.0, 0.0, 0.0]), SPEC
        )
    )
    assert seen[18:22, 30].all()
    # The box is picked: the next scan crosses its cells and clears them.
    again = update_obstacles(
        jnp.asarray(seen), GRID, jnp.zeros(GRID.shape), jnp.array([0.0, 0.0, 0.0]), SPEC
    )
    assert not np.asarray(again)[18:22, 30:32].any()
    # An obstacle out of the scan's range stays remembered.
    far = np.zeros(GRID.shape, bool)
    far[0, 0] = True
    kept = update_obstacles(
        jnp.asarray(far),
        GRID,
        jnp.zeros(GRID.shape),
        jnp.array([1.5, 1.5, 0.0]),
        LaserSpec(max_range=1.0),
    )
    assert bool(np.asarray(kept)[0, 0])


def test_vmap_matches_a_loop():
    rng = np.random.default_rng(3)
    hs = np.stack([boxes(rng) for _ in range(3)]).astype(np.float32)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, -1.0, 1.0], [-1.2, 0.4, 2.0]], np.float32)
    batched = jax.vmap(SCAN)(jnp.asarray(hs), jnp.asarray(poses))
    for i in range(3):
        one = SCAN(jnp.asarray(hs[i]), jnp.asarray(poses[i]))
        for b, o in zip(batched, one, strict=True):
            np.testing.assert_array_equal(np.asarray(b[i]), np.asarray(o))
