"""Brick piles: random drop poses from a key, and the thesis' pile scenarios.

**Drop poses** (`drop_qpos`): the bricks of a pile are stacked in layers, bottom-up, a pyramid of
counts (6, 5, 4, 3, 2 for 20 bricks). The bricks of a layer lie side by side, 0.3 m apart centre
to centre (0.1 m gaps), along a layer direction that turns by about 90 degrees from layer to
layer (plus a uniform +-0.4 rad), so a settled pile is a loose criss-cross heap; each layer is
shifted by up to `spread` metres, each brick by up to 0.15 m along its length, turned by up to
0.05 rad and tilted by up to 0.05 rad about its other axes, and which brick takes which slot is a
random permutation. Layers start `gap` metres apart, so nothing overlaps at the start; the pile
then falls and settles under `scenes.physics.settle`. Everything is drawn from one `jax.random`
key, and `drop_qpos` vmaps over keys.

**Scenarios** (the thesis' Gazebo worlds are not published; the layouts here are our stand-ins,
with the thesis' brick classes, counts of the order it states and its camera placements):

- `fig4_4_scenario(k)`, k = 1, 2, 3 (Figure 4.4, Chapter 4's three simulated worlds of brick
  piles on flat ground, each pile about 4 m^2): 20 mixed bricks (8 green, 7 blue, 5 orange) in
  one pile (k = 1), two piles of 10 (k = 2) or three piles of 7, 7 and 6 (k = 3).
- `fig5_6_scenario(k)`, k = 1..5 (Figure 5.6, System 1's five scenarios): a small pile of six
  green bricks (4 + 2 layers) centred on Table 5.1's ground-truth centroid of scenario k, its
  first layer along Table 5.2's ground-truth yaw, a D435 on the mobile base 2 m in front.
- `coloured_piles()` (section 5.3.1.2): three piles of six green, six blue and six orange
  bricks, 4 m apart, each seen from three viewpoints.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from scenes._geometry import quat_to_matrix
from scenes.bricks import BLUE, GREEN, ORANGE
from scenes.camera import Camera, look_at, realsense_d435
from scenes.model import (
    DEFAULT_SETTINGS,
    ContactSettings,
    HeightField,
    SceneModel,
    brick,
    build_scene,
)

__all__ = [
    "PileLayout",
    "Scenario",
    "brick_model",
    "build_piles",
    "coloured_piles",
    "drop_qpos",
    "fig4_4_scenario",
    "fig5_6_scenario",
    "pyramid_layers",
    "quat_from_euler",
]

PITCH = 0.3  # centre-to-centre spacing of bricks within a layer (m)
ALONG = 0.15  # random shift along a brick's length (m)
YAW_JITTER = 0.05
TILT = 0.05
LAYER_TURN = 0.4


class PileLayout(NamedTuple):
    """Where one pile is dropped: its bricks (object indices), centre and randomness.

    - `objects`: indices into the scene's objects (free boxes).
    - `centre`: `(x, y)` of the pile in metres.
    - `spread`: random shift of each layer (m).
    - `gap`: vertical gap between layers at the drop (m).
    - `layers`: bricks per layer, bottom-up (default `pyramid_layers(len(objects))`).
    - `yaw`: the first layer's direction (radians); `None` draws it from the key.
    """

    objects: tuple[int, ...]
    centre: tuple[float, float]
    spread: float = 0.15
    gap: float = 0.12
    layers: tuple[int, ...] | None = None
    yaw: float | None = None


class Scenario(NamedTuple):
    """A named scene: the model, its piles (drop layouts) and cameras to view it with."""

    name: str
    model: SceneModel
    piles: tuple[PileLayout, ...]
    cameras: Camera
    description: str


def pyramid_layers(n: int) -> tuple[int, ...]:
    """Bricks per layer, bottom-up: k, k - 1, ... with the smallest k that holds n."""
    if n < 1:
        raise ValueError(f"a pile needs at least one brick, got {n}")
    k = math.ceil((math.sqrt(8 * n + 1) - 1) / 2)
    layers, left = [], n
    while left > 0:
        layers.append(min(k, left))
        left -= layers[-1]
        k = max(k - 1, 1)
    return tuple(layers)


def quat_from_euler(roll, pitch, yaw):
    """Quaternion `(w, x, y, z)` of the intrinsic z-y'-x'' rotation (yaw, then pitch, roll)."""
    cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    cy, sy = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def _ground_top(model: SceneModel):
    return 0.0 if model.hfield is None else jnp.max(model.hfield)


