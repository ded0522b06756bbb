"""The baselines of section 4.2.3.2: an OctoMap updated from the same depth frames, with a
discrete entropy-gradient frontier NBV (1) or a random view choice (2).

Baseline (1) is "Octomap + [17] (dynamic) + [73] (discrete gradient frontier)": an OctoMap
(`pyoctomap`, leaf 0.03 m, the leaf size the thesis matched to its GPIS, section 4.3.2.1) integrates
every depth frame by ray casting, so voxels of a removed brick are cleared by the rays that now pass
through them (the dynamic updates of [17]); the NBV maximises the entropy gradient of the map over
each candidate's view ([73]), among the views away from every place the base has looked from or
could not reach (`nbv.episode.plan` with `unvisited`: an exploration goes on to frontiers it has not
visited and drops those it cannot reach, and a view's own visit does not clear the edge of what it
saw). Baseline (2) keeps the map and draws the view at random among the valid candidates (RDM). Both
read their map through a `MapView` and use the same candidates, pick rule, scenes and budgets as
ours (`nbv.episode`), and forget a picked brick's voxels as ours forgets its points
(`OctoMapMapper.forget_box`). Where ours lets a ray without a return clear the space over the known
ground (`gpis_jax.dynamic`, `GPISMapSpec.fusion`), the OctoMap clears the rays whose range stays
above the ground (`OctoMapMapper.clear_rays`); a ray that would have met the ground within range and
returned nothing (a dropout) clears nothing there.

**From voxels to a `MapView`.** Voxel columns (0.03 m) are grouped by the ground cell holding
their centre. The height is the top of the highest occupied voxel (0 if none); a voxel column is
*observed* when it holds an occupied voxel (a surface return: the ground or a brick), and the
cell's normalised variance is the entropy of that observation, ``1 - observed share`` of its
columns. The frontier is the grid gradient of that entropy (`mapview.grid_gradient_norm`), the
discrete entropy gradient of [73].

The OctoMap is a C++ object with state (`OctoMapMapper`), run per scene on the host; it is the
only part of the project that is not a pure JAX function, as a peer should be.
"""

from __future__ import annotations

import numpy as np

from nbv.grid import GroundGrid
from nbv.mapview import MapView
from nbv.utility import UtilityWeights
from optional_extras import require

__all__ = ["FRONTIER_ONLY", "OctoMapMapper"]

# The weights of baseline (1): the (discrete) gradient frontier alone.
FRONTIER_ONLY = UtilityWeights(
    info_gain=0.0, frontier=1.0, manipulability=0.0, pick_order=0.0, travel=0.0, failure=0.0
)


