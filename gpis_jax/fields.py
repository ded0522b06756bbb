"""Gaussian process implicit surface (GPIS) fields: the classic GPisMap form and log-GPIS.

Both fields are fitted on oriented surface points `(p_i, n_i)` (outward unit normals) with a
fixed capacity and a validity mask, as `gpis_jax.gp.fit`, and queried one point at a time
(vmap over queries, or `query_batch`). A query returns a `FieldSample`: signed and unsigned
distance, the distance gradient, the outward unit normal and variances.

**Classic (GPisMap, Lee et al. 2019).** A GP `f` with constant prior mean `b` (the *bias*,
GPisMap3's `FBIAS = 0.2`), value observations `f(p_i) = 0` and gradient observations
`∇f(p_i) = n_i`. Equivalently, as GPisMap writes it, a zero-mean GP `g = f - b` observed at
`g(p_i) = -b`. The field is read directly as a signed distance, `d(x) = μ(x)`, with
`∇d = ∇μ` and normal `∇μ/|∇μ|`: `d` is zero on the surface, has unit slope across it (the
gradient observations) and returns to `b` (free space) away from the data. It is therefore
metric only within a fraction of the kernel length scale of the surface. `variance` and
`distance_variance` are both the posterior variance `σ²(x)` of `f`.

**Log-GPIS (Wu et al., RA-L 2021).** A zero-mean GP `o` (an "occupancy") with value
observations `o(p_i) = 1` and no gradients. Away from the data the posterior mean decays like
the kernel, `μ ∝ e^{-λ r}`, so a logarithm turns it into a distance:

    |d|(x) = -ln(μ(x)) / λ,    ∇|d| = -∇μ / (λ μ),

with `λ = √(2ν)/ℓ`, the decay rate of the Matérn-ν kernel's exponential (`√3/ℓ` for
`Matern32`, `√5/ℓ` for `Matern52`; pass `lam` for other kernels). `μ` is clamped to
`[exp(-λ d_max), 1]`: the distance is clamped to `[0, d_max]` (`max_distance`, default
`50/λ`) with zero gradient where a clamp is active, so it is never NaN. The distance is
unsigned; with `normals`, its sign is that of `⟨∇|d|, n̄(x)⟩`, where `n̄(x) = k*ᵀ K⁻¹ N` is the
normal field regressed by the same GP (outside an object, the distance grows along the
outward normal; inside, against it); without normals the signed distance equals the unsigned
one. The outward normal is `sign · ∇|d| / |∇|d||`. `variance` is `σ²(x)` of `o`, and
`distance_variance` is its first-order propagation through the logarithm, `σ² / (λ μ)²`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from checks import check_positive
from gpis_jax import gp
from gpis_jax.gp import GPPosterior
from gpis_jax.kernels import Kernel, Matern32, Matern52

__all__ = [
    "ClassicGPIS",
    "FieldSample",
    "LogGPIS",
    "fit_classic",
    "fit_log",
    "log_gpis_lambda",
    "query",
    "query_batch",
]

GPISMAP_BIAS = 0.2  # GPisMap3's FBIAS, the prior mean of the classic field (m)


class FieldSample(NamedTuple):
    """A GPIS field at one query point (fields gain a leading axis under vmap).

    - `distance`: signed distance estimate (positive outside / in free space).
    - `unsigned`: `|distance|`.
    - `gradient`: `(d,)`, the gradient of the signed distance.
    - `normal`: `(d,)`, the outward unit normal (0 where the gradient vanishes).
    - `variance`: the GP posterior variance of the underlying field.
    - `distance_variance`: the variance of `distance` (equal to `variance` for the classic
        field; propagated through the logarithm for log-GPIS).
    """

    distance: Float[Array, ""]
    unsigned: Float[Array, ""]
    gradient: Float[Array, " d"]
    normal: Float[Array, " d"]
    variance: Float[Array, ""]
    distance_variance: Float[Array, ""]


class ClassicGPIS(eqx.Module):
    """The classic GPIS field (module docstring): `d = μ` of a GP with prior mean `bias`.

    **Fields:** `posterior`, the GP on values 0 and normals at the surface points.
    """

    posterior: GPPosterior

    @property
    def bias(self) -> Float[Array, ""]:
        return self.posterior.mean

    def __call__(self, x: Float[ArrayLike, " d"]) -> FieldSample:
        return query(self, x)


class LogGPIS(eqx.Module):
    """The log-GPIS field (module docstring): `|d| = -ln(μ)/λ` of a GP on values 1.

    **Fields:** `posterior` (the occupancy GP), `lam` (λ), `max_distance` (`d_max`),
    `normal_weights` (`K⁻¹ N`, `float[N, d]`, or None without normals: unsigned only).
    """

    posterior: GPPosterior
    lam: Float[Array, ""]
    max_distance: Float[Array, ""]
    normal_weights: Float[Array, "N d"] | None

    def __call__(self, x: Float[ArrayLike, " d"]) -> FieldSample:
        return query(self, x)


def log_gpis_lambda(kernel: Kernel) -> Float[Array, ""]:
    """`λ = √(2ν)/ℓ` of a Matérn kernel: the rate of its exponential decay."""
    if isinstance(kernel, Matern32):
        return math.sqrt(3.0) / kernel.scale
    if isinstance(kernel, Matern52):
        return math.sqrt(5.0) / kernel.scale
    raise TypeError(
        f"no default log-GPIS λ for {type(kernel).__name__}: pass lam= (the decay rate of "
        "the kernel's tail, k(r) ~ e^(-λ r))"
    )


def _unit(v: Array) -> Array:
    """`v/|v|`, 0 for `v = 0`, with finite derivatives (double `where`)."""
    n2 = jnp.sum(v * v)
    ok = n2 > 0
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1)), 0)


def fit_classic(
    kernel: Kernel,
    points: Float[ArrayLike, "N d"],
    normals: Float[ArrayLike, "N d"],
    noise: Float[ArrayLike, " N"],
    valid: Bool[ArrayLike, " N"] | None = None,
    *,
    normal_noise: Float[ArrayLike, " N"] | None = None,
    normal_valid: Bool[ArrayLike, " N"] | None = None,
    bias: ArrayLike = GPISMAP_BIAS,
    jitter: ArrayLike | None = None,
) -> ClassicGPIS:
    """Fit the classic GPIS on oriented surface points (module docstring).

    **Arguments:**

    - `kernel`: the map kernel (GPisMap: `Matern32`).
    - `points`, `normals`: `float[N, d]` surface points and outward unit normals.
    - `noise`: `float[N]` (or scalar) variances of the zero values; `normal_noise` of the
        normals (default: `noise`); `normal_valid` marks rows whose normal is used (GPisMap drops
        normals it does not trust).
    - `valid`: `bool[N]` rows in use; `bias`: the prior mean `b`; `jitter`: see `gp.fit`.
    """
    points = jnp.asarray(points)
    y = jnp.zeros(points.shape[:1], points.dtype if points.ndim == 2 else float)
    posterior = gp.fit(kernel, points, y, noise, valid, grad=normals, grad_noise=normal_noise,
                       grad_valid=normal_valid, mean=bias, jitter=jitter)
    return ClassicGPIS(posterior)


def fit_log(
    kernel: Kernel,
    points: Float[ArrayLike, "N d"],
    noise: Float[ArrayLike, " N"],
    valid: Bool[ArrayLike, " N"] | None = None,
    *,
    normals: Float[ArrayLike, "N d"] | None = None,
    lam: ArrayLike | None = None,
    max_distance: ArrayLike | None = None,
    jitter: ArrayLike | None = None,
) -> LogGPIS:
    """Fit log-GPIS on surface points (module docstring).

    **Arguments:**

    - `kernel`: the occupancy kernel (Matérn for the default `λ`).
    - `points`: `float[N, d]`; `noise`: `float[N]` variances of the unit values; `valid`.
    - `normals`: optional outward normals `float[N, d]`, used only for the sign.
    - `lam`: λ (default `log_gpis_lambda(kernel)`); `max_distance`: `d_max` (default `50/λ`).
    """
    points = jnp.asarray(points)
    dtype = points.dtype if jnp.issubdtype(points.dtype, jnp.floating) else jnp.result_type(float)
    points = points.astype(dtype)
    n = points.shape[0]
    posterior = gp.fit(kernel, points, jnp.ones(n, dtype), noise, valid, jitter=jitter)
    lam = check_positive(jnp.asarray(log_gpis_lambda(kernel) if lam is None else lam, dtype),
                         "fit_log: lam")
    max_distance = jnp.asarray(50 / lam if max_distance is None else max_distance, dtype)
    weights = None
    if normals is not None:
        normals = jnp.asarray(normals, dtype)
        if normals.shape != points.shape:
            raise ValueError(f"normals must have shape {points.shape}, got {normals.shape}")
        weights = _normal_weights(posterior, normals)
    return LogGPIS(posterior, lam, max_distance, weights)


@eqx.filter_jit
def _normal_weights(posterior: GPPosterior, normals: Array) -> Array:
    """`K⁻¹ N` for the regressed normal field (unused rows 0)."""
    masked = jnp.where(posterior.mask[:, None], normals, 0)
    masked = eqx.error_if(masked, ~jnp.all(jnp.isfinite(masked)),
                          "gpis_jax.fields.fit_log: non-finite normal on a valid row")
    return posterior.chol_inv.T @ (posterior.chol_inv @ masked)


def _query_classic(field: ClassicGPIS, x: Array) -> FieldSample:
    pred = gp.predict(field.posterior, x)
    return FieldSample(
        distance=pred.mean,
        unsigned=jnp.abs(pred.mean),
        gradient=pred.grad_mean,
        normal=_unit(pred.grad_mean),
        variance=pred.var,
        distance_variance=pred.var,
    )


def _query_log(field: LogGPIS, x: Array) -> FieldSample:
    post = field.posterior
    ks = gp._cross_joint(post, x)  # (d+1, N): k* and ∂k*/∂x
    mean_grad = ks @ post.alpha
    mu, grad_mu = mean_grad[0], mean_grad[1:]
    v = post.chol_inv @ ks[0]
    var = jnp.maximum(post.kernel.evaluate(x, x) - v @ v, 0)

    lam, d_max = field.lam, field.max_distance
    floor = jnp.exp(-lam * d_max)
    inside = (mu > floor) & (mu < 1)  # no clamp active: the distance has a gradient
    mu_c = jnp.clip(mu, floor, 1)
    unsigned = -jnp.log(mu_c) / lam
    grad = jnp.where(inside, -grad_mu / (lam * mu_c), 0)
    if field.normal_weights is None:
        sign = jnp.ones((), x.dtype)
    else:
        n_bar = ks[0] @ field.normal_weights
        sign = jnp.where(grad @ n_bar < 0, -1, 1).astype(x.dtype)
    return FieldSample(
        distance=sign * unsigned,
        unsigned=unsigned,
        gradient=sign * grad,
        normal=_unit(sign * grad),
        variance=var,
        distance_variance=var / (lam * mu_c) ** 2,
    )


def query(field: ClassicGPIS | LogGPIS, x: Float[ArrayLike, " d"]) -> FieldSample:
    """The field at one query point `x` (`(d,)`, the frame of the training points)."""
    if isinstance(field, ClassicGPIS):
        return _query_classic(field, gp._check_query(field.posterior, x))
    if isinstance(field, LogGPIS):
        return _query_log(field, gp._check_query(field.posterior, x))
    raise TypeError(f"not a GPIS field: {type(field).__name__}")


@eqx.filter_jit
def query_batch(field: ClassicGPIS | LogGPIS, x: Float[ArrayLike, "Q d"]) -> FieldSample:
    """`query` vmapped over `(Q, d)` points."""
    return jax.vmap(query, (None, 0))(field, jnp.asarray(x, field.posterior.x.dtype))
