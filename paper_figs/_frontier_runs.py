"""Shared runs of Chapter 3's experiments: the six detectors over replayed logs and Experiment 1.

The thesis' Experiments 2 and 3 (a Gazebo Turtlebot3 and a real MP-700 in a UTS office, both
recorded as rosbags) are not available; real CARMEN logs stand in for them, replayed scan by scan
into a log-odds map: Freiburg 079 (a lab corridor, Fig. 3.7's small map), the Intel lab (Fig.
3.8's larger map) and the Freiburg campus (an outdoor 269 x 242 m map of 26 M cells at 0.05 m,
larger than Experiment 3's 4000 x 4000 cells: Fig. 3.9). Each run is computed once per output
folder and cached there, since several figures and Table 3.1 read it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from frontiers.carmen import read_carmen_log
from frontiers.detectors import DETECTORS
from frontiers.evaluation import compare_detectors
from frontiers.grid import load_map_yaml
from frontiers.replay import (
    KeepLast,
    default_waypoints,
    plan_trajectory,
    replay_log,
    replay_simulated,
)
from frontiers.scans import beam_angles
from paper_figs._cache import cached
from paper_figs._data import data_dir

NAMES = tuple(DETECTORS)  # Naive, NaiveAA, WFD, WFD-INC, EWFD, FTFD
ACTIVE_AREA = tuple(n for n in NAMES if DETECTORS[n].uses_active_area)
COLOURS = dict(
    zip(NAMES, ("#7f7f7f", "#1f77b4", "#8c564b", "#9467bd", "#2ca02c", "#d62728"), strict=True)
)

LOGS = {
    "fr079": dict(file="freiburg-079-corrected.log.gz", max_range=15.0, figure="3.7"),
    "intel": dict(file="intel-corrected.log.gz", max_range=15.0, figure="3.8"),
    "campus": dict(file="freiburg-campus-corrected.log.gz", max_range=30.0, figure="3.9"),
}
# Scans replayed and how sparsely the stateless detectors (Naive, WFD) are sampled.
SETTINGS = {
    True: {
        "fr079": dict(stop=1500, stateless_every=30),
        "intel": dict(stop=None, stateless_every=15),
        "campus": dict(stop=600, stateless_every=60),
    },
    False: {
        "fr079": dict(stop=None, stateless_every=5),
        "intel": dict(stop=None, stateless_every=2),
        "campus": dict(stop=None, stateless_every=20),
    },
}


def _summarise(runs, last) -> dict:
    """Per-detector arrays and the final map, without the large detector states."""
    return {
        "runs": {
            n: dict(
                step=r.step,
                seconds=r.seconds,
                processed=r.processed,
                evaluated=r.evaluated,
                n_frontier=r.n_frontier,
                first=r.first,
                final=r.final.frontier_mask(),
            )
            for n, r in runs.items()
        },
        "cells": last.cells.copy(),
        "robot": tuple(last.update.robot_cell),
        "n_scans": last.index + 1,
    }


def log_run(name: str, quick: bool, out: Path, *, resolution: float = 0.05, every: int = 1):
    """The six detectors over the replayed log `name` (cached in `out/cache`)."""
    cfg, settings = LOGS[name], SETTINGS[quick][name]
    key = f"log_{name}_{'quick' if quick else 'full'}_{resolution}_{every}"

    def compute():
        log = read_carmen_log(data_dir() / "maps" / "carmen_logs" / cfg["file"])
        stop = settings["stop"] if settings["stop"] is not None else len(log)
        tail = KeepLast(
            replay_log(log, resolution=resolution, max_range=cfg["max_range"], stop=stop)
        )
        runs = compare_detectors(
            tail,
            names=NAMES,
            every=every,
            stateless_every=settings["stateless_every"],
            progress=lambda s: tqdm(s, total=stop, desc=f"{name} replay", leave=False),
        )
        return _summarise(runs, tail.last)

    return cached(out, key, compute)


EXP1_BEAMS = 361  # 0.5 degree steps over 180 degrees, as a SICK laser


def experiment1_poses(quick: bool):
    """Experiment 1's ground truth and its pre-planned trajectory (fr079 stands in for the
    thesis' 1242 x 447 Freiburg lab image)."""
    truth = load_map_yaml(data_dir() / "maps" / "fr079_0.05.yaml")
    waypoints = default_waypoints(truth, n=8 if quick else 16)
    poses = plan_trajectory(truth, waypoints, step=0.5 if quick else 0.25)
    return truth, poses


def experiment1_run(quick: bool, out: Path, max_range_cells: int):
    """The detectors over Experiment 1's simulated run at one maximum sensor range (cells)."""
    key = f"exp1_{'quick' if quick else 'full'}_{max_range_cells}"

    def compute():
        truth, poses = experiment1_poses(quick)
        max_range = max_range_cells * float(truth.resolution)
        angles = beam_angles(EXP1_BEAMS, np.pi)
        tail = KeepLast(replay_simulated(truth, poses, angles, max_range=max_range))
        runs = compare_detectors(
            tail,
            names=NAMES,
            progress=lambda s: tqdm(
                s, total=len(poses), desc=f"exp1 {max_range_cells}", leave=False
            ),
        )
        return _summarise(runs, tail.last) | {"poses": poses}

    return cached(out, key, compute)


def per_iteration_ms(run: dict) -> float:
    """Mean time of the calls after the first, in milliseconds (the thesis leaves the first
    iteration out of its plots: Fig. 3.10 shows it alone)."""
    later = run["seconds"][~run["first"]]
    return 1e3 * float(np.mean(later if later.size else run["seconds"]))


def first_ms(run: dict) -> float:
    return 1e3 * float(run["seconds"][0])
