"""Simulation with MJX: step, settle a dropped pile, keep removed objects parked.

The state of one scene is a `SimState` (`qpos`, `qvel`, which objects are `removed`, and `ok`);
every function takes one scene and is vmapped by the caller over a batch (`jax.vmap(settle,
in_axes=(None, 0))(model, states)`), or sharded with `jax.sharding` along that batch axis. A
vmapped `lax.while_loop` runs until its last scene stops, and a finished scene keeps its state,
so a scene's result does not depend on the others in its batch.

**Removed objects** (picked bricks) are parked at `model.parking` (1 km away, out of every camera
and every contact) and pinned there after each step: their `qpos` is reset to the parking pose
and their `qvel` to zero. The removed set is a traced boolean mask, so removing another brick
never recompiles.

**Health** (`ok`): a scene is unhealthy when `qpos` or `qvel` is not finite, a speed exceeds
`MAX_SPEED` (50 m/s: a pile dropped from 2 m reaches about 6 m/s), or a present object's centre
falls below `MIN_Z` (-1 m: through the ground) or rises above `MAX_Z` (10 m: thrown by a
blown-up contact); `settle` checks the start too (a brick placed below the ground is not
settled into a plausible pile by the contact solver's kick). An unhealthy scene stops, keeps
its last healthy state (finite, or the model's `qpos0` if its input was not finite) and
reports `ok = False`: callers must discard it by that mask, nothing is dropped silently.

**Settled**: every `check_every` steps, the largest displacement of a present free object over
the window, divided by the window's duration, is below `lin_tol` (m/s), and the largest rotation
over the window below `ang_tol` (rad/s). Window averages are robust to contact jitter. A pile
can pass the test while a brick still creeps (or balances on an edge), so measure what a pick
changes against an un-picked control run (as `scenes.picking.pick` does), not against zero
motion. With too few MJX contacts kept (`ContactSettings.max_contact_points`), settled piles
creep by decimetres: keep the default.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from checks import check_count, is_concrete
from scenes import _mjx
from scenes._mjx import mjx
from scenes.model import SceneModel, object_masks

__all__ = [
    "MAX_SPEED",
    "MAX_Z",
    "MIN_Z",
    "SettleResult",
    "SimState",
    "init_state",
    "object_positions",
    "object_quaternions",
    "quaternion_angle",
    "settle",
    "simulate",
]

MAX_SPEED = 50.0
MIN_Z = -1.0
# no brick of a pile scene is this high: one that is has been thrown by a blown-up contact
MAX_Z = 10.0


class SimState(eqx.Module):
    """The state of one scene (a batch: a leading axis on every field).

    **Fields:**

    - `qpos`: `float[nq]`, MuJoCo generalised positions (per free object: position, then the
        quaternion `(w, x, y, z)`).
    - `qvel`: `float[nv]`, generalised velocities.
    - `removed`: `bool[n]`, objects taken out of the scene (parked, pinned).
    - `ok`: `bool[]`, False once the scene went unhealthy (see the module docstring).
    """

    qpos: Float[Array, " nq"]
    qvel: Float[Array, " nv"]
    removed: Bool[Array, " n"]
    ok: Bool[Array, ""]


class SettleResult(eqx.Module):
    """`settle`'s result: the final `state`, whether it `settled` and after how many `steps`."""

    state: SimState
    settled: Bool[Array, ""]
    steps: Int[Array, ""]


def init_state(
    model: SceneModel,
    qpos: ArrayLike | None = None,
    qvel: ArrayLike | None = None,
    removed: ArrayLike | None = None,
) -> SimState:
    """A `SimState` from `qpos` (default the model's), zero `qvel`, nothing removed.

    Pure and vmappable over `qpos`; `ok` is False for non-finite input.
    """
    qpos = model.qpos0() if qpos is None else jnp.asarray(qpos)
    dtype = model.mjx_model.qpos0.dtype
    qpos = qpos.astype(dtype)
    qvel = jnp.zeros(model.nv, dtype) if qvel is None else jnp.asarray(qvel, dtype)
    removed = jnp.zeros(model.n_objects, bool) if removed is None else jnp.asarray(removed, bool)
    if qpos.shape[-1:] != (model.nq,) or qvel.shape[-1:] != (model.nv,):
        raise ValueError(
            f"qpos/qvel must end in ({model.nq},)/({model.nv},); got {qpos.shape}, {qvel.shape}"
        )
    if removed.shape[-1:] != (model.n_objects,):
        raise ValueError(f"removed must end in ({model.n_objects},) (one flag an object), got "
                         f"{removed.shape}")
    ok = jnp.all(jnp.isfinite(qpos), axis=-1) & jnp.all(jnp.isfinite(qvel), axis=-1)
    return SimState(qpos, qvel, removed, ok)


