"""The machine, device and commit a benchmark ran on (every benchmark prints and records it),
and the median wall time every benchmark reports."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from paper_figs._timing import median_seconds, wall_times  # noqa: F401 (re-exported)

ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    try:
        return subprocess.run(
            ["git", "-C", str(ROOT), *args], capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        return ""


def machine_info(*paths: str, **extra) -> dict:
    """Platform, CPU, load, Python, jax and its devices, and the commit.

    The commit is marked "(with uncommitted changes)" when any of `paths` (the whole tree when
    none is given) differs from it. `extra` entries are appended (e.g. `mujoco=...`).
    """
    import jax

    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    if _git("status", "--porcelain", "--", *paths):
        commit += " (with uncommitted changes)"
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": load,
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "jax_devices": [str(d) for d in jax.devices()],
        "dtype": "float64" if jax.config.jax_enable_x64 else "float32",
        "git_commit": commit,
        **extra,
    }


def median_time(fn, repeats: int, *, warmup: bool = False) -> float:
    """`paper_figs._timing.median_seconds`, by default without the warm-up call (most
    benchmarks warm up themselves, to report the first call)."""
    return median_seconds(fn, repeats, warmup=warmup)


def interleaved_median_times(fns: dict, repeats: int) -> dict:
    """Median seconds of each callable of `fns`, the calls interleaved (one of each, in turn,
    `repeats` rounds, after one warm-up round): on a shared machine whose speed drifts within
    minutes, each ratio then compares calls made moments apart."""
    import time

    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: sorted(t)[len(t) // 2] for name, t in times.items()}


def use_platform(device: str) -> None:
    """Run JAX on `device` ("cpu" or "gpu": CUDA) and import the packages from the checkout
    (this folder holds scripts named like them, which would shadow them). Call before jax."""
    os.environ["JAX_PLATFORMS"] = "cpu" if device == "cpu" else "cuda"
    sys.path.insert(0, str(ROOT))


def print_info(info: dict) -> None:
    for key, value in info.items():
        print(f"{key}: {value}")


def write_json(path: Path | None, payload) -> None:
    """`payload` as indented JSON at `path` (its folder made), if a path is given."""
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(payload, indent=2))
