"""Bad input to `frontiers`: grids, robot cells, options, map files and CARMEN logs get an error
naming the problem and the file, never zero frontiers or a plausible wrong map."""

from __future__ import annotations

import gzip
from pathlib import Path

import jax
import numpy as np
import pytest

import frontiers
from frontiers import (
    FrontierSpec,
    OccupancyGrid,
    check_cells,
    detect_frontiers,
    frontier_mask,
    load_map_image,
    load_map_yaml,
)
from frontiers.carmen import read_carmen_log
from frontiers.scans import (
    LogOddsMap,
    LogOddsParams,
    add_range_noise,
    beam_angles,
    integrate_scan_jax,
    simulate_scan,
)

CELLS = np.full((20, 20), -1, np.int8)
CELLS[5:15, 5:15] = 0
CELLS[9, 5:15] = 100
PGM = b"P5\n4 3\n255\n" + bytes([254, 205, 0, 254] * 3)
FLASER = "FLASER 4 1.0 2.5 3.0 0.25 1.5 -2.0 0.7854 0.1 0.2 0.3 12.5 pippo 12.6\n"


def _file(tmp, name, data) -> Path:
    path = Path(tmp) / name
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def _yaml(tmp, text, image=True):
    if image:
        _file(tmp, "map.pgm", PGM)
    return _file(tmp, "map.yaml", text)


def _map_server_pixels():
    """The grid as a ROS map_server image holds it: 254 free, 0 occupied, 205 unknown."""
    return np.select([CELLS == 0, CELLS == 100], [254, 0], 205).astype(np.int16)


