"""Picking a brick from a settled scene, re-settling, and counting the bricks that fell.

`pick(model, state, index)` removes object `index` (parks and pins it, see
`scenes.physics`), simulates `steps` more steps, and compares every other present brick with an
un-picked control run of the same scene over the same steps: a brick *fell* when its centre
moved more than `threshold` metres, or it turned more than `angle_threshold` radians, relative to
the control. The control run cancels whatever the pile would have done anyway (a brick still
creeping or balancing after `settle`), which would otherwise be counted as falls. The number
of such bricks is Table 4.1's "Falls" column.

`index` is traced: picking a different brick never recompiles, and `pick` vmaps over scenes
and indices. Picking a static object, an object already removed or an index out of range
removes nothing and reports `valid = False` (no falls are counted; the scene still advances
`steps` steps).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from checks import is_concrete
from scenes.model import SceneModel
from scenes.physics import (
    SimState,
    _pin,
    object_positions,
    object_quaternions,
    quaternion_angle,
    simulate,
)

__all__ = ["PickResult", "moved_objects", "pick", "remove_object"]


class PickResult(eqx.Module):
    """`pick`'s result for one scene.

    **Fields:**

    - `state`: the scene after the pick and `steps` steps of re-settling.
    - `control`: the same scene after `steps` steps without the pick (the input state if
        `control=False`).
    - `displacement`: `float[n]`, each object's centre distance between `state` and `control`
        (metres; 0 for removed objects).
    - `rotation`: `float[n]`, the angle between their orientations (radians).
    - `moved`: `bool[n]`, the present free objects that fell (see the module docstring).
    - `falls`: `int[]`, how many fell.
    - `valid`: `bool[]`, whether `index` named a present free object.
    - `ok`: `bool[]`, both runs stayed healthy (else discard the result).
    """

    state: SimState
    control: SimState
    displacement: Float[Array, " n"]
    rotation: Float[Array, " n"]
    moved: Bool[Array, " n"]
    falls: Int[Array, ""]
    valid: Bool[Array, ""]
    ok: Bool[Array, ""]


def remove_object(model: SceneModel, state: SimState, index: Int[Array, ""] | int) -> SimState:
    """The state with object `index` removed (parked, at rest); a no-op for invalid indices."""
    index = jnp.asarray(index)
    n = model.n_objects
    inside = (index >= 0) & (index < n)
    hit = (jnp.arange(n) == index) & inside & jnp.asarray(np.asarray(model.free))
    removed = state.removed | hit
    qpos, qvel = _pin(model, state.qpos, state.qvel, removed)
    return SimState(qpos, qvel, removed, state.ok)


def moved_objects(
    model: SceneModel,
    a: SimState,
    b: SimState,
    *,
    threshold: float = 0.05,
    angle_threshold: float = 0.2,
):
    """Per object: displacement and rotation between two states of a scene, and which of the
    objects present in both moved beyond the thresholds."""
    present = ~a.removed & ~b.removed & jnp.asarray(np.asarray(model.free))
    disp = jnp.linalg.norm(
        object_positions(model, a.qpos) - object_positions(model, b.qpos), axis=-1
    )
    rot = quaternion_angle(object_quaternions(model, a.qpos), object_quaternions(model, b.qpos))
    disp = jnp.where(present, disp, 0.0)
    rot = jnp.where(present, rot, 0.0)
    moved = present & ((disp > threshold) | (rot > angle_threshold))
    return disp, rot, moved


def pick(
    model: SceneModel,
    state: SimState,
    index: Int[Array, ""] | int,
    *,
    steps: int | Int[Array, ""] = 500,
    threshold: float = 0.05,
    angle_threshold: float = 0.2,
    control: bool = True,
) -> PickResult:
    """Remove object `index`, re-settle for `steps` steps, and count the falls.

    **Arguments:**

    - `model`, `state`: one settled scene (vmap for a batch).
    - `index`: the object to pick (traced).
    - `steps`: re-settling steps (traced; 500 steps = 2.5 s at 5 ms).
    - `threshold`, `angle_threshold`: a brick fell if it moved more (m, rad) than the control.
    - `control`: run the un-picked control (static). Without it, falls are measured against
        the state before the pick, which counts creep as falls.

    **Returns:** a `PickResult`. **Raises:** `ValueError` for a concrete `steps` < 0.
    """
    if is_concrete(steps) and not int(steps) >= 0:
        raise ValueError(f"pick: steps must be >= 0, got {steps}")
    index = jnp.asarray(index)
    n = model.n_objects
    inside = (index >= 0) & (index < n)
    free = jnp.asarray(np.asarray(model.free))
    safe = jnp.clip(index, 0, n - 1)
    valid = inside & free[safe] & ~state.removed[safe]
    picked = remove_object(model, state, index)
    if control:
        both = jax.tree.map(lambda a, b: jnp.stack([a, b]), picked, state)
        after = jax.vmap(lambda s: simulate(model, s, steps))(both)
        after_pick = jax.tree.map(lambda x: x[0], after)
        reference = jax.tree.map(lambda x: x[1], after)
    else:
        after_pick = simulate(model, picked, steps)
        reference = state
    disp, rot, moved = moved_objects(
        model, after_pick, reference, threshold=threshold, angle_threshold=angle_threshold
    )
    moved = moved & valid
    ok = after_pick.ok & reference.ok
    return PickResult(
        after_pick, reference, disp, rot, moved, jnp.sum(moved).astype(jnp.int32), valid, ok
    )
