"""What a frontier is: the options every detector, vectorised or sequential, shares.

A frontier (Yamauchi 1997; thesis section 2.1.1) lies between known free space and unknown space:

- ``side="free"`` (the thesis): a `FREE` cell with at least one `UNKNOWN` neighbour;
- ``side="unknown"`` (Keidar & Kaminka 2014, ROS explore_lite): an `UNKNOWN` cell with at least
  one `FREE` neighbour.

Neighbours are taken in the ``neighbourhood`` (4 or 8 in 2D; 6, 18 or 26 in 3D). Cells beyond the
map edge count as *not unknown* (and not free), so the edge of the map is never a frontier by
itself. Frontier cells are grouped into connected components with ``connectivity`` (same choices)
and groups smaller than ``min_group_size`` cells are dropped.

The *reachable* variant keeps only the frontier cells that a search through free space from the
robot can meet: for ``side="free"``, frontier cells in the robot's connected component of free
cells (under ``connectivity``); for ``side="unknown"``, frontier cells with a neighbour in that
component. Frontiers outside it ("pockets": free space seen through a gap, past a thin obstacle or
cut off by the grid's discretisation) are what WFD, EWFD and FTFD cannot see.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import numpy as np

from checks import check_count

__all__ = ["FrontierSpec", "neighbour_offsets", "valid_neighbourhoods"]

_VALID = {2: (4, 8), 3: (6, 18, 26)}


def valid_neighbourhoods(ndim: int) -> tuple[int, ...]:
    """The neighbourhood sizes allowed on a grid of `ndim` dimensions."""
    if ndim not in _VALID:
        raise ValueError(f"grids have 2 or 3 dimensions, got {ndim}")
    return _VALID[ndim]


def neighbour_offsets(neighbourhood: int, ndim: int) -> np.ndarray:
    """Offsets `int[k, ndim]` of the `neighbourhood` neighbours of a cell, in row-major order.

    4/6 are the face neighbours, 8/26 all cells of the 3x3(x3) block, 18 faces and edges.
    """
    if neighbourhood not in valid_neighbourhoods(ndim):
        raise ValueError(
            f"neighbourhood must be one of {valid_neighbourhoods(ndim)} on a {ndim}D grid, "
            f"got {neighbourhood}"
        )
    max_nonzero = {4: 1, 6: 1, 18: 2, 8: 2, 26: 3}[neighbourhood]
    offsets = [
        d for d in itertools.product((-1, 0, 1), repeat=ndim) if 0 < sum(map(abs, d)) <= max_nonzero
    ]
    return np.asarray(offsets, dtype=np.int64)


class FrontierSpec(eqx.Module):
    """Options of the frontier definition (all static: they change shapes and code paths).

    **Fields:**

    - `side`: `"free"` (thesis) or `"unknown"` (explore_lite): which side of the boundary is marked.
    - `neighbourhood`: neighbours tested for the other side (4/8 in 2D, 6/18/26 in 3D).
    - `connectivity`: connectivity of grouping and of searches through free space.
    - `min_group_size`: groups with fewer cells are dropped.
    """

    side: str = eqx.field(default="free", static=True)
    neighbourhood: int = eqx.field(default=8, static=True)
    connectivity: int = eqx.field(default=8, static=True)
    min_group_size: int = eqx.field(default=1, static=True)

    def __check_init__(self):
        if self.side not in ("free", "unknown"):
            raise ValueError(f"side must be 'free' or 'unknown', got {self.side!r}")
        allowed = _VALID[2] + _VALID[3]
        for name in ("neighbourhood", "connectivity"):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)}")
        check_count(self.min_group_size, "min_group_size")

    def check_ndim(self, ndim: int) -> None:
        """Raise unless both neighbourhoods suit a grid of `ndim` dimensions."""
        for name in ("neighbourhood", "connectivity"):
            if getattr(self, name) not in valid_neighbourhoods(ndim):
                raise ValueError(
                    f"{name}={getattr(self, name)} does not suit a {ndim}D grid; "
                    f"use one of {valid_neighbourhoods(ndim)}"
                )

    def offsets(self, ndim: int) -> np.ndarray:
        """Neighbour offsets of the frontier test on an `ndim`-D grid."""
        return neighbour_offsets(self.neighbourhood, ndim)

    def group_offsets(self, ndim: int) -> np.ndarray:
        """Neighbour offsets of grouping and free-space search on an `ndim`-D grid."""
        return neighbour_offsets(self.connectivity, ndim)
