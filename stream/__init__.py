"""Compressed RGB-D transmission and point-cloud reconstruction (thesis Chapter 6).

- calibration: `RGBDCamera` (depth and colour intrinsics, depth-to-colour extrinsic, pose,
  depth units), `primesense_camera`, `d435_like_camera`, `intrinsics_from_fov`;
- codecs: the thesis' split-plane JPEG depth `SplitJpeg`, lossless `Png16` and `Rvl`,
  `RawDepth`; colour `JpegColour`, `RawColour`, `NoColour`; `split_depth` / `merge_depth`;
- the frame message: `encode_frame`, `pack_message`, `unpack_message`, `decode_frame`;
- annotations beside a frame: `BoxAnnotations`, `pack_boxes`, `unpack_boxes`, `box_corners`,
  `boxes_from_labels`;
- jit-compiled reconstruction: `depth_to_points` (eq. 6.1), `register_colour` (eq. 6.2),
  `reconstruct`, `subsample`, `to_world`, `reconstruct_world`, `fuse_clouds`;
- decoded against sent: `depth_error` (mm, share over 1 cm, lost and spurious points), `psnr`;
- frames to replay: `load_tum_frame`, `load_organised_pcd`, `rescale_depth`; the loopback demo
  `run_loopback` (`python -m stream`);
- the operator link and viewer: `stream.link` (`FrameSender`, `Selection`), `stream.viewer`
  (`python -m stream.viewer`).

Codecs use kornia-rs (the `vision` extra); the PCD loader reads with `pose.read_pcd`.

**The input contract** (`tests/stream/test_stream_bad_input.py` holds a case for each rule):

- *Validated, with a `ValueError` naming the argument and the rule* (`CodecError` and
  `MessageError` are `ValueError`s): camera calibration (`RGBDCamera.create`: finite intrinsics
  with positive focal lengths and no skew, rigid poses, a positive scalar depth scale, 1..65535
  pixels); intrinsics and poses reaching the jitted functions (`depth_to_points`,
  `project_points`, `register_colour`, `reconstruct`, `to_world`, `reconstruct_world`: fx, fy >
  0 and finite, poses finite and rigid) and `depth_from_units`' scale, **also inside the
  compiled program** (`equinox.error_if`: the package's entry points raise the message first,
  `checks.clear_errors`; inside a caller's own `jit` the same message arrives wrapped in JAX's
  runtime error); image shapes and dtypes (uint16 depth, uint8 RGB colour, the camera's shapes,
  a `valid` mask of the points' shape); codecs of the right kind and their parameters;
  metres-to-units scales (finite and > 0); frame-message fields (sequence number, camera id and
  times must fit their fields, at `encode_frame` as at `pack_message`); every byte of a message,
  box annotations and selections (magic, version, sizes, CRC-32: a corrupt or truncated one
  never parses); box corners, scores, rotations, integer class ids and a 32-bit `seq`;
  selections' centres and scores; degenerate boxes (`points_in_box`); steps that are not
  positive integers (`subsample`, `run_loopback`, `depth_error`) and negative error thresholds;
  empty images (`psnr`); PCD files (a missing or inconsistent header, fewer or more rows than
  declared, truncated binary data) and unreadable PNGs (`load_tum_frame`): the file and the
  reason are named.
- *Masked, documented and never passed on as numbers*: depth 0, negative, NaN or inf is no
  return (`valid` false, the point 0); points outside the colour camera's view have no
  colour (`has_colour` false).
- *Flagged*: a loopback that sends nothing reports it first in `LoopbackStats.errors`
  (``stopped == "error"``), and `python -m stream` then exits 1.
"""

from stream.annotations import (
    BOX_EDGES,
    BoxAnnotations,
    box_corners,
    boxes_from_labels,
    pack_boxes,
    points_in_box,
    unpack_boxes,
)
from stream.camera import (
    RGBDCamera,
    d435_like_camera,
    intrinsics_from_fov,
    primesense_camera,
)
from stream.codecs import (
    CodecError,
    ColourCodec,
    DepthCodec,
    JpegColour,
    NoColour,
    Png16,
    RawColour,
    RawDepth,
    Rvl,
    SplitJpeg,
    depth_from_metres,
    merge_depth,
    split_depth,
)
from stream.evaluation import DepthError, depth_error, psnr
from stream.frames import RGBDFrame, load_organised_pcd, load_tum_frame, rescale_depth
from stream.loopback import LoopbackStats, run_loopback
from stream.message import (
    DecodedFrame,
    FrameMessage,
    MessageError,
    decode_frame,
    encode_frame,
    pack_message,
    unpack_message,
)
from stream.reconstruction import (
    ColouredCloud,
    depth_from_units,
    depth_to_points,
    every_for_share,
    fuse_clouds,
    project_points,
    reconstruct,
    reconstruct_world,
    register_colour,
    subsample,
    to_world,
    transform_points,
)

__all__ = [
    "BOX_EDGES",
    "BoxAnnotations",
    "CodecError",
    "ColourCodec",
    "ColouredCloud",
    "DecodedFrame",
    "DepthCodec",
    "DepthError",
    "FrameMessage",
    "JpegColour",
    "LoopbackStats",
    "MessageError",
    "NoColour",
    "Png16",
    "RGBDCamera",
    "RGBDFrame",
    "RawColour",
    "RawDepth",
    "Rvl",
    "SplitJpeg",
    "box_corners",
    "boxes_from_labels",
    "d435_like_camera",
    "decode_frame",
    "depth_from_metres",
    "depth_error",
    "depth_from_units",
    "depth_to_points",
    "encode_frame",
    "every_for_share",
    "fuse_clouds",
    "intrinsics_from_fov",
    "load_organised_pcd",
    "load_tum_frame",
    "merge_depth",
    "pack_boxes",
    "pack_message",
    "points_in_box",
    "primesense_camera",
    "project_points",
    "psnr",
    "reconstruct",
    "reconstruct_world",
    "register_colour",
    "rescale_depth",
    "run_loopback",
    "split_depth",
    "subsample",
    "to_world",
    "transform_points",
    "unpack_boxes",
    "unpack_message",
]