def _pile_poses(key, structure, values, extents, z0):
    """Positions (m, 3) and quaternions (m, 4) of one pile's bricks (`extents` (m, 3)).

    `structure` = (objects, layers, draw_yaw) is static; `values` = (x, y, spread, gap, yaw) is
    traced, so piles that differ only in where they stand share one compilation.
    """
    objects, layers, draw_yaw = structure
    m = len(objects)
    layers = layers or pyramid_layers(m)
    if sum(layers) != m:
        raise ValueError(f"layers {layers} do not hold the pile's {m} bricks")
    centre, spread, gap = values[:2], values[2], values[3]
    slot_layer = np.repeat(np.arange(len(layers)), layers)
    slot_j = np.concatenate([np.arange(c) - (c - 1) / 2 for c in layers])
    k_perm, k_yaw, k_turn, k_off, k_along, k_jit, k_tilt = jax.random.split(key, 7)
    n_layers = len(layers)
    yaw0 = jax.random.uniform(k_yaw, (), minval=0.0, maxval=math.pi) if draw_yaw else values[4]
    turn = jax.random.uniform(k_turn, (n_layers,), minval=-LAYER_TURN, maxval=LAYER_TURN)
    turn = turn.at[0].set(0.0)
    layer_yaw = yaw0 + np.arange(n_layers) * (math.pi / 2) + turn
    offset = jax.random.uniform(k_off, (n_layers, 2), minval=-1.0, maxval=1.0) * spread
    slot = jax.random.permutation(k_perm, m)  # brick i takes slot slot[i]
    lyr = jnp.asarray(slot_layer)[slot]
    j = jnp.asarray(slot_j)[slot]
    yaw = layer_yaw[lyr]
    along = jax.random.uniform(k_along, (m,), minval=-ALONG, maxval=ALONG)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    # Along the layer direction (c, s) by `along`, across it (-s, c) by the slot offset.
    xy = (
        centre[None, :]
        + offset[lyr]
        + jnp.stack([c * along - s * j * PITCH, s * along + c * j * PITCH], axis=-1)
    )
    jitter = jax.random.uniform(k_jit, (m,), minval=-YAW_JITTER, maxval=YAW_JITTER)
    tilt = jax.random.uniform(k_tilt, (m, 2), minval=-TILT, maxval=TILT)
    quat = quat_from_euler(tilt[:, 0], tilt[:, 1], yaw + jitter)
    # Vertical half extent of each tilted brick; a layer is as tall as its tallest brick, and
    # starts `gap` above the top of the layer below.
    half_z = jnp.sum(jnp.abs(quat_to_matrix(quat)[:, 2, :]) * extents / 2, axis=-1)
    layer_h = jax.ops.segment_max(2 * half_z, lyr, num_segments=n_layers)
    base = z0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum(layer_h + gap)[:-1]])
    z = base[lyr] + half_z + 0.01
    return jnp.concatenate([xy, z[:, None]], axis=-1), quat


def drop_qpos(
    key: PRNGKeyArray, model: SceneModel, piles: Sequence[PileLayout]
) -> Float[Array, " nq"]:
    """Random drop poses for the piles of a scene, as `qpos` (vmap over `key` for a batch).

    Objects in no pile keep the model's initial pose. See the module docstring. Jitted: the
    piles' objects and layers are static, their centres, spreads, gaps and yaws traced.
    """
    piles = tuple(piles)
    for p in piles:
        if not all(model.free[i] for i in p.objects):
            raise ValueError("piles may hold only free objects")
    structure = tuple(
        (tuple(int(i) for i in p.objects), tuple(p.layers) if p.layers else None, p.yaw is None)
        for p in piles
    )
    values = jnp.asarray(
        [[p.centre[0], p.centre[1], p.spread, p.gap, p.yaw or 0.0] for p in piles] or [[0.0] * 5]
    )
    return _drop_qpos(key, model, values, structure=structure)


