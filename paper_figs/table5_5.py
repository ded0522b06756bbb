"""Table 5.5: System 2's bounding-box centres for seven trials of primitives, two cameras.

**Scenes.** `scenes.table5_5_trial(k)`, k = 1..7 (15 objects: one in each of trials 1-3, three
in each of trials 4-7), places Gazebo's unit box, sphere (diameter 1 m) and cylinder (1 m
across and high) on flat ground so that their centres are Table 5.5's box centres in the first
camera's optical frame. Two calibrated D435 cameras see them (noise
`paper_figs._pose_scenes.GAZEBO`, as Tables 5.1-5.4), both about 0.1 and 0.5 m above the
ground (the table's centres put the objects 0.4 m above the first camera), so no top face is
seen. The thesis places its cameras "facing the objects from multiple viewpoints"; two
placements of the second camera are run:

- *quarter turn*: a quarter turn about the objects' centroid from the first camera (same
  height and distance), so the fused cloud covers two faces of each object that meet at an
  edge;
- *side by side*: `scenes`' own pair, 0.6 m beside and 0.4 m above the first camera, so both
  see (nearly) the same front faces.

**Boxes.** System 2 (`pose.system2_fused`, the clouds fused in the world frame) with three box
fits (`pose.footprint` has the maths):

- *gravity box* (the default): up the RANSAC plane's normal, across the footprint's
  minimum-perimeter rectangle, from the plane to the highest point; a side that a camera sees
  (within 60 degrees of its normal) sits at the density mode of the points near it, not at
  the outermost noisy point (depth noise at 4-5 m is 2-3 cm here); the footprint leaves out
  points less than 5 cm above the plane (ground noise above the RANSAC threshold that joins
  an object's cluster);
- *gravity box, class extents known*: Gazebo's unit shapes, `(1, 1, 1)` m for every object
  (the caller's knowledge of the class, never the scene's ground truth); the box keeps them
  and extends away from the cameras from the faces they see;
- *PCA box*: extremes along the cluster's principal axes (the thesis' box).

From an L-shaped pair of faces the PCA box is turned about 45 degrees from the object's edges
and its centre pulled towards the cameras. A round object seen from one side has a footprint
of half a disc (three quarters with the quarter-turn pair), so a box fitted to the points
alone sits up to half a radius in front of its centre; known extents undo it. With two
cameras a face is a near face when either camera sees it.

**Matching.** Objects and box centres are compared in camera 1's frame (the table's frame).
All object-box pairs within the gate `GATE` (0.25 m) are taken in order of increasing
distance, each object and each box at most once: a matched object's error is the Euclidean
distance between its true centre (ground truth of the scene) and its box's centre; an object
left without a box is *missed*, a box left without an object is a *phantom*. Recall =
matched / objects, precision = matched / boxes. The mean error is over matched objects.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from paper_figs import _pose_scenes as ps  # noqa: E402
from paper_figs.registry import Row  # noqa: E402
from pose import System2Config, box_corners, system2_fused  # noqa: E402
from scenes import TABLE5_5_CENTRES, Camera, look_at, table5_5_trial  # noqa: E402

TITLE = "Table 5.5: System 2 bounding-box centres and errors, primitives seen by two cameras"
THESIS_ERROR = {
    1: {"box": 0.002},
    2: {"sphere": 0.0086},
    3: {"cylinder": 0.0059},
    4: {"box": 0.0032, "sphere": 0.041, "cylinder": 0.0221},
    5: {"box": 0.0033, "sphere": 0.07, "cylinder": 0.0319},
    6: {"box": 0.0, "sphere": 0.0778, "cylinder": 0.0437},
    7: {"box": 0.0054, "sphere": 0.1094, "cylinder": 0.0526},
}
THESIS_MEAN = float(np.mean([e for t in THESIS_ERROR.values() for e in t.values()]))
GATE = 0.25  # m: a box centre farther than this from every object matches none
UNIT_EXTENTS = (1.0, 1.0, 1.0)  # Gazebo's unit box, sphere and cylinder (scenes.primitives)
_BASE = dict(
    leaf=0.02,
    max_distance=8.0,
    ransac_threshold=0.02,
    cluster_tolerance=0.06,
    min_cluster_size=50,
    capacity=32768,
    max_clusters=64,
)
# the ground's depth noise at 4-5 m (2-3 cm) leaves points up to about 5 cm above the plane
_GRAVITY = dict(footprint_min_height=0.05)
ARMS = {
    "gravity box": System2Config(**_BASE, **_GRAVITY),
    "gravity box, class extents known": System2Config(**_BASE, **_GRAVITY, extents=UNIT_EXTENTS),
    "PCA box": System2Config(**_BASE, box="pca"),
}
PLACEMENTS = {"quarter turn": True, "side by side": False}
CONFIG = ARMS["gravity box"]


def opposite_pair(sc):
    """The scenario with its second camera a quarter turn about the objects from the first."""
    T1 = np.asarray(sc.cameras.T_world_cam[0])
    centroid = np.asarray(sc.model.init_pose)[:, :3].mean(0)
    eye1 = T1[:3, 3]
    dx, dy = eye1[0] - centroid[0], eye1[1] - centroid[1]
    eye2 = np.array([centroid[0] - dy, centroid[1] + dx, eye1[2]])
    T2 = np.asarray(look_at(eye2, centroid))
    cams = Camera(
        sc.cameras.K, jnp.asarray(np.stack([T1, T2])), sc.cameras.height, sc.cameras.width
    )
    return sc._replace(cameras=cams, name=sc.name + "_opposite")


def match(truth: np.ndarray, centres: np.ndarray, gate: float = GATE):
    """Greedy gated matching (module docstring): `box[i]` (index or -1) per object, and the
    boxes matched to no object."""
    d = np.linalg.norm(truth[:, None, :] - centres[None, :, :], axis=2)
    box = np.full(len(truth), -1)
    used = np.zeros(len(centres), bool)
    for flat in np.argsort(d, axis=None):
        i, j = np.unravel_index(flat, d.shape)
        if d[i, j] > gate:
            break
        if box[i] < 0 and not used[j]:
            box[i], used[j] = j, True
    return box, np.flatnonzero(~used)


def clouds_for(out: Path, k: int, quick: bool, quarter: bool):
    """The two cameras' noisy clouds, their `T_world_cam`s and the objects' world centres."""
    h, w = (240, 320) if quick else (480, 640)
    base = table5_5_trial(k, height=h, width=w)
    q = ps.settled_qpos(out, base, 0)
    sc = opposite_pair(base) if quarter else base
    clouds = []
    for cam in range(2):
        # camera 1 is the same in both placements: one render serves both
        exact = ps.exact_frame(out, base if cam == 0 else sc, q, cam, "exact")
        (c,), _ = ps.noisy_clouds(sc, exact, cam, 1, seed=500 + 10 * k + cam)
        clouds.append(c)
    Ts = [np.asarray(sc.cameras.T_world_cam[i]) for i in range(2)]
    return clouds, Ts, np.asarray(sc.model.init_pose)[:, :3]


def evaluate(det, Ts, truth_w):
    """Box centres in camera 1's frame, matched to the objects."""
    T1 = Ts[0]
    valid = np.asarray(det.valid)
    centres_c = (np.asarray(det.boxes.center)[valid] - T1[:3, 3]) @ T1[:3, :3]
    truth_c = (truth_w - T1[:3, 3]) @ T1[:3, :3]
    box, phantoms = match(truth_c, centres_c)
    errors = [
        float(np.linalg.norm(centres_c[j] - truth_c[i])) if j >= 0 else None
        for i, j in enumerate(box)
    ]
    found = [centres_c[j] if j >= 0 else None for j in box]
    return found, errors, len(centres_c), len(phantoms), np.asarray(box_corners(det.boxes))[valid]


