"""Tables 5.1 and 5.2: centroid and orientation errors of System 1 and the ICP-integrated
system on the five brick-pile scenarios of Figure 5.6.

Each scenario (`scenes.fig5_6_scenario`: six green bricks settled by MuJoCo, seen by a D435
2 m away) is rendered once and given `N_T` independent noise draws (the still camera's frames;
noise `paper_figs._pose_scenes.GAZEBO`). System 1 runs on every frame and averages the best
surface's pose (eqs. 5.24-5.28). The ICP-integrated system runs the same front end on one
frame, then fits a planar model of the matched brick face (points every voxel leaf) to the
selected surface with Open3D's point-to-point `registration_icp`, from the surface centroid
with the camera's orientation (no PCA orientation: that would be System 1). Ground truth: the
brick whose box the surface lies on (smallest |signed distance| of the surface centroid); the
centroid error (eq. 5.29) is to that brick's centre, the orientation error (eq. 5.30) between
the estimated face normal and the brick's axis closest to it, sign-free (the surface's z axis
points into the brick by construction). A last row repeats both systems with System 1's
`partial_faces="visibility"`: partly hidden faces placed from their unoccluded edge may then
be selected (ICP is run on the same surface).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from paper_figs import _pose_scenes as ps  # noqa: E402
from paper_figs.registry import Row  # noqa: E402
from pose import (  # noqa: E402
    System1Config,
    average_poses,
    detect_surfaces,
    icp_open3d,
    plane_model_cloud,
)
from scenes import fig5_6_scenario  # noqa: E402

TITLE = "Tables 5.1/5.2: System 1 vs the ICP-integrated system, centroid and orientation errors"
N_FRAMES = {True: 2, False: 10}
SIZE = {True: (240, 320), False: (480, 640)}
THESIS_CENTROID = {
    "ICP": [0.05, 0.31, 0.31, 0.13, 0.08],
    "System 1": [0.05, 0.01, 0.04, 0.06, 0.06],
}
THESIS_ANGLE = {"ICP": [0.06, 0.16, 0.06, 0.06, 0.06], "System 1": [0.0, 0.02, 0.06, 0.01, 0.06]}


def system1_config(
    T_base_cam: np.ndarray,
    dims=(0.6, 0.2, 0.2),
    hue=(100.0, 160.0),
    capacity: int = System1Config.capacity,
    partial_faces: str = "reject",
) -> System1Config:
    """System 1's settings for the simulated D435 frames (green bricks by default; the
    default voxel capacity holds a whole 640x480 frame)."""
    return System1Config(
        z_limit=4.0,
        use_hue=True,
        hue_low=hue[0],
        hue_high=hue[1],
        min_saturation=0.3,
        curvature_threshold=0.15,
        smoothness=float(np.deg2rad(8.0)),
        dims=dims,
        T_base_cam=tuple(map(tuple, np.asarray(T_base_cam).tolist())),
        capacity=capacity,
        partial_faces=partial_faces,
    )


def _box_sdf(p, centre, R, extent):
    q = np.abs(R.T @ (p - centre)) - np.asarray(extent) / 2
    return np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0.0)


def ground_truth_brick(centroid, centres, rots, extents):
    """Index of the brick whose surface the centroid lies on."""
    d = [abs(_box_sdf(centroid, c, R, e)) for c, R, e in zip(centres, rots, extents, strict=True)]
    return int(np.argmin(d))


def axis_error(u, R):
    """Sign-free angle between `u` and the closest of the axes (columns) of `R`."""
    c = np.clip(np.max(np.abs(R.T @ (u / np.linalg.norm(u)))), 0, 1)
    return float(np.arccos(c))


def icp_integrated(
    frame, config: System1Config, *, max_distance: float = 0.1, from_centroid: bool = True
):
    """The ICP-integrated system on one `System1Frame`: `(object centre, z axis, fitness)`.

    `from_centroid`: start at the surface centroid with the camera's orientation; otherwise at
    the identity (the model at the camera origin), PCL's default start.
    """
    best = frame.best
    i = int(best.index)
    labels = np.asarray(frame.segments.labels)
    pts = np.asarray(frame.cloud.points)[(labels == i) & np.asarray(frame.cloud.valid)]
    w, h = float(best.width), float(best.height)
    faces = [
        (max(a, b), min(a, b), d)
        for a, b, d in [
            (config.dims[0], config.dims[1], config.dims[2]),
            (config.dims[0], config.dims[2], config.dims[1]),
            (config.dims[1], config.dims[2], config.dims[0]),
        ]
    ]
    a, b, depth = min(faces, key=lambda f: abs(f[0] - w) + abs(f[1] - h))
    model = plane_model_cloud(a, b, config.leaf)
    T0 = np.eye(4)
    if from_centroid:
        T0[:3, 3] = pts.mean(0)
    out = icp_open3d(model, pts, T0, max_distance=max_distance, max_iterations=50)
    T = np.asarray(out.transformation)
    z = T[:3, 2]
    away = z if np.dot(z, T[:3, 3]) > 0 else -z
    return T[:3, 3] + depth / 2 * away, z, float(out.fitness)


def scenario_frames(out: Path, k: int, quick: bool, n_frames: int | None = None):
    """Scenario k's frames (noisy clouds), ground truth and camera-to-base transform."""
    h, w = SIZE[quick]
    sc = fig5_6_scenario(k, height=h, width=w)
    q = ps.settled_qpos(out, sc, 10 + k)
    exact = ps.exact_frame(out, sc, q, 0, "exact")
    clouds, _ = ps.noisy_clouds(sc, exact, 0, n_frames or N_FRAMES[quick], seed=100 + k)
    centres, rots = ps.objects_in_camera(sc, q, 0)
    extents = np.asarray(sc.model.extents)
    T_bc = ps.base_from_camera(np.asarray(sc.cameras.T_world_cam[0]))
    return clouds, (centres, rots, extents), T_bc


