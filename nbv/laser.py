"""The base's planar laser scanner: the obstacles a mobile base sees at its own height.

The thesis' MP-700 base carries a SICK S300 laser scanner (Chapter 3, Experiment 3) for its
navigation; the RGB-D camera under the arm sees the pile's surface but hardly the ground around
the base. Without the scan a base would drive into the parts of a large pile the camera has not
yet seen (its candidates beyond "imaginary" segments stand in unknown space). The scan is a ring
of rays in a horizontal plane at `LaserSpec.height` above the ground, cast over the *true*
height map (it is a sensor); a ray stops at the first cell taller than the plane.
`update_obstacles` keeps a grid of the obstacles seen: cells a ray crossed are cleared (a
picked brick no longer blocks), cells it stopped at are set.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from checks import check_count, check_finite, check_options, is_concrete
from nbv.grid import GroundGrid, cell_index, inside_grid

__all__ = ["LaserSpec", "laser_scan", "update_obstacles"]


class LaserSpec(eqx.Module):
    """A planar 360-degree scan (the base's two S300 scanners together).

    **Fields:** `height` (scan plane above the ground, m: under the 0.2 m of a brick lying
    flat, so that every brick is seen); `max_range` (m); `rays` (static, beams over the full
    turn); `samples` (static, samples per beam, evenly up to `max_range`). Concrete numbers
    are checked when the spec is made: `height` finite and >= 0, `max_range` finite and > 0,
    `rays` and `samples` integers >= 1.
    """

    height: float | Array = 0.1
    max_range: float | Array = 4.0
    rays: int = eqx.field(static=True, default=360)
    samples: int = eqx.field(static=True, default=80)

    def __check_init__(self):
        check_count(self.rays, "LaserSpec.rays", 1)
        check_count(self.samples, "LaserSpec.samples", 1)
        check_options("LaserSpec",
                      height=(self.height, lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0"),
                      max_range=(self.max_range, lambda v: np.isfinite(v) & (v > 0),
                                 "finite and > 0"))


def laser_scan(
    grid: GroundGrid,
    true_height: Float[Array, "H W"],
    pose: Float[Array, "3"],
    spec: LaserSpec,
) -> tuple[Bool[Array, "H W"], Bool[Array, "H W"]]:
    """One scan from base pose ``(x, y, yaw)`` over the true height map (one scene).

    Beam ``k`` points at angle ``yaw + 2 pi k / rays``; sample ``m`` lies ``(m + 1) / samples
    * max_range`` out. A beam ends at its first sample on the grid whose cell is taller than
    `spec.height`, or at the grid's edge or its range.

    **Returns:** ``(hit, free)``, `bool[H, W]` each: the cells where a beam ended on an obstacle,
    and the cells beams crossed before ending (never a hit cell). **Raises:** `ValueError` for
    a concrete `pose` that is not finite (a NaN pose would see nothing; a traced one is not
    checked).
    """
    if is_concrete(pose):
        check_finite(pose, "laser_scan: pose")
    angles = pose[2] + jnp.arange(spec.rays) * (2 * jnp.pi / spec.rays)
    directions = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
    t = (jnp.arange(spec.samples) + 1.0) * (spec.max_range / spec.samples)
    points = pose[None, None, :2] + t[None, :, None] * directions[:, None, :]  # [R, M, 2]
    flat = points.reshape(-1, 2)
    rows, cols = jax.vmap(lambda p: cell_index(grid, p))(flat)
    on_grid = jax.vmap(lambda p: inside_grid(grid, p))(flat)
    tall = on_grid & (true_height[rows, cols] > spec.height)
    tall, on_grid = tall.reshape(spec.rays, -1), on_grid.reshape(spec.rays, -1)
    ends = jnp.cumsum(tall | ~on_grid, axis=1)  # > 0: the beam has ended at or before
    crossed = (ends == 0) & on_grid
    first_hit = tall & (ends == 1)
    empty = jnp.zeros(grid.shape, bool)
    hit = empty.at[rows, cols].max(first_hit.reshape(-1))
    free = empty.at[rows, cols].max(crossed.reshape(-1))
    return hit, free & ~hit


def update_obstacles(
    obstacles: Bool[Array, "H W"],
    grid: GroundGrid,
    true_height: Float[Array, "H W"],
    pose: Float[Array, "3"],
    spec: LaserSpec,
) -> Bool[Array, "H W"]:
    """The obstacle grid after a scan from `pose`: crossed cells cleared, hit cells set."""
    hit, free = laser_scan(grid, true_height, pose, spec)
    return (obstacles & ~free) | hit
