"""The frame message: one RGB-D frame's calibration, timing, codecs and payloads, as bytes.

Layout (little-endian), version 1:

=========  ======================================================================
bytes      field
=========  ======================================================================
4          magic ``b"APJF"``
1, 1       version (1), flags (reserved, 0)
2, 4       camera id (u16), sequence number (u32)
8, 8       capture time, send time (u64, nanoseconds since the Unix epoch)
2 x 4      depth height, width; colour height, width (u16)
8          depth scale, units per metre (f64)
9 x 8      depth intrinsics ``K_depth`` (f64, row-major)
9 x 8      colour intrinsics ``K_colour``
16 x 8     ``T_colour_depth``, depth to colour frame
16 x 8     ``T_world_depth``, the depth camera's pose
4 x 1      depth codec id, depth parameter, colour codec id, colour parameter
3 x 4      depth, colour and annotation payload lengths (u32)
...        the three payloads, in that order
4          CRC-32 (zlib) of everything before it
=========  ======================================================================

The fixed header is 460 bytes (`HEADER_BYTES`). `unpack_message` checks the magic, version,
sizes, codec ids, calibration and CRC, and raises `MessageError` (a `ValueError`) naming the
first problem: a truncated, padded, corrupted or foreign message never parses into a frame.
"""

from __future__ import annotations

import dataclasses
import functools
import struct
import zlib

import numpy as np

from stream.annotations import BoxAnnotations, pack_boxes, unpack_boxes
from stream.camera import RGBDCamera, check_intrinsics, check_transform
from stream.codecs import (
    CodecError,
    ColourCodec,
    DepthCodec,
    JpegColour,
    NoColour,
    SplitJpeg,
    codec_from_id,
)

__all__ = [
    "HEADER_BYTES",
    "MAGIC",
    "VERSION",
    "DecodedFrame",
    "FrameMessage",
    "MessageError",
    "decode_frame",
    "encode_frame",
    "pack_message",
    "unpack_message",
]

MAGIC = b"APJF"
VERSION = 1
_HEADER = struct.Struct("<4sBBHIQQHHHHd9d9d16d16dBBBBIII")
HEADER_BYTES = _HEADER.size
_CRC = struct.Struct("<I")
# A sanity bound for a declared payload: 64 MiB (a raw 4K RGB-D frame is ~37 MiB).
MAX_PAYLOAD = 64 << 20
# The thesis' codecs: split-plane JPEG depth and JPEG colour at the highest quality.
_THESIS_DEPTH = SplitJpeg(100)
_THESIS_COLOUR = JpegColour(100)


class MessageError(ValueError):
    """Bytes that are not a well-formed, intact frame message."""


@dataclasses.dataclass(frozen=True)
class FrameMessage:
    """One encoded RGB-D frame: header fields and the still-encoded payloads.

    **Fields:** `seq` (u32), `camera_id` (u16), `capture_ns` / `send_ns` (u64, ns since the
    epoch), `depth_shape` / `colour_shape` (`(height, width)`; colour `(0, 0)` without colour),
    `depth_scale` (units per metre), `K_depth`, `K_colour` (`3 x 3`), `T_colour_depth`,
    `T_world_depth` (`4 x 4`), `depth_codec`, `colour_codec`, and the payload bytes `depth`,
    `colour`, `annotations` (empty when absent).
    """

    seq: int
    camera_id: int
    capture_ns: int
    send_ns: int
    depth_shape: tuple[int, int]
    colour_shape: tuple[int, int]
    depth_scale: float
    K_depth: np.ndarray
    K_colour: np.ndarray
    T_colour_depth: np.ndarray
    T_world_depth: np.ndarray
    depth_codec: DepthCodec
    colour_codec: ColourCodec
    depth: bytes
    colour: bytes = b""
    annotations: bytes = b""

    @property
    def nbytes(self) -> int:
        """Size of the packed message."""
        return HEADER_BYTES + len(self.depth) + len(self.colour) + len(self.annotations) + 4

    def camera(self) -> RGBDCamera:
        """The calibration the header carries (one object per distinct calibration: a stream
        of frames from one camera builds it once)."""
        colour_shape = self.colour_shape if self.colour_shape != (0, 0) else self.depth_shape
        arrays = (self.K_depth, self.K_colour, self.T_colour_depth, self.T_world_depth)
        key = b"".join(np.asarray(a, np.float64).tobytes() for a in arrays)
        return _camera(key, tuple(self.depth_shape), tuple(colour_shape), self.depth_scale)

    def with_send_time(self, send_ns: int) -> FrameMessage:
        return dataclasses.replace(self, send_ns=int(send_ns))