def evaluate_scenario(out: Path, k: int, quick: bool, partial_faces: str = "reject") -> dict:
    clouds, (centres, rots, extents), T_bc = scenario_frames(out, k, quick)
    cfg = system1_config(T_bc, partial_faces=partial_faces)
    frames = [detect_surfaces(c, cfg) for c in clouds]
    poses = jax.tree.map(lambda *x: np.stack(x), *[f.best for f in frames])
    avg = average_poses(poses)
    result = dict(scenario=k, found=bool(avg.found), frames_found=int(np.sum(poses.found)))
    if not bool(avg.found):
        return result
    c1 = np.asarray(avg.object_centre, np.float64)
    z1 = np.asarray(avg.rotation, np.float64)[:, 2]
    g = ground_truth_brick(np.asarray(avg.centroid, np.float64), centres, rots, extents)
    # ICP on the last frame that selected the averaged surface (the same brick face)
    c_avg = np.asarray(avg.centroid, np.float64)
    last = next(
        f
        for f in reversed(frames)
        if bool(f.best.found) and np.linalg.norm(np.asarray(f.best.centroid) - c_avg) <= 0.1
    )
    c_icp, z_icp, fitness = icp_integrated(last, cfg)
    # PCL's defaults, as the thesis likely ran it: identity start, unbounded correspondences
    c_id, z_id, _ = icp_integrated(last, cfg, max_distance=10.0, from_centroid=False)
    result.update(
        brick=g,
        truth=centres[g],
        system1=c1,
        icp=c_icp,
        e_system1=float(np.linalg.norm(c1 - centres[g])),
        e_icp=float(np.linalg.norm(c_icp - centres[g])),
        a_system1=axis_error(z1, rots[g]),
        a_icp=axis_error(z_icp, rots[g]),
        e_icp_identity=float(np.linalg.norm(c_id - centres[g])),
        a_icp_identity=axis_error(z_id, rots[g]),
        icp_fitness=fitness,
        width=float(avg.width),
        height=float(avg.height),
    )
    return result


