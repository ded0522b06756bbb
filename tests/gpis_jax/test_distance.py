"""`nearest_surface`: the signed distance to the map's nearest fused point."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scene_fixtures import SPHERE, K, new_map, sphere_frames
from scipy.spatial import cKDTree

from gpis_jax import integrate, nearest_surface


@pytest.fixture(scope="module")
def sphere_map():
    m = new_map()
    for depth, T in sphere_frames(8):  # all round
        m, _ = integrate(m, depth, K, T)
    return m


def test_nearest_point_and_sign_match_a_kd_tree(sphere_map, maybe_jit):
    m = sphere_map
    pts = np.asarray(m.points)[np.asarray(m.valid)]
    slots = np.flatnonzero(np.asarray(m.valid))
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.3, 0.3, (777, 3))  # not a multiple of the chunk
    got = maybe_jit(lambda m, x: nearest_surface(m, x, chunk=256))(m, jnp.asarray(x))
    d, i = cKDTree(pts).query(x)
    np.testing.assert_allclose(np.abs(np.asarray(got.distance)), d, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(got.index), slots[i])
    # the sign: outside the sphere (normals face the cameras, outwards) positive
    r = np.linalg.norm(x - np.asarray(SPHERE.centre), axis=1)
    clear = np.abs(r - SPHERE.radius) > 0.02
    sign = np.sign(np.asarray(got.distance))
    np.testing.assert_array_equal(sign[clear], np.sign(r - SPHERE.radius)[clear])


def test_it_is_metric_off_the_surface_where_the_gp_field_is_not(sphere_map):
    m = sphere_map
    rng = np.random.default_rng(1)
    n = rng.standard_normal((300, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for offset in (-0.05, -0.02, 0.01, 0.05, 0.2, 0.5):
        x = np.asarray(SPHERE.centre) + (SPHERE.radius + offset) * n
        d = np.asarray(nearest_surface(m, jnp.asarray(x)).distance)
        err = np.abs(d - offset)
        bound = 0.005 if abs(offset) <= 0.05 else 0.1 * abs(offset)
        assert np.mean(err) < bound / 2 and np.quantile(err, 0.95) < bound, (offset, err.max())


def test_vmap_over_query_sets_equals_a_loop_and_an_empty_map_is_flagged(sphere_map):
    m = sphere_map
    x = jnp.asarray(np.random.default_rng(2).uniform(-0.2, 0.2, (3, 50, 3)))
    batch = jax.vmap(lambda q: nearest_surface(m, q, chunk=64).distance)(x)
    for k in range(3):
        np.testing.assert_allclose(batch[k], nearest_surface(m, x[k], chunk=64).distance)
    empty = nearest_surface(new_map(), x[0])
    assert np.all(np.isposinf(np.asarray(empty.distance))) and np.all(np.asarray(empty.index) == -1)
    with pytest.raises(ValueError, match=r"\(Q, 3\)"):
        nearest_surface(m, x)


def test_gradient_matches_finite_differences_and_is_finite_on_a_point(sphere_map):
    m = sphere_map

    def f(x):
        return nearest_surface(m, x[None], chunk=8).distance[0]

    x = jnp.asarray([0.13, 0.02, -0.04])
    g = np.asarray(jax.grad(f)(x))
    h = 1e-7
    fd = [(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(3)]
    np.testing.assert_allclose(g, np.asarray(fd), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(g), 1.0, atol=1e-9)  # a distance's gradient
    on = m.points[int(np.flatnonzero(np.asarray(m.valid))[0])]
    assert np.all(np.isfinite(np.asarray(jax.grad(f)(on))))


def test_a_known_ground_plane_is_nearer_where_a_kd_tree_over_points_and_plane_says(
    sphere_map, maybe_jit
):
    m = sphere_map
    pts = np.asarray(m.points)[np.asarray(m.valid)]
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.3, 0.3, (300, 3))
    # and some inside the sphere just above the plane, where the ground is nearer but buried
    x[:20] = np.c_[rng.uniform(-0.03, 0.03, (20, 2)), rng.uniform(-0.055, -0.045, 20)]
    ground = -0.06  # through the sphere's lower part (radius 0.1 about the origin)
    got = maybe_jit(lambda m, x, g: nearest_surface(m, x, ground_z=g))(
        m, jnp.asarray(x), jnp.asarray(ground)
    )
    d_pts, _ = cKDTree(pts).query(x)
    signed = np.asarray(nearest_surface(m, jnp.asarray(x)).distance)
    height = x[:, 2] - ground
    nearer = np.abs(height) < d_pts
    plane = nearer & ((signed >= 0) | (height < 0))
    assert 30 < plane.sum() < 270
    assert np.sum(nearer & ~plane) > 3  # inside the sphere above the plane: the points decide
    want = np.where(plane, height, signed)
    np.testing.assert_allclose(np.asarray(got.distance), want, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(got.index)[plane], -2)
    np.testing.assert_allclose(np.asarray(got.normal)[plane], np.tile([0.0, 0.0, 1.0],
                                                                       (plane.sum(), 1)))
    np.testing.assert_allclose(np.asarray(got.point)[plane][:, 2], ground)
