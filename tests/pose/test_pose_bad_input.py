"""Bad input to `pose`: an error naming the problem (eagerly, and inside `jit` when the program
runs) or a flagged, masked result; never a silent NaN or a plausible wrong answer."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pose import (
    axis_angle_error,
    chordal_l2_mean,
    distance_filter,
    estimate_normals,
    euclidean_clusters,
    from_depth,
    from_organised,
    hue_filter,
    icp,
    knn,
    make_box,
    make_cloud,
    matrix_to_quaternion,
    nearest,
    pass_through,
    pca,
    plane_basis,
    radius_neighbours,
    ransac_plane,
    read_pcd,
    region_growing,
    select,
    transform,
    voxel_downsample,
)
from pose.system1 import System1Config, average_poses
from pose.system2 import System2Config

RNG = np.random.default_rng(0)
P = RNG.normal(size=(200, 3)).astype(np.float32)
CLOUD = make_cloud(P)
K = np.array([[500.0, 0, 2], [0, 500, 2], [0, 0, 1]])
QS = jnp.asarray([[1.0, 0, 0, 0], [0.9, 0.1, 0, 0]])
MIRROR = jnp.diag(jnp.asarray([1.0, 1.0, -1.0]))


def _pcd(tmp, data: bytes, name="bad.pcd") -> Path:
    path = Path(tmp) / name
    path.write_bytes(data)
    return path


def _header(n, kind):
    return (f"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\n"
            f"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {kind}\n").encode()


# (id, call taking the tmp folder, exception, text of the message)
ERRORS = [
    ("pca negative weight", lambda t: pca(P, -np.ones(200)), ValueError, "weights must be >= 0"),
    ("pca NaN weight", lambda t: pca(P, np.r_[np.ones(199), np.nan]), ValueError, ">= 0"),
    ("matrix_to_quaternion of a mirror", lambda t: matrix_to_quaternion(MIRROR),
     ValueError, "not a rotation"),
    ("matrix_to_quaternion NaN", lambda t: matrix_to_quaternion(jnp.full((3, 3), jnp.nan)),
     ValueError, "not finite"),
    ("matrix_to_quaternion batch with a mirror",
     lambda t: matrix_to_quaternion(jnp.stack([jnp.eye(3), MIRROR])), ValueError, "det <= 0"),
    ("matrix_to_quaternion 2 x 2", lambda t: matrix_to_quaternion(jnp.eye(2)),
     ValueError, "(..., 3, 3)"),
    ("rotation mean negative weight", lambda t: chordal_l2_mean(QS, jnp.asarray([1.0, -2.0])),
     ValueError, "weights must be finite and >= 0"),
    ("rotation mean NaN weight", lambda t: chordal_l2_mean(QS, jnp.asarray([1.0, jnp.nan])),
     ValueError, "weights must be finite and >= 0"),
    ("icp NaN start", lambda t: icp(P, P, jnp.full((4, 4), jnp.nan), max_distance=0.1),
     ValueError, "icp init is not finite"),
    ("icp scaled start", lambda t: icp(P, P, jnp.diag(jnp.asarray([2.0, 2, 2, 1])),
                                       max_distance=0.1), ValueError, "not a rigid transform"),
    ("icp max_distance 0", lambda t: icp(P, P, max_distance=0.0), ValueError, "max_distance"),
    ("icp unknown method", lambda t: icp(P, P, max_distance=0.1, method="magic"),
     ValueError, "method must be one of"),
    ("icp point-to-plane without normals",
     lambda t: icp(P, P, max_distance=0.1, method="point_to_plane"), ValueError, "normals"),
    ("ransac threshold 0", lambda t: ransac_plane(jax.random.key(0), CLOUD, 0.0),
     ValueError, "threshold must be finite and > 0"),
    ("ransac threshold < 0", lambda t: ransac_plane(jax.random.key(0), CLOUD, -0.01),
     ValueError, "threshold must be finite and > 0"),
    ("ransac probability 1.5",
     lambda t: ransac_plane(jax.random.key(0), CLOUD, 0.01, probability=1.5),
     ValueError, "probability must lie in (0, 1)"),
    ("voxel leaf NaN", lambda t: voxel_downsample(CLOUD, float("nan")), ValueError, "leaf"),
    ("voxel leaf 0", lambda t: voxel_downsample(CLOUD, 0.0), ValueError, "leaf must be positive"),
    ("voxel leaf too fine for the keys",
     lambda t: voxel_downsample(make_cloud(P * 1e4), 1e-6), ValueError, "leaf size is too small"),
    ("transform scaled", lambda t: transform(CLOUD, jnp.diag(jnp.asarray([3.0, 3, 3, 1]))),
     ValueError, "transform T is not a rigid transform"),
    ("transform NaN", lambda t: transform(CLOUD, jnp.full((4, 4), jnp.nan)),
     ValueError, "transform T is not finite"),
    ("transform 3 x 3", lambda t: transform(CLOUD, jnp.eye(3)), ValueError, "4x4"),
    ("from_depth K = 0", lambda t: from_depth(jnp.ones((4, 4)), jnp.zeros((3, 3))),
     ValueError, "fx, fy > 0"),
    ("from_depth fx < 0", lambda t: from_depth(jnp.ones((4, 4)), K * [[-1], [1], [1]]),
     ValueError, "fx, fy > 0"),
    ("from_depth depth_scale 0", lambda t: from_depth(jnp.ones((4, 4)), K, depth_scale=0.0),
     ValueError, "depth_scale must be finite and > 0"),
    ("from_depth 3-D depth", lambda t: from_depth(jnp.ones((4, 4, 1)), K),
     ValueError, "(H, W)"),
    ("clusters tolerance 0", lambda t: euclidean_clusters(CLOUD, 0.0),
     ValueError, "tolerance must be finite and > 0"),
    ("clusters tolerance < 0", lambda t: euclidean_clusters(CLOUD, -1.0),
     ValueError, "tolerance must be finite and > 0"),
    ("box negative extent", lambda t: make_box(np.zeros(3), np.eye(3), -np.ones(3)),
     ValueError, "extents >= 0"),
    ("box NaN centre", lambda t: make_box(np.full(3, np.nan), np.eye(3), np.ones(3)),
     ValueError, "finite"),
    ("box scaled rotation", lambda t: make_box(np.zeros(3), 2 * np.eye(3), np.ones(3)),
     ValueError, "box rotation is not a rigid transform"),
    ("box mirrored rotation", lambda t: make_box(np.zeros(3), np.diag([1.0, 1, -1]), np.ones(3)),
     ValueError, "box rotation is not a rigid transform"),
    ("pass_through low > high", lambda t: pass_through(CLOUD, "z", 1.0, -1.0),
     ValueError, "low must be <= high"),
    ("pass_through NaN bound", lambda t: pass_through(CLOUD, "z", float("nan"), 1.0),
     ValueError, "low must be <= high"),
    ("pass_through axis w", lambda t: pass_through(CLOUD, "w", 0.0, 1.0),
     ValueError, "axis must be x, y, z"),
    ("distance_filter min > max", lambda t: distance_filter(CLOUD, 1.0, min_distance=2.0),
     ValueError, "min_distance <= max_distance"),
    ("distance_filter max < 0", lambda t: distance_filter(CLOUD, -1.0),
     ValueError, "min_distance <= max_distance"),
    ("hue_filter 400 degrees", lambda t: hue_filter(CLOUD, 400.0, 10.0),
     ValueError, "hues in [0, 360]"),
    ("make_cloud of 2-D points", lambda t: make_cloud(np.zeros((5, 2))), ValueError, "(N, 3)"),
    ("PCD missing", lambda t: read_pcd(Path(t) / "none.pcd"), FileNotFoundError, "none.pcd"),
    ("PCD says 10, holds 6", lambda t: read_pcd(_pcd(t, _header(10, "ascii") + b"0 0 1\n" * 6)),
     ValueError, "the header says 10 points"),
    ("PCD ascii rows of 2 values",
     lambda t: read_pcd(_pcd(t, _header(3, "ascii") + b"0 1\n" * 3)),
     ValueError, "rows of 2"),
    ("PCD binary truncated",
     lambda t: read_pcd(_pcd(t, _header(10, "binary") + b"\0" * 100)),
     ValueError, "truncated binary PCD"),
    ("PCD compressed truncated",
     lambda t: read_pcd(_pcd(t, _header(10, "binary_compressed") + b"\x05\0\0\0")),
     ValueError, "truncated binary_compressed PCD (no sizes)"),
    ("PCD compressed sizes lie",
     lambda t: read_pcd(_pcd(t, _header(10, "binary_compressed")
                             + np.array([50, 120], np.uint32).tobytes() + b"\0" * 10)),
     ValueError, "truncated or inconsistent binary_compressed"),
    ("PCD garbage", lambda t: read_pcd(_pcd(t, b"\xff\x00garbage" * 10)),
     ValueError, "not a PCD file"),
    ("PCD unknown encoding", lambda t: read_pcd(_pcd(t, _header(1, "morse") + b"...")),
     ValueError, "unknown PCD DATA encoding"),
    ("PCD without z", lambda t: read_pcd(_pcd(t, _header(2, "ascii").replace(
        b"FIELDS x y z", b"FIELDS x y w") + b"0 0 1\n" * 2)), ValueError, "no 'z' field"),
]


def _poses(n=2):
    from pose.system1 import FramePose

    return FramePose(centroid=jnp.zeros((n, 3)), face_centre=jnp.zeros((n, 3)),
                     rotation=jnp.broadcast_to(jnp.eye(3), (n, 3, 3)),
                     quaternion=jnp.tile(jnp.asarray([1.0, 0, 0, 0]), (n, 1)),
                     object_centre=jnp.zeros((n, 3)), width=jnp.ones(n), height=jnp.ones(n),
                     score=jnp.ones(n), index=jnp.zeros(n, int), found=jnp.ones(n, bool),
                     degraded=jnp.zeros(n, bool))


SHEAR = np.eye(3)
SHEAR[0, 1] = 0.5
NB = np.array([[0, 1], [1, 9], [2, 3], [3, 2]], np.int32)
UP = np.tile([0.0, 0, 1], (4, 1))


def _ascii(n, rows: bytes, fields="x y z", size="4 4 4", types="F F F", count="1 1 1",
           viewpoint="0 0 0 1 0 0 0"):
    return (f"VERSION .7\nFIELDS {fields}\nSIZE {size}\nTYPE {types}\nCOUNT {count}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT {viewpoint}\nPOINTS {n}\nDATA ascii\n").encode() + rows


# found by the fresh probes of issue 27 (.devout/probes27.py): each was silent or obscure
ERRORS += [
    ("radius search radius 0", lambda t: radius_neighbours(P, np.ones(200, bool), 0.0),
     ValueError, "radius_neighbours: radius must be finite and > 0"),
    ("radius search radius < 0", lambda t: radius_neighbours(P, np.ones(200, bool), -0.5),
     ValueError, "radius_neighbours: radius must be finite and > 0"),
    ("knn radius NaN", lambda t: knn(P, np.ones(200, bool), 5, float("nan")),
     ValueError, "knn: radius must be finite and > 0"),
    ("nearest max_distance < 0", lambda t: nearest(P, np.ones(200, bool), P[:5], -1.0),
     ValueError, "nearest: max_distance must be finite and > 0"),
    ("normals radius < 0", lambda t: estimate_normals(CLOUD, -0.3),
     ValueError, "estimate_normals: radius must be finite and > 0"),
    ("matrix_to_quaternion of 2 I", lambda t: matrix_to_quaternion(2 * np.eye(3)),
     ValueError, "|R^T R - I| > 0.001"),
    ("matrix_to_quaternion of a shear", lambda t: matrix_to_quaternion(SHEAR),
     ValueError, "|R^T R - I| > 0.001"),
    ("select keep of another length", lambda t: select(CLOUD, np.ones(5, bool)),
     ValueError, "keep must have the cloud's shape"),
    ("make_cloud float colours 0..255", lambda t: make_cloud(P, colors=np.full((200, 3), 200.0)),
     ValueError, "float colors must lie in [0, 1]"),
    ("from_organised mask of another shape",
     lambda t: from_organised(np.zeros((4, 5, 3)), mask=np.ones((5, 4), bool)),
     ValueError, "mask must have shape (4, 5)"),
    ("icp max_iterations 0", lambda t: icp(P, P, max_distance=0.1, max_iterations=0),
     ValueError, "icp: max_iterations must be an integer >= 1"),
    ("icp of 2-D points", lambda t: icp(np.zeros((10, 2)), np.zeros((10, 2)), max_distance=0.1),
     ValueError, "icp: source points must have shape (N, 3)"),
    ("voxel leaf inf", lambda t: voxel_downsample(CLOUD, float("inf")),
     ValueError, "leaf must be positive and finite"),
    ("rotation mean weights of another length",
     lambda t: chordal_l2_mean(QS, jnp.ones(3)), ValueError, "weights must have shape (2,)"),
    ("rotation mean of nothing", lambda t: chordal_l2_mean(QS, jnp.zeros(2)),
     ValueError, "no input has a positive weight"),
    ("region growing smoothness < 0",
     lambda t: region_growing(NB % 4, UP, np.zeros(4), smoothness=-0.5),
     ValueError, "smoothness must be an angle in [0, pi]"),
    ("region growing neighbour index past N", lambda t: region_growing(NB, UP, np.zeros(4)),
     ValueError, "neighbours must index the 4 points"),
    ("System 1 leaf 0", lambda t: System1Config(leaf=0.0),
     ValueError, "System1Config.leaf must be finite and > 0"),
    ("System 1 neighbours unknown", lambda t: System1Config(neighbours="magic"),
     ValueError, "System1Config.neighbours must be one of"),
    ("System 1 camera pose scaled",
     lambda t: System1Config(T_base_cam=tuple(map(tuple, np.diag([2.0, 2, 2, 1]).tolist()))),
     ValueError, "System1Config.T_base_cam is not a rigid transform"),
    ("System 2 leaf < 0", lambda t: System2Config(leaf=-0.01),
     ValueError, "System2Config.leaf must be finite and > 0"),
    ("average_poses gate < 0", lambda t: average_poses(_poses(), gate=-0.1),
     ValueError, "gate must be >= 0"),
    ("PCD VIEWPOINT not numbers",
     lambda t: read_pcd(_pcd(t, _ascii(1, b"0 0 1\n", viewpoint="a b c d e f g"))),
     ValueError, "malformed PCD header (VIEWPOINT"),
    ("PCD integer field holding NaN", lambda t: read_pcd(_pcd(t, _ascii(
        2, b"0 0 1 nan\n0 0 1 3\n", fields="x y z label", size="4 4 4 4", types="F F F U",
        count="1 1 1 1"))), ValueError, "integer field 'label'"),
    ("PCD value past float32", lambda t: read_pcd(_pcd(t, _ascii(1, b"0 0 1e60\n"))),
     ValueError, "does not fit its type float32"),
    ("axis error of a zero axis", lambda t: axis_angle_error(np.zeros(3), np.array([0.0, 0, 1])),
     ValueError, "axis_angle_error: an axis is zero or not finite"),
    ("plane basis of a zero normal", lambda t: plane_basis(np.zeros(3)),
     ValueError, "plane_basis: up must be a finite, non-zero vector"),
]


@pytest.mark.parametrize("call, kind, text", [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_bad_input_raises_a_clear_error(call, kind, text, tmp_path):
    with pytest.raises(kind) as err:
        jax.block_until_ready(call(tmp_path))
    assert text in str(err.value)
    assert "CpuCallback" not in str(err.value)


def test_there_are_thirty_cases_or_more():
    assert len(ERRORS) >= 30


@pytest.mark.parametrize("bad", ["pca", "mirror", "transform", "icp", "box"])
def test_inside_jit_the_check_still_fires(bad):
    cases = {
        "pca": (lambda w: pca(P, w).mean, (-jnp.ones(200),), ">= 0"),
        "mirror": (matrix_to_quaternion, (MIRROR,), "not a rotation"),
        "transform": (lambda T: transform(CLOUD, T).points,
                      (jnp.diag(jnp.asarray([2.0, 2, 2, 1])),), "not a rigid transform"),
        "icp": (lambda T: icp(P, P, T, max_distance=0.1).transformation,
                (jnp.full((4, 4), jnp.nan),), "not finite"),
        "box": (lambda e: make_box(jnp.zeros(3), jnp.eye(3), e).extent, (-jnp.ones(3),),
                "extents >= 0"),
    }
    fn, args, text = cases[bad]
    try:
        jax.block_until_ready(jax.jit(fn)(*args))
    except Exception as err:  # JAX's runtime error around the check's message
        assert text in str(err)
    else:
        pytest.fail("no error under jit")


def test_masked_and_flagged_results():
    # a zero-weight row holding NaN does not count
    x = np.vstack([P[:5], [[np.nan, np.inf, 0.0]]])
    got = pca(x, np.r_[np.ones(5), 0.0])
    ref = pca(P[:5], np.ones(5))
    np.testing.assert_allclose(np.asarray(got.mean), np.asarray(ref.mean), rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(got.axes)))
    # non-finite points are masked
    c = make_cloud(np.array([[np.nan, 0, 0], [1, 2, 3]], np.float32))
    assert np.asarray(c.valid).tolist() == [False, True] and np.all(np.isfinite(c.points))
    # identical or collinear neighbours define no normal
    same = estimate_normals(make_cloud(np.ones((50, 3), np.float32)), 0.1, k=10)
    line = estimate_normals(make_cloud(np.stack([np.linspace(0, 1, 50)] * 3, 1)
                                       .astype(np.float32)), 0.2, k=10)
    assert not np.asarray(same.valid).any() and not np.asarray(line.valid).any()
    assert np.all(np.asarray(same.normals) == 0)
    # RANSAC on points that span no plane reports no success, with no inliers
    for pts in (np.stack([np.linspace(0, 1, 50)] * 3, 1), P[:2]):
        plane = ransac_plane(jax.random.key(0), make_cloud(pts.astype(np.float32)), 0.01)
        assert not bool(plane.success) and int(plane.n_inliers) == 0
    # a NaN quaternion gets weight 0 in the mean
    mean = chordal_l2_mean(jnp.asarray([[np.nan, 0, 0, 0], [0.0, 1.0, 0, 0]]))
    np.testing.assert_allclose(np.abs(np.asarray(mean)), [0, 1, 0, 0], atol=1e-6)


def test_flagged_results_of_the_probes():
    # ICP with no correspondence at all has not converged (fitness 0)
    r = icp(P, P, max_distance=0.1, source_valid=np.zeros(200, bool))
    assert float(r.fitness) == 0 and not bool(r.converged)
    assert bool(icp(P, P, max_distance=0.1).converged)  # with them it has
    # a PCD of 0 points is an empty cloud, not an index error
    empty = read_pcd_bytes(_ascii(0, b""))
    assert empty.fields["x"].shape == (0,) and empty.fields["z"].dtype == np.float32


def read_pcd_bytes(data: bytes):
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        return read_pcd(_pcd(tmp, data))
