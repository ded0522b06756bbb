"""Exact GP posterior against dense float64 numpy solves, autodiff and finite differences;
masking, empty training sets, jitter escalation, vmap over GPs, float32."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.spatial.distance as ssd
from gpis_oracles import dense_posterior, joint_gram
from hypothesis import given, settings
from hypothesis import strategies as st

from gpis_jax.gp import fit, predict, predict_batch, predict_mean, predict_mean_var
from gpis_jax.kernels import Matern32, Matern52, SquaredExp, ThinPlate

SETTINGS = settings(max_examples=10, deadline=None)
KERNELS = {
    "matern32": Matern32(0.6, 1.4),
    "matern52": Matern52(0.5, 0.9),
    "squared_exp": SquaredExp(0.4, 1.1),
    "thin_plate": ThinPlate(4.0, 1.0),
}


def problem(seed: int, n: int = 12, d: int = 3, n_valid: int = 9):
    """A padded training set: the first `n_valid` rows are used, the rest hold garbage."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, d))
    y = np.sin(2 * x[:, 0]) + x[:, 1] * x[:, 2]
    grad = rng.normal(size=(n, d))
    noise = rng.uniform(1e-3, 1e-2, n)
    valid = np.arange(n) < n_valid
    x[~valid] = np.nan
    y[~valid] = np.inf
    grad[~valid] = np.nan
    xq = rng.uniform(-1.2, 1.2, (5, d))
    return x, y, grad, noise, valid, xq


def matern32_np(x1, x2, scale=0.6, variance=1.4):
    a = np.sqrt(3) * ssd.cdist(x1, x2) / scale
    return variance * (1 + a) * np.exp(-a)


