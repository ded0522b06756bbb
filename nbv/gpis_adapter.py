"""The dynamic GPIS map (`gpis_jax`) as NBV reads and updates it.

- `GPISMapSpec`: the map's size and kernel for a pile scene (`create_gpis_map` builds it);
- `update_gpis_map`: one depth frame fused into the map (`gpis_jax.fusion.integrate`: mapped
  points the frame sees through are removed first, the dynamic part, then the frame's points
  are merged and their clusters refitted);
- `forget_box`: the points of an object the robot has picked removed from the map. The camera
  under the arm cannot carve out everything a pick took away: a mapped point is removed only when
  a pixel's ray measures a surface behind it, and from a camera 0.6 m high a ray through a point
  of the pile's upper layers runs on over the ground past the sensor's range (no return, so the
  test abstains). The robot knows what it picked and where (the grasp, the brick's tag), so the
  points inside that brick's box leave the map with it (the green training points of the
  removed object in Fig. 4.1);
- `gpis_map_view`: the map's `MapView` on a ground grid. The top surface of each ground cell is
  the highest mapped (non-virtual) surface point over it, 0 where there is none; at that surface
  point the map is queried (`gpis_jax.map.query_map`) for its variance, normalised by the kernel's
  prior variance, and for the gradient of its variance, whose norm ``|∇σ²|`` over the prior is
  the uncertainty-gradient frontier score (`gpis_jax.frontier_score` defines it for one GP;
  the map blends its clusters' values the same way it blends their variances).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from gpis_jax.fusion import FusionConfig, integrate
from gpis_jax.kernels import Matern32
from gpis_jax.map import ClassicField, GPISMap, create_map, query_map, remove_points
from nbv.grid import GroundGrid, cell_centres
from nbv.mapview import MapView

__all__ = [
    "GPISMapSpec",
    "create_gpis_map",
    "empty_view",
    "forget_box",
    "gpis_map_view",
    "in_object_box",
    "update_gpis_map",
]


class GPISMapSpec(eqx.Module):
    """Size, kernel and fusion options of the GPIS map of a pile scene.

    **Fields:** `cell` (cluster cell side, m), `leaf_per_cell`, `max_points`, `max_clusters`,
    `cluster_points`, `query_block` (capacities, static); `scale` (Matern-3/2 length scale, m);
    `height` (top of the mapped box, m); `fusion` (`gpis_jax.fusion.FusionConfig`; by
    default rays without a return clear the space over the ground plane z = 0 up to the
    sensor's 3.5 m range, `gpis_jax.dynamic`).
    """

    cell: float = eqx.field(static=True, default=0.2)
    leaf_per_cell: int = eqx.field(static=True, default=4)
    max_points: int = eqx.field(static=True, default=8192)
    max_clusters: int = eqx.field(static=True, default=1024)
    cluster_points: int = eqx.field(static=True, default=16)
    query_block: int = eqx.field(static=True, default=8)
    scale: float = eqx.field(static=True, default=0.1)
    height: float = eqx.field(static=True, default=1.2)
    # The piles stand on flat ground at z = 0: rays without a return cleared the space above it.
    fusion: FusionConfig = FusionConfig(max_depth=3.5, ground_z=0.0)


def create_gpis_map(grid: GroundGrid, spec: GPISMapSpec | None = None, dtype=None) -> GPISMap:
    """An empty GPIS map over the grid's area, from just below the ground to `spec.height`."""
    spec = GPISMapSpec() if spec is None else spec
    lower = jnp.concatenate([grid.origin, jnp.asarray([-0.1])])
    upper = jnp.concatenate([grid.origin + grid.extent, jnp.asarray([spec.height])])
    return create_map(
        lower,
        upper,
        kernel=Matern32(scale=spec.scale),
        field=ClassicField(),
        cell=spec.cell,
        leaf_per_cell=spec.leaf_per_cell,
        max_points=spec.max_points,
        max_clusters=spec.max_clusters,
        cluster_points=spec.cluster_points,
        query_block=spec.query_block,
        dtype=dtype,
    )


def update_gpis_map(
    m: GPISMap,
    depth: Float[Array, "H W"],
    K: Float[Array, "3 3"],
    t_world_cam: Float[Array, "4 4"],
    spec: GPISMapSpec | None = None,
) -> GPISMap:
    """Fuse one depth frame (0 = no return) into the map, removing what it sees through."""
    spec = GPISMapSpec() if spec is None else spec
    dtype = m.dtype
    m, _ = integrate(
        m, depth.astype(dtype), K.astype(dtype), t_world_cam.astype(dtype), config=spec.fusion
    )
    return m


def in_object_box(
    points: Float[Array, "N 3"],
    centre: Float[Array, "3"],
    rotation: Float[Array, "3 3"],
    extents: Float[Array, "3"],
    margin: float | Array = 0.03,
) -> Bool[Array, " N"]:
    """World `points` on or inside an object's box, but not on what it rested on.

    A point ``p`` belongs to the box of centre ``c``, world-from-object `rotation` ``R`` and full
    `extents` ``e`` when ``|Rᵀ(p - c)|_i ≤ e_i / 2 + margin`` on every axis (`margin` takes in
    the measurement noise and the map's leaf voxels), unless it lies within `margin` above the
    box's lowest point, ``p_z < c_z - h + margin`` with ``h = Σ_i |R_{zi}| e_i / 2`` the box's
    vertical half-height: there the top of the brick below (or the ground) was measured, which
    stays when this one is lifted off it.
    """
    half = extents / 2
    local = (points - centre[None]) @ rotation  # rows: Rᵀ(p - c)
    inside = jnp.all(jnp.abs(local) <= (half + margin)[None], axis=-1)
    bottom = centre[2] - jnp.sum(jnp.abs(rotation[2]) * half)
    return inside & (points[:, 2] >= bottom + margin)


def forget_box(
    m: GPISMap,
    centre: Float[Array, "3"],
    rotation: Float[Array, "3 3"],
    extents: Float[Array, "3"],
    forget: Bool[Array, ""],
    *,
    margin: float | Array = 0.03,
) -> GPISMap:
    """The map without its points in the object's box (`in_object_box`), if `forget` (else
    unchanged); the clusters that lose points are refitted."""
    dtype = m.dtype
    inside = in_object_box(
        m.points, centre.astype(dtype), rotation.astype(dtype), extents.astype(dtype), margin
    )
    return remove_points(m, inside & m.valid & forget)


def _top_surface(m: GPISMap, grid: GroundGrid) -> Float[Array, "H W"]:
    ny, nx = grid.shape
    ok = m.valid & ~m.virtual
    col = jnp.floor((m.points[:, 0] - grid.origin[0]) / grid.resolution).astype(jnp.int32)
    row = jnp.floor((m.points[:, 1] - grid.origin[1]) / grid.resolution).astype(jnp.int32)
    inside = ok & (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
    flat = jnp.where(inside, row * nx + col, ny * nx)  # out-of-grid points go to a spill slot
    top = jnp.zeros(ny * nx + 1, m.points.dtype).at[flat].max(m.points[:, 2])
    return jnp.maximum(top[:-1], 0.0).reshape(grid.shape)


def gpis_map_view(m: GPISMap, grid: GroundGrid, *, blend: int = 2) -> MapView:
    """The map's top surface, normalised variance and frontier score on `grid` (module docs)."""
    height = _top_surface(m, grid)
    surface = jnp.concatenate([cell_centres(grid).astype(m.dtype), height[..., None]], -1)
    sample = query_map(m, surface.reshape(-1, 3), blend=blend)
    zero = jnp.zeros(3, m.dtype)
    prior = m.kernel.evaluate(zero, zero)
    variance = jnp.clip(sample.variance / prior, 0.0, 1.0).reshape(grid.shape)
    g = sample.grad_variance
    sq = jnp.sum(g * g, -1)
    safe = jnp.where(sq > 0, sq, 1.0)  # double-where: finite gradient where the field is flat
    frontier = (jnp.where(sq > 0, jnp.sqrt(safe), 0.0) / prior).reshape(grid.shape)
    return MapView(grid, height, variance, frontier)


def empty_view(grid: GroundGrid) -> MapView:
    """The view of a map with nothing in it: bare ground, everything unknown."""
    z = jnp.zeros(grid.shape)
    return MapView(grid, z, jnp.ones(grid.shape), z)
