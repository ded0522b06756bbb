"""The base's motion: driving round a pile to the chosen view, stopping for what the laser saw.

`drive` moves the base from its pose to the selection along the first open path round the pile
(`EpisodeSpec.detours`: direct, bulged outwards, the long way round; the stand-off kept off the
mapped contour), scanning with the base's laser at every path sample and stopping before a step
onto a seen obstacle; collisions are judged against the true pile (see `nbv.episode`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from nbv.agent import scan_obstacles
from nbv.candidates import Candidates
from nbv.metrics import base_collides, base_overlap
from nbv.select import Selection

if TYPE_CHECKING:
    from nbv.agent import AgentState, EpisodeSpec

__all__ = ["drive", "paths"]


def paths(
    start: Float[Array, "2"],
    target: Float[Array, "3"],
    centre: Float[Array, "2"],
    index: Int[Array, ""],
    candidates: Candidates,
    spec: EpisodeSpec,
) -> Float[Array, "P N 2"]:
    """The base's paths round the pile from `start` to `target`: first the direct one (polar
    coordinates about `centre` interpolated the shortest way round, kept the stand-off off
    the mapped contour), then, for each of `spec.detours`, that path bulged outwards by up to
    that many metres (``+ b sin(π s)``), then the same going the long way round."""
    d0, d1 = start - centre, target[:2] - centre
    r0, r1 = jnp.linalg.norm(d0), jnp.linalg.norm(d1)
    a0, a1 = jnp.arctan2(d0[1], d0[0]), jnp.arctan2(d1[1], d1[0])
    short = jnp.arctan2(jnp.sin(a1 - a0), jnp.cos(a1 - a0))
    s = (jnp.arange(spec.path_samples) + 1.0) / spec.path_samples
    # The mapped contour of the target's pile, by angle about its centre.
    own = (candidates.pile == candidates.pile[index]) & candidates.exists
    rel = candidates.contour - centre[None, :]
    c_angle = jnp.arctan2(rel[:, 1], rel[:, 0])
    c_radius = jnp.linalg.norm(rel, axis=-1)

    def clearance(angle):
        gap = jnp.abs(jnp.arctan2(jnp.sin(c_angle - angle), jnp.cos(c_angle - angle)))
        nearest_point = jnp.argmin(jnp.where(own, gap, jnp.inf))
        return jnp.where(jnp.any(own), c_radius[nearest_point] + spec.candidates.standoff, 0.0)

    def one(da, bulge):
        a = a0 + s * da
        r = jnp.maximum(r0 + s * (r1 - r0), jax.vmap(clearance)(a)) + bulge * jnp.sin(jnp.pi * s)
        r = r.at[-1].set(r1)  # the path ends at the candidate itself
        return centre[None, :] + jnp.stack([r * jnp.cos(a), r * jnp.sin(a)], -1)

    bulges = jnp.asarray((0.0, *spec.detours), start.dtype)
    if not spec.detours:
        return one(short, bulges[0])[None]
    long = short - jnp.sign(short) * 2 * jnp.pi
    turns = jnp.concatenate(
        [jnp.broadcast_to(short, bulges.shape), jnp.broadcast_to(long, bulges.shape)]
    )
    return jax.vmap(one)(turns, jnp.concatenate([bulges, bulges]))


def _steps_blocked(here: Int[Array, "..."], there: Int[Array, "..."]) -> Bool[Array, "..."]:
    """Whether a step is blocked, from a base disc with `here` samples on seen obstacles
    (`base_overlap`) to one with `there`: it is when it steps onto one, unless the base
    already stands on one and the step does not take it deeper (a brick rolled against the
    base must not pin it for good)."""
    return (there > 0) & ((here == 0) | (there > here))


def _path_open(
    obstacles: Bool[Array, "H W"],
    start: Float[Array, "2"],
    path: Float[Array, "N 2"],
    spec: EpisodeSpec,
) -> Bool[Array, ""]:
    """Whether no step of `path` from `start` is blocked by the obstacles seen so far."""
    seen = obstacles.astype(path.dtype)
    points = jnp.concatenate([start[None], path])
    overlap = jax.vmap(
        lambda p: base_overlap(spec.grid, seen, p, spec.robot.base_radius, level=0.5)
    )(points)
    return ~jnp.any(_steps_blocked(overlap[:-1], overlap[1:]))


def drive(
    state: AgentState,
    selection: Selection,
    candidates: Candidates,
    truth: Float[Array, "H W"],
    spec: EpisodeSpec,
) -> tuple[AgentState, Bool[Array, ""]]:
    """Move the base to the selection (if any) around its pile; collision with the true pile.

    The path keeps at least the stand-off distance from the pile's mapped contour: at each
    sample angle its radius is the larger of the interpolated one and the contour's radius
    there plus `candidates.standoff`. With a laser (`spec.laser`) the base scans at every path
    sample and stops before a sample where its disc would overlap an obstacle seen so far (the
    navigation of a real base), ending there facing the pile centre; the scan updates
    `state.obstacles`. The collision is the base disc overlapping the true pile at a sample
    it reached. With `spec.detours` the base scans before it sets off and takes the first of
    its paths (`paths`: direct, bulged outwards, the long way round) that no obstacle seen so
    far blocks.
    """
    target = selection.pose
    index = jnp.maximum(selection.index, 0)
    centre = candidates.centre[index]
    radius = spec.robot.base_radius
    options = paths(state.pose[:2], target, centre, index, candidates, spec)
    obstacles = state.obstacles
    if spec.detours:
        # Look first, then take the first path the obstacles seen leave open (the direct one
        # if none does): a base whose direct path starts into a seen obstacle is otherwise
        # stuck where it stands for good, as every view past the obstacle fails in turn.
        # (This scan sees what the pick changed; the first step's scan below repeats it.)
        obstacles = scan_obstacles(obstacles, truth, state.pose, spec)
        open_ = jax.vmap(lambda p: _path_open(obstacles, state.pose[:2], p, spec))(options)
        path = options[jnp.where(jnp.any(open_), jnp.argmax(open_), 0)]
    else:
        path = options[0]
    moved = selection.valid

    def advance(carry, next_xy):
        # Scan where the base stands; stop short of a step onto an obstacle seen so far. A
        # base already on one (a brick rolled against it in a re-settle) may step off it, so
        # long as the step does not take it deeper: otherwise it could never move again.
        xy, obstacles, stopped = carry
        obstacles = scan_obstacles(obstacles, truth, jnp.concatenate([xy, state.pose[2:]]), spec)
        seen = obstacles.astype(truth.dtype)
        here = base_overlap(spec.grid, seen, xy, radius, level=0.5)
        there = base_overlap(spec.grid, seen, next_xy, radius, level=0.5)
        blocked = _steps_blocked(here, there)
        stopped = stopped | blocked | ~moved
        xy = jnp.where(stopped, xy, next_xy)
        return (xy, obstacles, stopped), xy

    start = (state.pose[:2], obstacles, jnp.bool_(False))
    (xy, obstacles, stopped), visited = jax.lax.scan(advance, start, path)
    hits = jax.vmap(
        lambda p: base_collides(spec.grid, truth, p, radius, level=spec.candidates.level)
    )(visited)
    collided = moved & jnp.any(hits)
    # A move stopped short ends facing the pile centre; a whole one at the candidate's yaw.
    toward = centre - xy
    facing = jnp.arctan2(toward[1], toward[0])
    yaw = jnp.where(stopped, facing, target[2])
    pose = jnp.where(moved, jnp.concatenate([xy, yaw[None]]), state.pose)
    obstacles = scan_obstacles(obstacles, truth, pose, spec)
    # A view the base could not reach counts as failed: without this the same unreachable
    # view wins again each cycle (the failure of the pick that follows is recorded where the
    # base stopped, too far from the view to penalise it).
    failures = state.failures.add(target[:2], moved & stopped)
    new = eqx.tree_at(
        lambda s_: (s_.pose, s_.obstacles, s_.failures), state, (pose, obstacles, failures)
    )
    if state.visited is not None:
        # A view the base could not reach counts as visited too: an exploration drops a
        # frontier it cannot get to, rather than driving at it for the rest of the episode.
        visited = state.visited.add(pose[:2], moved).add(target[:2], moved & stopped)
        new = eqx.tree_at(lambda s_: s_.visited, new, visited)
    return new, collided
