"""Benchmark: vectorised frontier detection against scipy.ndimage, on shared and synthetic maps.

For every shared map and for synthetic map-like grids (rooms with doors, clutter, explored by
sensor discs along random walks, with sensor speckle) it times, as the median of `--repeats`
runs after a warm-up and with `block_until_ready`, `detect_frontiers` (frontier mask and groups
with their statistics, default options: side free, 8-neighbourhood, 8-connectivity) and, in the
same run on the host CPU, `scipy.ndimage` (`binary_dilation` of the unknown cells, then `label`),
and prints the ratio. It also times one vmapped call on a batch of small grids. Results are
checked against scipy before they are timed.

    python benchmarks/frontiers_vectorised.py --device cpu --sizes 4000 8000 --json out.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _machine
from _machine import median_time

ROOT = Path(__file__).resolve().parents[1]
SHARED_MAPS = ROOT.parent / "shared" / "data" / "maps"
MAP_YAMLS = [
    "turtlebot3_world",
    "fr079_0.05",
    "intel_lab_0.05",
    "willow-full-0.05",
    "freiburg_campus_0.05",
]
MAP_IMAGES = ["radish_gondsm/intel", "radish_gondsm/aces", "radish_gondsm/csail"]


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    parser.add_argument("--sizes", type=int, nargs="*", default=[4000, 8000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=1024, help="grids in the vmapped batch")
    parser.add_argument("--batch-side", type=int, default=256, help="side of each batch grid")
    parser.add_argument("--maps-dir", type=Path, default=SHARED_MAPS)
    parser.add_argument("--no-maps", action="store_true", help="skip the shared maps")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument(
        "--no-jit", action="store_true", help="skip timing detect_frontiers inside jax.jit"
    )
    return parser.parse_args(argv)


def synthetic_map(shape, seed=0, room=250, explored=0.5, radius=60, speckle=5e-4):
    """A map-like int8 grid: rooms, doors and clutter, partly explored by sensor discs."""
    import numpy as np

    rng = np.random.default_rng(seed)
    h, w = shape
    occupied = np.zeros(shape, bool)
    for axis in (0, 1):
        n, m = shape[axis], shape[1 - axis]
        for p in np.arange(room, n, room) + rng.integers(-room // 4, room // 4 + 1):
            line = np.ones(m, bool)
            for door in rng.integers(0, m, size=max(1, 2 * m // room)):
                line[door : door + rng.integers(8, 20)] = False
            p = int(np.clip(p, 0, n - 2))
            if axis == 0:
                occupied[p : p + 2, :] |= line
            else:
                occupied[:, p : p + 2] |= line[:, None]
    for _ in range(h * w // 4000):
        y, x = rng.integers(0, h), rng.integers(0, w)
        occupied[y : y + rng.integers(2, 10), x : x + rng.integers(2, 10)] = True
    seen = np.zeros(shape, bool)
    yy, xx = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    disc = yy**2 + xx**2 <= radius**2
    cy, cx, count = rng.integers(0, h), rng.integers(0, w), 0
    while count < 100 or count % 200 or seen.mean() < explored:
        count += 1
        if rng.random() < 0.05:
            cy, cx = rng.integers(0, h), rng.integers(0, w)
        cy = int(np.clip(cy + rng.integers(-90, 91), 0, h - 1))
        cx = int(np.clip(cx + rng.integers(-90, 91), 0, w - 1))
        y0, y1, x0, x1 = (
            max(cy - radius, 0),
            min(cy + radius + 1, h),
            max(cx - radius, 0),
            min(cx + radius + 1, w),
        )
        seen[y0:y1, x0:x1] |= disc[
            y0 - cy + radius : y1 - cy + radius, x0 - cx + radius : x1 - cx + radius
        ]
    seen &= rng.random(shape) > speckle
    cells = np.full(shape, -1, np.int8)
    cells[seen] = 0
    cells[seen & occupied] = 100
    return cells


def robot_cell(cells):
    """The free cell nearest to the grid's centre (the centre if none is free)."""
    import numpy as np

    free = np.argwhere(cells == 0)
    centre = np.asarray(cells.shape) // 2
    if len(free) == 0:
        return centre
    return free[np.argmin(((free - centre) ** 2).sum(1))]


def machine_info():
    return _machine.machine_info("frontiers", "benchmarks")




def scipy_frontiers(cells):
    import numpy as np
    import scipy.ndimage as ndi

    box = np.ones((3,) * cells.ndim, bool)
    mask = (cells == 0) & ndi.binary_dilation(cells == -1, box)
    return ndi.label(mask, box)


