"""The next-best-view utility: six factors per candidate base pose and their combination.

Every factor is a pure function of one scene's `MapView`, its candidate poses and the robot's
state, returning one score per candidate; `factor_scores` stacks them and `combine` turns them
into one utility per candidate from a `UtilityWeights` pytree. Callers `jax.vmap` over scenes
(`batched_utility` does). Why each factor is there (thesis sections 4.2.1 and 4.3.1.1):

- **information gain** ("Uncertainty" in Table 4.1): the expected reduction of the map's
  variance over the surface the candidate's camera would see. One noisy observation of a point
  with normalised variance ``σ²`` and noise ``σ_n²`` leaves ``σ² σ_n² / (σ² + σ_n²)``, a reduction
  of ``σ⁴ / (σ² + σ_n²)``; summed over surface cells (times their area) weighted by a soft
  visibility (frustum, facing the camera, not hidden behind the height map). It pulls the robot
  to views that improve the fidelity of what is mapped.
- **gradient frontier** ("Frontier"): the uncertainty-gradient score (`gpis_jax.frontier_score`,
  or the grid gradient of the variance) summed the same way. It is largest on the boundary
  between explored and unknown space and pulls the robot there firmly, which expands the map
  (coverage) rather than refining it.
- **manipulability**: the share of samples of the arm's reach annulus (Fig. 4.3b) that land on
  known pile surface no higher than the arm reaches, so the base goes where there is something
  to pick.
- **pick order**: the height of the highest known brick within reach (Fig. 4.3c); picking from
  the top keeps the pile stable (without it, Table 4.1 shows more falls). A brick that another
  known brick rests on (`covered_bricks`) does not count while some view reaches an uncovered
  one: the top within one view's reach may hold up a brick beyond it.
- **travel distance**: ``exp(-d / travel_scale)`` of the path length around the pile from the
  current base pose (arc length at the mean radius plus the radial change); short moves save time
  and pass fewer unknown obstacles (without it, Table 4.1 shows collisions).
- **failure penalty**: ``Π_f (1 - exp(-|b - q_f|² / 2ρ²))`` over base positions ``q_f`` where a
  pick failed, so the robot does not return to a view that keeps failing and stay stuck.

The first four are normalised by their maximum over the valid candidates (a factor zero on every
candidate is neutral, 1); travel and failure are already in ``[0, 1]``. Combination
``"product"`` is ``Π_i (ŝ_i + ε)^{w_i}`` (a weighted geometric mean: a weight of 0 removes a
factor, as the ablation of Table 4.1 does), ``"sum"`` is ``Σ_i w_i ŝ_i``. Invalid candidates
(no segment, base in an obstacle) get utility 0 and are masked by `nbv.select`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from checks import check_count, check_options
from nbv.candidates import Candidates
from nbv.grid import bilinear, inside_grid, nearest
from nbv.mapview import MapView, surface_normals, surface_points
from nbv.robot import RobotSpec, arm_base, camera_pose

__all__ = [
    "FACTORS",
    "THESIS_NAMES",
    "BrickBelief",
    "FailureMemory",
    "Utility",
    "UtilitySpec",
    "UtilityWeights",
    "batched_utility",
    "brick_reachable",
    "combine",
    "covered_bricks",
    "factor_scores",
    "failure_penalty",
    "footprints",
    "frontier_gain",
    "information_gain",
    "manipulability",
    "normalise",
    "pick_order",
    "reach_samples",
    "segment_distance",
    "travel_score",
    "utility",
    "view_gains",
    "weighted_logs",
    "visibility",
]

FACTORS = ("info_gain", "frontier", "manipulability", "pick_order", "travel", "failure")
THESIS_NAMES = dict(
    zip(
        FACTORS,
        (
            "Uncertainty",
            "Frontier",
            "Manipulability",
            "Pick order",
            "Travel distance",
            "Failure penalty",
        ),
        strict=True,
    )
)
_NORMALISED = (True, True, True, True, False, False)


class UtilityWeights(eqx.Module):
    """Weights of the six factors (a pytree of scalars; learnable, see `nbv.learn`).

    The hand-set defaults are 1, except 2 for the pick order: a view that reaches only bricks
    lower than the pile's top leads to picking a brick that others may rest on, and the pile
    falls (Table 4.1's "Pick order" row), so the height counts twice in the product.
    """

    info_gain: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    frontier: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    manipulability: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    pick_order: Float[Array, ""] = eqx.field(default=2.0, converter=jnp.asarray)
    travel: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    failure: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)

    def __check_init__(self):
        # weights multiply factor scores in [0, 1] as exponents: a negative one rewards a
        # bad view, a NaN makes every utility NaN (traced weights, as `nbv.learn` makes them,
        # are not checked here)
        rule = (lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0")
        check_options("UtilityWeights", **{f: (getattr(self, f), *rule) for f in FACTORS})

    def as_array(self) -> Float[Array, " 6"]:
        return jnp.stack([jnp.asarray(getattr(self, f), float) for f in FACTORS])

    @classmethod
    def from_array(cls, w: Float[ArrayLike, " 6"]) -> UtilityWeights:
        w = jnp.asarray(w)
        return cls(**{f: w[i] for i, f in enumerate(FACTORS)})

    def without(self, factor: str) -> UtilityWeights:
        """These weights with `factor` removed (weight 0), as in the ablation of Table 4.1."""
        if factor not in FACTORS:
            raise ValueError(f"unknown factor {factor!r}; factors are {FACTORS}")
        return eqx.tree_at(lambda w: getattr(w, factor), self, jnp.zeros(()))


class UtilitySpec(eqx.Module):
    """Options of the utility (numbers traced, sizes and the combination static).

    **Fields:**

    - `combine`: static, ``"product"`` (normalised scores raised to the weights, multiplied)
        or ``"sum"`` (weighted sum of the normalised scores).
    - `noise`: observation noise variance over the prior variance, for the information gain.
    - `sharpness`: slope (1/m) of the logistic soft masks (frustum, occlusion, heights).
    - `facing_sharpness`: slope of the soft "surface faces the camera" mask (per unit cosine).
    - `occlusion_steps`: static, height-map samples per camera ray for the occlusion test
        (0 switches occlusion off).
    - `occlusion_margin`: a ray must pass this far below the height map to count as hidden, m.
    - `annulus_samples`: static, samples of the reach annulus for manipulability.
    - `level`: surface above this height is pile, metres.
    - `travel_scale`: length scale of the travel score, metres.
    - `failure_radius`: radius of the failure penalty around a failed view, metres.
    - `eps`: floor added to normalised scores in the product, so ``log`` stays finite.

    Concrete options are checked when the spec is made: `noise`, `sharpness`,
    `facing_sharpness`, `travel_scale` and `failure_radius` finite and > 0; `occlusion_margin`
    and `eps` finite and >= 0; `level` finite; `occlusion_steps` an integer >= 0,
    `annulus_samples` one >= 1.
    """

    combine: str = eqx.field(static=True, default="product")
    noise: float | Array = 0.05
    sharpness: float | Array = 25.0
    facing_sharpness: float | Array = 10.0
    occlusion_steps: int = eqx.field(static=True, default=6)
    occlusion_margin: float | Array = 0.04
    annulus_samples: int = eqx.field(static=True, default=64)
    level: float | Array = 0.03
    travel_scale: float | Array = 3.0
    failure_radius: float | Array = 0.3
    eps: float | Array = 1e-3

    def __check_init__(self):
        if self.combine not in ("product", "sum"):
            raise ValueError(f"combine must be 'product' or 'sum', got {self.combine!r}")
        check_count(self.occlusion_steps, "UtilitySpec.occlusion_steps", 0)
        check_count(self.annulus_samples, "UtilitySpec.annulus_samples", 1)
        positive = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        nonnegative = (lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0")
        check_options(
            "UtilitySpec", noise=(self.noise, *positive), sharpness=(self.sharpness, *positive),
            facing_sharpness=(self.facing_sharpness, *positive),
            travel_scale=(self.travel_scale, *positive),
            failure_radius=(self.failure_radius, *positive),
            occlusion_margin=(self.occlusion_margin, *nonnegative),
            eps=(self.eps, *nonnegative), level=(self.level, np.isfinite, "finite"),
        )


class BrickBelief(eqx.Module):
    """Bricks the robot knows of (seen and not yet picked).

    **Fields:**

    - `position`: `float[B, 3]`, the centres (world frame, metres).
    - `valid`: `bool[B]`, which slots hold a known brick.
    - `half_axis`, `radius` (optional, together): each brick's footprint on the ground as a
        capsule, the segment ``centre ± half_axis`` (`float[B, 2]`, world xy) swept by a disc of
        `radius` (`float[B]`); see `footprints`. With them, `covered_bricks` can tell which
        bricks others rest on, and `pick_order` and `nbv.select.choose_brick` pass those over.
        Without them (None) no brick counts as covered.
    - `rotation`, `extents` (optional): each brick's world-from-brick rotation
        (`float[B, 3, 3]`) and full box extents (`float[B, 3]`, metres) as believed: where the
        magnet aims (`nbv.grasp`). None: not known (no pick can be aimed).
    """

    position: Float[Array, "B 3"]
    valid: Bool[Array, " B"]
    half_axis: Float[Array, "B 2"] | None = None
    radius: Float[Array, " B"] | None = None
    rotation: Float[Array, "B 3 3"] | None = None
    extents: Float[Array, "B 3"] | None = None

    @classmethod
    def from_poses(
        cls,
        position: Float[Array, "B 3"],
        rotation: Float[Array, "B 3 3"],
        extents: Float[Array, "B 3"],
        valid: Bool[Array, " B"],
    ) -> BrickBelief:
        """Known bricks with their footprints, from their poses (world-from-object `rotation`)
        and full box `extents` (metres)."""
        half_axis, radius = footprints(rotation, extents)
        return cls(position, valid, half_axis, radius, rotation, extents)


def footprints(
    rotation: Float[Array, "B 3 3"], extents: Float[Array, "B 3"]
) -> tuple[Float[Array, "B 2"], Float[Array, " B"]]:
    """Each box's footprint on the ground as a capsule: the horizontal projection of its
    longest axis, shortened by the radius, and a radius of half its middle extent.

    For a brick lying flat (0.2 m square section) the capsule is its rectangle less the four
    corners' ``r² (1 - π/4)``; for one on its end, a disc of that radius.

    **Returns:** `half_axis` `float[B, 2]` (world xy, from the centre to an end of the
    segment) and `radius` `float[B]`.
    """
    order = jnp.argsort(extents, axis=-1)
    longest = order[:, 2]
    radius = 0.5 * jnp.take_along_axis(extents, order[:, 1:2], -1)[:, 0]
    half_length = 0.5 * jnp.take_along_axis(extents, longest[:, None], -1)[:, 0]
    axis = jnp.take_along_axis(rotation, longest[:, None, None], -1)[..., 0]  # world, unit
    return axis[:, :2] * jnp.maximum(half_length - radius, 0.0)[:, None], radius


def _cross2(u: Float[Array, "2"], v: Float[Array, "2"]) -> Float[Array, ""]:
    return u[0] * v[1] - u[1] * v[0]


def _point_segment_distance(p, a, b) -> Float[Array, ""]:
    ab = b - a
    length_sq = ab @ ab
    ok = length_sq > 1e-18
    t = jnp.clip(jnp.where(ok, (p - a) @ ab / jnp.where(ok, length_sq, 1.0), 0.0), 0.0, 1.0)
    d = p - (a + t * ab)
    sq = d @ d
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def segment_distance(
    a: Float[Array, "2"], b: Float[Array, "2"], c: Float[Array, "2"], d: Float[Array, "2"]
) -> Float[Array, ""]:
    """Distance between the plane segments ``ab`` and ``cd`` (0 where they cross)."""
    crossing = (_cross2(b - a, c - a) * _cross2(b - a, d - a) < 0) & (
        _cross2(d - c, a - c) * _cross2(d - c, b - c) < 0
    )
    ends = jnp.stack(
        [
            _point_segment_distance(a, c, d),
            _point_segment_distance(b, c, d),
            _point_segment_distance(c, a, b),
            _point_segment_distance(d, a, b),
        ]
    )
    return jnp.where(crossing, 0.0, jnp.min(ends))


def covered_bricks(
    bricks: BrickBelief, *, height: float | Array = 0.1, margin: float | Array = 0.01
) -> Bool[Array, " B"]:
    """Known bricks that another known brick rests on (all False without footprints).

    Brick ``j`` covers brick ``i`` when its centre is more than `height` metres higher and
    their footprints overlap by more than `margin`: the capsules' axes are nearer than
    ``r_i + r_j - margin``. Picking a covered brick takes away what holds the one above; in
    the thesis-sized runs such picks made nearly all the falls (see `nbv.select.choose_brick`).
    """
    if bricks.half_axis is None or bricks.radius is None:
        return jnp.zeros(bricks.valid.shape, bool)
    xy, half = bricks.position[:, :2], bricks.half_axis

    def pair(pi, ai, pj, aj):
        return segment_distance(pi - ai, pi + ai, pj - aj, pj + aj)

    dist = jax.vmap(lambda pi, ai: jax.vmap(lambda pj, aj: pair(pi, ai, pj, aj))(xy, half))(
        xy, half
    )  # [i, j]
    z = bricks.position[:, 2]
    above = z[None, :] - z[:, None] > height
    overlap = dist < bricks.radius[:, None] + bricks.radius[None, :] - margin
    n = z.shape[0]
    others = bricks.valid[None, :] & ~jnp.eye(n, dtype=bool)
    return bricks.valid & jnp.any(above & overlap & others, axis=1)


class FailureMemory(eqx.Module):
    """Base positions, a fixed-capacity ring buffer: where a pick failed (the failure penalty),
    and in `nbv.episode.AgentState.visited` where the base has looked from."""

    position: Float[Array, "F 2"]
    valid: Bool[Array, " F"]
    count: Array

    @classmethod
    def empty(cls, capacity: int = 8, dtype=None) -> FailureMemory:
        """No entries; positions of `dtype` (the default float dtype if None). **Raises:**
        `ValueError` for a `capacity` that is not an integer >= 1."""
        capacity = check_count(capacity, "FailureMemory.empty: capacity", 1)
        return cls(
            jnp.zeros((capacity, 2), dtype), jnp.zeros(capacity, bool), jnp.zeros((), jnp.int32)
        )

    def add(self, xy: Float[Array, "2"], failed: Bool[Array, ""]) -> FailureMemory:
        """Record `xy` if `failed` (overwriting the oldest entry when full)."""
        slot = self.count % self.position.shape[0]
        position = jnp.where(failed, self.position.at[slot].set(xy), self.position)
        valid = jnp.where(failed, self.valid.at[slot].set(True), self.valid)
        return FailureMemory(position, valid, self.count + failed.astype(jnp.int32))


class Utility(eqx.Module):
    """Utility of each candidate, with the factors behind it (the bars of Fig. 4.3).

    **Fields:** `total` `float[K]` (0 for invalid candidates); `normalised` `float[K, 6]` the
    scores that were combined, in `FACTORS` order; `raw` `float[K, 6]` before normalisation;
    `valid` `bool[K]`.
    """

    total: Float[Array, " K"]
    normalised: Float[Array, "K 6"]
    raw: Float[Array, "K 6"]
    valid: Bool[Array, " K"]


def _defaults(robot, spec):
    return (RobotSpec() if robot is None else robot), (UtilitySpec() if spec is None else spec)


def _sigmoid(x):
    return jax.nn.sigmoid(x)


def visibility(
    view: MapView,
    t_world_cam: Float[Array, "4 4"],
    point: Float[Array, "3"],
    normal: Float[Array, "3"],
    robot: RobotSpec,
    spec: UtilitySpec,
) -> Float[Array, ""]:
    """Soft visibility in ``[0, 1]`` of a surface point from a camera.

    The product of logistic masks: inside the depth range and the image's field of view (the
    camera model of `RobotSpec`, OpenCV frame), the surface facing the camera, and every one of
    `occlusion_steps` samples of the ray between point and camera above the height map.
    """
    rotation, origin = t_world_cam[:3, :3], t_world_cam[:3, 3]
    pc = rotation.T @ (point - origin)
    z = pc[2]
    beta = spec.sharpness
    in_range = _sigmoid(beta * (z - robot.near)) * _sigmoid(beta * (robot.far - z))
    h, w = robot.image_size
    tan_x = ((w - 1) / 2) / robot.fx
    tan_y = ((h - 1) / 2) / robot.fy
    z_safe = jnp.where(z > 1e-3, z, 1.0)  # double-where: points behind are masked by in_range
    a, b = pc[0] / z_safe, pc[1] / z_safe
    slope = beta * z_safe
    in_fov = (
        _sigmoid(slope * (tan_x - a))
        * _sigmoid(slope * (tan_x + a))
        * _sigmoid(slope * (tan_y - b))
        * _sigmoid(slope * (tan_y + b))
    )
    to_camera = origin - point
    dist_sq = jnp.sum(to_camera * to_camera)
    dist = jnp.sqrt(jnp.where(dist_sq > 1e-12, dist_sq, 1.0))
    facing = _sigmoid(spec.facing_sharpness * jnp.dot(normal, to_camera) / dist)
    vis = in_range * in_fov * facing
    if spec.occlusion_steps > 0:
        n = spec.occlusion_steps
        ts = 0.15 + 0.7 * (jnp.arange(n) + 0.5) / n  # skip the ends: the point's own cell
        samples = point[None, :] + ts[:, None] * to_camera[None, :]
        ground = jax.vmap(lambda q: nearest(view.grid, view.height, q[:2]))(samples)
        clear = _sigmoid(beta * (samples[:, 2] - ground + spec.occlusion_margin))
        vis = vis * jnp.prod(clear)
    return vis


def view_gains(
    view: MapView, poses: Float[Array, "K 3"], robot: RobotSpec, spec: UtilitySpec
) -> Float[Array, "K 2"]:
    """Information gain and gradient-frontier score of every candidate (columns 0 and 1).

    ``IG_k = Σ_p v_k(p) σ_p⁴ / (σ_p² + σ_n²) A`` and ``FS_k = Σ_p v_k(p) φ_p A`` over the cells
    ``p`` of the view (``A`` the cell area, ``v_k`` the soft `visibility` from candidate ``k``'s
    camera, ``φ`` the frontier score).
    """
    points = surface_points(view).reshape(-1, 3)
    normals = surface_normals(view).reshape(-1, 3)
    var = view.variance.reshape(-1)
    gain = var * var / (var + spec.noise)
    area = view.grid.resolution**2
    per_point = jnp.stack([gain, view.frontier.reshape(-1)], -1) * area

    def one(pose):
        cam = camera_pose(pose, robot)
        vis = jax.vmap(lambda p, n: visibility(view, cam, p, n, robot, spec))(points, normals)
        return vis @ per_point

    return jax.vmap(one)(poses)


def information_gain(view, poses, robot, spec) -> Float[Array, " K"]:
    """Expected variance reduction inside each candidate's camera frustum (see `view_gains`)."""
    return view_gains(view, poses, robot, spec)[:, 0]


