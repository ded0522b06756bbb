"""Benchmark: `pose`'s Systems 1 and 2 against the Open3D pipelines users would pick instead.

- **System 2** on 640 x 480 frames (the real mOSD scans, 307 200 pixels): distance filter,
  voxel grid (1 cm), RANSAC plane, Algorithm 1, Euclidean clusters, PCA boxes; against Open3D's
  `voxel_down_sample` + `segment_plane` + `cluster_dbscan(eps, 1)` + `get_oriented_bounding_box`
  on the same points (Open3D gets the finite points only; ours takes the organised frame).
- **System 1** on PCL's region-growing tutorial cloud (108 104 points, millimetres): voxel grid
  (20 mm), normals and curvature (radius 60 mm), 30-NN lists (within 60 mm), region growing
  (3 degrees, curvature 1.0, min 50), PCA per surface, rectangle test and scores; against
  Open3D's voxel grid and covariances (hybrid 60 mm / 30) with numpy eigenvectors, scipy's
  k-d tree for the 30-NN lists, the numba region-growing reference and numpy PCA.
- **Region growing alone** on the full tutorial cloud with PCL's tutorial parameters:
  the vectorised JAX form against the numba reference (same inputs; labels checked equal).

Times are medians of `--repeats` runs after a warm-up (compilation excluded), with
`block_until_ready`; "in jit" is the same work called from inside a caller's `jax.jit`. System
2's pipelines and Open3D's are timed interleaved (one call of each in turn), so each ratio
compares calls made moments apart on a machine whose speed drifts.

    python benchmarks/pose.py --device cpu --json out.json
    python benchmarks/pose.py --device gpu --data-dir .devdata/pointclouds
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _machine

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "pointclouds"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    p.add_argument("--quick", action="store_true", help="fewer repeats and scans")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--data-dir", type=Path, default=SHARED)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--skip-open3d", action="store_true", help="no Open3D peer (GPU machines without open3d)"
    )
    return p.parse_args(argv)


def machine_info():
    return _machine.machine_info("pose", "benchmarks/pose.py")


def median_time(fn, repeats):
    return _machine.median_time(fn, repeats, warmup=True)


def open3d_system2(points, leaf=0.01, threshold=0.01, tolerance=0.02, min_size=50):
    import numpy as np
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    v = pc.voxel_down_sample(leaf)
    _, inl = v.segment_plane(threshold, 3, 1000)
    rest = v.select_by_index(inl, invert=True)
    labels = np.asarray(rest.cluster_dbscan(tolerance, 1))
    boxes = []
    for c in range(labels.max() + 1):
        idx = np.flatnonzero(labels == c)
        if len(idx) >= min_size:
            boxes.append(rest.select_by_index(idx).get_oriented_bounding_box())
    return boxes


def bench_system2(args, repeats):
    import dataclasses

    import jax
    import numpy as np

    from paper_figs.system2_mosd import CONFIG as cfg  # the setting whose accuracy is reported
    from pose import load_pcd, system2
    from pose.io import read_pcd

    rows = []
    names = ("learn0", "test0") if args.quick else ("learn0", "learn5", "learn17", "test0")
    jitted = jax.jit(lambda k, c: system2(k, c, cfg))
    # the same pipeline with PCA boxes (Open3D's oriented boxes are PCA boxes too)
    pca_cfg = dataclasses.replace(cfg, box="pca")
    for name in names:
        path = args.data_dir / "pcl_data" / "mOSD" / f"{name}.pcd"
        cloud = jax.device_put(load_pcd(path))
        key = jax.random.key(0)
        det = jax.block_until_ready(system2(key, cloud, cfg))
        arms = {
            "ours": lambda: jax.block_until_ready(system2(key, cloud, cfg)),  # noqa: B023
            "in_jit": lambda: jax.block_until_ready(jitted(key, cloud)),  # noqa: B023
            "pca": lambda: jax.block_until_ready(system2(key, cloud, pca_cfg)),  # noqa: B023
        }
        if not args.skip_open3d:
            pts = read_pcd(path).points
            pts = pts[np.isfinite(pts).all(1)].astype(np.float64)
            boxes = open3d_system2(pts)
            arms["open3d"] = lambda: open3d_system2(pts)  # noqa: B023
        t = _machine.interleaved_median_times(arms, repeats)
        row = {
            "case": f"System 2, mOSD {name}",
            "points": int(cloud.capacity),
            "clusters": int(det.count),
            "ours_ms": 1e3 * t["ours"],
            "in_jit_ms": 1e3 * t["in_jit"],
        }
        pca_row = {"case": f"System 2 (PCA boxes), mOSD {name}", "ours_ms": 1e3 * t["pca"]}
        if "open3d" in t:
            row["open3d_clusters"] = len(boxes)
            row["open3d_ms"] = pca_row["open3d_ms"] = 1e3 * t["open3d"]
            row["ratio"] = row["open3d_ms"] / row["ours_ms"]
            pca_row["ratio"] = row["open3d_ms"] / pca_row["ours_ms"]
        rows += [row, pca_row]
        print_row(row)
        print_row(pca_row)
    return rows


def bench_system2_stages(args, repeats):
    """System 2's stages one at a time on each scan (ours jitted per stage, inputs on the
    device, outputs left there), next to Open3D's stages of `open3d_system2`; and the whole
    pipeline with PCA boxes, to separate the box fit from the rest."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np
    import open3d as o3d

    from paper_figs.system2_mosd import CONFIG as cfg
    from pose import load_pcd, system2
    from pose.cloud import select
    from pose.clustering import euclidean_clusters
    from pose.filters import distance_filter
    from pose.io import read_pcd
    from pose.ransac import ransac_plane
    from pose.system2 import camera_side
    from pose.voxel import voxel_downsample

    pca_cfg = dataclasses.replace(cfg, box="pca") if hasattr(cfg, "box") else cfg
    names = ("learn0", "test0") if args.quick else ("learn0", "learn5", "learn17", "test0")
    f_vox = jax.jit(
        lambda c: (
            voxel_downsample(
                distance_filter(c, cfg.max_distance), cfg.leaf, capacity=cfg.capacity
            ).cloud
        )
    )
    f_plane = jax.jit(
        lambda k, c: ransac_plane(
            k,
            c,
            cfg.ransac_threshold,
            max_iterations=cfg.ransac_iterations,
            probability=cfg.probability,
        )
    )

    def side_clusters(c, plane):
        camera = jnp.zeros(3, c.points.dtype)
        above = c.valid & ~plane.inliers & camera_side(c.points, plane.coefficients, camera)
        objects = select(c, above & plane.success)
        return euclidean_clusters(
            objects,
            cfg.cluster_tolerance,
            min_size=cfg.min_cluster_size,
            max_size=cfg.max_cluster_size,
            max_clusters=cfg.max_clusters,
            max_neighbours=cfg.max_neighbours,
            max_candidates=cfg.max_candidates,
            slots=cfg.cluster_slots,
        )

    f_cl = jax.jit(side_clusters)
    rows = []
    for name in names:
        path = args.data_dir / "pcl_data" / "mOSD" / f"{name}.pcd"
        cloud = jax.device_put(load_pcd(path))
        key = jax.random.key(0)
        pts = read_pcd(path).points
        pts = pts[np.isfinite(pts).all(1)].astype(np.float64)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        v = pc.voxel_down_sample(cfg.leaf)
        _, inl = v.segment_plane(cfg.ransac_threshold, 3, 1000)
        rest = v.select_by_index(inl, invert=True)
        lab = np.asarray(rest.cluster_dbscan(cfg.cluster_tolerance, 1))
        o3d_kept = sum((lab == c).sum() >= cfg.min_cluster_size for c in range(lab.max() + 1))

        def obbs(rest=rest, lab=lab):
            for c in range(lab.max() + 1):
                idx = np.flatnonzero(lab == c)
                if len(idx) >= cfg.min_cluster_size:
                    rest.select_by_index(idx).get_oriented_bounding_box()

        vox = jax.block_until_ready(f_vox(cloud))
        plane = jax.block_until_ready(f_plane(key, vox))
        cl = jax.block_until_ready(f_cl(vox, plane))
        det = jax.block_until_ready(system2(key, cloud, pca_cfg))
        stages = [
            (
                "distance filter + voxel grid",
                lambda: jax.block_until_ready(f_vox(cloud)),  # noqa: B023
                lambda: pc.voxel_down_sample(cfg.leaf),  # noqa: B023
                f"{int(vox.valid.sum())} / {len(v.points)} voxels",
            ),
            (
                "RANSAC plane",
                lambda: jax.block_until_ready(f_plane(key, vox)),  # noqa: B023
                lambda: v.segment_plane(cfg.ransac_threshold, 3, 1000),  # noqa: B023
                f"{int(plane.n_inliers)} / {len(inl)} inliers",
            ),
            (
                "camera side + clusters",
                lambda: jax.block_until_ready(f_cl(vox, plane)),  # noqa: B023
                lambda: v.select_by_index(inl, invert=True).cluster_dbscan(  # noqa: B023
                    cfg.cluster_tolerance, 1
                ),
                f"{int(cl.count)} / {o3d_kept} clusters of >= {cfg.min_cluster_size} points",
            ),
            ("boxes", None, obbs, "Open3D get_oriented_bounding_box per cluster"),
            (
                "whole pipeline, PCA boxes",
                lambda: jax.block_until_ready(system2(key, cloud, pca_cfg)),  # noqa: B023
                lambda: open3d_system2(pts),  # noqa: B023
                f"{int(det.count)} boxes",
            ),
        ]
        for stage, ours, peer, note in stages:
            row = {"case": f"System 2 {name}: {stage}", "note": note}
            if ours is not None:
                row["ours_ms"] = 1e3 * median_time(ours, repeats)
            row["open3d_ms"] = 1e3 * median_time(peer, repeats)
            if ours is not None:
                row["ratio"] = row["open3d_ms"] / row["ours_ms"]
            print_row(row)
            rows.append(row)
    return rows


