"""RGB-D frames to stream: the TUM RGB-D PNG pair and organised PCD scans (mOSD).

An `RGBDFrame` is what a sender replays: a uint16 depth image, an RGB image, the camera and,
for labelled scans, the per-pixel labels. Loaders read the shared data's formats:

- `load_tum_frame`: a TUM RGB-D colour PNG and 16-bit depth PNG (5000 units per metre), Kinect v1
  intrinsics (`primesense_camera`);
- `load_organised_pcd`: an organised PCD (x y z rgba [label]) such as the mOSD scans, through
  Open3D's tensor reader (which keeps NaN points, so the organisation survives). Depth is the
  points' z, quantised to `depth_scale` units; the intrinsics are those of the sensor
  (`fx = fy = 525`, `c = (319.5, 239.5)` for mOSD, recovered exactly from the points).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
from PIL import Image

from stream.camera import RGBDCamera, primesense_camera
from stream.codecs import depth_from_metres

__all__ = ["RGBDFrame", "load_organised_pcd", "load_tum_frame", "rescale_depth"]


class RGBDFrame(NamedTuple):
    """`depth` uint16 (H, W) in `camera.depth_scale` units, `colour` uint8 (Hc, Wc, 3) RGB,
    `camera`, `labels` (H, W) or None, and a `name`."""

    depth: np.ndarray
    colour: np.ndarray
    camera: RGBDCamera
    labels: np.ndarray | None = None
    name: str = ""


def _read_image(path: Path, mode: str | None) -> np.ndarray:
    """The pixels of an image file; a `ValueError` naming the file when PIL cannot read it (a
    bad header, truncated data)."""
    try:
        with Image.open(path) as image:
            return np.asarray(image if mode is None else image.convert(mode))
    except (OSError, ValueError, SyntaxError) as err:  # PIL's errors for bad headers, data
        raise ValueError(f"{path}: unreadable image ({type(err).__name__}: {err})") from err


def load_tum_frame(colour_path, depth_path, *, depth_scale: float = 5000.0) -> RGBDFrame:
    """A TUM RGB-D frame (registered colour and depth PNGs, 640 x 480)."""
    colour_path, depth_path = Path(colour_path), Path(depth_path)
    for path in (colour_path, depth_path):
        if not path.exists():
            raise FileNotFoundError(f"RGB-D image not found: {path}")
    depth = _read_image(depth_path, None)
    colour = _read_image(colour_path, "RGB")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"{depth_path} is not a 16-bit single-channel PNG ({depth.dtype})")
    camera = primesense_camera(depth_scale)
    if depth.shape != camera.depth_shape or colour.shape[:2] != camera.colour_shape:
        raise ValueError(f"expected 640x480 images, got {depth.shape} and {colour.shape}")
    return RGBDFrame(depth, colour, camera, None, depth_path.stem)


def load_organised_pcd(
    path, *, K=None, depth_scale: float = 1000.0, label_field: str = "label"
) -> RGBDFrame:
    """An organised PCD scan as an RGB-D frame: depth = z quantised to `depth_scale` units per
    metre (NaN points: 0), colour from the rgb(a) field (black where absent), labels if the file
    has `label_field`. `K` defaults to Kinect v1's (mOSD).

    The file is read by `pose.read_pcd`, which refuses what it cannot read faithfully (a
    missing or inconsistent header, fewer or more rows than it declares, truncated or corrupt
    binary data), naming the file and the reason.

    **Raises:** `FileNotFoundError`; `ValueError` for such a file, or one that is not an
    organised 640 x 480 cloud for the default `K`.
    """
    from pose.io import read_pcd

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"point cloud not found: {path}")
    pcd = read_pcd(path)
    positions = np.stack([pcd.fields[k] for k in ("x", "y", "z")], -1).astype(np.float32)
    camera = primesense_camera(depth_scale)
    if K is not None:
        camera = RGBDCamera.create(K, camera.depth_shape, depth_scale=depth_scale)
    height, width = camera.depth_shape
    if positions.shape[0] != height * width:
        raise ValueError(f"{path} holds {positions.shape[0]} points, not an organised "
                         f"{width}x{height} cloud")
    depth = depth_from_metres(positions[:, 2].reshape(height, width), depth_scale)
    rgb = pcd.rgb
    if rgb is not None:
        colour = rgb.reshape(height, width, 3)
    else:
        colour = np.zeros((height, width, 3), np.uint8)
    labels = None
    if label_field in pcd.fields:
        labels = pcd.fields[label_field].reshape(height, width)
    return RGBDFrame(depth, colour, camera, labels, path.stem)


def rescale_depth(frame: RGBDFrame, depth_scale: float) -> RGBDFrame:
    """The frame with its depth re-quantised to `depth_scale` units per metre (e.g. TUM's 0.2 mm
    units to a D435's millimetres: ``depth_scale=1000``)."""
    metres = np.where(frame.depth > 0, frame.depth / float(frame.camera.depth_scale), np.nan)
    camera = RGBDCamera.create(
        np.asarray(frame.camera.K_depth), frame.camera.depth_shape,
        K_colour=np.asarray(frame.camera.K_colour), colour_shape=frame.camera.colour_shape,
        T_colour_depth=np.asarray(frame.camera.T_colour_depth),
        T_world_depth=np.asarray(frame.camera.T_world_depth), depth_scale=depth_scale,
    )  # fmt: skip
    return frame._replace(depth=depth_from_metres(metres, depth_scale), camera=camera)