def test_values_only_posterior_matches_dense_numpy_solve(maybe_jit):
    x, y, _, noise, valid, xq = problem(0)
    post = maybe_jit(lambda *a: fit(KERNELS["matern32"], *a, mean=0.3))(x, y, noise, valid)
    got = jax.vmap(predict_mean_var, (None, 0))(post, jnp.asarray(xq))
    xv = x[valid]
    mu, cov = dense_posterior(
        matern32_np(xv, xv), matern32_np(xq, xv), matern32_np(xq, xq), y[valid], noise[valid], 0.3
    )
    # (the dense oracle has no jitter; the fit's 1e-10 relative jitter is far below the noise)
    np.testing.assert_allclose(got[0], mu, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(got[1], np.diag(cov), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(jax.vmap(predict_mean, (None, 0))(post, jnp.asarray(xq)), mu,
                               rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("name", ["matern32", "thin_plate"])  # the other kernels: test_kernels
def test_gradient_posterior_matches_dense_numpy_solve(name):
    kernel = KERNELS[name]
    x, y, grad, noise, valid, xq = problem(1)
    grad_valid = np.ones(len(x), bool)
    grad_valid[2] = False  # a value without its gradient
    grad_noise = noise * 3
    post = fit(kernel, x, y, noise, valid, grad=grad, grad_noise=grad_noise,
               grad_valid=grad_valid, mean=-0.2)
    pred = predict_batch(post, xq)

    keep = np.concatenate([[True] * 4 if g else [True, False, False, False]
                           for g in grad_valid[valid]])
    xv = x[valid]
    target = np.concatenate([np.r_[yi + 0.2, gi] for yi, gi in zip(y[valid], grad[valid],
                                                                  strict=True)])[keep]
    var = np.concatenate([np.r_[ni, [gi] * 3] for ni, gi in zip(noise[valid], grad_noise[valid],
                                                               strict=True)])[keep]
    k_train = joint_gram(kernel, xv, xv, with_grad=True)[np.ix_(keep, keep)]
    for q, xqi in enumerate(xq):
        k_cross = joint_gram(kernel, xqi[None], xv, with_grad=True)[:, keep]  # (4, M)
        k_query = joint_gram(kernel, xqi[None], xqi[None], with_grad=True)
        mu, cov = dense_posterior(k_train, k_cross, k_query, target, var, mean=0.0)
        np.testing.assert_allclose(pred.mean[q], mu[0] - 0.2, rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(pred.grad_mean[q], mu[1:], rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(pred.var[q], cov[0, 0], rtol=1e-6, atol=1e-8)
        kinv_k = np.linalg.solve(k_train + np.diag(var), k_cross[0])
        np.testing.assert_allclose(pred.grad_var[q], -2 * k_cross[1:] @ kinv_k, rtol=1e-6,
                                   atol=1e-8)


@pytest.mark.parametrize("with_grad", [False, True])
def test_gradients_of_mean_and_variance_match_autodiff_and_finite_differences(with_grad):
    x, y, grad, noise, valid, xq = problem(2)
    post = fit(KERNELS["matern52"], x, y, noise, valid, grad=grad if with_grad else None)
    pred = predict_batch(post, xq)
    mean_grad = jax.vmap(jax.grad(predict_mean, 1), (None, 0))(post, xq)
    np.testing.assert_allclose(pred.grad_mean, mean_grad, rtol=1e-9, atol=1e-11)
    variance = jax.jit(jax.vmap(lambda p, q: predict_mean_var(p, q)[1], (None, 0)))
    auto_var = jax.vmap(jax.grad(lambda p, q: predict_mean_var(p, q)[1], 1), (None, 0))(post, xq)
    np.testing.assert_allclose(pred.grad_var, auto_var, rtol=1e-8, atol=1e-10)
    h = 1e-6
    fd = np.stack([(variance(post, xq + h * e) - variance(post, xq - h * e)) / (2 * h)
                   for e in np.eye(3)], 1)
    np.testing.assert_allclose(pred.grad_var, fd, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("with_grad", [False, True])
def test_empty_training_set_gives_the_prior(with_grad):
    x, y, grad, noise, _, xq = problem(3)
    kernel = Matern32(0.3, 2.5)
    post = fit(kernel, x, y, noise, np.zeros(len(x), bool), grad=grad if with_grad else None,
               mean=0.7)
    pred = predict_batch(post, xq)
    np.testing.assert_array_equal(pred.mean, 0.7)
    np.testing.assert_array_equal(pred.var, 2.5)
    np.testing.assert_array_equal(pred.grad_mean, 0)
    np.testing.assert_array_equal(pred.grad_var, 0)
    assert int(post.num_valid) == 0


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n_valid=st.sampled_from([1, 9]))
def test_padding_does_not_change_the_posterior(seed, n_valid):
    x, y, grad, noise, valid, xq = problem(seed, n_valid=n_valid)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(x))  # used rows anywhere in the capacity
    kernel = KERNELS["squared_exp"]
    padded = predict_batch(fit(kernel, x[order], y[order], noise[order], valid[order],
                               grad=grad[order]), xq)
    compact = predict_batch(fit(kernel, x[valid], y[valid], noise[valid], grad=grad[valid]), xq)
    for a, b in zip(padded, compact, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)


def test_noise_free_fit_interpolates_values_and_gradients():
    x, y, grad, _, valid, _ = problem(4)
    post = fit(KERNELS["matern52"], x, y, 0.0, valid, grad=grad)
    pred = predict_batch(post, x[valid])
    np.testing.assert_allclose(pred.mean, y[valid], atol=1e-5)
    np.testing.assert_allclose(pred.grad_mean, grad[valid], atol=1e-4)
    assert np.all(np.asarray(pred.var) < 1e-5)


def test_vmap_over_independent_gps_equals_a_loop():
    problems = [problem(s) for s in range(4)]
    stack = [np.stack(a) for a in zip(*problems, strict=True)]
    x, y, grad, noise, valid, xq = stack
    kernel = KERNELS["matern32"]
    fitted = jax.jit(jax.vmap(lambda *a: fit(kernel, a[0], a[1], a[2], a[3], grad=a[4])))(
        x, y, noise, valid, grad)
    batched = jax.vmap(predict_batch)(fitted, xq)
    for i in range(4):
        alone = predict_batch(fit(kernel, x[i], y[i], noise[i], valid[i], grad=grad[i]), xq[i])
        for a, b in zip(batched, alone, strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-10, atol=1e-12)


def test_float32_fit_and_predict_stay_float32_and_match_float64():
    x, y, grad, noise, valid, xq = problem(5)
    kernel = Matern32(0.6, 1.0)
    want = predict_batch(fit(kernel, x, y, noise * 10, valid, grad=grad), xq)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    got = predict_batch(fit(kernel, f32(x), f32(y), f32(noise * 10), valid, grad=f32(grad)),
                        f32(xq))
    for a, b in zip(got, want, strict=True):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-3)


def test_jitter_escalation_factorises_a_singular_matrix():
    """Repeated points without noise make K singular; the jitter grows until it factorises."""
    x = np.repeat(np.random.default_rng(6).uniform(-1, 1, (3, 3)), 4, axis=0)
    y = np.repeat([0.5, -0.1, 0.2], 4)
    kernel = SquaredExp(1.0, 1.0)
    post = fit(kernel, x, y, 0.0, grad=np.zeros_like(x), jitter=1e-16)
    assert 1e-16 < float(post.jitter) < 1e-6
    pred = predict_batch(post, x[::4])
    assert all(np.all(np.isfinite(np.asarray(a))) for a in pred)
    np.testing.assert_allclose(pred.mean, [0.5, -0.1, 0.2], atol=1e-4)


def test_unfactorisable_matrix_raises_instead_of_nan():
    x = np.random.default_rng(7).uniform(-1, 1, (5, 2))
    with pytest.raises(ValueError, match="variance must be finite and > 0"):
        Matern32(0.5, -1.0)  # refused when made
    # made anyway (a traced parameter escapes that check): fit still refuses it
    negative = eqx.tree_at(lambda k: k.variance, Matern32(0.5), jnp.asarray(-1.0))
    with pytest.raises(eqx.EquinoxRuntimeError, match="Cholesky failed"):
        fit(negative, x, np.zeros(5), 0.0, max_tries=2)  # negative definite


def test_non_finite_data_on_a_valid_row_raises():
    x, y, grad, noise, valid, _ = problem(8)
    x[0, 1] = np.nan
    with pytest.raises(eqx.EquinoxRuntimeError, match="non-finite"):
        fit(KERNELS["matern32"], x, y, noise, valid)
    x, y, grad, noise, valid, _ = problem(8)
    grad[1, 0] = np.inf
    with pytest.raises(eqx.EquinoxRuntimeError, match="non-finite"):
        fit_jit = eqx.filter_jit(lambda *a: fit(KERNELS["matern32"], *a[:4], grad=a[4]))
        fit_jit(x, y, noise, valid, grad)


def test_bad_shapes_raise_clear_errors():
    x, y, grad, noise, valid, _ = problem(9)
    kernel = KERNELS["matern32"]
    with pytest.raises(ValueError, match=r"shape \(N, d\)"):
        fit(kernel, x[0], y, noise, valid)
    with pytest.raises(ValueError, match="y must have shape"):
        fit(kernel, x, y[:-1], noise[:-1], valid)
    with pytest.raises(ValueError, match="grad must have shape"):
        fit(kernel, x, y, noise, valid, grad=grad[:, :2])
    post = fit(kernel, x, y, noise, valid)
    with pytest.raises(ValueError, match="one query point"):
        predict(post, jnp.zeros((4, 3)))