def system1_tutorial_config():
    import numpy as np

    from pose import System1Config

    return System1Config(
        leaf=20.0,
        z_limit=1e9,
        normal_radius=60.0,
        neighbour_radius=60.0,
        smoothness=float(np.deg2rad(3.0)),
        curvature_threshold=1.0,
        min_surface_points=50,
        dims=(600.0, 400.0, 200.0),
        d0=300.0,
        d_scale=3000.0,
        capacity=40960,
        max_candidates=256,
        max_segments=128,
        max_iterations=64,
    )


def peer_system1(points, leaf=20.0, radius=60.0, k=30):
    """Open3D voxel grid and covariances, numpy eigenvectors, scipy 30-NN, numba region
    growing, numpy PCA per surface."""
    import numpy as np
    import open3d as o3d
    from scipy.spatial import cKDTree

    from pose.region_growing import region_growing_reference

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    v = pc.voxel_down_sample(leaf)
    v.estimate_covariances(o3d.geometry.KDTreeSearchParamHybrid(radius, k))
    cov = np.asarray(v.covariances)
    lam, vec = np.linalg.eigh(cov)
    normals = vec[:, :, 0]
    curvature = lam[:, 0] / np.maximum(lam.sum(1), 1e-30)
    p = np.asarray(v.points)
    d, nbr = cKDTree(p).query(p, k, distance_upper_bound=radius, workers=-1)
    nbr = np.where(np.isfinite(d), nbr, -1)
    labels = region_growing_reference(
        nbr,
        normals,
        curvature,
        smoothness=np.deg2rad(3.0),
        curvature_threshold=1.0,
        min_size=50,
        n_neighbours=k,
    )
    frames = []
    for c in range(labels.max() + 1):
        q = p[labels == c]
        frames.append(np.linalg.eigh(np.cov(q.T)))
    return labels, frames


