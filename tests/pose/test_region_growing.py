"""Region growing: the vectorised JAX form against the sequential PCL reference."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pose.normals import normals_from_neighbours
from pose.region_growing import agreement, region_growing, region_growing_reference


@pytest.fixture(scope="module")
def tutorial_inputs(tutorial):
    """PCL tutorial inputs: k = 50 normals, the 30 nearest neighbours (scipy k-d tree)."""
    p = tutorial.points.astype(np.float64)
    _, i50 = cKDTree(p).query(p, 50, workers=2)
    nr = normals_from_neighbours(
        jnp.asarray(p), jnp.ones(len(p), bool), jnp.asarray(i50, jnp.int32)
    )
    return i50[:, :30], np.asarray(nr.normals), np.asarray(nr.curvature)


@pytest.mark.parametrize("curvature_threshold", [1.0, 0.05])
def test_vectorised_equals_reference_on_pcl_tutorial(tutorial_inputs, curvature_threshold):
    # the PCL tutorial's parameters: 30 neighbours, 3 degrees, curvature 1.0, min size 50
    nbr, normals, curvature = tutorial_inputs
    opts = dict(
        smoothness=np.deg2rad(3.0),
        curvature_threshold=curvature_threshold,
        min_size=50,
        max_size=1000000,
    )
    ref = region_growing_reference(nbr, normals, curvature, **opts)
    seg = region_growing(nbr, normals, curvature, max_iterations=200, max_segments=512, **opts)
    assert bool(seg.converged)
    labels = np.asarray(seg.labels)
    assert agreement(ref, labels) >= 0.995  # the bar; in fact they are identical:
    np.testing.assert_array_equal(labels, ref)
    assert int(seg.count) == ref.max() + 1
    np.testing.assert_array_equal(
        np.asarray(seg.sizes)[: ref.max() + 1], np.bincount(ref[ref >= 0])
    )


def test_reference_follows_pcl_rules():
    # 0 -> 1 -> 2 (directed lists); point 3 lists 2 but no one lists 3; 4 is isolated.
    nbr = np.array([[0, 1], [1, 2], [2, -1], [3, 2], [4, -1]])
    n = np.tile([0.0, 0.0, 1.0], (5, 1))
    curv = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    lab = region_growing_reference(nbr, n, curv, curvature_threshold=1.0, n_neighbours=2)
    # seed 0 grows 0, 1, 2; 3 cannot be reached (only backwards); then 3 and 4 alone
    np.testing.assert_array_equal(lab, [0, 0, 0, 1, 2])
    # point 1 over the curvature threshold joins but does not grow: 2 is cut off and seeds
    # its own region, which 3 (listing only 2, already taken) cannot join
    lab = region_growing_reference(
        nbr, n, np.array([0.0, 0.9, 0.2, 0.3, 0.4]), curvature_threshold=0.5, n_neighbours=2
    )
    np.testing.assert_array_equal(lab, [0, 0, 1, 2, 3])
    # the angle test is against the current point (smooth mode): a slow turn passes
    bend = np.array([[0, 0, 1.0], [0, np.sin(0.4), np.cos(0.4)], [0, np.sin(0.8), np.cos(0.8)]])
    lab = region_growing_reference(
        nbr[:3], bend, curv[:3], smoothness=0.5, n_neighbours=2, curvature_threshold=1.0
    )
    np.testing.assert_array_equal(lab, [0, 0, 0])
    lab = region_growing_reference(
        nbr[:3],
        bend,
        curv[:3],
        smoothness=0.5,
        n_neighbours=2,
        curvature_threshold=1.0,
        smooth_mode=False,
    )
    np.testing.assert_array_equal(lab, [0, 0, 1])
    # minimum size drops small regions whole
    lab = region_growing_reference(
        nbr, n, curv, curvature_threshold=1.0, n_neighbours=2, min_size=2
    )
    np.testing.assert_array_equal(lab, [0, 0, 0, -1, -1])


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**30), st.floats(0.02, 0.4), st.floats(0.05, 0.6))
def test_vectorised_equals_reference_on_random_graphs(seed, threshold, smoothness):
    rng = np.random.default_rng(seed)
    n, k = 300, 6
    p = rng.uniform(0, 1, (n, 3)) * [1, 1, 0.1]
    _, nbr = cKDTree(p).query(p, k)
    nbr = np.where(rng.random((n, k)) < 0.1, -1, nbr)  # holes in the lists
    normals = rng.normal([0, 0, 1], 0.3, (n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    curvature = rng.uniform(0, 0.33, n)
    valid = rng.random(n) > 0.05
    # min_size > 1 + k: the reference's last-resort regions of unreached points are dropped
    opts = dict(
        smoothness=smoothness, curvature_threshold=threshold, min_size=k + 2, n_neighbours=k
    )
    ref = region_growing_reference(nbr, normals, curvature, valid, **opts)
    seg = region_growing(nbr, normals, curvature, valid, max_iterations=300, **opts)
    assert bool(seg.converged)
    np.testing.assert_array_equal(np.asarray(seg.labels), ref)


def test_bad_input_is_masked():
    nbr = np.array([[0, 1], [1, 0], [2, 1]])
    normals = np.array([[0, 0, 1.0], [np.nan, 0, 1], [0, 0, 1]])
    seg = region_growing(nbr, normals, np.zeros(3), curvature_threshold=1.0, n_neighbours=2)
    labels = np.asarray(seg.labels)
    assert labels[1] == -1 and labels[0] >= 0
    with pytest.raises(ValueError, match="shape"):
        region_growing(np.zeros(3, int), normals, np.zeros(3))


def test_agreement_metric():
    a = np.array([0, 0, 1, 1, -1])
    assert agreement(a, np.array([5, 5, 7, 7, -1])) == 1.0
    assert agreement(a, np.array([5, 5, 5, 5, -1])) == 0.6


def test_converged_flag_reports_unfinished_growth():
    # a chain 0 -> 1 -> ... -> 199 of equal normals: label propagation with pointer jumping
    # needs about log2(200) rounds; one round leaves it unfinished and says so
    n = 200
    nbr = np.stack([np.arange(n), np.minimum(np.arange(n) + 1, n - 1)], 1)
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    curvature = np.linspace(0.0, 0.01, n)
    opts = dict(curvature_threshold=1.0, n_neighbours=2)
    short = region_growing(nbr, normals, curvature, max_iterations=1, **opts)
    assert not bool(short.converged)
    full = region_growing(nbr, normals, curvature, max_iterations=64, **opts)
    assert bool(full.converged)
    np.testing.assert_array_equal(np.asarray(full.labels), np.zeros(n))
    np.testing.assert_array_equal(
        np.asarray(full.labels), region_growing_reference(nbr, normals, curvature, **opts)
    )
