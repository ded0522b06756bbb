"""Episode metrics of Tables 4.1 and 4.2: bricks picked, map coverage, falls and collisions.

- **bricks picked**: the share (%) of the pile's bricks picked during the episode;
- **map coverage**: the share (%) of the true pile's top surface that the map holds within a
  tolerance: a ground cell of the true pile (true height above `level`) is covered when the map
  knows it (normalised variance below `known_variance`) and the map's height there is within
  `tolerance` of the true height. The same definition serves the GPIS map and the OctoMap
  baselines, both read through a `MapView`;
- **falls**: bricks that moved more than a threshold when another one was picked (the pile
  re-settles after each pick; `scenes` counts them);
- **collisions**: base poses whose disc overlaps the true pile footprint (the obstacle zone).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from nbv.grid import GroundGrid, nearest
from nbv.mapview import MapView

__all__ = [
    "EpisodeMetrics",
    "base_collides",
    "base_overlap",
    "bricks_picked_percent",
    "coverage_percent",
    "displaced",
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
) -> tuple[Bool[Array, "H W"], Bool[Array, "H W"]]:
    """``(covered, pile)``: the true pile's cells, and those the map holds within tolerance.

    `true_height` is on `view.grid`.
    """
    pile = true_height > level
    close = jnp.abs(view.height - true_height) <= tolerance
    known = view.variance < known_variance
    return pile & close & known, pile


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
