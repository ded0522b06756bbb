"""The mapping loop: deterministic for a fixed key, sharded == unsharded, all three methods."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbv import status
from nbv.episode import EpisodeSpec, run_episodes, thesis_loop
from nbv.grid import GroundGrid

sys.path.insert(0, str(Path(__file__).parent))
from episode_case import SCENES, build_case, records_to_numpy  # noqa: E402

HERE = Path(__file__).parent
# The keys a batch of all four scenes splits from the default key: each scene alone gets its
# own, so that its sensor noise (the tag perceiver's pose noise) is that of the batch.
KEYS = jax.random.split(jax.random.PRNGKey(0), SCENES)


def test_the_loop_options_are_on_by_default_and_thesis_loop_switches_them_off():
    spec = EpisodeSpec(grid=GroundGrid.around([0.0, 0.0], 1.0, 0.1), cycles=3)
    assert spec.pick_uncovered and spec.detours == (0.5, 1.0) and spec.close_in == (0.65, 0.5)
    thesis = thesis_loop(spec)
    assert not thesis.pick_uncovered and thesis.detours == () and thesis.close_in == ()
    assert thesis.cycles == 3 and thesis.grid is spec.grid  # the rest is kept


@pytest.fixture(scope="module")
def case():
    return build_case()


@pytest.fixture(scope="module")
def ours(case):
    """Ours on each scene alone (batches of one): the reference of the sharded run, where
    each of four devices holds one scene."""
    stages, sims, start = case
    runs = [
        records_to_numpy(
            run_episodes(
                stages,
                jax.tree.map(lambda a, i=i: a[i : i + 1], sims),
                start[i : i + 1],
                key=KEYS[i : i + 1],
                method="ours",
            ).records
        )
        for i in range(SCENES)
    ]
    return {k: np.concatenate([r[k] for r in runs], axis=1) for k in runs[0]}


def test_episode_is_deterministic_and_picks_the_flat_pile(case, ours):
    stages, sims, start = case
    again = run_episodes(
        stages, jax.tree.map(lambda a: a[:1], sims), start[:1], method="ours", key=KEYS[:1]
    )
    second = records_to_numpy(again.records)
    for name in second:
        np.testing.assert_array_equal(ours[name][:, :1], second[name], err_msg=name)
    r = ours
    assert r["bricks_percent"].shape == (2, SCENES)
    assert np.all(np.diff(r["bricks_percent"], axis=0) >= 0)
    assert np.all((r["coverage_percent"] >= 0) & (r["coverage_percent"] <= 100))
    assert np.all(np.diff(r["coverage_percent"], axis=0) >= -1e-9)  # cumulative
    assert np.all(np.isfinite(r["pose"])) and r["healthy"].all()
    assert np.all(r["status"] == status.OK) and np.all(r["nbv"] >= 0)
    # Both bricks of the flat pile are within reach of every side: two picks, no fall.
    assert r["picked"].all() and np.all(r["falls"] == 0)
    assert np.all(r["bricks_percent"][-1] == 100.0)
    assert sorted(r["brick"][:, 0].tolist()) == [0, 1]


def test_on_cycle_sees_every_cycle_and_changes_nothing(case, ours):
    """`run_episodes(on_cycle=stream.viewer.EpisodeRecorder)`: the records are those without
    it, and one snapshot a look holds what the robot has (its map, candidates, belief)."""
    from stream.viewer import EpisodeRecorder

    stages, sims, start = case
    recorder = EpisodeRecorder(stages, mesh_resolution=0.08)
    result = run_episodes(stages, jax.tree.map(lambda a: a[:1], sims), start[:1],
                          method="ours", key=KEYS[:1], on_cycle=recorder)
    for name, value in records_to_numpy(result.records).items():
        np.testing.assert_array_equal(value, ours[name][:, :1], err_msg=name)
    snaps, rec = recorder.snapshots, result.records
    assert [s.cycle for s in snaps] == [0, 1, 2]
    assert len(snaps[0].candidates) == 0 and snaps[0].chosen == -1  # the first look
    valid = np.asarray(result.candidates.valid)[0]
    assert len(snaps[-1].candidates) == valid.sum()
    nbv = int(np.asarray(rec.nbv)[-1, 0])
    assert snaps[-1].chosen == int(valid[:nbv].sum()) and valid[nbv]
    np.testing.assert_allclose(snaps[-1].utility, np.asarray(result.utility.total)[0][valid])
    for t, s in enumerate(snaps):
        assert len(s.path) == t + 1
        assert len(s.picked) == int(np.asarray(rec.picked)[:t, 0].sum())
        assert len(s.mesh_faces) > 0 and s.mesh_colours.shape == s.mesh_vertices.shape
        assert s.mesh_faces.max() < len(s.mesh_vertices)
        # the GPIS mesh lies on the flat pile and the ground: within the bricks' height
        assert s.mesh_vertices[:, 2].min() > -0.1 and s.mesh_vertices[:, 2].max() < 0.5
    np.testing.assert_allclose(snaps[-1].path[-1, :2], np.asarray(result.state.pose)[0, :2])
    np.testing.assert_allclose(snaps[-1].pose, np.asarray(result.state.pose)[0])
    # the believed bricks are the belief's (the robot's), not the simulator's
    assert len(snaps[-1].belief) == int(np.asarray(result.state.belief.valid)[0].sum())
    assert len(snaps[-1].picked) == 2  # both bricks, drawn where they were when picked
    with pytest.raises(ValueError, match="on_cycle"):
        run_episodes(stages, sims, start, scan=True, on_cycle=recorder)


def test_the_scanned_episode_is_the_stages_loop(case, ours):
    """`scan=True` (the cycle vmapped and scanned as one program) gives the loop's records."""
    stages, sims, start = case
    one = jax.tree.map(lambda a: a[:1], sims)
    result = run_episodes(
        stages, one, start[:1], method="ours", scan=True, record=True, key=KEYS[:1]
    )
    scanned = records_to_numpy(result.records)
    for name, value in scanned.items():
        expected = ours[name][:, :1]
        if value.dtype.kind == "f":
            np.testing.assert_allclose(value, expected, atol=1e-9, err_msg=name)
        else:
            np.testing.assert_array_equal(value, expected, err_msg=name)
    assert result.decisions.current.shape == (2, 1, 3)
    # The maps agree but in a few cells of the top surface (one program fuses differently:
    # 3 of 1024 cells in this test), which the records above did not feel.
    loop = run_episodes(stages, one, start[:1], method="ours", record=True, key=KEYS[:1])
    same = np.isclose(
        np.asarray(result.decisions.view.height), np.asarray(loop.decisions.view.height)
    )
    assert same.mean() > 0.99
    with pytest.raises(ValueError, match="pure mapper"):
        run_episodes(stages, one, start[:1], method="frontier", scan=True)


