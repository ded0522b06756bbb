"""Table 5.3: execution time of System 1 and of the ICP-integrated system.

On scenario 1 of Figure 5.6 (the frames of `paper_figs.table5_1_5_2`): System 1 processes its
`N_T` frames and averages them; the ICP-integrated system runs the front end on one frame and
then Open3D's ICP (and, beside it, this project's JAX ICP on the same problem). Times are
medians over repeats after a warm-up (compilation excluded), on this machine's CPU. The thesis'
Table 5.3 gives times on an i7-7700HQ laptop (its values are not in the text we have; it
reports that System 1 is "significantly" slower, the price of its accuracy).
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from paper_figs._timing import median_seconds
from paper_figs.registry import Row
from paper_figs.table5_1_5_2 import icp_integrated, scenario_frames, system1_config
from pose import average_poses, detect_surfaces, icp, plane_model_cloud

TITLE = "Table 5.3: execution time of System 1 and the ICP-integrated system (this CPU)"


def run(quick: bool, out: Path) -> list[Row]:
    clouds, _, T_bc = scenario_frames(out, 1, quick)
    cfg = system1_config(T_bc)
    repeats = 1 if quick else 10

    def system1():
        frames = [jax.block_until_ready(detect_surfaces(c, cfg)) for c in clouds]
        poses = jax.tree.map(lambda *x: np.stack(x), *[f.best for f in frames])
        return jax.block_until_ready(average_poses(poses))

    last = jax.block_until_ready(detect_surfaces(clouds[-1], cfg))

    def icp_system():
        frame = jax.block_until_ready(detect_surfaces(clouds[-1], cfg))
        return icp_integrated(frame, cfg)

    labels = np.asarray(last.segments.labels)
    pts = np.asarray(last.cloud.points)[
        (labels == int(last.best.index)) & np.asarray(last.cloud.valid)
    ]
    model = plane_model_cloud(0.6, 0.2, cfg.leaf)
    T0 = np.eye(4)
    T0[:3, 3] = pts.mean(0)

    def jax_icp_only():
        return jax.block_until_ready(
            icp(model, pts, T0, max_distance=0.1, max_iterations=50, search_cell=0.03)
        )

    def o3d_icp_only():
        from pose import icp_open3d

        return icp_open3d(model, pts, T0, max_distance=0.1, max_iterations=50)

    t1 = median_seconds(system1, repeats)
    t_icp = median_seconds(icp_system, repeats)
    t_front = median_seconds(
        lambda: jax.block_until_ready(detect_surfaces(clouds[-1], cfg)), repeats
    )
    t_jicp = median_seconds(jax_icp_only, repeats)
    t_oicp = median_seconds(o3d_icp_only, repeats)
    n = len(clouds)
    return [
        Row(
            "5.3",
            f"System 1, {n} frames + averaging (s)",
            "slower than ICP-integrated",
            f"{t1:.3f}",
            f"{t1 / n:.3f} s per frame; {clouds[0].capacity} pixels per frame",
        ),
        Row(
            "5.3",
            "ICP-integrated system, 1 frame + ICP (s)",
            "faster",
            f"{t_icp:.3f}",
            f"ratio System 1 / ICP-integrated {t1 / t_icp:.1f}x",
        ),
        Row(
            "5.3",
            "front end alone, one frame (s)",
            "-",
            f"{t_front:.3f}",
            "voxel, filters, normals, region growing, PCA, scores",
        ),
        Row(
            "5.3",
            "ICP alone: Open3D / JAX (ms)",
            "-",
            f"{t_oicp * 1e3:.1f} / {t_jicp * 1e3:.1f}",
            f"planar model of {len(model)} points to {len(pts)} surface points; JAX: 3 cm cells",
        ),
    ]
