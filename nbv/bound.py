"""What a robot that knew the scene exactly could pick: an upper bound for the loop's bricks %.

The loop's bricks are limited by three things: what it knows (its perceiver and views), where
its base can stand (the pile's contour rings) and what the magnet can lift there (`nbv.grasp`:
the line at the aim must meet the aimed brick's own top face, near its centre, and the brick's
centre must lie in the arm's reach). `pick_bound` removes the first: every cycle it knows every
present brick's true pose and picks, by the loop's own order (the highest first), a brick that

- the magnet aimed at its true top-face centre lifts (`nbv.select.liftable` with the true
  boxes as the world: no other brick's face lies on that line above it, far off its centre,
  the face is not tilted beyond `max_tilt`), and
- some candidate base pose of the loop's rings reaches (`scene_candidates` on the true height
  map, every cell known, at `spec.candidates.standoff` and each `spec.close_in` stand-off;
  `brick_reachable` of the true centre);

then the physics re-settles the pile (`scenes.picking.pick`) and the falls are counted. It takes
no cycle to look or to drive, drives through nothing, and never fails a pick, so with the loop's
cycle budget it bounds what the loop's order, rings, arm and magnet allow: a loop that picks
fewer bricks lost them to perception or planning; the bricks the bound leaves are out of the
magnet's or the arm's reach whatever is known. It is an oracle for metrics, never for the
robot's decisions. Single scene and pure; `vmap` over scenes.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int

from nbv.agent import EpisodeSpec, true_height
from nbv.candidates import scene_candidates
from nbv.select import liftable
from nbv.sensing import sensor_world
from nbv.utility import BrickBelief, brick_reachable
from scenes.model import SceneModel
from scenes.physics import SimState, object_positions
from scenes.picking import pick

__all__ = ["PickBound", "pick_bound", "pickable_now"]


class PickBound(eqx.Module):
    """`pick_bound`'s result (leading axis ``[cycle]``, then any batch axes of a `vmap`).

    **Fields:** `brick` `int[T]` (the brick picked each cycle, -1 none); `pickable` `int[T]`
    (how many bricks were liftable and in reach before that pick); `falls` `int[T]`;
    `healthy` `bool[T]` (the physics stayed healthy); `picked` `bool[n]` (every brick picked
    by the end); `initial` `bool[n]` (the bricks present at the start).
    """

    brick: Int[Array, " T"]
    pickable: Int[Array, " T"]
    falls: Int[Array, " T"]
    healthy: Bool[Array, " T"]
    picked: Bool[Array, " n"]
    initial: Bool[Array, " n"]

    @property
    def bricks_percent(self) -> Array:
        """The share of the initial bricks picked by the end, in percent."""
        return 100.0 * jnp.sum(self.picked & self.initial, -1) / jnp.maximum(
            jnp.sum(self.initial, -1), 1
        )


def pickable_now(model: SceneModel, sim: SimState, spec: EpisodeSpec) -> Bool[Array, " n"]:
    """The present bricks that the magnet, aimed at the true top face, lifts (`nbv.select
    .liftable`, the true boxes as the world) and that a base pose of the loop's rings reaches
    (module docstring)."""
    world = sensor_world(model, sim)
    dtype = world.position.dtype
    height = true_height(model, sim, spec.grid)
    known = jnp.ones_like(height)
    standoffs = jnp.asarray((spec.candidates.standoff, *spec.close_in), dtype)

    def ring(d):
        cands = scene_candidates(
            spec.grid, height, known, max_piles=spec.max_piles,
            spec=eqx.tree_at(lambda c: c.standoff, spec.candidates, d),
        )
        truth = BrickBelief(world.position, world.present)
        reach = jax.vmap(lambda pose: brick_reachable(pose, truth, spec.robot))(cands.pose)
        return jnp.any(reach & cands.valid[:, None], axis=0)

    reached = jnp.any(jax.vmap(ring)(standoffs), axis=0)
    # the magnet aimed at each true top face, the true boxes the world (`liftable`): a brick
    # met early above the aimed one and lifted is higher, so the highest-first pick takes it
    truth = BrickBelief(world.position, world.present, rotation=world.rotation,
                        extents=world.extents)
    return liftable(truth, spec.grasp).valid & reached


def pick_bound(
    model: SceneModel, sim: SimState, spec: EpisodeSpec, cycles: int | None = None
) -> PickBound:
    """Pick, each of `cycles` cycles (static; default `spec.cycles`), the highest brick that
    `pickable_now` allows, re-settling the pile after each (`spec.pick_steps`,
    `spec.fall_threshold`); nothing once none is pickable.

    **Arguments:** `model`, a settled `sim` (one scene), the loop's `spec` (grid, rings, robot,
    grasp tolerances, pile count, physics steps).

    **Returns:** a `PickBound`.
    """
    cycles = spec.cycles if cycles is None else cycles
    n = model.n_objects
    initial = sensor_world(model, sim).present

    def step(carry, _):
        sim, picked = carry
        ok = pickable_now(model, sim, spec)
        z = object_positions(model, sim.qpos)[:, 2]
        index = jnp.where(jnp.any(ok), jnp.argmax(jnp.where(ok, z, -jnp.inf)), -1)
        result = pick(model, sim, index, steps=spec.pick_steps, threshold=spec.fall_threshold)
        sim = jax.tree.map(lambda new, old: jnp.where(index >= 0, new, old), result.state, sim)
        picked = picked | (jnp.arange(n) == index)
        falls = jnp.where(index >= 0, result.falls, 0)
        out = (index.astype(jnp.int32), jnp.sum(ok).astype(jnp.int32),
               falls.astype(jnp.int32), result.ok | (index < 0))
        return (sim, picked), out

    (_, picked), (brick, count, falls, healthy) = jax.lax.scan(
        step, (sim, jnp.zeros(n, bool)), None, length=cycles
    )
    return PickBound(brick, count, falls, healthy, picked, initial)