def run(quick: bool, out: Path) -> list[Row]:
    results = [evaluate_scenario(out, k, quick) for k in range(1, 6)]
    placed = [evaluate_scenario(out, k, quick, "visibility") for k in range(1, 6)]
    ok = [r for r in results if r["found"]]
    rows: list[Row] = []
    for r in results:
        k = r["scenario"]
        if not r["found"]:
            rows.append(Row("5.1", f"scenario {k}", "found", "no rectangle found", ""))
            continue
        rows.append(
            Row(
                "5.1",
                f"scenario {k}: centroid error ICP / System 1 (m)",
                f"{THESIS_CENTROID['ICP'][k - 1]:.2f} / {THESIS_CENTROID['System 1'][k - 1]:.2f}",
                f"{r['e_icp']:.3f} / {r['e_system1']:.3f}",
                f"brick {r['brick']}, face {r['width']:.2f} x {r['height']:.2f} m, "
                f"{r['frames_found']} frames",
            )
        )
        rows.append(
            Row(
                "5.2",
                f"scenario {k}: orientation error ICP / System 1 (rad)",
                f"{THESIS_ANGLE['ICP'][k - 1]:.2f} / {THESIS_ANGLE['System 1'][k - 1]:.2f}",
                f"{r['a_icp']:.3f} / {r['a_system1']:.3f}",
                f"ICP fitness {r['icp_fitness']:.2f}",
            )
        )
    if ok:
        rows.append(
            Row(
                "5.1",
                "mean centroid error ICP / System 1 (m)",
                "0.176 / 0.044",
                f"{np.mean([r['e_icp'] for r in ok]):.3f} / "
                f"{np.mean([r['e_system1'] for r in ok]):.3f}",
                f"{len(ok)} of 5 scenarios; {N_FRAMES[quick]} frames averaged",
            )
        )
        rows.append(
            Row(
                "5.1/5.2",
                "mean errors, ICP from the identity with unbounded correspondences",
                "0.176 m / 0.08 rad (ICP)",
                f"{np.mean([r['e_icp_identity'] for r in ok]):.3f} m / "
                f"{np.mean([r['a_icp_identity'] for r in ok]):.3f} rad",
                "PCL's default start; the row above starts ICP at the surface centroid",
            )
        )
        rows.append(
            Row(
                "5.2",
                "mean orientation error ICP / System 1 (rad)",
                "0.08 / 0.03",
                f"{np.mean([r['a_icp'] for r in ok]):.3f} / "
                f"{np.mean([r['a_system1'] for r in ok]):.3f}",
                "sign-free axis angle (eq. 5.30)",
            )
        )
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.4))
        x = np.array([r["scenario"] for r in ok])
        for ax, key, thesis, unit in (
            (ax1, "e", THESIS_CENTROID, "m"),
            (ax2, "a", THESIS_ANGLE, "rad"),
        ):
            ax.bar(x - 0.2, [r[f"{key}_icp"] for r in ok], 0.4, label="ICP-integrated (ours)")
            ax.bar(x + 0.2, [r[f"{key}_system1"] for r in ok], 0.4, label="System 1 (ours)")
            ax.plot(np.arange(1, 6), thesis["ICP"], "kx", label="thesis ICP")
            ax.plot(np.arange(1, 6), thesis["System 1"], "k+", label="thesis System 1")
            ax.set(xlabel="scenario", ylabel=f"error ({unit})")
        ax1.set_title("Table 5.1: centroid")
        ax2.set_title("Table 5.2: orientation")
        ax1.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "table5_1_5_2.png", dpi=120)
        plt.close(fig)
    done = [r for r in placed if r["found"]]
    if done:
        rows.append(
            Row(
                "5.1",
                "partly hidden faces placed from their unoccluded edge: ICP / System 1 (m)",
                "",
                f"{np.mean([r['e_icp'] for r in done]):.3f} / "
                f"{np.mean([r['e_system1'] for r in done]):.3f}",
                "per scenario System 1 "
                + ", ".join(f"{r['e_system1']:.3f}" for r in done)
                + "; faces "
                + ", ".join(f"{r['width']:.2f}x{r['height']:.2f}" for r in done)
                + " (partial_faces='visibility'; ICP fits the same surface)",
            )
        )
    return rows
