"""Depth-sensor noise: z-squared noise, quantisation, range limits, grazing-angle dropouts, sun.

`add_depth_noise(key, frame, camera, noise)` turns a rendered (exact) `RGBD` frame into a
sensor-like one. Per valid pixel, with `z` the true z-depth and `theta` the angle between the
viewing ray and the surface normal:

1. missing return with probability `dropout + (1 - dropout) * ramp(theta)`, where `ramp` rises
   linearly from 0 at `grazing_start` to 1 at `grazing_end` (returns at grazing incidence are
   weak for active stereo and time-of-flight alike);
2. `z + sigma(z) * N(0, 1)` with `sigma(z) = sigma_0 + sigma_z2 * z^2` (stereo depth error grows
   with the square of depth: `dz = z^2 * dd / (f b)` for a disparity error `dd`, focal `f` and
   baseline `b`);
3. with probability `outliers`, a uniform value in `[min_depth, max_depth]` instead;
4. quantised to the depth unit `quantum` (round to nearest);
5. invalid outside `[min_depth, max_depth]`.

Dropped pixels get `depth = 0` and `valid = False`; `geom`/`object` keep the true ids (ground
truth of what the pixel looks at) and `normal`/`rgb` are unchanged.

**Presets and their sources** (datasheet values are specifications, not measurements; where
none exists the value is our assumption, labelled so):

- `D435`: Intel RealSense D400 Series datasheet: depth RMS error <= 2 % at 2 m (within 80 % of
  the field of view), so `sigma(2 m) = 0.04 m` and `sigma_z2 = 0.01 /m`; `sigma_0 = 1 mm`
  (assumed floor); depth unit 1 mm (librealsense's default `depth_units`); range 0.2-10 m
  (datasheet minimum depth about 0.2-0.3 m depending on resolution; 10 m as the practical far
  limit); grazing ramp 70-88 degrees (assumed: the returned power falls with the cosine of the
  incidence, and matte ground is still seen at 70 degrees); no random dropouts or outliers
  (assumed).
- `L515`: Intel RealSense LiDAR Camera L515 datasheet: depth accuracy about 5-14 mm through
  9 m, precision (1 sigma) <= 2.5 mm at 1 m: `sigma = 2 mm + 0.00016 z^2` (2.2 mm at 1 m,
  15 mm at 9 m); depth unit 0.25 mm (the L515's default); range 0.25-9 m; grazing ramp
  70-88 degrees (assumed).
- `L515_SUNLIGHT` (section 5.3.3.2, the beach under direct sunlight; the L515 is specified for
  indoor use and ambient infrared drowns its laser return, Intel's "Optimizing the Intel
  RealSense LiDAR Camera L515 Range" white paper): all assumed, chosen to reproduce the
  qualitative failure of Fig. 5.13 (c, d): `sigma = 2 cm + 0.01 z^2` (6 cm at 2 m), 35 %
  random dropouts, 2 % outliers, range cut to 4 m, grazing ramp from 45 degrees.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from checks import check_options, is_concrete
from scenes.camera import Camera, pixel_rays
from scenes.render import RGBD

__all__ = [
    "D435",
    "L515",
    "L515_SUNLIGHT",
    "DepthNoise",
    "add_depth_noise",
    "depth_sigma",
    "dropout_probability",
    "incidence_angle",
]


class DepthNoise(eqx.Module):
    """Parameters of the depth noise model (see the module docstring); lengths in metres."""

    sigma_0: float | Float[Array, ""] = 0.001
    sigma_z2: float | Float[Array, ""] = 0.01
    quantum: float | Float[Array, ""] = 0.001
    min_depth: float | Float[Array, ""] = 0.2
    max_depth: float | Float[Array, ""] = 10.0
    grazing_start: float | Float[Array, ""] = math.radians(70.0)
    grazing_end: float | Float[Array, ""] = math.radians(88.0)
    dropout: float | Float[Array, ""] = 0.0
    outliers: float | Float[Array, ""] = 0.0

    def __check_init__(self):
        nonneg = (lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0")
        share = (lambda v: (v >= 0) & (v <= 1), "in [0, 1]")
        check_options("DepthNoise", sigma_0=(self.sigma_0, *nonneg),
                      sigma_z2=(self.sigma_z2, *nonneg), quantum=(self.quantum, *nonneg),
                      min_depth=(self.min_depth, *nonneg), dropout=(self.dropout, *share),
                      outliers=(self.outliers, *share),
                      grazing_start=(self.grazing_start, lambda v: (v >= 0) & (v <= np.pi / 2),
                                     "in [0, 90] degrees"),
                      grazing_end=(self.grazing_end, lambda v: (v >= 0) & (v <= np.pi / 2),
                                   "in [0, 90] degrees"))
        if all(is_concrete(v) for v in (self.min_depth, self.max_depth)) and not (
                float(self.max_depth) > float(self.min_depth)):
            raise ValueError(f"DepthNoise.max_depth must be > min_depth, got {self.max_depth} "
                             f"and {self.min_depth}")
        if all(is_concrete(v) for v in (self.grazing_start, self.grazing_end)) and not (
                float(self.grazing_end) >= float(self.grazing_start)):
            raise ValueError("DepthNoise.grazing_end must be >= grazing_start")


D435 = DepthNoise()
L515 = DepthNoise(sigma_0=0.002, sigma_z2=0.00016, quantum=0.00025, min_depth=0.25, max_depth=9.0)
L515_SUNLIGHT = DepthNoise(
    sigma_0=0.02,
    sigma_z2=0.01,
    quantum=0.00025,
    min_depth=0.25,
    max_depth=4.0,
    grazing_start=math.radians(45.0),
    grazing_end=math.radians(88.0),
    dropout=0.35,
    outliers=0.02,
)


def depth_sigma(noise: DepthNoise, z: Float[Array, "..."]) -> Float[Array, "..."]:
    """The standard deviation of the depth noise at z-depth `z`."""
    return noise.sigma_0 + noise.sigma_z2 * z**2


def dropout_probability(noise: DepthNoise, theta: Float[Array, "..."]) -> Float[Array, "..."]:
    """The probability of a missing return at incidence angle `theta` (radians)."""
    span = jnp.maximum(noise.grazing_end - noise.grazing_start, 1e-9)
    ramp = jnp.clip((theta - noise.grazing_start) / span, 0.0, 1.0)
    return noise.dropout + (1.0 - noise.dropout) * ramp


def incidence_angle(frame: RGBD, camera: Camera) -> Float[Array, "H W"]:
    """Angle between each pixel's viewing ray and its surface normal (radians; 0 head-on)."""
    _, dirs = pixel_rays(camera)
    unit = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    cos = jnp.abs(jnp.sum(unit * frame.normal, axis=-1))
    return jnp.arccos(jnp.clip(cos, 0.0, 1.0))


