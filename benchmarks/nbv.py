"""Benchmark: the NBV utility for 50 candidates x 1024 scenes, and one mapping cycle per batch.

1. **Utility.** Synthetic pile scenes on a 4 x 4 m ground grid at 0.1 m (1600 surface cells):
   a random elliptical pile, part of it unseen, eight known bricks; 50 candidates per scene
   (`pile_candidates`). Timed: `batched_utility` over the whole batch in one jitted call
   (default options: soft frustum, facing and 6-sample height-map occlusion per cell and
   candidate, 64 reach samples), against the peer measured in the same run: the same jitted
   single-scene utility called scene by scene from Python (extrapolated from `--peer-scenes`
   scenes). The GPU target is < 5 ms for the 1024-scene batch.
2. **One cycle.** A settled six-brick pile replicated over `--cycle-batch` scenes with different
   start poses; `nbv.episode.run_episodes` with one cycle minus with none (the initial
   observation) is the time of one cycle (plan, drive, observe, GPIS update, pick with MJX
   re-settling, observe, GPIS update, map view, metrics), for ours and, as the peer, for the
   OctoMap frontier baseline (per-scene pyoctomap on the host), both with the loop's default
   options (uncovered picks, detours, closer rings); `--thesis-loop` also times ours' cycle
   without them (`nbv.episode.thesis_loop`). The perceiver is the loop's default (the tag
   model, 480 x 640 perception frames) unless `--perceiver` names another (System 1 on the
   green class; the object-id oracle).

Times are medians of `--repeats` runs after a warm-up, with `block_until_ready`.

    python benchmarks/nbv.py --device cpu --quick --json out.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _machine
from _machine import median_time

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    parser.add_argument("--quick", action="store_true", help="small batches (CPU smoke run)")
    parser.add_argument("--scenes", type=int, default=1024, help="utility batch")
    parser.add_argument("--candidates", type=int, default=50)
    parser.add_argument("--peer-scenes", type=int, default=32)
    parser.add_argument("--cycle-batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-cycle", action="store_true", help="skip the cycle benchmark")
    parser.add_argument(
        "--thesis-loop",
        action="store_true",
        help="also time ours' cycle with the thesis' loop (no uncovered picks, detours or "
        "closer rings)",
    )
    parser.add_argument(
        "--perceiver",
        choices=["tag", "system1", "oracle"],
        default="tag",
        help="the loop's perceiver (default the loop's own, the tag model)",
    )
    parser.add_argument("--float64", action="store_true")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.quick:
        args.scenes, args.cycle_batch, args.peer_scenes, args.repeats = 64, 4, 8, 3
    return args


def machine_info():
    return _machine.machine_info("nbv", "benchmarks")


def synthetic_scenes(count, candidates, seed=0):
    """Views, candidates, poses, bricks and failure memories of `count` random pile scenes."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from nbv.candidates import CandidateSpec, pile_candidates
    from nbv.grid import GroundGrid, cell_centres
    from nbv.mapview import MapView
    from nbv.utility import BrickBelief, FailureMemory

    grid = GroundGrid.around([0.0, 0.0], 2.0, 0.1)
    xy = np.asarray(cell_centres(grid))
    rng = np.random.default_rng(seed)
    heights, variances, bricks, current = [], [], [], []
    for _ in range(count):
        a, b = rng.uniform(0.6, 1.1), rng.uniform(0.4, 0.9)
        angle = rng.uniform(0, np.pi)
        c, s = np.cos(angle), np.sin(angle)
        u, v = c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]
        h = np.clip(rng.uniform(0.3, 0.7) * (1 - (u / a) ** 2 - (v / b) ** 2), 0, None)
        d = rng.normal(size=2)
        unseen = (xy @ (d / np.linalg.norm(d))) > rng.uniform(0.0, 0.6)
        var = np.where(unseen, 1.0, 0.05 * rng.random(grid.shape))
        heights.append(np.where(unseen, 0.0, h))
        variances.append(var)
        on = np.argwhere(h > 0.1)
        pick = on[rng.integers(0, len(on), 8)]
        bricks.append(np.c_[xy[pick[:, 0], pick[:, 1]], h[pick[:, 0], pick[:, 1]]])
        t = rng.uniform(0, 2 * np.pi)
        current.append([2.0 * np.cos(t), 2.0 * np.sin(t), t + np.pi])
    spec = CandidateSpec(num_segments=candidates, ray_samples=64, max_radius=1.9)
    views = jax.vmap(lambda h, v: MapView.from_arrays(grid, h, v))(
        jnp.asarray(np.stack(heights)), jnp.asarray(np.stack(variances))
    )
    cands = jax.jit(jax.vmap(lambda h, k: pile_candidates(grid, h, k, spec=spec)))(
        views.height, views.known
    )
    belief = BrickBelief(jnp.asarray(np.stack(bricks)), jnp.ones((count, 8), bool))
    fails = jax.tree.map(lambda a: jnp.broadcast_to(a, (count, *a.shape)), FailureMemory.empty())
    return views, cands, jnp.asarray(np.asarray(current)), belief, fails