class OctoMapMapper:
    """An OctoMap (`pyoctomap.OcTree`) fed with depth frames.

    **Arguments:**

    - `resolution`: leaf size, metres (thesis: 0.03).
    - `max_range`: rays longer than this are truncated (their end is not marked occupied).
    - `z_range`: heights of the voxels read into the view, metres.
    """

    def __init__(
        self,
        resolution: float = 0.03,
        *,
        max_range: float = 3.5,
        z_range: tuple[float, float] = (-0.06, 1.5),
    ):
        octomap = require("pyoctomap")
        self.resolution = float(resolution)
        self.max_range = float(max_range)
        self.z_range = z_range
        self.tree = octomap.OcTree(self.resolution)

    def insert(self, points: np.ndarray, origin: np.ndarray) -> int:
        """Integrate world points (``(N, 3)``, all valid) seen from sensor `origin`."""
        points = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
        if len(points) == 0:
            return 0
        origin = np.asarray(origin, np.float64).reshape(3)
        return int(self.tree.insertPointCloud(points, origin, max_range=self.max_range))

    def insert_frame(self, points: np.ndarray, valid: np.ndarray, origin: np.ndarray) -> int:
        """Integrate an organised cloud ``(H, W, 3)`` with its ``(H, W)`` validity mask."""
        points = np.asarray(points).reshape(-1, 3)
        return self.insert(points[np.asarray(valid).reshape(-1)], origin)

    def clear_rays(self, origin: np.ndarray, directions: np.ndarray) -> int:
        """Clear free space along rays that returned nothing within range (``(N, 3)`` world
        directions from sensor `origin`): their end points lie past `max_range`, so OctoMap
        truncates them there and marks nothing occupied."""
        directions = np.asarray(directions, np.float64).reshape(-1, 3)
        if len(directions) == 0:
            return 0
        unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        return self.insert(np.asarray(origin, float) + 2 * self.max_range * unit, origin)

    def forget_box(
        self,
        centre: np.ndarray,
        rotation: np.ndarray,
        extents: np.ndarray,
        *,
        margin: float = 0.03,
    ) -> int:
        """Delete the voxels of a picked object (`nbv.gpis_adapter.in_object_box` of their
        centres: the same rule as ours' map); returns how many were deleted."""
        from nbv.gpis_adapter import in_object_box

        centre, rotation, extents = (np.asarray(a, float) for a in (centre, rotation, extents))
        reach = np.abs(rotation) @ (extents / 2) + margin + self.resolution
        leaves = [
            leaf.getCoordinate()
            for leaf in self.tree.begin_leafs_bbx(centre - reach, centre + reach)
        ]
        if not leaves:
            return 0
        coords = np.asarray(leaves, float)
        inside = np.asarray(in_object_box(coords, centre, rotation, extents, margin))
        deleted = 0
        for c in coords[inside]:
            node = self.tree.search(c)  # the box iterator does not hand out nodes
            if node is not None and self.tree.isNodeOccupied(node):
                self.tree.deleteNode(c, 0)
                deleted += 1
        return deleted

    def voxels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(centres (n, 3), sizes (n,), occupied (n,))`` of every leaf."""
        centres, sizes, occupied = [], [], []
        for leaf in self.tree.begin_leafs():
            centres.append(leaf.getCoordinate())
            sizes.append(leaf.getSize())
            occupied.append(self.tree.isNodeOccupied(leaf.current_node))
        if not centres:
            return np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool)
        return np.asarray(centres, float), np.asarray(sizes, float), np.asarray(occupied, bool)

    def _columns_per_cell(self, grid: GroundGrid) -> np.ndarray:
        """How many leaf-column centres ``(k + 0.5) * leaf`` fall in each ground cell."""
        leaf, res = self.resolution, float(grid.resolution)
        origin = np.asarray(grid.origin, float)
        counts = []
        for axis, n in ((0, grid.shape[1]), (1, grid.shape[0])):
            lo = origin[axis]
            k = np.arange(np.floor(lo / leaf) - 1, np.ceil((lo + n * res) / leaf) + 1)
            cell = np.floor(((k + 0.5) * leaf - lo) / res).astype(int)
            counts.append(np.bincount(cell[(cell >= 0) & (cell < n)], minlength=n))
        return np.maximum(counts[1][:, None] * counts[0][None, :], 1).astype(float)

    def view(self, grid: GroundGrid) -> MapView:
        """The map's top surface on `grid` (see the module docs)."""
        ny, nx = grid.shape
        res = float(grid.resolution)
        origin = np.asarray(grid.origin, float)
        centres, sizes, occupied = self.voxels()
        keep = occupied & (centres[:, 2] >= self.z_range[0]) & (centres[:, 2] <= self.z_range[1])
        centres, sizes = centres[keep], sizes[keep]
        # Split pruned (larger) leaves into leaf-size columns so each column counts once.
        leaf = self.resolution
        small = sizes <= 1.5 * leaf
        cols, tops = [centres[small, :2]], [centres[small, 2] + sizes[small] / 2]
        for c, s in zip(centres[~small], sizes[~small], strict=True):
            n = max(1, int(round(s / leaf)))
            offs = (np.arange(n) - (n - 1) / 2) * leaf
            gx, gy = np.meshgrid(c[0] + offs, c[1] + offs)
            cols.append(np.stack([gx.ravel(), gy.ravel()], -1))
            tops.append(np.full(n * n, c[2] + s / 2))
        xy, top = np.concatenate(cols), np.concatenate(tops)
        height = np.zeros(grid.shape)
        observed = np.zeros(grid.shape)
        j = np.floor((xy[:, 0] - origin[0]) / res).astype(int)
        i = np.floor((xy[:, 1] - origin[1]) / res).astype(int)
        on = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        i, j, top = i[on], j[on], top[on]
        # Ground returns (a voxel around z = 0) give height ~0; bricks give their top.
        np.maximum.at(height, (i, j), np.where(top > 2 * leaf, top, 0.0))
        # Distinct observed voxel columns per ground cell, over the columns the cell holds.
        column = np.floor(xy[on] / leaf).astype(int)
        key = np.unique(np.stack([i, j, column[:, 0], column[:, 1]], -1), axis=0)
        np.add.at(observed, (key[:, 0], key[:, 1]), 1.0)
        variance = 1.0 - np.clip(observed / self._columns_per_cell(grid), 0.0, 1.0)
        return MapView.from_arrays(grid, height, variance)
