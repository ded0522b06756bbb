"""The GPIS map on a real multi-frame RGB-D sequence, against Open3D's TSDF of the same frames.

The sequence is the five frames of ``pointclouds/open3d_testdata/RGBD`` (`paper_figs._data
.living_room_sequence`: augmented ICL-NUIM living room, synthetic with simulated Kinect noise,
poses from its `trajectory.log`). In one run, on the same frames and poses:

- **ours**: every frame fused into the clustered map (`gpis_jax.integrate`, the classic field,
  GPisMap's kernel and cells, float32), then its zero level set meshed on a grid of side
  `grid` (`gpis_jax.marching_cubes`, voxels with field variance at most `MAX_VARIANCE`; grid
  points in a cell that holds no cluster read as empty space without a query);
- **the peer**: Open3D's TSDF, `open3d.t.geometry.VoxelBlockGrid` (voxel `grid`, truncation 4
  voxels, on the CPU) integrating the same frames, its mesh extracted by marching cubes. (The
  legacy `ScalableTSDFVolume` of open3d 0.20.0 extracted an empty mesh from these frames, with
  Open3D's own loaders and intrinsics too; Open3D calls the legacy API deprecated.)

Measured: the Chamfer distance (mean of the two directions' nearest-neighbour distances) and
the F-score at 1 cm (Knapitsch et al. 2017: the harmonic mean of the share of ours' surface
samples within 1 cm of the peer's and the other way round) between uniform samples of the two
meshes; the time to integrate a frame, each (after a first, compiling frame for ours; both on
the host's CPU unless jax runs on an accelerator, numpy conversion included for the peer); and
**the map's variance where the frames disagree**: at each vertex of our mesh, the spread
(standard deviation) over the frames that see it of each frame's depth there minus the
vertex's depth, against the map's variance at the vertex (Spearman's rank correlation, and
the median variance among the vertices of the top and bottom tenth of the spread).

Quick mode: every second pixel (320 x 240 frames) and a 2 cm grid; full: 640 x 480 and 1 cm.
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from gpis_jax import (  # noqa: E402
    ClassicField,
    Matern32,
    create_map,
    integrate,
    map_values,
    marching_cubes,
    sample_map,
)
from paper_figs._data import living_room_sequence  # noqa: E402
from paper_figs.registry import Row  # noqa: E402
from scenes.camera import Camera, project  # noqa: E402

TITLE = "GPIS on a real RGB-D sequence (living room, 5 frames) against Open3D's TSDF"
# the box the five frames' returns lie in (metres, world), with a margin
LOWER = (-2.7, 0.05, 1.55)
UPPER = (-1.0, 1.75, 4.3)
MAX_DEPTH = 4.0
MAX_VARIANCE = 0.5
F_THRESHOLD = 0.01
SAMPLES = 100_000
SETTINGS = {
    True: dict(step=2, grid=0.02, max_points=98304, max_clusters=12288),
    False: dict(step=1, grid=0.01, max_points=196608, max_clusters=16384),
}
QUERY_BATCH = 65536


def _frames(step: int):
    depth, _, poses, K = living_room_sequence()
    depth = np.where(depth < MAX_DEPTH, depth, 0.0)[:, ::step, ::step]
    K = K.copy()
    K[:2] /= step  # pixel u' of the subsampled image is pixel step * u' of the full one
    return depth, poses, K


def fuse(depth, poses, K, cfg):
    """Our map of the frames and the seconds each frame took (the first compiles)."""
    m = create_map(
        LOWER,
        UPPER,
        kernel=Matern32(0.04),
        field=ClassicField(),
        cell=0.05,
        leaf_per_cell=4,
        max_points=cfg["max_points"],
        max_clusters=cfg["max_clusters"],
        cluster_points=32,
        refit_batch=96,
        dtype=jnp.float32,
    )
    seconds = []
    for d, T in zip(depth, poses, strict=True):
        start = time.perf_counter()
        m, _ = integrate(m, jnp.asarray(d, jnp.float32), K, T)
        jax.block_until_ready(m.points)
        seconds.append(time.perf_counter() - start)
    return m, seconds


def sample_volume(m, res: float):
    """Distance and variance of the map on the grid (`gpis_jax.sample_map`): points in a cell
    without a cluster are empty space (distance `res`, variance 1) and are not queried."""
    v = sample_map(m, LOWER, UPPER, res, chunk=QUERY_BATCH)
    return v.lower, v.upper, v.distance, v.variance, v.queried


def tsdf_mesh(depth, poses, K, res: float):
    """Open3D's TSDF (`open3d.t.geometry.VoxelBlockGrid`, CPU) of the frames: the legacy mesh
    and the seconds each frame's integration took (the frame's conversion included)."""
    import open3d as o3d
    import open3d.core as o3c

    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=res,
        block_resolution=16,
        block_count=50_000,
        device=o3c.Device("CPU:0"),
    )
    intrinsic = o3c.Tensor(K, o3c.float64)
    seconds = []
    for d, T in zip(depth, poses, strict=True):
        start = time.perf_counter()
        image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d, np.float32)))
        extrinsic = o3c.Tensor(np.linalg.inv(T), o3c.float64)  # world to camera
        kw = dict(depth_scale=1.0, depth_max=MAX_DEPTH, trunc_voxel_multiplier=4.0)
        blocks = grid.compute_unique_block_coordinates(image, intrinsic, extrinsic, **kw)
        grid.integrate(blocks, image, intrinsic, extrinsic, **kw)
        seconds.append(time.perf_counter() - start)
    return grid.extract_triangle_mesh().to_legacy(), seconds


def _samples(vertices, faces, n: int, seed: int) -> np.ndarray:
    """`n` points uniform on a triangle mesh's surface (Open3D's `sample_points_uniformly`)."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, np.int32)),
    )
    return np.asarray(mesh.sample_points_uniformly(n).points)


