"""Picks: the magnet aimed at the believed brick, the pile re-settled, the falls counted.

`pick_brick` chooses the highest believed brick in reach (`nbv.select.choose_brick`), aims the
magnet at its believed top face and lifts the true brick it meets there when that lands within
`EpisodeSpec.grasp`'s tolerances (`nbv.grasp`); the physics re-settles the pile
(`scenes.picking.pick`) and counts the bricks that fell.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from nbv import status
from nbv.agent import AgentState, EpisodeSpec, scan_obstacles, true_height
from nbv.grasp import Grasp, grasp
from nbv.mapview import MapView
from nbv.select import choose_brick, pickable
from nbv.sensing import sensor_world
from nbv.tracks import remove_track, tracks_belief
from nbv.utility import BrickBelief, brick_reachable
from scenes.model import SceneModel
from scenes.picking import pick

__all__ = ["ObjectBox", "PickOutcome", "pick_brick"]


class ObjectBox(NamedTuple):
    """An object's box in the world: `centre` `float[3]`, world-from-object `rotation`
    `float[3, 3]`, full `extents` `float[3]` (metres)."""

    centre: Float[Array, "3"]
    rotation: Float[Array, "3 3"]
    extents: Float[Array, "3"]


class PickOutcome(NamedTuple):
    """`pick_brick`'s result: the new `state`; `success`; the true `brick` lifted (-1 none);
    the pick `status`; `falls`; `ok` (the physics stayed healthy); the `box` that leaves the
    map; the `grasp` against the truth; `attempted` (a believed brick was aimed at); and
    `forget`, derived (the `box` leaves the map)."""

    state: AgentState
    success: Bool[Array, ""]
    brick: Int[Array, ""]
    status: Int[Array, ""]
    falls: Int[Array, ""]
    ok: Bool[Array, ""]
    box: ObjectBox  # the lifted brick as believed, where it was grasped (unless `success`)
    grasp: Grasp
    attempted: Bool[Array, ""]

    @property
    def forget(self) -> Bool[Array, ""]:
        """The `box` leaves the map: the aimed brick was lifted, not one met early above it."""
        return self.success & ~self.grasp.early


def pick_brick(
    model: SceneModel, state: AgentState, spec: EpisodeSpec, view: MapView | None = None
) -> PickOutcome:
    """Pick the highest believed reachable brick (`choose_brick`) on its believed pose, re-settle
    the pile and count the falls. With the robot's map `view` (and `spec.cover_margin` not
    None), a brick under something the map shows above its top face is passed over while
    another is in reach (`choose_brick`). A failed pick's aim is remembered until a pick
    succeeds (`spec.aim_memory`), and the belief leaves out the bricks there
    (`nbv.select.pickable`).

    The magnet aims at the believed top-face centre and lifts the true brick it meets there
    when it lands within `spec.grasp`'s tolerances (`nbv.grasp.grasp`); otherwise the pick
    fails and the scene is unchanged. Either way the believed brick leaves the belief (a failed
    one is seen again if it is there) and a failure is recorded where the base stands, except
    when the magnet met a brick early (`Grasp.early`, something lay on the believed one) and
    lifted it: the robot then knows it holds another brick than the one it aimed at, keeps the
    aimed one in its belief and leaves its map to the next frames (`PickOutcome.forget` off).
    """
    robot = spec.robot
    sim = state.sim
    belief = state.belief
    choice = choose_brick(state.pose, belief, robot, view, spec.cover_margin,
                          spec.covered_fallback)
    b = jnp.maximum(choice.index, 0)
    world = sensor_world(model, sim)
    reach = brick_reachable(state.pose, BrickBelief(world.position, world.present), robot)
    g = grasp(
        belief.position[b],
        belief.rotation[b],
        belief.extents[b],
        world.position,
        world.rotation,
        world.extents,
        world.present,
        reach,
        choice.valid,
        spec.grasp,
    )
    success = g.success
    # lifted what lay on the believed brick: that one is still there, under it
    other = success & g.early
    index = jnp.where(success, g.brick, -1)
    result = pick(model, sim, index, steps=spec.pick_steps, threshold=spec.fall_threshold)
    falls = jnp.where(success, result.falls, 0)
    n = model.n_objects
    if state.tracks is None:
        # the oracle's slots are the bricks: the one aimed at and the one lifted leave
        slots = jnp.arange(n)
        gone = (choice.valid & ~other & (slots == b)) | (slots == index)
        belief = eqx.tree_at(lambda b_: b_.valid, belief, belief.valid & ~gone)
        tracks = None
    else:
        tracks = remove_track(state.tracks, jnp.where(choice.valid & ~other, b, -1))
        belief = tracks_belief(tracks, spec.tracking, spec.pick_uncovered)
    picked = state.picked | (jnp.arange(n) == index)
    failures = state.failures.add(state.pose[:2], ~success)
    failed_aims = state.failed_aims
    if failed_aims is not None:
        # remembered until a pick succeeds: the pile has changed, and the brick across a
        # failed one may be the one just lifted
        failed_aims = failed_aims.add(g.aim[:2], choice.valid & ~success)
        failed_aims = eqx.tree_at(lambda f: f.valid, failed_aims, failed_aims.valid & ~success)
    belief = pickable(
        belief, failed_aims, spec.aim_memory, spec.grasp if spec.predict_grasp else None
    )
    # The pile changed: the laser scans it again from where the base stands.
    obstacles = scan_obstacles(
        state.obstacles, true_height(model, result.state, spec.grid), state.pose, spec
    )
    new = AgentState(
        result.state,
        state.pose,
        belief,
        failures,
        picked,
        state.initial,
        obstacles,
        state.visited,
        tracks,
        failed_aims,
    )
    code = jnp.where(choice.valid & ~success, status.NO_REACHABLE_BRICK, choice.status)
    # what leaves the map with the lifted brick: its box as the robot believed it
    box = ObjectBox(state.belief.position[b], state.belief.rotation[b], state.belief.extents[b])
    return PickOutcome(
        new,
        success,
        index.astype(jnp.int32),
        code.astype(jnp.int32),
        falls.astype(jnp.int32),
        result.ok,
        box,
        g,
        choice.valid,
    )