ERRORS = [
    ("raw map_server pixels", lambda t: detect_frontiers(_map_server_pixels(), (10, 10)),
     ValueError, "map them first"),
    ("cells holding 50", lambda t: detect_frontiers(np.where(CELLS == 0, 50, CELLS), (10, 10)),
     ValueError, "[50]"),
    ("frontier_mask of pixels", lambda t: frontier_mask(_map_server_pixels()),
     ValueError, "values other than FREE=0"),
    ("float cells", lambda t: detect_frontiers(CELLS.astype(float), (10, 10)),
     TypeError, "integer array"),
    ("bool cells", lambda t: detect_frontiers(CELLS == 0, (10, 10)), TypeError, "integer array"),
    ("1-D cells", lambda t: detect_frontiers(CELLS[0], (10,)), ValueError, "2D or 3D"),
    ("empty grid", lambda t: detect_frontiers(np.zeros((0, 5), np.int8), (0, 0)),
     ValueError, "non-empty"),
    ("check_cells of pixels", lambda t: check_cells(_map_server_pixels()),
     ValueError, "[205, 254]"),
    ("robot outside", lambda t: detect_frontiers(CELLS, (100, 100)),
     ValueError, "outside the grid"),
    ("robot of 3 indices", lambda t: detect_frontiers(CELLS, (1, 1, 1)), ValueError, "shape (2,)"),
    ("robot as floats", lambda t: detect_frontiers(CELLS, np.array([1.5, 2.0])),
     TypeError, "integer cell index"),
    ("max_groups 0", lambda t: detect_frontiers(CELLS, (10, 10), max_groups=0),
     ValueError, "max_groups must be >= 1"),
    ("min_group_size -1", lambda t: FrontierSpec(min_group_size=-1), ValueError, ">= 1"),
    ("neighbourhood 5", lambda t: FrontierSpec(neighbourhood=5), ValueError, "one of"),
    ("grid resolution 0", lambda t: OccupancyGrid.from_array(CELLS, resolution=0.0),
     ValueError, "positive finite"),
    ("grid resolution NaN", lambda t: OccupancyGrid.from_array(CELLS, resolution=float("nan")),
     ValueError, "positive finite"),
    ("map yaml empty", lambda t: load_map_yaml(_yaml(t, "")), ValueError, "must be a mapping"),
    ("map yaml a list", lambda t: load_map_yaml(_yaml(t, "- 1\n- 2\n")),
     ValueError, "must be a mapping"),
    ("map yaml not YAML", lambda t: load_map_yaml(_yaml(t, "image: [unclosed\n")),
     ValueError, "not a YAML file"),
    ("map yaml without image", lambda t: load_map_yaml(_yaml(t, "resolution: 0.05\n")),
     ValueError, "lacks ['image']"),
    ("map yaml resolution 0", lambda t: load_map_yaml(_yaml(t, "image: map.pgm\nresolution: 0\n")),
     ValueError, "resolution must be a positive number"),
    ("map yaml resolution text",
     lambda t: load_map_yaml(_yaml(t, "image: map.pgm\nresolution: fine\n")),
     ValueError, "must be numbers"),
    ("map yaml thresholds swapped", lambda t: load_map_yaml(_yaml(
        t, "image: map.pgm\nresolution: 0.05\nfree_thresh: 0.9\noccupied_thresh: 0.1\n")),
     ValueError, "free_thresh <= occupied_thresh"),
    ("map yaml origin NaN", lambda t: load_map_yaml(_yaml(
        t, "image: map.pgm\nresolution: 0.05\norigin: [.nan, 0, 0]\n")),
     ValueError, "origin must be 2 or 3 finite numbers"),
    ("map yaml rotated origin", lambda t: load_map_yaml(_yaml(
        t, "image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0.5]\n")),
     ValueError, "rotated map origins"),
    ("map yaml missing", lambda t: load_map_yaml(Path(t) / "none.yaml"),
     FileNotFoundError, "none.yaml"),
    ("map yaml's image missing", lambda t: load_map_yaml(_yaml(
        t, "image: other.pgm\nresolution: 0.05\n", image=False)), FileNotFoundError, "other.pgm"),
    ("map image bad header",
     lambda t: load_map_image(_file(t, "bad.pgm", b"P9\nxx\n"), resolution=0.05),
     ValueError, "unreadable map image"),
    ("map image truncated",
     lambda t: load_map_image(_file(t, "cut.pgm", PGM[:-5]), resolution=0.05),
     ValueError, "unreadable map image"),
    ("map image mode",
     lambda t: load_map_image(_file(t, "m.pgm", PGM), resolution=0.05, mode="fancy"),
     ValueError, "mode must be"),
    ("CARMEN line cut in its timestamp",
     lambda t: read_carmen_log(_file(t, "cut.log", FLASER + FLASER[:-15] + "\n")),
     ValueError, "line 2: FLASER with 4 beams needs"),
    ("CARMEN gzip cut in its timestamp", lambda t: read_carmen_log(_file(
        t, "cut.log.gz", gzip.compress((FLASER + FLASER[:-15]).encode()))),
     ValueError, "line 2"),
    ("CARMEN beams change", lambda t: read_carmen_log(_file(
        t, "b.log", FLASER + FLASER.replace("FLASER 4 1.0", "FLASER 3"))),
     ValueError, "earlier lines 4"),
    ("CARMEN non-numeric range", lambda t: read_carmen_log(_file(
        t, "n.log", FLASER.replace("2.5", "abc"))), ValueError, "non-numeric"),
    ("CARMEN NaN pose", lambda t: read_carmen_log(_file(
        t, "p.log", FLASER.replace("1.5 -2.0", "nan -2.0"))), ValueError, "not finite"),
    ("CARMEN beam count 0", lambda t: read_carmen_log(_file(t, "z.log", "FLASER 0 0 0 0\n")),
     ValueError, "beam count must be >= 1"),
    ("CARMEN without FLASER", lambda t: read_carmen_log(_file(t, "e.log", "ODOM 1 2 3\n")),
     ValueError, "no FLASER lines"),
    ("CARMEN missing", lambda t: read_carmen_log(Path(t) / "none.log"),
     FileNotFoundError, "none.log"),
]


POSE = np.array([1.0, 1.0, 0.0])
NAN_POSE = np.array([np.nan, 1.0, 0.0])


def _integrate(pose=POSE, resolution=0.1, ranges=None, **kw):
    ranges = np.ones(8) if ranges is None else ranges
    return integrate_scan_jax(np.zeros((20, 20), np.float32), np.zeros((20, 20), bool),
                              resolution, np.zeros(2), pose, ranges, beam_angles(8),
                              max_range=1.5, **kw)


def _scan(resolution=0.1, max_range=2.0):
    return simulate_scan(CELLS, resolution, np.zeros(2), POSE, beam_angles(8), max_range)


