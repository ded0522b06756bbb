"""What the robot senses: the map camera's frame, and bricks through its perceiver.

`observe` renders the map's depth frame (`EpisodeSpec.robot`'s camera, with the sensor noise of
`EpisodeSpec.noise`). `see` updates what the robot knows of bricks after a look: with a
perceiver (`EpisodeSpec.perceiver`) it renders the perception frame (`perception_camera`, at
`EpisodeSpec.perception_size`), reads it (`nbv.perceivers`) and folds the detections into the
tracks (`nbv.tracks`), whose confirmed part is the belief; with ``perceiver=None``, the oracle
(an upper bound, no sensor), bricks whose object id covers enough pixels of the map frame are
known at their exact poses (`see_bricks`). `sensor_world` is what a modelled sensor interacts
with physically (a tag's printed pattern), `phantoms` a metric (believed bricks with no true
one near).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from nbv.perceivers import SensorWorld
from nbv.robot import camera_pose, intrinsics
from nbv.select import pickable
from nbv.tracks import tracks_belief, update_tracks
from nbv.utility import BrickBelief
from scenes import quat_to_matrix
from scenes.camera import Camera
from scenes.model import SceneModel
from scenes.noise import add_depth_noise
from scenes.physics import SimState, object_positions, object_quaternions
from scenes.render import render

if TYPE_CHECKING:
    from nbv.agent import AgentState, EpisodeSpec

__all__ = [
    "Frame",
    "observe",
    "oracle_belief",
    "perceive_bricks",
    "perception_camera",
    "phantoms",
    "see",
    "see_bricks",
    "sensor_world",
]


class Frame(eqx.Module):
    """A rendered observation: `depth` (0 = no return), `object` (brick index per pixel, -1
    none), camera `K` and `T_world_cam`."""

    depth: Float[Array, "H W"]
    object: Int[Array, "H W"]
    K: Float[Array, "3 3"]
    T_world_cam: Float[Array, "4 4"]


def observe(
    model: SceneModel, sim: SimState, pose: Float[Array, "3"], key: Array, spec: EpisodeSpec
) -> Frame:
    """Render the camera of base `pose` (depth 0 where there is no return), with the sensor
    noise of `spec.noise` (a `scenes.noise.DepthNoise`; none if None) drawn from `key`."""
    dtype = sim.qpos.dtype
    h, w = spec.robot.image_size
    K = intrinsics(spec.robot).astype(dtype)
    T = camera_pose(pose, spec.robot).astype(dtype)
    camera = Camera(K, T, h, w)
    frame = render(model, sim.qpos, camera, max_depth=float(spec.robot.far))
    if spec.noise is not None:
        frame = add_depth_noise(key, frame, camera, spec.noise)
    depth = jnp.where(frame.valid, frame.depth, 0.0)
    return Frame(depth, jnp.where(frame.valid, frame.object, -1), K, T)


def perception_camera(pose: Float[Array, "3"], spec: EpisodeSpec, dtype=None) -> Camera:
    """The camera of base `pose` at `spec.perception_size`: the map camera's pose and field of
    view (focal lengths scaled by the size ratio, principal point at the image centre)."""
    h, w = spec.perception_size
    h0, w0 = spec.robot.image_size
    robot = dataclasses.replace(
        spec.robot,
        fx=spec.robot.fx * (w / w0),
        fy=spec.robot.fy * (h / h0),
        image_size=(h, w),
    )
    dtype = pose.dtype if dtype is None else dtype
    K = intrinsics(robot).astype(dtype)
    return Camera(K, camera_pose(pose, robot).astype(dtype), h, w)


def sensor_world(model: SceneModel, sim: SimState) -> SensorWorld:
    """The bricks a modelled sensor interacts with physically (a tag's printed pattern)."""
    present = ~sim.removed & jnp.asarray(np.asarray(model.free))
    return SensorWorld(
        object_positions(model, sim.qpos),
        quat_to_matrix(object_quaternions(model, sim.qpos)),
        jnp.asarray(model.extents, sim.qpos.dtype),
        present,
    )


def perceive_bricks(
    model: SceneModel, state: AgentState, key: Array, spec: EpisodeSpec
) -> AgentState:
    """One perception frame from the base's camera: rendered at `spec.perception_size` with the
    depth noise of `spec.noise`, read by `spec.perceiver`, folded into the tracks; the belief
    becomes their confirmed part (`nbv.tracks.tracks_belief`)."""
    k_noise, k_read = jax.random.split(key)
    camera = perception_camera(state.pose, spec, state.sim.qpos.dtype)
    rgbd = render(model, state.sim.qpos, camera, max_depth=float(spec.robot.far))
    if spec.noise is not None:
        rgbd = add_depth_noise(k_noise, rgbd, camera, spec.noise)
    rgbd = eqx.tree_at(lambda f: f.depth, rgbd, jnp.where(rgbd.valid, rgbd.depth, 0.0))
    detections = spec.perceiver.perceive(rgbd, camera, sensor_world(model, state.sim), k_read)
    tracks = update_tracks(state.tracks, detections, camera, rgbd.depth, spec.tracking)
    belief = tracks_belief(tracks, spec.tracking, spec.pick_uncovered)
    return eqx.tree_at(lambda s_: (s_.tracks, s_.belief), state, (tracks, belief))


def see(
    model: SceneModel, state: AgentState, frame: Frame, key: Array, spec: EpisodeSpec
) -> AgentState:
    """What the robot learns of bricks from a look: through `spec.perceiver`
    (`perceive_bricks`; `frame`, the map's, is not read), or, with the oracle
    (``perceiver=None``), from `frame`'s object ids (`see_bricks`)."""
    if spec.perceiver is None:
        belief = see_bricks(model, state.belief, state.sim, frame, spec)
        state = eqx.tree_at(lambda s_: s_.belief, state, belief)
    else:
        state = perceive_bricks(model, state, key, spec)
    # what the planner and the pick may aim at (`nbv.select.pickable`)
    belief = pickable(
        state.belief,
        state.failed_aims,
        spec.aim_memory,
        spec.grasp if spec.predict_grasp else None,
    )
    return eqx.tree_at(lambda s_: s_.belief, state, belief)


def phantoms(model: SceneModel, state: AgentState, spec: EpisodeSpec) -> Int[Array, ""]:
    """Believed bricks with no present true brick within `spec.tracking.gate` of their centre."""
    world = sensor_world(model, state.sim)
    d = state.belief.position[:, None, :] - world.position[None, :, :]
    near = (jnp.sum(d * d, -1) <= jnp.asarray(spec.tracking.gate) ** 2) & world.present[None, :]
    return jnp.sum(state.belief.valid & ~jnp.any(near, axis=1)).astype(jnp.int32)


def see_bricks(
    model: SceneModel, belief: BrickBelief, sim: SimState, frame: Frame, spec: EpisodeSpec
) -> BrickBelief:
    """The oracle (``perceiver=None``, an upper bound): bricks whose object id covers enough
    pixels of `frame` (`min_brick_pixels`) become known at their current true pose."""
    n = model.n_objects
    counts = jnp.sum(frame.object.reshape(-1)[:, None] == jnp.arange(n)[None, :], axis=0)
    seen = (counts >= spec.min_brick_pixels) & ~sim.removed
    now = oracle_belief(model, sim, seen, spec)
    updated = jax.tree.map(
        lambda new, old: jnp.where(seen.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
        now,
        belief,
    )
    return eqx.tree_at(lambda b: b.valid, updated, (belief.valid | seen) & ~sim.removed)


def oracle_belief(
    model: SceneModel, sim: SimState, valid: Bool[Array, " n"], spec: EpisodeSpec
) -> BrickBelief:
    """The oracle's belief: every object at its current true pose, the `valid` ones known
    (footprints too with `spec.pick_uncovered`). Slots are the scene's objects."""
    position = object_positions(model, sim.qpos)
    rotation = quat_to_matrix(object_quaternions(model, sim.qpos))
    extents = jnp.asarray(model.extents, position.dtype)
    if not spec.pick_uncovered:
        return BrickBelief(position, valid, None, None, rotation, extents)
    return BrickBelief.from_poses(position, rotation, extents, valid)
