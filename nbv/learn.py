"""Learning the utility weights: a differentiable surrogate of the episode's objective.

The thesis sets the factor weights by hand. Here they are fitted on training scenes: every
decision of an episode (the map, the candidates, the robot's state, and the ground truth of the
simulated scene) is a `Decision`, and the surrogate of what the episode wants from that decision
is, for weights ``w``,

    J(w) = Σ_k π_k(w) (c_k + λ p_k),      π(w) = softmax(log U(w) / T)   over valid candidates,

with ``U`` the utility (`nbv.utility`), ``T`` a temperature, ``c_k`` the **expected coverage
gain** (the map variance, normalised, on the true pile's top surface visible from candidate ``k``,
over the pile's area: the share of the pile the view would newly cover) and ``p_k`` the **pick
success** (the height, over the tallest, of the highest true brick within reach of candidate
``k``: 0 when none, so it also rewards the pick order). With the product combination ``log U`` is
linear in ``w``; softmax replaces the argmax of `nbv.select` by a smooth policy whose expected
return has gradients in ``w`` and, through ``c`` and the information-gain and frontier factors, in
the GPIS variance (`jax.grad` of `surrogate` with respect to a `Decision`'s view works too).

Weights stay non-negative by a softplus parameterisation, ``w = softplus(θ)``; `fit` maximises
the mean ``J`` over training decisions with optax (Adam), with a small pull towards the initial
(hand-set) weights so that weights the decisions do not inform stay where they were. A one-decision
surrogate cannot see what travel distance and the failure penalty are for (paths, and views that
keep failing over the next cycles), so `TRAINABLE` fits only the other four: fitted freely at
thesis size, the failure weight fell to a third and a held-out run stayed at a failing view.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, Float

from nbv.candidates import Candidates
from nbv.grid import cell_centres
from nbv.mapview import MapView, surface_normals
from nbv.robot import RobotSpec, camera_pose
from nbv.utility import (
    FACTORS,
    BrickBelief,
    FailureMemory,
    UtilitySpec,
    UtilityWeights,
    brick_reachable,
    combine,
    covered_bricks,
    factor_scores,
    normalise,
    visibility,
    weighted_logs,
)

__all__ = [
    "TRAINABLE",
    "Decision",
    "FitResult",
    "coverage_gain",
    "fit",
    "inverse_softplus",
    "mean_surrogate",
    "pick_success",
    "policy",
    "policy_from_scores",
    "surrogate",
    "weights_from_params",
]


# The factors a one-decision surrogate informs (see `fit`'s `trainable`).
TRAINABLE = ("info_gain", "frontier", "manipulability", "pick_order")


class Decision(eqx.Module):
    """One NBV decision of a training episode, with the simulated scene's ground truth.

    **Fields:** `view` (the map), `candidates`, `current` (base pose), `bricks` (known bricks),
    `failures`; `true_height` `float[H, W]` (true top surface on `view.grid`) and `true_bricks`
    (the bricks really present, true centres).
    """

    view: MapView
    candidates: Candidates
    current: Float[Array, "3"]
    bricks: BrickBelief
    failures: FailureMemory
    true_height: Float[Array, "H W"]
    true_bricks: BrickBelief


class FitResult(eqx.Module):
    """`fit`'s result: the fitted `weights`, the training objective after each step
    (`history`), and the validation objective of the initial weights and of each step
    (`validation`, None without validation decisions)."""

    weights: UtilityWeights
    history: Float[Array, " steps"]
    validation: Float[Array, " steps+1"] | None = None


def coverage_gain(
    decision: Decision, robot: RobotSpec, spec: UtilitySpec, *, level: float = 0.03
) -> Float[Array, " K"]:
    """Share of the true pile's top surface each candidate would see, weighted by map variance.

    ``c_k = Σ_p v_k(p) σ²(p) / #pile`` over true pile cells ``p`` (true height > `level`), with
    the visibility ``v_k`` on the *true* surface (true heights occlude).
    """
    truth = MapView(
        decision.view.grid, decision.true_height, decision.view.variance, decision.view.frontier
    )
    grid = truth.grid
    points = jnp.concatenate([cell_centres(grid), truth.height[..., None]], -1).reshape(-1, 3)
    normals = surface_normals(truth).reshape(-1, 3)
    pile = (truth.height > level).reshape(-1)
    weight = jnp.where(pile, decision.view.variance.reshape(-1), 0.0)
    count = jnp.maximum(jnp.sum(pile), 1)

    def one(pose):
        cam = camera_pose(pose, robot)
        vis = jax.vmap(lambda p, n: visibility(truth, cam, p, n, robot, spec))(points, normals)
        return jnp.sum(vis * weight) / count

    return jax.vmap(one)(decision.candidates.pose)


def pick_success(decision: Decision, robot: RobotSpec) -> Float[Array, " K"]:
    """Height (over the tallest present brick) of the highest true brick within each reach
    that no other rests on (`nbv.utility.covered_bricks`, when `true_bricks` has footprints)."""
    true = decision.true_bricks
    tallest = jnp.max(jnp.where(true.valid, true.position[:, 2], 0.0), initial=0.0)
    free = ~covered_bricks(true)

    def one(pose):
        ok = brick_reachable(pose, true, robot) & free
        top = jnp.max(jnp.where(ok, true.position[:, 2], 0.0), initial=0.0)
        return jnp.where(tallest > 0, top / jnp.where(tallest > 0, tallest, 1.0), 0.0)

    return jax.vmap(one)(decision.candidates.pose)


def policy_from_scores(
    normalised: Float[Array, "K 6"],
    valid: Array,
    weights: UtilityWeights,
    spec: UtilitySpec,
    temperature: float | Array,
) -> Float[Array, " K"]:
    """Softmax over valid candidates of ``log U / T`` (product) or ``U / T`` (sum).

    All zeros when no candidate is valid (a defined, empty policy).
    """
    if spec.combine == "product":
        w = weights.as_array().astype(normalised.dtype)
        score = jnp.sum(weighted_logs(normalised, w, spec.eps), -1)
    else:
        score = combine(normalised, valid, weights, spec)
    logits = jnp.where(valid, score / temperature, -jnp.inf)
    any_valid = jnp.any(valid)
    safe = jnp.where(any_valid, logits, 0.0)  # all -inf would make softmax NaN
    return jnp.where(any_valid, jax.nn.softmax(safe), 0.0)


def policy(
    decision: Decision,
    weights: UtilityWeights,
    robot: RobotSpec,
    spec: UtilitySpec,
    temperature: float | Array,
) -> Float[Array, " K"]:
    """The softmax policy of one decision (`policy_from_scores` of its factor scores)."""
    c = decision.candidates
    raw = factor_scores(
        decision.view, c, decision.current, decision.bricks, decision.failures, robot, spec
    )
    return policy_from_scores(normalise(raw, c.valid), c.valid, weights, spec, temperature)


def surrogate(
    decision: Decision,
    weights: UtilityWeights,
    *,
    robot: RobotSpec | None = None,
    spec: UtilitySpec | None = None,
    temperature: float | Array = 0.3,
    pick_weight: float | Array = 1.0,
) -> Float[Array, ""]:
    """``J = Σ_k π_k (c_k + λ p_k)`` for one decision (see the module docs)."""
    robot = RobotSpec() if robot is None else robot
    spec = UtilitySpec() if spec is None else spec
    pi = policy(decision, weights, robot, spec, temperature)
    gain = coverage_gain(decision, robot, spec)
    success = pick_success(decision, robot)
    return jnp.sum(pi * (gain + pick_weight * success))


def mean_surrogate(
    decisions: Decision,
    weights: UtilityWeights,
    *,
    robot: RobotSpec | None = None,
    spec: UtilitySpec | None = None,
    chunk: int = 8,
    **options,
) -> Float[Array, ""]:
    """The mean `surrogate` over a batch of decisions, `chunk` (static) decisions at a time."""

    def one(d):
        return surrogate(d, weights, robot=robot, spec=spec, **options)

    return jnp.mean(jax.lax.map(one, decisions, batch_size=chunk))


def _trainable_mask(trainable: tuple[str, ...] | None) -> Array:
    """`bool[6]`, True for the factors `fit` may change."""
    if trainable is None:
        return jnp.ones(len(FACTORS), bool)
    unknown = [f for f in trainable if f not in FACTORS]
    if unknown or not trainable:
        raise ValueError(
            f"trainable must name some of the factors {FACTORS}, got {tuple(trainable)!r}"
        )
    return jnp.asarray([f in trainable for f in FACTORS])


def inverse_softplus(w: Array) -> Array:
    """``θ`` with ``softplus(θ) = w`` (``w > 0``; tiny weights are floored at 1e-4)."""
    w = jnp.maximum(w, 1e-4)
    return w + jnp.log(-jnp.expm1(-w))


def weights_from_params(theta: Float[Array, " 6"]) -> UtilityWeights:
    """Non-negative weights ``softplus(θ)``."""
    return UtilityWeights.from_array(jax.nn.softplus(theta))


def fit(
    decisions: Decision,
    init: UtilityWeights,
    *,
    validation: Decision | None = None,
    robot: RobotSpec | None = None,
    spec: UtilitySpec | None = None,
    steps: int = 200,
    learning_rate: float = 0.05,
    temperature: float = 0.3,
    pick_weight: float = 1.0,
    prior_strength: float = 1e-3,
    trainable: tuple[str, ...] | None = None,
    chunk: int = 8,
) -> FitResult:
    """Fit the weights on a batch of decisions (a `Decision` with a leading axis).

    **Arguments:**

    - `decisions`: training decisions, batched.
    - `init`: the starting (hand-set) weights; the fit is pulled towards them by
        ``prior_strength |θ - θ_init|²``.
    - `validation`: optional held-back decisions: the weights returned are those of the step
        (the initial ones included) with the highest mean ``J`` on them (early stopping), so
        the fit never returns weights that do worse there than `init`.
    - `robot`, `spec`: as for the utility.
    - `steps`, `learning_rate`: Adam's steps and rate.
    - `temperature`, `pick_weight`: of the surrogate.
    - `trainable`: static, the factors (names in `nbv.utility.FACTORS`) whose weights are
        fitted; the others stay at `init`. None fits all six. The surrogate scores one
        decision, so it has no evidence on factors whose purpose spans cycles or paths: the
        failure penalty (not returning to a view that keeps failing) and travel distance
        (time, and obstacles passed on the way); `TRAINABLE` leaves them out.
    - `chunk`: static, decisions whose weight-free parts (factor scores, coverage gains, pick
        successes) are computed at once. Memory grows with it: one thesis-sized decision (a
        90 x 90 grid, 50 candidates) takes about 140 MB, so 240 at once would not fit a laptop.

    **Returns:** a `FitResult` with the fitted weights, the training objective per step and,
    with `validation`, the validation objective per step (index 0: the initial weights).
    """
    robot = RobotSpec() if robot is None else robot
    spec = UtilitySpec() if spec is None else spec
    theta0 = inverse_softplus(init.as_array())
    free = _trainable_mask(trainable).astype(theta0.dtype)

    # Factor scores, coverage gains and pick successes do not depend on the weights.
    def fixed(d):
        c = d.candidates
        raw = factor_scores(d.view, c, d.current, d.bricks, d.failures, robot, spec)
        target = coverage_gain(d, robot, spec) + pick_weight * pick_success(d, robot)
        return normalise(raw, c.valid), target, c.valid

    def objective_of(batch):
        normalised, targets, valid = batch

        def objective(theta):
            w = weights_from_params(theta)
            pi = jax.vmap(lambda n, v: policy_from_scores(n, v, w, spec, temperature))(
                normalised, valid
            )
            return jnp.mean(jnp.sum(pi * targets, -1))

        return objective

    fixed_all = jax.jit(lambda d: jax.lax.map(fixed, d, batch_size=chunk))
    train = objective_of(fixed_all(decisions))
    held = None if validation is None else objective_of(fixed_all(validation))

    def loss(theta):
        return -train(theta) + prior_strength * jnp.sum((theta - theta0) ** 2)

    optimiser = optax.adam(learning_rate)

    @jax.jit
    def step(carry, _):
        theta, opt_state = carry
        value, grad = jax.value_and_grad(loss)(theta)
        grad = free * grad  # held weights: zero gradients, so Adam's steps leave them exactly
        updates, opt_state = optimiser.update(grad, opt_state, theta)
        new = optax.apply_updates(theta, updates)
        return (new, opt_state), (-value, new)

    (theta, _), (history, path) = jax.lax.scan(step, (theta0, optimiser.init(theta0)), None, steps)
    if held is None:
        return FitResult(weights_from_params(theta), history)
    path = jnp.concatenate([theta0[None], path])
    scores = jax.jit(jax.vmap(held))(path)
    best = jnp.argmax(scores)  # first of ties: the initial weights unless a step beats them
    return FitResult(weights_from_params(path[best]), history, scores)
