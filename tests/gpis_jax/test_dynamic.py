"""Dynamic scenes: the 2.5D free-space test against a numpy loop, removal of exactly a lifted
brick, static fusion keeping it (GPisMap), and the virtual wall's geometry and effect."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scene_fixtures import BRICK, PILE, PILE_VIEW, SHAPE, K, ask, new_map, pile_frames

from gpis_jax.dynamic import free_space_test, ground_fill, sensor_margins, virtual_wall
from gpis_jax.fusion import FusionConfig, integrate
from gpis_jax.map import add_points
from paper_figs._analytic_scenes import Box, Ground, Scene, look_at, render_depth, sdf


def ground_fill_oracle(T, shape, ground_z, max_depth):
    """Per pixel, where its ray meets the plane z = ground_z (z-depth), capped at max_depth."""
    h, w = shape
    out = np.zeros(shape)
    for v in range(h):
        for u in range(w):
            ray = T[:3, :3] @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
            s = (ground_z - T[2, 3]) / ray[2] if ray[2] < 0 else np.inf
            out[v, u] = min(s, max_depth)
    return out


def free_space_oracle(points, depth, T, margin, relative, window, fill=None, quadratic=0.0):
    """The removal rule, point by point (`fill`: the depth a pixel without a return counts as)."""
    h, w = depth.shape
    ok = np.isfinite(depth) & (depth > 0)
    if fill is not None:
        depth, ok = np.where(ok, depth, fill), np.ones(depth.shape, bool)
    out = []
    for p in points:
        c = T[:3, :3].T @ (p - T[:3, 3])
        if c[2] <= 1e-6:
            out.append(False)
            continue
        u = int(np.round(K[0, 0] * c[0] / c[2] + K[0, 2]))
        v = int(np.round(K[1, 1] * c[1] / c[2] + K[1, 2]))
        if not (0 <= u < w and 0 <= v < h):
            out.append(False)
            continue
        rows = range(v - window, v + window + 1)
        cols = range(u - window, u + window + 1)
        patch = [
            depth[r, q] if 0 <= r < h and 0 <= q < w and ok[r, q] else 0.0
            for r in rows
            for q in cols
        ]
        d = min(patch)
        out.append(d > 0 and c[2] < d - (margin + relative * d + quadratic * d * d))
    return np.array(out)


def test_free_space_test_matches_a_pointwise_oracle():
    rng = np.random.default_rng(0)
    T = look_at((0.1, -0.6, 0.3), (0.0, 0.0, 0.0))
    depth = 0.8 + 0.1 * np.sin(np.arange(SHAPE[1]) / 7.0)[None, :] * np.ones(SHAPE)
    depth[rng.random(SHAPE) < 0.005] = np.nan
    depth[rng.random(SHAPE) < 0.005] = 0.0
    points = rng.uniform(-0.5, 0.5, (400, 3)) + np.array([0.0, 0.2, 0.0])
    points[:20] = T[:3, 3] - 0.1 * T[:3, 2]  # behind the camera
    valid = rng.random(400) < 0.9
    for window in (0, 1):
        got = free_space_test(points, valid, depth, K, T, margin=0.02, relative=0.01, window=window)
        want = free_space_oracle(points, depth, T, 0.02, 0.01, window) & valid
        np.testing.assert_array_equal(got, want)
        assert 20 < want.sum() < 380


def test_a_sensor_tolerance_grows_with_the_square_of_the_depth_as_the_oracle():
    rng = np.random.default_rng(1)
    T = look_at((0.1, -0.6, 0.3), (0.0, 0.0, 0.0))
    depth = np.full(SHAPE, 0.8) + 0.6 * (np.arange(SHAPE[1]) / SHAPE[1])[None, :]  # 0.8-1.4 m
    points = rng.uniform(-0.5, 0.5, (600, 3)) + np.array([0.0, 0.2, 0.0])
    tol = sensor_margins(0.001, 0.01, sigmas=2.0, floor=0.002)
    assert tol == pytest.approx(dict(margin=0.004, relative=0.0, quadratic=0.02))
    got = free_space_test(points, np.ones(len(points), bool), depth, K, T, window=1, **tol)
    want = free_space_oracle(points, depth, T, tol["margin"], 0.0, 1, quadratic=0.02)
    np.testing.assert_array_equal(got, want)
    # The quadratic term decides some points (between the floor's and the full tolerance).
    flat = free_space_oracle(points, depth, T, tol["margin"], 0.0, 1)
    assert np.sum(flat & ~want) > 10
    with pytest.raises(ValueError, match="non-negative"):
        sensor_margins(-0.001, 0.01)


def test_the_sensor_tolerance_of_exact_frames_removes_the_whole_lifted_brick():
    """Exact frames: the sensor tolerance is its 2 mm floor, and one frame removes every
    mapped point of the lifted brick that it shows in free space, where the fixed default
    (1 cm + 1 % of the depth) keeps the brick's rim against the surfaces behind it."""
    before, after = pile_frames()
    rest = PILE.without(BRICK)
    left = {}
    for name, config in (("sensor", FusionConfig(**sensor_margins(0.0, 0.0))),
                         ("default", FusionConfig())):
        m, _ = integrate(new_map(), before, K, PILE_VIEW, config=config)
        p = np.asarray(m.points)
        brick = np.asarray(m.valid) & (np.abs(PILE.primitives[BRICK].sdf(p)) < 1e-6)
        # the brick's points this view shows in free space (the exact depth passes behind them)
        seen = np.asarray(free_space_test(m.points, brick, after, K, PILE_VIEW, margin=0.0,
                                          relative=0.0, window=0))
        m2, stats = integrate(m, after, K, PILE_VIEW, config=config)
        p2 = np.asarray(m2.points)[np.asarray(m2.valid)]
        on_brick = (np.abs(PILE.primitives[BRICK].sdf(p2)) < 1e-6) & (sdf(rest, p2) > 0.004)
        left[name] = (int(on_brick.sum()), int(seen.sum()), int(stats.removed))
    assert left["sensor"][0] == 0 and left["sensor"][2] > 0.9 * left["sensor"][1] > 40
    assert left["default"][0] > 0


