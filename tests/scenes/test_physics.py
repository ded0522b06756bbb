"""Settling, health masks, picking and falls, and MJX against MuJoCo C, on a 3-brick scene.

One vmapped `settle` compile and one vmapped `pick` compile serve every test here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scenes import (
    PileLayout,
    drop_qpos,
    init_state,
    object_positions,
    pile_statistics,
    settle,
    settle_mujoco,
)

LAYOUT = (PileLayout((0, 1, 2), (0.0, 0.0)),)


def _take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@pytest.fixture(scope="module")
def initial(bridge):
    """Batch of 6: the bridge at rest, a NaN scene, and four random drops of the 3 bricks."""
    drops = jax.vmap(lambda k: drop_qpos(k, bridge, LAYOUT))(jax.random.split(jax.random.key(3), 4))
    nan = bridge.qpos0().at[0].set(jnp.nan)
    qpos = jnp.concatenate([bridge.qpos0()[None], nan[None], drops])
    return jax.vmap(lambda q: init_state(bridge, q))(qpos)


@pytest.fixture(scope="module")
def settled(bridge, initial, settle_batch):
    return settle_batch(bridge, initial)


@pytest.fixture(scope="module")
def picks(bridge, settled, pick_batch):
    """Pick the top brick, a bottom brick, and an invalid index from the settled bridge."""
    return pick_batch(bridge, _take(settled.state, 0), jnp.array([2, 0, 7]))


def test_scenes_settle_and_the_nan_scene_is_masked(settled):
    ok = np.asarray(settled.state.ok)
    assert ok.tolist() == [True, False, True, True, True, True]
    assert np.asarray(settled.settled)[ok].all()
    assert not bool(settled.settled[1])
    assert np.isfinite(np.asarray(settled.state.qpos)).all()
    assert (np.asarray(settled.steps)[ok] < 1500).all()


def test_a_scene_that_starts_below_the_ground_or_far_above_it_is_not_ok(bridge, settle_batch):
    """Health is checked at the start too: a brick 2 m below the ground used to be thrown clear
    by the contact solver and reported ok (at 61.8 m, still moving at 22 m/s)."""
    q0 = bridge.qpos0()
    z = int(bridge.qpos_adr[0]) + 2
    below, high = q0.at[z].set(-2.0), q0.at[z].set(61.8)
    qpos = jnp.stack([below, high, q0, q0, q0, q0])  # the batch shape of `settled`: no compile
    out = settle_batch(bridge, jax.vmap(lambda q: init_state(bridge, q))(qpos))
    ok = np.asarray(out.state.ok)
    assert ok.tolist() == [False, False, True, True, True, True]
    assert not np.asarray(out.settled)[:2].any()
    z_end = np.asarray(jax.vmap(lambda q: object_positions(bridge, q))(out.state.qpos))[..., 2]
    assert np.all(z_end[2:] < 10.0)


def test_settled_bridge_rests_on_its_supports(bridge, settled):
    z = np.asarray(object_positions(bridge, settled.state.qpos[0]))[:, 2]
    np.testing.assert_allclose(z, [0.1, 0.1, 0.3], atol=3e-3)


def test_batch_order_does_not_change_a_scene(bridge, initial, settled, settle_batch):
    reverse = jax.tree.map(lambda x: x[::-1], initial)
    again = settle_batch(bridge, reverse)
    np.testing.assert_array_equal(
        np.asarray(again.state.qpos)[::-1], np.asarray(settled.state.qpos)
    )
    np.testing.assert_array_equal(np.asarray(again.steps)[::-1], np.asarray(settled.steps))


def test_drop_is_deterministic_for_a_key(bridge):
    a = drop_qpos(jax.random.key(5), bridge, LAYOUT)
    b = drop_qpos(jax.random.key(5), bridge, LAYOUT)
    c = drop_qpos(jax.random.key(6), bridge, LAYOUT)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(a), np.asarray(c))


def test_picking_the_top_brick_causes_no_falls_pulling_a_bottom_one_does(picks):
    assert np.asarray(picks.valid).tolist() == [True, True, False]
    assert np.asarray(picks.ok).all()
    assert np.asarray(picks.falls).tolist()[0] == 0
    assert np.asarray(picks.falls).tolist()[2] == 0
    # pulling brick 0 from under the bridge tips the blue brick (2); brick 1 stays
    assert np.asarray(picks.moved[1]).tolist() == [False, False, True]
    assert float(picks.rotation[1, 2]) > 0.2


def test_a_settled_pile_stays_still_for_another_two_seconds(bridge, settled, picks):
    before = np.asarray(object_positions(bridge, settled.state.qpos[0]))
    after = np.asarray(object_positions(bridge, picks.control.qpos[0]))
    assert np.abs(after - before).max() < 2e-3


def test_a_picked_brick_stays_parked(bridge, picks):
    removed = np.asarray(picks.state.removed)
    assert removed.tolist() == [[False, False, True], [True, False, False], [False] * 3]
    pos = np.asarray(object_positions(bridge, picks.state.qpos[0]))
    np.testing.assert_allclose(pos[2], np.asarray(bridge.parking)[2], atol=1e-12)


def test_mjx_and_mujoco_c_agree_on_settled_pile_statistics(bridge, initial, settled):
    c = settle_mujoco(bridge, np.asarray(initial.qpos), max_steps=1500)
    ok = np.asarray(settled.state.ok)
    np.testing.assert_array_equal(c.ok, ok)
    assert c.settled[ok].all()
    # the bridge, at rest, stays put in both
    np.testing.assert_allclose(c.qpos[0], np.asarray(settled.state.qpos[0]), atol=3e-3)
    drops = np.arange(2, 6)
    ours = pile_statistics(bridge, np.asarray(settled.state.qpos)[drops])
    theirs = pile_statistics(bridge, c.qpos[drops])
    assert ours["scenes"] == theirs["scenes"] == 4
    assert abs(ours["mean_z"] - theirs["mean_z"]) < 0.03
    assert abs(ours["pile_height"] - theirs["pile_height"]) < 0.05
    assert abs(ours["on_ground"] - theirs["on_ground"]) <= 0.25
    assert abs(ours["radius"] - theirs["radius"]) < 0.1


def test_mujoco_c_marks_a_nan_scene_and_parks_removed_bricks(bridge):
    q = np.stack([np.asarray(bridge.qpos0())] * 2)
    q[1, 0] = np.nan
    removed = np.array([[False, False, True], [False, False, False]])
    c = settle_mujoco(bridge, q, removed=removed, max_steps=200)
    assert c.ok.tolist() == [True, False]
    assert np.isfinite(c.qpos).all()
    np.testing.assert_allclose(c.qpos[0, 14:17], np.asarray(bridge.parking)[2], atol=1e-9)


def test_init_state_rejects_wrong_shapes(bridge):
    with pytest.raises(ValueError, match="qpos/qvel"):
        init_state(bridge, jnp.zeros(5))


def test_a_pile_on_rough_ground_settles_on_it_in_mujoco_c():
    from scenes import GREEN, brick_model, rough_ground
    from scenes._raycast import hfield_height

    ground = rough_ground(1, half=(1.5, 1.5), centre=(0.0, 0.0), spacing=0.1)
    model = brick_model([GREEN] * 3, ground=ground)
    layout = (PileLayout((0, 1, 2), (0.0, 0.0)),)
    q = jax.vmap(lambda k: drop_qpos(k, model, layout))(jax.random.split(jax.random.key(0), 2))
    c = settle_mujoco(model, np.asarray(q, float), max_steps=1500)
    assert c.ok.all() and c.settled.all()
    for qpos in c.qpos:
        pos = np.asarray(object_positions(model, jnp.asarray(qpos)))
        for p in pos:  # every brick centre is above the ground under it, none sank through
            h, _ = hfield_height(model.hfield, model.hfield_origin, model.hfield_step, p[:2])
            assert p[2] > float(h) + 0.05


def test_a_pile_on_rough_ground_settles_on_it_in_mjx():
    """MJX's height-field contacts hold the bricks up as MuJoCo C's do (same model and drops)."""
    from scenes import GREEN, brick_model, rough_ground
    from scenes._raycast import hfield_height

    ground = rough_ground(1, half=(1.5, 1.5), centre=(0.0, 0.0), spacing=0.1)
    model = brick_model([GREEN] * 3, ground=ground)
    layout = (PileLayout((0, 1, 2), (0.0, 0.0)),)
    q = jax.vmap(lambda k: drop_qpos(k, model, layout))(jax.random.split(jax.random.key(0), 2))
    states = jax.vmap(lambda x: init_state(model, x))(q)
    r = jax.jit(jax.vmap(lambda s: settle(model, s, max_steps=1500)))(states)
    assert np.asarray(r.state.ok).all() and np.asarray(r.settled).all()
    half_height = 0.1
    for qpos in np.asarray(r.state.qpos):
        for p in np.asarray(object_positions(model, jnp.asarray(qpos))):
            h, _ = hfield_height(model.hfield, model.hfield_origin, model.hfield_step, p[:2])
            # resting on the ground or on another brick, never sunk into the height field
            assert p[2] > float(h) + half_height - 0.02