def frontier_gain(view, poses, robot, spec) -> Float[Array, " K"]:
    """Gradient-frontier score inside each candidate's camera frustum (see `view_gains`)."""
    return view_gains(view, poses, robot, spec)[:, 1]


def reach_samples(robot: RobotSpec, count: int) -> Float[Array, "M 2"]:
    """Fixed, area-uniform samples of the reach annulus in the arm frame (a sunflower pattern)."""
    m = jnp.arange(count) + 0.5
    r_sq = robot.reach_min**2 + (m / count) * (robot.reach_max**2 - robot.reach_min**2)
    r = jnp.sqrt(r_sq)
    angle = m * (jnp.pi * (3.0 - jnp.sqrt(5.0)))  # the golden angle
    return jnp.stack([r * jnp.cos(angle), r * jnp.sin(angle)], -1)


def manipulability(
    view: MapView, poses: Float[Array, "K 3"], robot: RobotSpec, spec: UtilitySpec
) -> Float[Array, " K"]:
    """Share of the reach annulus' samples that land on known, reachable pile surface.

    A sample at ``q`` counts ``σ(β(h(q) - level)) σ(β(reach_height - h(q))) (1 - σ²(q))``
    (soft: pile there, low enough to reach, observed), zero off the grid (Fig. 4.3b).
    """
    local = reach_samples(robot, spec.annulus_samples)
    beta = spec.sharpness

    def one(pose):
        c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
        rot = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
        world = arm_base(pose, robot)[None, :] + local @ rot.T

        def sample(q):
            h = bilinear(view.grid, view.height, q)
            known = 1.0 - bilinear(view.grid, view.variance, q)
            pile = _sigmoid(beta * (h - spec.level)) * _sigmoid(beta * (robot.reach_height - h))
            return jnp.where(inside_grid(view.grid, q), pile * known, 0.0)

        return jnp.mean(jax.vmap(sample)(world))

    return jax.vmap(one)(poses)