@functools.partial(jax.jit, static_argnames=("structure",))
def _drop_qpos(key, model: SceneModel, values, structure):
    qpos = model.qpos0()
    z0 = _ground_top(model) + 0.01
    for k, pile, vals in zip(
        jax.random.split(key, len(structure)), structure, values, strict=False
    ):
        idx = np.asarray(pile[0], int)
        if len(idx) == 0:
            continue
        pos, quat = _pile_poses(k, pile, vals, model.extents[idx], z0)
        adr = np.asarray(model.qpos_adr)[idx]
        qpos = qpos.at[adr[:, None] + np.arange(3)].set(pos.astype(qpos.dtype))
        qpos = qpos.at[adr[:, None] + 3 + np.arange(4)].set(quat.astype(qpos.dtype))
    return qpos


@functools.lru_cache(maxsize=16)
def _cached_brick_model(classes: tuple[int, ...], settings: ContactSettings) -> SceneModel:
    return _brick_model(classes, None, settings)


def _brick_model(classes, ground, settings) -> SceneModel:
    # qpos0: the bricks side by side on the ground along y, 0.3 m apart (no overlap).
    top = 0.0 if ground is None else float(np.max(ground.heights))
    objects = [
        brick(int(c), pos=(0.0, PITCH * (j - (len(classes) - 1) / 2), top + 0.11))
        for j, c in enumerate(classes)
    ]
    return build_scene(objects, ground=ground, settings=settings)


def brick_model(
    classes: Sequence[int],
    *,
    ground: HeightField | None = None,
    settings: ContactSettings = DEFAULT_SETTINGS,
) -> SceneModel:
    """A scene of free bricks of the given classes, in that order (`qpos0`: a row on the
    ground). On flat ground the model is cached: scenes with the same bricks share it, and so
    every jitted function compiled for it."""
    classes = tuple(int(c) for c in classes)
    if ground is None:
        return _cached_brick_model(classes, settings)
    return _brick_model(classes, ground, settings)


def build_piles(
    piles: Sequence[tuple[Sequence[int], tuple[float, float]]],
    *,
    ground: HeightField | None = None,
    settings: ContactSettings = DEFAULT_SETTINGS,
    spread: float = 0.15,
) -> tuple[SceneModel, tuple[PileLayout, ...]]:
    """A scene of brick piles: for each pile, its brick classes and `(x, y)` centre.

    The model holds the bricks sorted by class (so worlds with the same bricks share one
    model); each `PileLayout` lists its bricks' indices, for `drop_qpos`.
    """
    for i, (_, centre) in enumerate(piles):
        c = np.asarray(centre, np.float64)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"pile {i}: the centre must be (x, y), 2 finite numbers, got "
                             f"{centre}")
    flat = [(int(c), p) for p, (classes, _) in enumerate(piles) for c in classes]
    order = sorted(range(len(flat)), key=lambda i: flat[i][0])  # stable: by class
    model = brick_model([flat[i][0] for i in order], ground=ground, settings=settings)
    members = [[] for _ in piles]
    for index, i in enumerate(order):
        members[flat[i][1]].append(index)
    layouts = tuple(
        PileLayout(tuple(mem), tuple(map(float, centre)), spread)
        for mem, (_, centre) in zip(members, piles, strict=True)
    )
    return model, layouts


def _mixed(n_green: int, n_blue: int, n_orange: int) -> list[int]:
    return [GREEN] * n_green + [BLUE] * n_blue + [ORANGE] * n_orange


def _ring_cameras(centres, *, distance, height, per_pile, camera: Camera, look_z=0.2) -> Camera:
    poses = []
    for cx, cy in centres:
        for a in np.linspace(0, 2 * math.pi, per_pile, endpoint=False) + math.pi / 4:
            eye = (cx + distance * math.cos(a), cy + distance * math.sin(a), height)
            poses.append(look_at(eye, (cx, cy, look_z)))
    K = jnp.broadcast_to(camera.K, (len(poses), 3, 3))
    return Camera(K, jnp.stack(poses), camera.height, camera.width)


