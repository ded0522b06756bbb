"""Rotation averaging against scipy's Rotation.mean and scipy minimisation; conversions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from pose.rotation_averaging import (
    chordal_l2_mean,
    geodesic_l1_mean,
    geodesic_l2_mean,
    matrix_to_quaternion,
    mean_rotation,
    quaternion_exp,
    quaternion_log,
    quaternion_to_matrix,
    rotation_angle,
)


def wxyz(r: Rotation) -> np.ndarray:
    return np.roll(r.as_quat(), 1, axis=-1)


def noisy(seed, n, sigma=0.2):
    rng = np.random.default_rng(seed)
    base = Rotation.random(random_state=seed)
    return base * Rotation.from_rotvec(rng.normal(size=(n, 3)) * sigma), rng


def test_matrix_to_quaternion_every_rotation(x64):
    rs = Rotation.random(2000, random_state=0)
    half_turns = Rotation.from_rotvec(
        np.pi
        * Rotation.random(50, random_state=1).as_rotvec()
        / np.linalg.norm(Rotation.random(50, random_state=1).as_rotvec(), axis=1, keepdims=True)
    )
    for r in (rs, half_turns, Rotation.from_rotvec((np.pi - 1e-9) * np.eye(3))):
        q = np.asarray(matrix_to_quaternion(r.as_matrix()))
        assert np.abs(np.abs(np.sum(q * wxyz(r), 1)) - 1).max() < 1e-12
        assert (q[:, 0] >= 0).all()
        np.testing.assert_allclose(np.asarray(quaternion_to_matrix(q)), r.as_matrix(), atol=1e-12)


def test_exp_log_and_angle(x64):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(100, 3))
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0, np.pi - 1e-6, (100, 1))
    np.testing.assert_allclose(np.asarray(quaternion_log(quaternion_exp(v))), v, atol=1e-10)
    np.testing.assert_allclose(np.asarray(quaternion_exp(np.zeros(3))), [1, 0, 0, 0])
    a, b = Rotation.random(100, random_state=2), Rotation.random(100, random_state=3)
    np.testing.assert_allclose(
        np.asarray(rotation_angle(wxyz(a), wxyz(b))), (a.inv() * b).magnitude(), atol=1e-10
    )
    g = jax.grad(lambda v: jnp.sum(quaternion_exp(v)))(jnp.zeros(3))
    assert np.isfinite(np.asarray(g)).all()


def test_chordal_equals_scipy_mean(x64):
    rs, rng = noisy(4, 40)
    w = rng.uniform(0.1, 3.0, 40)
    for weights in (None, w):
        ours = chordal_l2_mean(wxyz(rs), weights)
        ref = rs.mean(weights=weights)
        assert float(rotation_angle(ours, wxyz(ref))) < 1e-10


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**30), st.integers(2, 16))
def test_invariant_to_sign_scale_and_order(seed, n):
    # a fixed 16 slots (one compilation); slots past n have weight 0, the masked-input rule
    rs, rng = noisy(seed, 16, sigma=0.3)
    q = wxyz(rs)
    w = (np.arange(16) < n).astype(float)
    flipped = q * rng.choice([-1.0, 1.0], (16, 1)) * rng.uniform(0.2, 5.0, (16, 1))
    perm = rng.permutation(16)
    for method in ("chordal", "geodesic_l2", "geodesic_l1"):
        a = mean_rotation(q, w, method=method)
        b = mean_rotation(flipped[perm], w[perm], method=method)
        assert float(rotation_angle(a, b)) < 1e-5
    assert float(rotation_angle(mean_rotation(q, w), mean_rotation(q[:n]))) < 1e-9


def _scipy_argmin(rs, p):
    cost = lambda v: np.sum((Rotation.from_rotvec(v).inv() * rs).magnitude() ** p)  # noqa: E731
    out = minimize(
        cost,
        rs.mean().as_rotvec(),
        method="Nelder-Mead",
        options=dict(xatol=1e-12, fatol=1e-15, maxiter=20000),
    )
    return Rotation.from_rotvec(out.x), cost


@pytest.mark.parametrize("p, fn", [(2, geodesic_l2_mean), (1, geodesic_l1_mean)])
def test_geodesic_means_minimise_their_costs(x64, p, fn):
    rs, _ = noisy(7, 30, sigma=0.25)
    ours = Rotation.from_quat(np.roll(np.asarray(fn(wxyz(rs))), -1))
    ref, cost = _scipy_argmin(rs, p)
    assert cost(ours.as_rotvec()) <= cost(ref.as_rotvec()) + 1e-10
    assert (ours.inv() * ref).magnitude() < 1e-6


def test_l1_resists_outliers(x64):
    rs, rng = noisy(9, 30, sigma=0.02)
    truth = rs.mean()
    q = wxyz(rs)
    q[:6] = wxyz(Rotation.random(6, random_state=10))  # 20 % outliers
    err = {
        m: float(rotation_angle(mean_rotation(q, method=m), wxyz(truth)))
        for m in ("chordal", "geodesic_l2", "geodesic_l1")
    }
    assert err["geodesic_l1"] < err["chordal"] and err["geodesic_l1"] < 0.05


def test_masked_inputs_and_bad_method(x64):
    rs, _ = noisy(11, 5)
    q = wxyz(rs)
    with_zero = np.vstack([q, np.zeros(4), np.full(4, np.nan)])
    a = chordal_l2_mean(with_zero)
    assert float(rotation_angle(a, chordal_l2_mean(q))) < 1e-10
    # a mean of nothing: an error eagerly, the identity under jit (a batch goes on)
    with pytest.raises(ValueError, match="no input has a positive weight"):
        chordal_l2_mean(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="no input has a positive weight"):
        geodesic_l2_mean(q, np.zeros(5))
    np.testing.assert_allclose(np.asarray(jax.jit(chordal_l2_mean)(np.zeros((3, 4)))),
                               [1, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(jax.jit(geodesic_l2_mean)(q, np.zeros(5))),
                               [1, 0, 0, 0])
    with pytest.raises(ValueError, match="method"):
        mean_rotation(q, method="median")
    with pytest.raises(ValueError, match="shape"):
        chordal_l2_mean(q[:, :3])


def test_vmap_matches_loop_and_gradients_finite(x64):
    sets = np.stack([wxyz(noisy(s, 16)[0]) for s in range(4)])
    batched = jax.vmap(geodesic_l2_mean)(jnp.asarray(sets))
    for i in range(4):
        assert float(rotation_angle(batched[i], geodesic_l2_mean(sets[i]))) < 1e-9
    for fn in (chordal_l2_mean, geodesic_l2_mean):
        g = jax.grad(lambda q: fn(q)[1])(jnp.asarray(sets[0]))  # noqa: B023
        assert np.isfinite(np.asarray(g)).all() and np.abs(np.asarray(g)).sum() > 0
    # gradient against finite differences (chordal, a smooth function of its inputs)
    q0 = jnp.asarray(sets[0])
    g = jax.grad(lambda q: chordal_l2_mean(q)[2])(q0)
    e = np.zeros_like(sets[0])
    e[3, 1] = 1e-6
    fd = (float(chordal_l2_mean(q0 + e)[2]) - float(chordal_l2_mean(q0 - e)[2])) / 2e-6
    assert float(g[3, 1]) == pytest.approx(fd, abs=1e-6)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("fn", [chordal_l2_mean, geodesic_l2_mean, geodesic_l1_mean])
def test_padding_rows_leave_gradients_finite_and_unchanged(dtype, fn):
    """A zero quaternion (a padding row of a fixed-size batch) must not poison the gradient:
    the gradient on the real rows equals the unpadded one, and is zero on the padding."""
    q = wxyz(noisy(21, 6, sigma=0.3)[0]).astype(dtype)
    padded = np.vstack([q, np.zeros((2, 4), dtype)])
    c = jnp.asarray([0.3, 0.1, -0.2, 0.5], dtype)
    tol = dict(rtol=2e-3, atol=2e-4) if dtype == np.float32 else dict(rtol=1e-7, atol=1e-9)

    def loss(x):
        return jnp.sum(fn(x) * c)

    g_pad = np.asarray(jax.grad(loss)(jnp.asarray(padded)))
    g = np.asarray(jax.grad(loss)(jnp.asarray(q)))
    assert g_pad.dtype == dtype
    assert np.isfinite(g_pad).all()
    np.testing.assert_allclose(g_pad[:6], g, **tol)
    np.testing.assert_array_equal(g_pad[6:], 0)
    # the loss through angles of a padded batch (rotation_angle of a zero row) stays finite
    g_angle = jax.grad(lambda x: jnp.sum(rotation_angle(x, fn(x))))(jnp.asarray(padded))
    assert np.isfinite(np.asarray(g_angle)).all()
    if dtype == np.float64:  # against central finite differences on a real row
        h = 1e-6
        for i, j in ((1, 0), (4, 3)):
            e = np.zeros_like(padded)
            e[i, j] = h
            fd = (float(loss(padded + e)) - float(loss(padded - e))) / (2 * h)
            assert g_pad[i, j] == pytest.approx(fd, abs=1e-5)