def compare(ours: np.ndarray, peer: np.ndarray, threshold: float = F_THRESHOLD) -> dict:
    """Chamfer distance and F-score at `threshold` between two point samples (metres)."""
    from scipy.spatial import cKDTree

    d_op = cKDTree(peer).query(ours)[0]
    d_po = cKDTree(ours).query(peer)[0]
    precision, recall = float(np.mean(d_op < threshold)), float(np.mean(d_po < threshold))
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return dict(
        chamfer=float((d_op.mean() + d_po.mean()) / 2),
        precision=precision,
        recall=recall,
        fscore=f,
    )


def disagreement(vertices, depth, poses, K, gate: float = 0.05) -> np.ndarray:
    """Per vertex, the standard deviation over the frames that see it (depth residual within
    `gate`) of the frame's depth at its pixel minus the vertex's depth; NaN where fewer than
    two frames see it."""
    h, w = depth.shape[1:]
    residuals = []
    for d, T in zip(depth, poses, strict=True):
        uv, z = project(jnp.asarray(vertices), Camera(jnp.asarray(K), jnp.asarray(T), h, w))
        uv, z = np.asarray(uv), np.asarray(z)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        seen = np.zeros(len(vertices))
        seen[inside] = d[v[inside], u[inside]]  # 0: no return
        r = seen - z
        residuals.append(np.where(inside & (seen > 0) & (np.abs(r) <= gate), r, np.nan))
    residuals = np.stack(residuals)
    seen = np.sum(np.isfinite(residuals), axis=0)
    spread = np.full(len(vertices), np.nan)
    ok = seen >= 2
    spread[ok] = np.nanstd(residuals[:, ok], axis=0)
    return spread


