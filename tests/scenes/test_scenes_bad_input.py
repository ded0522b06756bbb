"""Bad input to `scenes`: object specs, contact settings, cameras, sensor noise and the physics
entry points refuse what they cannot be, by name, before any physics runs (settling's health
is tested in `test_physics.py`); a camera made inside `jit` that is no camera renders nothing."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scenes import (
    GREEN,
    Camera,
    ContactSettings,
    DepthNoise,
    HeightField,
    add_depth_noise,
    brick,
    build_piles,
    build_scene,
    camera_pair,
    init_state,
    look_at,
    pick,
    render,
    rough_ground,
    scene_sdf,
    settle,
    simulate,
    visible_area,
)
from scenes.model import primitive
from scenes.piles import brick_model

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
RGBA = (0.5, 0.5, 0.5, 1.0)

ERRORS = [
    ("brick class 7", lambda: brick(7), "brick class must be one of"),
    ("brick position NaN", lambda: brick(GREEN, (np.nan, 0, 0.1)), "position must be 3 finite"),
    ("brick position of 2", lambda: brick(GREEN, (0.0, 0.1)), "position must be 3 finite"),
    ("brick quaternion 0", lambda: brick(GREEN, (0, 0, 0.1), (0, 0, 0, 0)), "not all 0"),
    ("brick quaternion inf", lambda: brick(GREEN, (0, 0, 0.1), (np.inf, 0, 0, 0)),
     "quaternion must be 4 finite"),
    ("primitive extent 0", lambda: primitive("box", (0.0, 1, 1), RGBA, (0, 0, 0)),
     "extents must be finite and positive"),
    ("primitive extent NaN", lambda: primitive("sphere", (np.nan,), RGBA, (0, 0, 0)),
     "extents must be finite and positive"),
    ("primitive position NaN", lambda: primitive("box", (1, 1, 1), RGBA, (0, np.nan, 0)),
     "position must be 3 finite"),
    ("scene of nothing", lambda: build_scene([]), "at least one object"),
    ("piles of nothing", lambda: build_piles([]), "at least one object"),
    ("pile of class 9", lambda: build_piles([([9], (0.0, 0.0))]), "brick class must be one of"),
    ("camera fx 0", lambda: Camera(jnp.asarray(K * [[0], [1], [1]]), jnp.eye(4), 480, 640),
     "Camera.K must be finite with fx, fy > 0"),
    ("camera fy < 0", lambda: Camera(jnp.asarray(K * [[1], [-1], [1]]), jnp.eye(4), 480, 640),
     "fx, fy > 0"),
    ("camera K NaN", lambda: Camera(jnp.full((3, 3), jnp.nan), jnp.eye(4), 480, 640), "finite"),
    ("camera scaled pose", lambda: Camera(jnp.asarray(K), jnp.diag(jnp.asarray([2.0, 2, 2, 1])),
                                          480, 640), "Camera.T_world_cam is not a rigid"),
    ("camera mirrored pose", lambda: Camera(jnp.asarray(K), jnp.diag(jnp.asarray([1.0, 1, -1, 1])),
                                            480, 640), "not a rigid transform"),
    ("camera of 0 rows", lambda: Camera(jnp.asarray(K), jnp.eye(4), 0, 640), "height and width"),
    ("look_at eye on target", lambda: look_at(jnp.zeros(3), jnp.zeros(3)), "eye equals the target"),
    ("noise sigma < 0", lambda: DepthNoise(sigma_0=-0.001), "DepthNoise.sigma_0"),
    ("noise quadratic NaN", lambda: DepthNoise(sigma_z2=np.nan), "DepthNoise.sigma_z2"),
    ("noise quantum < 0", lambda: DepthNoise(quantum=-1.0), "DepthNoise.quantum"),
    ("noise dropout 1.5", lambda: DepthNoise(dropout=1.5), "DepthNoise.dropout must be in [0, 1]"),
    ("noise outliers < 0", lambda: DepthNoise(outliers=-0.1), "DepthNoise.outliers"),
    ("noise range inverted", lambda: DepthNoise(min_depth=5.0, max_depth=1.0), "max_depth"),
    ("noise min depth < 0", lambda: DepthNoise(min_depth=-1.0), "DepthNoise.min_depth"),
    ("noise grazing beyond 90", lambda: DepthNoise(grazing_end=2.0), "DepthNoise.grazing_end"),
    ("noise grazing inverted", lambda: DepthNoise(grazing_start=1.5, grazing_end=1.2),
     "grazing_end must be >= grazing_start"),
]


K8 = np.array([[8.0, 0, 3.5], [0, 8, 3.5], [0, 0, 1]])


@functools.lru_cache(maxsize=1)
def _brick():
    """One free brick (the cached model of `brick_model`), an 8 x 8 camera, its frame."""
    model = brick_model([GREEN])
    camera = Camera(jnp.asarray(K8), look_at(jnp.asarray([1.5, 0.0, 1.0]), jnp.zeros(3)), 8, 8)
    return model, camera, render(model, model.qpos0(), camera)


def _ground(**kw):
    h = np.zeros((5, 5))
    h[2, 2] = 0.05
    args = dict(heights=h, half_x=1.0, half_y=1.0)
    args.update(kw)
    return build_scene([brick(GREEN, (0, 0, 0.3))], ground=HeightField(**args))


# found by the fresh probes of issue 27 (.devout/probes27.py): each was silent, obscure or
# (settle with check_every=0) a hang
ERRORS += [
    ("primitive rgba 2.0", lambda: primitive("box", (1, 1, 1), (2.0, 0, 0, 1), (0, 0, 0)),
     "rgba must be 4 numbers in [0, 1]"),
    ("primitive rgba of 3 numbers", lambda: primitive("box", (1, 1, 1), (0.5, 0.5, 0.5), (0, 0, 0)),
     "rgba must be 4 numbers in [0, 1]"),
    ("height field half_x NaN", lambda: _ground(half_x=float("nan")),
     "half sizes and base depth must be finite and positive"),
    ("height field centre inf", lambda: _ground(centre=(np.inf, 0.0)),
     "centre must be 2 finite numbers"),
    ("contact timestep 0", lambda: ContactSettings(timestep=0.0),
     "ContactSettings.timestep must be finite and > 0"),
    ("contact solver unknown", lambda: ContactSettings(solver="Magic"),
     "ContactSettings.solver must be one of"),
    ("contact friction < 0", lambda: ContactSettings(friction=(-0.7, 0.005, 1e-4)),
     "ContactSettings.friction must be >= 0"),
    ("contact density 0", lambda: ContactSettings(density=0.0),
     "ContactSettings.density must be finite and > 0"),
    ("look_at eye NaN", lambda: look_at(jnp.asarray([np.nan, 0.0, 1.0]), jnp.zeros(3)),
     "look_at: eye, target and up must be finite"),
    ("camera pair separation NaN", lambda: camera_pair(
        Camera(jnp.asarray(K), jnp.eye(4), 480, 640), jnp.zeros(3), separation=float("nan")),
     "look_at: eye, target and up must be finite"),
    ("render max_depth < 0", lambda: render(_brick()[0], _brick()[0].qpos0(), _brick()[1],
                                            max_depth=-1.0), "max_depth must be > 0"),
    ("settle check_every 0 (a hang)", lambda: settle(_brick()[0], init_state(_brick()[0]),
                                                     max_steps=100, check_every=0),
     "settle: check_every must be an integer >= 1"),
    ("settle max_steps < 0", lambda: settle(_brick()[0], init_state(_brick()[0]), max_steps=-5),
     "settle: max_steps must be an integer >= 0"),
    ("simulate n_steps < 0", lambda: simulate(_brick()[0], init_state(_brick()[0]), -10),
     "simulate: n_steps must be >= 0"),
    ("pick steps < 0", lambda: pick(_brick()[0], init_state(_brick()[0]), 0, steps=-3),
     "pick: steps must be >= 0"),
    ("init_state removed of another length",
     lambda: init_state(_brick()[0], removed=np.zeros(3, bool)), "removed must end in (1,)"),
    ("pile centre of 3 numbers", lambda: build_piles([([GREEN], (0.0, 0.0, 1.0))]),
     "the centre must be (x, y)"),
    ("noise on a frame of another size", lambda: add_depth_noise(
        jax.random.key(0), _brick()[2], Camera(jnp.asarray(K8), _brick()[1].T_world_cam, 6, 9)),
     "is not the camera's (6, 9)"),
    ("scene_sdf of 2-D points", lambda: scene_sdf(_brick()[0], _brick()[0].qpos0(),
                                                  np.zeros((4, 2))),
     "points must have shape (P, 3)"),
    ("visible_area min_cos 0", lambda: visible_area(_brick()[2], _brick()[1], 1, min_cos=0.0),
     "min_cos must be in (0, 1]"),
    ("rough ground spacing 0", lambda: rough_ground(spacing=0.0),
     "spacing and half sizes must be finite and > 0"),
]


@pytest.mark.parametrize("call, text", [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_bad_input_raises_a_clear_error(call, text):
    with pytest.raises(Exception) as err:  # ValueError, or equinox's for look_at's traced check
        call()
    assert text in str(err.value)
    assert isinstance(err.value, ValueError) or "EquinoxRuntimeError" in type(err.value).__name__


def test_good_specs_still_build():
    assert brick(GREEN, (0, 0, 0.1)).label == GREEN
    Camera(jnp.asarray(K), jnp.eye(4), 480, 640)
    DepthNoise(dropout=0.1, outliers=0.01)
    batch = Camera(jnp.stack([jnp.asarray(K)] * 2), jnp.stack([jnp.eye(4)] * 2), 480, 640)
    assert batch[1].K.shape == (3, 3)  # a batch of cameras is not checked as one


def test_there_are_thirty_cases_or_more():
    assert len(ERRORS) >= 30


@pytest.mark.parametrize("bad", ["fx < 0", "pose scaled by 2", "K NaN"])
def test_a_traced_camera_that_is_none_renders_nothing(bad):
    """Inside `jit` `Camera` cannot check its values: `render` then returns an empty frame
    rather than a mirrored or distorted one."""
    model, camera, frame = _brick()
    K, T = jnp.asarray(K8), camera.T_world_cam
    if bad == "fx < 0":
        K = K * jnp.asarray([[-1.0], [1], [1]])
    elif bad == "K NaN":
        K = K.at[0, 2].set(jnp.nan)
    else:
        T = T @ jnp.diag(jnp.asarray([2.0, 2, 2, 1]))
    fn = jax.jit(lambda K, T: render(model, model.qpos0(), Camera(K, T, 8, 8)))
    out = fn(K, T)
    assert not np.asarray(out.valid).any() and np.all(np.asarray(out.depth) == 0)
    good = fn(jnp.asarray(K8), camera.T_world_cam)  # the same program, a camera: the frame
    np.testing.assert_array_equal(np.asarray(good.valid), np.asarray(frame.valid))
    assert np.asarray(good.valid).any()