def test_baselines_run_on_the_same_stages(case, ours):
    stages, sims, start = case
    # One scene: the batch shape of the reference runs, whose compiled stages this reuses.
    sims, start = jax.tree.map(lambda a: a[1:2], sims), start[1:2]
    run = run_episodes(stages, sims, start, method="frontier")
    frontier = records_to_numpy(run.records)
    # The frontier baseline remembers where it looked from: the start, then each reached pose.
    visited = run.state.visited
    cycles = frontier["pose"].shape[0]
    np.testing.assert_array_equal(np.asarray(visited.count), cycles + 1)
    np.testing.assert_allclose(
        np.asarray(visited.position)[0, : cycles + 1],
        np.concatenate([start[:, :2], frontier["pose"][:, 0, :2]]),
        atol=1e-12,
    )
    rand = [
        records_to_numpy(
            run_episodes(stages, sims, start, method="random", key=jax.random.PRNGKey(7)).records
        )
        for _ in range(2)
    ]
    np.testing.assert_array_equal(rand[0]["nbv"], rand[1]["nbv"])  # fixed key, same views
    for r in (frontier, rand[0]):
        assert np.all((r["bricks_percent"] >= 0) & (r["bricks_percent"] <= 100))
        assert np.all(r["nbv"] >= 0)
        # The baselines never choose the view they stand at (`EpisodeSpec.min_move`).
        steps = np.linalg.norm(
            np.diff(np.concatenate([start[None, :, :2], r["pose"][..., :2]]), axis=0), axis=-1
        )
        assert np.all(steps > 0.3 - 1e-9)
    with pytest.raises(ValueError, match="method"):
        run_episodes(stages, sims, start, method="greedy")


SHARDED = """
import json, sys
import equinox as eqx
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
sys.path.insert(0, {here!r})
from episode_case import build_case, records_to_numpy
from nbv.episode import run_episodes
assert len(jax.devices()) == 4, jax.devices()
import re
stages, sims, start = build_case()
sharding = NamedSharding(Mesh(np.array(jax.devices()), ("scenes",)), PartitionSpec("scenes"))
per_shard = stages.sharded(sharding)
collectives = {{}}
def counting(name, f):
    def call(*args):
        if name not in collectives:  # the compiled, partitioned program of the first call
            text = f.lower(*args).compile().as_text()
            collectives[name] = len(re.findall(
                r"(all-gather|all-reduce|all-to-all|collective-permute|reduce-scatter)", text))
        return f(*args)
    return call
for name in per_shard.names:
    setattr(per_shard, name, counting(name, getattr(per_shard, name)))
result = run_episodes(stages, sims, start, method="ours", sharding=sharding)
spread = len(result.state.pose.sharding.device_set)
records = {{k: v.tolist() for k, v in records_to_numpy(result.records).items()}}
print(json.dumps({{"devices": spread, "records": records, "collectives": collectives}}))
"""


