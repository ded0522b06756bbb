"""Settling a batch sharded over several devices (4 host devices, in a subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

SHARDED = """
import json
import jax
jax.config.update("jax_numpy_rank_promotion", "raise")
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from scenes import GREEN, PileLayout, brick_model, drop_qpos, init_state, settle

assert len(jax.devices()) == 4, jax.devices()
model = brick_model([GREEN] * 3)
layout = (PileLayout((0, 1, 2), (0.0, 0.0)),)
keys = jax.random.split(jax.random.key(0), 8)
states = jax.vmap(lambda k: init_state(model, drop_qpos(k, model, layout)))(keys)
run = jax.jit(jax.vmap(lambda m, s: settle(m, s, max_steps=300), in_axes=(None, 0)))
mesh = Mesh(np.array(jax.devices()), ("scenes",))
split, copy = NamedSharding(mesh, PartitionSpec("scenes")), NamedSharding(mesh, PartitionSpec())
sharded = run(jax.device_put(model, copy), jax.device_put(states, split))
# The reference: each device's two scenes settled unsharded as a batch of their own (XLA may
# round differently for another batch size, and falling bricks amplify rounding).
shards = [run(model, jax.tree.map(lambda a, i=i: a[2 * i:2 * i + 2], states)) for i in range(4)]
plain = jax.tree.map(lambda *a: jnp.concatenate(a), *shards)
same = lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b)))
print(json.dumps({
    "devices": len(sharded.state.qpos.sharding.device_set),
    "qpos_equal": same(sharded.state.qpos, plain.state.qpos),
    "steps_equal": same(sharded.steps, plain.steps),
    "ok_equal": same(sharded.state.ok, plain.state.ok),
    "finite": bool(np.isfinite(np.asarray(sharded.state.qpos)).all()),
}))
"""


@pytest.mark.slow
def test_sharded_settle_is_bit_identical_to_unsharded_runs_of_each_shard():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    out = subprocess.run(
        [sys.executable, "-c", SHARDED], capture_output=True, text=True, env=env, cwd=ROOT,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result == {
        "devices": 4, "qpos_equal": True, "steps_equal": True, "ok_equal": True, "finite": True
    }