@pytest.mark.parametrize("jit", [False, True])
def test_ground_fill_is_where_each_ray_meets_the_ground(jit):
    fn = jax.jit(ground_fill, static_argnums=2) if jit else ground_fill
    T = look_at((0.1, -0.6, 0.3), (0.0, 0.4, 0.25))  # a low camera, looking almost level
    got = np.asarray(fn(jnp.asarray(K), jnp.asarray(T), SHAPE, jnp.asarray(0.0), jnp.asarray(3.5)))
    want = ground_fill_oracle(T, SHAPE, 0.0, 3.5)
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert (want < 3.5).any() and (want == 3.5).any()  # rays meet the ground; others not in range
    below = np.asarray(
        fn(jnp.asarray(K), jnp.asarray(T), SHAPE, jnp.asarray(0.5), jnp.asarray(3.5))
    )
    assert np.all(below == 0)  # a camera below the plane: abstain everywhere
    endless = np.asarray(
        fn(jnp.asarray(K), jnp.asarray(T), SHAPE, jnp.asarray(0.0), jnp.asarray(np.inf))
    )
    meets = np.isfinite(ground_fill_oracle(T, SHAPE, 0.0, np.inf))
    np.testing.assert_array_equal(endless > 0, meets)  # rays that never meet it: abstain


