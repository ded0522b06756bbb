"""Where the experiments find the shared real data (``../shared/data`` beside the checkout)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def data_dir() -> Path:
    """``$APJ_DATA_DIR`` if set, else ``../shared/data`` beside the repository."""
    path = Path(os.environ.get("APJ_DATA_DIR", REPO.parent / "shared" / "data"))
    if not path.exists():
        raise FileNotFoundError(
            f"shared data folder not found at {path}; set APJ_DATA_DIR to the folder holding "
            f"maps/ and pointclouds/"
        )
    return path


# Open3D's PrimeSense default (camera_primesense.json), the intrinsics of its RGBD test frames.
PRIMESENSE_K = ((525.0, 0.0, 319.5), (0.0, 525.0, 239.5), (0.0, 0.0, 1.0))


def read_trajectory_log(path: Path) -> list:
    """Camera-to-world 4x4 poses of a Redwood/Open3D ``.log`` file: per frame a line
    ``i j n`` and four rows of the matrix."""
    import numpy as np

    rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    if len(rows) % 5:
        raise ValueError(f"{path}: {len(rows)} non-empty lines, not a multiple of 5")
    poses = []
    for k in range(0, len(rows), 5):
        T = np.asarray(rows[k + 1 : k + 5], float)
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError(f"{path}: pose {k // 5} is not a 4x4 rigid transform")
        poses.append(T)
    return poses


def living_room_sequence():
    """The five RGB-D frames of ``pointclouds/open3d_testdata/RGBD`` (augmented ICL-NUIM living
    room: synthetic, simulated Kinect noise; see the data README) with their poses.

    **Returns:** ``(depth, colour, poses, K)``: `depth` ``float64[5, 480, 640]`` metres (0: no
    return), `colour` ``uint8[5, 480, 640, 3]``, `poses` ``float64[5, 4, 4]`` camera-to-world
    (`trajectory.log`), `K` ``float64[3, 3]`` (PrimeSense default).
    """
    import numpy as np
    from PIL import Image

    root = data_dir() / "pointclouds" / "open3d_testdata" / "RGBD"
    pairs = [line.split() for line in (root / "rgbd.match").read_text().splitlines() if line]
    depth = np.stack([np.asarray(Image.open(root / d), np.float64) / 1000.0 for d, _ in pairs])
    colour = np.stack([np.asarray(Image.open(root / c).convert("RGB")) for _, c in pairs])
    poses = np.stack(read_trajectory_log(root / "trajectory.log"))
    if len(poses) != len(depth):
        raise ValueError(f"{len(poses)} poses for {len(depth)} frames in {root}")
    return depth, colour, poses, np.asarray(PRIMESENSE_K)
