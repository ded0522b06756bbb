"""Episode metrics of Tables 4.1 and 4.2: bricks picked, map coverage, falls and collisions.

- **bricks picked**: the share (%) of the pile's bricks picked during the episode;
- **map coverage**: the share (%) of the true pile's top surface that the map holds within a
  tolerance: a ground cell of the true pile (true height above `level`) is covered when the
  camera has observed it (a depth return of a fused frame fell in the cell, `observed_cells`)
  and the map's top surface there is within `tolerance` of the true height. This is one
  definition for every map: it reads the map only through its `MapView` height, and what was
  observed from the frames both maps fuse, not from either map's own notion of known (the GPIS
  variance, an OctoMap's share of hit voxel columns). Without `observed` (a map on its own),
  `surface_covered` falls back to the view's normalised variance below `known_variance`;
- **falls**: bricks that moved more than a threshold when another one was picked (the pile
  re-settles after each pick; `scenes` counts them);
- **collisions**: base poses whose disc overlaps the true pile footprint (the obstacle zone).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from nbv.grid import GroundGrid, cell_index, nearest
from nbv.mapview import MapView
from nbv.robot import depth_to_world

__all__ = [
    "EpisodeMetrics",
    "base_collides",
    "base_overlap",
    "bricks_picked_percent",
    "coverage_percent",
    "displaced",
    "observed_cells",
    "surface_covered",
]


class EpisodeMetrics(eqx.Module):
    """Per-cycle metrics of an episode (leading axes ``[scenes,] cycles``).

    **Fields:** `bricks_percent`, `coverage_percent` (after each cycle, %); `falls` (bricks that
    fell in each cycle's pick); `collision` (whether the base's move of the cycle collided);
    `picked` (whether the cycle's pick succeeded); `status` (`nbv.status` of the cycle's NBV).
    """

    bricks_percent: Float[Array, "*batch T"]
    coverage_percent: Float[Array, "*batch T"]
    falls: Int[Array, "*batch T"]
    collision: Bool[Array, "*batch T"]
    picked: Bool[Array, "*batch T"]
    status: Int[Array, "*batch T"]


def bricks_picked_percent(picked: Bool[Array, " B"], present: Bool[Array, " B"]) -> Array:
    """Percentage of the `present` bricks (the initial pile) that were `picked`."""
    total = jnp.sum(present)
    count = jnp.sum(picked & present)
    return jnp.where(total > 0, 100.0 * count / jnp.maximum(total, 1), 0.0)


def surface_covered(
    view: MapView,
    true_height: Float[Array, "H W"],
    *,
    level: float = 0.03,
    tolerance: float = 0.05,
    known_variance: float = 0.5,
    observed: Bool[Array, "H W"] | None = None,
) -> tuple[Bool[Array, "H W"], Bool[Array, "H W"]]:
    """``(covered, pile)``: the true pile's cells, and those the map holds within tolerance.

    `true_height` is on `view.grid`. A pile cell is covered when the map's height there is
    within `tolerance` of the truth and the cell was `observed` (`observed_cells` of the frames
    the map fused: the same for every map given the same frames); without `observed`, when the
    view's normalised variance is below `known_variance` (a map's own notion of known).
    """
    pile = true_height > level
    close = jnp.abs(view.height - true_height) <= tolerance
    known = view.variance < known_variance if observed is None else observed
    return pile & close & known, pile


def observed_cells(
    grid: GroundGrid,
    depth: Float[Array, "H W"],
    K: Float[Array, "3 3"],
    T_world_cam: Float[Array, "4 4"],
) -> Bool[Array, "Gy Gx"]:
    """The ground cells of `grid` holding at least one return of a z-depth frame (0: none): the
    world ``(x, y)`` of each return's point, binned; returns off the grid are dropped."""
    points, valid = depth_to_world(depth, K, T_world_cam)
    xy = points.reshape(-1, 3)[:, :2]
    rel = (xy - grid.origin[None, :]) / grid.resolution
    ny, nx = grid.shape
    on = valid.reshape(-1) & jnp.all((rel >= 0) & (rel < jnp.asarray([[nx, ny]], rel.dtype)), -1)
    row, col = jax.vmap(lambda p: cell_index(grid, p))(xy)
    flat = jnp.where(on, row * nx + col, ny * nx)
    hit = jnp.zeros(ny * nx + 1, bool).at[flat].set(True)
    return hit[:-1].reshape(grid.shape)


def coverage_percent(view: MapView, true_height: Float[Array, "H W"], **kwargs) -> Array:
    """Map coverage (%) of the true pile top surface (100 when there is no pile left)."""
    covered, pile = surface_covered(view, true_height, **kwargs)
    total = jnp.sum(pile)
    return jnp.where(total > 0, 100.0 * jnp.sum(covered) / jnp.maximum(total, 1), 100.0)


def base_overlap(
    grid: GroundGrid,
    true_height: Float[Array, "H W"],
    xy: Float[Array, "2"],
    base_radius: float | Array,
    *,
    level: float = 0.03,
) -> Int[Array, ""]:
    """How many of the base disc's 33 samples at `xy` (centre, 2 rings of 16) stand on the
    footprint (height above `level`): 0 when the disc is clear."""
    angles = jnp.linspace(0.0, 2 * jnp.pi, 16, endpoint=False)
    ring = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
    offsets = jnp.concatenate([jnp.zeros((1, 2)), 0.5 * base_radius * ring, base_radius * ring])
    heights = jax.vmap(lambda p: nearest(grid, true_height, p))(xy[None, :] + offsets)
    return jnp.sum(heights > level).astype(jnp.int32)


def base_collides(
    grid: GroundGrid,
    true_height: Float[Array, "H W"],
    xy: Float[Array, "2"],
    base_radius: float | Array,
    *,
    level: float = 0.03,
) -> Bool[Array, ""]:
    """Whether the base disc at `xy` overlaps the true pile footprint (`base_overlap` > 0)."""
    return base_overlap(grid, true_height, xy, base_radius, level=level) > 0


def displaced(
    before: Float[Array, "B 3"],
    after: Float[Array, "B 3"],
    considered: Bool[Array, " B"],
    threshold: float = 0.05,
) -> Int[Array, ""]:
    """Bricks among `considered` whose centre moved more than `threshold` metres."""
    d = after - before
    moved = jnp.sum(d * d, -1) > threshold**2
    return jnp.sum(moved & considered).astype(jnp.int32)
