"""The learned-weight surrogate: policy, gradients against finite differences, the fit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbv.candidates import CandidateSpec, pile_candidates
from nbv.grid import GroundGrid, cell_centres
from nbv.learn import (
    Decision,
    fit,
    inverse_softplus,
    mean_surrogate,
    policy_from_scores,
    surrogate,
    weights_from_params,
)
from nbv.mapview import MapView
from nbv.robot import RobotSpec
from nbv.utility import BrickBelief, FailureMemory, UtilitySpec, UtilityWeights

GRID = GroundGrid.around([0.0, 0.0], 1.5, 0.1)
XY = np.asarray(cell_centres(GRID))
ROBOT = RobotSpec()
CSPEC = CandidateSpec(num_segments=8, ray_samples=32, max_radius=1.4, standoff=0.7)
USPEC = UtilitySpec(occlusion_steps=2, annulus_samples=16)


def make_decision(seed):
    rng = np.random.default_rng(seed)
    d = (XY[..., 0] / 0.7) ** 2 + (XY[..., 1] / 0.5) ** 2
    height = np.clip(0.4 * (1 - d), 0, None)
    side = rng.choice([-1.0, 1.0])
    variance = np.clip(0.05 + 0.9 * (side * XY[..., 0] > 0.1), 0, 1)
    view = MapView.from_arrays(GRID, height * (variance < 0.5), variance)
    cands = pile_candidates(GRID, view.height, view.known, spec=CSPEC)
    bricks = BrickBelief(jnp.asarray([[-0.2 * side, 0.0, 0.3]]), jnp.asarray([True]))
    true_bricks = BrickBelief(
        jnp.asarray([[-0.2 * side, 0.0, 0.3], [0.3 * side, 0.1, 0.35]]), jnp.ones(2, bool)
    )
    return Decision(
        view,
        cands,
        jnp.asarray([-1.6 * side, 0.0, 0.0]),
        bricks,
        FailureMemory.empty(),
        jnp.asarray(height),
        true_bricks,
    )


@pytest.fixture(scope="module")
def decisions():
    return jax.tree.map(lambda *a: jnp.stack(a), *[make_decision(s) for s in range(4)])


def test_policy_is_a_distribution_over_valid_candidates(x64):
    scores = jnp.asarray(np.random.default_rng(0).random((5, 6)))
    valid = jnp.asarray([True, False, True, True, False])
    pi = policy_from_scores(scores, valid, UtilityWeights(), USPEC, 0.3)
    assert float(jnp.sum(pi)) == pytest.approx(1.0)
    assert np.all(np.asarray(pi)[~np.asarray(valid)] == 0)
    empty = policy_from_scores(scores, jnp.zeros(5, bool), UtilityWeights(), USPEC, 0.3)
    assert np.all(np.asarray(empty) == 0) and np.all(np.isfinite(np.asarray(empty)))


def test_softplus_parameterisation_round_trips(x64):
    w = jnp.asarray([1.0, 0.2, 3.0, 1e-3, 0.5, 2.0])
    np.testing.assert_allclose(
        np.asarray(weights_from_params(inverse_softplus(w)).as_array()), np.asarray(w), rtol=1e-9
    )


def test_surrogate_gradients_match_finite_differences(x64, decisions):
    d = jax.tree.map(lambda a: a[0], decisions)
    w0 = jnp.asarray([1.0, 0.8, 1.1, 0.9, 1.2, 1.0])

    def j(w, variance):
        view = MapView(d.view.grid, d.view.height, variance, d.view.frontier)
        dd = Decision(
            view, d.candidates, d.current, d.bricks, d.failures, d.true_height, d.true_bricks
        )
        return surrogate(dd, UtilityWeights.from_array(w), robot=ROBOT, spec=USPEC)

    f = jax.jit(j)
    gw, gv = jax.jit(jax.grad(j, argnums=(0, 1)))(w0, d.view.variance)
    eps = 1e-6
    for i in range(6):
        e = jnp.zeros(6).at[i].set(eps)
        fd = (f(w0 + e, d.view.variance) - f(w0 - e, d.view.variance)) / (2 * eps)
        assert float(gw[i]) == pytest.approx(float(fd), rel=1e-5, abs=1e-8)
    # Through the (GPIS) variance: the coverage gain and the information-gain factor.
    assert np.all(np.isfinite(np.asarray(gv))) and float(jnp.abs(gv).max()) > 0
    for idx in [(15, 20), (14, 8)]:
        e = jnp.zeros(GRID.shape).at[idx].set(eps)
        fd = (f(w0, d.view.variance + e) - f(w0, d.view.variance - e)) / (2 * eps)
        assert float(gv[idx]) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)


def test_fit_improves_the_surrogate_and_keeps_weights_non_negative(x64, decisions):
    init = UtilityWeights()
    result = fit(decisions, init, robot=ROBOT, spec=USPEC, steps=40, learning_rate=0.1)
    history = np.asarray(result.history)
    assert history[-1] > history[0]
    w = np.asarray(result.weights.as_array())
    assert np.all(w >= 0) and np.all(np.isfinite(w))
    j = jax.jit(jax.vmap(lambda d, w: surrogate(d, w, robot=ROBOT, spec=USPEC), in_axes=(0, None)))
    assert float(jnp.mean(j(decisions, result.weights))) >= float(jnp.mean(j(decisions, init)))


def test_early_stopping_never_does_worse_on_validation(x64, decisions):
    train = jax.tree.map(lambda a: a[:2], decisions)
    held = jax.tree.map(lambda a: a[2:], decisions)
    init = UtilityWeights()
    result = fit(train, init, validation=held, robot=ROBOT, spec=USPEC, steps=20, learning_rate=0.1)
    scores = np.asarray(result.validation)
    assert scores.shape == (21,)
    j = jax.jit(jax.vmap(lambda d, w: surrogate(d, w, robot=ROBOT, spec=USPEC), in_axes=(0, None)))
    kept = float(jnp.mean(j(held, result.weights)))
    assert kept == pytest.approx(scores.max(), rel=1e-9)
    assert kept >= float(jnp.mean(j(held, init))) - 1e-12


def test_chunked_fit_and_mean_surrogate_match_the_whole_batch(x64, decisions):
    """`chunk` only bounds memory: chunks that do not divide the batch and all at once agree."""
    init = UtilityWeights()
    train = jax.tree.map(lambda a: a[:3], decisions)
    held = jax.tree.map(lambda a: a[3:], decisions)
    split, whole = (
        fit(train, init, validation=held, robot=ROBOT, spec=USPEC, steps=10, chunk=c)
        for c in (2, 3)
    )
    # The objectives along the path agree to rounding; the weights only to Adam's normalised
    # steps, which turn rounding-level gradients into steps of the learning rate.
    np.testing.assert_allclose(np.asarray(split.history), np.asarray(whole.history), rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(split.validation)[0], np.asarray(whole.validation)[0], rtol=1e-12
    )
    want = jnp.mean(jax.vmap(lambda d: surrogate(d, init, robot=ROBOT, spec=USPEC))(decisions))
    got = jax.jit(lambda d: mean_surrogate(d, init, robot=ROBOT, spec=USPEC, chunk=3))(decisions)
    assert float(got) == pytest.approx(float(want), rel=1e-12)


def test_fit_holds_the_weights_it_does_not_train(x64, decisions):
    init = UtilityWeights.from_array(jnp.asarray([1.0, 0.8, 1.1, 2.0, 1.2, 0.7]))
    result = fit(
        decisions,
        init,
        robot=ROBOT,
        spec=USPEC,
        steps=20,
        learning_rate=0.1,
        trainable=("info_gain", "frontier", "manipulability", "pick_order"),
    )
    w, w0 = np.asarray(result.weights.as_array()), np.asarray(init.as_array())
    np.testing.assert_allclose(w[4:], w0[4:], rtol=1e-12)  # travel and failure stay
    assert np.abs(w[:4] - w0[:4]).max() > 1e-3  # the others move
    free = fit(decisions, init, robot=ROBOT, spec=USPEC, steps=20, learning_rate=0.1)
    assert np.abs(np.asarray(free.weights.as_array())[4:] - w0[4:]).max() > 1e-3
    with pytest.raises(ValueError, match="trainable"):
        fit(decisions, init, robot=ROBOT, spec=USPEC, steps=2, trainable=("speed",))
