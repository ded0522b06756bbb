"""Voxel-grid downsampling against Open3D and a numpy transcription of PCL's VoxelGrid."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pose.cloud import make_cloud
from pose.voxel import _hash_slots, voxel_downsample, voxel_keys

o3d = pytest.importorskip("open3d")


def pcl_voxel_oracle(points: np.ndarray, leaf: float):
    """PCL's VoxelGrid (float32 index arithmetic, x-fastest output order): centroids, counts."""
    p = points.astype(np.float32)
    inv = np.float32(1) / np.float32(leaf)
    cell = np.floor(p * inv).astype(np.int64)
    ijk = cell - cell.min(0)
    dims = ijk.max(0) + 1
    key = ijk[:, 0] + dims[0] * (ijk[:, 1] + dims[1] * ijk[:, 2])
    keys, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    sums = np.zeros((len(keys), 3))
    np.add.at(sums, inverse, points.astype(np.float64))
    return sums / counts[:, None], counts


@pytest.mark.parametrize("leaf", [0.005, 0.01, 0.02])
def test_open3d_grid_equals_open3d(x64, learn0_finite, leaf):
    pts = learn0_finite.astype(np.float64)
    ref = np.asarray(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(leaf).points
    )
    out = voxel_downsample(make_cloud(pts), leaf, grid="open3d")
    ours = np.asarray(out.cloud.points)[np.asarray(out.cloud.valid)]
    assert int(out.n_voxels) == len(ours) == len(ref)
    d, _ = cKDTree(ref).query(ours)
    assert d.max() < 1e-9


@pytest.mark.parametrize("leaf", [0.01, 0.02])
def test_pcl_grid_equals_pcl_oracle(learn0_finite, leaf):
    centroids, counts = pcl_voxel_oracle(learn0_finite, leaf)
    out = voxel_downsample(make_cloud(learn0_finite), leaf)
    n = int(out.n_voxels)
    assert n == len(counts)
    np.testing.assert_array_equal(np.asarray(out.counts)[:n], counts)  # PCL's order
    np.testing.assert_allclose(np.asarray(out.cloud.points)[:n], centroids, atol=2e-6)
    assert not np.asarray(out.cloud.valid)[n:].any()


def test_index_maps_points_to_their_voxel(learn0_finite):
    pts = learn0_finite[::7]
    out = voxel_downsample(make_cloud(pts), 0.02)
    idx = np.asarray(out.index)
    assert (idx >= 0).all()
    cen = np.asarray(out.cloud.points)[idx]
    assert np.abs(cen - pts).max() <= 0.02 + 1e-6  # a centroid lies in the point's voxel
    np.testing.assert_array_equal(
        np.bincount(idx, minlength=len(out.counts)), np.asarray(out.counts)
    )


def test_capacity_overflow_min_points_and_colours():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, size=(2000, 3))
    col = rng.uniform(size=(2000, 3))
    full = voxel_downsample(make_cloud(p, col), 0.25)
    assert int(full.n_voxels) == 64 and not bool(full.cloud.overflow)
    cut = jax.jit(lambda c: voxel_downsample(c, 0.25, capacity=40))(make_cloud(p, col))
    assert bool(cut.cloud.overflow) and int(cut.cloud.valid.sum()) == 40
    # an unspecified 40 of the 64 voxels, each exact, still in increasing key order
    full_pts = np.asarray(full.cloud.points)[:64]
    d = np.abs(np.asarray(cut.cloud.points)[:, None, :] - full_pts[None]).max(-1)
    match = d.argmin(1)
    assert (d.min(1) < 1e-6).all() and (np.diff(match) > 0).all()
    np.testing.assert_array_equal(np.asarray(cut.counts), np.asarray(full.counts)[match])
    # mean colour per voxel
    idx = np.asarray(full.index)
    mean = np.stack([np.bincount(idx, col[:, k]) / np.bincount(idx) for k in range(3)], 1)
    np.testing.assert_allclose(np.asarray(full.cloud.colors)[:64], mean, atol=1e-6)
    few = voxel_downsample(make_cloud(p[:40]), 0.25, min_points=2)
    counts = np.asarray(few.counts)
    assert (counts[np.asarray(few.cloud.valid)] >= 2).all()
    assert (np.asarray(few.index) >= 0).sum() == counts.sum()


def test_empty_and_bad_input():
    empty = voxel_downsample(make_cloud(np.full((5, 3), np.nan)), 0.1)
    assert int(empty.n_voxels) == 0 and not np.asarray(empty.cloud.valid).any()
    assert np.isfinite(np.asarray(empty.cloud.points)).all()
    with pytest.raises(ValueError, match="positive"):
        voxel_downsample(make_cloud(np.zeros((5, 3))), 0.0)
    with pytest.raises(ValueError, match="grid"):
        voxel_downsample(make_cloud(np.zeros((5, 3))), 0.1, grid="octree")
    huge = make_cloud(np.array([[0.0, 0, 0], [1e4, 1e4, 1e4]], np.float32))
    with pytest.raises(Exception, match="leaf size is too small"):
        jax.block_until_ready(voxel_downsample(huge, 1e-3))


