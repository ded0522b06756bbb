"""Bounding-box annotations sent beside a frame (thesis Section 6.2.3: System 2's boxes in VR).

A detector (``pose/`` System 2, or ground-truth labels) produces N oriented boxes, each as its 8
corners; `BoxAnnotations` holds them with a class id and a score, and `pack_boxes` writes them
compactly: a 12-byte header, 102 bytes per box (class u16, score f32, 24 corner coordinates
f32) and a 4-byte CRC-32, ``16 + 102 N`` bytes in all:

=======  ===============================================================
bytes    field
=======  ===============================================================
4        magic ``b"APJB"``
1, 1     version (1), frame (0: the depth camera's frame, 1: world)
2        box count N (u16)
4        sequence number of the frame the boxes belong to (u32)
2 N      class ids (u16)
4 N      scores (f32)
96 N     corners (f32, N x 8 x 3, metres)
4        CRC-32 (zlib) of everything before it
=======  ===============================================================

Corners may come in any order; `box_corners` builds them in the order `BOX_EDGES` draws: corner
``i`` is at the signs ``((i & 1), (i >> 1) & 1, (i >> 2) & 1)`` of the box axes, 0 for minus.
"""

from __future__ import annotations

import struct
import zlib
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from checks import check_rotation, is_concrete

__all__ = [
    "BOX_EDGES",
    "BoxAnnotations",
    "box_corners",
    "boxes_from_labels",
    "pack_boxes",
    "points_in_box",
    "unpack_boxes",
]

_MAGIC = b"APJB"
_VERSION = 1
_HEAD = struct.Struct("<4sBBHI")
_CRC = struct.Struct("<I")
FRAMES = ("camera", "world")

# The 12 edges between corners that differ in exactly one axis sign.
BOX_EDGES = np.array(
    [(i, i | b) for i in range(8) for b in (1, 2, 4) if not i & b], dtype=np.int32
)


class BoxAnnotations(NamedTuple):
    """N boxes: `corners` `float32[N, 8, 3]` (metres, in `frame`), `class_id` `uint16[N]`,
    `score` `float32[N]`, `frame` "camera" (the depth camera's frame) or "world", and the `seq`
    of the frame they annotate."""

    corners: np.ndarray
    class_id: np.ndarray
    score: np.ndarray
    frame: str = "camera"
    seq: int = 0

    @classmethod
    def create(cls, corners, class_id=None, score=None, *, frame="camera", seq=0):
        """Checked annotations; class ids default to 0, scores to 1.

        **Raises:** `ValueError` for corners not of shape (N, 8, 3) or not finite, mismatched
        lengths, scores not finite, class ids that are not 16-bit integers, a `seq` that does
        not fit 32 bits, or an unknown frame.
        """
        corners = np.asarray(corners, np.float32)
        if corners.ndim != 3 or corners.shape[1:] != (8, 3):
            raise ValueError(f"corners must have shape (N, 8, 3), got {corners.shape}")
        if not np.all(np.isfinite(corners)):
            raise ValueError("box corners must be finite")
        n = corners.shape[0]
        if n > 65535:
            raise ValueError(f"at most 65535 boxes per message, got {n}")
        class_id = np.zeros(n, np.uint16) if class_id is None else np.asarray(class_id)
        if class_id.dtype.kind == "f" and not np.all(np.isfinite(class_id)
                                                     & (class_id == np.round(class_id))):
            raise ValueError(f"class ids must be integers, got {class_id}")
        score = np.ones(n, np.float32) if score is None else np.asarray(score, np.float32)
        if class_id.shape != (n,) or score.shape != (n,):
            raise ValueError(f"class_id and score need shape ({n},), got {class_id.shape} and "
                             f"{score.shape}")
        if not np.all(np.isfinite(score)):
            raise ValueError(f"box scores must be finite, got {score}")
        if np.any(class_id < 0) or np.any(class_id > 65535):
            raise ValueError("class ids must fit an unsigned 16-bit integer")
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        if not 0 <= int(seq) < 2**32:
            raise ValueError(f"seq must fit an unsigned 32-bit integer, got {seq}")
        return cls(corners, class_id.astype(np.uint16), score, frame, int(seq))

    @property
    def count(self) -> int:
        """The number of boxes."""
        return int(self.corners.shape[0])


def pack_boxes(boxes: BoxAnnotations) -> bytes:
    """The bytes of `boxes`: ``16 + 102 N`` bytes (layout in the module notes)."""
    b = BoxAnnotations.create(boxes.corners, boxes.class_id, boxes.score, frame=boxes.frame,
                              seq=boxes.seq)
    body = b"".join((
        _HEAD.pack(_MAGIC, _VERSION, FRAMES.index(b.frame), b.count, b.seq),
        b.class_id.astype("<u2").tobytes(),
        b.score.astype("<f4").tobytes(),
        b.corners.astype("<f4").tobytes(),
    ))  # fmt: skip
    return body + _CRC.pack(zlib.crc32(body))


