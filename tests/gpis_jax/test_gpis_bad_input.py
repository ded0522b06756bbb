"""Bad input to the GP: kernels and noise that are no covariance, and NaN data, are refused by
`fit` and `fit_hyperparameters` alike (the jitter escalation used to hide them)."""

from __future__ import annotations

import equinox as eqx
import numpy as np
import pytest

from gpis_jax import Matern32, Matern52, SquaredExp, ThinPlate, fit, fit_hyperparameters

X = np.linspace(0, 1, 8)[:, None]
Y = np.ones(8)

KERNELS = [
    ("Matern32 scale < 0", lambda: Matern32(scale=-1.0), "Matern32.scale must be finite and > 0"),
    ("Matern32 variance < 0", lambda: Matern32(variance=-1.0), "Matern32.variance"),
    ("Matern52 scale 0", lambda: Matern52(scale=0.0), "Matern52.scale"),
    ("SquaredExp scale NaN", lambda: SquaredExp(scale=np.nan), "SquaredExp.scale"),
    ("SquaredExp variance inf", lambda: SquaredExp(variance=np.inf), "SquaredExp.variance"),
    ("ThinPlate radius < 0", lambda: ThinPlate(radius=-0.5), "ThinPlate.scale"),
]


@pytest.mark.parametrize("make, text", [k[1:] for k in KERNELS], ids=[k[0] for k in KERNELS])
def test_a_kernel_that_is_no_covariance_is_refused(make, text):
    with pytest.raises(ValueError) as err:
        make()
    assert text in str(err.value)


def test_negative_noise_is_refused_not_hidden_by_jitter():
    with pytest.raises(eqx.EquinoxRuntimeError, match="noise variances must be >= 0"):
        fit(Matern32(0.3), X, Y, -1.0)
    noise = np.full(8, 1e-4)
    noise[3] = -1e-3
    with pytest.raises(eqx.EquinoxRuntimeError, match="noise variances must be >= 0"):
        fit(Matern32(0.3), X, Y, noise)
    # on a padding row it does not matter
    valid = np.ones(8, bool)
    valid[3] = False
    post = fit(Matern32(0.3), X, Y, noise, valid)
    assert np.all(np.isfinite(np.asarray(post.alpha)))


@pytest.mark.parametrize("bad", ["y NaN", "x NaN", "noise < 0", "noise NaN"])
def test_fit_hyperparameters_refuses_what_fit_refuses(bad):
    x, y, noise = X.copy(), Y.copy(), np.full(8, 1e-4)
    if bad == "y NaN":
        y[2] = np.nan
    elif bad == "x NaN":
        x[2, 0] = np.nan
    elif bad == "noise < 0":
        noise[2] = -1.0
    else:
        noise[2] = np.nan
    with pytest.raises(ValueError, match="fit_hyperparameters"):
        fit_hyperparameters(Matern32(0.3), x, y, noise)
    if bad.startswith(("y", "x")):  # and fit, the same data
        with pytest.raises(eqx.EquinoxRuntimeError, match="non-finite"):
            fit(Matern32(0.3), x, y, noise)
