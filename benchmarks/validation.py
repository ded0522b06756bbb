"""Benchmark: what the input checks cost on the jitted hot paths (`stream`; target < 2 %).

The package's entry points check concrete calibration eagerly (numpy, before the compiled
program runs) and compile their program without checks; a caller's own `jit` gets the checks
inside its program (`equinox.error_if`). Three arms per path, in one process, the calls
interleaved (`_machine.interleaved_median_times`), on the real TUM RGB-D frame:

- **entry point**: the public function as a user calls it (eager checks + the program);
- **no checks**: the same compiled program called directly (`traced_checks=False`): the floor;
- **checks traced**: the program with the checks inside (`traced_checks=True`): what a
  caller's own `jit` pays.

Times include the `block_until_ready` of the result, not compilation (a warm-up call each).

    python benchmarks/validation.py --json validation.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import _machine

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--data-dir", type=Path,
                        default=ROOT.parent / "shared" / "data" / "pointclouds")
    parser.add_argument("--json", type=Path, default=None)
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    _machine.use_platform(args.device)
    import jax
    import jax.numpy as jnp

    import stream.reconstruction as R
    from stream import load_tum_frame, rescale_depth

    info = _machine.machine_info("stream", "checks.py", "benchmarks/validation.py")
    _machine.print_info(info)
    folder = args.data_dir / "open3d_testdata"
    frame = rescale_depth(load_tum_frame(folder / "TUM_color.png", folder / "TUM_depth.png"),
                          1000.0)
    camera, depth, colour = frame.camera, jnp.asarray(frame.depth), jnp.asarray(frame.colour)
    T = jnp.asarray([[0.0, -1, 0, 0.5], [1, 0, 0, -0.2], [0, 0, 1, 1.1], [0, 0, 0, 1]])
    cloud = R.reconstruct(camera, depth, colour)
    scale = jnp.asarray(1000.0)
    paths = {
        "reconstruct, mono (MC-PC)": (R.reconstruct, R._reconstruct_jit, (camera, depth, None)),
        "reconstruct, colour (C-PC)": (R.reconstruct, R._reconstruct_jit,
                                       (camera, depth, colour)),
        "reconstruct_world, colour": (R.reconstruct_world, R._reconstruct_world,
                                      (camera, depth, colour)),
        "to_world": (R.to_world, R._to_world_jit, (cloud, T)),
        "depth_from_units": (R.depth_from_units, R._depth_from_units, (depth, scale)),
    }
    calls = {}
    for name, (entry, core, a) in paths.items():
        # the floor first: the first call of a round pays for the last round's garbage
        calls[f"{name}|none"] = lambda f=core, a=a: jax.block_until_ready(f(*a, False))
        calls[f"{name}|entry"] = lambda f=entry, a=a: jax.block_until_ready(f(*a))
        calls[f"{name}|traced"] = lambda f=core, a=a: jax.block_until_ready(f(*a, True))
    times = _machine.interleaved_median_times(calls, args.repeats)
    rows = []
    for name in paths:
        e, n, t = (1e3 * times[f"{name}|{k}"] for k in ("entry", "none", "traced"))
        rows.append({"path": name, "entry_ms": e, "no_checks_ms": n, "traced_ms": t,
                     "entry_overhead_percent": 100 * (e / n - 1),
                     "traced_overhead_percent": 100 * (t / n - 1)})
        print(f"{name}: entry point {e:.3f} ms, no checks {n:.3f} ms ({100 * (e / n - 1):+.1f} "
              f"%), checks traced {t:.3f} ms ({100 * (t / n - 1):+.1f} %)", flush=True)
    _machine.write_json(args.json, {"machine": info, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
