"""Frontier detection for exploration (thesis Chapter 3).

- grids: `OccupancyGrid`, ROS map loaders, cell states `FREE`, `OCCUPIED`, `UNKNOWN`;
- the definition: `FrontierSpec`;
- vectorised, jit-compiled detection on 2D/3D grids: `frontier_mask`, `reachable_free`,
  `label_components`, `group_frontiers`, `detect_frontiers`, `FrontierGroups`;
- the thesis' six sequential, instrumented detectors: `frontiers.detectors`;
- scans, log-odds mapping and replays: `frontiers.scans`, `frontiers.carmen`, `frontiers.replay`;
- running detectors side by side over a replay: `frontiers.evaluation`.

**The input contract** (`tests/frontiers/test_frontiers_bad_input.py`): grids are integer arrays of
2 or 3 dims holding only FREE, OCCUPIED and UNKNOWN (checked for concrete grids: raw map_server
pixels are refused with a hint; inside a caller's `jit` values are not checked: a pass over the
grid would cost 5 % of a jitted detection) with a finite origin; robot cells are integer
indices inside the grid (also under `jit` and `vmap`); options (`FrontierSpec`, its
`min_group_size` a whole number, capacities) are checked when made; map YAML and images, and
CARMEN logs, are refused with the file and the reason when they cannot be read faithfully (an
empty or malformed YAML, bad numbers, a `negate` other than 0 or 1, a bad or truncated image, a
FLASER line without its full tail). Scans (`frontiers.scans`): resolutions and ranges must be
finite and > 0, noise sigmas >= 0, poses finite, ranges and angles of one length, log-odds
parameters finite with min <= max, thresholds `occupied >= free` (a `ValueError`, also when a
caller's `jit` runs, for `integrate_scan_jax`'s pose and `world_to_cell`'s point); beams that
are NaN, infinite or past the drop range are masked.
"""

# the submodules the docstring names, reachable as attributes after `import frontiers`
from frontiers import carmen, evaluation, replay, scans  # noqa: E402, F401, I001
from frontiers.definition import FrontierSpec, neighbour_offsets
from frontiers.detectors import (
    DETECTORS,
    EWFD,
    FTFD,
    WFD,
    Counts,
    Detection,
    DetectorState,
    Naive,
    NaiveActiveArea,
    WFDIncremental,
    group_detection,
    init_state,
)
from frontiers.grid import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    OccupancyGrid,
    cell_to_world,
    check_cells,
    load_map_image,
    load_map_yaml,
    world_to_cell,
)
from frontiers.vectorised import (
    FrontierGroups,
    detect_frontiers,
    frontier_mask,
    group_frontiers,
    label_components,
    reachable_free,
)

__all__ = [
    "DETECTORS",
    "EWFD",
    "FREE",
    "FTFD",
    "OCCUPIED",
    "UNKNOWN",
    "WFD",
    "Counts",
    "Detection",
    "DetectorState",
    "FrontierGroups",
    "FrontierSpec",
    "Naive",
    "NaiveActiveArea",
    "OccupancyGrid",
    "WFDIncremental",
    "cell_to_world",
    "check_cells",
    "detect_frontiers",
    "frontier_mask",
    "group_detection",
    "group_frontiers",
    "init_state",
    "label_components",
    "load_map_image",
    "load_map_yaml",
    "neighbour_offsets",
    "reachable_free",
    "world_to_cell",
]