def brick_reachable(
    pose: Float[Array, "3"], bricks: BrickBelief, robot: RobotSpec
) -> Bool[Array, " B"]:
    """Known bricks inside the reach annulus of base `pose` and below `reach_height`."""
    delta = bricks.position[:, :2] - arm_base(pose, robot)[None, :]
    r_sq = jnp.sum(delta * delta, -1)
    in_annulus = (r_sq >= robot.reach_min**2) & (r_sq <= robot.reach_max**2)
    return bricks.valid & in_annulus & (bricks.position[:, 2] <= robot.reach_height)


def pick_order(
    poses: Float[Array, "K 3"],
    bricks: BrickBelief,
    robot: RobotSpec,
    valid: Bool[Array, " K"] | None = None,
) -> Float[Array, " K"]:
    """Height of the highest known brick within reach of each candidate (0 if none; Fig. 4.3c).

    Covered bricks (`covered_bricks`, when the belief has footprints) do not count while some
    `valid` candidate (default: every one) reaches an uncovered brick; when none does, they
    count, as `nbv.select.choose_brick` then picks them too. Otherwise views that reach only
    covered bricks would score as views that reach none, the factor would be 0 everywhere,
    neutral, and the NBV could be a view with no brick at all: in Table 4.2's case 1 with
    footprints and closer rings, 22 of 29 failed picks were such views, chosen while 4-22
    candidates reached a (covered) brick.
    """
    valid = jnp.ones(poses.shape[:1], bool) if valid is None else valid
    reach = jax.vmap(lambda pose: brick_reachable(pose, bricks, robot))(poses)  # [K, B]
    free = reach & ~covered_bricks(bricks)[None, :]
    pool = jnp.where(jnp.any(free & valid[:, None]), free, reach)
    height = jnp.maximum(bricks.position[:, 2], 0.0)
    return jnp.max(jnp.where(pool, height[None, :], 0.0), axis=1, initial=0.0)


