"""Covariance kernels with closed-form value/gradient covariance blocks.

A kernel `k(x1, x2)` is the covariance of a scalar random field, `cov(f(x1), f(x2))`. Gaussian
process implicit surfaces (GPIS) observe both values and gradients (surface normals), so every
kernel here also gives the joint covariance of `z(x) = (f(x), ∇f(x))` at two points,

    joint(x1, x2) = [[ k,        ∂k/∂x2ᵀ         ],
                     [ ∂k/∂x1,   ∂²k/∂x1 ∂x2ᵀ    ]]          shape (d+1, d+1),

entry `[i, j] = cov(z_i(x1), z_j(x2))`. For the isotropic stationary kernels `k = φ(r)`,
`r = |δ|`, `δ = x1 - x2`, write `ψ(r) = φ'(r)/r` and `ω(r) = r ψ'(r)`; then

    ∂k/∂x1 = ψ δ,   ∂k/∂x2 = -ψ δ,   ∂²k/∂x1∂x2ᵀ = -ψ I - ω u uᵀ,   u = δ / r.

Each kernel implements `φ`, `ψ` and `ω` in closed form, all finite at `r = 0` (where `ω = 0`
and `u` is defined as 0). Differentiating `φ(|x1 - x2|)` by autodiff instead gives NaN at
`x1 == x2` (the derivative of the norm at 0; tinygp issue #115, GPJax issue #508).

The kernels are `equinox.Module`s whose parameters are traced arrays (learnable, see
`gpis_jax.hyperparameters`); `+` and `*` compose them (`Sum`, `Product`; a number becomes a
`Constant`). Methods take single points (shape `(d,)`); callers vmap. Parameters are cast to the
dtype of the points, so a float32 map stays float32 under `jax_enable_x64`.

- `Matern32`: `φ = σ² (1 + a r) e^{-a r}`, `a = √3/ℓ` (GPisMap's map kernel);
- `Matern52`: `φ = σ² (1 + b r + b² r²/3) e^{-b r}`, `b = √5/ℓ`;
- `SquaredExp`: `φ = σ² exp(-r²/(2ℓ²))`;
- `ThinPlate`: `φ = σ² (2r³ - 3R r² + R³)/R³` for `r ≤ R`, 0 beyond (Williams & Fitzgibbon,
  2006); positive definite when `R` is at least the largest distance between points that
  interact, so choose `R` no smaller than the diameter of a cluster's training box.
"""

from __future__ import annotations

import abc
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from checks import check_options

__all__ = [
    "Constant",
    "Kernel",
    "Matern32",
    "Matern52",
    "Product",
    "SquaredExp",
    "Stationary",
    "Sum",
    "ThinPlate",
]


def _as_param(value: ArrayLike) -> Array:
    """A kernel parameter as an inexact scalar array (float64 under x64, else float32)."""
    value = jnp.asarray(value)
    if not jnp.issubdtype(value.dtype, jnp.inexact):
        value = value.astype(float)
    if value.shape != ():
        raise ValueError(f"kernel parameters are scalars, got shape {value.shape}")
    return value


def _radius_and_direction(delta: Float[Array, " d"]) -> tuple[Array, Array]:
    """`r = |δ|` and `u = δ/r` (0 at `δ = 0`), with finite derivatives everywhere.

    The double `where` keeps `sqrt` and the division away from 0 in the backward pass.
    """
    r2 = jnp.sum(delta * delta)
    nonzero = r2 > 0
    r = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, r2, 1)), 0)
    u = delta / jnp.where(nonzero, r, 1)
    return r, u


class Kernel(eqx.Module):
    """Base class: a covariance function of two points, with its gradient blocks.

    Subclasses implement `evaluate` and `joint`; `value_grad` has a default from `joint`.
    """

    @abc.abstractmethod
    def evaluate(self, x1: Float[Array, " d"], x2: Float[Array, " d"]) -> Float[Array, ""]:
        """`k(x1, x2)`, the covariance of `f(x1)` and `f(x2)`."""

    @abc.abstractmethod
    def joint(self, x1: Float[Array, " d"], x2: Float[Array, " d"]) -> Float[Array, "d+1 d+1"]:
        """The covariance of `(f(x1), ∇f(x1))` with `(f(x2), ∇f(x2))` (module docstring)."""

    def value_grad(self, x1: Float[Array, " d"], x2: Float[Array, " d"]) -> Float[Array, " d+1"]:
        """`(k, ∂k/∂x1)`: the covariance of `(f(x1), ∇f(x1))` with `f(x2)`."""
        return self.joint(x1, x2)[:, 0]

    def __call__(self, x1: Float[Array, " d"], x2: Float[Array, " d"]) -> Float[Array, ""]:
        return self.evaluate(x1, x2)

    def __add__(self, other: Kernel | ArrayLike) -> Sum:
        return Sum(self, _as_kernel(other))

    def __radd__(self, other: Kernel | ArrayLike) -> Sum:
        return Sum(_as_kernel(other), self)

    def __mul__(self, other: Kernel | ArrayLike) -> Product:
        return Product(self, _as_kernel(other))

    def __rmul__(self, other: Kernel | ArrayLike) -> Product:
        return Product(_as_kernel(other), self)


