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


def _map():
    from gpis_jax import ClassicField, create_map

    return create_map([0, 0, 0], [1, 1, 1], kernel=Matern32(0.05), field=ClassicField(),
                      max_points=512, max_clusters=16, cluster_points=32)


def _cm(**kw):
    from gpis_jax import ClassicField, create_map

    args = dict(lower=[0, 0, 0], upper=[1, 1, 1], kernel=Matern32(0.05), field=ClassicField())
    args.update(kw)
    return create_map(**args)


K = np.array([[2.0, 0, 2], [0, 2, 2], [0, 0, 1]])
MORE = [
    ("Constant < 0", lambda: __import__("gpis_jax").Constant(-1.0), ValueError, "Constant.value"),
    ("fit of 1-D inputs", lambda: fit(Matern32(0.3), np.zeros(3), np.ones(3), 1e-4),
     ValueError, "shape (N, d)"),
    ("fit y of another length", lambda: fit(Matern32(0.3), X, np.ones(9), 1e-4),
     ValueError, "y must have shape (8,)"),
    ("fit_log lam < 0", lambda: __import__("gpis_jax").fit_log(Matern32(0.05), np.eye(3), 1e-4,
                                                               lam=-1.0),
     ValueError, "lam must be finite and > 0"),
    ("map upper < lower", lambda: _cm(upper=[-1, 1, 1]), ValueError, "lower < upper"),
    ("map lower NaN", lambda: _cm(lower=[np.nan, 0, 0]), ValueError, "lower < upper"),
    ("map cell 0", lambda: _cm(cell=0.0), ValueError, "cell > 0"),
    ("map cell NaN", lambda: _cm(cell=float("nan")), ValueError, "cell > 0"),
    ("map odd leaf", lambda: _cm(leaf_per_cell=3), ValueError, "even leaf_per_cell"),
    ("query of 2-D points", lambda: __import__("gpis_jax").query_map(_map(), np.zeros((4, 2))),
     ValueError, "shape (Q, 3)"),
    ("grid of 0 samples", lambda: __import__("gpis_jax").grid_points([0, 0, 0], [1, 1, 1],
                                                                     (0, 2, 2)),
     ValueError, "at least 2 samples"),
    ("grid upper < lower", lambda: __import__("gpis_jax").grid_points([0, 0, 0], [-1, 1, 1],
                                                                      (2, 2, 2)),
     ValueError, "upper > lower"),
    ("marching cubes of NaN", lambda: __import__("gpis_jax").marching_cubes(
        np.full((4, 4, 4), np.nan), [0, 0, 0], [1, 1, 1]), ValueError, "non-finite"),
    ("predict at a point of the wrong size", lambda: __import__("gpis_jax").predict(
        fit(Matern32(0.3), X, Y, 1e-4), np.zeros(3)), ValueError, "one query point of shape"),
    ("integrate a scaled pose", lambda: __import__("gpis_jax").integrate(
        _map(), np.ones((4, 4)), K, np.diag([3.0, 3, 3, 1])), ValueError, "not a rigid"),
    ("integrate fx = 0", lambda: __import__("gpis_jax").integrate(
        _map(), np.ones((4, 4)), K * [[0], [1], [1]], np.eye(4)), ValueError, "fx, fy > 0"),
]


@pytest.mark.parametrize("call, kind, text", [c[1:] for c in MORE], ids=[c[0] for c in MORE])
def test_more_bad_input_raises_a_clear_error(call, kind, text):
    with pytest.raises(kind) as err:
        call()
    assert text in str(err.value)


def test_queries_that_are_not_finite_are_flagged():
    import jax.numpy as jnp

    from gpis_jax import nearest_surface, query_map

    m = _map()
    near = nearest_surface(m, jnp.asarray([[np.nan, 0.5, 0.5], [0.5, 0.5, 0.5]]))
    assert np.isinf(float(near.distance[0])) and int(near.index[0]) == -1
    sample = query_map(m, jnp.full((2, 3), np.nan))
    assert np.asarray(sample.clusters).tolist() == [0, 0]  # the prior, flagged by `clusters`