def _polar(xy: Float[Array, "2"], centre: Float[Array, "2"]):
    d = xy - centre
    sq = jnp.sum(d * d)
    ok = sq > 1e-18
    safe = jnp.where(ok, d, jnp.ones_like(d))  # double-where for atan2 and sqrt at the centre
    return jnp.where(ok, jnp.sqrt(jnp.sum(safe * safe)), 0.0), jnp.arctan2(safe[1], safe[0])


def travel_score(
    poses: Float[Array, "K 3"],
    current: Float[Array, "3"],
    centres: Float[Array, "K 2"],
    spec: UtilitySpec,
) -> Float[Array, " K"]:
    """``exp(-d / travel_scale)``, ``d`` the path length around each candidate's pile centre.

    ``d = r̄ |Δθ| + |Δr|`` in polar coordinates about the pile centre: driving round the pile
    at the mean radius ``r̄`` of the current and the candidate base, plus the change of radius
    (``Δθ`` wrapped to ``[-π, π]``).
    """

    def one(pose, centre):
        r0, a0 = _polar(current[:2], centre)
        r, a = _polar(pose[:2], centre)
        dtheta = jnp.arctan2(jnp.sin(a - a0), jnp.cos(a - a0))
        d = 0.5 * (r + r0) * jnp.abs(dtheta) + jnp.abs(r - r0)
        return jnp.exp(-d / spec.travel_scale)

    return jax.vmap(one)(poses, centres)


