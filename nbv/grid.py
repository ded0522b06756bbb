"""Ground grids: a regular grid of cells on the ground plane z = 0, and lookups of fields on it.

A `GroundGrid` follows `frontiers.grid`: row 0 is the lowest y, ``field[row, col] = field[y, x]``,
and ``origin`` is the world ``(x, y)`` of the outer corner of cell ``(0, 0)``. The centre of cell
``(i, j)`` is ``origin + (j + 0.5, i + 0.5) * resolution``.

Lookups are bilinear between cell centres (differentiable in the query point and in the field)
and clamp at the border, so a query outside the grid reads the border cells; `inside_grid` says
whether a point lies on the grid.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from checks import check_options, is_concrete

__all__ = ["GroundGrid", "bilinear", "cell_centres", "inside_grid", "nearest"]


class GroundGrid(eqx.Module):
    """Geometry of a ground grid.

    **Fields:**

    - `origin`: `float[2]`, world ``(x, y)`` of the outer corner of cell ``(0, 0)``, metres.
    - `resolution`: scalar, metres per cell edge.
    - `shape`: static ``(rows, cols)`` = ``(ny, nx)``.
    """

    origin: Float[Array, "2"]
    resolution: Float[Array, ""]
    shape: tuple[int, int] = eqx.field(static=True)

    def __init__(self, origin: ArrayLike, resolution: ArrayLike, shape: tuple[int, int]):
        if len(tuple(shape)) != 2 or min(int(s) for s in shape) < 1:
            raise ValueError(f"GroundGrid.shape must be two sizes >= 1, got {shape}")
        if np.shape(origin) != (2,):
            raise ValueError(f"GroundGrid.origin must be (x, y), got shape {np.shape(origin)}")
        self.origin = jnp.asarray(origin, float)
        self.resolution = jnp.asarray(resolution, float)
        self.shape = (int(shape[0]), int(shape[1]))
        check_options("GroundGrid", resolution=(self.resolution, lambda v: np.isfinite(v) & (v > 0),
                                                "finite and > 0"),
                      origin=(self.origin, np.isfinite, "finite"))

    @classmethod
    def around(cls, centre: ArrayLike, half_size: float, resolution: float) -> GroundGrid:
        """A square grid of side ``2 * half_size`` centred on ``centre`` (x, y)."""
        if not (np.isfinite(resolution) and resolution > 0 and np.isfinite(half_size)
                and half_size > 0):
            raise ValueError(f"GroundGrid.around needs half_size and resolution finite and > 0, "
                             f"got {half_size} and {resolution}")
        n = int(round(2 * half_size / resolution))
        centre = jnp.asarray(centre, float)
        return cls(centre - n * resolution / 2, resolution, (n, n))

    @property
    def extent(self) -> Float[Array, "2"]:
        """World size ``(x, y)`` of the grid, metres."""
        return jnp.asarray(self.shape[::-1], float) * self.resolution


def cell_centres(grid: GroundGrid) -> Float[Array, "H W 2"]:
    """World ``(x, y)`` of every cell centre."""
    ny, nx = grid.shape
    x = grid.origin[0] + (jnp.arange(nx) + 0.5) * grid.resolution
    y = grid.origin[1] + (jnp.arange(ny) + 0.5) * grid.resolution
    xx, yy = jnp.meshgrid(x, y)
    return jnp.stack([xx, yy], axis=-1)


def _fractional_index(grid: GroundGrid, xy: Float[Array, "2"]) -> Float[Array, "2"]:
    """``(row, col)`` in cell units with cell centres at integers."""
    col_row = (xy - grid.origin) / grid.resolution - 0.5
    return col_row[::-1]


def inside_grid(grid: GroundGrid, xy: Float[Array, "2"]) -> Bool[Array, ""]:
    """Whether ``xy`` lies on the grid (inside its outer boundary)."""
    rel = (xy - grid.origin) / grid.resolution
    return jnp.all((rel >= 0) & (rel <= jnp.asarray(grid.shape[::-1], float)))


def bilinear(
    grid: GroundGrid, field: Float[Array, "H W"], xy: Float[Array, "2"]
) -> Float[Array, ""]:
    """Field value at world ``xy`` by bilinear interpolation between cell centres.

    **Arguments:**

    - `grid`: the grid geometry.
    - `field`: `float[H, W]` values at the cell centres.
    - `xy`: `float[2]`, world point; outside the grid the border values are extended (also
        to an infinite coordinate).

    **Returns:** a scalar, differentiable in `xy` (inside cells) and in `field`. **Raises:**
    `ValueError` for a concrete `xy` holding NaN. A traced one (under `jax.vmap` or
    `jax.jit`, as every caller in `nbv` has it) is not checked, so that the hot loops pay
    nothing: a NaN coordinate then reads NaN.
    """
    if is_concrete(xy) and np.any(np.isnan(np.asarray(xy, np.float64))):
        raise ValueError(f"bilinear: xy must not be NaN, got {np.asarray(xy)}")
    ny, nx = grid.shape
    rc = _fractional_index(grid, xy)
    rc = jnp.clip(rc, 0.0, jnp.asarray([ny - 1, nx - 1], float))
    base = jnp.clip(jnp.floor(rc), 0, jnp.asarray([max(ny - 2, 0), max(nx - 2, 0)], float))
    t = rc - base
    i, j = base.astype(int)
    i1 = jnp.minimum(i + 1, ny - 1)
    j1 = jnp.minimum(j + 1, nx - 1)
    top = field[i, j] * (1 - t[1]) + field[i, j1] * t[1]
    bottom = field[i1, j] * (1 - t[1]) + field[i1, j1] * t[1]
    return top * (1 - t[0]) + bottom * t[0]


def cell_index(grid: GroundGrid, xy: Float[Array, "2"]) -> tuple[Array, Array]:
    """``(row, col)`` of the cell holding world ``xy`` (the border cell outside the grid)."""
    ny, nx = grid.shape
    col_row = jnp.floor((xy - grid.origin) / grid.resolution).astype(jnp.int32)
    return jnp.clip(col_row[1], 0, ny - 1), jnp.clip(col_row[0], 0, nx - 1)


def nearest(grid: GroundGrid, field: Array, xy: Float[Array, "2"]) -> Array:
    """Value of the cell holding world ``xy`` (border cells outside the grid)."""
    return field[cell_index(grid, xy)]