def test_free_space_test_over_known_ground_matches_the_oracle():
    rng = np.random.default_rng(1)
    T = look_at((0.1, -0.6, 0.3), (0.0, 0.4, 0.25))
    depth = np.where(rng.random(SHAPE) < 0.5, 0.0, 0.8)  # half the pixels without a return
    depth[:, : SHAPE[1] // 2] = 0.0  # and a large patch with none at all
    points = T[:3, 3] + rng.uniform(-1.5, 1.5, (600, 3)) + np.array([0.0, 1.5, 0.0])
    valid = np.ones(600, bool)
    fill = ground_fill_oracle(T, SHAPE, 0.0, 3.5)
    for window in (0, 1):
        got = free_space_test(
            points,
            valid,
            depth,
            K,
            T,
            margin=0.02,
            relative=0.01,
            window=window,
            max_depth=3.5,
            ground_z=0.0,
        )
        want = free_space_oracle(points, depth, T, 0.02, 0.01, window, fill=fill)
        np.testing.assert_array_equal(np.asarray(got), want)
        # Without the ground, the test abstains wherever a window lacks a return.
        plain = free_space_test(
            points, valid, depth, K, T, margin=0.02, relative=0.01, window=window, max_depth=3.5
        )
        assert np.all(np.asarray(plain) <= want) and want.sum() > np.asarray(plain).sum() + 20


def test_rays_into_the_sky_clear_a_lifted_top_over_known_ground():
    # A camera 0.1 m up looks level at where the top of a pile was, 1 m away; after the lift its
    # rays there meet nothing within 3.5 m. Points on the old top go only with the ground known;
    # a point below the ground, past where its ray meets the ground, stays.
    T = look_at((0.0, -1.0, 0.1), (0.0, 0.0, 0.1))
    top = np.array([[x, 0.0, z] for x in (-0.1, 0.0, 0.1) for z in (0.15, 0.2, 0.24)])
    buried = np.array([[0.0, 0.25, -0.05]])  # its ray meets the ground 0.83 m out
    points = np.concatenate([top, buried])
    valid = np.ones(len(points), bool)
    sky = np.zeros(SHAPE)
    known = np.asarray(free_space_test(points, valid, sky, K, T, max_depth=3.5, ground_z=0.0))
    np.testing.assert_array_equal(known, [True] * 9 + [False])
    assert not np.asarray(free_space_test(points, valid, sky, K, T, max_depth=3.5)).any()
    # And in a map update, through `FusionConfig.ground_z`.
    m = add_points(
        new_map(),
        points,
        np.tile([0.0, 0.0, 1.0], (len(points), 1)),
        np.full(len(points), 1e-4),
        np.full(len(points), 1e-3),
    )
    assert int(m.num_points) == 10
    m2, stats = integrate(m, sky, K, T, config=FusionConfig(max_depth=3.5, ground_z=0.0))
    assert int(stats.removed) == 9 and int(m2.num_points) == 1
    _, plain = integrate(m, sky, K, T, config=FusionConfig(max_depth=3.5))
    assert int(plain.removed) == 0


def test_lifting_a_brick_removes_exactly_its_points_in_the_same_update():
    before, after = pile_frames()
    m, _ = integrate(new_map(), before, K, PILE_VIEW)
    valid = np.asarray(m.valid)
    points = np.asarray(m.points)
    brick = valid & (np.abs(PILE.primitives[BRICK].sdf(points)) < 1e-6)
    rest = PILE.without(BRICK)
    assert brick.sum() > 40
    gone = np.asarray(free_space_test(m.points, m.valid, after, K, PILE_VIEW))
    m2, stats = integrate(m, after, K, PILE_VIEW)
    assert int(stats.removed) == gone.sum()
    # Nothing but brick points goes, and most of the brick does ...
    assert np.all(brick[gone]) and gone.sum() >= 0.7 * brick.sum()
    # ... all but points within the test's tolerance (1 cm + 1 % of the depth, along the ray)
    # of a remaining surface.
    assert np.all(sdf(rest, points[brick & ~gone]) < 0.03)
    p2 = np.asarray(m2.points)[np.asarray(m2.valid)]
    on_brick = np.abs(PILE.primitives[BRICK].sdf(p2)) < 1e-6
    assert np.all(sdf(rest, p2[on_brick]) < 0.03)


def test_static_fusion_keeps_the_lifted_brick_as_gpismap_does():
    before, after = pile_frames()
    static = FusionConfig(remove=False)
    m, _ = integrate(new_map(), before, K, PILE_VIEW, config=static)
    m2, stats = integrate(m, after, K, PILE_VIEW, config=static)
    assert int(stats.removed) == 0
    brick = np.asarray(m.valid) & (np.abs(PILE.primitives[BRICK].sdf(np.asarray(m.points))) < 1e-6)
    assert brick.sum() > 40 and np.all(np.asarray(m2.valid)[brick])
    # (a few merge with new measurements in their voxel, and stay in it)
    moved = np.linalg.norm(np.asarray(m2.points)[brick] - np.asarray(m.points)[brick], axis=1)
    assert np.all(moved < np.sqrt(3) * float(m.leaf))


# --------------------------------------------------------------------------------------------
# Virtual wall.

BOX_SCENE = Scene((Ground(0.0), Box((0.0, 0.0, 0.06), (0.1, 0.05, 0.06))))
BOX_VIEW = look_at((0.0, -0.6, 0.35), (0.0, 0.0, 0.05))


def test_virtual_wall_points_lie_on_edge_rays_between_the_two_depths():
    depth = render_depth(BOX_SCENE, K, SHAPE, BOX_VIEW)
    wall = virtual_wall(depth, K, BOX_VIEW, max_slope=8.0, stride=1, max_edges=2048, samples=4)
    valid = np.asarray(wall.valid)
    assert 0 < int(wall.count) <= 2048 and not bool(wall.overflow)
    assert valid.sum() == 4 * int(wall.count)
    p = np.asarray(wall.points)[valid]
    n = np.asarray(wall.normals)[valid]
    cam = BOX_VIEW[:3, 3]
    ray = (p - cam) / np.linalg.norm(p - cam, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.sum(n * ray, 1), 0, atol=1e-12)
    # Each point projects on an edge pixel, strictly between its depth and the neighbour's.
    c = (p - cam) @ BOX_VIEW[:3, :3]
    u = np.round(K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]).astype(int)
    z_edge = depth[v, u]
    assert np.all(c[:, 2] > z_edge)
    # The wall lies in space the frame did not observe: behind its edge pixel's surface.
    assert not np.any(
        np.asarray(
            free_space_test(
                p, np.ones(len(p), bool), depth, K, BOX_VIEW, margin=0.0, relative=0.0, window=0
            )
        )
    )
    # The numpy count of foreground edge pixels (4-neighbours, step > max_slope z / f and
    # > min_gap).
    z = np.where(depth > 0, depth, 0)
    count = 0
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        zq = np.pad(z, 1)[1 + dv : 1 + dv + SHAPE[0], 1 + du : 1 + du + SHAPE[1]]
        count += np.sum((z > 0) & (zq > 0) & (zq > z * (1 + 8.0 / K[0, 0])) & (zq - z > 0.05))
    assert int(wall.count) == count


