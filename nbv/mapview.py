"""What next-best-view selection reads from a map: its top surface on a ground grid.

Every utility factor reads a `MapView`: for each cell of a `GroundGrid`, the height of the map's
top surface (0 on bare ground), the map's variance at that surface point normalised by the prior
variance (1 = never observed, 0 = certain), and a gradient-frontier score there. Any map can make
one: the dynamic GPIS map (`nbv.gpis_adapter`), an OctoMap (`nbv.baselines`), or ground truth.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from checks import is_concrete
from nbv.grid import GroundGrid, cell_centres

__all__ = ["MapView", "grid_gradient_norm", "surface_normals", "surface_points"]


class MapView(eqx.Module):
    """A map's top surface on a ground grid (leading batch axes under `jax.vmap`).

    **Fields:**

    - `grid`: the `GroundGrid`.
    - `height`: `float[H, W]`, top-surface height, metres (0 where no object is mapped).
    - `variance`: `float[H, W]` in ``[0, 1]``, map variance at the surface point over the prior
        variance (1 where nothing was observed).
    - `frontier`: `float[H, W] >= 0`, gradient-frontier score at the surface point.
    """

    grid: GroundGrid
    height: Float[Array, "H W"]
    variance: Float[Array, "H W"]
    frontier: Float[Array, "H W"]

    @classmethod
    def from_arrays(
        cls,
        grid: GroundGrid,
        height: Float[ArrayLike, "H W"],
        variance: Float[ArrayLike, "H W"],
        frontier: Float[ArrayLike, "H W"] | None = None,
    ) -> MapView:
        """A view from arrays; without `frontier`, the norm of the variance's grid gradient.

        **Raises:** `ValueError` for arrays of another shape than the grid's, or concrete ones
        holding NaN or infinity (traced ones, under `jax.vmap` or `jax.jit`, are not checked).
        """
        for name, values in (("height", height), ("variance", variance), ("frontier", frontier)):
            if values is not None and is_concrete(values):
                bad = int(np.count_nonzero(~np.isfinite(np.asarray(values, np.float64))))
                if bad:
                    raise ValueError(f"MapView.from_arrays: {name} must be finite, got {bad} "
                                     f"non-finite cells")
        height = jnp.asarray(height, float)
        variance = jnp.clip(jnp.asarray(variance, float), 0.0, 1.0)
        if height.shape != grid.shape or variance.shape != grid.shape:
            raise ValueError(
                f"height {height.shape} and variance {variance.shape} must have shape {grid.shape}"
            )
        if frontier is None:
            frontier = grid_gradient_norm(variance, grid.resolution)
        return cls(grid, height, variance, jnp.asarray(frontier, float))

    @property
    def known(self) -> Float[Array, "H W"]:
        """How well each cell is observed, ``1 - variance``."""
        return 1.0 - self.variance


def grid_gradient_norm(values: Float[Array, "H W"], resolution) -> Float[Array, "H W"]:
    """``|∇ values|`` by central differences (one-sided at the border), per metre.

    The discrete entropy-gradient frontier of an occupancy map: large where known meets unknown.
    """
    gy, gx = jnp.gradient(values)
    sq = gx * gx + gy * gy
    safe = jnp.where(sq > 0, sq, 1.0)  # double-where: finite gradient where the field is flat
    return jnp.where(sq > 0, jnp.sqrt(safe), 0.0) / resolution


def surface_points(view: MapView) -> Float[Array, "H W 3"]:
    """World ``(x, y, height)`` of every cell's surface point."""
    return jnp.concatenate([cell_centres(view.grid), view.height[..., None]], -1)


def surface_normals(view: MapView) -> Float[Array, "H W 3"]:
    """Unit upward normals ``(-∂h/∂x, -∂h/∂y, 1) / norm`` of the height map."""
    gy, gx = jnp.gradient(view.height)
    gx, gy = gx / view.grid.resolution, gy / view.grid.resolution
    n = jnp.stack([-gx, -gy, jnp.ones_like(gx)], -1)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)  # norm >= 1: no zero division