def _as_kernel(other: Kernel | ArrayLike) -> Kernel:
    return other if isinstance(other, Kernel) else Constant(other)


class Constant(Kernel):
    """`k(x1, x2) = c`: a constant offset (a random bias); its gradient blocks are zero."""

    value: Float[Array, ""]

    def __init__(self, value: ArrayLike = 1.0):
        self.value = _as_param(value)

    def __check_init__(self):
        check_options("Constant", value=(self.value, lambda v: np.isfinite(v) & (v >= 0),
                                         "finite and >= 0 (a variance)"))

    def evaluate(self, x1, x2):
        return self.value.astype(x1.dtype)

    def value_grad(self, x1, x2):
        return jnp.zeros(x1.shape[0] + 1, x1.dtype).at[0].set(self.value.astype(x1.dtype))

    def joint(self, x1, x2):
        d = x1.shape[0]
        return jnp.zeros((d + 1, d + 1), x1.dtype).at[0, 0].set(self.value.astype(x1.dtype))


class Sum(Kernel):
    """`k = k1 + k2`; every block is the sum of the two kernels' blocks."""

    k1: Kernel
    k2: Kernel

    def evaluate(self, x1, x2):
        return self.k1.evaluate(x1, x2) + self.k2.evaluate(x1, x2)

    def value_grad(self, x1, x2):
        return self.k1.value_grad(x1, x2) + self.k2.value_grad(x1, x2)

    def joint(self, x1, x2):
        return self.k1.joint(x1, x2) + self.k2.joint(x1, x2)


class Product(Kernel):
    """`k = k1 k2`; blocks by the product rule.

    With `a = k`, `l = ∂k/∂x1`, `t = ∂k/∂x2` and `H = ∂²k/∂x1∂x2ᵀ` of each factor:
    `∂(k1k2)/∂x1 = a1 l2 + a2 l1` and `∂²(k1k2)/∂x1∂x2ᵀ = a1 H2 + a2 H1 + l1 t2ᵀ + l2 t1ᵀ`.
    """

    k1: Kernel
    k2: Kernel

    def evaluate(self, x1, x2):
        return self.k1.evaluate(x1, x2) * self.k2.evaluate(x1, x2)

    def value_grad(self, x1, x2):
        g1 = self.k1.value_grad(x1, x2)
        g2 = self.k2.value_grad(x1, x2)
        return jnp.concatenate([g1[:1] * g2[:1], g1[0] * g2[1:] + g2[0] * g1[1:]])

    def joint(self, x1, x2):
        j1 = self.k1.joint(x1, x2)
        j2 = self.k2.joint(x1, x2)
        a1, a2 = j1[0, 0], j2[0, 0]
        out = a1 * j2 + a2 * j1
        cross = jnp.outer(j1[1:, 0], j2[0, 1:]) + jnp.outer(j2[1:, 0], j1[0, 1:])
        return out.at[0, 0].set(a1 * a2).at[1:, 1:].add(cross)