def _figure(out: Path, k: int, clouds, Ts, corners):
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    for c, T in zip(clouds, Ts, strict=True):
        p = np.asarray(c.points)[np.asarray(c.valid)][::7]
        p = p @ T[:3, :3].T + T[:3, 3]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=0.2, alpha=0.3)
    for box in corners:
        for a in range(8):
            for b in range(a + 1, 8):
                if bin(a ^ b).count("1") == 1:
                    ax.plot(*np.stack([box[a], box[b]]).T, "r-", lw=1)
    span = np.ptp(np.concatenate([np.asarray(corners).reshape(-1, 3), [T[:3, 3] for T in Ts]]), 0)
    ax.set_box_aspect(np.maximum(span, 0.1))  # metres alike on the three axes
    ax.set_title(f"Fig. 5.8-like: trial {k}, fused cameras, gravity boxes")
    fig.savefig(out / "table5_5_boxes.png", dpi=120)
    plt.close(fig)


def _fmt(e):
    return "missed" if e is None else f"{e:.4f}"


def run(quick: bool, out: Path) -> list[Row]:
    trials = tuple(range(1, 8))
    rows: list[Row] = []
    summary: list[Row] = []
    for placement, quarter in PLACEMENTS.items():
        results = {arm: [] for arm in ARMS}  # per arm: (k, names, found, errors, boxes, ph)
        for k in trials:
            clouds, Ts, truth_w = clouds_for(out, k, quick, quarter)
            names = list(TABLE5_5_CENTRES[k])
            for arm, config in ARMS.items():
                det = system2_fused(jax.random.key(k), clouds, Ts, config)
                found, errors, n_boxes, n_ph, corners = evaluate(det, Ts, truth_w)
                results[arm].append((k, names, found, errors, n_boxes, n_ph))
                if quarter and arm == "gravity box" and k == 4:
                    _figure(out, k, clouds, Ts, corners)
        for arm, per_trial in results.items():
            label = f"{arm}, {placement}"
            errs, n_obj, n_match, n_boxes, n_ph = [], 0, 0, 0, 0
            for k, names, found, errors, boxes, ph in per_trial:
                matched = [e for e in errors if e is not None]
                errs += matched
                n_obj += len(names)
                n_match += len(matched)
                n_boxes += boxes
                n_ph += ph
                if arm == "gravity box" and quarter:
                    cells = [
                        f"{n} ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) {e:.4f}"
                        if e is not None
                        else f"{n} missed"
                        for n, c, e in zip(names, found, errors, strict=True)
                    ]
                else:
                    cells = [f"{n} {_fmt(e)}" for n, e in zip(names, errors, strict=True)]
                thesis = "; ".join(
                    f"{n} ({TABLE5_5_CENTRES[k][n][0]:.3f}, {TABLE5_5_CENTRES[k][n][1]:.3f}, "
                    f"{TABLE5_5_CENTRES[k][n][2]:.3f}) {THESIS_ERROR[k][n]}"
                    if arm == "gravity box" and quarter
                    else f"{n} {THESIS_ERROR[k][n]}"
                    for n in names
                )
                rows.append(
                    Row(
                        "5.5",
                        f"trial {k}, {label}: box centre (m), error (m)",
                        thesis,
                        "; ".join(cells),
                        f"{len(matched)}/{len(names)} found, {boxes} boxes, {ph} phantom",
                    )
                )
            mean = f"{np.mean(errs):.4f}" if errs else "n/a"
            precision = n_match / n_boxes if n_boxes else 0.0
            summary.append(
                Row(
                    "5.5",
                    f"mean box-centre error (m), recall, precision, phantoms: {label}",
                    f"{THESIS_MEAN:.4f} (15 objects), 15/15 found",
                    f"{mean}; recall {n_match}/{n_obj} ({n_match / n_obj:.0%}); precision "
                    f"{precision:.0%} ({n_boxes} boxes); {n_ph} phantom",
                    f"gate {GATE} m; target <= 0.032 m, recall 100 %, no phantom",
                )
            )
    return rows + summary