@functools.lru_cache(maxsize=16)
def _camera(key: bytes, depth_shape, colour_shape, depth_scale: float) -> RGBDCamera:
    floats = np.frombuffer(key, np.float64)
    return RGBDCamera.create(
        floats[:9].reshape(3, 3),
        depth_shape,
        K_colour=floats[9:18].reshape(3, 3),
        colour_shape=colour_shape,
        T_colour_depth=floats[18:34].reshape(4, 4),
        T_world_depth=floats[34:50].reshape(4, 4),
        depth_scale=depth_scale,
    )


def _check_stamps(seq, camera_id, capture_ns, send_ns) -> None:
    for name, value, bits in (("seq", seq, 32), ("camera_id", camera_id, 16),
                              ("capture_ns", capture_ns, 64), ("send_ns", send_ns, 64)):
        if not 0 <= int(value) < 2**bits:
            raise ValueError(f"{name} must fit an unsigned {bits}-bit integer, got {value}")


def pack_message(message: FrameMessage) -> bytes:
    """The bytes of `message` (layout in the module notes)."""
    m = message
    _check_stamps(m.seq, m.camera_id, m.capture_ns, m.send_ns)
    for name, payload in (("depth", m.depth), ("colour", m.colour),
                          ("annotations", m.annotations)):
        if len(payload) > MAX_PAYLOAD:
            raise ValueError(f"{name} payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    header = _HEADER.pack(
        MAGIC, VERSION, 0, m.camera_id, m.seq, m.capture_ns, m.send_ns,
        *m.depth_shape, *m.colour_shape, float(m.depth_scale),
        *np.asarray(m.K_depth, np.float64).ravel(), *np.asarray(m.K_colour, np.float64).ravel(),
        *np.asarray(m.T_colour_depth, np.float64).ravel(),
        *np.asarray(m.T_world_depth, np.float64).ravel(),
        m.depth_codec.codec_id, m.depth_codec.param, m.colour_codec.codec_id,
        m.colour_codec.param, len(m.depth), len(m.colour), len(m.annotations),
    )  # fmt: skip
    body = b"".join((header, m.depth, m.colour, m.annotations))
    return body + _CRC.pack(zlib.crc32(body))


