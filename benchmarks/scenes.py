"""Benchmark: settle batches of 20-brick piles with MJX against MuJoCo C, and render them.

For a batch of B piles (Fig. 4.4's one-pile world: 8 green, 7 blue, 5 orange bricks, dropped
from keys 0..B-1) it times, after a compile that is timed apart:

1. MJX: `jax.vmap(scenes.settle)` under `jax.jit` until every pile rests (a `lax.while_loop`,
   50-step windows, `--max-steps` cap): the time to a settled batch and scene-steps per second
   (B times the steps the loop ran, since a vmapped loop runs until its last scene stops);
2. MuJoCo C (`scenes.settle_mujoco`, threaded rollouts), the same initial states, the peer
   for CPU data generation, and the agreement of the two on settled-pile statistics;
3. one pick (the top brick of each pile) with its control run, vmapped;
4. rendering a `--height` x `--width` depth/segmentation frame per pile (vmapped over the batch),
   against MuJoCo C's `mj_multiRay` on the same rays (one thread, one pile at a time), with the
   share of pixels whose depths agree to 1 mm reported.

    python benchmarks/scenes.py --device cpu --batch 16 --json out.json
    python benchmarks/scenes.py --device gpu --batch 256          # target: settled < 30 s
    python benchmarks/scenes.py --device gpu --batch 1024 --shard   # over every GPU of the host
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import _machine

ROOT = Path(__file__).resolve().parents[1]
# This script's own folder comes first on sys.path and holds a "scenes.py" (this file), which
# would shadow the package: put the repository there instead.
sys.path[0] = str(ROOT)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    parser.add_argument(
        "--batch",
        type=int,
        nargs="*",
        default=None,
        help="batch sizes (default 16 on cpu, 256 on gpu)",
    )
    parser.add_argument("--max-steps", type=int, default=2000)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument(
        "--render-batch",
        type=int,
        default=None,
        help="scenes rendered at once (default: the settle batch, at most 64)",
    )
    parser.add_argument("--pick-steps", type=int, default=500, help="re-settle steps per pick")
    parser.add_argument(
        "--quick", action="store_true", help="B = 4, 600-step cap, 100-step pick, 120 x 160"
    )
    parser.add_argument("--no-mujoco-c", action="store_true", help="skip the MuJoCo C peer")
    parser.add_argument("--x64", action="store_true", help="float64 (default float32)")
    parser.add_argument(
        "--shard",
        action="store_true",
        help="shard the batch over all devices with jax.sharding (B divisible by their count)",
    )
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    return parser.parse_args(argv)


def machine_info():
    import mujoco

    return _machine.machine_info("scenes", "benchmarks", mujoco=mujoco.__version__)


def timed(fn, *args):
    import jax

    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start


def shard_batch(tree, model):
    """Shard the leading (scene) axis of `tree` over all devices, replicate `model` on them."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(jax.devices(), ("scenes",))
    split = NamedSharding(mesh, PartitionSpec("scenes"))
    copy = NamedSharding(mesh, PartitionSpec())
    put = jax.tree.map(lambda x: jax.device_put(x, split), tree)
    return put, jax.tree.map(lambda x: jax.device_put(x, copy), model)


def bench_settle(scenario, batch, max_steps, with_c, shard=False):
    import functools

    import jax
    import numpy as np

    from scenes import drop_qpos, init_state, pile_statistics, settle, settle_mujoco

    model = scenario.model
    keys = jax.random.split(jax.random.key(0), batch)
    qpos = jax.vmap(lambda k: drop_qpos(k, model, scenario.piles))(keys)
    states = jax.vmap(lambda q: init_state(model, q))(qpos)
    if shard:
        states, model = shard_batch(states, model)
    run = jax.jit(jax.vmap(functools.partial(settle, max_steps=max_steps), in_axes=(None, 0)))
    start = time.perf_counter()
    compiled = run.lower(model, states).compile()
    compile_s = time.perf_counter() - start
    result, settle_s = timed(compiled, model, states)
    steps = np.asarray(result.steps)
    ok = np.asarray(result.state.ok)
    row = {
        "batch": batch,
        "bricks": model.n_objects,
        "compile_s": compile_s,
        "mjx_settle_s": settle_s,
        "mjx_loop_steps": int(steps.max()),
        "mjx_scene_steps_per_s": batch * int(steps.max()) / settle_s,
        "mjx_settled": float(np.mean(np.asarray(result.settled))),
        "mjx_ok": float(ok.mean()),
        "mjx_median_steps": float(np.median(steps)),
        "mjx_stats": pile_statistics(model, np.asarray(result.state.qpos), ok),
    }
    if with_c:
        start = time.perf_counter()
        c = settle_mujoco(model, np.asarray(qpos, float), max_steps=max_steps)
        c_s = time.perf_counter() - start
        row.update(
            c_settle_s=c_s,
            c_scene_steps_per_s=float(c.steps.sum()) / c_s,
            c_settled=float(c.settled.mean()),
            c_ok=float(c.ok.mean()),
            c_median_steps=float(np.median(c.steps)),
            c_stats=pile_statistics(model, c.qpos, c.ok),
            mjx_over_c_time=settle_s / c_s,
        )
    return row, result, model


