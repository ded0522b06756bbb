"""The real-sequence experiment's parts: the pose log, the mesh comparison, the disagreement."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from paper_figs._data import read_trajectory_log
from paper_figs.gpis_real_sequence import _samples, compare, disagreement


def test_trajectory_log_reads_poses_and_refuses_a_broken_one(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    lines = []
    for i in range(2):
        lines.append(f"{i} {i} 2")
        lines += [" ".join(f"{v:.6f}" for v in row) for row in T]
    good = tmp_path / "good.log"
    good.write_text("\n".join(lines) + "\n")
    poses = read_trajectory_log(good)
    assert len(poses) == 2 and np.allclose(poses[1], T)
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(ValueError, match="multiple of 5"):
        read_trajectory_log(bad)


def test_compare_matches_brute_force_distances():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 0.3, (400, 3))
    b = a + rng.normal(0, 0.008, a.shape)
    got = compare(a, b, threshold=0.01)
    d = cdist(a, b)
    d_ab, d_ba = d.min(1), d.min(0)
    np.testing.assert_allclose(got["chamfer"], (d_ab.mean() + d_ba.mean()) / 2, rtol=1e-12)
    p, r = np.mean(d_ab < 0.01), np.mean(d_ba < 0.01)
    np.testing.assert_allclose(got["fscore"], 2 * p * r / (p + r), rtol=1e-12)
    same = compare(a, a)
    assert same["chamfer"] == 0.0 and same["fscore"] == 1.0
    assert compare(a, a + [0.05, 0.0, 0.0])["fscore"] < compare(a, b)["fscore"]


def test_surface_samples_are_uniform_by_area():
    # two triangles: one four times the other's area gets four times the samples
    v = np.asarray([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [2, 0, 1], [0, 2, 1]], float)
    f = np.asarray([[0, 1, 2], [3, 4, 5]])
    x = _samples(v, f, 20000, 0)
    share = np.mean(x[:, 2] > 0.5)
    assert abs(share - 0.8) < 0.02
    assert np.all(x[:, 0] + x[:, 1] <= 1 + 1 * (x[:, 2] > 0.5) + 1e-9)


def test_disagreement_is_the_spread_of_the_frames_depths():
    # two cameras at the origin looking along +z see a plane at 2.00 m and 2.02 m
    K = np.asarray([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    depth = np.stack([np.full((48, 64), 2.0), np.full((48, 64), 2.02)])
    poses = np.stack([np.eye(4), np.eye(4)])
    vertices = np.asarray([[0.0, 0.0, 2.01], [0.2, 0.1, 2.01], [5.0, 0.0, 2.0]])
    spread = disagreement(vertices, depth, poses, K)
    np.testing.assert_allclose(spread[:2], 0.01, atol=1e-12)
    assert np.isnan(spread[2])  # outside both images
    # a frame with no return there does not count: one frame left, no spread
    depth[1, :, :] = 0.0
    assert np.all(np.isnan(disagreement(vertices, depth, poses, K)))


def test_the_living_room_sequence_loads(data_dir):
    from paper_figs._data import living_room_sequence

    depth, colour, poses, K = living_room_sequence()
    assert depth.shape == (5, 480, 640) and colour.shape == (5, 480, 640, 3)
    assert np.all(depth >= 0) and 0.8 < np.mean(depth > 0) < 0.95
    for T in poses:  # rigid
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