def bench_grid(name, cells, repeats, with_jit=True):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from frontiers.vectorised import detect_frontiers

    robot = robot_cell(cells)
    device_cells = jax.device_put(jnp.asarray(cells))
    jax.block_until_ready(device_cells)

    def ours():
        return jax.block_until_ready(detect_frontiers(device_cells, robot))

    start = time.perf_counter()
    groups = ours()
    first_call = time.perf_counter() - start
    labels, count = scipy_frontiers(cells)
    same = int(groups.count) == count and np.array_equal(np.asarray(groups.labels), labels - 1)
    t_ours = median_time(ours, repeats)
    t_scipy = median_time(lambda: scipy_frontiers(cells), repeats)
    t_jit = float("nan")
    if with_jit:  # one jitted program, robot traced (on accelerators this is what eager runs)
        jitted = jax.jit(lambda c, r: detect_frontiers(c, r))
        device_robot = jnp.asarray(robot, jnp.int32)
        jax.block_until_ready(jitted(device_cells, device_robot))
        t_jit = median_time(
            lambda: jax.block_until_ready(jitted(device_cells, device_robot)), repeats
        )
    row = {
        "name": name,
        "shape": list(cells.shape),
        "frontier_cells": int((labels > 0).sum()),
        "groups": int(count),
        "matches_scipy": bool(same),
        "first_call_s": first_call,
        "ours_ms": t_ours * 1e3,
        "ours_in_jit_ms": t_jit * 1e3,
        "scipy_ms": t_scipy * 1e3,
        "speedup": t_scipy / t_ours,
    }
    print(
        f"{name:24s} {'x'.join(map(str, cells.shape)):>11s} {row['frontier_cells']:>9d} "
        f"{count:>7d} {t_ours * 1e3:>10.2f} {t_jit * 1e3:>10.2f} {t_scipy * 1e3:>10.2f} "
        f"{row['speedup']:>8.1f}x {'ok' if same else 'MISMATCH'}",
        flush=True,
    )
    return row


def bench_batch(batch, side, repeats):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from frontiers.vectorised import detect_frontiers

    rng = np.random.default_rng(1)
    big = synthetic_map((2048, 2048), seed=1)
    corners = rng.integers(0, 2048 - side, size=(batch, 2))
    grids = np.stack([big[y : y + side, x : x + side] for y, x in corners])
    robots = np.stack([robot_cell(g) for g in grids]).astype(np.int32)
    run = jax.jit(jax.vmap(lambda c, r: detect_frontiers(c, r)))
    device_grids, device_robots = jax.device_put((jnp.asarray(grids), jnp.asarray(robots)))

    def ours():
        return jax.block_until_ready(run(device_grids, device_robots))

    start = time.perf_counter()
    groups = ours()
    first_call = time.perf_counter() - start
    counts = np.asarray(groups.count)
    same = all(int(counts[i]) == scipy_frontiers(grids[i])[1] for i in range(0, batch, 64))
    t_ours = median_time(ours, repeats)
    t_scipy = median_time(lambda: [scipy_frontiers(g) for g in grids], max(1, repeats // 2))
    row = {
        "name": f"batch {batch}x{side}x{side}",
        "shape": [batch, side, side],
        "groups": int(counts.sum()),
        "matches_scipy": bool(same),
        "first_call_s": first_call,
        "ours_ms": t_ours * 1e3,
        "scipy_ms": t_scipy * 1e3,
        "speedup": t_scipy / t_ours,
    }
    print(
        f"{row['name']:24s} {'':>11s} {'':>9s} {row['groups']:>7d} {t_ours * 1e3:>10.2f} "
        f"{'':>10s} {t_scipy * 1e3:>10.2f} {row['speedup']:>8.1f}x "
        f"{'ok' if same else 'MISMATCH'}",
        flush=True,
    )
    return row


def main(argv=None):
    args = parse_args(argv)
    _machine.use_platform(args.device)
    import numpy as np

    from frontiers.grid import load_map_image, load_map_yaml

    info = machine_info()
    _machine.print_info(info)
    print(
        f"\n{'grid':24s} {'shape':>11s} {'frontier':>9s} {'groups':>7s} {'ours ms':>10s} "
        f"{'in jit ms':>10s} {'scipy ms':>10s} {'speedup':>9s}"
    )
    rows = []
    if not args.no_maps:
        for name in MAP_YAMLS:
            path = args.maps_dir / f"{name}.yaml"
            if path.exists():
                cells = np.asarray(load_map_yaml(path).cells)
                rows.append(bench_grid(name, cells, args.repeats, not args.no_jit))
            else:
                print(f"{name}: not found at {path}, skipped")
        for name in MAP_IMAGES:
            path = args.maps_dir / f"{name}.pgm"
            if path.exists():
                cells = np.asarray(load_map_image(path).cells)
                rows.append(bench_grid(name, cells, args.repeats, not args.no_jit))
            else:
                print(f"{name}: not found at {path}, skipped")
    for size in args.sizes:
        cells = synthetic_map((size, size), seed=size)
        rows.append(bench_grid(f"synthetic {size}", cells, args.repeats, not args.no_jit))
    if args.batch:
        rows.append(bench_batch(args.batch, args.batch_side, args.repeats))
    _machine.write_json(args.json, {"machine": info, "results": rows})
    return rows


if __name__ == "__main__":
    main()