# --------------------------------------------------------------------------------------------
# Per-object views of qpos


def _free_index(model: SceneModel) -> tuple[np.ndarray, np.ndarray]:
    idx = model.free_objects
    adr = np.asarray(model.qpos_adr)[idx]
    return idx, adr


def object_positions(model: SceneModel, qpos: Float[Array, " nq"]) -> Float[Array, "n 3"]:
    """World positions of all objects' centres (static objects: their fixed pose)."""
    pos = model.init_pose[:, :3]
    idx, adr = _free_index(model)
    if len(idx):
        pos = pos.at[idx].set(qpos[adr[:, None] + np.arange(3)])
    return pos


def object_quaternions(model: SceneModel, qpos: Float[Array, " nq"]) -> Float[Array, "n 4"]:
    """World orientations `(w, x, y, z)` of all objects, normalised."""
    quat = model.init_pose[:, 3:]
    idx, adr = _free_index(model)
    if len(idx):
        quat = quat.at[idx].set(qpos[adr[:, None] + 3 + np.arange(4)])
    norm = jnp.linalg.norm(quat, axis=-1, keepdims=True)
    return quat / jnp.where(norm > 0, norm, 1.0)


def quaternion_angle(q1: Float[Array, "... 4"], q2: Float[Array, "... 4"]) -> Float[Array, "..."]:
    """The rotation angle (radians, in [0, pi]) between unit quaternions, sign-invariant."""
    dot = jnp.abs(jnp.sum(q1 * q2, axis=-1))
    # 2 atan2(|q1^-1 q2|_vec, |w|) is accurate for small angles, unlike 2 acos(dot).
    cross = jnp.sqrt(jnp.maximum(jnp.sum(q1 * q1, -1) * jnp.sum(q2 * q2, -1) - dot**2, 0.0))
    return 2.0 * jnp.arctan2(cross, dot)


def _parking_qpos(model: SceneModel) -> Float[Array, " nq"]:
    q = jnp.zeros(model.nq, model.mjx_model.qpos0.dtype)
    idx, adr = _free_index(model)
    if len(idx):
        pose = jnp.concatenate(
            [model.parking[idx], jnp.broadcast_to(jnp.array([1.0, 0, 0, 0]), (len(idx), 4))], 1
        )
        q = q.at[adr[:, None] + np.arange(7)].set(pose.astype(q.dtype))
    return q


def _pin(model: SceneModel, qpos, qvel, removed):
    """Reset removed objects to their parking pose, at rest."""
    qmask, vmask = object_masks(model)
    rq = jnp.any(removed[:, None] & qmask, axis=0)
    rv = jnp.any(removed[:, None] & vmask, axis=0)
    return jnp.where(rq, _parking_qpos(model), qpos), jnp.where(rv, 0.0, qvel)


def _healthy(model: SceneModel, qpos, qvel, removed) -> Bool[Array, ""]:
    finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
    slow = jnp.all(jnp.abs(qvel) < MAX_SPEED)
    z = object_positions(model, qpos)[:, 2]
    inside = jnp.all(((z > MIN_Z) & (z < MAX_Z)) | removed | ~np.asarray(model.free))
    return finite & slow & inside


def _data(model: SceneModel, qpos, qvel) -> mjx.Data:
    return _mjx.make_data(model.mjx_model).replace(qpos=qpos, qvel=qvel)


def _run(model: SceneModel, data: mjx.Data, removed, n_steps) -> mjx.Data:
    def body(_, d):
        d = _mjx.step(model.mjx_model, d)
        qpos, qvel = _pin(model, d.qpos, d.qvel, removed)
        return d.replace(qpos=qpos, qvel=qvel)

    return lax.fori_loop(0, n_steps, body, data)


