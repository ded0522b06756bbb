"""CARMEN laser logs: read ``FLASER`` lines (front laser, corrected poses) for scan-by-scan replay.

Line format (old-style CARMEN front laser)::

    FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta timestamp hostname logger_timestamp

``x y theta`` are the corrected world poses (metres, radians) and ``odom_*`` the raw odometry.
The ``n`` beams span the front half plane counter-clockwise from the robot's right:
``angle_i = -pi/2 + i * pi / (n - 1)`` (`frontiers.scans.beam_angles` with ``endpoint=True``).
That convention, rather than ``-pi/2 + i * pi / n``, is the one the shared rasterised maps
were made with: with it, `scan_extent` (the endpoints' bounding box plus 1 m) gives their exact
origins and shapes, which ``i * pi / n`` misses by up to 3.6 cm, and a replay of the intel log
agrees with ``intel_lab_0.05`` on 98.4 % of the cells rather than 97.2 % (occupied IoU 0.77
against 0.58; ``tests/frontiers/test_replay.py``). No-returns are logged as ranges ``>= 80`` m
(81.91 for the SICK LMS) and are dropped on integration.
"""

from __future__ import annotations

import gzip
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
from jaxtyping import Float

from frontiers.scans import beam_angles

__all__ = ["CarmenLog", "grid_extent", "read_carmen_log", "scan_extent"]


class CarmenLog(NamedTuple):
    """The FLASER scans of a CARMEN log, in file order.

    **Fields:**

    - `ranges`: `float32[T, n]` metres.
    - `poses`: `float64[T, 3]` corrected world `(x, y, theta)`, metres and radians.
    - `odometry`: `float64[T, 3]` raw odometry `(x, y, theta)`.
    - `timestamps`: `float64[T]` seconds (the sensor timestamp after the odometry).
    - `angles`: `float64[n]` beam angles relative to the heading, radians.
    """

    ranges: Float[np.ndarray, "T n"]
    poses: Float[np.ndarray, "T 3"]
    odometry: Float[np.ndarray, "T 3"]
    timestamps: Float[np.ndarray, " T"]
    angles: Float[np.ndarray, " n"]

    def __len__(self) -> int:
        """The number of scans `T` (not of fields; unpacking still gives the five fields)."""
        return int(self.ranges.shape[0])

    @property
    def n_scans(self) -> int:
        """The number of scans `T`."""
        return int(self.ranges.shape[0])


def _open_text(path: Path):
    with open(path, "rb") as probe:
        gzipped = probe.read(2) == b"\x1f\x8b"
    if gzipped:
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return open(path, encoding="ascii", errors="replace")


def _parse_flaser(tokens: list[str], where: str) -> tuple[np.ndarray, np.ndarray]:
    """`(ranges, [x, y, theta, ox, oy, otheta, ts])` of one FLASER line's tokens."""
    try:
        n = int(tokens[1])
    except (IndexError, ValueError):
        raise ValueError(f"{where}: FLASER needs a beam count, got {tokens[1:2]}") from None
    if n < 1:
        raise ValueError(f"{where}: FLASER beam count must be >= 1, got {n}")
    # FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname
    # logger_timestamp: a line cut short (the last of a truncated log, say) lacks the tail, and
    # its cut timestamp would otherwise read as a number
    if len(tokens) != 2 + n + 9:
        raise ValueError(
            f"{where}: FLASER with {n} beams needs {n} ranges, 6 pose values, a timestamp, a "
            f"host name and a logger timestamp ({2 + n + 9} fields), got {len(tokens)} fields"
        )
    try:
        values = np.array(tokens[2 : 2 + n + 7], dtype=np.float64)
        float(tokens[2 + n + 8])
    except ValueError as error:
        raise ValueError(f"{where}: non-numeric FLASER field ({error})") from None
    if not np.isfinite(values[n:]).all():
        raise ValueError(f"{where}: FLASER pose or timestamp is not finite")
    return values[:n], values[n:]