def unpack_message(data: bytes) -> FrameMessage:
    """Parse and check the bytes of one message.

    **Raises:** `MessageError` for anything but an intact version-1 frame message: wrong magic
    or version, truncated or trailing bytes, a CRC mismatch, unknown codecs, or a malformed
    calibration.
    """
    data = memoryview(bytes(data))
    if len(data) < HEADER_BYTES + _CRC.size:
        raise MessageError(f"truncated: {len(data)} bytes, a frame message has at least "
                           f"{HEADER_BYTES + _CRC.size}")
    fields = _HEADER.unpack_from(data)
    magic, version = fields[0], fields[1]
    if magic != MAGIC:
        raise MessageError(f"not a frame message: magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise MessageError(f"frame message version {version}, this reader knows {VERSION}")
    n_depth, n_colour, n_annot = fields[-3:]
    expected = HEADER_BYTES + n_depth + n_colour + n_annot + _CRC.size
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "trailing bytes"
        raise MessageError(f"{what}: {len(data)} bytes, the header declares {expected}")
    (crc,) = _CRC.unpack_from(data, expected - _CRC.size)
    if zlib.crc32(data[: expected - _CRC.size]) != crc:
        raise MessageError("corrupt: CRC-32 mismatch")
    (_, _, _, camera_id, seq, capture_ns, send_ns, dh, dw, ch, cw, depth_scale) = fields[:12]
    floats = np.asarray(fields[12:62], np.float64)
    depth_codec_id, depth_param, colour_codec_id, colour_param = fields[62:66]
    try:
        depth_codec = codec_from_id("depth", depth_codec_id, depth_param)
        colour_codec = codec_from_id("colour", colour_codec_id, colour_param)
        K_depth = check_intrinsics(floats[:9].reshape(3, 3), "K_depth")
        K_colour = check_intrinsics(floats[9:18].reshape(3, 3), "K_colour")
        T_colour_depth = check_transform(floats[18:34].reshape(4, 4), "T_colour_depth")
        T_world_depth = check_transform(floats[34:50].reshape(4, 4), "T_world_depth")
    except (CodecError, ValueError) as err:
        raise MessageError(f"bad header: {err}") from err
    if dh == 0 or dw == 0:
        raise MessageError(f"bad header: empty depth image {dh}x{dw}")
    if (ch == 0) != (cw == 0) or ((ch == 0) != isinstance(colour_codec, NoColour)):
        raise MessageError(f"bad header: colour image {ch}x{cw} with codec {colour_codec.name}")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise MessageError(f"bad header: depth scale {depth_scale}")
    start = HEADER_BYTES
    depth = bytes(data[start : start + n_depth])
    colour = bytes(data[start + n_depth : start + n_depth + n_colour])
    annotations = bytes(data[start + n_depth + n_colour : start + n_depth + n_colour + n_annot])
    return FrameMessage(
        seq, camera_id, capture_ns, send_ns, (dh, dw), (ch, cw), float(depth_scale), K_depth,
        K_colour, T_colour_depth, T_world_depth, depth_codec, colour_codec, depth, colour,
        annotations,
    )  # fmt: skip


def encode_frame(
    camera: RGBDCamera,
    depth,
    colour=None,
    *,
    depth_codec: DepthCodec = _THESIS_DEPTH,
    colour_codec: ColourCodec = _THESIS_COLOUR,
    seq: int = 0,
    camera_id: int = 0,
    capture_ns: int = 0,
    send_ns: int = 0,
    boxes: BoxAnnotations | None = None,
) -> FrameMessage:
    """Encode one frame: `depth` a `camera.depth_shape` uint16 image in `camera.depth_scale`
    units, `colour` a `camera.colour_shape + (3,)` uint8 RGB image (ignored, and not sent, with
    `NoColour`), `boxes` optional annotations sent beside the frame.

    **Raises:** `ValueError` for images that do not match the camera or the codecs, or a
    sequence number, camera id or time that does not fit its field.
    """
    _check_stamps(seq, camera_id, capture_ns, send_ns)
    if not isinstance(depth_codec, DepthCodec):
        raise ValueError(f"depth_codec must be a depth codec (SplitJpeg, Png16, Rvl, RawDepth), "
                         f"got {type(depth_codec).__name__}")
    if not isinstance(colour_codec, ColourCodec):
        raise ValueError(f"colour_codec must be a colour codec (JpegColour, RawColour, "
                         f"NoColour), got {type(colour_codec).__name__}")
    depth = np.asarray(depth)
    if depth.shape != tuple(camera.depth_shape):
        raise ValueError(f"depth shape {depth.shape} is not the camera's {camera.depth_shape}")
    if isinstance(colour_codec, NoColour):
        colour_payload, colour_shape = b"", (0, 0)
    else:
        if colour is None:
            raise ValueError(f"colour codec {colour_codec.name} needs a colour image")
        colour = np.asarray(colour)
        if colour.shape[:2] != tuple(camera.colour_shape):
            raise ValueError(
                f"colour shape {colour.shape} is not the camera's {camera.colour_shape}"
            )
        colour_payload, colour_shape = colour_codec.encode(colour), tuple(camera.colour_shape)
    return FrameMessage(
        seq=int(seq),
        camera_id=int(camera_id),
        capture_ns=int(capture_ns),
        send_ns=int(send_ns),
        depth_shape=tuple(camera.depth_shape),
        colour_shape=colour_shape,
        depth_scale=float(camera.depth_scale),
        K_depth=np.asarray(camera.K_depth, np.float64),
        K_colour=np.asarray(camera.K_colour, np.float64),
        T_colour_depth=np.asarray(camera.T_colour_depth, np.float64),
        T_world_depth=np.asarray(camera.T_world_depth, np.float64),
        depth_codec=depth_codec,
        colour_codec=colour_codec,
        depth=depth_codec.encode(depth),
        colour=colour_payload,
        annotations=b"" if boxes is None else pack_boxes(boxes),
    )


@dataclasses.dataclass(frozen=True)
class DecodedFrame:
    """A decoded frame: uint16 `depth`, uint8 `colour` (None without colour), `boxes` (None
    without annotations), and the `camera` calibration from the header."""

    seq: int
    capture_ns: int
    camera: RGBDCamera
    depth: np.ndarray
    colour: np.ndarray | None
    boxes: BoxAnnotations | None


def decode_frame(message: FrameMessage) -> DecodedFrame:
    """Decode the payloads of `message`.

    **Raises:** `MessageError` when a payload does not decode to the size the header states.
    """
    try:
        depth = message.depth_codec.decode(message.depth, message.depth_shape)
        colour = message.colour_codec.decode(message.colour, message.colour_shape)
        boxes = unpack_boxes(message.annotations) if message.annotations else None
    except ValueError as err:
        raise MessageError(f"frame {message.seq}: {err}") from err
    return DecodedFrame(message.seq, message.capture_ns, message.camera(), depth, colour, boxes)
