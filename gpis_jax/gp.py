"""Exact Gaussian process regression on values and gradients, with fixed-capacity training sets.

**Model.** `f ~ GP(m, k)` with a constant prior mean `m`. Training observations are values
`y_i = f(x_i) + ε_i`, `ε_i ~ N(0, noise_i)`, and optionally gradients
`g_i = ∇f(x_i) + η_i`, `η_i ~ N(0, grad_noise_i I)`. With gradients, the training vector is
interleaved per point, `(f(x_1), ∇f(x_1), f(x_2), ...)` of length `M = N (d+1)`, and its
covariance is built from `Kernel.joint` blocks; without them `M = N`.

**Fixed capacity.** `N` is a static capacity; `valid` (and `grad_valid`) mark the rows in use.
An unused row is replaced by an identity row and column of `K` with a zero target, so the
factorisation stays well posed, the row's weight is exactly 0 and cross-covariances to it are
masked to 0: the posterior equals the one of the valid rows alone. With no valid row, queries
return the prior (mean `m`, variance `k(x, x)`, zero gradients).

**Factorisation.** One Cholesky `K + εI = L Lᵀ` per fit. The jitter `ε` starts at `jitter`
(default: `1e-10` in float64 or `1e-6` in float32 times the largest valid diagonal entry of
`K`) and grows ×10 while the factor is not finite, at most `max_tries` times; if it still fails
(non-finite training data, or a matrix far from positive semi-definite), `fit` raises an
`equinox` runtime error instead of returning NaN. The fit keeps `L`, `L⁻¹` and
`α = K⁻¹ (y - m)`, so that a prediction is matrix-vector products only (batched into matrix
products under `vmap`, which suits accelerators):

    μ(x)    = m + k*ᵀ α                  ∇μ(x)  = (∂k*/∂x)ᵀ α
    σ²(x)   = k(x, x) - |v|²,  v = L⁻¹ k*   (clamped at 0 against round-off)
    ∇σ²(x)  = ∇ₓ k(x, x) - 2 (∂k*/∂x)ᵀ K⁻¹ k* = ∇ₓ k(x, x) - 2 (∂k*/∂x)ᵀ L⁻ᵀ v

with `k* = cov(f(x), training vector)` (length `M`) and `∂k*/∂x` its `(M, d)` Jacobian;
`∇ₓ k(x, x) = 0` for stationary kernels. `fit` and `predict` are pure, jittable and vmappable
(`jax.vmap(lambda x, y, n, v: fit(kernel, x, y, n, v))` fits many independent GPs;
`predict` takes one query point, vmap it over queries).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import solve_triangular
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from gpis_jax.kernels import Kernel

__all__ = [
    "GPPosterior",
    "Prediction",
    "covariance_matrix",
    "fit",
    "predict",
    "predict_batch",
    "predict_mean",
    "predict_mean_var",
    "training_targets",
]


class GPPosterior(eqx.Module):
    """A GP conditioned on a padded training set (see the module docstring).

    **Fields:**

    - `kernel`: the covariance `Kernel`.
    - `x`: `float[N, d]`, training inputs (unused rows are ignored).
    - `mask`: `bool[M]`, which entries of the training vector are used (`M = N` or `N (d+1)`).
    - `chol`: `float[M, M]`, lower Cholesky factor `L` of `K + εI` (unused rows are identity).
    - `chol_inv`: `float[M, M]`, `L⁻¹` (lower triangular).
    - `alpha`: `float[M]`, `K⁻¹ (y - m)`, 0 on unused entries.
    - `mean`: `float[]`, the constant prior mean `m`.
    - `jitter`: `float[]`, the diagonal jitter `ε` that the factorisation used.
    - `with_grad`: static, whether the training vector holds gradient observations.
    """

    kernel: Kernel
    x: Float[Array, "N d"]
    mask: Bool[Array, " M"]
    chol: Float[Array, "M M"]
    chol_inv: Float[Array, "M M"]
    alpha: Float[Array, " M"]
    mean: Float[Array, ""]
    jitter: Float[Array, ""]
    with_grad: bool = eqx.field(static=True)

    @property
    def num_valid(self) -> Int[Array, ""]:
        """The number of used entries of the training vector."""
        return jnp.sum(self.mask)


class Prediction(NamedTuple):
    """The posterior at one query point: `mean`, `var` (scalars), `grad_mean`, `grad_var` `(d,)`."""

    mean: Float[Array, ""]
    var: Float[Array, ""]
    grad_mean: Float[Array, " d"]
    grad_var: Float[Array, " d"]


# --------------------------------------------------------------------------------------------
# Covariances of the training vector.


def _pairwise(fn, x1: Array, x2: Array) -> Array:
    """`fn(x1[i], x2[j])` for all pairs: shape `(N1, N2, *out)`."""
    return jax.vmap(jax.vmap(fn, (None, 0)), (0, None))(x1, x2)


def covariance_matrix(kernel: Kernel, x: Float[Array, "N d"], *, with_grad: bool) -> Array:
    """The prior covariance of the training vector: `(N, N)` values or `(N(d+1), N(d+1))` joint.

    The joint layout is interleaved per point, `(f(x_1), ∇f(x_1), f(x_2), ...)`.
    """
    if not with_grad:
        return _pairwise(kernel.evaluate, x, x)
    n, d = x.shape
    blocks = _pairwise(kernel.joint, x, x)  # (N, N, d+1, d+1)
    return blocks.transpose(0, 2, 1, 3).reshape(n * (d + 1), n * (d + 1))


def training_targets(
    y: Float[Array, " N"],
    valid: Bool[Array, " N"],
    noise: Float[Array, " N"],
    *,
    grad: Float[Array, "N d"] | None = None,
    grad_valid: Bool[Array, " N"] | None = None,
    grad_noise: Float[Array, "N ..."] | None = None,
    mean: ArrayLike = 0.0,
) -> tuple[Array, Array, Array]:
    """The training vector `y - m`, its mask and its noise variances, laid out as `K` is.

    Unused entries get target 0 and noise 0 (their rows become identity rows of `K`).
    """
    dtype = y.dtype
    centred = y - jnp.asarray(mean, dtype)
    if grad is None:
        return jnp.where(valid, centred, 0), valid, jnp.where(valid, noise, 0)
    n, d = grad.shape
    gmask = valid & (grad_valid if grad_valid is not None else True)
    gnoise = noise if grad_noise is None else grad_noise
    gnoise = jnp.broadcast_to(gnoise[:, None] if gnoise.ndim == 1 else gnoise, (n, d))
    target = jnp.concatenate([centred[:, None], grad], 1)
    mask = jnp.concatenate([valid[:, None], jnp.broadcast_to(gmask[:, None], (n, d))], 1)
    var = jnp.concatenate([noise[:, None], gnoise], 1)
    flat = mask.reshape(-1)
    return (
        jnp.where(flat, target.reshape(-1), 0),
        flat,
        jnp.where(flat, var.reshape(-1), 0),
    )


def _default_jitter(dtype) -> float:
    return 1e-10 if jnp.finfo(dtype).bits == 64 else 1e-6


def _masked_matrix(k: Array, mask: Array, noise: Array) -> Array:
    """`K + diag(noise)` on used entries, identity rows and columns on unused ones."""
    both = mask[:, None] & mask[None, :]
    eye = jnp.eye(k.shape[0], dtype=k.dtype)
    return jnp.where(both, k, 0) + jnp.diag(noise) + jnp.where(mask, 0, 1)[:, None] * eye


def cholesky_with_jitter(
    matrix: Float[Array, "M M"],
    mask: Bool[Array, " M"],
    *,
    jitter: ArrayLike | None = None,
    max_tries: int = 8,
) -> tuple[Array, Array, Array]:
    """`(L, ε, ok)`: a Cholesky factor of `matrix + ε I_used`, escalating `ε` ×10 on failure.

    The jitter is added only on used entries (unused ones are identity rows already). `ok` is
    False when even the last jitter failed; `L` is then NaN and the caller must not use it.
    Under `vmap` the loop runs while any batch member still fails, and only those change.
    """
    dtype = matrix.dtype
    if jitter is None:
        diag = jnp.where(mask, jnp.abs(jnp.diagonal(matrix)), 0)
        scale = jnp.max(diag, initial=0)
        jitter = _default_jitter(dtype) * jnp.where(scale > 0, scale, 1)
    jitter = jnp.asarray(jitter, dtype)
    used = mask.astype(dtype)

    def attempt(eps):
        # The matrix is exactly symmetric by construction (joint(x1, x2) = joint(x2, x1)ᵀ) and
        # potrf reads its lower triangle only, so the symmetrising copy is skipped.
        chol = lax.linalg.cholesky(matrix + jnp.diag(eps * used), symmetrize_input=False)
        return chol, jnp.all(jnp.isfinite(chol))

    def cond(carry):
        _, ok, _, tries = carry
        return jnp.logical_not(ok) & (tries < max_tries)

    def body(carry):
        _, _, eps, tries = carry
        eps = eps * 10
        chol, ok = attempt(eps)
        return chol, ok, eps, tries + 1

    chol, ok = attempt(jitter)
    chol, ok, eps, _ = lax.while_loop(cond, body, (chol, ok, jitter, jnp.asarray(0)))
    return chol, eps, ok


def _check_shapes(x, y, noise, valid, grad, grad_noise, grad_valid):
    if x.ndim != 2:
        raise ValueError(f"training inputs must have shape (N, d), got {x.shape}")
    n, d = x.shape
    for name, a in (("y", y), ("noise", noise), ("valid", valid)):
        if a.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},) like x's rows, got {a.shape}")
    if grad is None:
        if grad_noise is not None or grad_valid is not None:
            raise ValueError("grad_noise / grad_valid given without grad")
        return
    if grad.shape != (n, d):
        raise ValueError(f"grad must have shape ({n}, {d}), got {grad.shape}")
    if grad_noise is not None and grad_noise.shape not in ((n,), (n, d)):
        raise ValueError(f"grad_noise must have shape ({n},) or ({n}, {d}), got {grad_noise.shape}")
    if grad_valid is not None and grad_valid.shape != (n,):
        raise ValueError(f"grad_valid must have shape ({n},), got {grad_valid.shape}")


def fit(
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
    jitter: ArrayLike | None = None,
    max_tries: int = 8,
) -> GPPosterior:
    """Condition a GP on padded value (and optional gradient) observations.

    **Arguments:**

    - `kernel`: the prior covariance.
    - `x`: `float[N, d]` training inputs; `N` is a fixed capacity.
    - `y`: `float[N]` observed values; `noise`: `float[N]` their noise variances (a scalar
        broadcasts).
    - `valid`: `bool[N]`, the rows in use (default: all).
    - `grad`: optional `float[N, d]` observed gradients (for a GPIS: surface normals).
    - `grad_noise`: `float[N]` (isotropic; a scalar broadcasts) or `float[N, d]` gradient noise
        variances (default: `noise`).
    - `grad_valid`: `bool[N]`, rows whose gradient is used (default: `valid`; always and-ed with
        `valid`).
    - `mean`: the constant prior mean `m`.
    - `jitter`, `max_tries`: the initial diagonal jitter and the number of ×10 escalations
        (module docstring).

    **Returns:** a `GPPosterior`. The dtype follows `x` (float32 stays float32).

    Compiled with `equinox.filter_jit` (one compilation per shape and option set). Raises at
    run time, also under `jit` (an `equinox.EquinoxRuntimeError`; wrap callers in
    `eqx.filter_jit` for a readable message), if the training data are non-finite on used rows
    or the covariance cannot be factorised even with the largest jitter, or a noise variance on
    a used row is negative. Padding rows may hold anything, NaN included.
    """
    x = jnp.asarray(x)
    if x.ndim != 2:
        raise ValueError(f"training inputs must have shape (N, d), got {x.shape}")
    dtype = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.result_type(float)
    x = x.astype(dtype)
    n = x.shape[0]
    y = jnp.asarray(y, dtype)
    noise = jnp.broadcast_to(jnp.asarray(noise, dtype), y.shape)
    valid = jnp.ones(n, bool) if valid is None else jnp.asarray(valid, bool)
    grad = None if grad is None else jnp.asarray(grad, dtype)
    grad_noise = None if grad_noise is None else jnp.asarray(grad_noise, dtype)
    if grad_noise is not None and grad_noise.ndim == 0:
        grad_noise = jnp.broadcast_to(grad_noise, y.shape)
    grad_valid = None if grad_valid is None else jnp.asarray(grad_valid, bool)
    _check_shapes(x, y, noise, valid, grad, grad_noise, grad_valid)
    jitter = None if jitter is None else jnp.asarray(jitter, dtype)
    return _fit(kernel, x, y, noise, valid, grad, grad_noise, grad_valid,
                jnp.asarray(mean, dtype), jitter, max_tries)


@eqx.filter_jit
def _fit(kernel, x, y, noise, valid, grad, grad_noise, grad_valid, mean, jitter, max_tries):
    dtype = x.dtype
    with_grad = grad is not None
    target, mask, var = training_targets(
        y, valid, noise, grad=grad, grad_valid=grad_valid, grad_noise=grad_noise, mean=mean
    )
    x_used = jnp.where(valid[:, None], x, 0)  # padding rows may hold anything, even NaN
    bad = jnp.any(valid & ~jnp.all(jnp.isfinite(x), axis=1)) | jnp.any(
        mask & ~(jnp.isfinite(target) & jnp.isfinite(var))
    )
    x_used = eqx.error_if(x_used, bad, "gpis_jax.gp.fit: non-finite training data on a valid row")
    # a negative noise variance is not a variance: the jitter escalation would hide it
    x_used = eqx.error_if(x_used, jnp.any(mask & (var < 0)),
                          "gpis_jax.gp.fit: noise variances must be >= 0 on valid rows")

    k = covariance_matrix(kernel, x_used, with_grad=with_grad)
    matrix = _masked_matrix(k, mask, var)
    chol, eps, ok = cholesky_with_jitter(matrix, mask, jitter=jitter, max_tries=max_tries)
    chol = eqx.error_if(
        chol,
        ~ok,
        "gpis_jax.gp.fit: Cholesky failed even after jitter escalation; the kernel matrix is "
        "not positive semi-definite (check kernel parameters and noise)",
    )
    eye = jnp.eye(chol.shape[0], dtype=dtype)
    chol_inv = solve_triangular(chol, eye, lower=True)
    alpha = chol_inv.T @ (chol_inv @ target)
    return GPPosterior(
        kernel=kernel,
        x=x_used,
        mask=mask,
        chol=chol,
        chol_inv=chol_inv,
        alpha=jnp.where(mask, alpha, 0),
        mean=jnp.asarray(mean, dtype),
        jitter=eps,
        with_grad=with_grad,
    )


# --------------------------------------------------------------------------------------------
# Predictions at one query point (vmap over queries).


def _cross_value(posterior: GPPosterior, xq: Array) -> Array:
    """`k* = cov(f(xq), training vector)`, masked: shape `(M,)`."""
    if posterior.with_grad:
        # value_grad(x_i, xq) = (k, ∂k/∂x1)(x_i, xq) = cov((f, ∇f)(x_i), f(xq)).
        ks = jax.vmap(posterior.kernel.value_grad, (0, None))(posterior.x, xq).reshape(-1)
    else:
        ks = jax.vmap(posterior.kernel.evaluate, (None, 0))(xq, posterior.x)
    return jnp.where(posterior.mask, ks, 0)


def _cross_joint(posterior: GPPosterior, xq: Array) -> Array:
    """`[k*, ∂k*/∂x]ᵀ = cov((f, ∇f)(xq), training vector)`, masked: shape `(d+1, M)`."""
    if posterior.with_grad:
        blocks = jax.vmap(posterior.kernel.joint, (None, 0))(xq, posterior.x)  # (N, d+1, d+1)
        ks = blocks.transpose(1, 0, 2).reshape(blocks.shape[1], -1)
    else:
        ks = jax.vmap(posterior.kernel.value_grad, (None, 0))(xq, posterior.x).T  # (d+1, N)
    return jnp.where(posterior.mask[None, :], ks, 0)


def _check_query(posterior: GPPosterior, xq: Array) -> Array:
    xq = jnp.asarray(xq, posterior.x.dtype)
    if xq.shape != posterior.x.shape[1:]:
        raise ValueError(
            f"predict takes one query point of shape {posterior.x.shape[1:]}, got {xq.shape}; "
            "vmap it (or use predict_batch) for many"
        )
    return xq


def predict(posterior: GPPosterior, xq: Float[ArrayLike, " d"]) -> Prediction:
    """Posterior mean, variance and their gradients at one query point `xq` (module docstring).

    **Returns:** `Prediction(mean, var, grad_mean (d,), grad_var (d,))`.
    """
    xq = _check_query(posterior, xq)
    ks = _cross_joint(posterior, xq)
    mean_and_grad = ks @ posterior.alpha
    v = posterior.chol_inv @ ks[0]
    prior = posterior.kernel.value_grad(xq, xq)
    var = jnp.maximum(prior[0] - v @ v, 0)
    # ∇ₓ k(x, x) = (∂₁k + ∂₂k)(x, x) = 2 ∂₁k(x, x) by symmetry (0 for stationary kernels).
    grad_var = 2 * prior[1:] - 2 * ks[1:] @ (posterior.chol_inv.T @ v)
    return Prediction(posterior.mean + mean_and_grad[0], var, mean_and_grad[1:], grad_var)


def predict_mean_var(posterior: GPPosterior, xq: Float[ArrayLike, " d"]) -> tuple[Array, Array]:
    """`(mean, var)` at one query point: one matrix-vector product with `L⁻¹`."""
    xq = _check_query(posterior, xq)
    ks = _cross_value(posterior, xq)
    v = posterior.chol_inv @ ks
    var = jnp.maximum(posterior.kernel.evaluate(xq, xq) - v @ v, 0)
    return posterior.mean + ks @ posterior.alpha, var


def predict_mean(posterior: GPPosterior, xq: Float[ArrayLike, " d"]) -> Float[Array, ""]:
    """The posterior mean at one query point (no variance: a dot product only)."""
    xq = _check_query(posterior, xq)
    return posterior.mean + _cross_value(posterior, xq) @ posterior.alpha


@eqx.filter_jit
def predict_batch(posterior: GPPosterior, xq: Float[ArrayLike, "Q d"]) -> Prediction:
    """`predict` vmapped over query points `(Q, d)`: every field gains a leading `Q` axis."""
    return jax.vmap(predict, (None, 0))(posterior, jnp.asarray(xq, posterior.x.dtype))