def unpack_boxes(data: bytes) -> BoxAnnotations:
    """Parse `pack_boxes` bytes.

    **Raises:** `ValueError` for wrong magic or version, a wrong length, a CRC mismatch, or
    non-finite corners.
    """
    data = bytes(data)
    if len(data) < _HEAD.size + _CRC.size:
        raise ValueError(f"box annotations truncated: {len(data)} bytes")
    magic, version, frame, n, seq = _HEAD.unpack_from(data)
    if magic != _MAGIC or version != _VERSION:
        raise ValueError(f"not box annotations (magic {magic!r}, version {version})")
    expected = _HEAD.size + 102 * n + _CRC.size
    if len(data) != expected:
        raise ValueError(f"box annotations of {len(data)} bytes, {n} boxes need {expected}")
    if zlib.crc32(data[:-4]) != _CRC.unpack_from(data, expected - 4)[0]:
        raise ValueError("box annotations corrupt: CRC-32 mismatch")
    if frame >= len(FRAMES):
        raise ValueError(f"box annotations in unknown frame {frame}")
    o = _HEAD.size
    class_id = np.frombuffer(data, "<u2", n, o).astype(np.uint16)
    score = np.frombuffer(data, "<f4", n, o + 2 * n).astype(np.float32)
    corners = np.frombuffer(data, "<f4", 24 * n, o + 6 * n).astype(np.float32).reshape(n, 8, 3)
    return BoxAnnotations.create(corners, class_id, score, frame=FRAMES[frame], seq=seq)


def box_corners(
    centre: Float[Array, "3"], half_extents: Float[Array, "3"], rotation: Float[Array, "3 3"]
) -> Float[Array, "8 3"]:
    """The 8 corners of an oriented box, ``c + R (s * h)`` with the signs ``s`` of corner ``i``
    given by its bits (see the module notes); `rotation`'s columns are the box axes. Vmap it for
    many boxes. **Raises:** `ValueError` (also under `jit`, when it runs) for half extents
    that are not finite and >= 0, or a `rotation` that is not one."""
    dtype = jnp.result_type(centre, half_extents, rotation, jnp.float32)
    rotation = check_rotation(rotation, dtype, what="box rotation")
    half_extents = jnp.asarray(half_extents, dtype)
    if is_concrete(half_extents):
        h = np.asarray(half_extents)
        if h.shape != (3,) or not (np.all(np.isfinite(h)) and np.all(h >= 0)):
            raise ValueError(f"box half extents must be 3 finite numbers >= 0, got {h}")
    else:
        half_extents = eqx.error_if(
            half_extents, ~jnp.all(jnp.isfinite(half_extents) & (half_extents >= 0)),
            "box half extents must be finite and >= 0")
    bits = (jnp.arange(8)[:, None] >> jnp.arange(3)[None, :]) & 1
    signs = (2 * bits - 1).astype(jnp.result_type(half_extents))
    return centre[None, :] + (signs * half_extents[None, :]) @ rotation.T


def points_in_box(points, corners, *, tol: float = 1e-6):
    """Which of `points` (P, 3) lie in the box of `corners` (8, 3) in `box_corners` order,
    within `tol` metres (numpy; a test and plotting helper)."""
    corners = np.asarray(corners, np.float64)
    points = np.asarray(points, np.float64)
    if corners.shape != (8, 3) or points.ndim != 2 or points.shape[1:] != (3,):
        raise ValueError(f"points_in_box needs points (P, 3) and corners (8, 3), got "
                         f"{points.shape} and {corners.shape}")
    origin = corners[0]
    axes = np.stack([corners[1] - origin, corners[2] - origin, corners[4] - origin])
    lengths = np.linalg.norm(axes, axis=1)
    if not np.all(lengths > 0):  # a flat or collapsed box: no axes to measure along
        raise ValueError(f"points_in_box: a degenerate box (edge lengths {lengths.tolist()})")
    local = (points - origin) @ (axes / lengths[:, None]).T
    return np.all((local >= -tol) & (local <= lengths + tol), axis=1)


def boxes_from_labels(
    points, labels, valid, *, min_points: int = 200, object_labels=None
) -> BoxAnnotations:
    """Oriented boxes around labelled segments of an organised cloud: ground-truth annotations
    for the mOSD scans (labels 20-29 are object 1, 30-39 object 2, ...; 0-9 table / no object).

    Each object's valid points get a box on their principal axes (PCA), from the minimum to the
    maximum coordinate along each axis, so every point lies in its box. Objects with fewer than
    `min_points` points are skipped. The class id is the label's tens (2, 3, ...), the score 1.

    **Arguments:** `points` (H, W, 3) or (P, 3), `labels` and `valid` of the matching shape;
    `object_labels` restricts to these tens (default: every tens >= 2).
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    lab = np.asarray(labels).reshape(-1)
    ok = np.asarray(valid, bool).reshape(-1)
    if not (len(lab) == len(ok) == len(pts)):
        raise ValueError(f"points, labels and valid must hold one entry a point, got "
                         f"{len(pts)}, {len(lab)} and {len(ok)}")
    ok = ok & np.all(np.isfinite(pts), axis=1)
    tens = lab // 10
    chosen = np.unique(tens[ok & (tens >= 2)]) if object_labels is None else object_labels
    corners, classes = [], []
    for t in chosen:
        p = pts[ok & (tens == t)]
        if len(p) < min_points:
            continue
        mean = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - mean, full_matrices=False)
        R = vt.T * np.sign(np.linalg.det(vt.T))  # columns: principal axes, right-handed
        local = (p - mean) @ R
        lo, hi = local.min(axis=0), local.max(axis=0)
        centre = mean + R @ ((lo + hi) / 2)
        corners.append(np.asarray(box_corners(jnp.asarray(centre), jnp.asarray((hi - lo) / 2),
                                              jnp.asarray(R))))
        classes.append(int(t))
    corners = np.asarray(corners, np.float32).reshape(-1, 8, 3)
    return BoxAnnotations.create(corners, np.asarray(classes, np.uint16))
