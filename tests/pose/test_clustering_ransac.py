"""Euclidean clusters against Open3D's DBSCAN (min_points=1) and scipy; RANSAC against Open3D
and against a numpy transcription of PCL's adaptive loop."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pose.cloud import make_cloud, select
from pose.clustering import euclidean_clusters
from pose.ransac import ransac_plane
from pose.voxel import voxel_downsample

o3d = pytest.importorskip("open3d")


def cluster_oracle(p, radius):
    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p), len(p)))
    return connected_components(g, directed=False)[1]


@pytest.fixture(scope="module")
def mug(pcl_dir):
    from pose.io import load_pcd

    c = load_pcd(pcl_dir / "tutorials" / "table_scene_mug_stereo_textured.pcd")
    return voxel_downsample(c, 0.01, capacity=8192).cloud


def test_clusters_equal_open3d_dbscan_and_scipy(mug):
    out = euclidean_clusters(mug, 0.02, max_clusters=64, max_neighbours=48)
    assert not bool(out.overflow) and bool(out.converged)
    ok = np.asarray(mug.valid)
    p = np.asarray(mug.points)[ok]
    ref = np.asarray(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64))).cluster_dbscan(
            0.02, 1
        )
    )
    sizes = np.sort(np.bincount(ref))[::-1]
    assert int(out.count) == len(sizes) == ref.max() + 1
    np.testing.assert_array_equal(np.asarray(out.sizes)[: min(64, len(sizes))], sizes[:64])
    # same partition as scipy's components of the radius graph
    labels = np.asarray(out.labels)[ok]
    oracle = cluster_oracle(p, 0.02)
    kept = labels >= 0
    pairs = np.unique(np.stack([labels[kept], oracle[kept]]), axis=1)
    assert len(np.unique(pairs[0])) == len(np.unique(pairs[1])) == pairs.shape[1]


def test_size_limits_order_and_empty(mug):
    out = euclidean_clusters(
        mug, 0.02, min_size=30, max_size=2000, max_clusters=4, max_neighbours=48
    )
    sizes = np.asarray(out.sizes)[np.asarray(out.valid)]
    assert (sizes >= 30).all() and (sizes <= 2000).all()
    assert (np.diff(sizes) <= 0).all()  # largest first
    labels = np.asarray(out.labels)
    for c, s in enumerate(sizes):
        assert (labels == c).sum() == s
    assert bool(out.overflow) == (int(out.count) > 4)
    empty = euclidean_clusters(
        select(mug, np.zeros(mug.capacity, bool)),
        0.02,
        min_size=30,
        max_size=2000,
        max_clusters=4,
        max_neighbours=48,
    )
    assert int(empty.count) == 0 and (np.asarray(empty.labels) == -1).all()
    with pytest.raises(ValueError, match="min_size"):
        euclidean_clusters(mug, 0.02, min_size=0)


@pytest.mark.parametrize("keep_every", [1, 7], ids=["more-than-slots", "sparse"])
def test_compacted_clusters_equal_the_whole_cloud(mug, keep_every):
    """`slots` clusters a sparse cloud in fewer slots (or falls back): identical output."""
    keep = np.zeros(mug.capacity, bool)
    keep[::keep_every] = True
    cloud = select(mug, keep)
    opts = dict(min_size=3, max_clusters=16, max_neighbours=48)
    whole = euclidean_clusters(cloud, 0.03, **opts)
    slots = int(np.asarray(cloud.valid).sum()) + 5 if keep_every > 1 else 256
    compact = jax.jit(lambda c: euclidean_clusters(c, 0.03, slots=slots, **opts))(cloud)
    for name in ("labels", "sizes", "valid", "count", "overflow"):
        np.testing.assert_array_equal(getattr(compact, name), getattr(whole, name), err_msg=name)
    assert int(whole.count) > 1
    with pytest.raises(ValueError, match="slots"):
        euclidean_clusters(cloud, 0.03, slots=0)


def test_ransac_plane_equals_open3d_on_real_scans(pcl_dir, mug):
    from pose.io import load_pcd

    for cloud in (
        mug,
        voxel_downsample(load_pcd(pcl_dir / "mOSD" / "learn0.pcd"), 0.01, capacity=16384).cloud,
    ):
        p = np.asarray(cloud.points)[np.asarray(cloud.valid)].astype(np.float64)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        o3d.utility.random.seed(0)
        model, inl = pc.segment_plane(0.01, 3, 1000)
        plane = ransac_plane(jax.random.key(0), cloud, 0.01)
        assert bool(plane.success)
        n = np.asarray(plane.coefficients)
        assert abs(np.dot(n[:3], model[:3])) > 0.999
        assert abs(int(plane.n_inliers) - len(inl)) <= 0.02 * len(inl)
        dist = np.abs(np.asarray(cloud.points) @ n[:3] + n[3])
        np.testing.assert_array_equal(
            np.asarray(plane.inliers), np.asarray(cloud.valid) & (dist < 0.01)
        )


def pcl_loop(counts, good, m, max_iterations, probability=0.99):
    """PCL's RandomSampleConsensus::computeModel on a given sequence of hypotheses."""
    best, best_i, k, it, skipped = 0, -1, np.inf, 0, 0
    log_p = np.log(1 - probability)
    for i, (c, g) in enumerate(zip(counts, good, strict=True)):
        if not (it < k and skipped < 10 * max_iterations):
            break
        if not g:
            skipped += 1
            continue
        if c > best:
            best, best_i = c, i
            w = c / m
            p_no = min(max(1 - w**3, np.finfo(float).eps), 1 - np.finfo(float).eps)
            k = log_p / np.log(p_no)
        it += 1
        if it > max_iterations:
            break
    return best, best_i, it