# found by the fresh probes of issue 27 (.devout/probes27.py): each was silent or obscure
ERRORS += [
    ("grid origin NaN", lambda t: OccupancyGrid.from_array(CELLS, origin=[np.nan, 0.0]),
     ValueError, "origin must be finite"),
    ("map image origin inf", lambda t: load_map_image(_file(t, "m.pgm", PGM),
                                                      origin=(np.inf, 0.0)),
     ValueError, "origin must be finite"),
    ("world_to_cell of a NaN point", lambda t: frontiers.world_to_cell(
        OccupancyGrid.from_array(CELLS), np.array([np.nan, 0.5])),
     ValueError, "the point must be finite"),
    ("simulate_scan resolution 0", lambda t: _scan(resolution=0.0),
     ValueError, "resolution must be finite and > 0"),
    ("simulate_scan max_range NaN", lambda t: _scan(max_range=float("nan")),
     ValueError, "max_range must be finite and > 0"),
    ("simulate_scan max_range < 0", lambda t: _scan(max_range=-2.0),
     ValueError, "max_range must be finite and > 0"),
    ("range noise sigma < 0", lambda t: add_range_noise(jax.random.key(0), np.ones(8), -0.1, 2.0),
     ValueError, "sigma must be finite and >= 0"),
    ("range noise sigma NaN", lambda t: add_range_noise(jax.random.key(0), np.ones(8), np.nan,
                                                        2.0),
     ValueError, "sigma must be finite and >= 0"),
    ("integrate_scan_jax NaN pose", lambda t: _integrate(pose=NAN_POSE),
     ValueError, "pose must be finite"),
    ("integrate_scan_jax resolution 0", lambda t: _integrate(resolution=0.0),
     ValueError, "resolution must be finite and > 0"),
    ("integrate_scan_jax clamps inverted",
     lambda t: _integrate(params=LogOddsParams(clamp_min=3.0, clamp_max=-2.0)),
     ValueError, "bad log-odds parameters"),
    ("integrate_scan_jax ranges of another length", lambda t: _integrate(ranges=np.ones(5)),
     ValueError, "1D of equal length"),
    ("min_group_size NaN", lambda t: FrontierSpec(min_group_size=float("nan")),
     ValueError, "min_group_size must be an integer >= 1"),
    ("min_group_size 2.5", lambda t: FrontierSpec(min_group_size=2.5),
     ValueError, "min_group_size must be an integer >= 1"),
    ("threshold occupied < free",
     lambda t: LogOddsMap.empty((4, 4), 0.1, (0.0, 0.0)).threshold(-1.0, 1.0),
     ValueError, "occupied >= free"),
    ("map yaml negate as a string", lambda t: load_map_yaml(_yaml(
        t, 'image: map.pgm\nresolution: 0.05\nnegate: "false"\n')),
     ValueError, "negate must be 0 or 1"),
]


@pytest.mark.parametrize("call, kind, text", [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_bad_input_raises_a_clear_error(call, kind, text, tmp_path):
    with pytest.raises(kind) as err:
        call(tmp_path)
    assert text in str(err.value)


def test_there_are_thirty_cases_or_more():
    assert len(ERRORS) >= 30


def test_the_good_versions_of_the_same_inputs_work(tmp_path):
    """The errors above are the inputs' fault: the same calls with them fixed succeed."""
    groups = detect_frontiers(CELLS, (10, 10), FrontierSpec(min_group_size=1))
    assert int(groups.count) > 0
    grid = load_map_yaml(_yaml(tmp_path, "image: map.pgm\nresolution: 0.05\n"))
    assert grid.cells.shape == (3, 4) and set(np.unique(grid.cells)) <= {-1, 0, 100}
    log = read_carmen_log(_file(tmp_path, "ok.log", FLASER + FLASER))
    assert log.ranges.shape == (2, 4) and log.timestamps.tolist() == [12.5, 12.5]


def test_the_documented_submodules_are_attributes():
    assert frontiers.carmen.read_carmen_log is read_carmen_log
    assert frontiers.replay is not None and frontiers.scans is not None


@pytest.mark.parametrize("bad", ["pose", "point"])
def test_inside_jit_the_check_still_fires(bad):
    """Jitted in the caller's program, the traced checks fire when it runs."""
    if bad == "pose":
        fn, arg, text = (lambda p: _integrate(pose=p).log_odds), NAN_POSE, "pose must be finite"
    else:
        grid = OccupancyGrid.from_array(CELLS)
        fn, arg, text = (lambda x: frontiers.world_to_cell(grid, x)), np.array([np.nan, 0.5]), (
            "the point must be finite")
    try:
        jax.block_until_ready(jax.jit(fn)(arg))
    except Exception as err:  # JAX's runtime error around the check's message
        assert text in str(err)
    else:
        pytest.fail("no error under jit")
