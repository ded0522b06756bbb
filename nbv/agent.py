"""The agent of the active-interactive loop: the episode's spec, the robot's state, its records.

`EpisodeSpec` holds everything an episode runs with besides the scenes and the utility weights
(the loop's options, the perceiver, the tracking and grasp tolerances); `AgentState` is one
scene's robot and physics; `init_agent` places the robot before its first look; `CycleRecord`
and `EpisodeResult` are what `nbv.episode.run_episodes` returns. The loop itself is described
in `nbv.episode`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from checks import check_count, check_options
from nbv.candidates import Candidates, CandidateSpec
from nbv.gpis_adapter import GPISMapSpec
from nbv.grasp import GraspSpec
from nbv.grid import GroundGrid
from nbv.laser import LaserSpec, update_obstacles
from nbv.learn import Decision
from nbv.perceivers import AbstractPerceiver, TagPerceiver
from nbv.robot import RobotSpec
from nbv.sensing import oracle_belief
from nbv.tracks import Tracks, TrackSpec, tracks_belief
from nbv.truth import box_top_heights
from nbv.utility import BrickBelief, FailureMemory, Utility, UtilitySpec
from scenes.model import SceneModel
from scenes.noise import DepthNoise
from scenes.physics import SimState, object_positions, object_quaternions

__all__ = [
    "AgentState",
    "CycleRecord",
    "EpisodeResult",
    "EpisodeSpec",
    "init_agent",
    "scan_obstacles",
    "thesis_loop",
    "true_height",
]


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
    of these stand-offs at which one has (`nbv.planning.loop_candidates`); with
    `pick_uncovered`, also when the ring's views reach only covered bricks and a closer ring
    reaches an uncovered one.
    `thesis_loop(spec)` switches the three off: the thesis' loop.

    **Perception** (module docstring, "Perception"): `perceiver` (an
    `nbv.perceivers.AbstractPerceiver`; default `TagPerceiver()`, the thesis' AR tags modelled;
    None: the renderer's object ids, an oracle and an upper bound, no sensor), reading a frame
    of `perception_size` (static ``(height, width)``; default the D435's 480 x 640, the same
    field of view as the map's camera); `tracking` (`nbv.tracks.TrackSpec`: association gate,
    confirmation, fading) over `track_slots` slots (static; default twice the scene's bricks);
    `grasp` (`nbv.grasp.GraspSpec`: where a pick on the believed pose must land on the true
    top face to lift it); `cover_margin` (static, m; default 0.1; None: off): a believed brick
    whose top-face centre lies more than this under the map's top surface there (the map of
    the last cycle, the method's own) is passed over while another is in reach: something
    lies across it that the perceiver has not read (`nbv.select.choose_brick`); `aim_memory`
    (static, m; default None: off; e.g. 0.1): where a pick aimed and failed is remembered
    until a pick succeeds, and the belief leaves out the bricks whose top-face centre lies
    within this of it (`nbv.select.exclude_failed`; the robot knows where its magnet failed;
    a brick under another that no frame read otherwise fails the same pick cycle after
    cycle); `predict_grasp` (static, default False: off): the belief holds only the bricks
    the magnet aimed at them is predicted to lift, the believed boxes taken as the world
    (`nbv.select.liftable`, with `grasp`'s tolerances), for the planner and the pick alike;
    `covered_fallback` (static, default True): when every brick in reach is covered (by a
    believed brick or, with `cover_margin`, by the map), the highest is picked anyway; False:
    none is, and the cycle only looks (pick status `ALL_COVERED`).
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
    cover_margin: float | None = eqx.field(static=True, default=0.1)
    aim_memory: float | None = eqx.field(static=True, default=None)
    predict_grasp: bool = eqx.field(static=True, default=False)
    covered_fallback: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        # static sizes and counts: a budget of 0 cycles is an episode of the first look only
        # (`EpisodeResult.records` None); no re-settling after a pick (`pick_steps=0`) and a
        # brick known from 0 pixels (every present brick, an oracle) are allowed too
        for name, minimum in (("max_piles", 1), ("cycles", 0), ("pick_steps", 0),
                              ("path_samples", 1), ("min_brick_pixels", 0),
                              ("failure_capacity", 1)):
            check_count(getattr(self, name), f"EpisodeSpec.{name}", minimum)
        if self.track_slots is not None:
            check_count(self.track_slots, "EpisodeSpec.track_slots", 1)
        size = self.perception_size
        if (not isinstance(size, tuple) or len(size) != 2
                or not all(isinstance(s, int | np.integer) and not isinstance(s, bool)
                           and s >= 1 for s in size)):
            raise ValueError(f"EpisodeSpec.perception_size must be a tuple (height, width) of "
                             f"integers >= 1, got {size!r}")
        positive = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        nonnegative = (lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0")
        optional = {name: (getattr(self, name), *rule) for name, rule in
                    (("cover_margin", nonnegative), ("aim_memory", positive))
                    if getattr(self, name) is not None}
        check_options(
            "EpisodeSpec", fall_threshold=(self.fall_threshold, *positive),
            octomap_resolution=(self.octomap_resolution, *positive),
            min_move=(self.min_move, *nonnegative),
            coverage_tolerance=(self.coverage_tolerance, *nonnegative),
            forget_margin=(self.forget_margin, *nonnegative),
            detours=(tuple(self.detours), *positive), close_in=(tuple(self.close_in), *positive),
            **optional,
        )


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
    is the confirmed part; None with the oracle, whose `belief` slots are the bricks);
    `failed_aims` (where failed picks aimed, `EpisodeSpec.aim_memory`; None: not kept).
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
    failed_aims: FailureMemory | None = None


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
    gate after the cycle: false positives of the belief); `lifted_early` (the pick lifted a
    brick the magnet met above the aimed one, `nbv.grasp.Grasp.early`); `pick_reason` (why the
    pick failed, an index of `nbv.grasp.GRASP_REASONS`; 0 lifted, 1 none aimed).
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
    lifted_early: Bool[Array, ""]
    pick_reason: Int[Array, ""]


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


def init_agent(
    model: SceneModel, sim: SimState, pose: Float[Array, "3"], spec: EpisodeSpec
) -> AgentState:
    """The agent at `pose` before its first observation; the pile is every present brick."""
    n = model.n_objects
    present = ~sim.removed & jnp.asarray(np.asarray(model.free))
    if spec.perceiver is None:
        # Nothing known yet, in the structure `see_bricks` returns (footprints or not).
        tracks = None
        belief = jax.tree.map(jnp.zeros_like, oracle_belief(model, sim, jnp.zeros(n, bool), spec))
    else:
        slots = 2 * n if spec.track_slots is None else spec.track_slots
        tracks = Tracks.empty(slots, sim.qpos.dtype)
        belief = tracks_belief(tracks, spec.tracking, spec.pick_uncovered)
    failures = FailureMemory.empty(spec.failure_capacity, sim.qpos.dtype)
    pose = jnp.asarray(pose, sim.qpos.dtype)
    obstacles = scan_obstacles(
        jnp.zeros(spec.grid.shape, bool), true_height(model, sim, spec.grid), pose, spec
    )
    # The start, then up to two entries a cycle (where it stood, and a view it could not
    # reach): the ring buffer forgets only past the budget.
    visited = FailureMemory.empty(2 * spec.cycles + 1, pose.dtype).add(pose[:2], jnp.bool_(True))
    failed_aims = (
        None if spec.aim_memory is None else FailureMemory.empty(spec.failure_capacity, pose.dtype)
    )
    return AgentState(
        sim,
        pose,
        belief,
        failures,
        jnp.zeros(n, bool),
        present,
        obstacles,
        visited,
        tracks,
        failed_aims,
    )


def scan_obstacles(
    obstacles: Bool[Array, "H W"],
    truth: Float[Array, "H W"],
    pose: Float[Array, "3"],
    spec: EpisodeSpec,
) -> Bool[Array, "H W"]:
    """The obstacle grid after a laser scan from base `pose` against the `truth` heights
    (unchanged without a laser, `spec.laser` None)."""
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