def test_ransac_replays_pcl_adaptive_loop(x64):

    rng = np.random.default_rng(0)
    n = 400
    p = np.c_[rng.uniform(-1, 1, (n, 2)), rng.normal(0, 0.002, n)]
    p[:160] = rng.uniform(-1, 1, (160, 3))  # 40 % outliers
    cloud = make_cloud(p)
    key = jax.random.key(7)
    out = ransac_plane(key, cloud, 0.01, refine=False, batch=16)
    # regenerate the same hypothesis stream as the batched implementation draws it
    counts, good = [], []
    k = key
    valid = np.ones(n, bool)
    for _ in range(8):
        k, sub = jax.random.split(k)
        ka, kb, kc = jax.random.split(sub, 3)
        a = np.asarray(jax.random.randint(ka, (16,), 0, n))
        b = np.asarray(jax.random.randint(kb, (16,), 0, n - 1))
        c = np.asarray(jax.random.randint(kc, (16,), 0, n - 2))
        b = np.where(b >= a, b + 1, b)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        c = np.where(c >= lo, c + 1, c)
        c = np.where(c >= hi, c + 1, c)
        for i0, i1, i2 in zip(a, b, c, strict=True):
            nrm = np.cross(p[i1] - p[i0], p[i2] - p[i0])
            ok = np.linalg.norm(nrm) > 0
            nrm = nrm / max(np.linalg.norm(nrm), 1e-300)
            counts.append(int(np.sum((np.abs((p - p[i0]) @ nrm) < 0.01) & valid)))
            good.append(ok)
    best, _, iterations = pcl_loop(counts, good, n, 1000)
    assert int(out.iterations) == iterations
    assert int(out.n_inliers) == best


def test_ransac_bad_input():
    line_pts = np.c_[np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)]
    two = np.arange(50) < 2  # two valid points: no plane (same shapes: one compilation)
    few = ransac_plane(jax.random.key(0), make_cloud(line_pts, valid=two), 0.1, max_iterations=20)
    assert not bool(few.success) and int(few.n_inliers) == 0
    line = make_cloud(line_pts)
    out = ransac_plane(jax.random.key(0), line, 0.1, max_iterations=20)
    assert not bool(out.success)
    assert np.isfinite(np.asarray(out.coefficients)).all()
    with pytest.raises(ValueError, match="probability"):
        ransac_plane(jax.random.key(0), line, 0.01, probability=1.5)
