"""Blocked GP predictions for the map's cluster pool (private numerics of `gpis_jax.map`).

A cluster's fitted GP is reduced to what predictions need: its training inputs, `α = K⁻¹(y-m)`
and `K⁻¹` itself (with the rows and columns of unused entries zeroed, so cross-covariances need
no mask), plus `K⁻¹ N` for log-GPIS's normal field. A block of `B` queries against one cluster
is then a few matrix products: with `k_f = cov(f(x), y)` `(B, M)` and `k_g = cov(∇f(x), y)`
`(B, d, M)`,

    μ = m + k_f α,   ∇μ = k_g α,   u = k_f K⁻¹,   σ² = k(x, x) - Σ u ∘ k_f,
    ∇σ² = ∇ₓk(x, x) - 2 k_g uᵀ,

the formulas of `gpis_jax.gp.predict` (which these equal, see the tests) with `K⁻¹` formed once
per fit instead of two products with `L⁻¹` per query. For stationary kernels the covariance
blocks of all query/training pairs come from the kernel's radial profile in one vectorised pass.

**Choosing clusters cheaply.** With gradient observations `n = M (d+1)`, and the variance's
product `k_f K⁻¹` costs `B n²`. The map picks the clusters a query blends by the variance of the
*value observations alone*, `σ_f² = k(x, x) - φᵀ K_ff⁻¹ φ` with `φ = cov(f(x), f(X))` `(B, M)`
and `K_ff` the value entries' block of the same noisy `K` (`value_variance`): `(d+1)²` times
cheaper, and never below the full posterior variance (conditioning on the gradients as well can
only lower it). Without gradient observations it is the posterior variance itself.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from gpis_jax.gp import GPPosterior
from gpis_jax.kernels import Kernel, Stationary


class ClusterGP(eqx.Module):
    """One cluster's GP, as predictions need it (a leading pool axis on every array field).

    `x` `float[M, d]`, `alpha` `float[n]`, `k_inv` `float[n, n]`, `mean` `float[]`,
    `normal_weights` `float[n, d]` or None; `n = M (d+1)` with gradient observations, else `M`;
    `value_k_inv` `float[M, M]`: `K_ff⁻¹` of the value entries alone (module docstring; unused
    entries zeroed), or None without gradient observations (then `k_inv` is it).
    """

    x: Float[Array, "M d"]
    alpha: Float[Array, " n"]
    k_inv: Float[Array, "n n"]
    mean: Float[Array, ""]
    normal_weights: Float[Array, "n d"] | None
    value_k_inv: Float[Array, "M M"] | None
    with_grad: bool = eqx.field(static=True)


class BlockPrediction(NamedTuple):
    mean: Float[Array, " B"]
    var: Float[Array, " B"]
    grad_mean: Float[Array, "B d"]
    grad_var: Float[Array, "B d"]
    normal: Float[Array, "B d"] | None


def from_posterior(post: GPPosterior, normal_weights: Array | None = None) -> ClusterGP:
    """The prediction data of one fitted posterior (`K⁻¹ = L⁻ᵀ L⁻¹`, unused entries zeroed;
    `K_ff = L_f L_fᵀ` from the value rows `L_f` of `L`, inverted by its own Cholesky factor)."""
    k_inv = post.chol_inv.T @ post.chol_inv
    both = post.mask[:, None] & post.mask[None, :]
    value_k_inv = None
    if post.with_grad:
        rows = post.x.shape[1] + 1  # the value entry of each point leads its (f, ∇f) group
        chol_f = post.chol[::rows]
        use = post.mask[::rows]
        pair = use[:, None] & use[None, :]
        k_ff = jnp.where(pair, chol_f @ chol_f.T, jnp.eye(use.shape[0], dtype=k_inv.dtype))
        inv_f = jax.scipy.linalg.cho_solve(
            (jnp.linalg.cholesky(k_ff), True), jnp.eye(use.shape[0], dtype=k_inv.dtype)
        )
        value_k_inv = jnp.where(pair, inv_f, 0)
    return ClusterGP(
        x=post.x,
        alpha=post.alpha,
        k_inv=jnp.where(both, k_inv, 0),
        mean=post.mean,
        normal_weights=normal_weights,
        value_k_inv=value_k_inv,
        with_grad=post.with_grad,
    )


def cross_covariances(
    kernel: Kernel, xq: Float[Array, "B d"], x: Float[Array, "M d"], with_grad: bool
) -> tuple[Float[Array, "B n"], Float[Array, "B d n"]]:
    """`k_f = cov(f(xq), y)` `(B, n)` and `k_g = cov(∇f(xq), y)` `(B, d, n)` for a training
    vector `y` laid out as `gpis_jax.gp` lays it (interleaved `(f, ∇f)` per point, or values).

    For stationary kernels, from the radial profile without forming `(d+1)²` blocks:
    `cov(f(xq), (f, ∇f)(x)) = (φ, -ψ δ)` and `cov(∂ₐf(xq), (f, ∇f)(x)) = (ψ δₐ, -ψ eₐ - ω uₐ u)`
    with `δ = xq - x` (`gpis_jax.kernels`).
    """
    b, d = xq.shape
    if not isinstance(kernel, Stationary):
        blocks = cross_blocks(kernel, xq, x)
        if with_grad:
            return (blocks[:, :, 0, :].reshape(b, -1),
                    blocks[:, :, 1:, :].transpose(0, 2, 1, 3).reshape(b, d, -1))
        return blocks[:, :, 0, 0], blocks[:, :, 1:, 0].transpose(0, 2, 1)
    delta = xq[:, None, :] - x[None, :, :]  # (B, M, d)
    r2 = jnp.sum(delta * delta, -1)
    nonzero = r2 > 0
    r = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, r2, 1)), 0)
    phi, psi, omega = kernel.profile(r)  # (B, M)
    grad_f = psi[..., None] * delta  # cov(∇f(xq), f(x)): (B, M, d)
    if not with_grad:
        return phi, grad_f.transpose(0, 2, 1)
    kf = jnp.concatenate([phi[..., None], -grad_f], -1).reshape(b, -1)
    u = delta / jnp.where(nonzero, r, 1)[..., None]
    eye = jnp.eye(d, dtype=x.dtype)[None, None]
    hess = -psi[..., None, None] * eye - (omega[..., None] * u)[..., :, None] * u[..., None, :]
    kg = jnp.concatenate([grad_f[..., :, None], hess], -1)  # (B, M, d, d+1)
    return kf, kg.transpose(0, 2, 1, 3).reshape(b, d, -1)


def cross_blocks(kernel: Kernel, xq: Float[Array, "B d"], x: Float[Array, "M d"]) -> Array:
    """`kernel.joint(xq[b], x[i])` for all pairs: `(B, M, d+1, d+1)`."""
    if isinstance(kernel, Stationary):
        delta = xq[:, None, :] - x[None, :, :]
        r2 = jnp.sum(delta * delta, -1)
        nonzero = r2 > 0
        r = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, r2, 1)), 0)
        u = delta / jnp.where(nonzero, r, 1)[..., None]
        phi, psi, omega = kernel.profile(r)
        d = x.shape[1]
        eye = jnp.eye(d, dtype=x.dtype)[None, None]
        hess = -psi[..., None, None] * eye - omega[..., None, None] * (
            u[..., :, None] * u[..., None, :]
        )
        top = jnp.concatenate([phi[..., None], -psi[..., None] * delta], -1)
        left = psi[..., None] * delta
        bottom = jnp.concatenate([left[..., :, None], hess], -1)
        return jnp.concatenate([top[..., None, :], bottom], -2)
    return jax.vmap(jax.vmap(kernel.joint, (None, 0)), (0, None))(xq, x)


def prior_at(kernel: Kernel, xq: Float[Array, "B d"]) -> Float[Array, "B d+1"]:
    """`(k(x, x), ∇ₓk(x, x) / 2)` per query (`∂₁k(x, x)`; 0 gradient for stationary kernels)."""
    return jax.vmap(lambda p: kernel.value_grad(p, p))(xq)


def predict_block(
    kernel: Kernel, c: ClusterGP, xq: Float[Array, "B d"], prior: Array | None = None
) -> BlockPrediction:
    """One cluster's posterior at a block of queries (module docstring); `prior` is
    `prior_at(kernel, xq)` when the caller shares it between clusters."""
    kf, kg = cross_covariances(kernel, xq, c.x, c.with_grad)
    mean = c.mean + kf @ c.alpha
    grad_mean = kg @ c.alpha
    u = kf @ c.k_inv
    prior = prior_at(kernel, xq) if prior is None else prior
    var = jnp.maximum(prior[:, 0] - jnp.sum(u * kf, -1), 0)
    grad_var = 2 * prior[:, 1:] - 2 * jnp.einsum("bdn,bn->bd", kg, u)
    normal = None if c.normal_weights is None else kf @ c.normal_weights
    return BlockPrediction(mean, var, grad_mean, grad_var, normal)


def value_variance(
    kernel: Kernel, c: ClusterGP, xq: Float[Array, "B d"], prior_var: Float[Array, " B"]
) -> Float[Array, " B"]:
    """`σ_f² = k(x, x) - φᵀ K_ff⁻¹ φ`: one cluster's posterior variance given its value
    observations alone (module docstring), the cheap score by which the map picks the clusters
    a query blends; `prior_var` is `k(x, x)` per query."""
    phi, _ = cross_covariances(kernel, xq, c.x, False)
    k_inv = c.value_k_inv if c.with_grad else c.k_inv
    return jnp.maximum(prior_var - jnp.sum((phi @ k_inv) * phi, -1), 0)
