"""Kernel hyperparameters by maximum marginal likelihood (optimistix BFGS or optax).

**Objective.** For the training vector `r = y - m` (values, and gradients when given) with
covariance `C = K_θ + diag(noise) + εI` over the used entries (`n` of them; unused entries are
identity rows with zero targets, as in `gpis_jax.gp`, and contribute nothing),

    NLML(θ) = ½ rᵀ C⁻¹ r + ½ log det C + (n/2) log 2π
            = ½ |L⁻¹ r|² + Σ log L_ii + (n/2) log 2π,      C = L Lᵀ,

and its gradient `∂NLML/∂θ = ½ tr((C⁻¹ - C⁻¹ r rᵀ C⁻¹) ∂C/∂θ)`, here by reverse-mode autodiff
through the Cholesky factor (the kernels' closed-form blocks keep it finite at `r = 0`). The
jitter `ε` is fixed (`1e-10` in float64, `1e-6` in float32, times the largest used diagonal
entry, without gradient): the escalation loop of `gp.fit` is not differentiable.

**Parameterisation.** Every inexact array leaf of the kernel (length scales, variances,
radii, constants: all positive) is optimised as its logarithm, so it stays positive; with
`learn_noise=True` a common factor `s` on the given noise variances (values and gradients) is
optimised as `log s` too.

**Solvers.** `method="bfgs"`: `optimistix.BFGS` (with its backtracking line search) until
`rtol`/`atol` or `max_steps`; `method="adam"`: `optax.adam(learning_rate)` for exactly
`max_steps` steps (`lax.scan`). Both are single jitted calls and vmappable over datasets.
"""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
from jax import lax
from jax.scipy.linalg import solve_triangular
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_count, check_nonnegative, check_positive, is_concrete
from gpis_jax.gp import _default_jitter, _masked_matrix, covariance_matrix, training_targets
from gpis_jax.kernels import Kernel

__all__ = [
    "HyperparameterFit",
    "fit_hyperparameters",
    "negative_log_marginal_likelihood",
    "nlml_and_grad",
]


class HyperparameterFit(eqx.Module):
    """The result of `fit_hyperparameters`.

    **Fields:** `kernel` (the fitted kernel), `noise_scale` (the factor `s` on the noise
    variances; 1 unless `learn_noise`), `nlml` (the objective at the result), `steps` (solver
    steps taken), `converged` (BFGS met its tolerances; always True for Adam, which runs a
    fixed number of steps).
    """

    kernel: Kernel
    noise_scale: Float[Array, ""]
    nlml: Float[Array, ""]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]


def _prepare(x, y, noise, valid, grad, grad_noise, grad_valid):
    x = jnp.asarray(x)
    dtype = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.result_type(float)
    x = x.astype(dtype)
    if x.ndim != 2:
        raise ValueError(f"training inputs must have shape (N, d), got {x.shape}")
    n = x.shape[0]
    y = jnp.asarray(y, dtype)
    if y.shape != (n,):
        raise ValueError(f"y must have shape ({n},), got {y.shape}")
    noise = jnp.broadcast_to(jnp.asarray(noise, dtype), (n,))
    valid = jnp.ones(n, bool) if valid is None else jnp.asarray(valid, bool)
    if grad is not None:
        grad = jnp.asarray(grad, dtype)
        if grad.shape != x.shape:
            raise ValueError(f"grad must have shape {x.shape}, got {grad.shape}")
        if grad_noise is not None:
            grad_noise = jnp.asarray(grad_noise, dtype)
            if grad_noise.ndim == 0:
                grad_noise = jnp.broadcast_to(grad_noise, (n,))
        if grad_valid is not None:
            grad_valid = jnp.asarray(grad_valid, bool)
    if is_concrete(y) and is_concrete(valid) and is_concrete(noise) and is_concrete(x):
        # as `fit` refuses them: an NLML of NaN data is NaN, and BFGS stops "not converged"
        used = np.asarray(valid)
        if not (np.all(np.isfinite(np.asarray(y)[used]))
                and np.all(np.isfinite(np.asarray(x)[used]))):
            raise ValueError("fit_hyperparameters: non-finite training data on a valid row")
        if np.any(np.asarray(noise)[used] < 0) or not np.all(np.isfinite(np.asarray(noise)[used])):
            raise ValueError("fit_hyperparameters: noise variances must be finite and >= 0 on "
                             "valid rows")
    return x, y, noise, valid, grad, grad_noise, grad_valid


@eqx.filter_jit
def _nlml_jit(kernel, x, y, noise, valid, grad, grad_noise, grad_valid, mean, noise_scale):
    return _nlml(kernel, x, y, noise, valid, grad, grad_noise, grad_valid, mean, noise_scale)


def _nlml(kernel, x, y, noise, valid, grad, grad_noise, grad_valid, mean, noise_scale):
    target, mask, var = training_targets(
        y, valid, noise, grad=grad, grad_valid=grad_valid, grad_noise=grad_noise, mean=mean
    )
    x = jnp.where(valid[:, None], x, 0)
    k = covariance_matrix(kernel, x, with_grad=grad is not None)
    matrix = _masked_matrix(k, mask, noise_scale * var)
    used = mask.astype(matrix.dtype)
    scale = lax.stop_gradient(jnp.max(jnp.where(mask, jnp.abs(jnp.diagonal(matrix)), 0)))
    eps = _default_jitter(matrix.dtype) * jnp.where(scale > 0, scale, 1)
    chol = lax.linalg.cholesky(matrix + jnp.diag(eps * used), symmetrize_input=False)
    a = solve_triangular(chol, target, lower=True)
    n_used = jnp.sum(used)
    return 0.5 * a @ a + jnp.sum(jnp.log(jnp.diagonal(chol))) + 0.5 * n_used * math.log(2 * math.pi)


