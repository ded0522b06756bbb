"""Benchmark: settling brick piles and NBV episodes with the batch sharded over 1, 2, 4, 8 devices.

One code path for every device count: the batch axis of the inputs is placed with a
`NamedSharding` over a 1-D mesh of the first `d` devices and the same jitted function runs
(GSPMD partitions it; there is no hand-written communication).

1. **Settle.** The Fig. 4.4 pile (20 bricks) dropped with a different key per scene and settled
   with `scenes.settle` (MJX, `max_steps`), vmapped over the batch.
2. **NBV episode.** A settled six-brick pile replicated over the batch with different start
   poses; `nbv.episode.run_episodes` (method "ours", one cycle: plan, drive, observe, GPIS
   update, pick with MJX re-settling, map view, metrics) with `sharding=`.

Weak scaling: a fixed batch per device (`--per-device`, `--episode-per-device`), reported as
scenes per second per device. Strong scaling: a fixed total batch (`--total`,
`--episode-total`), reported as time and speed-up over one device. With `--check`, the sharded
results on the most devices are compared with unsharded runs on one device (same inputs): with
each shard's scenes run as a batch of their own, and with the whole batch at once. In float32
XLA may round differently for another batch size, and a falling pile or a flipped argmax makes
that a large difference, so the results must be bit-identical to one of the two (else the exit
status is 1); both maximum differences are printed.

On a CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=8` gives eight host devices that
share the cores: the check is meaningful there, the timings are not.

    XLA_FLAGS=--xla_force_host_platform_device_count=8 \\
        python benchmarks/scaling.py --device cpu --quick --check
    python benchmarks/scaling.py --device gpu --devices 1 2 4 8 --check --json scaling.json
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

import _machine
from _machine import median_time

# This script's folder holds "scenes.py" and "nbv.py" benchmarks that would shadow the packages.
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8],
                        help="device counts (those above the host's count are skipped)")
    parser.add_argument("--per-device", type=int, default=128, help="settle scenes per device")
    parser.add_argument("--total", type=int, default=256, help="settle scenes in all (strong)")
    parser.add_argument("--episode-per-device", type=int, default=64)
    parser.add_argument("--episode-total", type=int, default=256)
    parser.add_argument("--max-steps", type=int, default=2000)
    parser.add_argument("--pick-steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--check", action="store_true",
                        help="compare the sharded runs on the most devices with unsharded ones")
    parser.add_argument("--no-episodes", action="store_true")
    parser.add_argument("--check-only", action="store_true", help="no timings, only --check")
    parser.add_argument("--quick", action="store_true", help="tiny batches (CPU smoke run)")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)
    if args.quick:
        args.per_device, args.total, args.max_steps = 2, 8, 300
        args.episode_per_device, args.episode_total, args.pick_steps = 1, 8, 40
        args.repeats = 1
    return args




def batch_sharding(count):
    """Sharding of a leading batch axis over the first `count` devices."""
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:count]), ("scenes",))
    return NamedSharding(mesh, PartitionSpec("scenes"))


class SettleCase:
    """The Fig. 4.4 pile, dropped with one key per scene, settled in one jitted call."""

    def __init__(self, max_steps):
        import jax

        from scenes import fig4_4_scenario, settle

        self.scenario = fig4_4_scenario(1)
        self.run = jax.jit(
            jax.vmap(functools.partial(settle, max_steps=max_steps), in_axes=(None, 0))
        )

    def states(self, batch):
        import jax

        from scenes import drop_qpos, init_state

        model, piles = self.scenario.model, self.scenario.piles
        keys = jax.random.split(jax.random.key(0), batch)
        qpos = jax.vmap(lambda k: drop_qpos(k, model, piles))(keys)
        return jax.vmap(lambda q: init_state(model, q))(qpos)

    def __call__(self, states, sharding=None):
        import jax
        from jax.sharding import NamedSharding, PartitionSpec

        model = self.scenario.model
        if sharding is not None:
            states = jax.device_put(states, sharding)
            # the model is an argument, so it must live on the same devices: replicated
            model = jax.device_put(model, NamedSharding(sharding.mesh, PartitionSpec()))
        return jax.block_until_ready(self.run(model, states))


class EpisodeCase:
    """A settled six-brick pile replicated over the batch, one start pose per scene."""

    def __init__(self, pick_steps):
        import jax

        from nbv.candidates import CandidateSpec
        from nbv.episode import EpisodeSpec, Stages
        from nbv.grid import GroundGrid
        from scenes.bricks import GREEN
        from scenes.physics import init_state, settle
        from scenes.piles import build_piles, drop_qpos

        model, layouts = build_piles([([GREEN] * 6, (0.0, 0.0))])
        q = drop_qpos(jax.random.PRNGKey(0), model, layouts)
        self.sim = jax.jit(lambda s: settle(model, s, max_steps=1500).state)(init_state(model, q))
        spec = EpisodeSpec(
            grid=GroundGrid.around([0.0, 0.0], 2.5, 0.1),
            candidates=CandidateSpec(num_segments=50, ray_samples=48, max_radius=2.0),
            cycles=1,
            pick_steps=pick_steps,
        )
        self.stages = Stages(model, spec)

    def inputs(self, batch):
        import jax
        import jax.numpy as jnp
        import numpy as np

        sims = jax.tree.map(lambda a: jnp.broadcast_to(a, (batch, *a.shape)), self.sim)
        angles = np.linspace(0, 2 * np.pi, batch, endpoint=False)
        start = np.stack([-2.2 * np.cos(angles), -2.2 * np.sin(angles), angles], -1)
        # one key per scene, so a scene's noise does not depend on the batch it runs in
        keys = jax.random.split(jax.random.PRNGKey(1), batch)
        return sims, jnp.asarray(start, self.sim.qpos.dtype), keys

    def __call__(self, inputs, sharding=None):
        import jax

        from nbv.episode import run_episodes

        sims, start, keys = inputs
        result = run_episodes(
            self.stages, sims, start, method="ours", key=keys, cycles=1, sharding=sharding
        )
        return jax.block_until_ready(result)


def time_case(case, inputs, count, repeats):
    """Warm-up (compile) time, median time and the result of `case` on `count` devices."""
    sharding = batch_sharding(count)
    start = time.perf_counter()
    out = case(inputs, sharding)
    first = time.perf_counter() - start
    return first, median_time(lambda: case(inputs, sharding), repeats), out


def spread(tree):
    import jax

    return len(jax.tree.leaves(tree)[0].sharding.device_set)


def scaling_rows(name, case, make_inputs, counts, per_device, total, repeats):
    rows = []
    for mode, batch_of in (("weak", lambda d: per_device * d), ("strong", lambda d: total)):
        base = None
        for d in counts:
            batch = batch_of(d)
            if batch % d:
                print(f"{name} {mode}: batch {batch} not divisible by {d}, skipped")
                continue
            first, t, out = time_case(case, make_inputs(batch), d, repeats)
            base = base or (t, batch)
            row = {
                "case": name,
                "mode": mode,
                "devices": d,
                "devices_used": spread(out),
                "batch": batch,
                "first_call_s": first,
                "time_s": t,
                "scenes_per_s": batch / t,
                "scenes_per_s_per_device": batch / t / d,
                # weak: ideal 1.0 (same time per device); strong: ideal d
                "efficiency" if mode == "weak" else "speedup": base[0] / t,
            }
            rows.append(row)
            figure = (
                f"efficiency {row['efficiency']:.2f}" if mode == "weak"
                else f"speed-up {row['speedup']:.2f}x"
            )
            print(
                f"{name:8s} {mode:6s} {d} device(s) batch {batch:5d}: {t:8.3f} s "
                f"({row['scenes_per_s_per_device']:8.1f} scenes/s/device, {figure}; "
                f"first call {first:.1f} s)",
                flush=True,
            )
    return rows


def max_difference(a, b):
    """Largest absolute difference over the float leaves, and whether every leaf is equal."""
    import jax
    import numpy as np

    worst, equal = 0.0, True
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        equal &= bool(np.array_equal(x, y, equal_nan=x.dtype.kind == "f"))
        if x.dtype.kind == "f" and x.size:
            worst = max(worst, float(np.nanmax(np.abs(x - y))))
    return worst, equal


def _concat(trees):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda *a: jnp.concatenate(a), *trees)


def _compare(name, count, batch, sharded, full, per_shard):
    """Sharded results against the unsharded run of the whole batch and of each shard's
    scenes as a batch of its own (the same shapes per device)."""
    diff_full, same_full = max_difference(sharded, full)
    diff_shards, same_shards = max_difference(sharded, per_shard)
    row = {"case": name, "devices": count, "batch": batch,
           "identical_to_shard_batches": same_shards, "max_abs_difference_shards": diff_shards,
           "identical_to_full_batch": same_full, "max_abs_difference_full": diff_full}
    print(f"check {name:8s} {count} device(s), batch {batch}: identical to unsharded runs of "
          f"each shard's scenes: {same_shards} (max |diff| {diff_shards:.3g}); to the unsharded "
          f"whole batch: {same_full} (max |diff| {diff_full:.3g})", flush=True)
    return row


def check_rows(settle_case, episode_case, count, args):
    """Sharded over `count` devices against unsharded runs on the default device.

    XLA may round differently for different batch sizes (it vectorises over the batch), and
    dropping bricks is chaotic, so the whole-batch comparison can differ by far more than
    rounding; runs of the same per-device shapes must be bit-identical.
    """
    import jax

    rows = []
    batch, per = args.per_device * count, args.per_device
    states = settle_case.states(batch)
    shards = [jax.tree.map(lambda a, i=i: a[i * per:(i + 1) * per], states) for i in range(count)]
    rows.append(_compare(
        "settle", count, batch,
        settle_case(states, batch_sharding(count)).state.qpos,
        settle_case(states).state.qpos,
        _concat([settle_case(s).state.qpos for s in shards]),
    ))
    if episode_case is not None:
        batch, per = args.episode_per_device * count, args.episode_per_device
        inputs = episode_case.inputs(batch)
        shards = [jax.tree.map(lambda a, i=i: a[i * per:(i + 1) * per], inputs)
                  for i in range(count)]
        rows.append(_compare(
            "episode", count, batch,
            episode_case(inputs, batch_sharding(count)).records,
            episode_case(inputs).records,
            _concat([episode_case(s).records for s in shards]),
        ))
    return rows


def main(argv=None) -> int:
    args = parse_args(argv)
    os.environ["JAX_PLATFORMS"] = "cpu" if args.device == "cpu" else "cuda"
    import jax

    if args.device == "gpu" and jax.default_backend() != "gpu":
        print(f"asked for a GPU, jax has {jax.devices()}", file=sys.stderr)
        return 2
    available = len(jax.devices())
    counts = [d for d in args.devices if d <= available]
    skipped = [d for d in args.devices if d > available]
    info = _machine.machine_info(device_counts=counts, device_counts_skipped=skipped)
    print(json.dumps(info, indent=1), flush=True)

    settle_case = SettleCase(args.max_steps)
    episode_case = None if args.no_episodes else EpisodeCase(args.pick_steps)
    rows = []
    if not args.check_only:
        rows += scaling_rows("settle", settle_case, settle_case.states, counts,
                             args.per_device, args.total, args.repeats)
    if episode_case is not None and not args.check_only:
        rows += scaling_rows("episode", episode_case, episode_case.inputs, counts,
                             args.episode_per_device, args.episode_total, args.repeats)
    args.check = args.check or args.check_only
    checks = check_rows(settle_case, episode_case, max(counts), args) if args.check else []
    _machine.write_json(args.json, {"machine": info, "rows": rows, "checks": checks})
    same = [c["identical_to_shard_batches"] or c["identical_to_full_batch"] for c in checks]
    return 0 if all(same) else 1


if __name__ == "__main__":
    sys.exit(main())
