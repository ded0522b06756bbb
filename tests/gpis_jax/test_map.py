"""The clustered map against the exact GPIS fields of `gpis_jax.fields` and a numpy loop oracle.

One small map configuration is shared (a 4 x 4 x 4 grid of 5 cm cells, 1.25 cm leaves), and
point and query batches are padded to fixed sizes (`add`, `ask`), so that each entry point
compiles once per field and dtype; points sit one per leaf voxel, so that the map stores
exactly the points given.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gpis_jax import fields
from gpis_jax._cluster_gp import from_posterior, predict_block
from gpis_jax.gp import fit, predict
from gpis_jax.kernels import Matern32
from gpis_jax.map import (
    ClassicField,
    LogField,
    _block_layout,
    add_points,
    create_map,
    query_map,
    remove_points,
)

KERNEL = Matern32(0.04)
LOWER, UPPER = np.full(3, -0.1), np.full(3, 0.1)
CELL, R = 0.05, 4
LEAF = CELL / R
CAP = 24  # training points per cluster
SETTINGS = settings(max_examples=20, deadline=None)


def new_map(field=None, dtype=jnp.float64, **kw):
    opts = dict(
        kernel=KERNEL, field=field or ClassicField(), cell=CELL, leaf_per_cell=R,
        max_points=512, max_clusters=64, cluster_points=CAP, refit_batch=16, query_block=16,
        dtype=dtype,
    )
    opts.update(kw)
    return create_map(LOWER, UPPER, **opts)


def voxel_points(rng, centre, radius, n):
    """`n` oriented points on a sphere patch, at most one per leaf voxel (distinct voxels)."""
    v = rng.standard_normal((8 * n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = centre + radius * v
    vox = np.floor((p - LOWER) / LEAF).astype(int)
    _, first = np.unique(vox, axis=0, return_index=True)
    keep = np.sort(first)[:n]
    return p[keep], v[keep]


P_ROWS, Q_ROWS = 128, 64


def add(m, p, n, s, g, virtual=None):
    """`add_points` with the batch padded to `P_ROWS` rows (one compiled program)."""
    k = len(p)
    pad = lambda a: np.concatenate([a, np.zeros((P_ROWS - k, *np.shape(a)[1:]))])  # noqa: E731
    valid = np.arange(P_ROWS) < k
    virt = np.zeros(P_ROWS, bool) if virtual is None else np.concatenate(
        [virtual, np.zeros(P_ROWS - k, bool)]
    )
    return add_points(m, pad(p), pad(n), pad(s) + ~valid, pad(g) + ~valid, valid, virt)


def ask(m, x, **kw):
    """`query_map` with the batch padded to `Q_ROWS` rows and a fixed block count."""
    k = len(x)
    xs = np.concatenate([x, np.zeros((Q_ROWS - k, 3))])
    out = query_map(m, xs, max_blocks=Q_ROWS + 8, **kw)
    return type(out)(*(a[:k] for a in out))


def noise_of(n, rng):
    return rng.uniform(1e-4, 1e-3, n), rng.uniform(1e-3, 1e-2, n)


def stored(m):
    valid = np.asarray(m.valid)
    return {k: np.asarray(getattr(m, k))[valid] for k in ("points", "normals", "noise",
                                                           "grad_noise", "virtual")}


# --------------------------------------------------------------------------------------------
# Equality with the exact field where every cluster holds all the data.


@pytest.mark.parametrize("kind", ["classic", "log"])
def test_map_equals_the_exact_field_when_one_cluster_holds_all_the_data(kind):
    rng = np.random.default_rng(0)
    # Around a cell corner (0, 0, 0): all 8 clusters there hold every point.
    p, n = voxel_points(rng, np.zeros(3), 0.015, 20)
    s, g = noise_of(len(p), rng)
    field = ClassicField() if kind == "classic" else LogField()
    m = add(new_map(field), p, n, s, g)
    assert int(m.num_points) == len(p) and int(m.dropped) == 0
    np.testing.assert_array_equal(np.sort(stored(m)["points"], 0), np.sort(p, 0))
    if kind == "classic":
        exact = fields.fit_classic(KERNEL, p, n, s, normal_noise=g)
    else:
        exact = fields.fit_log(KERNEL, p, s, normals=n)
    xq = rng.uniform(-0.024, 0.024, (40, 3))
    got = ask(m, xq)
    want = fields.query_batch(exact, xq)
    assert np.all(np.asarray(got.clusters) == 8)
    for name in want._fields:
        a, b = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
        if name == "normal":  # the map's log-GPIS normal is defined also where μ ≥ 1
            keep = np.linalg.norm(b, axis=1) > 0
            a, b = a[keep], b[keep]
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9, err_msg=name)
    # The variance gradient is the GP's (the frontier score's ingredient).
    gp_pred = jax.vmap(predict, (None, 0))(exact.posterior, jnp.asarray(xq))
    np.testing.assert_allclose(got.grad_variance, gp_pred.grad_var, rtol=1e-7, atol=1e-9)


def test_block_prediction_equals_gp_predict():
    """The map's blocked K⁻¹ predictions equal `gpis_jax.gp.predict` (padding included)."""
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.05, 0.05, (10, 3))
    n = rng.standard_normal((10, 3))
    valid = np.arange(10) < 7
    post = jax.jit(lambda x, n, v: fit(KERNEL, x, jnp.zeros(10), 1e-3, v, grad=n,
                                       grad_noise=1e-2, mean=0.2))(x, n, valid)
    xq = jnp.asarray(rng.uniform(-0.06, 0.06, (9, 3)))
    got = jax.jit(lambda p, xq: predict_block(KERNEL, from_posterior(p), xq))(post, xq)
    want = jax.jit(jax.vmap(predict, (None, 0)))(post, xq)
    for a, b in zip(got[:4], want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)