def bench_utility(args):
    import jax

    from nbv.utility import UtilitySpec, UtilityWeights, batched_utility, utility

    rows = []
    data = synthetic_scenes(args.scenes, args.candidates)
    data = jax.device_put(data)
    for label, spec in (
        ("default", UtilitySpec()),
        ("no occlusion", UtilitySpec(occlusion_steps=0)),
    ):
        batch = jax.jit(lambda *a, spec=spec: batched_utility(*a, UtilityWeights(), spec=spec))
        single = jax.jit(lambda *a, spec=spec: utility(*a, UtilityWeights(), spec=spec))
        start = time.perf_counter()
        jax.block_until_ready(batch(*data))
        first = time.perf_counter() - start
        t_batch = median_time(lambda b=batch: jax.block_until_ready(b(*data)), args.repeats)
        n_peer = min(args.peer_scenes, args.scenes)
        one = [jax.tree.map(lambda a, i=i: a[i], data) for i in range(n_peer)]
        jax.block_until_ready(single(*one[0]))

        def peer(single=single, one=one):
            for scene in one:
                jax.block_until_ready(single(*scene))

        t_peer = median_time(peer, max(1, args.repeats // 2)) * args.scenes / n_peer
        row = {
            "name": f"utility {label}",
            "scenes": args.scenes,
            "candidates": args.candidates,
            "cells": int(data[0].height.shape[-1] * data[0].height.shape[-2]),
            "first_call_s": first,
            "batched_ms": t_batch * 1e3,
            "per_scene_loop_ms": t_peer * 1e3,
            "speedup": t_peer / t_batch,
            "gpu_target_ms": 5.0,
        }
        print(
            f"{row['name']:24s} {args.scenes:>6d} x {args.candidates:<3d} "
            f"batched {row['batched_ms']:10.2f} ms   "
            f"per-scene loop {row['per_scene_loop_ms']:10.1f} ms   x{row['speedup']:.1f}   "
            f"(compile {first:.1f} s)",
            flush=True,
        )
        rows.append(row)
    return rows


def bench_cycle(args):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from nbv.candidates import CandidateSpec
    from nbv.episode import EpisodeSpec, Stages
    from nbv.grid import GroundGrid
    from nbv.perceivers import THESIS_CLASSES, System1Perceiver, TagPerceiver
    from scenes.bricks import GREEN
    from scenes.physics import init_state, settle
    from scenes.piles import build_piles, drop_qpos

    model, layouts = build_piles([([GREEN] * 6, (0.0, 0.0))])
    q = drop_qpos(jax.random.PRNGKey(0), model, layouts)
    sim = jax.jit(lambda s: settle(model, s, max_steps=1500).state)(init_state(model, q))
    n = args.cycle_batch
    sims = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *a.shape)), sim)
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    start = jnp.asarray(
        np.stack([-2.2 * np.cos(angles), -2.2 * np.sin(angles), angles], -1), sim.qpos.dtype
    )
    spec = EpisodeSpec(
        grid=GroundGrid.around([0.0, 0.0], 2.5, 0.1),
        candidates=CandidateSpec(num_segments=50, ray_samples=48, max_radius=2.0),
        cycles=1,
        pick_steps=300,
        perceiver={
            "tag": TagPerceiver(),
            "system1": System1Perceiver(classes=THESIS_CLASSES[:1]),
        }.get(args.perceiver),
    )
    stages = Stages(model, spec)
    rows = []
    # The OctoMap baseline maps each scene in sequence on the CPU, so its time grows linearly
    # with the batch: it runs on the first `peer_scenes` scenes and is compared per scene.
    for method, m in (("ours", n), ("frontier", min(n, args.peer_scenes))):
        sub = jax.tree.map(lambda a, m=m: a[:m], (sims, start))
        rows.append(cycle_row(f"cycle {method}", stages, *sub, method, args.repeats))
    rows[0]["vs_frontier_baseline_per_scene"] = rows[1]["cycle_per_scene_ms"] / max(
        rows[0]["cycle_per_scene_ms"], 1e-9
    )
    rows.append(stage_breakdown(stages, sims, start, args.repeats))
    if args.thesis_loop:
        rows += bench_thesis_loop(model, spec, sims, start, args)
    return rows


