"""Fusion of analytic depth frames: back-projection, normals and noise against numpy oracles;
fused points on the true surface with the true normals; bad frames and poses."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scene_fixtures import SHAPE, SPHERE, K, new_map, sphere_frames

from gpis_jax._camera import backproject
from gpis_jax.fusion import (
    FusionConfig,
    NoiseModel,
    frame_normals,
    integrate,
    measurement_noise,
    observe_frame,
)
from paper_figs._analytic_scenes import Ground, Scene, look_at, render_depth


def test_backprojection_matches_the_pinhole_model_and_masks_bad_pixels():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 2.0, SHAPE)
    bad = rng.random(SHAPE) < 0.2
    depth[bad] = rng.choice([0.0, np.nan, np.inf, -1.0], size=bad.sum())
    points, valid = jax.jit(lambda d: backproject(d, jnp.asarray(K), max_depth=1.9))(depth)
    np.testing.assert_array_equal(valid, ~bad & (depth < 1.9))
    v, u = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    z = np.where(np.asarray(valid), depth, 0)
    want = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    np.testing.assert_allclose(points, want, rtol=1e-12, atol=1e-15)


def incidence(p, n, poses):
    """The smallest angle (degrees) between the normals and the rays to the cameras."""
    cos = [np.sum(n * (T[:3, 3] - p), 1) / np.linalg.norm(T[:3, 3] - p, axis=1) for T in poses]
    return np.degrees(np.arccos(np.clip(np.max(cos, 0), -1, 1)))


@jax.jit
def normals_of(depth):
    return frame_normals(*backproject(depth, jnp.asarray(K)), K[0, 0])


def test_normals_of_a_plane_are_exact_and_face_the_camera():
    T = look_at((0.2, -0.5, 0.4), (0.0, 0.0, 0.0))
    depth = render_depth(Scene((Ground(0.0),)), K, SHAPE, T)
    normals, ok = normals_of(depth)
    near = (depth > 0) & (depth < 1.5)  # far away, grazing steps exceed `max_slope`: cut
    assert np.asarray(ok)[near].mean() > 0.98
    want = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # the ground's up in the camera frame
    np.testing.assert_allclose(np.asarray(normals)[np.asarray(ok)], np.broadcast_to(want, (
        int(np.sum(ok)), 3)), atol=1e-9)


def test_normals_of_a_sphere_follow_the_true_normals_and_skip_silhouette_jumps():
    depth, T = sphere_frames()[0]
    points, valid = backproject(jnp.asarray(depth), jnp.asarray(K))
    normals, ok = normals_of(depth)
    ok = np.asarray(ok)
    p_world = np.asarray(points)[ok] @ T[:3, :3].T + T[:3, 3]
    true = p_world / np.linalg.norm(p_world, axis=1, keepdims=True)
    got = np.asarray(normals)[ok] @ T[:3, :3].T
    angle = np.degrees(np.arccos(np.clip(np.sum(got * true, 1), -1, 1)))
    # Central differences tilt at grazing views near the silhouette (there the noise model
    # takes over); away from it they are accurate.
    frontal = incidence(p_world, true, [T]) < 70
    assert np.median(angle) < 0.5 and np.percentile(angle[frontal], 95) < 2
    assert ok.sum() >= 0.9 * np.asarray(valid).sum()


def gpismap_noise(p, n, s0=1e-3, g0=1e-2, r0=1.0, min_cos=0.1):
    """GPisMap3's evalPoints noise, written out per point."""
    out = []
    for pi, ni in zip(p, n, strict=True):
        dist = np.linalg.norm(pi)
        view = max(-(pi @ ni) / dist, min_cos)
        view_noise = s0 * (1 - view**2) / view**2
        noise = s0 * min(max(dist / r0, 1.0), 100.0) + view_noise
        out.append((noise, min(max(g0 + 0.1 * view_noise, g0), 1.0)))
    return np.array(out).T