# --------------------------------------------------------------------------------------------
# The clustering and blending against a loop oracle.


_oracle_fit = jax.jit(
    lambda p, n, s, v, g: fields.fit_classic(KERNEL, p, n, s, v, normal_noise=g)
)
_oracle_query = jax.jit(fields.query)


def value_variance_oracle(points, noise, x):
    """`k(x, x) - φᵀ (K_ff + diag(noise))⁻¹ φ`: a cluster's variance from its values alone, by
    a dense numpy solve (the Matern 3/2 covariance written out)."""

    def matern(a, b):
        r = np.linalg.norm(a[:, None] - b[None], axis=-1) * np.sqrt(3) / KERNEL.scale
        return (1 + r) * np.exp(-r)

    k = matern(points, points) + np.diag(noise)
    phi = matern(x[None], points)[0]
    return 1.0 - phi @ np.linalg.solve(k, phi)


def cluster_oracle_fields(points, normals, noise, grad_noise, x):
    """Per query: the classic fields of the clusters whose boxes hold it, by a numpy loop, and
    each cluster's value variance (`value_variance_oracle`)."""
    rel = (x - LOWER) / CELL
    base = np.floor(rel + 0.5).astype(int) - 1
    grid = np.round((UPPER - LOWER) / CELL).astype(int)
    vox = np.floor((points - LOWER) / LEAF).astype(int)
    out = []
    for corner in np.indices((2, 2, 2)).reshape(3, -1).T:
        c = base + corner
        if np.any(c < 0) or np.any(c >= grid):
            continue
        lo, hi = c * R - R // 2, c * R + 3 * R // 2
        inside = np.all((vox >= lo) & (vox < hi), axis=1)
        if not inside.any():
            continue
        assert inside.sum() <= CAP
        pad = np.zeros(CAP, bool)
        pad[: inside.sum()] = True

        def padded(a, pad=pad, inside=inside):
            b = np.zeros((CAP, *a.shape[1:]))
            b[pad] = a[inside]
            return b

        f = _oracle_fit(padded(points), padded(normals), np.where(pad, padded(noise), 1), pad,
                        np.where(pad, padded(grad_noise), 1))
        out.append((_oracle_query(f, jnp.asarray(x)),
                    value_variance_oracle(points[inside], noise[inside], x)))
    return out


