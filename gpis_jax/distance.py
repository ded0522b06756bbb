"""A metric distance from the map: the signed distance to its nearest fused surface point.

The GP fields of `query_map` are metric only near the surface (the classic field is not a
distance at all away from it; log-GPIS bends with the kernel), and outside every cluster they
read the prior. The map's fused points are samples of the surface, each with a normal; the
distance to the nearest one is a Euclidean distance to the sampled surface, off by at most
about half the sample spacing at the surface and by a vanishing share far from it:

    d̂(x) = sign(n_p · (x - p)) |x - p|,   p = argmin_{valid p_i} |x - p_i|

with `n_p` the point's (outward, camera-facing) normal. Exact nearest neighbours by brute
force, in chunks of queries (`chunk`) against the valid point slots (packed to the front, in
blocks up to their count): pure, jit- and vmap-able, `O(Q N_valid)` work. The sign is that of
the nearest point's side, which is wrong behind thin structures seen from one side only.

*A known ground plane* (`ground_z`, as `gpis_jax.FusionConfig.ground_z`): a scene standing on
the plane `z = ground_z` has surface beyond the mapped box too, where the map holds no point
(a pile mapped in a box of its size: the nearest surface of a point 0.5 m above a brick is
often the ground outside the box). The plane then counts as a surface with normal `+z`, and
`d̂(x) = x_z - ground_z` wherever that is nearer than the nearest point, but inside an object
(the nearest point says so, and the query is above the plane): the ground under an object is
not exposed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Int

from checks import check_count
from gpis_jax.map import GPISMap

__all__ = ["NearestSurface", "nearest_surface"]

_POINT_BLOCK = 4096  # point slots compared with a chunk of queries at a time


class NearestSurface(NamedTuple):
    """`nearest_surface`'s result per query: `distance` `float[Q]` (signed, metres; +inf with
    no valid point and no ground, or for a query that is not finite), `index` `int32[Q]` (the
    nearest point's slot; -1 none, -2 the ground plane), `point` `float[Q, 3]` and `normal`
    `float[Q, 3]` of that point (the query's foot on the plane and `+z` for the ground; zeros
    with none)."""

    distance: Float[Array, " Q"]
    index: Int[Array, " Q"]
    point: Float[Array, "Q 3"]
    normal: Float[Array, "Q 3"]


def nearest_surface(
    m: GPISMap,
    x: Float[ArrayLike, "Q 3"],
    *,
    chunk: int = 1024,
    ground_z: ArrayLike | None = None,
) -> NearestSurface:
    """The signed distance from each query to the map's nearest valid fused point (module
    docstring).

    **Arguments:** `m`, the map; `x` `float[Q, 3]` world points; `chunk` (static) queries per
    step (memory: `chunk · 4096` distances); `ground_z`: the height of a known ground
    plane (world z, metres; traced), which then counts as surface (module docstring); None:
    the fused points alone.

    **Returns:** a `NearestSurface`.
    """
    x = jnp.asarray(x, m.dtype)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"query points must have shape (Q, 3), got {x.shape}")
    chunk = check_count(chunk, "nearest_surface: chunk")
    q = x.shape[0]
    pad = (-q) % chunk
    xs = jnp.concatenate([x, jnp.zeros((pad, 3), x.dtype)]).reshape(-1, chunk, 3)
    points, normals, valid = m.points, m.normals, m.valid
    # The search runs over the valid slots only, packed to the front (in slot order, so ties go
    # to the lowest slot as an argmin over all slots would), block by block up to their count;
    # it only picks indices, so it sees no gradient and the distance is recomputed below.
    order = jnp.argsort(~valid, stable=True).astype(jnp.int32)
    n_valid = jnp.sum(valid, dtype=jnp.int32)
    block = min(_POINT_BLOCK, m.max_points)
    n_pad = -(-m.max_points // block) * block
    packed = jnp.concatenate(
        [lax.stop_gradient(points)[order], jnp.zeros((n_pad - m.max_points, 3), points.dtype)]
    )

    def step(xb):
        xb = lax.stop_gradient(xb)
        rows = jnp.arange(xb.shape[0])

        def body(carry):
            j, best, arg = carry
            pts = lax.dynamic_slice(packed, (j * block, jnp.zeros((), jnp.int32)), (block, 3))
            d2 = jnp.sum((xb[:, None, :] - pts[None, :, :]) ** 2, axis=-1)
            live = j * block + jnp.arange(block) < n_valid
            d2 = jnp.where(live[None, :], d2, jnp.inf)
            k = jnp.argmin(d2, axis=1).astype(jnp.int32)
            dk = d2[rows, k]
            better = dk < best
            return j + 1, jnp.where(better, dk, best), jnp.where(better, j * block + k, arg)

        init = (jnp.zeros((), jnp.int32), jnp.full(xb.shape[0], jnp.inf, xb.dtype),
                jnp.zeros(xb.shape[0], jnp.int32))
        _, best, arg = lax.while_loop(lambda c: c[0] * block < n_valid, body, init)
        return order[arg], best

    index, best = jax.lax.map(step, xs)
    index, best = index.reshape(-1)[:q], best.reshape(-1)[:q]
    found = jnp.isfinite(best)
    p = jnp.where(found[:, None], points[index], 0.0)
    n = jnp.where(found[:, None], normals[index], 0.0)
    d2 = jnp.sum((x - p) ** 2, axis=-1)  # the gradient's path (the search had none)
    side = jnp.sum(n * (x - p), axis=-1)
    # double where: a query on a point has distance 0 with a finite gradient
    safe = jnp.where(found & (d2 > 0), d2, 1.0)
    magnitude = jnp.where(found & (d2 > 0), jnp.sqrt(safe), jnp.where(found, 0.0, jnp.inf))
    distance = jnp.where(side < 0, -magnitude, magnitude)
    index = jnp.where(found, index, -1).astype(jnp.int32)
    if ground_z is not None:
        g = jnp.asarray(ground_z, x.dtype)
        height = x[:, 2] - g
        # Not inside an object: the ground under a brick is no exposed surface.
        plane = (jnp.abs(height) < jnp.abs(distance)) & ((distance >= 0) | (height < 0))
        foot = x.at[:, 2].set(g)
        up = jnp.zeros_like(x).at[:, 2].set(1.0)
        distance = jnp.where(plane, height, distance)
        index = jnp.where(plane, -2, index).astype(jnp.int32)
        p = jnp.where(plane[:, None], foot, p)
        n = jnp.where(plane[:, None], up, n)
    # a query that is not finite has no nearest point: flagged (index -1, distance +inf),
    # never a NaN distance passed on
    ok = jnp.all(jnp.isfinite(x), axis=1)
    distance = jnp.where(ok, distance, jnp.inf)
    index = jnp.where(ok, index, -1).astype(jnp.int32)
    p = jnp.where(ok[:, None], p, 0.0)
    n = jnp.where(ok[:, None], n, 0.0)
    return NearestSurface(distance, index, p, n)