def test_noise_is_gpismaps_range_and_incidence_model():
    rng = np.random.default_rng(1)
    p = rng.uniform(-1, 1, (50, 3)) + np.array([0.0, 0.0, 1.5])
    n = rng.standard_normal((50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n *= -np.sign(np.sum(n * p, 1))[:, None]  # facing the camera
    value, grad = measurement_noise(p, n, NoiseModel())
    want_value, want_grad = gpismap_noise(p, n)
    np.testing.assert_allclose(value, want_value, rtol=1e-12)
    np.testing.assert_allclose(grad, want_grad, rtol=1e-12)
    # Grazing views are noisier than frontal ones.
    tilted = np.array([0.0, -0.5, -1.0]) / np.sqrt(1.25)
    front, graze = measurement_noise(np.array([[0.0, 0, 1], [0, 0, 1]]),
                                     np.array([[0.0, 0, -1], tilted]), NoiseModel())
    assert front[1] > front[0] and graze[1] > graze[0]


def test_fused_sphere_points_lie_on_the_surface_with_true_normals():
    m = new_map()
    for depth, T in sphere_frames():
        m, stats = integrate(m, depth, K, T)
    valid = np.asarray(m.valid)
    p = np.asarray(m.points)[valid]
    n = np.asarray(m.normals)[valid]
    assert len(p) > 150 and int(m.dropped) == 0
    radius = np.linalg.norm(p - np.asarray(SPHERE.centre), axis=1)
    np.testing.assert_allclose(radius, SPHERE.radius, atol=1e-9)
    true = (p - np.asarray(SPHERE.centre)) / radius[:, None]
    angle = np.degrees(np.arccos(np.clip(np.sum(n * true, 1), -1, 1)))
    frontal = incidence(p, true, [T for _, T in sphere_frames()]) < 70
    assert np.median(angle) < 0.5 and np.percentile(angle[frontal], 95) < 2
    # One point per leaf voxel.
    vox = np.floor((p - np.asarray(m.origin)) / float(m.leaf)).astype(int)
    assert len(np.unique(vox, axis=0)) == len(p)
    assert int(stats.points) == len(p)


def test_integrating_the_same_frame_again_merges_instead_of_adding():
    (depth, T), *_ = sphere_frames()
    m, first = integrate(new_map(), depth, K, T)
    m2, again = integrate(m, depth, K, T)
    assert int(again.points) == int(first.points)
    assert int(again.removed) == 0  # its own points are on the measured surface
    valid = np.asarray(m2.valid)
    radius = np.linalg.norm(np.asarray(m2.points)[valid], axis=1)
    np.testing.assert_allclose(radius, SPHERE.radius, atol=1e-9)
    # Fusion lowered the noise of the points seen twice.
    assert np.all(np.asarray(m2.noise)[valid] <= np.asarray(m.noise)[valid] + 1e-15)


def test_bad_pixels_are_masked_and_empty_frames_change_nothing():
    (depth, T), *_ = sphere_frames()
    m, ref = integrate(new_map(), depth, K, T)
    noisy = depth.copy()
    rng = np.random.default_rng(2)
    holes = (rng.random(SHAPE) < 0.1) & (depth > 0)
    noisy[holes] = np.nan
    noisy[~(depth > 0)] = rng.choice([0.0, np.inf, np.nan], size=int((~(depth > 0)).sum()))
    m2, stats = integrate(new_map(), noisy, K, T)
    assert 0 < int(stats.observed) < int(ref.observed)
    valid = np.asarray(m2.valid)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(m2.points)[valid], axis=1),
                               SPHERE.radius, atol=1e-9)
    for empty in (np.zeros(SHAPE), np.full(SHAPE, np.nan), np.full(SHAPE, np.inf)):
        m3, stats = integrate(m, empty, K, T)
        assert int(stats.observed) == 0 and int(stats.removed) == 0
        np.testing.assert_array_equal(m3.points, m.points)
        np.testing.assert_array_equal(m3.clusters.alpha, m.clusters.alpha)


def test_bad_poses_and_intrinsics_are_clear_errors_eagerly_and_under_jit():
    (depth, T), *_ = sphere_frames()
    bad = T.copy()
    bad[0, 3] = np.nan
    m = new_map()
    with pytest.raises(ValueError, match="not finite"):
        integrate(m, depth, K, bad)
    with pytest.raises(Exception, match="not finite"):
        jax.block_until_ready(jax.jit(lambda m, T: integrate(m, depth, K, T)[0].points)(m, bad))
    with pytest.raises(ValueError, match="4x4"):
        integrate(m, depth, K, T[:3])
    # a scaled rotation, a reflection and a projective bottom row are not rigid
    scaled, mirrored, projective = T.copy(), T.copy(), T.copy()
    scaled[:3, :3] *= 1.1
    mirrored[:3, 0] *= -1
    projective[3, 0] = 0.1
    for bad_pose in (scaled, mirrored, projective):
        with pytest.raises(ValueError, match="not a rigid transform"):
            integrate(m, depth, K, bad_pose)
    with pytest.raises(Exception, match="not a rigid transform"):
        jax.block_until_ready(
            jax.jit(lambda m, T: integrate(m, depth, K, T)[0].points)(m, scaled)
        )
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        integrate(m, depth[0], K, T)
    with pytest.raises(ValueError, match="fx, fy > 0"):
        integrate(m, depth, np.zeros((3, 3)), T)
    mirrored_k = np.array(K, float)
    mirrored_k[0, 0] *= -1
    for bad_k in (mirrored_k, np.zeros((3, 3))):  # traced: a run-time error, not a mirror
        with pytest.raises(Exception, match="fx, fy > 0"):
            jax.block_until_ready(
                jax.jit(lambda m, k: integrate(m, depth, k, T)[0].points)(m, jnp.asarray(bad_k))
            )


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_observe_frame_gives_one_row_per_pixel_in_the_world_frame(dtype):
    (depth, T), *_ = sphere_frames()
    obs = observe_frame(depth, K, T, config=FusionConfig(max_depth=0.55), dtype=dtype)
    assert obs.points.shape == (SHAPE[0] * SHAPE[1], 3) and obs.points.dtype == dtype
    valid = np.asarray(obs.valid)
    assert valid.sum() > 0 and np.all(depth.reshape(-1)[valid] < 0.55)
    p = np.asarray(obs.points, np.float64)[valid]
    tol = 1e-9 if dtype == jnp.float64 else 2e-6
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), SPHERE.radius, atol=tol)
    true = p / np.linalg.norm(p, axis=1, keepdims=True)
    n = np.asarray(obs.normals, np.float64)[valid]
    angle = np.degrees(np.arccos(np.clip(np.sum(n * true, 1), -1, 1)))
    assert np.median(angle) < 0.5


def test_re_observing_a_converged_surface_changes_and_refits_nothing():
    (depth, T), *_ = sphere_frames()
    # The first fusion lifts both noise variances to these floors; then nothing changes.
    config = FusionConfig(min_noise=0.05, min_grad_noise=0.5)
    m, _ = integrate(new_map(), depth, K, T, config=config)
    m, _ = integrate(m, depth, K, T, config=config)
    again, stats = integrate(m, depth, K, T, config=config)  # nothing left to change
    assert int(stats.points) == int(m.num_points)
    np.testing.assert_array_equal(again.points, m.points)
    np.testing.assert_array_equal(again.noise, m.noise)
    for a, b in zip(jax.tree.leaves(again.clusters), jax.tree.leaves(m.clusters), strict=True):
        np.testing.assert_array_equal(a, b)
