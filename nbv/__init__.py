"""Next-best-view selection and the active-interactive mapping loop (thesis Chapter 4).

- ground grids and map views: `GroundGrid`, `MapView` (a map's top surface: height, normalised
  variance, gradient-frontier score per ground cell);
- candidates: `CandidateSpec`, `Candidates`, `pile_candidates` (the pile's footprint contour in
  ~50 segments, one base pose per segment, imaginary segments on unknown space);
- the utility: `UtilityWeights`, `UtilitySpec`, `utility`, `batched_utility` and its six factors
  (`information_gain`, `frontier_gain`, `manipulability`, `pick_order`, `travel_score`,
  `failure_penalty`), combined by product or weighted sum;
- selection: `select_nbv`, `select_random`, `choose_brick` (the highest reachable brick that no
  known brick rests on, `covered_bricks`, nor the map shows something across),
  `aim_points` (where the magnet lands), `exclude_failed` (the belief without the bricks
  where picks failed), `liftable` (without those the magnet is predicted not to lift),
  `pickable` (both, as the loop applies them);
  status codes in
  `nbv.status`;
- metrics: `nbv.metrics` (bricks %, map coverage %, falls, collisions); ground truth:
  `box_top_heights`;
- the robot: `RobotSpec`, `camera_pose`; its base's planar laser scanner: `LaserSpec`,
  `laser_scan`, `update_obstacles` (the obstacles candidates and paths keep clear of);
- maps: the dynamic GPIS map (`GPISMapSpec`, `create_gpis_map`, `update_gpis_map`,
  `gpis_map_view`, `forget_box`: a picked object's points out of the map) and the OctoMap
  baseline (`OctoMapMapper`, `FRONTIER_ONLY`);
- the loop: `EpisodeSpec`, `Stages`, `cycle` (one cycle over a `LoopCarry`), `run_episodes`
  (methods ``"ours"``, ``"frontier"``, ``"random"``, or a mapper and a planner:
  `GPISMapper`, `OctoMapHostMapper` (`AbstractPureMapper`, `AbstractHostMapper`);
  `UtilityPlanner`, `FrontierPlanner`, `RandomPlanner` (`AbstractPlanner`)), `CycleRecord`,
  `EpisodeResult`; `thesis_loop` (a spec without the three loop options the thesis did not
  have: uncovered picks, detours, closer rings); picks on the believed pose: `GraspSpec`,
  `grasp` (`Grasp.reason`: why a pick failed, `GRASP_REASONS`); what a robot that knew the
  scene exactly could pick, an upper bound for metrics: `pick_bound`, `pickable_now`;
- learned weights: `Decision`, `surrogate`, `fit` (`TRAINABLE`: the weights it fits by default
  in `paper_figs`);
- perception: perceivers (`AbstractPerceiver`; `System1Perceiver`: Chapter 5's System 1 per
  brick class; `System2Perceiver`: System 2's boxes above the ground; `TagPerceiver`: the
  thesis' AR tags modelled as that sensor behaves) give `BrickDetections` from one frame; the
  belief over bricks across views is `Tracks` (`update_tracks`, `remove_track`, `TrackSpec`).

**The input contract** (`tests/nbv/test_nbv_bad_input.py`): specs (`GroundGrid`, `RobotSpec`,
`CandidateSpec`, `UtilityWeights`, `UtilitySpec`, `EpisodeSpec`, `LaserSpec`, `TrackSpec`,
`GraspSpec`) refuse impossible concrete numbers by name when they are made: sizes and counts
that are no integers of their minimum, lengths and tolerances that are not finite or are
negative (traced ones, as learning makes them, are not checked); a budget of 0 cycles (the
first look only) and 0 re-settling steps are allowed; `FailureMemory.empty` refuses a
capacity < 1. Concrete NaN input is refused where it enters: `MapView.from_arrays` (non-finite
cells), `camera_pose` and `laser_scan` (a pose), `bilinear` (a NaN point; an infinite one reads
the border). Under `jax.jit` or `jax.vmap` these lookups are not checked, so the compiled loop
pays nothing: a traced NaN reads NaN there. `select_nbv` never chooses a candidate whose
utility is NaN or infinite, nor from a non-finite pose, and says so
(`status.NON_FINITE_UTILITY`); nothing to do is a status, not an error (`nbv.status`).
"""