def bench_system1(args, repeats):
    import jax
    import numpy as np

    from pose import detect_surfaces, load_pcd
    from pose.io import read_pcd

    path = args.data_dir / "pcl_data" / "tutorials" / "region_growing_tutorial.pcd"
    cloud = jax.device_put(load_pcd(path))
    cfg = system1_tutorial_config()
    frame = jax.block_until_ready(detect_surfaces(cloud, cfg))
    jitted = jax.jit(lambda c: detect_surfaces(c, cfg))
    t_ours = median_time(lambda: jax.block_until_ready(detect_surfaces(cloud, cfg)), repeats)
    t_jit = median_time(lambda: jax.block_until_ready(jitted(cloud)), repeats)
    row = {
        "case": "System 1, PCL region-growing scene",
        "points": int(cloud.capacity),
        "voxels": int(frame.cloud.valid.sum()),
        "surfaces": int(frame.segments.count),
        "overflow": bool(frame.cloud.overflow),
        "ours_ms": 1e3 * t_ours,
        "in_jit_ms": 1e3 * t_jit,
    }
    if not args.skip_open3d:
        pts = read_pcd(path).points.astype(np.float64)
        labels, _ = peer_system1(pts)
        row["peer_surfaces"] = int(labels.max() + 1)
        row["open3d_ms"] = 1e3 * median_time(lambda: peer_system1(pts), repeats)
        row["ratio"] = row["open3d_ms"] / row["ours_ms"]
    print_row(row)
    return [row]