def negative_log_marginal_likelihood(
    kernel: Kernel,
    x: Float[ArrayLike, "N d"],
    y: Float[ArrayLike, " N"],
    noise: Float[ArrayLike, " N"],
    valid: Bool[ArrayLike, " N"] | None = None,
    *,
    grad: Float[ArrayLike, "N d"] | None = None,
    grad_noise: Float[ArrayLike, " N"] | None = None,
    grad_valid: Bool[ArrayLike, " N"] | None = None,
    mean: ArrayLike = 0.0,
) -> Float[Array, ""]:
    """The negative log marginal likelihood of padded training data (module docstring).

    Arguments as `gpis_jax.gp.fit`. Differentiable in the kernel's parameters
    (`eqx.filter_grad`), in `y`, `noise` and `x`.
    """
    args = _prepare(x, y, noise, valid, grad, grad_noise, grad_valid)
    dtype = args[0].dtype
    return _nlml_jit(kernel, *args, jnp.asarray(mean, dtype), jnp.ones((), dtype))


def nlml_and_grad(kernel: Kernel, *args, **kwargs) -> tuple[Float[Array, ""], Kernel]:
    """`(NLML, ∂NLML/∂kernel)`: the gradient is a kernel-shaped pytree (one entry per leaf)."""
    return eqx.filter_value_and_grad(negative_log_marginal_likelihood)(kernel, *args, **kwargs)


def _split(kernel: Kernel):
    params, static = eqx.partition(kernel, eqx.is_inexact_array)
    return jax.tree_util.tree_map(jnp.log, params), static


def _join(log_params, static) -> Kernel:
    return eqx.combine(jax.tree_util.tree_map(jnp.exp, log_params), static)


def fit_hyperparameters(
    kernel: Kernel,
    x: Float[ArrayLike, "N d"],
    y: Float[ArrayLike, " N"],
    noise: Float[ArrayLike, " N"],
    valid: Bool[ArrayLike, " N"] | None = None,
    *,
    grad: Float[ArrayLike, "N d"] | None = None,
    grad_noise: Float[ArrayLike, " N"] | None = None,
    grad_valid: Bool[ArrayLike, " N"] | None = None,
    mean: ArrayLike = 0.0,
    learn_noise: bool = False,
    method: Literal["bfgs", "adam"] = "bfgs",
    max_steps: int = 200,
    learning_rate: float = 0.05,
    rtol: float = 1e-7,
    atol: float = 1e-7,
) -> HyperparameterFit:
    """Minimise the NLML over the kernel's parameters (and a noise factor), from `kernel`.

    **Arguments:** the data as `gpis_jax.gp.fit`; `learn_noise`: also fit a factor on the noise
    variances; `method`: `"bfgs"` (optimistix) or `"adam"` (optax); `max_steps`;
    `learning_rate` (Adam, in log-parameter space); `rtol`, `atol` (BFGS).

    **Returns:** a `HyperparameterFit`.
    """
    if method not in ("bfgs", "adam"):
        raise ValueError(f"method must be 'bfgs' or 'adam', got {method!r}")
    max_steps = check_count(max_steps, "fit_hyperparameters: max_steps")
    # a negative rate would climb the NLML: the "fit" would be the worst kernel nearby
    check_positive(learning_rate, "fit_hyperparameters: learning_rate")
    check_nonnegative(rtol, "fit_hyperparameters: rtol")
    check_nonnegative(atol, "fit_hyperparameters: atol")
    if not jax.tree_util.tree_leaves(eqx.filter(kernel, eqx.is_inexact_array)):
        raise ValueError("the kernel has no array parameters to fit")
    args = _prepare(x, y, noise, valid, grad, grad_noise, grad_valid)
    dtype = args[0].dtype
    log_params, static = _split(kernel)
    log_params = jax.tree_util.tree_map(lambda a: a.astype(dtype), log_params)
    return _fit(log_params, static, args, jnp.asarray(mean, dtype), learn_noise, method,
                max_steps, learning_rate, rtol, atol)


@eqx.filter_jit
def _fit(log_params, static, args, mean, learn_noise, method, max_steps, learning_rate, rtol,
         atol):
    dtype = args[0].dtype
    theta0 = (log_params, jnp.zeros((), dtype))

    def objective(theta, _=None):
        log_k, log_s = theta
        scale = jnp.exp(log_s) if learn_noise else jnp.ones((), dtype)
        return _nlml(_join(log_k, static), *args, mean, scale)

    if method == "bfgs":
        solver = optx.BFGS(rtol=rtol, atol=atol)
        sol = optx.minimise(objective, solver, theta0, max_steps=max_steps, throw=False)
        theta = sol.value
        steps = sol.stats["num_steps"]
        converged = sol.result == optx.RESULTS.successful
    else:
        opt = optax.adam(learning_rate)

        def step(carry, _):
            theta, state = carry
            grads = jax.grad(objective)(theta)
            if not learn_noise:
                grads = (grads[0], jnp.zeros_like(grads[1]))
            updates, state = opt.update(grads, state, theta)
            return (optax.apply_updates(theta, updates), state), None

        (theta, _), _ = lax.scan(step, (theta0, opt.init(theta0)), None, length=max_steps)
        steps = jnp.asarray(max_steps)
        converged = jnp.asarray(True)
    log_k, log_s = theta
    noise_scale = jnp.exp(log_s) if learn_noise else jnp.ones((), dtype)
    return HyperparameterFit(_join(log_k, static), noise_scale, objective(theta), steps,
                             converged)
