"""Bad input to `nbv`: specs refuse impossible numbers by name, and a next-best view is never
chosen from a NaN utility (the status says so)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from nbv import status
from nbv.candidates import CandidateSpec, pile_candidates
from nbv.grid import GroundGrid, cell_centres
from nbv.mapview import MapView
from nbv.robot import RobotSpec
from nbv.select import select_nbv
from nbv.utility import FACTORS, BrickBelief, FailureMemory, UtilitySpec, UtilityWeights, utility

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
]


@pytest.mark.parametrize("call, text", [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_bad_specs_raise_a_clear_error(call, text):
    with pytest.raises(ValueError) as err:
        call()
    assert text in str(err.value)


def test_there_are_thirty_cases_or_more():
    assert len(ERRORS) >= 30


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