def bench_system1_front_end(args, repeats):
    """System 1's front end (Table 5.3's stages) one stage at a time, each peer on the same
    input as ours (our previous stage's output), results checked before timing.

    Ours: the stage alone under `jax.jit`, inputs already on the device, outputs left there
    (`block_until_ready`; no host-device transfer). Peers: inputs already in their library's
    containers (the Open3D `PointCloud`, numpy arrays), outputs left there.
    """
    import jax
    import numpy as np
    import open3d as o3d
    from scipy.spatial import cKDTree

    from pose import load_pcd
    from pose.neighbours import knn
    from pose.normals import estimate_normals
    from pose.region_growing import region_growing, region_growing_reference
    from pose.voxel import voxel_downsample

    cfg = system1_tutorial_config()
    path = args.data_dir / "pcl_data" / "tutorials" / "region_growing_tutorial.pcd"
    cloud = jax.device_put(load_pcd(path))
    host = np.asarray(cloud.points)[np.asarray(cloud.valid)].astype(np.float64)
    rows = []

    def row(stage, t_ours, t_peer, peer, check, **extra):
        r = {
            "case": f"System 1 front end: {stage}",
            "ours_ms": 1e3 * t_ours,
            "open3d_ms": 1e3 * t_peer,
            "ratio": t_peer / t_ours,
            "peer": peer,
            "check": check,
            **extra,
        }
        print_row(r)
        rows.append(r)

    # 1. voxel grid (PCL's grid, as System 1 uses) against Open3D's voxel_down_sample
    f_vox = jax.jit(lambda c: voxel_downsample(c, cfg.leaf, capacity=cfg.capacity).cloud)
    vox = jax.block_until_ready(f_vox(cloud))
    n = int(vox.valid.sum())  # valid slots come first
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(host))
    o3d_vox = pc.voxel_down_sample(cfg.leaf)
    keys = np.floor(host.astype(np.float32) * np.float32(1 / np.float32(cfg.leaf)))
    n_unique = len(np.unique(keys, axis=0))
    row(
        "voxel grid (20 mm)",
        median_time(lambda: jax.block_until_ready(f_vox(cloud)), repeats),
        median_time(lambda: pc.voxel_down_sample(cfg.leaf), repeats),
        "open3d voxel_down_sample",
        f"ours {n} voxels = numpy unique {n_unique} (PCL's grid); Open3D's grid (origin "
        f"min - leaf/2) {len(o3d_vox.points)}",
        points=int(cloud.capacity),
    )

    # 2. normals and curvature, all neighbours within the radius, on our voxel cloud
    f_nrm = jax.jit(
        lambda c: estimate_normals(c, cfg.normal_radius, max_candidates=cfg.max_candidates)
    )
    nrm = jax.block_until_ready(f_nrm(vox))
    vp = np.asarray(vox.points)[:n].astype(np.float64)
    pv = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(vp))
    radius = o3d.geometry.KDTreeSearchParamRadius(cfg.normal_radius)

    def o3d_normals_curvature():
        pv.estimate_covariances(radius)
        lam, vec = np.linalg.eigh(np.asarray(pv.covariances))
        return vec[:, :, 0], lam[:, 0] / np.maximum(lam.sum(1), 1e-30)

    n_o3d, c_o3d = o3d_normals_curvature()
    ok = np.asarray(nrm.valid)[:n]
    dots = np.abs(np.sum(np.asarray(nrm.normals)[:n][ok] * n_o3d[ok], axis=1))
    dcurv = np.abs(np.asarray(nrm.curvature)[:n][ok] - c_o3d[ok])
    t_ours = median_time(lambda: jax.block_until_ready(f_nrm(vox)), repeats)
    row(
        "normals + curvature (r 60 mm)",
        t_ours,
        median_time(o3d_normals_curvature, repeats),
        "open3d estimate_covariances(Radius) + numpy eigh",
        f"{ok.sum()}/{n} normals: |cos| >= 1 - 1e-4 at {np.mean(dots >= 1 - 1e-4):.4f}, min "
        f"{dots.min():.5f}; curvature max |diff| {dcurv.max():.1e}",
    )
    # normals alone, on a cloud without covariances (Open3D's estimate_normals reuses stored
    # covariances: timed after estimate_covariances it only solves the eigenproblems)
    pn = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(vp))
    same_nbhd = (
        "same neighbourhoods as ours (no point has more than "
        f"{cfg.max_candidates} neighbours: {int(np.asarray(nrm.count)[:n].max())} at most)"
    )
    for label, param in (
        ("Radius(r)", radius),
        (
            f"Hybrid(r, {cfg.max_candidates})",
            o3d.geometry.KDTreeSearchParamHybrid(cfg.normal_radius, cfg.max_candidates),
        ),
    ):
        row(
            "normals only (r 60 mm)",
            t_ours,
            median_time(lambda p=param: pn.estimate_normals(p), repeats),
            f"open3d estimate_normals({label}), no curvature",
            same_nbhd,
        )
    assert not pn.has_covariances()

    # 3. the 30 nearest within the radius (System 1's neighbour lists)
    k = cfg.n_neighbours
    f_knn = jax.jit(
        lambda c: knn(c.points, c.valid, k, cfg.neighbour_radius, max_candidates=cfg.max_candidates)
    )
    nb = jax.block_until_ready(f_knn(vox))
    ours_idx = np.asarray(nb.index)[:n]

    def o3d_knn():
        t = o3d.core.Tensor(vp)
        s = o3d.core.nns.NearestNeighborSearch(t)
        s.hybrid_index(cfg.neighbour_radius)
        return s.hybrid_search(t, cfg.neighbour_radius, k)

    idx, _, _ = o3d_knn()
    peer_idx = idx.numpy()

    def same_sets(a, b):
        return np.mean([set(x[x >= 0]) == set(y[y >= 0]) for x, y in zip(a, b, strict=True)])

    same = same_sets(ours_idx, peer_idx)
    tree_d, tree_i = cKDTree(vp).query(vp, k, distance_upper_bound=cfg.neighbour_radius)
    tree_i = np.where(np.isfinite(tree_d), tree_i, -1)
    same_tree = same_sets(ours_idx, tree_i)
    t_ours = median_time(lambda: jax.block_until_ready(f_knn(vox)), repeats)
    check = (
        f"same neighbour set in {same:.4f} of rows (Open3D), {same_tree:.4f} (scipy); "
        "others differ in ties at the 30th distance"
    )
    row(
        "30-NN within 60 mm",
        t_ours,
        median_time(o3d_knn, repeats),
        "open3d core.nns hybrid_index + hybrid_search",
        check,
    )
    row(
        "30-NN within 60 mm",
        t_ours,
        median_time(
            lambda: cKDTree(vp).query(vp, k, distance_upper_bound=cfg.neighbour_radius, workers=-1),
            repeats,
        ),
        "scipy cKDTree build + query (all cores)",
        check,
    )

    # 4. region growing on our normals and lists, against the numba reference (PCL's rules)
    opts = dict(
        smoothness=cfg.smoothness,
        curvature_threshold=cfg.curvature_threshold,
        min_size=cfg.min_surface_points,
        n_neighbours=k,
    )

    def ours_rg(nb, nrm):
        return region_growing(
            nb.index,
            nrm.normals,
            nrm.curvature,
            nrm.valid,
            max_segments=cfg.max_segments,
            max_iterations=cfg.max_iterations,
            **opts,
        )

    f_rg = jax.jit(ours_rg)
    seg = jax.block_until_ready(f_rg(nb, nrm))
    h_nbr, h_n = ours_idx, np.asarray(nrm.normals)[:n]
    h_c, h_v = np.asarray(nrm.curvature)[:n], ok

    def ref_rg():
        return region_growing_reference(h_nbr, h_n, h_c, h_v, **opts)

    ref = ref_rg()
    labels = np.asarray(seg.labels)[:n]
    row(
        "region growing",
        median_time(lambda: jax.block_until_ready(f_rg(nb, nrm)), repeats),
        median_time(ref_rg, repeats),
        "numba reference (PCL's rules)",
        f"labels equal: {bool(np.array_equal(labels, ref))} ({int(ref.max()) + 1} regions)",
    )
    return rows