def add_depth_noise(
    key: PRNGKeyArray, frame: RGBD, camera: Camera, noise: DepthNoise = D435
) -> RGBD:
    """A noisy copy of a rendered frame (one frame; vmap over keys, frames and cameras).

    **Arguments:**

    - `key`: a `jax.random` key.
    - `frame`: an exact `RGBD` from `scenes.render.render`.
    - `camera`: the camera that rendered it (for viewing directions).
    - `noise`: the `DepthNoise` parameters (`D435`, `L515`, `L515_SUNLIGHT` or your own).

    **Returns:** the `RGBD` with noisy `depth` and reduced `valid` (see the module docstring).
    """
    if tuple(frame.depth.shape) != (camera.height, camera.width):
        raise ValueError(f"add_depth_noise: the frame's shape {tuple(frame.depth.shape)} is not "
                         f"the camera's ({camera.height}, {camera.width})")
    k_drop, k_noise, k_out, k_val = jax.random.split(key, 4)
    z = frame.depth
    theta = incidence_angle(frame, camera)
    drop = jax.random.uniform(k_drop, z.shape) < dropout_probability(noise, theta)
    z_noisy = z + depth_sigma(noise, z) * jax.random.normal(k_noise, z.shape, z.dtype)
    junk = jax.random.uniform(
        k_val, z.shape, z.dtype, minval=noise.min_depth, maxval=noise.max_depth
    )
    z_noisy = jnp.where(jax.random.uniform(k_out, z.shape) < noise.outliers, junk, z_noisy)
    q = jnp.asarray(noise.quantum, z.dtype)
    z_noisy = jnp.where(q > 0, jnp.round(z_noisy / jnp.where(q > 0, q, 1.0)) * q, z_noisy)
    valid = frame.valid & ~drop & (z_noisy >= noise.min_depth) & (z_noisy <= noise.max_depth)
    return RGBD(
        jnp.where(valid, z_noisy, 0.0), valid, frame.geom, frame.object, frame.normal, frame.rgb
    )
