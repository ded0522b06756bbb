"""Marching cubes of analytic and GPIS spheres (checked with open3d's mesh measures), variance
masks, and PLY files read back with open3d."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from gpis_jax.fields import fit_classic
from gpis_jax.kernels import Matern32
from gpis_jax.mesh import (
    Mesh,
    evaluate_grid,
    field_mesh,
    grid_points,
    marching_cubes,
    write_ply,
)

o3d = pytest.importorskip("open3d")
pytest.importorskip("skimage")

LOWER, UPPER = np.full(3, -0.15), np.full(3, 0.15)


def o3d_mesh(mesh: Mesh):
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices.astype(np.float64)),
                                     o3d.utility.Vector3iVector(mesh.faces))


def test_marching_cubes_of_an_analytic_sphere():
    shape = (41, 41, 41)
    pts = np.asarray(grid_points(LOWER, UPPER, shape))
    sdf = np.linalg.norm(pts - [0.01, 0.0, -0.02], axis=-1) - 0.1
    mesh = marching_cubes(sdf, LOWER, UPPER)
    radius = np.linalg.norm(mesh.vertices - [0.01, 0.0, -0.02], axis=1)
    assert np.max(np.abs(radius - 0.1)) < 0.1 * 0.3 / 40  # a tenth of a voxel
    tri = o3d_mesh(mesh)
    assert tri.is_watertight() and tri.is_orientable()
    np.testing.assert_allclose(tri.get_volume(), 4 / 3 * np.pi * 0.1**3, rtol=0.02)
    np.testing.assert_allclose(tri.get_surface_area(), 4 * np.pi * 0.1**2, rtol=0.02)
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    outward = np.sum(np.cross(b - a, c - a) * ((a + b + c) / 3 - [0.01, 0.0, -0.02]), 1)
    assert np.all(outward > 0)  # counter-clockwise seen from outside
    assert np.all(np.sum(mesh.normals * (mesh.vertices - [0.01, 0.0, -0.02]), 1) > 0)


def test_a_volume_that_never_crosses_the_level_gives_an_empty_mesh():
    mesh = marching_cubes(np.ones((4, 5, 6)), LOWER, UPPER)
    assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)
    with pytest.raises(ValueError, match="non-finite"):
        marching_cubes(np.full((3, 3, 3), np.nan), LOWER, UPPER)
    with pytest.raises(ValueError, match="upper > lower"):
        marching_cubes(np.ones((3, 3, 3)), UPPER, LOWER)


def test_field_mesh_of_a_gpis_sphere_and_its_variance_mask():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(100, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    field = fit_classic(Matern32(0.1), 0.1 * n, n, 1e-5, normal_noise=1e-4)
    mesh = field_mesh(field, LOWER, UPPER, (21, 21, 21))
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert np.sqrt(np.mean((radius - 0.1) ** 2)) < 1e-3
    cos = np.sum(mesh.normals * mesh.vertices / radius[:, None], 1)
    assert np.median(cos) > np.cos(np.radians(1.0))
    assert o3d_mesh(mesh).is_watertight()

    half = n[n[:, 2] > 0][:40]  # only the upper hemisphere observed
    field = fit_classic(Matern32(0.05), 0.1 * half, half, 1e-5, normal_noise=1e-4)
    masked = field_mesh(field, LOWER, UPPER, (21, 21, 21), max_variance=0.05)
    assert len(masked.faces) > 0 and np.all(masked.vertices[:, 2] > -0.03)


def test_evaluate_grid_in_batches_equals_direct_evaluation():
    shape = (5, 6, 7)
    got = evaluate_grid(lambda x, c: (jnp.sum((x - c) ** 2), x[0]), LOWER, UPPER, shape,
                        args=(jnp.array([0.1, 0.0, 0.0]),), batch_size=16)
    pts = np.asarray(grid_points(LOWER, UPPER, shape))
    np.testing.assert_allclose(got[0], np.sum((pts - [0.1, 0, 0]) ** 2, -1), rtol=1e-12)
    np.testing.assert_allclose(got[1], pts[..., 0], rtol=1e-12)
    assert pts.shape == (5, 6, 7, 3)
    np.testing.assert_allclose(pts[0, 0, 0], LOWER)
    np.testing.assert_allclose(pts[-1, -1, -1], UPPER)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_mesh_round_trips_through_open3d(tmp_path, binary):
    rng = np.random.default_rng(1)
    verts = rng.uniform(-1, 1, (30, 3)).astype(np.float32)
    faces = rng.integers(0, 30, (20, 3)).astype(np.int32)
    normals = rng.normal(size=(30, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    colors = rng.integers(0, 256, (30, 3)).astype(np.uint8)
    path = write_ply(tmp_path / "m.ply", verts, faces, normals=normals, colors=colors,
                     binary=binary)
    header = path.read_bytes()[:60]
    assert (b"binary_little_endian" in header) == binary
    tri = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_array_equal(np.asarray(tri.vertices), verts)
    np.testing.assert_array_equal(np.asarray(tri.triangles), faces)
    np.testing.assert_array_equal(np.asarray(tri.vertex_normals), normals)
    np.testing.assert_allclose(np.asarray(tri.vertex_colors) * 255, colors, atol=1e-6)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_point_cloud_round_trips_through_open3d(tmp_path, binary):
    verts = np.random.default_rng(2).normal(size=(12, 3))
    path = write_ply(tmp_path / "p.ply", verts, colors=np.full((12, 3), 0.5), binary=binary)
    cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(cloud.points), verts.astype(np.float32))
    np.testing.assert_allclose(np.asarray(cloud.colors), 128 / 255)


def test_ply_rejects_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match="vertices"):
        write_ply(tmp_path / "x.ply", np.zeros((3, 2)))
    with pytest.raises(ValueError, match="out of range"):
        write_ply(tmp_path / "x.ply", np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="integer"):
        write_ply(tmp_path / "x.ply", np.zeros((3, 3)), np.array([[0.0, 1, 2]]))


def test_a_map_sampled_on_a_grid_queries_cluster_cells_only_and_meshes_its_sphere():
    from gpis_jax import ClassicField, create_map, map_mesh, map_values, query_map, sample_map
    from gpis_jax.map import add_points

    rng = np.random.default_rng(0)
    leaf = 0.0125
    v = rng.standard_normal((4000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = 0.05 * v
    _, first = np.unique(np.floor((p + 0.1) / leaf).astype(int), axis=0, return_index=True)
    p, v = p[np.sort(first)], v[np.sort(first)]
    m = create_map(np.full(3, -0.1), np.full(3, 0.1), kernel=Matern32(0.04),
                   field=ClassicField(), cell=0.05, leaf_per_cell=4, max_points=1024,
                   max_clusters=64, cluster_points=24, dtype=jnp.float64)
    k = len(p)
    m = add_points(m, p, v, np.full(k, 1e-4), np.full(k, 1e-3), np.ones(k, bool),
                   np.zeros(k, bool))
    volume = sample_map(m, np.full(3, -0.1), np.full(3, 0.1), 0.01, chunk=512)
    assert volume.distance.shape == (21, 21, 21) and 0.0 < volume.queried < 1.0
    # the points queried read as `query_map` does, the others are empty space
    x = np.stack(np.meshgrid(*[np.linspace(-0.1, 0.1, 21)] * 3, indexing="ij"), -1)
    cells = np.floor((x + 0.1) / 0.05).astype(int)
    inside = np.all((cells >= 0) & (cells < 4), -1)  # the upper face lies outside the grid
    cells = np.clip(cells, 0, 3)
    held = inside & (np.asarray(m.cluster_slot)[cells[..., 0], cells[..., 1], cells[..., 2]] >= 0)
    assert np.all(volume.distance[~held] == 0.01) and np.all(volume.variance[~held] == 1.0)
    some = x[held][::37]
    direct = query_map(m, jnp.asarray(some))
    np.testing.assert_allclose(volume.distance[held][::37], np.asarray(direct.distance),
                               rtol=1e-9, atol=1e-12)
    d, var = map_values(m, some, chunk=64)  # other padding, same values
    np.testing.assert_allclose(d, np.asarray(direct.distance), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(var, np.asarray(direct.variance), rtol=1e-9, atol=1e-12)
    mesh, vertex_variance = map_mesh(m, np.full(3, -0.1), np.full(3, 0.1), 0.01, chunk=512)
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert len(radius) > 100 and vertex_variance.shape == radius.shape
    assert np.median(np.abs(radius - 0.05)) < 2e-3