from nbv import status
from nbv.baselines import FRONTIER_ONLY, OctoMapMapper
from nbv.bound import PickBound, pick_bound, pickable_now
from nbv.candidates import (
    Candidates,
    CandidateSpec,
    contour_reference,
    pile_candidates,
    scene_candidates,
)
from nbv.episode import (
    METHODS,
    AgentState,
    CycleRecord,
    EpisodeResult,
    EpisodeSpec,
    LoopCarry,
    Stages,
    cycle,
    run_episodes,
    thesis_loop,
)
from nbv.gpis_adapter import (
    GPISMapSpec,
    create_gpis_map,
    forget_box,
    gpis_map_view,
    update_gpis_map,
)
from nbv.grasp import GRASP_REASONS, Grasp, GraspSpec, grasp
from nbv.grid import GroundGrid, bilinear, cell_centres
from nbv.laser import LaserSpec, laser_scan, update_obstacles
from nbv.learn import TRAINABLE, Decision, FitResult, fit, surrogate
from nbv.mappers import AbstractHostMapper, AbstractPureMapper, GPISMapper, OctoMapHostMapper
from nbv.mapview import MapView
from nbv.metrics import (
    EpisodeMetrics,
    base_collides,
    base_overlap,
    bricks_picked_percent,
    coverage_percent,
)
from nbv.perceivers import (
    AbstractPerceiver,
    BrickDetections,
    SensorWorld,
    System1Perceiver,
    System2Perceiver,
    TagPerceiver,
)
from nbv.planning import AbstractPlanner, FrontierPlanner, RandomPlanner, UtilityPlanner
from nbv.robot import RobotSpec, arm_base, camera_pose, intrinsics
from nbv.select import (
    BrickChoice,
    Selection,
    aim_points,
    choose_brick,
    exclude_failed,
    liftable,
    pickable,
    select_nbv,
    select_random,
)
from nbv.tracks import Tracks, TrackSpec, remove_track, update_tracks
from nbv.truth import box_top_heights
from nbv.utility import (
    FACTORS,
    THESIS_NAMES,
    BrickBelief,
    FailureMemory,
    Utility,
    UtilitySpec,
    UtilityWeights,
    batched_utility,
    combine,
    covered_bricks,
    factor_scores,
    failure_penalty,
    frontier_gain,
    information_gain,
    manipulability,
    pick_order,
    travel_score,
    utility,
)

__all__ = [
    "AbstractHostMapper",
    "AbstractPerceiver",
    "AbstractPlanner",
    "AbstractPureMapper",
    "AgentState",
    "BrickBelief",
    "BrickChoice",
    "BrickDetections",
    "CandidateSpec",
    "Candidates",
    "CycleRecord",
    "Decision",
    "EpisodeMetrics",
    "EpisodeResult",
    "EpisodeSpec",
    "FACTORS",
    "FRONTIER_ONLY",
    "FailureMemory",
    "FitResult",
    "FrontierPlanner",
    "GPISMapSpec",
    "GPISMapper",
    "GRASP_REASONS",
    "Grasp",
    "GraspSpec",
    "GroundGrid",
    "LaserSpec",
    "LoopCarry",
    "METHODS",
    "MapView",
    "OctoMapHostMapper",
    "OctoMapMapper",
    "PickBound",
    "RandomPlanner",
    "RobotSpec",
    "Selection",
    "SensorWorld",
    "Stages",
    "System1Perceiver",
    "System2Perceiver",
    "THESIS_NAMES",
    "TRAINABLE",
    "TagPerceiver",
    "TrackSpec",
    "Tracks",
    "Utility",
    "UtilityPlanner",
    "UtilitySpec",
    "UtilityWeights",
    "aim_points",
    "arm_base",
    "base_collides",
    "base_overlap",
    "batched_utility",
    "bilinear",
    "box_top_heights",
    "bricks_picked_percent",
    "camera_pose",
    "cell_centres",
    "choose_brick",
    "combine",
    "contour_reference",
    "coverage_percent",
    "covered_bricks",
    "create_gpis_map",
    "cycle",
    "exclude_failed",
    "factor_scores",
    "failure_penalty",
    "fit",
    "forget_box",
    "frontier_gain",
    "gpis_map_view",
    "grasp",
    "information_gain",
    "intrinsics",
    "laser_scan",
    "liftable",
    "manipulability",
    "pick_bound",
    "pick_order",
    "pickable",
    "pickable_now",
    "pile_candidates",
    "remove_track",
    "run_episodes",
    "scene_candidates",
    "select_nbv",
    "select_random",
    "status",
    "surrogate",
    "thesis_loop",
    "travel_score",
    "update_gpis_map",
    "update_obstacles",
    "update_tracks",
    "utility",
]
