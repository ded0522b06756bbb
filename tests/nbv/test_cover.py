"""Which bricks others rest on: footprints, the segment distance, the cover test, and the pick
rule and pick-order factor that pass covered bricks over."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from nbv.robot import RobotSpec, arm_base
from nbv.select import choose_brick
from nbv.utility import (
    BrickBelief,
    covered_bricks,
    footprints,
    pick_order,
    segment_distance,
)

ROBOT = RobotSpec()
COVERED = jax.jit(covered_bricks)
CHOOSE = jax.jit(choose_brick)
PICK_ORDER = jax.jit(pick_order)
GREEN = (0.6, 0.2, 0.2)
ORANGE = (1.8, 0.2, 0.2)


def flat_bricks(rows, dtype=jnp.float64):
    """`BrickBelief.from_poses` of bricks lying flat: rows of ``(x, y, z, yaw, extents)``."""
    position = np.asarray([r[:3] for r in rows], float)
    rotation = Rotation.from_euler("z", np.asarray([[float(r[3])] for r in rows])).as_matrix()
    extents = np.asarray([r[4] for r in rows], float)
    return BrickBelief.from_poses(
        jnp.asarray(position, dtype),
        jnp.asarray(rotation, dtype),
        jnp.asarray(extents, dtype),
        jnp.ones(len(rows), bool),
    )


def _dense_segment_distance(a, b, c, d, n=2001):
    t = np.linspace(0.0, 1.0, n)[:, None]
    p, q = a + t * (b - a), c + t * (d - c)
    # Nearest point of cd to each sample of ab, by projection (exact for a segment).
    cd = d - c
    s = np.clip(((p - c) @ cd) / max(cd @ cd, 1e-300), 0.0, 1.0)[:, None]
    near = np.linalg.norm(p - (c + s * cd), axis=-1).min()
    ab = b - a
    s = np.clip(((q - a) @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)[:, None]
    return min(near, np.linalg.norm(q - (a + s * ab), axis=-1).min())


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=8, max_size=8))
def test_segment_distance_matches_a_dense_oracle(coords):
    a, b, c, d = (np.asarray(coords[2 * i : 2 * i + 2]) for i in range(4))
    got = float(segment_distance(*(jnp.asarray(v) for v in (a, b, c, d))))
    # The dense oracle is an upper bound within its sampling step of the truth, and 0 where
    # the segments cross only up to that step.
    want = _dense_segment_distance(a, b, c, d)
    step = 4.0 * (np.linalg.norm(b - a) + np.linalg.norm(d - c)) / 2000
    assert want - step - 1e-12 <= got <= want + 1e-12


@pytest.mark.parametrize("jit", [False, True])
def test_segment_distance_hand_cases(x64, jit):
    f = jax.jit(segment_distance) if jit else segment_distance
    v = lambda *x: jnp.asarray(x, float)  # noqa: E731
    assert float(f(v(0, 0), v(1, 0), v(0.5, -1), v(0.5, 1))) == 0.0  # a cross
    assert float(f(v(0, 0), v(1, 0), v(0, 1), v(1, 1))) == pytest.approx(1.0)  # parallel
    assert float(f(v(0, 0), v(1, 0), v(2, 0), v(3, 0))) == pytest.approx(1.0)  # collinear
    assert float(f(v(0, 0), v(0, 0), v(3, 4), v(3, 4))) == pytest.approx(5.0)  # two points
    assert float(f(v(0, 0), v(1, 0), v(0.5, 0.3), v(0.5, 0.3))) == pytest.approx(0.3)


def test_footprints_of_flat_standing_and_turned_bricks(x64):
    rot = np.stack(
        [
            np.eye(3),
            Rotation.from_rotvec([0.0, 0.0, 0.7]).as_matrix(),
            Rotation.from_rotvec([0.0, np.pi / 2, 0.0]).as_matrix(),  # long axis vertical
        ]
    )
    extents = np.asarray([ORANGE, GREEN, ORANGE])
    half, radius = footprints(jnp.asarray(rot), jnp.asarray(extents))
    np.testing.assert_allclose(np.asarray(radius), 0.1)
    np.testing.assert_allclose(np.asarray(half[0]), [0.8, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(half[1]), 0.2 * np.array([np.cos(0.7), np.sin(0.7)]))
    np.testing.assert_allclose(np.asarray(half[2]), 0.0, atol=1e-12)


def test_covered_bricks_hand_cases(x64):
    bricks = flat_bricks(
        [
            (0.0, 0.0, 0.1, 0.0, ORANGE),  # 0: under 1 and 2
            (0.5, 0.0, 0.3, np.pi / 2, GREEN),  # 1: across 0, on top
            (-0.6, 0.05, 0.3, 0.0, GREEN),  # 2: along 0, on top
            (0.0, 0.8, 0.1, 0.0, ORANGE),  # 3: beside 0, nothing on it
            (0.0, 1.0, 0.3, 0.0, GREEN),  # 4: on 3's edge only
            (3.0, 3.0, 0.1, 0.0, GREEN),  # 5: far away, alone
        ]
    )
    got = np.asarray(COVERED(bricks))
    np.testing.assert_array_equal(got, [True, False, False, False, False, False])
    # With a wider contact allowed, the brick 4 on 3's edge counts too.
    loose = np.asarray(COVERED(bricks, margin=-0.01))
    np.testing.assert_array_equal(loose, [True, False, False, True, False, False])
    # Unknown bricks neither cover nor are covered.
    hidden = with_valid(bricks, [True, False, False, True, True, True])
    np.testing.assert_array_equal(np.asarray(COVERED(hidden)), False)
    # Without footprints nothing is covered.
    plain = BrickBelief(bricks.position, bricks.valid)
    np.testing.assert_array_equal(np.asarray(COVERED(plain)), False)


def with_valid(bricks, valid):
    """The same bricks with another validity mask."""
    return BrickBelief(bricks.position, jnp.asarray(valid), bricks.half_axis, bricks.radius)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_cover_test_is_invariant_under_a_turn_and_shift_of_the_scene(seed):
    rng = np.random.default_rng(seed)
    n = 7
    rows = [
        (
            *rng.uniform(-0.8, 0.8, 2),
            rng.choice([0.1, 0.3, 0.5]),
            rng.uniform(-np.pi, np.pi),
            [GREEN, ORANGE][rng.integers(2)],
        )
        for _ in range(n)
    ]
    angle, shift = rng.uniform(-np.pi, np.pi), rng.uniform(-3, 3, 2)
    c, s = np.cos(angle), np.sin(angle)
    moved = [
        (c * x - s * y + shift[0], s * x + c * y + shift[1], z, yaw + angle, e)
        for x, y, z, yaw, e in rows
    ]
    a = np.asarray(COVERED(flat_bricks(rows)))
    b = np.asarray(COVERED(flat_bricks(moved)))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_cover_test_jitted_vmapped_and_looped_agree(x64, dtype):
    rng = np.random.default_rng(3)
    scenes = [
        flat_bricks(
            [
                (*rng.uniform(-0.6, 0.6, 2), rng.choice([0.1, 0.3]), rng.uniform(-3, 3), GREEN)
                for _ in range(6)
            ],
            dtype,
        )
        for _ in range(4)
    ]
    loop = np.stack([np.asarray(covered_bricks(b)) for b in scenes])
    batch = jax.tree.map(lambda *a: jnp.stack(a), *scenes)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(covered_bricks))(batch)), loop)
    assert loop.any() and not loop.all()  # the draw has both kinds


def _ahead(pose, distance, lateral=0.0):
    arm = np.asarray(arm_base(pose, ROBOT))
    return arm[0] + distance, arm[1] + lateral


def test_choose_brick_passes_over_a_covered_top_and_falls_back_when_all_are_covered(x64):
    pose = jnp.asarray([0.0, 0.0, 0.0])
    x, y = _ahead(pose, 0.6)
    # 0 (z 0.5) is the highest in reach, but 1 rests on it beyond the reach; 2 is free.
    bricks = flat_bricks(
        [
            (x, y, 0.5, np.pi / 2, GREEN),
            (x + 0.3, y, 0.7, 0.0, ORANGE),  # centre 0.9 m + out of the annulus
            (x - 0.3, y + 0.4, 0.1, 0.0, GREEN),
        ]
    )
    choice = CHOOSE(pose, bricks, ROBOT)
    assert int(choice.index) == 2 and bool(choice.valid)
    # The old rule (no footprints) takes the highest in reach.
    plain = BrickBelief(bricks.position, bricks.valid)
    assert int(CHOOSE(pose, plain, ROBOT).index) == 0
    # Only covered bricks in reach: the highest of them.
    only_covered = with_valid(bricks, [True, True, False])
    assert int(CHOOSE(pose, only_covered, ROBOT).index) == 0
    # The pick-order factor values the free brick's height, not the covered one's.
    poses = pose[None]
    assert float(PICK_ORDER(poses, bricks, ROBOT)[0]) == pytest.approx(0.1)
    assert float(PICK_ORDER(poses, plain, ROBOT)[0]) == pytest.approx(0.5)
    # No valid candidate reaches a free brick: covered ones count (as `choose_brick` picks them).
    assert float(PICK_ORDER(poses, only_covered, ROBOT)[0]) == pytest.approx(0.5)
    # A candidate 0.3 m closer reaches the free top (brick 1): the covered brick is out of the
    # count, but only while that candidate is valid.
    both = jnp.stack([pose, pose + jnp.asarray([0.3, 0.0, 0.0])])
    np.testing.assert_allclose(np.asarray(PICK_ORDER(both, only_covered, ROBOT)), [0.0, 0.7])
    fallback = PICK_ORDER(both, only_covered, ROBOT, jnp.asarray([True, False]))
    assert float(fallback[0]) == pytest.approx(0.5)


def test_choose_brick_passes_over_a_brick_the_map_shows_something_across(x64):
    from nbv.grid import GroundGrid, cell_centres
    from nbv.mapview import MapView

    pose = jnp.asarray([0.0, 0.0, 0.0])
    x, y = _ahead(pose, 0.6)
    # 0 (top face at 0.6 m) is the highest believed brick in reach, 1 (top at 0.2 m) is free
    bricks = flat_bricks([(x, y, 0.5, 0.0, GREEN), (x - 0.1, y + 0.4, 0.1, 0.0, GREEN)])
    grid = GroundGrid.around([0.0, 0.0], 2.0, 0.1)
    near = np.linalg.norm(np.asarray(cell_centres(grid)) - np.asarray([x, y]), axis=-1) < 0.15
    # the map shows a surface at 0.8 m over brick 0's top face: something the perceiver has
    # not read lies across it
    view = MapView.from_arrays(grid, np.where(near, 0.8, 0.0), np.zeros(grid.shape))
    assert int(CHOOSE(pose, bricks, ROBOT).index) == 0  # no map: the highest
    assert int(CHOOSE(pose, bricks, ROBOT, view).index) == 1
    # a map level with the believed face (or below it) changes nothing
    level = MapView.from_arrays(grid, np.where(near, 0.62, 0.0), np.zeros(grid.shape))
    assert int(CHOOSE(pose, bricks, ROBOT, level).index) == 0
    # every brick in reach under something: the highest of them, as for covered bricks
    alone = with_valid(bricks, [True, False])
    assert int(CHOOSE(pose, alone, ROBOT, view).index) == 0


def test_the_belief_leaves_out_bricks_where_a_pick_failed(x64):
    from nbv.select import exclude_failed
    from nbv.utility import FailureMemory

    pose = jnp.asarray([0.0, 0.0, 0.0])
    x, y = _ahead(pose, 0.6)
    bricks = flat_bricks([(x, y, 0.5, 0.0, GREEN), (x - 0.1, y + 0.4, 0.1, 0.0, GREEN)])
    empty = FailureMemory.empty(4, jnp.float64)

    def valid(failed):
        return np.asarray(jax.jit(exclude_failed)(bricks, failed).valid).tolist()

    assert valid(empty) == [True, True]
    # a pick aimed at brick 0's top face (5 cm off its centre) failed: brick 0 is left out,
    # and the pick rule takes brick 1
    failed = empty.add(jnp.asarray([x + 0.05, y]), jnp.asarray(True))
    assert valid(failed) == [False, True]
    assert int(CHOOSE(pose, exclude_failed(bricks, failed), ROBOT).index) == 1
    # a failure elsewhere, or one not recorded, changes nothing; none kept: unchanged
    assert valid(empty.add(jnp.asarray([x + 0.3, y - 0.3]), jnp.asarray(True))) == [True, True]
    assert valid(empty.add(jnp.asarray([x, y]), jnp.asarray(False))) == [True, True]
    assert exclude_failed(bricks, None) is bricks
