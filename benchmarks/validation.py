"""Benchmark: what the input checks cost on the jitted hot paths (`stream`; target < 2 %).

Each path is timed as the package ships it (the checks of `checks`: `equinox.error_if` on the
intrinsics, the pose, the depth scale, traced inside the compiled program) and with the checks
replaced by the identity before anything compiles: each arm in its own fresh process, the arms
alternating for `--rounds` rounds, the paths interleaved within a process
(`_machine.interleaved_median_times`), on the real TUM RGB-D frame; the median over rounds.
Times include the `block_until_ready` of the result, not compilation (a warm-up call each).

    python benchmarks/validation.py --json validation.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

import _machine

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--data-dir", type=Path,
                        default=ROOT.parent / "shared" / "data" / "pointclouds")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--rounds", type=int, default=3, help="processes an arm")
    parser.add_argument("--arm", choices=["checked", "unchecked"], default=None,
                        help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def paths(frame):
    """The hot paths, as fresh jitted functions of the module's Python code (so that a run
    after patching the checks compiles without them)."""
    import jax
    import jax.numpy as jnp

    import stream.reconstruction as R

    camera, depth, colour = frame.camera, jnp.asarray(frame.depth), jnp.asarray(frame.colour)
    T = jnp.asarray([[0.0, -1, 0, 0.5], [1, 0, 0, -0.2], [0, 0, 1, 1.1], [0, 0, 0, 1]])
    raw = {name: getattr(R, name).__wrapped__.__wrapped__
           for name in ("reconstruct", "reconstruct_world", "to_world", "depth_from_units")}
    cloud = R.reconstruct(camera, depth, colour)
    return {
        "reconstruct, mono (MC-PC)": (jax.jit(raw["reconstruct"]), (camera, depth, None)),
        "reconstruct, colour (C-PC)": (jax.jit(raw["reconstruct"]), (camera, depth, colour)),
        "reconstruct_world, colour": (jax.jit(raw["reconstruct_world"]), (camera, depth, colour)),
        "to_world": (jax.jit(raw["to_world"]), (cloud, T)),
        "depth_from_units": (jax.jit(raw["depth_from_units"]), (depth, jnp.asarray(1000.0))),
    }


def arm(args) -> dict:
    """One arm in this process: the median ms of each path, checks patched out or not."""
    import jax
    import jax.numpy as jnp

    import stream.reconstruction as R
    from stream import load_tum_frame, rescale_depth

    if args.arm == "unchecked":  # before anything compiles
        R.check_intrinsics = lambda K, dtype, **_: jnp.asarray(K, dtype)
        R.check_pose = lambda T, dtype, **_: jnp.asarray(T, dtype)
        R.check_positive = lambda x, what: x
    folder = args.data_dir / "open3d_testdata"
    frame = rescale_depth(load_tum_frame(folder / "TUM_color.png", folder / "TUM_depth.png"),
                          1000.0)
    calls = {name: (lambda f=f, a=a: jax.block_until_ready(f(*a)))
             for name, (f, a) in paths(frame).items()}
    times = _machine.interleaved_median_times(calls, args.repeats)
    return {name: 1e3 * t for name, t in times.items()}


def main(argv=None) -> int:
    args = parse_args(argv)
    _machine.use_platform(args.device)
    if args.arm is not None:
        print(json.dumps(arm(args)))
        return 0
    info = _machine.machine_info("stream", "checks.py", "benchmarks/validation.py")
    _machine.print_info(info)
    runs = {"checked": [], "unchecked": []}
    for _ in range(args.rounds):  # the arms alternate, one fresh process each
        for name in runs:
            out = subprocess.run(
                [sys.executable, __file__, "--arm", name, "--repeats", str(args.repeats),
                 "--device", args.device, "--data-dir", str(args.data_dir)],
                capture_output=True, text=True, check=True).stdout
            runs[name].append(json.loads(out.strip().splitlines()[-1]))
    rows = []
    for path in runs["checked"][0]:
        c = statistics.median(r[path] for r in runs["checked"])
        u = statistics.median(r[path] for r in runs["unchecked"])
        rows.append({"path": path, "checked_ms": c, "unchecked_ms": u,
                     "overhead_percent": 100 * (c / u - 1)})
        print(f"{path}: {c:.3f} ms checked, {u:.3f} ms unchecked, {100 * (c / u - 1):+.1f} %",
              flush=True)
    _machine.write_json(args.json, {"machine": info, "rows": rows, "runs": runs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