def failure_penalty(
    poses: Float[Array, "K 3"], failures: FailureMemory, spec: UtilitySpec
) -> Float[Array, " K"]:
    """``Π_f (1 - exp(-|b_k - q_f|² / (2 ρ²)))`` over recorded failed views ``q_f``."""

    def one(pose):
        d = pose[None, :2] - failures.position
        near = jnp.exp(-jnp.sum(d * d, -1) / (2 * spec.failure_radius**2))
        return jnp.prod(1.0 - jnp.where(failures.valid, near, 0.0))

    return jax.vmap(one)(poses)


def factor_scores(
    view: MapView,
    candidates: Candidates,
    current: Float[Array, "3"],
    bricks: BrickBelief,
    failures: FailureMemory,
    robot: RobotSpec | None = None,
    spec: UtilitySpec | None = None,
) -> Float[Array, "K 6"]:
    """The six raw factor scores of every candidate of one scene, in `FACTORS` order."""
    robot, spec = _defaults(robot, spec)
    poses = candidates.pose
    gains = view_gains(view, poses, robot, spec)
    return jnp.stack(
        [
            gains[:, 0],
            gains[:, 1],
            manipulability(view, poses, robot, spec),
            pick_order(poses, bricks, robot, candidates.valid),
            travel_score(poses, current, candidates.centre, spec),
            failure_penalty(poses, failures, spec),
        ],
        -1,
    )