def test_queries_blend_the_lowest_value_variance_clusters_as_a_loop_oracle():
    rng = np.random.default_rng(2)
    p, n = voxel_points(rng, np.array([0.01, -0.02, 0.015]), 0.05, 30)
    s, g = noise_of(len(p), rng)
    m = add(new_map(), p, n, s, g)
    assert int(m.cluster_overflow) == 0
    xq = np.concatenate([rng.uniform(-0.09, 0.09, (12, 3)), p[:6] + 0.003])
    got = ask(m, xq, blend=2)
    for i, x in enumerate(xq):
        samples = cluster_oracle_fields(p, n, s, g, x)
        assert int(got.clusters[i]) == len(samples)
        if not samples:
            assert float(got.distance[i]) == pytest.approx(0.2)
            continue
        score = np.array([v for _, v in samples])
        samples = [t for t, _ in samples]
        var = np.array([float(t.variance) for t in samples])
        assert np.all(var <= score + 1e-12)  # the gradients can only lower the variance
        best = np.argsort(score, kind="stable")[:2]
        w = (1 / var[best]) / np.sum(1 / var[best])
        dist = sum(wi * float(samples[j].distance) for wi, j in zip(w, best, strict=True))
        grad = sum(wi * np.asarray(samples[j].gradient) for wi, j in zip(w, best, strict=True))
        np.testing.assert_allclose(got.distance[i], dist, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(got.variance[i], np.sum(w * var[best]), rtol=1e-7)
        np.testing.assert_allclose(got.gradient[i], grad, rtol=1e-6, atol=1e-9)


def test_jitted_query_equals_eager_query():
    rng = np.random.default_rng(3)
    p, n = voxel_points(rng, np.zeros(3), 0.05, 50)
    m = add(new_map(), p, n, *noise_of(len(p), rng))
    xq = rng.uniform(-0.12, 0.12, (Q_ROWS, 3))  # some outside the map
    eager = query_map(m, xq)  # blocks counted on the host
    jitted = jax.jit(lambda m, x: query_map(m, x))(m, jnp.asarray(xq))  # the safe bound
    for a, b in zip(eager, jitted, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


@given(st.lists(st.integers(0, 6), min_size=1, max_size=60), st.integers(1, 5))
@SETTINGS
def test_block_layout_gives_each_query_a_lane_in_a_block_of_its_key(keys, block):
    keys = np.asarray(keys, np.int32)
    n_blocks = -(-len(keys) // block) + len(set(keys.tolist()))
    order, blk, lane, block_key, used = jax.jit(_block_layout, static_argnums=(1, 2))(
        jnp.asarray(keys), block, n_blocks
    )
    order, blk, lane, block_key = map(np.asarray, (order, blk, lane, block_key))
    assert sorted(order.tolist()) == list(range(len(keys)))
    assert len({(b, ln) for b, ln in zip(blk, lane, strict=True)}) == len(keys)
    assert np.all(blk < n_blocks) and np.all(lane < block)
    np.testing.assert_array_equal(block_key[blk], keys[order])
    _, counts = np.unique(keys, return_counts=True)
    assert int(used) == int(np.sum(-(-counts // block)))


# --------------------------------------------------------------------------------------------
# Updates.


def test_refit_touches_only_the_clusters_of_changed_points():
    rng = np.random.default_rng(4)
    p, n = voxel_points(rng, np.array([-0.05, -0.05, -0.05]), 0.02, 25)
    m = add(new_map(), p, n, *noise_of(len(p), rng))
    slots = np.asarray(m.slot_cell)
    before = jax.tree.map(np.asarray, m.clusters)
    far = np.array([[0.07, 0.07, 0.07]])
    m2 = add(m, far, np.array([[0.0, 0.0, 1.0]]), np.array([1e-3]), np.array([1e-2]))
    after = jax.tree.map(np.asarray, m2.clusters)
    old = slots >= 0
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True):
        np.testing.assert_array_equal(a[old], b[old])
    assert int(m2.num_clusters) == int(m.num_clusters) + 8  # the far point's own 8 clusters
    assert not np.any(np.asarray(m2.dirty))


def test_removing_points_equals_never_adding_them():
    rng = np.random.default_rng(5)
    p, n = voxel_points(rng, np.zeros(3), 0.06, 80)
    s, g = noise_of(len(p), rng)
    gone = rng.random(len(p)) < 0.3
    full = add(new_map(), p, n, s, g)
    index = np.asarray(full.points)
    flags = np.zeros(full.max_points, bool)
    for q in p[gone]:
        flags |= np.all(index == q, axis=1) & np.asarray(full.valid)
    removed = remove_points(full, flags)
    fresh = add(new_map(), p[~gone], n[~gone], s[~gone], g[~gone])
    assert int(removed.num_points) == int((~gone).sum())
    assert int(removed.num_clusters) == int(fresh.num_clusters)
    xq = rng.uniform(-0.1, 0.1, (50, 3))
    a, b = ask(removed, xq), ask(fresh, xq)
    np.testing.assert_allclose(a.distance, b.distance, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.variance, b.variance, rtol=1e-9, atol=1e-12)


def test_points_in_one_voxel_merge_by_inverse_variance():
    p = np.array([[0.003, 0.004, 0.002], [0.006, 0.007, 0.008]])  # one voxel
    n = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    m = add(new_map(), p[:1], n[:1], np.array([1e-3]), np.array([1e-2]))
    m = add(m, p[1:], n[1:], np.array([3e-3]), np.array([1e-2]))
    got = stored(m)
    assert len(got["points"]) == 1
    # GPisMap: (σ_new p_old + σ_old p_new) / (σ_old + σ_new).
    want = (3e-3 * p[0] + 1e-3 * p[1]) / 4e-3
    np.testing.assert_allclose(got["points"][0], want, rtol=1e-12)
    moved = 0.5 * np.linalg.norm(want - p[0])
    np.testing.assert_allclose(got["noise"][0], 1e-3 * 3e-3 / 4e-3 + moved, rtol=1e-12)
    np.testing.assert_allclose(got["normals"][0], np.array([0, 1, 1]) / np.sqrt(2), rtol=1e-12)
    # Within one update, the point nearest to the voxel centre represents the voxel.
    m = add(new_map(), p, n, np.array([1e-3, 1e-3]), np.array([1e-2, 1e-2]))
    assert np.allclose(stored(m)["points"], p[1])


def test_virtual_points_never_overwrite_real_ones_but_real_ones_replace_them():
    p = np.array([[0.003, 0.004, 0.002]])
    n = np.array([[0.0, 0.0, 1.0]])
    s, g = np.array([1e-3]), np.array([1e-2])
    virt = add(new_map(), p, n, s, g, virtual=np.array([True]))
    assert stored(virt)["virtual"].tolist() == [True]
    real = add(virt, p + 1e-3, -n, s, g)
    np.testing.assert_allclose(stored(real)["points"], p + 1e-3)
    assert stored(real)["virtual"].tolist() == [False]
    again = add(real, p, n, s, g, virtual=np.array([True]))
    np.testing.assert_allclose(stored(again)["points"], p + 1e-3)


def test_capacities_overflow_is_counted_not_silent():
    rng = np.random.default_rng(6)
    # 5 batches of 128 points in distinct voxels: 640 > max_points = 512.
    vox = rng.choice(16**3, size=5 * P_ROWS, replace=False)
    p = LOWER + (np.stack(np.unravel_index(vox, (16,) * 3), 1) + 0.5) * LEAF
    n = rng.standard_normal(p.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    m = new_map()
    for i in range(5):
        part = slice(i * P_ROWS, (i + 1) * P_ROWS)
        m = add(m, p[part], n[part], *noise_of(P_ROWS, rng))
    assert int(m.num_points) == 512 and int(m.dropped) == 5 * P_ROWS - 512
    assert int(m.cluster_overflow) > 0  # boxes of 512 voxels, 24 training points each
    # outside the grid, a NaN position, a negative and a zero noise variance: all four
    # rows are marked valid and none can be mapped, so each is counted
    out = np.array([[0.5, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, 0.0, 0.01], [0.0, 0.01, 0.0]])
    m = add(m, out, np.array([[0.0, 0.0, 1.0]] * 4), np.array([1e-3, 1e-3, -1e-3, 1e-3]),
            np.array([1e-2, 1e-2, 1e-2, 0.0]))
    assert int(m.dropped) == 5 * P_ROWS - 512 + 4
    s = ask(m, p[:Q_ROWS])
    assert np.all(np.isfinite(s.distance)) and np.all(np.isfinite(s.variance))


def test_queries_outside_every_cluster_read_the_prior_without_nan():
    rng = np.random.default_rng(7)
    p, n = voxel_points(rng, np.array([-0.06, -0.06, -0.06]), 0.02, 20)
    for field in (ClassicField(), LogField()):
        m = add(new_map(field), p, n, *noise_of(len(p), rng))
        xq = np.array([[0.08, 0.08, 0.08], [3.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [np.inf] * 3])
        s = ask(m, xq)
        assert np.all(np.asarray(s.clusters) == 0)
        for a in s[:7]:
            assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(s.variance, KERNEL.variance)
        d_max = 50 / (np.sqrt(3) / 0.04)
        want = 0.2 if isinstance(field, ClassicField) else d_max
        np.testing.assert_allclose(s.distance, want, rtol=1e-12)
        assert np.all(np.asarray(s.gradient) == 0)
    empty = query_map(new_map(), np.zeros((0, 3)))
    assert empty.distance.shape == (0,)


def test_float32_map_stays_float32_and_matches_float64():
    rng = np.random.default_rng(8)
    p, n = voxel_points(rng, np.zeros(3), 0.05, 60)
    s, g = noise_of(len(p), rng)
    m64 = add(new_map(), p, n, s, g)
    m32 = add(new_map(dtype=jnp.float32), p, n, s, g)
    xq = p[:20] + 0.004 * n[:20]
    a, b = ask(m64, xq), ask(m32, xq)
    assert b.distance.dtype == jnp.float32 and m32.clusters.k_inv.dtype == jnp.float32
    # float32 variances near the data are only good to ~1e-3 absolute (as the exact field's;
    # the blend weights inherit it), so normals agree to ~1 degree, but for query 12, whose
    # second and third clusters' value variances are 0.2 % apart: float32 picks the other one
    # of the near tie, and the two clusters' normals differ by 2 degrees.
    np.testing.assert_allclose(b.distance, a.distance, atol=5e-4)
    close = np.arange(len(xq)) != 12
    np.testing.assert_allclose(b.normal[close], a.normal[close], atol=2e-2)
    np.testing.assert_allclose(b.normal[12], a.normal[12], atol=4e-2)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="lower < upper"):
        create_map(UPPER, LOWER, kernel=KERNEL, field=ClassicField())
    with pytest.raises(ValueError, match="even leaf_per_cell"):
        create_map(LOWER, UPPER, kernel=KERNEL, field=ClassicField(), leaf_per_cell=3)
    with pytest.raises(TypeError, match="ClassicField or a LogField"):
        create_map(LOWER, UPPER, kernel=KERNEL, field="classic")
    m = new_map()
    with pytest.raises(ValueError, match=r"shape \(Q, 3\)"):
        query_map(m, np.zeros(3))
    with pytest.raises(ValueError, match="blend"):
        query_map(m, np.zeros((1, 3)), blend=9)
    with pytest.raises(ValueError, match="remove must have shape"):
        remove_points(m, np.zeros(3, bool))