def test_sharded_batch_matches_unsharded(ours, tmp_path):
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    out = subprocess.run(
        [sys.executable, "-c", SHARDED.format(here=str(HERE))],
        capture_output=True,
        text=True,
        env=env,
        cwd=HERE.parents[1],
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["devices"] == 4
    # each device runs its own scenes: no stage is gathered over the batch
    assert result["collectives"] and not any(result["collectives"].values()), result["collectives"]
    expected = ours
    for name, value in result["records"].items():
        value = np.asarray(value)
        if value.dtype.kind == "f":
            np.testing.assert_allclose(value, expected[name], rtol=1e-9, atol=1e-9, err_msg=name)
        else:
            np.testing.assert_array_equal(value, expected[name], err_msg=name)


def test_a_pick_takes_the_brick_out_of_the_map(case):
    """After a pick the map holds no point in the picked brick's box, where it was grasped."""
    from nbv.episode import _empty_maps, init_agent
    from nbv.gpis_adapter import in_object_box
    from nbv.utility import UtilityWeights, footprints
    from scenes.physics import object_positions

    stages, sims, start = case
    spec, model = stages.spec, stages.model
    sims, start = jax.tree.map(lambda a: a[:1], sims), start[:1]  # the reference batch shape
    state = jax.vmap(lambda s, p: init_agent(model, s, p, spec))(sims, start)
    maps = _empty_maps(spec, 1, start.dtype)
    keys = jax.random.split(jax.random.PRNGKey(3), 1)
    frames = stages.observe(state.sim, state.pose, keys)
    maps = stages.update_map(maps, frames)
    state = stages.see(state, frames, keys)
    # Bricks read (the tags) are believed with their footprints (the cover test's input), near
    # their true poses (the tag model's 1 cm noise) and at their true sizes.
    seen = np.asarray(state.belief.valid[0])
    assert seen.any()
    true = np.asarray(object_positions(model, state.sim.qpos[0]))
    believed = np.asarray(state.belief.position[0])[seen]
    gap = np.linalg.norm(believed[:, None] - true[None], axis=-1).min(1)
    assert gap.max() < 0.05, gap
    half, radius = footprints(state.belief.rotation[0], state.belief.extents[0])
    np.testing.assert_allclose(np.asarray(state.belief.half_axis[0])[seen], np.asarray(half)[seen])
    np.testing.assert_allclose(np.asarray(state.belief.radius[0])[seen], np.asarray(radius)[seen])
    weights = jax.tree.map(lambda w: jnp.full((1,), w, start.dtype), UtilityWeights())
    selection, cands, _ = stages.plan(stages.map_view(maps), state, weights)
    state, _ = stages.drive(state, selection, cands, stages.true_height(state.sim))
    outcome = stages.pick(state, stages.map_view(maps))
    assert state.belief.half_axis is not None and outcome.state.belief.half_axis is not None
    assert bool(outcome.success[0])
    b = int(outcome.brick[0])
    # the box that leaves the map is the lifted brick as believed: near its true pose
    assert np.linalg.norm(np.asarray(outcome.box.centre[0]) - true[b]) < 0.05
    np.testing.assert_allclose(np.asarray(outcome.box.extents[0]), np.asarray(model.extents)[b])
    assert float(outcome.grasp.offset[0]) < 0.05
    box = jax.tree.map(lambda a: a[0], outcome.box)
    one = jax.tree.map(lambda a: a[0], maps)

    def in_box(m):
        return np.asarray(in_object_box(m.points, *box, spec.forget_margin) & m.valid)

    assert in_box(one).sum() > 0  # the camera had seen the brick
    forgotten = stages.forget(maps, outcome.box, outcome.success)
    after = jax.tree.map(lambda a: a[0], forgotten)
    assert in_box(after).sum() == 0
    np.testing.assert_array_equal(np.asarray(after.valid), np.asarray(one.valid & ~in_box(one)))
    kept = stages.forget(maps, outcome.box, jnp.zeros(1, bool))
    np.testing.assert_array_equal(np.asarray(kept.valid), np.asarray(maps.valid))
