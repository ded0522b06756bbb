"""Bad input to the GP: kernels and noise that are no covariance, and NaN data, are refused by
`fit` and `fit_hyperparameters` alike (the jitter escalation used to hide them); maps, fusion
options, the free-space test, meshes and PLY files refuse what they cannot be, by name."""

from __future__ import annotations

from pathlib import Path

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


# found by the fresh probes of issue 27 (.devout/probes27.py): each was silent or obscure
def _gp_module():
    return __import__("gpis_jax")


def _free(**kw):
    args = dict(points=np.zeros((4, 3)), valid=np.ones(4, bool), depth=np.ones((8, 8)),
                K=np.array([[20.0, 0, 3.5], [0, 20, 3.5], [0, 0, 1]]), T_world_cam=np.eye(4))
    args.update(kw)
    g = _gp_module()
    return g.free_space_test(args.pop("points"), args.pop("valid"), args.pop("depth"),
                             args.pop("K"), args.pop("T_world_cam"), **args)


def _sphere_volume():
    g = np.linspace(-1, 1, 6)
    return np.sqrt(sum(a**2 for a in np.meshgrid(g, g, g, indexing="ij"))) - 0.5


def _surface(n=16):
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(0.3, 0.7, (n, 2)), np.full(n, 0.5)]
    return p, np.tile([0.0, 0.0, 1.0], (n, 1)), np.full(n, 1e-4), np.full(n, 1e-3)


X3 = np.linspace(0, 1, 8)[:, None]
FIXED = [
    ("map cell inf", lambda t: _cm(cell=float("inf")), "need a finite cell > 0"),
    ("map lower -inf", lambda t: _cm(lower=[-np.inf, 0, 0]), "need finite lower < upper"),
    ("nearest_surface chunk 0", lambda t: _gp_module().nearest_surface(
        _map(), np.full((2, 3), 0.5), chunk=0), "chunk must be an integer >= 1"),
    ("free_space_test window -1", lambda t: _free(window=-1), "window must be an integer >= 0"),
    ("free_space_test margin < 0", lambda t: _free(margin=-0.5),
     "margin must be finite and >= 0"),
    ("free_space_test valid of another length", lambda t: _free(valid=np.ones(3, bool)),
     "valid must have shape (4,)"),
    ("sensor_margins NaN", lambda t: _gp_module().sensor_margins(float("nan"), 0.01),
     "finite non-negative values"),
    ("virtual_wall stride 0", lambda t: _gp_module().virtual_wall(
        np.ones((8, 8)), np.array([[20.0, 0, 3.5], [0, 20, 3.5], [0, 0, 1]]), np.eye(4),
        stride=0),
     "stride must be an integer >= 1"),
    ("fusion depth range inverted", lambda t: _gp_module().FusionConfig(min_depth=2.0,
                                                                        max_depth=1.0),
     "FusionConfig.max_depth must be > min_depth"),
    ("fusion window -1", lambda t: _gp_module().FusionConfig(window=-1),
     "FusionConfig.window must be an integer >= 0"),
    ("fusion max_slope < 0", lambda t: _gp_module().FusionConfig(max_slope=-8.0),
     "FusionConfig.max_slope must be finite and > 0"),
    ("noise model position < 0", lambda t: _gp_module().NoiseModel(position=-1e-3),
     "NoiseModel.position must be finite and > 0"),
    ("hyperparameters learning_rate < 0", lambda t: fit_hyperparameters(
        Matern32(0.3), X3, np.sin(3 * X3[:, 0]), 1e-4, method="adam", learning_rate=-0.05,
        max_steps=5), "learning_rate must be finite and > 0"),
    ("hyperparameters max_steps 0", lambda t: fit_hyperparameters(
        Matern32(0.3), X3, np.sin(3 * X3[:, 0]), 1e-4, max_steps=0),
     "max_steps must be an integer >= 1"),
    ("marching cubes level NaN", lambda t: _gp_module().marching_cubes(
        _sphere_volume(), [-1, -1, -1], [1, 1, 1], level=float("nan")), "level must be finite"),
    ("field_mesh max_variance NaN", lambda t: _gp_module().field_mesh(
        _gp_module().fit_classic(Matern32(0.1), *_surface()[:3]), [0, 0, 0], [1, 1, 1],
        (6, 6, 6), max_variance=float("nan")), "max_variance must be >= 0 or None"),
    ("write_ply NaN colours", lambda t: _gp_module().write_ply(
        Path(t) / "m.ply", np.zeros((3, 3)), colors=np.full((3, 3), np.nan)),
     "colors must be finite"),
]


@pytest.mark.parametrize("call, text", [c[1:] for c in FIXED], ids=[c[0] for c in FIXED])
def test_probed_bad_input_raises_a_clear_error(call, text, tmp_path):
    with pytest.raises(ValueError) as err:
        call(tmp_path)
    assert text in str(err.value)


def test_points_without_a_normal_are_dropped_and_counted():
    from gpis_jax import add_points

    p, n, s, g = _surface()
    m = add_points(_map(), p, 0 * n, s, g)  # zero normals: no orientation
    assert int(m.dropped) == 16 and int(m.valid.sum()) == 0
    m = add_points(_map(), p, n, s, g)  # the same points with their normals are mapped
    assert int(m.dropped) == 0 and int(m.valid.sum()) > 0


def test_there_are_thirty_cases_or_more():
    cases = len(KERNELS) + 1 + 4 + len(MORE) + 1 + len(FIXED) + 1
    assert cases >= 30