def test_virtual_wall_makes_the_shadow_read_as_an_uncertain_surface_not_free_space():
    depth = render_depth(BOX_SCENE, K, SHAPE, BOX_VIEW)
    plain, _ = integrate(new_map(), depth, K, BOX_VIEW)
    walled, stats = integrate(new_map(), depth, K, BOX_VIEW, config=FusionConfig(wall=True))
    assert int(stats.wall) > 0 and bool(np.any(np.asarray(walled.virtual)))
    # Behind the box, out of the camera's sight (true distance 6 cm to the box and ground).
    shadow = np.array([[0.0, 0.16, 0.06], [0.05, 0.2, 0.05], [-0.05, 0.18, 0.06]])
    a, b = ask(plain, shadow), ask(walled, shadow)
    np.testing.assert_allclose(a.distance, 0.2, atol=0.03)  # the prior: "free"
    assert np.all(np.asarray(b.distance) < 0.05)
    # The wall is a surface, but an uncertain one: its variance far above the real surfaces'.
    virt = np.asarray(walled.virtual) & np.asarray(walled.valid)
    real = ~np.asarray(walled.virtual) & np.asarray(walled.valid)
    var_wall = np.asarray(ask(walled, np.asarray(walled.points)[virt][:64]).variance)
    var_real = np.asarray(ask(walled, np.asarray(walled.points)[real][:64]).variance)
    assert np.median(var_wall) > 3 * np.median(var_real)


def test_a_later_view_through_the_wall_removes_it():
    depth = render_depth(BOX_SCENE, K, SHAPE, BOX_VIEW)
    cfg = FusionConfig(wall=True)
    m, _ = integrate(new_map(), depth, K, BOX_VIEW, config=cfg)
    n_virtual = int(np.sum(np.asarray(m.virtual) & np.asarray(m.valid)))
    behind = look_at((0.0, 0.6, 0.35), (0.0, 0.0, 0.05))  # sees the shadow from behind
    m2, stats = integrate(m, render_depth(BOX_SCENE, K, SHAPE, behind), K, behind)
    left = int(np.sum(np.asarray(m2.virtual) & np.asarray(m2.valid)))
    assert int(stats.removed) > 0 and left < 0.5 * n_virtual