def bench_region_growing(args, repeats):
    import jax
    import jax.numpy as jnp
    import numpy as np
    from scipy.spatial import cKDTree

    from pose.io import read_pcd
    from pose.normals import normals_from_neighbours
    from pose.region_growing import region_growing, region_growing_reference

    pts = read_pcd(
        args.data_dir / "pcl_data" / "tutorials" / "region_growing_tutorial.pcd"
    ).points.astype(np.float64)
    _, i50 = cKDTree(pts).query(pts, 50, workers=-1)
    nr = normals_from_neighbours(
        jnp.asarray(pts), jnp.ones(len(pts), bool), jnp.asarray(i50, jnp.int32)
    )
    nbr = i50[:, :30]
    n, c = np.asarray(nr.normals), np.asarray(nr.curvature)
    opts = dict(smoothness=np.deg2rad(3.0), curvature_threshold=1.0, min_size=50, max_size=1000000)
    d_nbr, d_n, d_c = jax.device_put((jnp.asarray(nbr, jnp.int32), jnp.asarray(n), jnp.asarray(c)))
    seg = jax.block_until_ready(
        region_growing(d_nbr, d_n, d_c, max_iterations=200, max_segments=512, **opts)
    )
    ref = region_growing_reference(nbr, n, c, **opts)
    same = bool(np.array_equal(np.asarray(seg.labels), ref))
    t_ours = median_time(
        lambda: jax.block_until_ready(
            region_growing(d_nbr, d_n, d_c, max_iterations=200, max_segments=512, **opts)
        ),
        repeats,
    )
    t_ref = median_time(lambda: region_growing_reference(nbr, n, c, **opts), repeats)
    row = {
        "case": "region growing alone (tutorial, 108k points)",
        "points": len(pts),
        "surfaces": int(seg.count),
        "equal_to_reference": same,
        "ours_ms": 1e3 * t_ours,
        "open3d_ms": 1e3 * t_ref,
        "ratio": t_ref / t_ours,
        "note": "peer: numba reference (PCL's algorithm)",
    }
    print_row(row)
    return [row]