def normalise(raw: Float[Array, "K 6"], valid: Bool[Array, " K"]) -> Float[Array, "K 6"]:
    """Divide the first four factors by their maximum over valid candidates (neutral if 0)."""
    top = jnp.max(jnp.where(valid[:, None], raw, 0.0), axis=0)
    ok = top > 1e-12
    scaled = raw / jnp.where(ok, top, 1.0)[None, :]
    scaled = jnp.where(ok[None, :], scaled, 1.0)
    return jnp.where(jnp.asarray(_NORMALISED)[None, :], scaled, raw)


def weighted_logs(
    normalised: Float[Array, "K 6"], w: Float[Array, " 6"], eps: float | Array
) -> Float[Array, "K 6"]:
    """``w_i log(ŝ_i + ε)`` with ``0 log 0 = 0`` (a removed factor is neutral even at 0)."""
    s = normalised + eps
    positive = s > 0
    logs = jnp.log(jnp.where(positive, s, 1.0))  # double-where: no -inf, finite gradients
    return jnp.where(positive, w[None, :] * logs, jnp.where(w[None, :] > 0, -jnp.inf, 0.0))


def combine(
    normalised: Float[Array, "K 6"],
    valid: Bool[Array, " K"],
    weights: UtilityWeights,
    spec: UtilitySpec | None = None,
) -> Float[Array, " K"]:
    """One utility per candidate from normalised scores (0 for invalid candidates)."""
    spec = UtilitySpec() if spec is None else spec
    w = weights.as_array().astype(normalised.dtype)
    if spec.combine == "product":
        total = jnp.exp(jnp.sum(weighted_logs(normalised, w, spec.eps), -1))
    else:
        total = normalised @ w
    return jnp.where(valid, total, 0.0)