class Stationary(Kernel):
    """An isotropic stationary kernel `k = φ(|x1 - x2|)`, given by its radial profile.

    **Fields:** `scale` (the length scale ℓ) and `variance` (σ² = k(x, x)), traced scalars.
    """

    scale: Float[Array, ""]
    variance: Float[Array, ""]

    def __init__(self, scale: ArrayLike = 1.0, variance: ArrayLike = 1.0):
        self.scale = _as_param(scale)
        self.variance = _as_param(variance)

    def __check_init__(self):
        # a negative scale or variance is no covariance, and `fit`'s jitter escalation would
        # hide it (traced parameters, as hyperparameter fitting makes them, are not checked)
        rule = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        check_options(type(self).__name__, scale=(self.scale, *rule),
                      variance=(self.variance, *rule))

    @abc.abstractmethod
    def profile(self, r: Float[Array, ""]) -> tuple[Array, Array, Array]:
        """`(φ(r), ψ(r), ω(r))` with `ψ = φ'/r` and `ω = r ψ'`, finite at `r = 0`."""

    def _params(self, dtype) -> tuple[Array, Array]:
        return self.scale.astype(dtype), self.variance.astype(dtype)

    def evaluate(self, x1, x2):
        r, _ = _radius_and_direction(x1 - x2)
        return self.profile(r)[0]

    def value_grad(self, x1, x2):
        delta = x1 - x2
        r, _ = _radius_and_direction(delta)
        phi, psi, _ = self.profile(r)
        return jnp.concatenate([phi[None], psi * delta])

    def joint(self, x1, x2):
        delta = x1 - x2
        r, u = _radius_and_direction(delta)
        phi, psi, omega = self.profile(r)
        d = delta.shape[0]
        hess = -psi * jnp.eye(d, dtype=delta.dtype) - omega * jnp.outer(u, u)
        top = jnp.concatenate([phi[None], -psi * delta])
        left = psi * delta
        return jnp.concatenate([top[None, :], jnp.concatenate([left[:, None], hess], 1)], 0)


class Matern32(Stationary):
    """Matérn ν = 3/2: `φ = σ² (1 + a r) e^{-a r}`, `a = √3/ℓ`.

    `ψ = -σ² a² e^{-a r}`, `ω = σ² a³ r e^{-a r}`. Once mean-square differentiable: the
    gradient field exists but is rough (`ω ∝ r`, not `r²`).
    """

    def profile(self, r):
        scale, variance = self._params(r.dtype)
        a = math.sqrt(3.0) / scale
        e = variance * jnp.exp(-a * r)
        return (1 + a * r) * e, -(a * a) * e, a**3 * r * e


class Matern52(Stationary):
    """Matérn ν = 5/2: `φ = σ² (1 + b r + b² r²/3) e^{-b r}`, `b = √5/ℓ`.

    `ψ = -σ² b² (1 + b r) e^{-b r} / 3`, `ω = σ² b⁴ r² e^{-b r} / 3`.
    """

    def profile(self, r):
        scale, variance = self._params(r.dtype)
        b = math.sqrt(5.0) / scale
        br = b * r
        e = variance * jnp.exp(-br)
        return (1 + br + br * br / 3) * e, -(b * b) * (1 + br) * e / 3, b**2 * br * br * e / 3


class SquaredExp(Stationary):
    """Squared exponential: `φ = σ² exp(-r²/(2ℓ²))`, `ψ = -φ/ℓ²`, `ω = φ r²/ℓ⁴`."""

    def profile(self, r):
        scale, variance = self._params(r.dtype)
        inv2 = 1 / (scale * scale)
        phi = variance * jnp.exp(-0.5 * r * r * inv2)
        return phi, -phi * inv2, phi * r * r * inv2 * inv2


class ThinPlate(Stationary):
    """Thin-plate covariance of Williams & Fitzgibbon (2006), cut off at radius `R`.

    `φ = σ² (2r³ - 3R r² + R³)/R³` for `r ≤ R` and 0 beyond (`φ` and `φ'` vanish at `R`, so the
    cut-off keeps value and gradient covariances continuous; the gradient-gradient block jumps
    there, as `φ''(R) = 6σ²/R² ≠ 0`); `ψ = 6σ²(r - R)/R³`, `ω = 6σ² r/R³`. Positive definite
    on sets whose diameter is at most `R`, where the cut-off is never reached. The `scale`
    field holds `R`.
    """

    def __init__(self, radius: ArrayLike = 1.0, variance: ArrayLike = 1.0):
        super().__init__(radius, variance)

    @property
    def radius(self) -> Array:
        return self.scale

    def profile(self, r):
        big_r, variance = self._params(r.dtype)
        inside = r < big_r
        rc = jnp.minimum(r, big_r)
        c = variance / big_r**3
        phi = c * (2 * rc**3 - 3 * big_r * rc * rc + big_r**3)
        psi = 6 * c * (rc - big_r)
        omega = jnp.where(inside, 6 * c * rc, 0)
        return phi, psi, omega
