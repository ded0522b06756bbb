"""Benchmark: GPIS map fusion per depth frame and queries of 10^6 points, against peers.

- **Fusion**: `gpis_jax.integrate` (one jitted call: back-projection, normals, noise, the
  free-space removal test, merging, refit of the touched clusters) of 640 x 480 frames of an
  analytic brick pile seen from an orbit of views, median time per frame after compilation.
  Peer in the same run: OctoMap (`pyoctomap` `insertPointCloud` with ray casting, leaf 0.03 m)
  on the same frames.
- **Queries**: `gpis_jax.query_map` of 10^6 points near the pile (signed distance, its gradient
  and normal, variance and the variance gradient). Peer in the same run: the exact GP
  (`gpis_jax.fit_classic` on the map's points, one dense Cholesky) -- its fit, and its queries
  timed on a subset and scaled to 10^6 (a dense GP costs O(n) per query for the mean and
  O(n^2) for the variance, n = 4 x points).

Targets (issue 3, on the GPU): fusion under 30 ms per frame, 10^6 queries under 10 ms.

    python benchmarks/gpis.py --device cpu [--quick] [--json out.json]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _machine

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    parser.add_argument("--quick", action="store_true", help="320x240 frames, 10^5 queries")
    parser.add_argument("--width", type=int, default=None)
    parser.add_argument("--height", type=int, default=None)
    parser.add_argument("--frames", type=int, default=6, help="views in the orbit")
    parser.add_argument("--queries", type=int, default=None)
    parser.add_argument("--exact-points", type=int, default=1500,
                        help="cap on the exact GP's training points (n = 4x this)")
    parser.add_argument("--exact-queries", type=int, default=2000)
    parser.add_argument("--float64", action="store_true", help="default: float32")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--chunks", type=int, nargs="+", default=[None],
                        help="query_map chunk sizes to time (the first is the headline; "
                        "default: query_map's own)")
    parser.add_argument("--refit-batch", type=int, default=128,
                        help="clusters refitted together (create_map's refit_batch)")
    parser.add_argument("--nearest-queries", type=int, default=10**5,
                        help="queries of nearest_surface against scipy's cKDTree")
    parser.add_argument("--no-octomap", action="store_true")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    return parser.parse_args(argv)


def machine_info():
    return _machine.machine_info("gpis_jax", "benchmarks")


def orbit(n, distance=0.8, height=0.5):
    import numpy as np

    from paper_figs._analytic_scenes import look_at

    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        poses.append(look_at((distance * np.cos(a), distance * np.sin(a), height),
                             (0.0, 0.0, 0.05)))
    return poses


def bench_fusion(args, dtype, width, height):
    import jax
    import numpy as np

    from gpis_jax import ClassicField, Matern32, create_map, integrate
    from paper_figs._analytic_scenes import box_pile, camera_rays, intrinsics, render_depth

    pile, _ = box_pile()
    K = intrinsics(width, height, 60.0)
    poses = orbit(args.frames)
    frames = [(render_depth(pile, K, (height, width), T), T) for T in poses]
    m = create_map(
        [-0.45, -0.45, -0.06], [0.45, 0.45, 0.22], kernel=Matern32(0.04), field=ClassicField(),
        cell=0.05, leaf_per_cell=4, max_points=32768, max_clusters=4096, cluster_points=24,
        refit_batch=args.refit_batch, query_block=128, dtype=dtype,
    )
    frames_dev = [(jax.device_put(np.asarray(d, dtype)), np.asarray(T, dtype)) for d, T in frames]
    start = time.perf_counter()
    m, stats = integrate(m, frames_dev[0][0], K, frames_dev[0][1])
    jax.block_until_ready(m.points)
    first = time.perf_counter() - start
    times_first_pass, times_steady = [], []
    for i, (d, T) in enumerate(frames_dev[1:] + frames_dev * max(1, args.repeats - 1)):
        start = time.perf_counter()
        m, stats = integrate(m, d, K, T)
        jax.block_until_ready(m.points)
        (times_first_pass if i < len(frames_dev) - 1 else times_steady).append(
            time.perf_counter() - start
        )
    ours = float(np.median(times_steady or times_first_pass))
    row = {
        "frame": f"{width}x{height}",
        "frames": len(frames),
        "first_call_s": first,
        "ours_new_surface_ms": 1e3 * float(np.median(times_first_pass)),
        "ours_steady_ms": 1e3 * ours,
        "map_points": int(stats.points),
        "map_clusters": int(stats.clusters),
        "cluster_overflow": int(m.cluster_overflow),
    }
    octomap = None
    if not args.no_octomap:
        from optional_extras import require

        try:
            octomap = require("pyoctomap")
        except ImportError as err:
            print(f"OctoMap peer skipped: {err}", flush=True)
    if octomap is not None:
        tree = octomap.OcTree(0.03)
        clouds = []
        for d, T in frames:
            o, rays = camera_rays(K, d.shape, T)
            clouds.append((np.ascontiguousarray((o + d[..., None] * rays)[d > 0]),
                           np.asarray(o, np.float64)))
        octo = []
        for points, origin in clouds * max(1, args.repeats - 1):
            start = time.perf_counter()
            tree.insertPointCloud(points, origin)
            octo.append(time.perf_counter() - start)
        row["octomap_ms"] = 1e3 * float(np.median(octo))
        row["speedup_vs_octomap"] = row["octomap_ms"] / row["ours_steady_ms"]
    row["memory"] = memory_row(m, tree if octomap is not None else None)
    print(
        f"fusion {row['frame']}: first call {first:.1f} s; new-surface frames "
        f"{row['ours_new_surface_ms']:.1f} ms, steady {row['ours_steady_ms']:.1f} ms"
        + (f"; OctoMap insertPointCloud {row['octomap_ms']:.1f} ms "
           f"(x{row['speedup_vs_octomap']:.2f})" if "octomap_ms" in row else "")
        + f"; {row['map_points']} points in {row['map_clusters']} clusters",
        flush=True,
    )
    return row, m


def memory_row(m, tree=None, res=0.01, near=0.01):
    """Bytes per m² of mapped surface, ours against OctoMap's `memoryUsage` on the same frames.

    The mapped surface is the area of our map's mesh (marching cubes of `query_map`'s distance
    on a `res` grid over the map's box) where a fused point lies within `near` of a triangle's
    centroid (the field's zero set away from the data is no mapped surface); both maps' bytes
    are divided by it. Ours is given three ways: as allocated (every fixed capacity), in
    use (per-point and per-cluster bytes times the points and clusters held, plus the dense
    voxel and cell grids, which grow with the box's volume, not the surface) and the dense
    grids alone.
    """
    import jax
    import numpy as np
    from scipy.spatial import cKDTree

    from gpis_jax import grid_points, marching_cubes, query_map
    from optional_extras import require

    o3d = require("open3d")
    lower = np.asarray(m.origin, np.float64)
    shape = tuple(int(s) for s in np.floor((np.asarray(m.upper) - lower) / res) + 1)
    upper = lower + res * (np.asarray(shape) - 1)
    x = np.asarray(grid_points(lower, upper, shape)).reshape(-1, 3)
    s = query_map(m, x.astype(m.dtype))
    mesh = marching_cubes(np.asarray(s.distance).reshape(shape), lower, upper)
    vertices, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    fused = np.asarray(m.points)[np.asarray(m.valid)]
    gap, _ = cKDTree(fused).query(vertices[faces].mean(axis=1))
    area = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces[gap <= near])
    ).get_surface_area()
    n, c = m.max_points, m.max_clusters
    per_point = sum(a.nbytes for a in (m.points, m.normals, m.noise, m.grad_noise, m.valid,
                                       m.virtual, m.voxel)) / n
    per_cluster = (sum(a.nbytes for a in jax.tree.leaves(m.clusters)) + m.slot_cell.nbytes) / c
    dense = m.voxel_index.nbytes + m.cluster_slot.nbytes + m.dirty.nbytes
    allocated = sum(a.nbytes for a in jax.tree.leaves(m) if hasattr(a, "nbytes"))
    in_use = per_point * int(m.num_points) + per_cluster * int(m.num_clusters) + dense
    row = {
        "mapped_area_m2": area,
        "ours_allocated_bytes_per_m2": allocated / area,
        "ours_in_use_bytes_per_m2": in_use / area,
        "ours_dense_grids_bytes_per_m2": dense / area,
        "ours_bytes_per_point": per_point,
        "ours_bytes_per_cluster": per_cluster,
    }
    if tree is not None:
        row["octomap_bytes_per_m2"] = tree.memoryUsage() / area
        row["octomap_leaves"] = int(tree.getNumLeafNodes())
    print(
        f"memory per m^2 of mapped surface ({area:.3f} m^2): ours allocated "
        f"{row['ours_allocated_bytes_per_m2'] / 1e6:.2f} MB, in use "
        f"{row['ours_in_use_bytes_per_m2'] / 1e6:.2f} MB (dense grids "
        f"{row['ours_dense_grids_bytes_per_m2'] / 1e6:.2f} MB; {per_point:.0f} B a point, "
        f"{per_cluster:.0f} B a cluster)"
        + (f"; OctoMap {row['octomap_bytes_per_m2'] / 1e6:.3f} MB" if tree is not None else ""),
        flush=True,
    )
    return row


def bench_queries(args, m, n_queries):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from gpis_jax import fit_classic, predict, query_map

    rng = np.random.default_rng(0)
    valid = np.asarray(m.valid)
    points = np.asarray(m.points)[valid]
    # Queries within 5 cm of the mapped surface (where a map is read), plus free space.
    near = points[rng.integers(0, len(points), n_queries)] + rng.normal(0, 0.02, (n_queries, 3))
    x = jax.device_put(jnp.asarray(near, m.dtype))
    start = time.perf_counter()
    out = query_map(m, x)
    jax.block_until_ready(out.distance)
    first = time.perf_counter() - start
    by_chunk = {}
    for chunk in args.chunks:
        out = query_map(m, x, chunk=chunk)  # compiles this chunk size
        jax.block_until_ready(out.distance)
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            out = query_map(m, x, chunk=chunk)
            jax.block_until_ready(out.distance)
            times.append(time.perf_counter() - start)
        by_chunk[chunk] = float(np.median(times))
        print(f"queries, chunk {chunk or 'default'}: {1e3 * by_chunk[chunk]:.1f} ms", flush=True)
    ours = by_chunk[args.chunks[0]]
    # Peer: the exact GP (dense Cholesky) on the map's points.
    k = min(len(points), args.exact_points)
    pick = rng.choice(len(points), k, replace=False)
    exact_fit = jax.jit(lambda p, n, s, g: fit_classic(m.kernel, p, n, s, normal_noise=g))
    args_fit = (points[pick], np.asarray(m.normals)[valid][pick],
                np.asarray(m.noise)[valid][pick], np.asarray(m.grad_noise)[valid][pick])
    args_fit = tuple(jnp.asarray(a, m.dtype) for a in args_fit)
    field = exact_fit(*args_fit)
    jax.block_until_ready(field.posterior.alpha)
    start = time.perf_counter()
    field = exact_fit(*args_fit)
    jax.block_until_ready(field.posterior.alpha)
    fit_s = time.perf_counter() - start
    sub = x[: args.exact_queries]
    exact_query = jax.jit(jax.vmap(predict, (None, 0)))
    jax.block_until_ready(exact_query(field.posterior, sub).mean)
    start = time.perf_counter()
    jax.block_until_ready(exact_query(field.posterior, sub).mean)
    exact_per_query = (time.perf_counter() - start) / len(sub)
    row = {
        "queries": n_queries,
        "first_call_s": first,
        "ours_ms": 1e3 * ours,
        "ours_per_1e6_ms": 1e3 * ours * 1e6 / n_queries,
        "ms_by_chunk": {str(c): 1e3 * t for c, t in by_chunk.items()},
        "exact_points": k,
        "exact_fit_s": fit_s,
        "exact_per_1e6_ms_scaled": 1e3 * exact_per_query * 1e6,
        "speedup_vs_exact": exact_per_query * n_queries / ours,
        "finite": bool(np.all(np.isfinite(np.asarray(out.distance)))),
    }
    print(
        f"queries: {n_queries} in {row['ours_ms']:.1f} ms ({row['ours_per_1e6_ms']:.1f} ms per "
        f"10^6; first call {first:.1f} s); exact GP on {k} points: fit {fit_s:.2f} s, "
        f"{row['exact_per_1e6_ms_scaled']:.0f} ms per 10^6 (x{row['speedup_vs_exact']:.1f})",
        flush=True,
    )
    return row


def bench_nearest(args, m, n_queries):
    """`gpis_jax.nearest_surface` (brute force over the point slots, in chunks) against scipy's
    `cKDTree` (built on the map's points, then queried) on the same queries near the pile;
    the distances are checked equal before timing. Both times include no transfer: the queries
    are device-resident for ours and numpy for the peer (the tree's build is timed apart)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from scipy.spatial import cKDTree

    from gpis_jax import nearest_surface

    rng = np.random.default_rng(1)
    valid = np.asarray(m.valid)
    points = np.asarray(m.points)[valid]
    near = points[rng.integers(0, len(points), n_queries)] + rng.normal(0, 0.05, (n_queries, 3))
    x = jax.device_put(jnp.asarray(near, m.dtype))
    run = jax.jit(lambda m, x: nearest_surface(m, x).distance)
    out = jax.block_until_ready(run(m, x))  # compiles
    start = time.perf_counter()
    tree = cKDTree(points.astype(np.float64))
    build = time.perf_counter() - start
    want, _ = tree.query(near)
    tol = 1e-5 if m.dtype == jnp.float32 else 1e-10
    np.testing.assert_allclose(np.abs(np.asarray(out, np.float64)), want, atol=tol, rtol=1e-4)
    ours, peer = [], []
    for _ in range(args.repeats):
        start = time.perf_counter()
        jax.block_until_ready(run(m, x))
        ours.append(time.perf_counter() - start)
        start = time.perf_counter()
        tree.query(near)
        peer.append(time.perf_counter() - start)
    row = {
        "queries": n_queries,
        "points": int(len(points)),
        "slots": int(m.max_points),
        "ours_ms": 1e3 * float(np.median(ours)),
        "ckdtree_query_ms": 1e3 * float(np.median(peer)),
        "ckdtree_build_ms": 1e3 * build,
    }
    print(
        f"nearest surface: {n_queries} queries over {row['points']} points ({row['slots']} "
        f"slots) in {row['ours_ms']:.1f} ms; scipy cKDTree {row['ckdtree_query_ms']:.1f} ms "
        f"(build {row['ckdtree_build_ms']:.1f} ms)",
        flush=True,
    )
    return row


def main(argv=None):
    args = parse_args(argv)
    _machine.use_platform(args.device)
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    dtype = jnp.float64 if args.float64 else jnp.float32
    width = args.width or (320 if args.quick else 640)
    height = args.height or (240 if args.quick else 480)
    n_queries = args.queries or (10**5 if args.quick else 10**6)
    info = machine_info()
    _machine.print_info(info)
    print(f"dtype: {jnp.dtype(dtype).name}\n")
    fusion, m = bench_fusion(args, dtype, width, height)
    queries = bench_queries(args, m, n_queries)
    nearest = bench_nearest(args, m, args.nearest_queries)
    results = {"machine": info, "dtype": jnp.dtype(dtype).name, "fusion": fusion,
               "queries": queries, "nearest": nearest}
    _machine.write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