def utility(
    view: MapView,
    candidates: Candidates,
    current: Float[Array, "3"],
    bricks: BrickBelief,
    failures: FailureMemory,
    weights: UtilityWeights | None = None,
    robot: RobotSpec | None = None,
    spec: UtilitySpec | None = None,
) -> Utility:
    """The utility of every candidate of one scene (vmap over scenes; see the module docs).

    **Arguments:**

    - `view`: the map's `MapView`.
    - `candidates`: the scene's `Candidates` (K slots).
    - `current`: `float[3]`, the current base pose ``(x, y, yaw)``.
    - `bricks`: the known bricks, a `BrickBelief`.
    - `failures`: views where picks failed, a `FailureMemory`.
    - `weights`, `robot`, `spec`: factor weights, robot geometry, options.

    **Returns:** a `Utility` (total, normalised and raw factors, validity).
    """
    robot, spec = _defaults(robot, spec)
    weights = UtilityWeights() if weights is None else weights
    raw = factor_scores(view, candidates, current, bricks, failures, robot, spec)
    normalised = normalise(raw, candidates.valid)
    total = combine(normalised, candidates.valid, weights, spec)
    return Utility(total, normalised, raw, candidates.valid)


def batched_utility(
    view: MapView,
    candidates: Candidates,
    current: Float[Array, "S 3"],
    bricks: BrickBelief,
    failures: FailureMemory,
    weights: UtilityWeights | None = None,
    robot: RobotSpec | None = None,
    spec: UtilitySpec | None = None,
) -> Utility:
    """`utility` over a batch of scenes (leading axis ``S`` on every scene input)."""
    robot, spec = _defaults(robot, spec)
    weights = UtilityWeights() if weights is None else weights
    return jax.vmap(lambda v, c, p, b, f: utility(v, c, p, b, f, weights, robot, spec))(
        view, candidates, current, bricks, failures
    )