def cycle_row(name, stages, sims, start, method, repeats):
    """Time of one cycle of `method`: an episode of one cycle minus one of none."""
    import jax

    from nbv.episode import run_episodes

    def episode(cycles):
        jax.block_until_ready(run_episodes(stages, sims, start, method=method, cycles=cycles).state)

    t0 = time.perf_counter()
    episode(1)
    first = time.perf_counter() - t0
    reps = max(1, repeats // 2)
    t_one = median_time(lambda: episode(1), reps)
    t_none = median_time(lambda: episode(0), reps)
    m = int(start.shape[0])
    cycle = t_one - t_none
    row = {
        "name": name,
        "scenes": m,
        "first_call_s": first,
        "episode_1_cycle_s": t_one,
        "initial_observation_s": t_none,
        "cycle_s": cycle,
        "cycle_per_scene_ms": 1e3 * cycle / m,
    }
    print(
        f"{name:24s} {m:>6d} scenes   one cycle {cycle:8.2f} s "
        f"({row['cycle_per_scene_ms']:.1f} ms/scene)   (first call {first:.0f} s)",
        flush=True,
    )
    return row


def bench_thesis_loop(model, spec, sims, start, args):
    """Ours' cycle and stages with the thesis' loop: the three options switched off.

    With them the closer rings are built every cycle and chosen by a `where` (one shape for the
    batch), so their cost is paid whether or not a scene needs them; this row says how much.
    """
    from nbv.episode import Stages, thesis_loop

    stages = Stages(model, thesis_loop(spec))
    name = "cycle ours, thesis' loop"
    row = cycle_row(name, stages, sims, start, "ours", args.repeats)
    stage_row = stage_breakdown(stages, sims, start, args.repeats)
    stage_row["name"] = f"stages of {name}"
    return [row, stage_row]


def stage_breakdown(stages, sims, start, repeats):
    """Median time of each batched stage of ours' cycle (compiled by the runs before)."""
    import jax

    from nbv.episode import _empty_maps, init_agent
    from nbv.utility import UtilityWeights

    n = start.shape[0]
    model, spec = stages.model, stages.spec
    state = jax.vmap(lambda s, p: init_agent(model, s, p, spec))(sims, start)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    weights = jax.tree.map(lambda w: jax.numpy.broadcast_to(w, (n,)), UtilityWeights())
    maps = _empty_maps(spec, n, sims.qpos.dtype)
    frames = stages.observe(state.sim, state.pose, keys)
    maps = stages.update_map(maps, frames)
    view = stages.map_view(maps)
    truth = stages.true_height(state.sim)
    selection, cands, _ = stages.plan(view, state, weights)
    calls = {
        "true_height": lambda: stages.true_height(state.sim),
        "plan (candidates + utility + argmax)": lambda: stages.plan(view, state, weights),
        "drive": lambda: stages.drive(state, selection, cands, truth),
        "observe (render)": lambda: stages.observe(state.sim, state.pose, keys),
        "see bricks (perceiver: render + read + tracks)": lambda: stages.see(state, frames, keys),
        "GPIS update (fusion)": lambda: stages.update_map(maps, frames),
        "pick (MJX re-settle x2)": lambda: stages.pick(state, view),
        "map view (GPIS queries)": lambda: stages.map_view(maps),
    }
    row = {"name": "cycle stages (ours)", "scenes": int(n)}
    for name, call in calls.items():
        jax.block_until_ready(call())
        row[name + " ms"] = 1e3 * median_time(lambda c=call: jax.block_until_ready(c()), repeats)
        print(f"  {name:40s} {row[name + ' ms']:10.1f} ms", flush=True)
    return row


def main(argv=None):
    args = parse_args(argv)
    _machine.use_platform(args.device)
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    info = machine_info()
    _machine.print_info(info)
    print()
    rows = bench_utility(args)
    if not args.no_cycle:
        rows += bench_cycle(args)
    _machine.write_json(
        args.json,
        {"machine": info, "args": vars(args) | {"json": str(args.json)}, "results": rows},
    )
    return rows


if __name__ == "__main__":
    main()
