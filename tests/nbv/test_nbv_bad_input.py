"""Bad input to `nbv`: specs refuse impossible numbers by name, concrete NaN poses and maps are
refused where they enter, and a next-best view is never chosen from a NaN utility (the status
says so)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbv import status
from nbv.agent import EpisodeSpec
from nbv.candidates import CandidateSpec, pile_candidates
from nbv.grasp import GraspSpec
from nbv.grid import GroundGrid, bilinear, cell_centres
from nbv.laser import LaserSpec, laser_scan
from nbv.mapview import MapView
from nbv.robot import RobotSpec, camera_pose
from nbv.select import select_nbv
from nbv.tracks import TrackSpec
from nbv.utility import FACTORS, BrickBelief, FailureMemory, UtilitySpec, UtilityWeights, utility

_G = GroundGrid.around([0.0, 0.0], 1.5, 0.1)
_NAN_POSE = np.array([np.nan, 0.0, 0.0])


def _nan_cell(name):
    arrays = dict(height=np.zeros(_G.shape), variance=np.zeros(_G.shape),
                  frontier=np.zeros(_G.shape))
    arrays[name][3, 3] = np.nan if name != "frontier" else np.inf
    return MapView.from_arrays(_G, **arrays)

ERRORS = [
    ("grid resolution 0", lambda: GroundGrid([0.0, 0.0], 0.0, (10, 10)), "finite and > 0"),
    ("grid resolution < 0", lambda: GroundGrid([0.0, 0.0], -0.1, (10, 10)), "finite and > 0"),
    ("grid resolution NaN", lambda: GroundGrid([0.0, 0.0], np.nan, (10, 10)), "finite and > 0"),
    ("grid origin NaN", lambda: GroundGrid([np.nan, 0.0], 0.1, (10, 10)), "origin must be finite"),
    ("grid origin 3-D", lambda: GroundGrid([0.0, 0.0, 0.0], 0.1, (10, 10)), "(x, y)"),
    ("grid of 0 rows", lambda: GroundGrid([0.0, 0.0], 0.1, (0, 10)), "sizes >= 1"),
    ("grid around, resolution 0", lambda: GroundGrid.around([0, 0], 1.0, 0.0), "finite and > 0"),
    ("grid around, half size 0", lambda: GroundGrid.around([0, 0], 0.0, 0.1), "finite and > 0"),
    ("robot fx 0", lambda: RobotSpec(fx=0.0), "RobotSpec.fx must be finite and > 0"),
    ("robot fy < 0", lambda: RobotSpec(fy=-72.0), "RobotSpec.fy must be finite and > 0"),
    ("robot fx NaN", lambda: RobotSpec(fx=np.nan), "RobotSpec.fx"),
    ("robot image 0 x 96", lambda: RobotSpec(image_size=(0, 96)), "image_size"),
    ("robot reach inverted", lambda: RobotSpec(reach_min=0.9, reach_max=0.5),
     "reach_max > reach_min"),
    ("robot far < near", lambda: RobotSpec(near=2.0, far=1.0), "far > near"),
    ("robot base radius 0", lambda: RobotSpec(base_radius=0.0), "base_radius"),
    ("robot camera height < 0", lambda: RobotSpec(camera_height=-0.6), "camera_height"),
    ("robot reach_min < 0", lambda: RobotSpec(reach_min=-0.1), "reach_min must be finite and >= 0"),
    ("candidates 0 segments", lambda: CandidateSpec(num_segments=0), "num_segments >= 3"),
    ("candidates 2 segments", lambda: CandidateSpec(num_segments=2), "num_segments >= 3"),
    ("candidates 1 ray sample", lambda: CandidateSpec(ray_samples=1), "ray_samples >= 2"),
    ("candidates max radius 0", lambda: CandidateSpec(max_radius=0.0), "max_radius"),
    ("candidates stand-off < 0", lambda: CandidateSpec(standoff=-0.85), "standoff"),
    ("candidates known threshold 2", lambda: CandidateSpec(known_threshold=2.0), "in [0, 1]"),
    ("candidates level NaN", lambda: CandidateSpec(level=np.nan), "level must be finite"),
    *[(f"weight {f} < 0", lambda f=f: UtilityWeights(**{f: -1.0}), f"UtilityWeights.{f}")
      for f in FACTORS],
    ("weight NaN", lambda: UtilityWeights(travel=np.nan), "finite and >= 0"),
    ("weight inf", lambda: UtilityWeights(failure=np.inf), "finite and >= 0"),
    ("robot camera pitch NaN", lambda: RobotSpec(camera_pitch=np.nan),
     "RobotSpec.camera_pitch must be finite"),
    ("robot reach height < 0", lambda: RobotSpec(reach_height=-0.9),
     "RobotSpec.reach_height must be finite and > 0"),
    ("robot camera offset inf", lambda: RobotSpec(camera_offset=np.inf),
     "RobotSpec.camera_offset must be finite"),
    ("camera pose of a NaN base pose", lambda: camera_pose(_NAN_POSE, RobotSpec()),
     "camera_pose: pose must be finite"),
    ("episode cycles < 0", lambda: EpisodeSpec(grid=_G, cycles=-1),
     "EpisodeSpec.cycles must be an integer >= 0"),
    ("episode pick steps < 0", lambda: EpisodeSpec(grid=_G, pick_steps=-5),
     "EpisodeSpec.pick_steps must be an integer >= 0"),
    ("episode perception size 0 x 640", lambda: EpisodeSpec(grid=_G, perception_size=(0, 640)),
     "EpisodeSpec.perception_size must be a tuple (height, width) of integers >= 1"),
    ("episode failure capacity 0", lambda: EpisodeSpec(grid=_G, failure_capacity=0),
     "EpisodeSpec.failure_capacity must be an integer >= 1"),
    ("episode path samples 2.5", lambda: EpisodeSpec(grid=_G, path_samples=2.5),
     "EpisodeSpec.path_samples must be an integer >= 1"),
    ("episode detour < 0", lambda: EpisodeSpec(grid=_G, detours=(0.5, -1.0)),
     "EpisodeSpec.detours must be finite and > 0"),
    ("episode aim memory NaN", lambda: EpisodeSpec(grid=_G, aim_memory=np.nan),
     "EpisodeSpec.aim_memory must be finite and > 0"),
    ("laser of 0 rays", lambda: laser_scan(_G, np.zeros(_G.shape), np.zeros(3), LaserSpec(rays=0)),
     "LaserSpec.rays must be an integer >= 1"),
    ("laser of 0 samples", lambda: LaserSpec(samples=0), "LaserSpec.samples must be an integer"),
    ("laser range < 0", lambda: LaserSpec(max_range=-4.0),
     "LaserSpec.max_range must be finite and > 0"),
    ("laser height NaN", lambda: LaserSpec(height=np.nan), "LaserSpec.height must be finite"),
    ("laser scan from a NaN pose",
     lambda: laser_scan(_G, np.zeros(_G.shape), _NAN_POSE, LaserSpec()),
     "laser_scan: pose must be finite"),
    ("tracks gate < 0", lambda: TrackSpec(gate=-0.1), "TrackSpec.gate must be finite and > 0"),
    ("tracks min hits 0", lambda: TrackSpec(min_hits=0),
     "TrackSpec.min_hits must be an integer >= 1"),
    ("tracks min hits 1.5", lambda: TrackSpec(min_hits=1.5), "TrackSpec.min_hits"),
    ("tracks max misses 0", lambda: TrackSpec(max_misses=0), "TrackSpec.max_misses"),
    ("tracks class tolerance NaN", lambda: TrackSpec(class_tolerance=np.nan),
     "TrackSpec.class_tolerance must be finite and >= 0"),
    ("grasp centre tolerance < 0", lambda: GraspSpec(centre_tolerance=-0.1),
     "GraspSpec.centre_tolerance must be finite and >= 0"),
    ("grasp max tilt NaN", lambda: GraspSpec(max_tilt=np.nan), "GraspSpec.max_tilt"),
    ("utility noise < 0", lambda: UtilitySpec(noise=-0.05),
     "UtilitySpec.noise must be finite and > 0"),
    ("utility occlusion steps < 0", lambda: UtilitySpec(occlusion_steps=-2),
     "UtilitySpec.occlusion_steps must be an integer >= 0"),
    ("utility 0 annulus samples", lambda: UtilitySpec(annulus_samples=0),
     "UtilitySpec.annulus_samples must be an integer >= 1"),
    ("utility travel scale 0", lambda: UtilitySpec(travel_scale=0.0), "UtilitySpec.travel_scale"),
    ("utility eps < 0", lambda: UtilitySpec(eps=-1e-3), "UtilitySpec.eps must be finite and >= 0"),
    ("map view height NaN", lambda: _nan_cell("height"),
     "MapView.from_arrays: height must be finite, got 1 non-finite cells"),
    ("map view variance NaN", lambda: _nan_cell("variance"), "MapView.from_arrays: variance"),
    ("map view frontier inf", lambda: _nan_cell("frontier"), "MapView.from_arrays: frontier"),
    ("bilinear at a NaN point",
     lambda: bilinear(_G, np.ones(_G.shape), np.array([np.nan, 0.0])),
     "bilinear: xy must not be NaN"),
    ("failure memory of capacity 0",
     lambda: FailureMemory.empty(0).add(jnp.zeros(2), jnp.asarray(True)),
     "FailureMemory.empty: capacity must be an integer >= 1"),
]

# edge values that are legitimate and must stay accepted
ACCEPTED = [
    ("episode of 0 cycles (the first look only)", lambda: EpisodeSpec(grid=_G, cycles=0)),
    ("no re-settling after a pick", lambda: EpisodeSpec(grid=_G, pick_steps=0)),
    ("the thesis' loop: no detours, no closer rings",
     lambda: EpisodeSpec(grid=_G, detours=(), close_in=())),
    ("occlusion off", lambda: UtilitySpec(occlusion_steps=0)),
    ("no floor in the product", lambda: UtilitySpec(eps=0.0)),
    ("a failure memory of one entry", lambda: FailureMemory.empty(1)),
    ("bilinear at an infinite point (the border)",
     lambda: np.testing.assert_array_equal(
         bilinear(_G, jnp.ones(_G.shape), np.array([np.inf, 0.0])), 1.0)),
]


@pytest.mark.parametrize("call, text", [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_bad_specs_raise_a_clear_error(call, text):
    with pytest.raises(ValueError) as err:
        call()
    assert text in str(err.value)


def test_there_are_thirty_cases_or_more():
    assert len(ERRORS) >= 30


@pytest.mark.parametrize("call", [c[1] for c in ACCEPTED], ids=[c[0] for c in ACCEPTED])
def test_legitimate_edge_values_are_accepted(call):
    call()


def test_traced_values_are_not_checked():
    """Specs made or learned under `jax.jit` skip the checks; the hot lookups (`bilinear`,
    `camera_pose`, `laser_scan`) check only concrete input, so a traced NaN reads NaN (as
    documented) and costs the compiled programs nothing."""
    assert float(jax.jit(lambda g: TrackSpec(gate=g).gate)(-0.1)) == pytest.approx(-0.1)
    assert float(jax.jit(lambda n: UtilitySpec(noise=n).noise)(-1.0)) == -1.0
    read = jax.jit(lambda xy: bilinear(_G, jnp.ones(_G.shape), xy))
    assert np.isnan(float(read(jnp.asarray([np.nan, 0.0]))))
    pose = jax.jit(lambda p: camera_pose(p, RobotSpec()))(jnp.asarray(_NAN_POSE))
    assert np.isnan(float(pose[0, 3]))
    hit, free = jax.jit(lambda p: laser_scan(_G, jnp.zeros(_G.shape), p, LaserSpec()))(
        jnp.asarray(_NAN_POSE))
    assert not bool(hit.any()) and not bool(free.any())


GRID = GroundGrid.around([0.0, 0.0], 1.5, 0.1)
XY = np.asarray(cell_centres(GRID))
CSPEC = CandidateSpec(num_segments=10, ray_samples=32, max_radius=1.4, standoff=0.7)


def _pipeline(current, weights=None):
    d = (XY[..., 0] / 0.6) ** 2 + (XY[..., 1] / 0.5) ** 2
    view = MapView.from_arrays(GRID, np.clip(0.3 * (1 - d), 0, None), np.zeros(GRID.shape))
    cands = pile_candidates(GRID, view.height, view.known, spec=CSPEC)
    bricks = BrickBelief(jnp.zeros((3, 3)), jnp.zeros(3, bool))
    util = utility(view, cands, current, bricks, FailureMemory.empty(), robot=RobotSpec(),
                   spec=UtilitySpec(occlusion_steps=2, annulus_samples=16),
                   weights=UtilityWeights() if weights is None else weights)
    return cands, util, select_nbv(util, cands, current)


def test_a_nan_pose_chooses_no_view_and_says_why():
    cands, util, sel = _pipeline(jnp.asarray([np.nan, 0.0, 0.0]))
    assert int(sel.status) == status.NON_FINITE_UTILITY
    assert not bool(sel.valid) and int(sel.index) == -1
    assert status.reason(sel.status) == "a candidate's utility is not finite"


def test_one_nan_utility_is_passed_over_and_flagged():
    cands, util, sel = _pipeline(jnp.asarray([-1.4, 0.0, 0.0]))
    assert int(sel.status) == status.OK and bool(sel.valid)
    best = int(sel.index)
    poisoned = util.total.at[best].set(jnp.nan)
    again = select_nbv(type(util)(poisoned, util.normalised, util.raw, util.valid), cands,
                       jnp.asarray([-1.4, 0.0, 0.0]))
    assert int(again.status) == status.NON_FINITE_UTILITY
    assert bool(again.valid) and int(again.index) != best
    assert np.isfinite(float(again.utility))
