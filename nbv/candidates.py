"""Candidate base poses around a pile: its footprint contour, split into segments (Fig. 4.1, 4.3).

The thesis projects the GPIS mesh of the pile onto the ground (the red line of Fig. 4.1), splits
that contour into about 50 segments and places one candidate base pose per segment, at a stand-off
distance and facing it; "imaginary" segments lie on the boundary of the unknown space (the grey
bars of Fig. 4.3), where the contour is not yet observed.

Here the footprint is any field on a `GroundGrid` (a height map of the map's top surface, or a
negated signed distance at a small height): the pile is where ``field > level`` and the map is
known (``known > known_threshold``). The contour is found as a *star-shaped* polygon around the
footprint's centroid: along each of ``K = num_segments`` rays the outermost crossing of the level,
refined by linear interpolation between ray samples, so the result has a static size and is
differentiable in the field. Piles are star-shaped about their centroid to a good approximation;
`contour_reference` (scikit-image marching squares) is the reference it is tested against.

A contour point is *imaginary* when the ground just beyond it is unknown (the contour there is
the edge of what was seen, not the pile's edge), or when its ray meets no known pile at all (it is
then placed where the ray enters unknown space). Segment ``k`` joins points ``k`` and ``k + 1``
(counter-clockwise); its candidate base sits ``standoff`` metres out along the segment's outward
normal, yawed to face the segment. A candidate is valid when its segment exists and the base disc
is on the grid and clear of the known pile and of any ``blocked`` cells.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_options
from nbv import status
from nbv.grid import GroundGrid, bilinear, cell_centres, inside_grid, nearest
from optional_extras import require

__all__ = [
    "CandidateSpec",
    "Candidates",
    "contour_reference",
    "pile_candidates",
    "pile_components",
    "scene_candidates",
]


class CandidateSpec(eqx.Module):
    """How candidates are made.

    **Fields:**

    - `num_segments`: static, contour segments (= candidates) per pile (thesis: about 50).
    - `ray_samples`: static, samples along each ray from the footprint centre.
    - `max_radius`: farthest contour point from the centre, metres.
    - `level`: the footprint is where the field exceeds it (metres of height for a height map).
    - `known_threshold`: a cell is known where ``known`` exceeds it.
    - `standoff`: distance from a segment's midpoint to its candidate base centre, metres.
    - `base_radius`: radius of the disc the base occupies (collision check), metres.
    - `unknown_is_obstacle`: static; if set, bases may not stand on unknown ground either.
    - `join_cells`: static; footprint parts at most ``2 * join_cells`` cells apart are one pile
        (`scene_candidates`). A gap narrower than the base cannot be driven into, so the parts
        of one pile seen through gaps between its bricks must not each get a ring of candidates
        (one part's ring would stand in the other part's unseen bricks). 0: no joining.
    """

    num_segments: int = eqx.field(static=True, default=50)
    ray_samples: int = eqx.field(static=True, default=96)
    max_radius: float | Array = 2.0
    level: float | Array = 0.03
    known_threshold: float | Array = 0.5
    standoff: float | Array = 0.85
    base_radius: float | Array = 0.4
    unknown_is_obstacle: bool = eqx.field(static=True, default=False)
    join_cells: int = eqx.field(static=True, default=0)

    def __check_init__(self):
        if self.num_segments < 3 or self.ray_samples < 2 or self.join_cells < 0:
            raise ValueError(f"CandidateSpec needs num_segments >= 3, ray_samples >= 2 and "
                             f"join_cells >= 0, got {self.num_segments}, {self.ray_samples} and "
                             f"{self.join_cells}")
        positive = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        check_options("CandidateSpec", max_radius=(self.max_radius, *positive),
                      standoff=(self.standoff, *positive),
                      base_radius=(self.base_radius, *positive),
                      known_threshold=(self.known_threshold, lambda v: (v >= 0) & (v <= 1),
                                       "in [0, 1]"),
                      level=(self.level, np.isfinite, "finite"))


class Candidates(eqx.Module):
    """The candidate base poses of one pile (leading batch axes under `jax.vmap`).

    **Fields:**

    - `pose`: `float[K, 3]`, base ``(x, y, yaw)`` in the world frame; yaw faces the segment.
    - `contour`: `float[K, 2]`, contour points (counter-clockwise); segment ``k`` joins
        ``contour[k]`` and ``contour[(k + 1) % K]``.
    - `midpoint`: `float[K, 2]`, segment midpoints.
    - `normal`: `float[K, 2]`, outward unit normals of the segments.
    - `imaginary`: `bool[K]`, segments on the boundary of unknown space.
    - `exists`: `bool[K]`, segments that exist (both end points found).
    - `valid`: `bool[K]`, candidates whose segment exists and whose base is free.
    - `centre`: `float[K, 2]`, the centroid of each candidate's pile (where its ray starts).
    - `pile`: `int[K]`, which pile of the scene the candidate belongs to.
    - `status`: `int[]`, `status.OK`, `status.EMPTY_MAP` or `status.NO_CANDIDATE`.
    """

    pose: Float[Array, "K 3"]
    contour: Float[Array, "K 2"]
    midpoint: Float[Array, "K 2"]
    normal: Float[Array, "K 2"]
    imaginary: Bool[Array, " K"]
    exists: Bool[Array, " K"]
    valid: Bool[Array, " K"]
    centre: Float[Array, "K 2"]
    pile: Int[Array, " K"]
    status: Int[Array, ""]


def _safe_normalise(v: Float[Array, "2"], fallback: Float[Array, "2"]) -> Float[Array, "2"]:
    """``v / |v|``, or `fallback` for a (near) zero `v`, with finite gradients either way."""
    sq = jnp.sum(v * v)
    ok = sq > 1e-18
    safe = jnp.where(ok, v, jnp.ones_like(v))  # double-where: no NaN gradient at v == 0
    return jnp.where(ok, safe / jnp.sqrt(jnp.sum(safe * safe)), fallback)


def _footprint_centre(grid, field, known, spec) -> tuple[Float[Array, "2"], Bool[Array, ""]]:
    """Centroid of the known footprint, and whether there is any."""
    pile = (field > spec.level) & (known > spec.known_threshold)
    weight = pile.astype(field.dtype)
    total = weight.sum()
    centres = cell_centres(grid)
    safe_total = jnp.where(total > 0, total, 1.0)
    centre = jnp.einsum("ij,ijk->k", weight, centres) / safe_total
    fallback = grid.origin + grid.extent / 2
    return jnp.where(total > 0, centre, fallback), total > 0


def _ray_crossing(grid, field, known, centre, direction, spec):
    """Radius of the contour along one ray, whether it is imaginary, whether it exists."""
    n = spec.ray_samples
    step = spec.max_radius / n
    radii = (jnp.arange(n) + 1.0) * step
    points = centre[None, :] + radii[:, None] * direction[None, :]
    f = jax.vmap(lambda p: bilinear(grid, field, p))(points)
    k = jax.vmap(lambda p: bilinear(grid, known, p))(points)
    on_grid = jax.vmap(lambda p: inside_grid(grid, p))(points)
    is_known = (k > spec.known_threshold) & on_grid
    pile = (f > spec.level) & is_known
    any_pile = jnp.any(pile)
    last = jnp.max(jnp.where(pile, jnp.arange(n), -1))  # outermost pile sample
    nxt = jnp.minimum(last + 1, n - 1)
    # Linear interpolation of the level crossing between the last pile sample and the next one.
    f0, f1 = f[jnp.maximum(last, 0)], f[nxt]
    denom = f0 - f1
    safe = jnp.where(jnp.abs(denom) > 1e-12, denom, 1.0)
    frac = jnp.clip(jnp.where(jnp.abs(denom) > 1e-12, (f0 - spec.level) / safe, 0.0), 0.0, 1.0)
    frac = jnp.where(last < n - 1, frac, 0.0)
    r_pile = radii[jnp.maximum(last, 0)] + frac * step
    beyond_unknown = ~is_known[nxt] & (last < n - 1)
    # No pile on this ray: the contour is the edge of the known ground (imaginary), if any.
    unknown = ~is_known
    first_unknown = jnp.argmax(unknown)
    any_unknown = jnp.any(unknown)
    r_edge = radii[first_unknown]
    radius = jnp.where(any_pile, r_pile, r_edge)
    imaginary = jnp.where(any_pile, beyond_unknown, True)
    exists = any_pile | any_unknown
    return radius, imaginary, exists


def _base_is_free(grid, field, known, blocked, xy, spec) -> Bool[Array, ""]:
    """Whether the base disc at `xy` is on the grid and clear of known pile and blocked cells."""
    angles = jnp.linspace(0.0, 2 * jnp.pi, 12, endpoint=False)
    ring = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
    offsets = jnp.concatenate(
        [jnp.zeros((1, 2)), 0.5 * spec.base_radius * ring, spec.base_radius * ring], 0
    )
    points = xy[None, :] + offsets

    def clear(p):
        f = nearest(grid, field, p)
        k = nearest(grid, known, p)
        is_known = k > spec.known_threshold
        pile = (f > spec.level) & is_known
        bad = pile | nearest(grid, blocked, p)
        if spec.unknown_is_obstacle:
            bad = bad | ~is_known
        return ~bad

    return inside_grid(grid, xy) & jnp.all(jax.vmap(clear)(points))


def pile_candidates(
    grid: GroundGrid,
    field: Float[ArrayLike, "H W"],
    known: Float[ArrayLike, "H W"],
    *,
    blocked: Bool[ArrayLike, "H W"] | None = None,
    spec: CandidateSpec | None = None,
) -> Candidates:
    """Candidate base poses around the pile of one scene (vmap for a batch).

    **Arguments:**

    - `grid`: ground grid geometry.
    - `field`: `float[H, W]`, the pile is where it exceeds `spec.level` (a height map, metres).
    - `known`: `float[H, W]` in ``[0, 1]``: how well each cell is observed (1 - normalised
        variance of the map); a cell is known above `spec.known_threshold`.
    - `blocked`: optional `bool[H, W]`, other obstacles bases must keep clear of.
    - `spec`: a `CandidateSpec` (default `CandidateSpec()`).

    **Returns:** `Candidates` with ``K = spec.num_segments`` slots. With no known pile the
    status is `status.EMPTY_MAP` and no candidate is valid; with candidates but none free,
    `status.NO_CANDIDATE`.
    """
    spec = CandidateSpec() if spec is None else spec
    field = jnp.asarray(field, float)
    known = jnp.asarray(known, float)
    if field.shape != grid.shape or known.shape != grid.shape:
        raise ValueError(
            f"field {field.shape} and known {known.shape} must have the grid's shape {grid.shape}"
        )
    blocked = jnp.zeros(grid.shape, bool) if blocked is None else jnp.asarray(blocked, bool)
    k = spec.num_segments
    centre, has_pile = _footprint_centre(grid, field, known, spec)
    angles = jnp.arange(k) * (2 * jnp.pi / k)
    directions = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
    radius, point_imaginary, point_exists = jax.vmap(
        lambda d: _ray_crossing(grid, field, known, centre, d, spec)
    )(directions)
    contour = centre[None, :] + radius[:, None] * directions
    after = jnp.roll(contour, -1, axis=0)
    midpoint = 0.5 * (contour + after)
    tangent = after - contour
    mid_angle = angles + jnp.pi / k
    radial = jnp.stack([jnp.cos(mid_angle), jnp.sin(mid_angle)], -1)
    outward = jnp.stack([tangent[:, 1], -tangent[:, 0]], -1)  # right of a CCW tangent
    normal = jax.vmap(_safe_normalise)(outward, radial)
    base_xy = midpoint + spec.standoff * normal
    yaw = jnp.arctan2(-normal[:, 1], -normal[:, 0])
    exists = point_exists & jnp.roll(point_exists, -1) & has_pile
    imaginary = point_imaginary | jnp.roll(point_imaginary, -1)
    free = jax.vmap(lambda p: _base_is_free(grid, field, known, blocked, p, spec))(base_xy)
    valid = exists & free
    code = jnp.where(
        ~has_pile, status.EMPTY_MAP, jnp.where(jnp.any(valid), status.OK, status.NO_CANDIDATE)
    )
    return Candidates(
        pose=jnp.concatenate([base_xy, yaw[:, None]], -1),
        contour=contour,
        midpoint=midpoint,
        normal=normal,
        imaginary=imaginary,
        exists=exists,
        valid=valid,
        centre=jnp.broadcast_to(centre, (k, 2)),
        pile=jnp.zeros(k, jnp.int32),
        status=code.astype(jnp.int32),
    )


def contour_reference(grid: GroundGrid, field: np.ndarray, level: float) -> list[np.ndarray]:
    """Reference contours of ``field == level`` by marching squares (scikit-image), in metres.

    **Returns:** a list of ``(n, 2)`` world ``(x, y)`` polylines, longest first.
    """
    measure = require("skimage.measure")
    res = float(grid.resolution)
    origin = np.asarray(grid.origin, float)
    out = []
    for c in measure.find_contours(np.asarray(field, float), level):
        xy = origin[None, :] + (c[:, ::-1] + 0.5) * res  # (row, col) -> (x, y) at cell centres
        out.append(xy)
    return sorted(out, key=len, reverse=True)


def pile_components(
    mask: Bool[Array, "H W"], max_piles: int, min_cells: int | Array = 4
) -> tuple[Bool[Array, "P H W"], Bool[Array, " P"]]:
    """The largest `max_piles` 8-connected components of `mask`, largest first.

    Labels spread by repeated 3 x 3 maxima of the cells' linear indices inside the mask (a
    `lax.while_loop` until nothing changes: as many rounds as the largest component's
    diameter in cells), so each component ends with the largest index it holds.

    **Returns:** ``(masks, valid)``: `bool[P, H, W]` one mask per pile slot (empty for unused
    slots) and `bool[P]`, the slots holding a component of at least `min_cells` cells.
    """
    h, w = mask.shape
    index = jnp.arange(h * w, dtype=jnp.int32).reshape(h, w)
    start = jnp.where(mask, index, -1)

    def spread(labels):
        padded = jnp.pad(labels, 1, constant_values=-1)
        best = labels
        for di in (0, 1, 2):
            for dj in (0, 1, 2):
                best = jnp.maximum(best, padded[di : di + h, dj : dj + w])
        return jnp.where(mask, best, -1)

    def cond(carry):
        return carry[1]

    def body(carry):
        labels, _ = carry
        new = spread(labels)
        return new, jnp.any(new != labels)

    labels, _ = jax.lax.while_loop(cond, body, (start, jnp.bool_(True)))
    flat = labels.reshape(-1)
    sizes = jax.ops.segment_sum(
        (flat >= 0).astype(jnp.int32), jnp.maximum(flat, 0), num_segments=h * w
    )
    top_sizes, top_labels = jax.lax.top_k(sizes, max_piles)
    valid = top_sizes >= min_cells
    masks = (labels[None] == top_labels[:, None, None]) & valid[:, None, None]
    return masks, valid


def _dilate(mask: Bool[Array, "H W"], cells: int) -> Bool[Array, "H W"]:
    """`mask` grown by `cells` cells (8-connected: a square of side ``2 * cells + 1``)."""
    if cells <= 0:
        return mask
    side = 2 * cells + 1
    grown = jax.lax.reduce_window(
        mask.astype(jnp.int32), jnp.int32(0), jax.lax.max, (side, side), (1, 1), "SAME"
    )
    return grown > 0


def scene_candidates(
    grid: GroundGrid,
    field: Float[ArrayLike, "H W"],
    known: Float[ArrayLike, "H W"],
    *,
    max_piles: int = 1,
    min_pile_cells: int = 4,
    blocked: Bool[ArrayLike, "H W"] | None = None,
    spec: CandidateSpec | None = None,
) -> Candidates:
    """Candidates around every pile of a scene: `pile_candidates` per footprint component.

    The known footprint is split into its `max_piles` largest 8-connected components (static;
    parts at most ``2 * spec.join_cells`` cells apart count as one; smaller ones than
    `min_pile_cells` cells are ignored); each gets ``spec.num_segments``
    candidates around it, the other piles counting as obstacles for its bases. Slots of absent
    piles are invalid.

    **Returns:** `Candidates` with ``K = max_piles * spec.num_segments`` slots (pile-major);
    the status is `EMPTY_MAP` with no pile, `NO_CANDIDATE` with piles but no free base.
    """
    spec = CandidateSpec() if spec is None else spec
    field = jnp.asarray(field, float)
    known = jnp.asarray(known, float)
    blocked = jnp.zeros(grid.shape, bool) if blocked is None else jnp.asarray(blocked, bool)
    pile = (field > spec.level) & (known > spec.known_threshold)
    groups, _ = pile_components(_dilate(pile, spec.join_cells), max_piles, 1)
    masks = groups & pile[None]
    present = jnp.sum(masks, axis=(1, 2)) >= min_pile_cells
    masks = masks & present[:, None, None]

    def one(mask):
        others = pile & ~mask
        own = jnp.where(others, jnp.minimum(field, spec.level), field)
        return pile_candidates(grid, own, known, blocked=blocked | others, spec=spec)

    per_pile = jax.vmap(one)(masks)
    k = spec.num_segments
    per_pile = eqx.tree_at(lambda c: c.status, per_pile, jnp.zeros((max_piles, k), jnp.int32))
    flat = jax.tree.map(lambda a: a.reshape(max_piles * k, *a.shape[2:]), per_pile)
    exists = flat.exists & jnp.repeat(present, k)
    valid = flat.valid & exists
    code = jnp.where(
        ~jnp.any(present),
        status.EMPTY_MAP,
        jnp.where(jnp.any(valid), status.OK, status.NO_CANDIDATE),
    )
    return Candidates(
        pose=flat.pose,
        contour=flat.contour,
        midpoint=flat.midpoint,
        normal=flat.normal,
        imaginary=flat.imaginary & exists,
        exists=exists,
        valid=valid,
        centre=flat.centre,
        pile=jnp.repeat(jnp.arange(max_piles, dtype=jnp.int32), k),
        status=code.astype(jnp.int32),
    )
