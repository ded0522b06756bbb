"""Laser scans: simulated ray casting (JAX) and log-odds map integration (numba and JAX).

Frames: poses are world ``(x, y, theta)`` in metres and radians, beam angles are relative to the
heading ``theta`` (counter-clockwise). Grid cells are addressed ``(row, col) = (y, x)`` with row 0
at the lowest y, and ``origin`` is the world ``(x, y)`` of the outer corner of cell ``(0, 0)``
(the conventions of `frontiers.grid`). Ranges are metres from the sensor.

**Simulation** (`simulate_scan`): an Amanatides-Woo DDA walks each beam through every cell it
crosses (the exact supercover of the ray) and returns the distance at which the ray *enters* the
first `OCCUPIED` cell; `UNKNOWN` cells of a ground truth are passed through like free space unless
``unknown_blocks=True``; a beam that meets nothing within ``max_range`` (or leaves the map) returns
``max_range``, the no-return value.

**Integration** (`integrate_scan`, the in-place numba reference, and `integrate_scan_jax`, its pure
functional twin): each kept beam is traced with Bresenham's line from the sensor cell to the cell
of its endpoint, in the closed form ``minor_k = floor((2 k d_minor + n) / 2n)`` for steps
``k = 0..n``, ``n = max(|d_row|, |d_col|)`` (numba evaluates it incrementally without division),
which is integer-exact and so identical in both implementations; a beam leaving the map stops at
its edge. Cells before the endpoint get a *miss*; the endpoint cell gets a *hit* if the beam
returned (``range < max_range``), else a miss. Updates are applied **per beam, in beam order**,
each clamped at once (the per-ray semantics of octomap's ``insertRay``): a cell crossed by ``m``
beams of one scan gets ``m`` updates, and a Bresenham line visits a cell at most once. Each update
is ``float32(clip(float64(L) + float64(float32(increment))))`` in both implementations, so they
agree bit for bit.

State rule (like gmapping): a never-observed cell is `UNKNOWN`; an observed cell is `OCCUPIED` if
its log-odds is ``> 0`` and `FREE` otherwise, so observed cells never return to unknown.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numba
import numpy as np
from jaxtyping import Array, Bool, Float, Int8

from checks import check_finite, check_nonnegative, check_positive, is_concrete
from frontiers.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

__all__ = [
    "DEFAULT_PARAMS",
    "LogOddsMap",
    "LogOddsParams",
    "MapArrays",
    "ScanUpdate",
    "add_range_noise",
    "beam_angles",
    "cells_from_log_odds",
    "integrate_scan",
    "integrate_scan_jax",
    "merge_active_areas",
    "simulate_scan",
    "simulate_scans",
]

# Continuous cell coordinates are rounded to this grid before flooring, so that numpy's, numba's
# and XLA's last-bit differences in cos/sin cannot put an endpoint in different cells.
_SNAP = 65536.0


# --------------------------------------------------------------------------------------------
# Beams and simulation
# --------------------------------------------------------------------------------------------


def beam_angles(n_beams: int, fov: float = math.pi, *, endpoint: bool = True) -> np.ndarray:
    """Beam angles relative to the heading, counter-clockwise, centred on it.

    **Arguments:**

    - `n_beams`: number of beams (>= 1).
    - `fov`: field of view, radians.
    - `endpoint`: `True`: the first and last beams lie on the edges of the fov,
      `angle_i = -fov/2 + i * fov / (n - 1)` (CARMEN's FLASER and SICK LMS convention). `False`:
      `angle_i = -fov/2 + i * fov / n` (a full circle, `fov = 2 pi`, without a repeated beam).

    **Returns:** `float64[n_beams]` radians.
    """
    n_beams = int(n_beams)
    if n_beams < 1:
        raise ValueError(f"n_beams must be >= 1, got {n_beams}")
    if not math.isfinite(fov) or fov < 0:
        raise ValueError(f"fov must be a finite non-negative angle, got {fov}")
    if n_beams == 1:
        return np.zeros(1)
    step = fov / (n_beams - 1) if endpoint else fov / n_beams
    return -fov / 2 + step * np.arange(n_beams)


def _dda_steps(max_range: float, resolution: float) -> int:
    """Cells a ray of `max_range` metres can cross: at most `L (|dx| + |dy|) + 2 <= L sqrt2 + 2`."""
    return int(math.ceil(max_range / resolution * math.sqrt(2.0))) + 2


@functools.partial(jax.jit, static_argnames=("n_steps", "unknown_blocks"))
def _cast(cells, resolution, origin, pose, angles, max_range, *, n_steps, unknown_blocks):
    """DDA over all beams at once; state arrays are `[n_beams]`."""
    height, width = cells.shape
    gx = (pose[0] - origin[0]) / resolution
    gy = (pose[1] - origin[1]) / resolution
    direction = pose[2] + angles
    dx, dy = jnp.cos(direction), jnp.sin(direction)
    col = jnp.floor(gx).astype(jnp.int32) + jnp.zeros_like(angles, dtype=jnp.int32)
    row = jnp.floor(gy).astype(jnp.int32) + jnp.zeros_like(angles, dtype=jnp.int32)
    step_c = jnp.sign(dx).astype(jnp.int32)
    step_r = jnp.sign(dy).astype(jnp.int32)
    inf = jnp.asarray(jnp.inf, dx.dtype)
    delta_x = jnp.where(dx != 0, 1.0 / jnp.abs(dx), inf)
    delta_y = jnp.where(dy != 0, 1.0 / jnp.abs(dy), inf)
    next_x = jnp.where(dx > 0, col + 1 - gx, gx - col) * delta_x
    next_y = jnp.where(dy > 0, row + 1 - gy, gy - row) * delta_y
    next_x = jnp.where(dx != 0, next_x, inf)
    next_y = jnp.where(dy != 0, next_y, inf)
    limit = max_range / resolution

    def body(_, state):
        row, col, next_x, next_y, t_enter, hit_t, done = state
        inside = (row >= 0) & (row < height) & (col >= 0) & (col < width)
        value = cells[jnp.clip(row, 0, height - 1), jnp.clip(col, 0, width - 1)]
        blocked = (value == OCCUPIED) | ((value == UNKNOWN) & unknown_blocks)
        active = ~done & (t_enter <= limit)
        hit_now = active & inside & blocked
        hit_t = jnp.where(hit_now, t_enter, hit_t)
        done = done | hit_now | ~inside | (t_enter > limit)
        step_x = next_x < next_y
        t_enter = jnp.where(step_x, next_x, next_y)
        col = jnp.where(step_x, col + step_c, col)
        row = jnp.where(step_x, row, row + step_r)
        next_x = jnp.where(step_x, next_x + delta_x, next_x)
        next_y = jnp.where(step_x, next_y, next_y + delta_y)
        return row, col, next_x, next_y, t_enter, hit_t, done

    zero = jnp.zeros_like(dx)
    state = (row, col, next_x, next_y, zero, zero + inf, jnp.zeros(dx.shape, bool))
    hit_t = jax.lax.fori_loop(0, n_steps, body, state)[5]
    return jnp.minimum(hit_t * resolution, max_range)


def simulate_scan(
    cells: Int8[Array, "H W"],
    resolution: float,
    origin: Float[Array, "2"],
    pose: Float[Array, "3"],
    angles: Float[Array, " n"],
    max_range: float,
    *,
    max_steps: int | None = None,
    unknown_blocks: bool = False,
) -> Float[Array, " n"]:
    """Simulated laser ranges of a ground-truth grid, by DDA ray casting (jit-compiled, vmappable).

    **Arguments:**

    - `cells`: `int8[H, W]` ground truth, `cells[row, col]`.
    - `resolution`: metres per cell. Must be concrete unless `max_steps` is given.
    - `origin`: world `(x, y)` of the corner of cell `(0, 0)`, metres.
    - `pose`: sensor `(x, y, theta)`, world metres and radians; may be traced (vmap over poses).
    - `angles`: `float[n]` beam angles relative to `theta`, radians.
    - `max_range`: metres; a Python float (it fixes the static number of DDA steps).
    - `max_steps`: cells to walk per beam; default `ceil(max_range / resolution * sqrt 2) + 2`,
      enough for any direction.
    - `unknown_blocks`: if `True`, `UNKNOWN` cells stop beams like `OCCUPIED` ones; by default they
      are passed through (a ground-truth image's unknown is treated as free space).

    **Returns:** `float[n]` ranges in metres: the distance along the beam at which it enters the
    first blocking cell (0 if the sensor's own cell blocks), or `max_range` for a no-return
    (nothing within `max_range`, or the beam left the map). Poses outside the map give no-returns.
    **Raises:** `ValueError` for a `resolution` or `max_range` that is not finite and > 0.
    """
    resolution = check_positive(resolution, "simulate_scan: resolution")
    max_range = check_positive(max_range, "simulate_scan: max_range")
    if max_steps is None:
        max_steps = _dda_steps(float(max_range), float(resolution))
    dtype = jnp.result_type(float)
    return _cast(
        jnp.asarray(cells),
        jnp.asarray(resolution, dtype),
        jnp.asarray(origin, dtype),
        jnp.asarray(pose, dtype),
        jnp.asarray(angles, dtype),
        jnp.asarray(max_range, dtype),
        n_steps=int(max_steps),
        unknown_blocks=bool(unknown_blocks),
    )


def simulate_scans(
    truth: OccupancyGrid,
    poses: Float[Array, "T 3"],
    angles: Float[Array, " n"],
    max_range: float,
    *,
    unknown_blocks: bool = False,
) -> Float[Array, "T n"]:
    """`simulate_scan` of a ground-truth grid, vmapped over `poses` (`float[T, 3]`, world)."""
    max_steps = _dda_steps(float(max_range), float(truth.resolution))
    scan = functools.partial(
        simulate_scan,
        truth.cells,
        truth.resolution,
        truth.origin,
        angles=angles,
        max_range=max_range,
        max_steps=max_steps,
        unknown_blocks=unknown_blocks,
    )
    return jax.vmap(scan)(jnp.asarray(poses))


def add_range_noise(
    key: Array, ranges: Float[Array, " *n"], sigma: float, max_range: float
) -> Float[Array, " *n"]:
    """Gaussian range noise on the returns (`ranges < max_range`); no-returns stay `max_range`.

    **Arguments:** `key` a JAX PRNG key; `ranges` metres; `sigma` standard deviation, metres;
    `max_range` the no-return value.

    **Returns:** noisy ranges, clipped to `[0, max_range)` for returns. **Raises:**
    `ValueError` for a `sigma` that is not finite and >= 0 or a `max_range` not finite and > 0.
    """
    sigma = check_nonnegative(sigma, "add_range_noise: sigma")
    max_range = check_positive(max_range, "add_range_noise: max_range")
    ranges = jnp.asarray(ranges)
    noisy = ranges + sigma * jax.random.normal(key, ranges.shape, ranges.dtype)
    below = jnp.nextafter(jnp.asarray(max_range, ranges.dtype), 0.0)
    return jnp.where(ranges < max_range, jnp.clip(noisy, 0.0, below), ranges)


# --------------------------------------------------------------------------------------------
# Map state
# --------------------------------------------------------------------------------------------


class LogOddsParams(NamedTuple):
    """Log-odds increments of the inverse sensor model.

    **Fields:**

    - `hit`: added to a returned beam's endpoint cell (`0.85`, p = 0.7).
    - `miss`: added to every other traversed cell (`-0.4`, p = 0.4).
    - `clamp_min`, `clamp_max`: bounds of the log-odds, applied after every update.
    """

    hit: float = 0.85
    miss: float = -0.4
    clamp_min: float = -2.0
    clamp_max: float = 3.5


DEFAULT_PARAMS = LogOddsParams()


class ScanUpdate(NamedTuple):
    """What one integrated scan did.

    **Fields:**

    - `active_area`: `(r0, c0, r1, c1)`, half-open cell box `[r0, r1) x [c0, c1)`: the bounding box
      of the sensor cell and every cell the scan touched, dilated by one cell and clipped to the
      map, so it holds every cell whose (8-neighbourhood) frontier status can have changed.
    - `endpoints`: `int32[k, 2]` `(row, col)` of each kept beam's final cell (the hit cell of a
      return, the last traversed cell of a no-return or of a beam clipped at the map edge).
    - `robot_cell`: `(row, col)` of the sensor.
    - `n_changed`: number of cells whose trinary state differs after the scan.
    """

    active_area: tuple[int, int, int, int]
    endpoints: np.ndarray
    robot_cell: tuple[int, int]
    n_changed: int


class MapArrays(NamedTuple):
    """Functional map state returned by `integrate_scan_jax` (`[H, W]` each)."""

    log_odds: Float[Array, "H W"]
    observed: Bool[Array, "H W"]
    cells: Int8[Array, "H W"]


def cells_from_log_odds(log_odds, observed) -> np.ndarray:
    """Trinary states: `UNKNOWN` if never observed, else `OCCUPIED` if log-odds > 0, else `FREE`."""
    state = np.where(np.asarray(log_odds) > 0, np.int8(OCCUPIED), np.int8(FREE))
    return np.where(np.asarray(observed), state, np.int8(UNKNOWN)).astype(np.int8)


@dataclass(eq=False)
class LogOddsMap:
    """A mutable log-odds occupancy map; `integrate_scan` updates it in place.

    **Fields:**

    - `log_odds`: `float32[H, W]`.
    - `observed`: `bool[H, W]`, whether any beam has touched the cell.
    - `cells`: `int8[H, W]` trinary states, kept in sync (see `cells_from_log_odds`).
    - `resolution`: metres per cell.
    - `origin`: `float64[2]`, world `(x, y)` of the corner of cell `(0, 0)`.
    """

    log_odds: np.ndarray
    observed: np.ndarray
    cells: np.ndarray
    resolution: float
    origin: np.ndarray

    def __post_init__(self):
        self._changes = np.empty(0, np.int64)  # per-scan log of (cell, old state) changes
        self._old = np.empty(0, np.int8)

    def _change_log(self, n_beams: int, max_range: float) -> tuple[np.ndarray, np.ndarray]:
        """Buffers for one scan's state changes (at most one per visit), grown as needed."""
        need = n_beams * (_integration_steps(max_range, self.resolution) + 1)
        if self._changes.size < need:
            self._changes = np.empty(need, np.int64)
            self._old = np.empty(need, np.int8)
        return self._changes, self._old

    @classmethod
    def empty(cls, shape: tuple[int, int], resolution: float, origin) -> LogOddsMap:
        """An all-unknown map of `shape = (H, W)` cells."""
        shape = tuple(int(s) for s in shape)
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"map shape must be two positive sizes, got {shape}")
        return cls.from_arrays(
            np.zeros(shape, np.float32), np.zeros(shape, bool), resolution, origin
        )

    @classmethod
    def from_arrays(cls, log_odds, observed, resolution: float, origin) -> LogOddsMap:
        """A map from (copies of) `log_odds` and `observed`; the cells are derived from them."""
        log_odds = np.array(log_odds, np.float32, order="C")
        observed = np.array(observed, bool, order="C")
        if log_odds.ndim != 2 or log_odds.shape != observed.shape:
            raise ValueError(
                f"log_odds and observed must be equal 2D shapes, got {log_odds.shape}, "
                f"{observed.shape}"
            )
        if not (math.isfinite(resolution) and resolution > 0):
            raise ValueError(f"resolution must be positive and finite, got {resolution}")
        origin = np.asarray(origin, np.float64).reshape(-1)
        if origin.shape != (2,) or not np.isfinite(origin).all():
            raise ValueError(f"origin must be a finite (x, y), got {origin}")
        cells = cells_from_log_odds(log_odds, observed)
        return cls(log_odds, observed, cells, float(resolution), origin)

    @property
    def shape(self) -> tuple[int, int]:
        return self.log_odds.shape

    def copy(self) -> LogOddsMap:
        """An independent copy."""
        return LogOddsMap.from_arrays(self.log_odds, self.observed, self.resolution, self.origin)

    def to_grid(self) -> OccupancyGrid:
        """A copy of the trinary cells as an `OccupancyGrid`."""
        return OccupancyGrid.from_array(
            self.cells.copy(), resolution=self.resolution, origin=self.origin
        )

    def threshold(self, occupied: float, free: float) -> np.ndarray:
        """Trinary cells by log-odds thresholds: `> occupied` occupied, `< free` free, else
        unknown (the rasteriser of the shared maps used `+/-0.8`). **Raises:** `ValueError`
        unless both are numbers with `occupied >= free` (an inverted pair would mark a cell
        both, and the later rule would silently win)."""
        if not float(occupied) >= float(free):  # NaN fails too
            raise ValueError(f"threshold needs occupied >= free, got occupied={occupied}, "
                             f"free={free}")
        cells = np.full(self.shape, UNKNOWN, np.int8)
        cells[self.log_odds > occupied] = OCCUPIED
        cells[self.log_odds < free] = FREE
        return cells


# --------------------------------------------------------------------------------------------
# Beam geometry shared by both integrators
# --------------------------------------------------------------------------------------------


def _integration_steps(max_range: float, resolution: float) -> int:
    """Bresenham steps a beam of `max_range` can take: `floor(max_range / res) + 1`, plus slack."""
    return int(math.floor(max_range / resolution)) + 3


def _coefficients(params: LogOddsParams) -> np.ndarray:
    """`(hit, miss, clamp_min, clamp_max)` rounded to float32, then held as float64."""
    values = np.asarray(tuple(params), np.float32).astype(np.float64)
    if values.shape != (4,) or not np.isfinite(values).all() or values[2] > values[3]:
        raise ValueError(f"bad log-odds parameters {params}: need 4 finite values, min <= max")
    return values


def _check_scan(logodds, pose, ranges, angles, max_range, drop_range):
    """Eager checks of `integrate_scan`'s arguments; returns pose, ranges, angles as arrays."""
    pose = np.asarray(pose, np.float64)
    ranges = np.asarray(ranges)
    angles = np.asarray(angles, np.float64)
    if pose.shape != (3,):
        raise ValueError(f"pose must be (x, y, theta), got shape {pose.shape}")
    if not np.isfinite(pose).all():
        raise ValueError(f"pose has a NaN or infinite component: {pose.tolist()}")
    if ranges.ndim != 1 or angles.shape != ranges.shape:
        raise ValueError(
            f"ranges and angles must be 1D of equal length, got {ranges.shape}, {angles.shape}"
        )
    if ranges.size == 0:
        raise ValueError("empty scan: no beams (ranges has length 0)")
    if ranges.dtype not in (np.float32, np.float64):
        ranges = ranges.astype(np.float64)
    negative = ranges < 0
    if negative.any():
        bad = np.flatnonzero(negative)[:8]
        raise ValueError(f"negative ranges at beams {bad.tolist()}: {ranges[bad].tolist()}")
    if not np.isfinite(angles).all():
        raise ValueError("beam angles hold NaN or infinite values")
    if not (math.isfinite(max_range) and max_range > 0):
        raise ValueError(f"max_range must be positive and finite, got {max_range}")
    if not drop_range > 0:
        raise ValueError(f"drop_range must be positive, got {drop_range}")
    cell = _sensor_cell(pose, logodds.origin, logodds.resolution)
    if not (0 <= cell[0] < logodds.shape[0] and 0 <= cell[1] < logodds.shape[1]):
        raise ValueError(
            f"pose ({pose[0]}, {pose[1]}) is outside the map (cell {cell} of shape "
            f"{logodds.shape}, origin {logodds.origin.tolist()}, resolution {logodds.resolution})"
        )
    return pose, np.ascontiguousarray(ranges), np.ascontiguousarray(angles)


@numba.njit(cache=True, nogil=True)
def _snap_floor_scalar(g):
    return int(math.floor(np.rint(g * _SNAP) / _SNAP))


def _sensor_cell(pose, origin, resolution) -> tuple[int, int]:
    """`(row, col)` of world `pose[:2]`, by the integrators' snapped floor."""
    row = _snap_floor_scalar((float(pose[1]) - float(origin[1])) / resolution)
    col = _snap_floor_scalar((float(pose[0]) - float(origin[0])) / resolution)
    return row, col


def _snap_floor(g):
    return jnp.floor(jnp.round(g * _SNAP) / _SNAP).astype(jnp.int32)


# --------------------------------------------------------------------------------------------
# numba reference
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _trace_beam(maps, shape, start, end, returned, coeffs, changes, old, n_changes):
    """Bresenham from the sensor cell `start` to the endpoint cell `end`, in the closed form's
    exact incremental evaluation (no division), applying each cell's clamped update and logging
    state changes; stops at the map edge. Returns the new change-log size and the final cell."""
    log_odds, cells, observed = maps
    height, width = shape
    r, c = start
    dr, dc = end[0] - r, end[1] - c
    n = max(abs(dr), abs(dc))
    two_n = 2 * max(n, 1)
    rem_r, rem_c = n, n
    last_r, last_c = r, c
    for k in range(n + 1):
        if k > 0:
            rem_r += 2 * dr
            rem_c += 2 * dc
            if rem_r >= two_n:
                rem_r -= two_n
                r += 1
            elif rem_r < 0:
                rem_r += two_n
                r -= 1
            if rem_c >= two_n:
                rem_c -= two_n
                c += 1
            elif rem_c < 0:
                rem_c += two_n
                c -= 1
        if r < 0 or r >= height or c < 0 or c >= width:
            break
        # The clamped update, written out here: a call per cell would cost numba refcounting.
        idx = r * width + c
        increment = coeffs[0] if (returned and k == n) else coeffs[1]
        value = np.float32(min(max(np.float64(log_odds[idx]) + increment, coeffs[2]), coeffs[3]))
        log_odds[idx] = value
        state = np.int8(OCCUPIED) if value > 0 else np.int8(FREE)
        if cells[idx] != state:  # log the change; an unobserved (UNKNOWN) cell always changes
            changes[n_changes] = idx
            old[n_changes] = cells[idx]
            cells[idx] = state
            observed[idx] = True
            n_changes += 1
        last_r, last_c = r, c
    return n_changes, last_r, last_c


@numba.njit(cache=True, nogil=True)
def _count_changed(cells, changes, old, n_changes):
    """Cells of the change log whose final state differs from their state before the scan (the
    first logged old state of each cell). Marks visited cells with a sentinel, then restores."""
    sentinel = np.int8(1)  # no cell state
    final = np.empty(n_changes, np.int8)
    n_changed = 0
    for i in range(n_changes):
        idx = changes[i]
        final[i] = cells[idx]
        if final[i] != sentinel:
            n_changed += final[i] != old[i]
            cells[idx] = sentinel
    for i in range(n_changes):
        if final[i] != sentinel:
            cells[changes[i]] = final[i]
    return n_changed


@numba.njit(cache=True, nogil=True)
def _integrate_kernel(maps, shape, geometry, ranges, angles, limits, coeffs, changes, old, finals):
    """Integrate every kept beam; returns `(n_kept, n_changed, box)`, `box` the inclusive
    `(r0, c0, r1, c1)` of the sensor and final cells.

    `geometry = (x, y, theta, ox, oy, resolution)`, `limits = (max_range, drop_range)`.
    """
    x, y, theta, ox, oy, res = geometry
    max_range, drop_range = limits
    start = (_snap_floor_scalar((y - oy) / res), _snap_floor_scalar((x - ox) / res))
    box = np.array([start[0], start[1], start[0], start[1]])
    n_kept, n_changes = 0, 0
    for b in range(ranges.shape[0]):
        r = np.float64(ranges[b])
        if not (r < drop_range and math.isfinite(r)):
            continue
        r = min(r, max_range)
        direction = theta + angles[b]
        end = (
            _snap_floor_scalar((y + r * math.sin(direction) - oy) / res),
            _snap_floor_scalar((x + r * math.cos(direction) - ox) / res),
        )
        n_changes, r_f, c_f = _trace_beam(
            maps, shape, start, end, r < max_range, coeffs, changes, old, n_changes
        )
        finals[n_kept, 0], finals[n_kept, 1] = r_f, c_f
        box[0], box[1] = min(box[0], r_f), min(box[1], c_f)
        box[2], box[3] = max(box[2], r_f), max(box[3], c_f)
        n_kept += 1
    return n_kept, _count_changed(maps[1], changes, old, n_changes), box


def integrate_scan(
    logodds: LogOddsMap,
    pose: Float[Array, "3"],
    ranges: Float[Array, " n"],
    angles: Float[Array, " n"],
    *,
    max_range: float,
    drop_range: float = 80.0,
    params: LogOddsParams = DEFAULT_PARAMS,
) -> ScanUpdate:
    """Integrate one laser scan into `logodds` in place (numba; the replay's reference).

    **Arguments:**

    - `logodds`: the `LogOddsMap` to update (its `log_odds`, `observed` and `cells`).
    - `pose`: sensor `(x, y, theta)`, world metres and radians; must lie in the map.
    - `ranges`: `float[n]` metres; capped at `max_range` (then a no-return). NaN, inf and ranges
      `>= drop_range` (CARMEN's no-return 81.91) are dropped; negative ranges raise.
    - `angles`: `float[n]` beam angles relative to `theta`.
    - `max_range`, `drop_range`: metres.
    - `params`: the `LogOddsParams` increments.

    **Returns:** a `ScanUpdate`. **Raises:** `ValueError` for an empty scan, a non-finite pose, a
    pose outside the map, negative ranges or mismatched shapes.
    """
    pose, ranges, angles = _check_scan(logodds, pose, ranges, angles, max_range, drop_range)
    coeffs = _coefficients(params)
    changes, old = logodds._change_log(ranges.size, max_range)
    finals = np.empty((ranges.size, 2), np.int32)
    origin, res = logodds.origin, logodds.resolution
    geometry = np.array([pose[0], pose[1], pose[2], origin[0], origin[1], res])
    limits = np.array([max_range, drop_range], np.float64)
    maps = (logodds.log_odds.reshape(-1), logodds.cells.reshape(-1), logodds.observed.reshape(-1))
    n_kept, n_changed, box = _integrate_kernel(
        maps, logodds.shape, geometry, ranges, angles, limits, coeffs, changes, old, finals
    )
    height, width = logodds.shape
    area = (
        max(int(box[0]) - 1, 0),
        max(int(box[1]) - 1, 0),
        min(int(box[2]) + 2, height),
        min(int(box[3]) + 2, width),
    )
    return ScanUpdate(area, finals[:n_kept], _sensor_cell(pose, origin, res), int(n_changed))


# --------------------------------------------------------------------------------------------
# Pure JAX twin
# --------------------------------------------------------------------------------------------


def _beam_lines(shape, pose, ranges, angles, resolution, origin, limits, n_steps):
    """Bresenham cells `int32[n, S]` of every beam, their validity and hit masks (closed form)."""
    height, width = shape
    max_range, drop_range = limits[0], limits[1]
    keep = jnp.isfinite(ranges) & (ranges >= 0) & (ranges < drop_range)
    r = jnp.where(keep, jnp.minimum(ranges, max_range), 0.0)
    direction = pose[2] + angles
    end_c = _snap_floor((pose[0] + r * jnp.cos(direction) - origin[0]) / resolution)
    end_r = _snap_floor((pose[1] + r * jnp.sin(direction) - origin[1]) / resolution)
    c_s = _snap_floor((pose[0] - origin[0]) / resolution)
    r_s = _snap_floor((pose[1] - origin[1]) / resolution)
    dr, dc = (end_r - r_s)[:, None], (end_c - c_s)[:, None]
    n = jnp.maximum(jnp.abs(dr), jnp.abs(dc))
    k = jnp.arange(n_steps + 1, dtype=jnp.int32)[None, :]
    rows = r_s + jnp.floor_divide(2 * k * dr + n, 2 * jnp.maximum(n, 1))
    cols = c_s + jnp.floor_divide(2 * k * dc + n, 2 * jnp.maximum(n, 1))
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    valid = (k <= n) & keep[:, None] & inside
    is_hit = valid & (k == n) & (keep & (r < max_range))[:, None]
    return jnp.where(valid, rows, height), cols, is_hit  # invalid rows fall off the map


@functools.partial(jax.jit, static_argnames=("n_steps",))
def _integrate_jax(
    log_odds, observed, resolution, origin, pose, ranges, angles, limits, coeffs, *, n_steps
):
    height, width = log_odds.shape
    rows, cols, is_hit = _beam_lines(
        log_odds.shape, pose, ranges, angles, resolution, origin, limits, n_steps
    )

    def beam(carry, line):
        log_odds, observed = carry
        rows, cols, is_hit = line
        current = log_odds[jnp.minimum(rows, height - 1), cols].astype(coeffs.dtype)
        increment = jnp.where(is_hit, coeffs[0], coeffs[1])
        value = jnp.clip(current + increment, coeffs[2], coeffs[3]).astype(jnp.float32)
        log_odds = log_odds.at[rows, cols].set(value, mode="drop")
        observed = observed.at[rows, cols].set(True, mode="drop")
        return (log_odds, observed), None

    (log_odds, observed), _ = jax.lax.scan(beam, (log_odds, observed), (rows, cols, is_hit))
    state = jnp.where(log_odds > 0, jnp.int8(OCCUPIED), jnp.int8(FREE))
    return MapArrays(log_odds, observed, jnp.where(observed, state, jnp.int8(UNKNOWN)))


def integrate_scan_jax(
    log_odds: Float[Array, "H W"],
    observed: Bool[Array, "H W"],
    resolution: float,
    origin: Float[Array, "2"],
    pose: Float[Array, "3"],
    ranges: Float[Array, " n"],
    angles: Float[Array, " n"],
    *,
    max_range: float,
    drop_range: float = 80.0,
    params: LogOddsParams = DEFAULT_PARAMS,
    max_steps: int | None = None,
) -> MapArrays:
    """Functional twin of `integrate_scan`: same beams, same updates, new arrays (jit-compiled).

    Every beam's Bresenham line has a fixed `max_steps + 1` cells, masked beyond its end and the
    map edge; the beams are applied in order by a `lax.scan` (one masked scatter each). Dropped
    beams (NaN, inf, negative or `>= drop_range`) are masked instead of raising; the pose must
    lie in the map (not checked). Bit-identical to `integrate_scan` under `jax_enable_x64`
    (without it the update is summed in float32, which gives the same values whenever the sum is
    exact in float64, as it is for increments and log-odds of similar magnitude).

    **Arguments:** as `integrate_scan`, with the map as `log_odds` (`float32[H, W]`) and `observed`
    (`bool[H, W]`), `resolution` (concrete unless `max_steps` is given) and `origin` (world
    `(x, y)`); `max_steps` defaults to `floor(max_range / resolution) + 3`.

    **Returns:** `MapArrays(log_odds, observed, cells)`. **Raises:** `ValueError` (eagerly,
    or when a caller's `jit` runs) for a pose that is not finite, a `resolution` or
    `max_range` not finite and > 0, a `drop_range` not > 0, bad `params` (as `integrate_scan`)
    or ranges and angles that are not 1-D of one length.
    """
    if np.shape(pose) != (3,):
        raise ValueError(f"pose must be (x, y, theta), got shape {np.shape(pose)}")
    if np.ndim(ranges) != 1 or np.shape(angles) != np.shape(ranges):
        raise ValueError(f"ranges and angles must be 1D of equal length, got {np.shape(ranges)}, "
                         f"{np.shape(angles)}")
    pose = check_finite(pose, "integrate_scan_jax: pose")
    resolution = check_positive(resolution, "integrate_scan_jax: resolution")
    max_range = check_positive(max_range, "integrate_scan_jax: max_range")
    if is_concrete(drop_range) and not float(drop_range) > 0:  # NaN too; inf: drop none
        raise ValueError(f"integrate_scan_jax: drop_range must be > 0, got {drop_range}")
    if max_steps is None:
        max_steps = _integration_steps(float(max_range), float(resolution))
    wide = jnp.result_type(float)
    coeffs = jnp.asarray(_coefficients(params)).astype(wide)
    return _integrate_jax(
        jnp.asarray(log_odds, jnp.float32),
        jnp.asarray(observed, bool),
        jnp.asarray(resolution, wide),
        jnp.asarray(origin, wide),
        jnp.asarray(pose, wide),
        jnp.asarray(ranges, wide),
        jnp.asarray(angles, wide),
        jnp.asarray([max_range, drop_range], wide),
        coeffs,
        n_steps=int(max_steps),
    )


# --------------------------------------------------------------------------------------------
# Active areas
# --------------------------------------------------------------------------------------------


def merge_active_areas(
    *areas: tuple[int, int, int, int] | None,
) -> tuple[int, int, int, int] | None:
    """Union bounding box of half-open `(r0, c0, r1, c1)` areas (several scans between detector
    calls). Empty areas (`r0 >= r1` or `c0 >= c1`) and `None` are ignored; `None` if all are."""
    boxes = [a for a in areas if a is not None and a[0] < a[2] and a[1] < a[3]]
    if not boxes:
        return None
    r0, c0, r1, c1 = zip(*boxes, strict=True)
    return (int(min(r0)), int(min(c0)), int(max(r1)), int(max(c1)))
