"""Point filters (masks on a `Cloud`, layout unchanged) and PCL's RGB -> HSV conversion."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from checks import check_true
from pose.cloud import Cloud, select

__all__ = ["distance_filter", "hue_filter", "pass_through", "rgb_to_hsv"]

_AXES = {"x": 0, "y": 1, "z": 2}


def pass_through(
    cloud: Cloud, axis: str | int, low: float, high: float, *, negative: bool = False
) -> Cloud:
    """Keep the points with `low <= p[axis] <= high` (PCL `PassThrough`; `negative` inverts).

    Thesis eq. 5.16 is `pass_through(cloud, "z", -inf, z_limit)` (strictly, points with
    `z >= z_limit` go; the boundary has measure zero).
    """
    a = _AXES.get(axis, -1) if isinstance(axis, str) else int(axis)
    if a not in (0, 1, 2):
        raise ValueError(f"axis must be x, y, z or 0, 1, 2; got {axis!r}")
    low = check_true(jnp.asarray(low) <= jnp.asarray(high),
                     f"pass_through: low must be <= high (and not NaN), got {low} and {high}",
                     jnp.asarray(low))
    c = cloud.points[:, a]
    inside = (c >= low) & (c <= high)
    return select(cloud, ~inside if negative else inside)


def distance_filter(
    cloud: Cloud,
    max_distance: float,
    *,
    min_distance: float = 0.0,
    origin: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
) -> Cloud:
    """Keep the points whose Euclidean distance to `origin` lies in `[min, max]` (the sensor
    range filter of System 2; `origin` is the camera centre in the cloud's frame)."""
    max_distance = check_true(
        (jnp.asarray(min_distance) >= 0) & (jnp.asarray(min_distance) <= jnp.asarray(max_distance)),
        f"distance_filter: need 0 <= min_distance <= max_distance, got {min_distance} and "
        f"{max_distance}", jnp.asarray(max_distance))
    o = jnp.asarray(origin, cloud.points.dtype)
    p = cloud.points  # column by column: XLA's CPU code is slow on rows of (N, 3)
    d2 = (p[:, 0] - o[0]) ** 2 + (p[:, 1] - o[1]) ** 2 + (p[:, 2] - o[2]) ** 2
    return select(cloud, (d2 <= max_distance**2) & (d2 >= min_distance**2))


def rgb_to_hsv(rgb: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """PCL's `PointXYZRGBtoXYZHSV`: hue in degrees `[0, 360)`, saturation and value in `[0, 1]`.

    `rgb` in `[0, 1]` is first rounded to 8 bits, as PCL's colours are. Grey (`max == min`)
    has hue 0; black has saturation 0. Ties for the maximum go to red, then green.
    """
    rgb = jnp.asarray(rgb)
    c = jnp.round(jnp.clip(rgb, 0, 1) * 255).astype(jnp.float32)
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    mx = jnp.maximum(r, jnp.maximum(g, b))
    mn = jnp.minimum(r, jnp.minimum(g, b))
    diff = mx - mn
    v = mx / 255.0
    s = jnp.where(mx > 0, diff / jnp.where(mx > 0, mx, 1), 0.0)
    d = jnp.where(diff > 0, diff, 1)
    h = jnp.where(
        mx == r,
        60.0 * ((g - b) / d),
        jnp.where(mx == g, 60.0 * (2 + (b - r) / d), 60.0 * (4 + (r - g) / d)),
    )
    h = jnp.where(diff > 0, h, 0.0)
    h = jnp.where(h < 0, h + 360.0, h)
    return jnp.stack([h, s, v], axis=-1).astype(
        rgb.dtype if jnp.issubdtype(rgb.dtype, jnp.floating) else jnp.float32
    )


def hue_filter(
    cloud: Cloud,
    low: float,
    high: float,
    *,
    min_saturation: float = 0.0,
    min_value: float = 0.0,
) -> Cloud:
    """Keep the points whose hue lies in `[low, high]` degrees (thesis eq. 5.17).

    A range with `low > high` wraps through 0 (e.g. `(340, 20)` for red). Optional saturation
    and value floors drop grey and dark points, whose hue is meaningless.
    """
    low = check_true((jnp.asarray(low) >= 0) & (jnp.asarray(low) <= 360)
                     & (jnp.asarray(high) >= 0) & (jnp.asarray(high) <= 360),
                     f"hue_filter: low and high are hues in [0, 360] degrees, got {low} and "
                     f"{high}", jnp.asarray(low))
    hsv = rgb_to_hsv(cloud.colors)
    h = hsv[..., 0]
    inside = jnp.where(low <= high, (h >= low) & (h <= high), (h >= low) | (h <= high))
    inside = inside & (hsv[..., 1] >= min_saturation) & (hsv[..., 2] >= min_value)
    return select(cloud, inside)
