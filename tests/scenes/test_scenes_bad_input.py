"""Bad input to `scenes` that needs no physics: object specs, cameras and sensor noise refuse
what they cannot be, by name (settling's health is tested in `test_physics.py`)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from scenes import GREEN, Camera, DepthNoise, brick, build_piles, build_scene, look_at
from scenes.model import primitive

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
