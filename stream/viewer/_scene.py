"""Numpy conversions from what the stream and the loop hold to what the viewer draws."""

from __future__ import annotations

import numpy as np

__all__ = ["box_pose", "class_colour", "quat_from_matrix", "ramp", "to_world_corners"]

# Tableau 10: one colour per class id (cycled).
_CLASS = np.array([
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
], np.uint8)  # fmt: skip


def class_colour(class_id: int) -> tuple[int, int, int]:
    """The RGB colour of a class id (Tableau 10, cycled)."""
    return tuple(int(c) for c in _CLASS[int(class_id) % len(_CLASS)])


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """The unit quaternion ``(w, x, y, z)``, ``w >= 0``, of a rotation matrix (scipy)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat(scalar_first=True)
    return q if q[0] >= 0 else -q


def box_pose(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre `(3,)`, orientation `(w, x, y, z)` and full extents `(3,)` of the box whose 8
    `corners` are in `stream.box_corners` order (corner ``i``'s sign along axis ``j`` is bit
    ``j`` of ``i``): the axes are ``corners[1, 2, 4] - corners[0]``. A left-handed set of axes
    (a mirrored corner list) has its third axis flipped: the same box."""
    c = np.asarray(corners, np.float64).reshape(8, 3)
    edges = np.stack([c[1] - c[0], c[2] - c[0], c[4] - c[0]], axis=1)  # columns
    extents = np.linalg.norm(edges, axis=0)
    R = edges / np.where(extents > 0, extents, 1.0)
    # nearly degenerate or sheared boxes: the closest rotation (polar decomposition)
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    if np.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    return c.mean(axis=0), quat_from_matrix(R), extents


def to_world_corners(corners: np.ndarray, T_world_frame: np.ndarray) -> np.ndarray:
    """`corners` `(..., 3)` mapped by the rigid transform `T_world_frame` `(4, 4)`."""
    T = np.asarray(T_world_frame, np.float64)
    return np.asarray(corners, np.float64) @ T[:3, :3].T + T[:3, 3]


def ramp(values: np.ndarray, valid: np.ndarray | None = None, cmap: str = "viridis") -> np.ndarray:
    """RGB uint8 colours of `values` on a matplotlib colour map, scaled to the valid values'
    range (a constant range maps to the map's middle); invalid entries are grey."""
    from matplotlib import colormaps

    v = np.asarray(values, np.float64).reshape(-1)
    ok = np.isfinite(v) if valid is None else np.asarray(valid, bool).reshape(-1) & np.isfinite(v)
    out = np.full((v.size, 3), 160, np.uint8)
    if ok.any():
        lo, hi = v[ok].min(), v[ok].max()
        t = np.full(v.size, 0.5) if hi - lo <= 0 else (v - lo) / (hi - lo)
        rgb = colormaps[cmap](np.clip(t, 0, 1))[:, :3]
        out[ok] = np.round(rgb[ok] * 255).astype(np.uint8)
    return out
