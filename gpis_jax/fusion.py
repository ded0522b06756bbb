"""Online fusion: integrate depth frames into the clustered GPIS map, one jitted call a frame.

`integrate(map, depth, K, T_world_cam)` runs, inside one `jax.jit`:

1. **Back-projection.** Every pixel with a return (finite depth inside `(min_depth,
   max_depth)`; 0, NaN and inf are masked) becomes the camera-frame point `z K⁻¹ (u, v, 1)`.
2. **Normals from the organised image.** The tangents along image rows and columns are central
   differences of the neighbouring points (one-sided where a neighbour is missing or lies
   across a depth discontinuity, `|z_q - z_p| > max_slope · z_p / f`: a step larger than a
   surface inclined at `atan(max_slope)` to the view ray shows, per pixel of focal length `f`);
   the normal is their cross
   product, turned to face the camera. Pixels with no usable neighbour along a row or a column
   get no point.
3. **Noise, as GPisMap (Lee et al. 2019).** With the range `r = |p|` and the incidence cosine
   `c = max(-n·p/r, min_cos)`, the value (position) noise variance is
   `σ² = σ₀² clip(r / r₀, 1, 100) + σ₀² (1 - c²)/c²` (range term and view-angle term) and the
   gradient (normal) noise variance `σ_g² = clip(σ_g0² + 0.1 σ₀² (1 - c²)/c², σ_g0², 1)`
   (`NoiseModel`; GPisMap3's `σ₀² = 10⁻³`, `σ_g0² = 10⁻²`, `r₀ = 1 m`).
4. **Removal (dynamic scenes).** Mapped points that the frame shows to lie in free space are
   removed (`gpis_jax.dynamic.free_space_test`), before anything is added.
5. **Virtual wall** (optional): pseudo-surface points on the boundary of the frame's observed
   free space (`gpis_jax.dynamic.virtual_wall`), with a large noise.
6. **Merging.** Points are reduced to one per leaf voxel and merged with the mapped point of
   their voxel by inverse-variance fusion, or added (`gpis_jax.map.insert_points`).
7. **Refit** of the touched clusters only (`gpis_jax.map.refit`).

Every size is static (`H·W` pixel rows, the map's capacities), so a frame is one compiled
program with no host round trip; the same program serves every frame of a given size.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_count, check_options, is_concrete
from gpis_jax._camera import (
    backproject,
    check_depth,
    check_intrinsics,
    check_pose,
    rotate_to_world,
    shift,
    to_world,
)
from gpis_jax.dynamic import _free, _virtual_wall
from gpis_jax.map import GPISMap, _remove, insert_points, refit

__all__ = [
    "FrameStats",
    "FusionConfig",
    "NoiseModel",
    "frame_normals",
    "integrate",
    "measurement_noise",
    "observe_frame",
]


def _scalar(value):
    """Numbers as arrays (traced under `jit`) without touching a device at import time."""
    return value if isinstance(value, jax.Array) else np.asarray(value, float)


def _optional_scalar(value):
    return None if value is None else _scalar(value)


def _flag(value):
    return value if isinstance(value, jax.Array) else np.asarray(value, bool)


class NoiseModel(eqx.Module):
    """GPisMap's measurement noise model (module docstring, step 3); variances.

    **Fields:** `position` (`σ₀²`), `gradient` (`σ_g0²`), `reference_range` (`r₀`, metres),
    `min_cos` (the smallest incidence cosine used).
    """

    position: Float[Array, ""] = eqx.field(default=1e-3, converter=_scalar)
    gradient: Float[Array, ""] = eqx.field(default=1e-2, converter=_scalar)
    reference_range: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    min_cos: Float[Array, ""] = eqx.field(default=0.1, converter=_scalar)

    def __check_init__(self):
        # a variance <= 0 would drop every point (`insert_points`), a min_cos of 0 divides by 0
        positive = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        check_options("NoiseModel", position=(self.position, *positive),
                      gradient=(self.gradient, *positive),
                      reference_range=(self.reference_range, *positive),
                      min_cos=(self.min_cos, lambda v: (v > 0) & (v <= 1), "in (0, 1]"))


_NONNEG = (lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0")
_POSITIVE = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")


class FusionConfig(eqx.Module):
    """Options of `integrate`. Numbers are traced (changing them does not recompile); flags
    and sizes are static.

    - `noise`: the `NoiseModel`.
    - `min_depth`, `max_depth`: valid depth range (metres; outside: no return).
    - `max_slope`: the depth step between neighbouring pixels, in pixel footprints `z / f`, that
        breaks a surface (normals, walls); 8 allows surfaces up to 83° from frontal.
    - `min_noise`, `min_grad_noise`: floors of fused noise variances; `min_move`,
        `min_change`: fusions changing a point less than this are skipped
        (`gpis_jax.map.insert_points`).
    - `remove`: run the free-space removal test (False: static fusion, as GPisMap);
        `margin`, `relative`, `quadratic`, `window` (static): its tolerance `margin +
        relative·D + quadratic·D²` at measured depth `D` and its pixel window
        (`gpis_jax.dynamic`; `gpis_jax.sensor_margins` sets the tolerance from a sensor's
        noise; the defaults, 1 cm + 1 %, are a fixed guess); `ground_z`: a known ground
        plane's height, over which rays without a return count as free up to the plane or
        `max_depth` (None: they abstain; `gpis_jax.dynamic`).
    - `wall` (static): add virtual-wall points; `wall_noise`, `wall_grad_noise`: their noise
        variances (30 times a real point's, so that the wall reads as an uncertain surface);
        `wall_min_gap`, `wall_near` and (static) `wall_stride`, `wall_edges`, `wall_samples`,
        `wall_frustum`: as `gpis_jax.dynamic.virtual_wall`.
    """

    noise: NoiseModel = NoiseModel()
    min_depth: Float[Array, ""] = eqx.field(default=0.0, converter=_scalar)
    max_depth: Float[Array, ""] = eqx.field(default=10.0, converter=_scalar)
    max_slope: Float[Array, ""] = eqx.field(default=8.0, converter=_scalar)
    min_noise: Float[Array, ""] = eqx.field(default=1e-4, converter=_scalar)
    min_grad_noise: Float[Array, ""] = eqx.field(default=1e-3, converter=_scalar)
    min_move: Float[Array, ""] = eqx.field(default=1e-4, converter=_scalar)
    min_change: Float[Array, ""] = eqx.field(default=0.05, converter=_scalar)
    remove: Bool[Array, ""] = eqx.field(default=True, converter=_flag)
    margin: Float[Array, ""] = eqx.field(default=0.01, converter=_scalar)
    relative: Float[Array, ""] = eqx.field(default=0.01, converter=_scalar)
    quadratic: Float[Array, ""] = eqx.field(default=0.0, converter=_scalar)
    window: int = eqx.field(default=1, static=True)
    ground_z: Float[Array, ""] | None = eqx.field(default=None, converter=_optional_scalar)
    wall: bool = eqx.field(default=False, static=True)
    wall_noise: Float[Array, ""] = eqx.field(default=3e-2, converter=_scalar)
    wall_grad_noise: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    wall_min_gap: Float[Array, ""] = eqx.field(default=0.05, converter=_scalar)
    wall_near: Float[Array, ""] = eqx.field(default=0.1, converter=_scalar)
    wall_stride: int = eqx.field(default=4, static=True)
    wall_edges: int = eqx.field(default=4096, static=True)
    wall_samples: int = eqx.field(default=8, static=True)
    wall_frustum: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        # numbers are checked when concrete (a config built or changed under `jit` is not)
        check_options(
            "FusionConfig", min_depth=(self.min_depth, *_NONNEG),
            max_slope=(self.max_slope, *_POSITIVE), min_noise=(self.min_noise, *_NONNEG),
            min_grad_noise=(self.min_grad_noise, *_NONNEG), min_move=(self.min_move, *_NONNEG),
            min_change=(self.min_change, *_NONNEG), margin=(self.margin, *_NONNEG),
            relative=(self.relative, *_NONNEG), quadratic=(self.quadratic, *_NONNEG),
            wall_noise=(self.wall_noise, *_POSITIVE),
            wall_grad_noise=(self.wall_grad_noise, *_POSITIVE),
            wall_min_gap=(self.wall_min_gap, *_NONNEG), wall_near=(self.wall_near, *_NONNEG),
        )
        if is_concrete(self.max_depth) and is_concrete(self.min_depth) and not (
                float(self.max_depth) > float(self.min_depth)):  # NaN fails too; inf is no limit
            raise ValueError(f"FusionConfig.max_depth must be > min_depth, got {self.max_depth} "
                             f"and {self.min_depth}")
        if self.ground_z is not None:
            check_options("FusionConfig", ground_z=(self.ground_z, np.isfinite, "finite"))
        check_count(self.window, "FusionConfig.window", 0)
        for name in ("wall_stride", "wall_edges", "wall_samples"):
            check_count(getattr(self, name), f"FusionConfig.{name}")


class FrameStats(NamedTuple):
    """What one `integrate` call did: `observed` surface pixels, `removed` map points, `wall`
    points offered, and the map's `points` and `clusters` afterwards (int32 scalars)."""

    observed: Int[Array, ""]
    removed: Int[Array, ""]
    wall: Int[Array, ""]
    points: Int[Array, ""]
    clusters: Int[Array, ""]


def frame_normals(
    points: Float[ArrayLike, "H W 3"],
    valid: Bool[ArrayLike, "H W"],
    focal: ArrayLike,
    *,
    max_slope: ArrayLike = 8.0,
) -> tuple[Float[Array, "H W 3"], Bool[Array, "H W"]]:
    """Unit normals of an organised camera-frame cloud, facing the camera (module docstring).

    `focal` is the focal length in pixels (e.g. `(fx + fy) / 2`).

    **Returns:** `(normals, ok)`; `ok` is False where no normal could be formed.
    """
    p = jnp.asarray(points)
    valid = jnp.asarray(valid, bool)
    z = p[..., 2]

    def neighbour(dv, du):
        q = shift(p, dv, du, 0)
        step = jnp.abs(q[..., 2] - z)
        ok = valid & shift(valid, dv, du, False) & (step <= max_slope * z / focal)
        return q, ok

    def tangent(plus, minus):
        (qp, okp), (qm, okm) = plus, minus
        one_sided = jnp.where(okp[..., None], qp - p, jnp.where(okm[..., None], p - qm, 0))
        return jnp.where((okp & okm)[..., None], (qp - qm) / 2, one_sided), okp | okm

    tu, oku = tangent(neighbour(0, 1), neighbour(0, -1))
    tv, okv = tangent(neighbour(1, 0), neighbour(-1, 0))
    n = jnp.cross(tv, tu)
    n2 = jnp.sum(n * n, -1)
    ok = oku & okv & (n2 > 0)
    n = n / jnp.sqrt(jnp.where(ok, n2, 1))[..., None]
    facing = jnp.sum(n * p, -1) < 0
    n = jnp.where(facing[..., None], n, -n)
    return jnp.where(ok[..., None], n, 0), ok


def measurement_noise(
    points: Float[ArrayLike, "... 3"], normals: Float[ArrayLike, "... 3"], model: NoiseModel
) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """GPisMap's value and gradient noise variances of camera-frame points (module docstring)."""
    p = jnp.asarray(points)
    dtype = p.dtype
    r = jnp.linalg.norm(p, axis=-1)
    cos = -jnp.sum(p * normals, -1) / jnp.where(r > 0, r, 1)
    c = jnp.maximum(cos, model.min_cos.astype(dtype))
    s0 = model.position.astype(dtype)
    g0 = model.gradient.astype(dtype)
    view = s0 * (1 - c * c) / (c * c)
    value = s0 * jnp.clip(r / model.reference_range.astype(dtype), 1, 100) + view
    grad = jnp.clip(g0 + 0.1 * view, g0, 1)
    return value, grad


class Observation(NamedTuple):
    points: Float[Array, "P 3"]
    normals: Float[Array, "P 3"]
    noise: Float[Array, " P"]
    grad_noise: Float[Array, " P"]
    valid: Bool[Array, " P"]


def _observe(depth, K, T, config: FusionConfig) -> tuple[Observation, Bool[Array, "H W"]]:
    dtype = depth.dtype
    p_cam, ok = backproject(
        depth, K, min_depth=config.min_depth.astype(dtype), max_depth=config.max_depth.astype(dtype)
    )
    focal = (K[0, 0] + K[1, 1]) / 2
    n_cam, n_ok = frame_normals(p_cam, ok, focal, max_slope=config.max_slope.astype(dtype))
    noise, grad_noise = measurement_noise(p_cam, n_cam, config.noise)
    obs = Observation(
        points=to_world(T, p_cam).reshape(-1, 3),
        normals=rotate_to_world(T, n_cam).reshape(-1, 3),
        noise=noise.reshape(-1),
        grad_noise=grad_noise.reshape(-1),
        valid=n_ok.reshape(-1),
    )
    return obs, ok


def observe_frame(
    depth: Float[ArrayLike, "H W"],
    K: Float[ArrayLike, "3 3"],
    T_world_cam: Float[ArrayLike, "4 4"],
    *,
    config: FusionConfig | None = None,
    dtype=None,
) -> Observation:
    """Steps 1-3 of `integrate`: one world-frame surface point per pixel (`H·W` rows), with
    outward normal, value and gradient noise variances and a validity mask."""
    dtype = dtype or jnp.result_type(float)
    config = FusionConfig() if config is None else config
    depth = check_depth(depth, dtype)
    K = check_intrinsics(K, dtype)
    return _observe_jit(depth, K, check_pose(T_world_cam, dtype), config)[0]


_observe_jit = eqx.filter_jit(_observe)


@eqx.filter_jit
def _integrate(m: GPISMap, depth, K, T, config: FusionConfig):
    dtype = m.dtype
    T = check_pose(T, dtype)
    obs, depth_ok = _observe(depth, K, T, config)
    ground_z = None if config.ground_z is None else config.ground_z.astype(dtype)
    gone = _free(
        m.points, m.valid, depth, depth_ok, K, T, config.margin.astype(dtype),
        config.relative.astype(dtype), config.window, ground_z, config.max_depth.astype(dtype),
        config.quadratic.astype(dtype),
    ) & config.remove
    removed = jnp.sum(gone, dtype=jnp.int32)
    m = _remove(m, gone)
    points, normals = obs.points, obs.normals
    noise, grad_noise, valid = obs.noise, obs.grad_noise, obs.valid
    virtual = jnp.zeros(valid.shape, bool)
    wall_count = jnp.zeros((), jnp.int32)
    if config.wall:
        w = _virtual_wall(
            depth, K, T, config.max_slope.astype(dtype), config.wall_min_gap.astype(dtype),
            config.min_depth.astype(dtype),
            config.max_depth.astype(dtype), config.wall_near.astype(dtype),
            stride=config.wall_stride, max_edges=config.wall_edges,
            samples=config.wall_samples, frustum=config.wall_frustum,
        )
        k = w.valid.shape[0]
        points = jnp.concatenate([points, w.points])
        normals = jnp.concatenate([normals, w.normals])
        noise = jnp.concatenate([noise, jnp.full(k, config.wall_noise, dtype)])
        grad_noise = jnp.concatenate([grad_noise, jnp.full(k, config.wall_grad_noise, dtype)])
        valid = jnp.concatenate([valid, w.valid])
        virtual = jnp.concatenate([virtual, jnp.ones(k, bool)])
        wall_count = jnp.sum(w.valid, dtype=jnp.int32)
    m = insert_points(
        m, points, normals, noise, grad_noise, valid, virtual,
        min_noise=config.min_noise.astype(dtype),
        min_grad_noise=config.min_grad_noise.astype(dtype),
        min_move=config.min_move.astype(dtype),
        min_change=config.min_change.astype(dtype),
    )
    m = refit(m)
    stats = FrameStats(
        observed=jnp.sum(obs.valid, dtype=jnp.int32),
        removed=removed,
        wall=wall_count,
        points=jnp.sum(m.valid, dtype=jnp.int32),
        clusters=jnp.sum(m.slot_cell >= 0, dtype=jnp.int32),
    )
    return m, stats


def integrate(
    m: GPISMap,
    depth: Float[ArrayLike, "H W"],
    K: Float[ArrayLike, "3 3"],
    T_world_cam: Float[ArrayLike, "4 4"],
    *,
    config: FusionConfig | None = None,
) -> tuple[GPISMap, FrameStats]:
    """Integrate one depth frame into the map (module docstring): one jitted call.

    **Arguments:**

    - `m`: the map (`gpis_jax.map.create_map`).
    - `depth`: `float[H, W]` z-depth in metres; 0, NaN, inf or out-of-range pixels are no
        returns. An empty frame (no return at all) changes nothing, unless `config.ground_z` is
        set (then its rays cleared free space over the ground).
    - `K`: `float[3, 3]` intrinsics; `T_world_cam`: `float[4, 4]` camera-to-world pose. A
        non-finite pose is a clear error (eagerly, or at run time under `jit`).
    - `config`: `FusionConfig` (default: `FusionConfig()`).

    **Returns:** `(map, FrameStats)`.
    """
    config = FusionConfig() if config is None else config
    dtype = m.dtype
    depth = check_depth(depth, dtype)
    K = check_intrinsics(K, dtype)
    T = check_pose(T_world_cam, dtype)
    return _integrate(m, depth, K, T, config)