def _sanitise(model: SceneModel, state: SimState) -> SimState:
    """Non-finite input replaced by the model's qpos0 at rest (ok stays False)."""
    finite = jnp.all(jnp.isfinite(state.qpos)) & jnp.all(jnp.isfinite(state.qvel))
    qpos = jnp.where(finite, state.qpos, model.qpos0().astype(state.qpos.dtype))
    qvel = jnp.where(finite, state.qvel, 0.0)
    return SimState(qpos, qvel, state.removed, state.ok & finite)


def simulate(model: SceneModel, state: SimState, n_steps: int | Int[Array, ""]) -> SimState:
    """Advance one scene by `n_steps` MJX steps (traced: no recompilation per count).

    Removed objects stay parked. An unhealthy result is rolled back to the input state with
    `ok = False`; a state that is already not ok is returned unchanged. **Raises:**
    `ValueError` for a concrete `n_steps` < 0 (a traced one is not checked).
    """
    if is_concrete(n_steps) and not int(n_steps) >= 0:
        raise ValueError(f"simulate: n_steps must be >= 0, got {n_steps}")
    state = _sanitise(model, state)
    qpos, qvel = _pin(model, state.qpos, state.qvel, state.removed)
    n = jnp.where(state.ok, jnp.asarray(n_steps, jnp.int32), 0)
    d = _run(model, _data(model, qpos, qvel), state.removed, n)
    healthy = _healthy(model, d.qpos, d.qvel, state.removed)
    ok = state.ok & healthy
    return SimState(jnp.where(ok, d.qpos, qpos), jnp.where(ok, d.qvel, qvel), state.removed, ok)


def settle(
    model: SceneModel,
    state: SimState,
    *,
    max_steps: int = 2000,
    check_every: int = 50,
    lin_tol: float = 0.01,
    ang_tol: float = 0.05,
) -> SettleResult:
    """Simulate one scene until its objects rest, at most `max_steps` steps.

    **Arguments:**

    - `model`, `state`: the scene (vmap over `state` for a batch).
    - `max_steps`: the step cap (static); at 5 ms, 2000 steps are 10 s.
    - `check_every`: steps per settle test window (static).
    - `lin_tol`, `ang_tol`: the largest mean speed (m/s) and angular speed (rad/s) over a
        window of every present free object, for the scene to count as settled.

    **Returns:** a `SettleResult`: the state at the end of the first settled window (or at the
    cap, or the last healthy window), `settled`, and the number of `steps` taken. **Raises:**
    `ValueError` for a `max_steps` < 0 or a `check_every` < 1 (which would loop forever).
    """
    max_steps = check_count(max_steps, "settle: max_steps", 0)
    check_every = check_count(check_every, "settle: check_every")
    state = _sanitise(model, state)
    qpos, qvel = _pin(model, state.qpos, state.qvel, state.removed)
    # a start that is already unhealthy (a brick below the ground, say) settles to nothing: it
    # is not ok, rather than ok after the contact solver has thrown it clear
    state = eqx.tree_at(lambda s_: s_.ok, state,
                        state.ok & _healthy(model, qpos, qvel, state.removed))
    window = check_every * model.settings.timestep
    present = ~state.removed & np.asarray(model.free)

    def cond(carry):
        _, steps, settled, ok = carry
        return ok & ~settled & (steps < max_steps)

    def body(carry):
        d, steps, _, _ = carry
        d_new = _run(model, d, state.removed, check_every)
        healthy = _healthy(model, d_new.qpos, d_new.qvel, state.removed)
        moved = jnp.linalg.norm(
            object_positions(model, d_new.qpos) - object_positions(model, d.qpos), axis=-1
        )
        turned = quaternion_angle(
            object_quaternions(model, d_new.qpos), object_quaternions(model, d.qpos)
        )
        still = jnp.all(jnp.where(present, moved < lin_tol * window, True)) & jnp.all(
            jnp.where(present, turned < ang_tol * window, True)
        )
        d_out = jax.tree.map(lambda a, b: jnp.where(healthy, a, b), d_new, d)
        return d_out, steps + check_every, healthy & still, healthy

    d0 = _data(model, qpos, qvel)
    d, steps, settled, ok = lax.while_loop(
        cond, body, (d0, jnp.int32(0), jnp.bool_(False), state.ok)
    )
    return SettleResult(SimState(d.qpos, d.qvel, state.removed, ok), settled & ok, steps)