def fig4_4_scenario(
    k: int,
    *,
    ground: HeightField | None = None,
    settings: ContactSettings = DEFAULT_SETTINGS,
    height: int = 240,
    width: int = 320,
) -> Scenario:
    """Figure 4.4's simulated world `k` (1, 2 or 3): 20 mixed bricks in 1, 2 or 3 piles."""
    mix = {
        1: [(_mixed(8, 7, 5), (0.0, 0.0))],
        2: [(_mixed(4, 4, 2), (-2.0, 0.0)), (_mixed(4, 3, 3), (2.0, 0.0))],
        3: [
            (_mixed(3, 2, 2), (-2.2, -1.2)),
            (_mixed(3, 2, 2), (2.2, -1.2)),
            (_mixed(2, 3, 1), (0.0, 2.2)),
        ],
    }
    if k not in mix:
        raise ValueError(f"Figure 4.4 has scenarios 1, 2, 3; got {k!r}")
    model, layouts = build_piles(mix[k], ground=ground, settings=settings, spread=0.2)
    centres = [c for _, c in mix[k]]
    cams = _ring_cameras(
        centres,
        distance=3.0,
        height=1.6,
        per_pile=2,
        camera=realsense_d435(height=height, width=width),
    )
    return Scenario(
        f"fig4_4_case{k}",
        model,
        layouts,
        cams,
        f"Fig. 4.4 case {k}: 20 bricks (8 green, 7 blue, 5 orange) in {len(centres)} pile(s)",
    )


# Table 5.1 / 5.2: ground-truth centroid (x, y) and yaw of the selected brick per scenario.
FIG5_6_CENTRES = ((-5.3, 5.5), (-5.7, 4.9), (-5.2, 4.3), (-4.6, 4.2), (-4.6, 4.8))
FIG5_6_YAWS = (0.5, 1.7, 2.8, 0.6, -1.5)


def fig5_6_scenario(
    k: int,
    *,
    settings: ContactSettings = DEFAULT_SETTINGS,
    height: int = 480,
    width: int = 640,
) -> Scenario:
    """Figure 5.6's scenario `k` (1..5): six green bricks seen by a D435 on the mobile base."""
    if k not in range(1, 6):
        raise ValueError(f"Figure 5.6 has scenarios 1..5; got {k!r}")
    centre = FIG5_6_CENTRES[k - 1]
    model, (layout,) = build_piles([([GREEN] * 6, centre)], settings=settings, spread=0.1)
    layout = layout._replace(layers=(4, 2), yaw=FIG5_6_YAWS[k - 1])
    # The base faces the pile from 2 m, towards the world origin; camera 0.5 m above ground.
    d = -np.asarray(centre) / np.linalg.norm(centre)
    eye = (centre[0] + 2.0 * d[0], centre[1] + 2.0 * d[1], 0.5)
    cam = realsense_d435(height=height, width=width)
    cams = Camera(cam.K[None], look_at(eye, (centre[0], centre[1], 0.15))[None], height, width)
    return Scenario(
        f"fig5_6_scenario{k}",
        model,
        (layout,),
        cams,
        f"Fig. 5.6 scenario {k}: six green bricks around ({centre[0]}, {centre[1]})",
    )


def coloured_piles(
    *,
    settings: ContactSettings = DEFAULT_SETTINGS,
    height: int = 480,
    width: int = 640,
    per_pile: int = 3,
) -> Scenario:
    """Section 5.3.1.2: piles of six green, six blue and six orange bricks, 4 m apart."""
    piles = [([GREEN] * 6, (-5.2, 4.7)), ([BLUE] * 6, (-5.2, 0.7)), ([ORANGE] * 6, (-5.2, -3.3))]
    model, layouts = build_piles(piles, settings=settings, spread=0.1)
    layouts = tuple(p._replace(layers=(4, 2)) for p in layouts)
    cams = _ring_cameras(
        [c for _, c in piles],
        distance=2.5,
        height=1.2,
        per_pile=per_pile,
        camera=realsense_d435(height=height, width=width),
    )
    return Scenario(
        "coloured_piles",
        model,
        layouts,
        cams,
        "Section 5.3.1.2: green, blue and orange piles of six bricks each",
    )