def run(quick: bool, out: Path) -> list[Row]:
    from scipy.spatial import cKDTree
    from scipy.stats import spearmanr

    cfg = SETTINGS[quick]
    res = cfg["grid"]
    depth, poses, K = _frames(cfg["step"])
    m, ours_s = fuse(depth, poses, K, cfg)
    lo, hi, distance, variance, queried = sample_volume(m, res)
    mesh = marching_cubes(distance, lo, hi, mask=variance <= MAX_VARIANCE)
    peer, peer_s = tsdf_mesh(depth, poses, K, res)
    ours_pts = _samples(mesh.vertices, mesh.faces, SAMPLES, 0)
    peer_pts = _samples(np.asarray(peer.vertices), np.asarray(peer.triangles), SAMPLES, 1)
    stats = compare(ours_pts, peer_pts)

    verts = np.asarray(mesh.vertices, np.float64)
    _, var_v = map_values(m, verts, chunk=QUERY_BATCH)
    spread = disagreement(verts, depth, poses, K)
    ok = np.isfinite(spread)
    rho = float(spearmanr(spread[ok], var_v[ok]).statistic)
    lo_q, hi_q = np.quantile(spread[ok], [0.1, 0.9])
    var_low = float(np.median(var_v[ok][spread[ok] <= lo_q]))
    var_high = float(np.median(var_v[ok][spread[ok] >= hi_q]))
    # The fused measurement noise of the mapped point nearest each vertex: inverse-variance
    # fusion adds half of each move to it (`gpis_jax.map._fuse`), so it can follow disagreement
    # where the GP's posterior variance, which says where data are, does not.
    valid = np.asarray(m.valid)
    _, nearest = cKDTree(np.asarray(m.points)[valid]).query(verts[ok])
    noise_v = np.asarray(m.noise)[valid][nearest]
    rho_noise = float(spearmanr(spread[ok], noise_v).statistic)
    noise_low = float(np.median(noise_v[spread[ok] <= lo_q]))
    noise_high = float(np.median(noise_v[spread[ok] >= hi_q]))

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, pts, name in ((axes[0], ours_pts, "ours (GPIS)"), (axes[1], peer_pts, "Open3D TSDF")):
        sub = pts[:: max(1, len(pts) // 30000)]
        ax.scatter(sub[:, 0], sub[:, 2], c=-sub[:, 1], s=0.2, cmap="viridis")
        ax.set(title=f"{name}: surface samples (x, z; colour: height)", xlabel="x (m)",
               ylabel="z (m)", aspect="equal")
    fig.tight_layout()
    fig.savefig(out / "gpis_real_sequence.png", dpi=120)
    plt.close(fig)

    size = f"{depth.shape[2]}x{depth.shape[1]}"
    device = jax.devices()[0].platform
    note = (
        f"5 frames {size}, {1000 * res:.0f} mm grid, float32, {device}; both meshes sampled "
        f"uniformly ({SAMPLES} points each)"
    )
    per_frame = np.median(ours_s[1:])
    return [
        Row("GPIS real sequence", "Chamfer distance, ours vs Open3D TSDF", "-",
            f"{1000 * stats['chamfer']:.1f} mm", note),
        Row("GPIS real sequence", "F-score at 1 cm, ours vs Open3D TSDF", "-",
            f"{100 * stats['fscore']:.1f} %",
            f"precision {100 * stats['precision']:.1f} % (ours near the TSDF), recall "
            f"{100 * stats['recall']:.1f} %; {note}"),
        Row("GPIS real sequence", "integration time per frame, ours / Open3D TSDF", "-",
            f"{1000 * per_frame:.0f} ms / {1000 * np.median(peer_s):.0f} ms",
            f"median of frames 2-5 (ours' first, compiling: {ours_s[0]:.1f} s); ours on "
            f"{device}, Open3D on the CPU; map {int(m.num_points)} points, "
            f"{int(m.num_clusters)} clusters (dropped {int(m.dropped)}, pool overflow "
            f"{int(m.pool_overflow)}); {100 * queried:.0f} % of the grid queried"),
        Row("GPIS real sequence", "map variance where the frames disagree", "-",
            f"Spearman rho {rho:+.2f}",
            f"over {int(ok.sum())} mesh vertices seen by >= 2 frames: median variance "
            f"{var_low:.3g} where the frames' depth spread is in its lowest tenth, "
            f"{var_high:.3g} in its highest ({1000 * lo_q:.1f} / {1000 * hi_q:.1f} mm)"),
        Row("GPIS real sequence", "fused point noise where the frames disagree", "-",
            f"Spearman rho {rho_noise:+.2f}",
            f"the measurement noise variance of the mapped point nearest each of the same "
            f"vertices (GPisMap's fusion adds half of each move to it): median "
            f"{noise_low:.3g} m^2 in the lowest tenth of the spread, {noise_high:.3g} m^2 in "
            f"the highest"),
    ]