def bench_pick(model, states, steps):
    import functools

    import jax
    import jax.numpy as jnp
    import numpy as np

    from scenes import object_positions, pick

    z = jax.vmap(lambda q: object_positions(model, q)[:, 2])(states.qpos)
    top = jnp.argmax(z, axis=1)
    run = jax.jit(jax.vmap(functools.partial(pick, steps=steps), in_axes=(None, 0, 0)))
    start = time.perf_counter()
    compiled = run.lower(model, states, top).compile()
    compile_s = time.perf_counter() - start
    out, pick_s = timed(compiled, model, states, top)
    return {
        "pick_compile_s": compile_s,
        "pick_s": pick_s,
        "pick_falls_mean": float(np.mean(np.asarray(out.falls))),
        "pick_ok": float(np.mean(np.asarray(out.ok))),
    }


def bench_render(model, qpos, height, width, render_batch):
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    from scenes import look_at, mj_model, pixel_rays, realsense_d435, render

    cam = realsense_d435(
        height=height, width=width, T_world_cam=look_at((3.0, -2.5, 2.0), (0.0, 0.0, 0.4))
    )
    qpos = jnp.asarray(qpos[:render_batch])
    run = jax.jit(jax.vmap(render, in_axes=(None, 0, None)))
    start = time.perf_counter()
    compiled = run.lower(model, qpos, cam).compile()
    compile_s = time.perf_counter() - start
    frames, render_s = timed(compiled, model, qpos, cam)
    # peer: MuJoCo C's mj_multiRay, one pile at a time, on unit directions
    m = mj_model(model)
    d = mujoco.MjData(m)
    origin, dirs = (np.asarray(a, float) for a in pixel_rays(cam))
    norm = np.linalg.norm(dirs, axis=-1)
    unit = (dirs / norm[..., None]).reshape(-1)
    n = height * width
    geom, dist = np.zeros(n, np.int32), np.zeros(n)
    c_total, agree, compared = 0.0, 0, 0
    for b in range(len(qpos)):
        d.qpos[:] = np.asarray(qpos[b])
        mujoco.mj_kinematics(m, d)
        start = time.perf_counter()
        mujoco.mj_multiRay(m, d, origin, unit, None, 1, -1, geom, dist, None, n, 100.0)
        c_total += time.perf_counter() - start
        depth_c = np.where(geom >= 0, dist / norm.reshape(-1), 0.0).reshape(height, width)
        ours = np.asarray(frames.depth[b])
        both = (geom.reshape(height, width) >= 0) & np.asarray(frames.valid[b])
        # float32 rays against float64 ones: pixels on a silhouette may hit different geoms
        agree += int((np.abs(ours - depth_c)[both] < 1e-3).sum())
        compared += int(both.sum())
    return {
        "render_batch": len(qpos),
        "render_compile_s": compile_s,
        "render_s": render_s,
        "frames_per_s": len(qpos) / render_s,
        "mrays_per_s": len(qpos) * n / render_s / 1e6,
        "c_multiray_s": c_total,
        "render_over_c_time": render_s / c_total,
        "depth_within_1mm_of_c": agree / max(compared, 1),
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.device == "cpu":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    if args.device == "gpu" and jax.default_backend() != "gpu":
        print(f"asked for a GPU, jax has {jax.devices()}", file=sys.stderr)
        return 2
    from scenes import fig4_4_scenario

    batches = args.batch or ([256] if args.device == "gpu" else [16])
    max_steps, height, width = args.max_steps, args.height, args.width
    if args.quick:
        batches, max_steps, height, width = [4], min(max_steps, 600), 120, 160
        args.pick_steps = min(args.pick_steps, 100)
    info = machine_info()
    print(json.dumps(info, indent=1), flush=True)
    scenario = fig4_4_scenario(1)
    results = []
    for batch in batches:
        row, settled, model = bench_settle(
            scenario, batch, max_steps, not args.no_mujoco_c, shard=args.shard
        )
        row.update(bench_pick(model, settled.state, args.pick_steps))
        render_batch = args.render_batch or min(batch, 64)
        row.update(bench_render(model, settled.state.qpos, height, width, render_batch))
        row.update(
            height=height,
            width=width,
            max_steps=max_steps,
            pick_steps=args.pick_steps,
            devices=len(jax.devices()) if args.shard else 1,
        )
        results.append(row)
        print(json.dumps(row, indent=1), flush=True)
        print(
            f"B={batch}: MJX settled {row['mjx_settled']:.0%} in {row['mjx_settle_s']:.1f} s "
            f"({row['mjx_scene_steps_per_s']:.0f} scene-steps/s, compile {row['compile_s']:.0f} s)"
            + (
                f"; MuJoCo C {row['c_settle_s']:.1f} s ({row['c_scene_steps_per_s']:.0f}/s), "
                f"MJX/C time {row['mjx_over_c_time']:.1f}x"
                if "c_settle_s" in row
                else ""
            )
            + f"; render {row['frames_per_s']:.1f} frames/s ({height}x{width}), "
            f"{row['render_over_c_time']:.1f}x mj_multiRay's time; pick {row['pick_s']:.1f} s",
            flush=True,
        )
    _machine.write_json(args.json, {"machine": info, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
