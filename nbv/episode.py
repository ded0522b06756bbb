"""The active-interactive mapping loop of Fig. 4.1, batched over simulated brick-pile scenes.

One **cycle** (section 4.2.1): from the current map choose the NBV (candidates, utility,
argmax), drive the base there (a planar pose change, checked for collision against the true
pile), observe (render a depth frame, update the map, note the bricks seen), pick the highest
reachable known brick (removed from the physics, the pile re-settled, falls counted: `scenes`),
observe again (the map update shows the removal), and measure (bricks picked, map coverage).
An episode is a fixed budget of cycles.

**Methods** (section 4.2.3.2): ``"ours"`` (the dynamic GPIS map and the full utility),
``"frontier"`` (an OctoMap and the discrete entropy-gradient frontier NBV, going on to views
away from where it has looked from) and ``"random"`` (an OctoMap and a random valid candidate).
All three share the scenes, candidates, pick rule and budget; they differ in the map and the
view choice only.

**Batching.** Every stage is a pure single-scene function (`observe`, `see_bricks`, `plan`,
`drive`, `pick_brick`, `measure`), vmapped over a batch of scenes sharing one `SceneModel` and
jitted once (`Stages`): the same compiled programs serve the three methods. `run_episodes`
loops over the cycles in Python, calling them; the OctoMap baselines update their maps on the
host between calls. With a `NamedSharding` of the batch axis (`sharding=`), the batched inputs
are placed with it and every stage runs per shard (`jax.shard_map` of the vmapped stage: each
device computes its own scenes, with no communication), giving each scene the result of an
unsharded run of its shard's scenes.

**Robot motion.** The base drives around the target candidate's pile: its polar coordinates
about the pile centre are interpolated (the shortest way round, the path the travel factor
measures), kept at least the stand-off distance off the pile's mapped contour. The move
collides when the base disc at any of the `path_samples` points of that path it reached (the
last is the target) overlaps the *true* pile footprint (the map may be wrong); collisions are
counted. The base's planar laser (`EpisodeSpec.laser`, `nbv.laser`) scans at every path sample:
what it has seen joins the footprint the candidates are made from, and the base stops before a
step onto a seen obstacle (the navigation of a real base). Without it (``laser=None``) the base
drives on through whatever the map has not seen. With `EpisodeSpec.detours` (by default 0.5
and 1.0 m) the base looks before it sets off and, when a seen obstacle blocks that path, takes
the first open one of the path bulged outwards and the long way round; without them
(``detours=()``, the thesis' loop) a base whose every path starts into a seen obstacle stays
where it is, and every view it then wants fails in turn.

**Picks.** The robot picks the highest known brick within the arm's reach (`select.choose_brick`,
the thesis' rule) that no known brick rests on while any such is in reach: it knows each seen
brick's footprint (`EpisodeSpec.pick_uncovered`, on by default), and the pick order values only
those bricks while some view reaches one (`utility.covered_bricks`). With ``pick_uncovered=False``
it picks as the thesis did, the highest brick in reach (with `detours` and `close_in`, passing
over covered bricks cut the falls of Table 4.2's thesis-sized runs from 44 / 24 / 7 to
17 / 3 / 1 per five; see `EpisodeSpec`). The pick succeeds when that brick is still
present and truly within reach (a brick may have fallen since it was seen); otherwise, or with no
known brick in reach, the view is a failure, recorded for the failure penalty. Bricks are *known*
once seen in a frame (at least `min_brick_pixels` pixels of the segmentation: the thesis' AR tags),
at the pose they were seen at, and forgotten when a pick of them fails. A picked brick's points
leave the map with it (`EpisodeSpec.forget_picked`, in every method's map): the robot knows what it
lifted and from where, while the camera's free-space test cannot see past most of a pile's upper
layers (see `nbv.gpis_adapter.forget_box`). Bricks that fell are left to that test.

**Closer views.** From a candidate of the thesis' ring (`CandidateSpec.standoff`, 0.85 m) the
arm reaches ``reach_max + arm_offset - standoff`` = 0.3 m inside the mapped contour, so the last
bricks of a wide pile can lie beyond every view. With `EpisodeSpec.close_in` (by default 0.65 and
0.5 m) the candidates are then, and only then (known bricks remain, no valid candidate has one in
reach), rebuilt at the first of those stand-offs at which one has; with ``close_in=()`` (the
thesis' ring alone) the robot fails one pick after another until a change of the map moves a
candidate within reach. With `pick_uncovered` as well, a closer ring also replaces one whose
views reach only covered bricks when it reaches an uncovered one.

**The thesis' loop** is ``EpisodeSpec(..., pick_uncovered=False, detours=(), close_in=())``
(`thesis_loop(spec)`). The three options are on by default: in Table 4.2 at thesis size ours
then picked every brick of all 15 runs (95 / 100 / 98 % with the thesis' loop), dropped 21
bricks against 75 and mapped 5-9 points more (`paper_figs/full_results/README.md`, "All three
options").
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from nbv import status
from nbv.candidates import Candidates, CandidateSpec, scene_candidates
from nbv.gpis_adapter import (
    GPISMapSpec,
    create_gpis_map,
    forget_box,
    gpis_map_view,
    update_gpis_map,
)
from nbv.grasp import Grasp, GraspSpec, grasp
from nbv.grid import GroundGrid
from nbv.laser import LaserSpec, update_obstacles
from nbv.learn import Decision
from nbv.mapview import MapView
from nbv.metrics import base_collides, base_overlap, bricks_picked_percent, surface_covered
from nbv.perceivers import AbstractPerceiver, SensorWorld, TagPerceiver
from nbv.robot import RobotSpec, camera_pose, intrinsics
from nbv.select import Selection, choose_brick, select_nbv, select_random
from nbv.tracks import Tracks, TrackSpec, remove_track, tracks_belief, update_tracks
from nbv.truth import box_top_heights
from nbv.utility import (
    BrickBelief,
    FailureMemory,
    Utility,
    UtilitySpec,
    UtilityWeights,
    brick_reachable,
    covered_bricks,
    utility,
)
from scenes import quat_to_matrix
from scenes.camera import Camera
from scenes.model import SceneModel
from scenes.noise import DepthNoise, add_depth_noise
from scenes.physics import SimState, object_positions, object_quaternions
from scenes.picking import pick
from scenes.render import render

__all__ = [
    "METHODS",
    "AgentState",
    "CycleRecord",
    "EpisodeResult",
    "EpisodeSpec",
    "Frame",
    "ObjectBox",
    "Stages",
    "drive",
    "accumulate_coverage",
    "decision",
    "init_agent",
    "measure",
    "observe",
    "perceive_bricks",
    "perception_camera",
    "pick_brick",
    "plan",
    "run_episodes",
    "see",
    "see_bricks",
    "sensor_world",
    "thesis_loop",
    "true_height",
]

METHODS = ("ours", "frontier", "random")


class EpisodeSpec(eqx.Module):
    """Everything an episode is run with, besides the scenes and the utility weights.

    **Fields:** `grid` (the ground grid of maps and metrics); `robot`; `candidates`
    (`CandidateSpec`); `utility` (`UtilitySpec`); `gpis` (`GPISMapSpec`); static `max_piles`
    (pile slots of the candidates), `cycles` (the budget), `pick_steps` (physics steps of
    re-settling after a pick; 5 ms each), `path_samples`, `min_brick_pixels`,
    `failure_capacity`; numbers `fall_threshold` (m), `coverage_tolerance` (m),
    `octomap_resolution` (m, the baselines' leaf); `noise` (the depth sensor's
    `scenes.noise.DepthNoise`, e.g. `scenes.noise.D435`; None: exact depth); `min_move` (m:
    the baselines never pick a candidate this close to where the base stands, see `plan`);
    `laser` (the base's planar scanner, `nbv.laser.LaserSpec`; None: none): the obstacles it
    has seen join the mapped footprint that candidates and paths keep clear of;
    `forget_picked` (static: a picked brick's points leave the map with it, every method's map,
    `nbv.gpis_adapter.forget_box`; False: only the camera's free-space test removes them) and
    `forget_margin` (m, the box's inflation); `pick_uncovered` (static; default True; False:
    the thesis' rule, the highest brick in reach): the robot knows each seen brick's footprint
    too, and picks and values only bricks that no known brick rests on while any is in reach
    (`nbv.select.choose_brick`, `nbv.utility.covered_bricks`). In Table 4.2's case 1 at
    thesis size (5 runs, same piles and keys) it cut the falls from 44 to 29 but the bricks
    picked from 95 to 56 % alone (before `pick_order` counted covered bricks where no view
    reaches another): the uncovered bricks of those piles' upper layers are mostly out of
    reach from the pile's edge. With `detours` and `close_in` (whose closer rings then reach
    them) all 20 bricks in every run, falls 44 → 17, map 72 → 81 %. `detours` (static, metres;
    default ``(0.5, 1.0)``; ``()``: the direct path only): when obstacles the laser has seen
    block the direct path round the pile, the base tries that path bulged outwards by each of
    these distances, then the long way round (`drive`). `close_in` (static, metres; default
    ``(0.65, 0.5)``; ``()``: the ring at `candidates.standoff` only): when known bricks remain
    but no valid candidate has one in the arm's reach, the candidates are rebuilt at the first
    of these stand-offs at which one has (`_scene_candidates`); with `pick_uncovered`, also
    when the ring's views reach only covered bricks and a closer ring reaches an uncovered one.
    `thesis_loop(spec)` switches the three off: the thesis' loop.

    **Perception** (module docstring, "Perception"): `perceiver` (an
    `nbv.perceivers.AbstractPerceiver`; default `TagPerceiver()`, the thesis' AR tags modelled;
    None: the renderer's object ids, an oracle and an upper bound, no sensor), reading a frame
    of `perception_size` (static ``(height, width)``; default the D435's 480 x 640, the same
    field of view as the map's camera); `tracking` (`nbv.tracks.TrackSpec`: association gate,
    confirmation, fading) over `track_slots` slots (static; default twice the scene's bricks);
    `grasp` (`nbv.grasp.GraspSpec`: where a pick on the believed pose must land on the true
    top face to lift it).
    """

    grid: GroundGrid
    robot: RobotSpec = RobotSpec()
    candidates: CandidateSpec = CandidateSpec()
    utility: UtilitySpec = UtilitySpec()
    gpis: GPISMapSpec = GPISMapSpec()
    max_piles: int = eqx.field(static=True, default=1)
    cycles: int = eqx.field(static=True, default=10)
    pick_steps: int = eqx.field(static=True, default=300)
    path_samples: int = eqx.field(static=True, default=16)
    min_brick_pixels: int = eqx.field(static=True, default=3)
    failure_capacity: int = eqx.field(static=True, default=32)
    fall_threshold: float = eqx.field(static=True, default=0.05)
    min_move: float | Array = 0.3
    coverage_tolerance: float | Array = 0.05
    octomap_resolution: float = eqx.field(static=True, default=0.03)
    noise: DepthNoise | None = None
    laser: LaserSpec | None = LaserSpec()
    forget_picked: bool = eqx.field(static=True, default=True)
    forget_margin: float | Array = 0.03
    pick_uncovered: bool = eqx.field(static=True, default=True)
    detours: tuple[float, ...] = eqx.field(static=True, default=(0.5, 1.0))
    close_in: tuple[float, ...] = eqx.field(static=True, default=(0.65, 0.5))
    perceiver: AbstractPerceiver | None = TagPerceiver()
    perception_size: tuple[int, int] = eqx.field(static=True, default=(480, 640))
    tracking: TrackSpec = TrackSpec()
    track_slots: int | None = eqx.field(static=True, default=None)
    grasp: GraspSpec = GraspSpec()


def thesis_loop(spec: EpisodeSpec) -> EpisodeSpec:
    """`spec` with the loop options the thesis did not have switched off: the highest brick in
    reach is picked, covered or not (`pick_uncovered=False`), the base takes the direct path
    only (`detours=()`), and the candidates stay on the thesis' ring (`close_in=()`)."""
    return dataclasses.replace(spec, pick_uncovered=False, detours=(), close_in=())


class AgentState(eqx.Module):
    """The robot and its scene (one scene; a leading batch axis in `run_episodes`).

    **Fields:** `sim` (the physics); `pose` (base ``(x, y, yaw)``); `belief` (known bricks);
    `failures` (failed views); `picked` `bool[n]` (bricks picked so far); `initial` `bool[n]`
    (the bricks of the pile at the start); `obstacles` `bool[H, W]` (what the base's laser
    has seen on the grid, `nbv.laser.update_obstacles`; all False without a laser); `visited`
    (the base positions it has looked from: the start and every pose a drive reached, and the
    views a drive could not reach; the frontier baseline's views avoid them, see `plan`; None:
    not kept); `tracks` (the belief's `nbv.tracks.Tracks` with a perceiver, of which `belief`
    is the confirmed part; None with the oracle, whose `belief` slots are the bricks).
    """

    sim: SimState
    pose: Float[Array, "3"]
    belief: BrickBelief
    failures: FailureMemory
    picked: Bool[Array, " n"]
    initial: Bool[Array, " n"]
    obstacles: Bool[Array, "H W"]
    visited: FailureMemory | None = None
    tracks: Tracks | None = None


class Frame(eqx.Module):
    """A rendered observation: `depth` (0 = no return), `object` (brick index per pixel, -1
    none), camera `K` and `T_world_cam`."""

    depth: Float[Array, "H W"]
    object: Int[Array, "H W"]
    K: Float[Array, "3 3"]
    T_world_cam: Float[Array, "4 4"]


class CycleRecord(eqx.Module):
    """What one cycle did and measured (leading axes ``[cycle, scene]`` in `EpisodeResult`).

    **Fields:** `pose` (base pose after the move); `nbv` (chosen candidate, -1 none); `status`
    (`nbv.status` of the NBV; `NO_REACHABLE_BRICK` is reported in `pick_status`);
    `collision`; `picked` (the pick succeeded); `brick` (the brick picked, -1 none);
    `pick_status`; `falls`; `bricks_percent`, `coverage_percent` (cumulative, see
    `accumulate_coverage`) and `current_coverage_percent` (after the cycle); `healthy` (the
    physics stayed healthy: discard scenes where it did not); `attempted` (a pick was aimed at a
    believed brick); `pick_offset` (m, the aim's horizontal distance from the met top face's
    centre, or from the nearest true one when none was met: the pose error at the pick, see
    `nbv.grasp`); `phantoms` (believed bricks with no present true brick within the tracking
    gate after the cycle: false positives of the belief).
    """

    pose: Float[Array, "3"]
    nbv: Int[Array, ""]
    status: Int[Array, ""]
    collision: Bool[Array, ""]
    picked: Bool[Array, ""]
    brick: Int[Array, ""]
    pick_status: Int[Array, ""]
    falls: Int[Array, ""]
    bricks_percent: Float[Array, ""]
    coverage_percent: Float[Array, ""]
    current_coverage_percent: Float[Array, ""]
    healthy: Bool[Array, ""]
    attempted: Bool[Array, ""]
    pick_offset: Float[Array, ""]
    phantoms: Int[Array, ""]


class EpisodeResult(NamedTuple):
    """`run_episodes`' result: `records` (a `CycleRecord` with leading axes ``[T, S]``; None
    for a budget of 0 cycles), the
    initial `coverage_percent` ``[S]``, the final `state`, the last `candidates` and `utility`
    (None for the random baseline), and with ``record=True`` every NBV decision as a
    `nbv.learn.Decision` with leading axes ``[T, S]`` (else None)."""

    records: CycleRecord
    initial_coverage: Float[Array, " S"]
    state: AgentState
    candidates: Candidates | None
    utility: Utility | None
    decisions: Decision | None = None


# --------------------------------------------------------------------------------------------
# Single-scene stages.


def init_agent(
    model: SceneModel, sim: SimState, pose: Float[Array, "3"], spec: EpisodeSpec
) -> AgentState:
    """The agent at `pose` before its first observation; the pile is every present brick."""
    n = model.n_objects
    present = ~sim.removed & jnp.asarray(np.asarray(model.free))
    if spec.perceiver is None:
        # Nothing known yet, in the structure `see_bricks` returns (footprints or not).
        tracks = None
        belief = jax.tree.map(jnp.zeros_like, _known_bricks(model, sim, jnp.zeros(n, bool), spec))
    else:
        slots = 2 * n if spec.track_slots is None else spec.track_slots
        tracks = Tracks.empty(slots, sim.qpos.dtype)
        belief = tracks_belief(tracks, spec.tracking, spec.pick_uncovered)
    failures = FailureMemory.empty(spec.failure_capacity, sim.qpos.dtype)
    pose = jnp.asarray(pose, sim.qpos.dtype)
    obstacles = _scan(
        jnp.zeros(spec.grid.shape, bool), true_height(model, sim, spec.grid), pose, spec
    )
    # The start, then up to two entries a cycle (where it stood, and a view it could not
    # reach): the ring buffer forgets only past the budget.
    visited = FailureMemory.empty(2 * spec.cycles + 1, pose.dtype).add(pose[:2], jnp.bool_(True))
    return AgentState(
        sim, pose, belief, failures, jnp.zeros(n, bool), present, obstacles, visited, tracks
    )


def _scan(obstacles, truth, pose, spec: EpisodeSpec):
    """The obstacle grid after a laser scan from `pose` (unchanged without a laser)."""
    if spec.laser is None:
        return obstacles
    return update_obstacles(obstacles, spec.grid, truth, pose, spec.laser)


def true_height(model: SceneModel, sim: SimState, grid: GroundGrid) -> Float[Array, "H W"]:
    """The true top surface of the scene's present bricks on `grid`."""
    present = ~sim.removed & jnp.asarray(np.asarray(model.free))
    return box_top_heights(
        grid,
        object_positions(model, sim.qpos),
        object_quaternions(model, sim.qpos),
        model.extents.astype(sim.qpos.dtype),
        present,
    )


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
        return eqx.tree_at(lambda s_: s_.belief, state, belief)
    return perceive_bricks(model, state, key, spec)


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
    now = _known_bricks(model, sim, seen, spec)
    updated = jax.tree.map(
        lambda new, old: jnp.where(seen.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
        now,
        belief,
    )
    return eqx.tree_at(lambda b: b.valid, updated, (belief.valid | seen) & ~sim.removed)


def _known_bricks(
    model: SceneModel, sim: SimState, valid: Bool[Array, " n"], spec: EpisodeSpec
) -> BrickBelief:
    """Every object at its current true pose (footprints too with `spec.pick_uncovered`)."""
    position = object_positions(model, sim.qpos)
    rotation = quat_to_matrix(object_quaternions(model, sim.qpos))
    extents = jnp.asarray(model.extents, position.dtype)
    if not spec.pick_uncovered:
        return BrickBelief(position, valid, None, None, rotation, extents)
    return BrickBelief.from_poses(position, rotation, extents, valid)


def _ring_offer(cands: Candidates, belief: BrickBelief, robot: RobotSpec) -> Int[Array, ""]:
    """What the best view of a ring leaves the pick (`choose_brick`): 2 an uncovered brick,
    1 only covered ones, 0 none. Without footprints no brick is covered: 2 or 0."""
    choice = jax.vmap(lambda pose: choose_brick(pose, belief, robot))(cands.pose)
    offers = cands.valid & choice.valid
    uncovered = offers & ~covered_bricks(belief)[jnp.maximum(choice.index, 0)]
    return jnp.where(jnp.any(uncovered), 2, jnp.where(jnp.any(offers), 1, 0))


def _scene_candidates(
    view: MapView, state: AgentState, spec: EpisodeSpec, move_on: bool, unvisited: bool = False
):
    # The laser's obstacles are known footprint at the scan height: candidates stand clear of
    # them, and the contour the base drives around encloses them.
    seen = state.obstacles
    scan_height = 0.0 if spec.laser is None else spec.laser.height
    field = jnp.where(seen, jnp.maximum(view.height, scan_height), view.height)
    known = jnp.where(seen, 1.0, view.known)

    def ring(candidate_spec):
        return scene_candidates(
            view.grid, field, known, max_piles=spec.max_piles, spec=candidate_spec
        )

    cands = ring(spec.candidates)
    if spec.close_in:
        # The arm reaches ``reach_max + arm_offset - standoff`` (0.3 m by default) inside the
        # contour: the last bricks of a wide pile, deep inside it, lie beyond every view of
        # the ring, and picks from it fail cycle after cycle (Table 4.2's case 2, held-out
        # scenes). A closer ring, only then, keeps the thesis' views whenever they offer one.
        standoffs = jnp.asarray(spec.close_in, field.dtype)
        rings = jax.vmap(lambda d: ring(eqx.tree_at(lambda c: c.standoff, spec.candidates, d)))(
            standoffs
        )
        offer = jnp.concatenate(
            [
                _ring_offer(cands, state.belief, spec.robot)[None],
                jax.vmap(lambda c: _ring_offer(c, state.belief, spec.robot))(rings),
            ]
        )
        best = jnp.argmax(offer)  # the regular ring on a tie, else the first closer one
        closest = jax.tree.map(lambda a: a[jnp.maximum(best - 1, 0)], rings)
        cands = jax.tree.map(functools.partial(jnp.where, best > 0), closest, cands)
    if move_on:
        d = cands.pose[:, :2] - state.pose[None, :2]
        far = jnp.sum(d * d, -1) > spec.min_move**2
        valid = cands.valid & far
        if unvisited and state.visited is not None:
            fresh = valid & ~_near_visited(cands.pose[:, :2], state.visited, spec.min_move)
            valid = jnp.where(jnp.any(fresh), fresh, valid)
        code = jnp.where(
            (cands.status == status.OK) & ~jnp.any(valid), status.NO_CANDIDATE, cands.status
        )
        cands = eqx.tree_at(lambda c: (c.valid, c.status), cands, (valid, code))
    return cands


def _near_visited(
    xy: Float[Array, "K 2"], visited: FailureMemory, radius: float | Array
) -> Bool[Array, " K"]:
    """Whether each position lies within `radius` of a visited one."""
    d = xy[:, None, :] - visited.position[None, :, :]
    near = jnp.sum(d * d, -1) <= jnp.asarray(radius) ** 2
    return jnp.any(near & visited.valid[None, :], -1)


def plan(
    view: MapView,
    state: AgentState,
    weights: UtilityWeights,
    spec: EpisodeSpec,
    *,
    move_on: bool = False,
    unvisited: bool = False,
) -> tuple[Selection, Candidates, Utility]:
    """Candidates around the mapped piles, their utility, and the NBV.

    With `move_on` (the baselines) candidates within `spec.min_move` of the current base are
    left out: a frontier NBV that keeps choosing the view it stands at sees its frontier gain
    unchanged and never moves on, whereas the frontier exploration of [73] goes to the next
    frontier once one is visited. Ours needs no such rule (its failure penalty moves it on).

    With `unvisited` as well (the frontier baseline), so are the candidates within
    `spec.min_move` of every view it has looked from or could not reach
    (`AgentState.visited`) while any other remains. A view's frontier score counts the edge of
    what the camera saw from there, which its own visit does not clear: without this rule the
    baseline went back and forth between two views for most of its 24 cycles (Table 4.2 at
    thesis size), or drove at a view it could not reach, cycle after cycle, where an
    exploration goes on to frontiers it has not visited and drops those it cannot reach.
    """
    cands = _scene_candidates(view, state, spec, move_on, unvisited)
    util = utility(
        view,
        cands,
        state.pose,
        state.belief,
        state.failures,
        weights,
        robot=spec.robot,
        spec=spec.utility,
    )
    return select_nbv(util, cands, state.pose), cands, util


def plan_random(
    key: Array, view: MapView, state: AgentState, spec: EpisodeSpec
) -> tuple[Selection, Candidates]:
    """A random valid candidate away from the current base (baseline 2; see `plan`)."""
    cands = _scene_candidates(view, state, spec, True)
    return select_random(key, cands, state.pose), cands


def _paths(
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
    its paths (`_paths`: direct, bulged outwards, the long way round) that no obstacle seen so
    far blocks.
    """
    target = selection.pose
    index = jnp.maximum(selection.index, 0)
    centre = candidates.centre[index]
    radius = spec.robot.base_radius
    paths = _paths(state.pose[:2], target, centre, index, candidates, spec)
    obstacles = state.obstacles
    if spec.detours:
        # Look first, then take the first path the obstacles seen leave open (the direct one
        # if none does): a base whose direct path starts into a seen obstacle is otherwise
        # stuck where it stands for good, as every view past the obstacle fails in turn.
        # (This scan sees what the pick changed; the first step's scan below repeats it.)
        obstacles = _scan(obstacles, truth, state.pose, spec)
        open_ = jax.vmap(lambda p: _path_open(obstacles, state.pose[:2], p, spec))(paths)
        path = paths[jnp.where(jnp.any(open_), jnp.argmax(open_), 0)]
    else:
        path = paths[0]
    moved = selection.valid

    def advance(carry, next_xy):
        # Scan where the base stands; stop short of a step onto an obstacle seen so far. A
        # base already on one (a brick rolled against it in a re-settle) may step off it, so
        # long as the step does not take it deeper: otherwise it could never move again.
        xy, obstacles, stopped = carry
        obstacles = _scan(obstacles, truth, jnp.concatenate([xy, state.pose[2:]]), spec)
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
    obstacles = _scan(obstacles, truth, pose, spec)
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


class ObjectBox(NamedTuple):
    """An object's box in the world: `centre` `float[3]`, world-from-object `rotation`
    `float[3, 3]`, full `extents` `float[3]` (metres)."""

    centre: Float[Array, "3"]
    rotation: Float[Array, "3 3"]
    extents: Float[Array, "3"]


class PickOutcome(NamedTuple):
    state: AgentState
    success: Bool[Array, ""]
    brick: Int[Array, ""]
    status: Int[Array, ""]
    falls: Int[Array, ""]
    ok: Bool[Array, ""]
    box: ObjectBox  # the lifted brick as believed, where it was grasped (unless `success`)
    grasp: Grasp
    attempted: Bool[Array, ""]


def pick_brick(model: SceneModel, state: AgentState, spec: EpisodeSpec) -> PickOutcome:
    """Pick the highest believed reachable brick (`choose_brick`) on its believed pose, re-settle
    the pile and count the falls.

    The magnet aims at the believed top-face centre and lifts the true brick it meets there
    when it lands within `spec.grasp`'s tolerances (`nbv.grasp.grasp`); otherwise the pick
    fails and the scene is unchanged. Either way the believed brick leaves the belief (a failed
    one is seen again if it is there) and a failure is recorded where the base stands.
    """
    robot = spec.robot
    sim = state.sim
    belief = state.belief
    choice = choose_brick(state.pose, belief, robot)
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
    index = jnp.where(success, g.brick, -1)
    result = pick(model, sim, index, steps=spec.pick_steps, threshold=spec.fall_threshold)
    falls = jnp.where(success, result.falls, 0)
    n = model.n_objects
    if state.tracks is None:
        attempted = choice.valid & (jnp.arange(belief.valid.shape[0]) == b)
        belief = eqx.tree_at(lambda b_: b_.valid, belief, belief.valid & ~attempted)
        # the oracle's slots are the bricks: the lifted one leaves too
        belief = eqx.tree_at(lambda b_: b_.valid, belief, belief.valid & ~(jnp.arange(n) == index))
        tracks = None
    else:
        tracks = remove_track(state.tracks, jnp.where(choice.valid, b, -1))
        belief = tracks_belief(tracks, spec.tracking, spec.pick_uncovered)
    picked = state.picked | (jnp.arange(n) == index)
    failures = state.failures.add(state.pose[:2], ~success)
    # The pile changed: the laser scans it again from where the base stands.
    obstacles = _scan(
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


def decision(
    model: SceneModel,
    view: MapView,
    candidates: Candidates,
    state: AgentState,
    truth: Float[Array, "H W"],
    spec: EpisodeSpec,
) -> Decision:
    """The decision the robot faces (for `nbv.learn`), with the scene's ground truth."""
    present = ~state.sim.removed & jnp.asarray(np.asarray(model.free))
    true_bricks = _known_bricks(model, state.sim, present, spec)
    return Decision(view, candidates, state.pose, state.belief, state.failures, truth, true_bricks)


def measure(
    state: AgentState, view: MapView, truth: Float[Array, "H W"], spec: EpisodeSpec
) -> tuple[Float[Array, ""], Bool[Array, "H W"], Bool[Array, "H W"]]:
    """Bricks picked (% of the initial pile), and the true pile's top-surface cells with those
    of them the map holds within tolerance (`metrics.surface_covered`)."""
    bricks = bricks_picked_percent(state.picked, state.initial)
    covered, pile = surface_covered(
        view, truth, level=spec.candidates.level, tolerance=spec.coverage_tolerance
    )
    return bricks, covered, pile


def accumulate_coverage(
    covered_ever: Bool[Array, "H W"],
    pile_ever: Bool[Array, "H W"],
    covered: Bool[Array, "H W"],
    pile: Bool[Array, "H W"],
) -> tuple[Bool[Array, "H W"], Bool[Array, "H W"], Float[Array, ""], Float[Array, ""]]:
    """Map coverage so far and now (%).

    The episode's coverage (Table 4.2's "Map %", Fig. 4.5) is the share of the cells the pile
    has covered at any time that the map has held within tolerance at some time: picking a
    brick does not undo what was mapped. The current coverage is that of the pile as it is.
    """
    covered_ever = covered_ever | covered
    pile_ever = pile_ever | pile
    so_far = jnp.sum(covered_ever & pile_ever)
    total = jnp.sum(pile_ever)
    cumulative = jnp.where(total > 0, 100.0 * so_far / jnp.maximum(total, 1), 100.0)
    now = jnp.sum(pile)
    current = jnp.where(now > 0, 100.0 * jnp.sum(covered & pile) / jnp.maximum(now, 1), 100.0)
    return covered_ever, pile_ever, cumulative, current


# --------------------------------------------------------------------------------------------
# Batched, jitted stages and the loop.


class Stages:
    """The batched stages of one scene model and spec, each jitted once (shared by methods).

    `model` and `spec` are closed over; every method takes batched arguments (leading axis S).
    With `sharding` (a `NamedSharding` splitting the leading axis over one mesh axis, e.g.
    `PartitionSpec("scenes")`), each device runs the vmapped stage on its own scenes
    (`jax.shard_map`; the scenes are independent, so there is no communication). Left to
    GSPMD, a vmapped `top_k`, scatter or while loop was all-gathered over the batch and
    computed whole on every device. The batch must divide by that axis' size.
    """

    def __init__(
        self,
        model: SceneModel,
        spec: EpisodeSpec,
        sharding: jax.sharding.NamedSharding | None = None,
    ):
        self.model, self.spec, self.sharding = model, spec, sharding
        self._shards: dict = {}
        m, s = model, spec
        batched = {
            "true_height": jax.vmap(lambda sim: true_height(m, sim, s.grid)),
            "observe": jax.vmap(lambda sim, pose, k: observe(m, sim, pose, k, s)),
            "see": jax.vmap(lambda st, f, k: see(m, st, f, k, s)),
            "phantoms": jax.vmap(lambda st: phantoms(m, st, s)),
            "plan": jax.vmap(lambda v, st, w: plan(v, st, w, s)),
            "plan_frontier": jax.vmap(
                lambda v, st, w: plan(v, st, w, s, move_on=True, unvisited=True)
            ),
            "plan_random": jax.vmap(lambda k, v, st: plan_random(k, v, st, s)),
            "drive": jax.vmap(lambda st, sel, c, t: drive(st, sel, c, t, s)),
            "pick": jax.vmap(lambda st: pick_brick(m, st, s)),
            "measure": jax.vmap(lambda st, v, t: measure(st, v, t, s)),
            "accumulate": jax.vmap(accumulate_coverage),
            "update_map": jax.vmap(
                lambda mp, f: update_gpis_map(mp, f.depth, f.K, f.T_world_cam, s.gpis)
            ),
            "forget": jax.vmap(
                lambda mp, box, ok: forget_box(
                    mp, box.centre, box.rotation, box.extents, ok, margin=s.forget_margin
                )
            ),
            "map_view": jax.vmap(lambda mp: gpis_map_view(mp, s.grid)),
            "decision": jax.vmap(lambda v, c, st, t: decision(m, v, c, st, t, s)),
        }
        self.names = tuple(batched)
        if sharding is not None:
            spec_ = sharding.spec
            if len(spec_) < 1 or spec_[0] is None or any(a is not None for a in spec_[1:]):
                raise ValueError(f"sharding must split the leading (scene) axis only, got {spec_}")
            split = jax.sharding.PartitionSpec(spec_[0])
            batched = {
                name: jax.shard_map(
                    fn, mesh=sharding.mesh, in_specs=split, out_specs=split, check_vma=False
                )
                for name, fn in batched.items()
            }
        for name, fn in batched.items():
            setattr(self, name, jax.jit(fn))

    def sharded(self, sharding: jax.sharding.NamedSharding) -> Stages:
        """These stages split over `sharding` (see the class), built once per sharding."""
        if sharding == self.sharding:
            return self
        if sharding not in self._shards:
            self._shards[sharding] = Stages(self.model, self.spec, sharding)
        return self._shards[sharding]


def _empty_maps(spec: EpisodeSpec, count: int, dtype):
    one = create_gpis_map(spec.grid, spec.gpis, dtype)
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (count, *a.shape)), one)


class _OctoMaps:
    """The baselines' per-scene OctoMaps, updated from the batched frames on the host."""

    def __init__(self, spec: EpisodeSpec, count: int):
        from nbv.baselines import OctoMapMapper

        self.spec = spec
        self.maps = [
            OctoMapMapper(spec.octomap_resolution, max_range=float(spec.robot.far))
            for _ in range(count)
        ]

    def update(self, frames: Frame) -> None:
        from nbv.robot import depth_to_world

        depth = np.asarray(frames.depth)
        fusion = self.spec.gpis.fusion
        for i, m in enumerate(self.maps):
            t = np.asarray(frames.T_world_cam[i])
            points, valid = depth_to_world(
                jnp.asarray(depth[i]), jnp.asarray(frames.K[i]), jnp.asarray(t)
            )
            m.insert_frame(np.asarray(points), np.asarray(valid), t[:3, 3])
            if fusion.ground_z is not None:  # as ours: rays with no return over known ground
                m.clear_rays(t[:3, 3], _sky_rays(depth[i], frames.K[i], t, fusion))

    def forget(self, box: ObjectBox, success) -> None:
        centre, rotation, extents = (np.asarray(a) for a in box)
        for i in np.flatnonzero(np.asarray(success)):
            self.maps[i].forget_box(
                centre[i], rotation[i], extents[i], margin=float(self.spec.forget_margin)
            )

    def views(self) -> MapView:
        views = [m.view(self.spec.grid) for m in self.maps]
        return jax.tree.map(lambda *a: jnp.stack(a), *views)


def _sky_rays(depth, K, T, fusion) -> np.ndarray:
    """World directions of the pixels without a return whose ray stays above the ground within
    the sensor's range (`gpis_jax.dynamic.ground_fill` reaches `max_depth`)."""
    from gpis_jax.dynamic import ground_fill
    from nbv.robot import depth_to_world

    K, T = jnp.asarray(K), jnp.asarray(T)
    max_depth = float(fusion.max_depth)
    fill = np.asarray(ground_fill(K, T, depth.shape, float(fusion.ground_z), max_depth))
    none = ~((depth > float(fusion.min_depth)) & (depth < max_depth)) & (fill >= max_depth)
    at_unit_depth, _ = depth_to_world(jnp.ones(depth.shape, K.dtype), K, T)
    return np.asarray(at_unit_depth)[none] - np.asarray(T[:3, 3])


def _place(tree, sharding):
    return tree if sharding is None else jax.device_put(tree, sharding)


def run_episodes(
    stages: Stages,
    sims: SimState,
    start: Float[Array, "S 3"],
    *,
    method: str = "ours",
    weights: UtilityWeights | None = None,
    key: Array | None = None,
    sharding: jax.sharding.Sharding | None = None,
    progress: bool = False,
    record: bool = False,
    cycles: int | None = None,
) -> EpisodeResult:
    """Run one episode per scene of a batch, `stages.spec.cycles` cycles each.

    **Arguments:**

    - `stages`: the batched stages of the scene model and spec (`Stages(model, spec)`).
    - `sims`: the settled scenes (`SimState` with a leading axis ``S``).
    - `start`: `float[S, 3]`, the initial base poses.
    - `method`: ``"ours"``, ``"frontier"`` or ``"random"`` (module docs).
    - `weights`: the utility weights of ours (default all 1), one set for the batch or one per
        scene (leading axis ``S`` on each weight: an ablation runs as one batch); the frontier
        baseline uses `baselines.FRONTIER_ONLY`.
    - `key`: the key of the random baseline's choices and of the sensor noise (default
        `PRNGKey(0)`), split into one stream per scene; or one key per scene (shape
        ``(S, 2)``), so that a scene draws the same noise whatever batch it runs in (paired
        comparisons of methods and weights). In float32 a scene's results still depend a
        little on the batch shape (XLA rounds differently), which the loop's discrete steps
        can amplify (in the tests, a base pose 5 mm apart after one cycle); in float64 they
        agree to 1e-9.
    - `sharding`: optional sharding of the batch axis (e.g. a `NamedSharding` over a 1-D
        mesh with `PartitionSpec("scenes")`): the inputs are placed with it and, for a
        `NamedSharding`, every stage runs per shard (`Stages.sharded`); the batch must divide
        by the number of devices.
    - `progress`: show a tqdm bar over the cycles.
    - `cycles`: the budget, if not `stages.spec.cycles` (the compiled stages do not depend on
        it).
    - `record`: keep every decision (map view, candidates, state, ground truth) for
        `nbv.learn`.

    **Returns:** an `EpisodeResult`.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    spec, model = stages.spec, stages.model
    count = int(np.shape(start)[0])
    if isinstance(sharding, jax.sharding.NamedSharding):
        stages = stages.sharded(sharding)
    if weights is None:
        weights = UtilityWeights()
    if method == "frontier":
        from nbv.baselines import FRONTIER_ONLY

        weights = FRONTIER_ONLY
    key = jax.random.PRNGKey(0) if key is None else jnp.asarray(key)
    scene_keys = key if key.ndim == 2 else jax.random.split(key, count)
    split_each = jax.jit(jax.vmap(jax.random.split))
    dtype = sims.qpos.dtype
    init = jax.vmap(lambda s, p: init_agent(model, s, p, spec))(sims, jnp.asarray(start, dtype))
    state = _place(init, sharding)
    weights = jax.tree.map(lambda w: jnp.broadcast_to(jnp.asarray(w, dtype), (count,)), weights)
    weights = _place(weights, sharding)

    if method == "ours":
        maps = _place(_empty_maps(spec, count, dtype), sharding)
        octo = None
    else:
        maps, octo = None, _OctoMaps(spec, count)

    def update(maps, frames):
        if octo is None:
            return stages.update_map(maps, frames), None
        octo.update(frames)
        return maps, None

    def forget(maps, outcome):
        if not spec.forget_picked:
            return maps
        if octo is None:
            return stages.forget(maps, outcome.box, outcome.success)
        octo.forget(outcome.box, outcome.success)
        return maps

    def view_of(maps):
        if octo is None:
            return stages.map_view(maps)
        return _place(octo.views(), sharding)

    sensor_key = jax.vmap(lambda k: jax.random.fold_in(k, 1))(scene_keys)
    choice_key = jax.vmap(lambda k: jax.random.fold_in(k, 2))(scene_keys)

    fold_each = jax.jit(jax.vmap(lambda k: jax.random.fold_in(k, 3)))

    def look(state, maps, sensor_key):
        # one key a look: the map frame's noise, and (folded) the perception frame's
        both = split_each(sensor_key)
        frame_keys = _place(both[:, 1], sharding)
        frames = stages.observe(state.sim, state.pose, frame_keys)
        maps, _ = update(maps, frames)
        state = stages.see(state, frames, fold_each(frame_keys))
        return state, maps, both[:, 0]

    state, maps, sensor_key = look(state, maps, sensor_key)
    view = view_of(maps)
    _, covered, pile = stages.measure(state, view, stages.true_height(state.sim))
    covered_ever, pile_ever, initial_coverage, _ = stages.accumulate(covered, pile, covered, pile)

    records, decisions = [], []
    cands = util = None
    cycles = range(spec.cycles if cycles is None else int(cycles))
    if progress:
        from tqdm import tqdm

        cycles = tqdm(cycles, desc=f"episode ({method})", unit="cycle", leave=False)
    for _ in cycles:
        truth = stages.true_height(state.sim)
        if method == "random":
            both = split_each(choice_key)
            choice_key = both[:, 0]
            selection, cands = stages.plan_random(_place(both[:, 1], sharding), view, state)
        elif method == "frontier":
            selection, cands, util = stages.plan_frontier(view, state, weights)
        else:
            selection, cands, util = stages.plan(view, state, weights)
        if record:
            decisions.append(stages.decision(view, cands, state, truth))
        state, collided = stages.drive(state, selection, cands, truth)
        state, maps, sensor_key = look(state, maps, sensor_key)
        outcome = stages.pick(state)
        state = outcome.state
        maps = forget(maps, outcome)
        state, maps, sensor_key = look(state, maps, sensor_key)
        view = view_of(maps)
        bricks, covered, pile = stages.measure(state, view, stages.true_height(state.sim))
        covered_ever, pile_ever, coverage, current = stages.accumulate(
            covered_ever, pile_ever, covered, pile
        )
        records.append(
            CycleRecord(
                pose=state.pose,
                nbv=selection.index,
                status=selection.status,
                collision=collided,
                picked=outcome.success,
                brick=outcome.brick,
                pick_status=outcome.status,
                falls=outcome.falls,
                bricks_percent=bricks,
                coverage_percent=coverage,
                current_coverage_percent=current,
                healthy=outcome.ok,
                attempted=outcome.attempted,
                pick_offset=outcome.grasp.offset,
                phantoms=stages.phantoms(state),
            )
        )
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *records) if records else None
    decided = jax.tree.map(lambda *a: jnp.stack(a), *decisions) if decisions else None
    ours = method != "random"
    return EpisodeResult(stacked, initial_coverage, state, cands, util if ours else None, decided)