def assert_equals_pcl_oracle(out, points, leaf):
    centroids, counts = pcl_voxel_oracle(points, leaf)
    n = int(out.n_voxels)
    assert n == len(counts) == int(np.asarray(out.cloud.valid).sum())
    assert not bool(out.cloud.overflow)
    np.testing.assert_array_equal(np.asarray(out.counts)[:n], counts)
    np.testing.assert_allclose(np.asarray(out.cloud.points)[:n], centroids, atol=2e-6)


def dense_rows(nx: int, m: int, rows: int, per_voxel: int, leaf: float, seed: int = 0):
    """`per_voxel` jittered points in each voxel of an `m x rows` patch of a plane, and one
    point at `x = nx - 1/2` voxels that makes the grid `nx` voxels wide (keys `i + nx j`)."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(m), np.arange(rows), indexing="ij")
    centre = np.stack([i.ravel() + 0.5, j.ravel() + 0.5, np.full(i.size, 0.5)], 1)
    p = np.repeat(centre, per_voxel, 0)
    p = p + rng.uniform(-0.4, 0.4, p.shape)
    return (np.vstack([p, [[nx - 0.5, 0.5, 0.5]]]) * leaf).astype(np.float32)


@pytest.mark.parametrize("capacity", [60000, 65536])
def test_dense_rows_keep_every_voxel(capacity):
    # 300k points in 50 001 voxels, a table of 2**17 slots (load 0.38). With rows of 2455
    # voxels, a hash taking a product's low bits sends row j + 1 within a slot of row j, so
    # 100 rows pile into runs of about 100 slots: more probe rounds than a fixed cap allowed
    pts = dense_rows(nx=2455, m=500, rows=100, per_voxel=6, leaf=0.01)
    out = voxel_downsample(make_cloud(pts), 0.01, capacity=capacity)
    assert_equals_pcl_oracle(out, pts, 0.01)


def test_real_scan_fine_grid_keeps_every_voxel(learn0_finite):
    # 46 669 voxels of mOSD learn0 at 4.5 mm, capacity 60 000: no voxel lost, no overflow
    out = voxel_downsample(make_cloud(learn0_finite), 0.0045, capacity=60000)
    assert_equals_pcl_oracle(out, learn0_finite, 0.0045)


def test_hash_places_every_key_while_the_table_has_room():
    rng = np.random.default_rng(1)
    for n_keys in (1000, 1024, 1100):  # load 0.98, a full table, more keys than slots
        keys = rng.choice(2**30, n_keys, replace=False).astype(np.int32)
        key = jnp.asarray(np.repeat(keys, 3))
        table, slot, placed = _hash_slots(key, jnp.ones(key.shape, bool), 1024)
        table, slot, placed = map(np.asarray, (table, slot, placed))
        assert placed.sum() == 3 * min(n_keys, 1024)
        np.testing.assert_array_equal(table[slot[placed]], np.asarray(key)[placed])
        stored = table[table != np.iinfo(np.int32).max]
        assert len(stored) == len(np.unique(stored)) == min(n_keys, 1024)


@settings(max_examples=60, deadline=None)
@given(
    cells=st.lists(st.tuples(*(st.integers(0, 40) for _ in range(3))), min_size=1, max_size=300),
    stride=st.tuples(*(st.integers(1, 3000) for _ in range(3))),
    leaf=st.sampled_from([0.003, 0.01, 0.05]),
    capacity=st.sampled_from([128, 512]),
    min_points=st.sampled_from([1, 2]),
    seed=st.integers(0, 2**16),
)
def test_counts_equal_numpy_unique(cells, stride, leaf, capacity, min_points, seed):
    # points in lattice cells `c * stride` (wide, sparse grids: large, structured keys),
    # jittered inside their voxel; 300 slots, the rest invalid (one compiled shape)
    rng = np.random.default_rng(seed)
    c = np.asarray(cells, np.float64) * np.asarray(stride)
    c = c[rng.integers(0, len(c), 300)]
    pts = np.full((300, 3), np.nan, np.float32)
    n = int(rng.integers(1, 301))
    pts[:n] = ((c[:n] + rng.uniform(0.1, 0.9, (n, 3))) * leaf).astype(np.float32)
    finite = pts[:n]
    cloud = make_cloud(pts)
    key, too_big = voxel_keys(cloud.points, cloud.valid, leaf)
    if bool(too_big):
        return
    _, counts = np.unique(np.asarray(key)[:n], return_counts=True)
    kept = counts[counts >= min_points]
    out = voxel_downsample(cloud, leaf, capacity=capacity, min_points=min_points)
    if len(kept) <= capacity:
        assert int(out.n_voxels) == len(kept)
        assert not bool(out.cloud.overflow)
        np.testing.assert_array_equal(np.asarray(out.counts)[: len(kept)], kept)
        assert (np.asarray(out.index) >= 0).sum() == kept.sum()
    else:
        assert bool(out.cloud.overflow)
    oracle_counts = pcl_voxel_oracle(finite, leaf)[1]  # keys independent of voxel_keys
    np.testing.assert_array_equal(kept, oracle_counts[oracle_counts >= min_points])