def read_carmen_log(path: str | Path, *, fov: float = math.pi) -> CarmenLog:
    """Read the FLASER scans of a CARMEN log (plain text or gzip, detected by content).

    Comment lines (`#`) and other messages (`ODOM`, `PARAM`, `NEFF`, ...) are skipped.

    **Arguments:**

    - `path`: the log file.
    - `fov`: field of view of the front laser, radians; beams are spread over it with both ends
      included (`beam_angles(n, fov, endpoint=True)`).

    **Returns:** a `CarmenLog`. **Raises:** `FileNotFoundError`; `ValueError` naming the line
    number for a malformed FLASER line, beam counts that change within the log, or a log
    without FLASER lines.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"CARMEN log not found: {path}")
    ranges, rest, n_beams = [], [], None
    with _open_text(path) as lines:
        for number, line in enumerate(lines, start=1):
            if not line.startswith("FLASER"):
                continue
            tokens = line.split()
            if tokens[0] != "FLASER":
                continue
            where = f"{path.name} line {number}"
            r, tail = _parse_flaser(tokens, where)
            if n_beams is not None and r.size != n_beams:
                raise ValueError(f"{where}: FLASER has {r.size} beams, earlier lines {n_beams}")
            n_beams = r.size
            ranges.append(r)
            rest.append(tail)
    if not ranges:
        raise ValueError(f"{path}: no FLASER lines")
    rest = np.stack(rest)
    return CarmenLog(
        ranges=np.stack(ranges).astype(np.float32),
        poses=np.ascontiguousarray(rest[:, 0:3]),
        odometry=np.ascontiguousarray(rest[:, 3:6]),
        timestamps=np.ascontiguousarray(rest[:, 6]),
        angles=beam_angles(n_beams, fov, endpoint=True),
    )


def grid_extent(
    poses: Float[np.ndarray, "T 3"],
    max_range: float,
    resolution: float = 0.05,
    margin: float = 0.0,
) -> tuple[tuple[int, int], np.ndarray]:
    """A grid covering every scan: the poses' bounding box grown by `max_range + margin` metres.

    **Arguments:** `poses` world `(x, y, theta)` (or `(x, y)`); `max_range`, `resolution` and
    `margin` in metres.

    **Returns:** `(shape, origin)`: `(H, W)` cells (rows along y) and the world `(x, y)` of the
    corner of cell `(0, 0)`.
    """
    xy = np.asarray(poses, np.float64)[:, :2]
    if xy.size == 0 or not np.isfinite(xy).all():
        raise ValueError("grid_extent needs at least one finite pose")
    if not resolution > 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    grow = float(max_range) + float(margin)
    low = xy.min(axis=0) - grow
    high = xy.max(axis=0) + grow
    width, height = np.ceil((high - low) / resolution - 1e-9).astype(int) + 1
    return (int(height), int(width)), low


def scan_extent(
    log: CarmenLog,
    max_range: float,
    resolution: float = 0.05,
    margin: float = 1.0,
    drop_range: float = 80.0,
) -> tuple[tuple[int, int], np.ndarray]:
    """The grid of the shared rasterised maps: the bounding box of every kept beam endpoint
    (ranges capped at `max_range`, those `>= drop_range` dropped) and pose, grown by `margin`
    metres, with the origin rounded to the millimetre.

    With the defaults and `max_range` 15 m (30 m for the campus) this gives exactly the origin and
    shape of the `.yaml`/image pairs in the shared maps folder.

    **Returns:** `(shape, origin)` as `grid_extent`.
    """
    ranges = np.asarray(log.ranges, np.float64)
    keep = np.isfinite(ranges) & (ranges < drop_range)
    r = np.minimum(np.where(keep, ranges, 0.0), max_range)
    direction = log.poses[:, 2:3] + log.angles[None, :]
    ends_x = (log.poses[:, 0:1] + r * np.cos(direction))[keep]
    ends_y = (log.poses[:, 1:2] + r * np.sin(direction))[keep]
    xs = np.concatenate([ends_x, log.poses[:, 0]])
    ys = np.concatenate([ends_y, log.poses[:, 1]])
    origin = np.round(np.array([xs.min(), ys.min()]) - margin, 3)
    top = np.array([xs.max(), ys.max()]) + margin
    width, height = np.ceil((top - origin) / resolution).astype(int)
    return (int(height), int(width)), origin