def print_row(row):
    peer = row.get("open3d_ms", float("nan"))
    print(
        f"{row['case']:46s} {row.get('ours_ms', float('nan')):10.2f} "
        f"{row.get('in_jit_ms', float('nan')):10.2f} {peer:10.2f} "
        f"{row.get('ratio', float('nan')):7.2f}x  "
        + ", ".join(
            f"{k}={v}"
            for k, v in row.items()
            if k not in ("case", "ours_ms", "in_jit_ms", "open3d_ms", "ratio")
        ),
        flush=True,
    )


def main(argv=None):
    args = parse_args(argv)
    _machine.use_platform(args.device)
    repeats = args.repeats or (3 if args.quick else 10)
    info = machine_info()
    _machine.print_info(info)
    print(f"\n{'case':46s} {'ours ms':>10s} {'in jit ms':>10s} {'peer ms':>10s} {'peer/ours':>8s}")
    rows = (
        bench_system2(args, repeats)
        + ([] if args.skip_open3d else bench_system2_stages(args, repeats))
        + bench_system1(args, repeats)
        + ([] if args.skip_open3d else bench_system1_front_end(args, repeats))
        + bench_region_growing(args, repeats)
    )
    _machine.write_json(args.json, {"machine": info, "results": rows})
    return rows


if __name__ == "__main__":
    main()
