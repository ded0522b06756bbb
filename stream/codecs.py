"""Image codecs for RGB-D streaming: the thesis' split-plane JPEG depth, and lossless depth.

The thesis (Section 6.2.1.2) sends a 16-bit depth image as two 8-bit images, the upper and the
lower byte of every pixel, each JPEG-compressed "at the highest quality, to minimise data loss",
beside the JPEG colour image; the receiver decodes them and recombines
``depth = upper * 256 + lower``. JPEG is lossy at every quality (its DCT coefficients are
rounded), and the two planes fail in different ways:

- the **lower byte** wraps from 255 to 0 every 256 depth units (every 25.6 cm in millimetres), so
  it is a saw-tooth full of sharp edges, where JPEG rings;
- an error of one level in the **upper byte** moves the depth by 256 units (25.6 cm in
  millimetres), and it happens wherever JPEG's error crosses a rounding boundary, mostly at depth
  edges and next to invalid (zero) pixels, which also turn into spurious non-zero depth.

So the scheme is *not* lossless; `paper_figs/table6_2.py` measures how far it is from it. The
lossless options are 16-bit PNG (deflate) and RVL (Wilson, "Fast Lossless Depth Image
Compression", ISS 2017: run lengths of zero and non-zero pixels, then zig-zag deltas, in 4-bit
variable-length codes), both from kornia-rs.

Codecs are small frozen dataclasses with ``encode(image) -> bytes`` and
``decode(data, shape) -> image``; each has a one-byte ``codec_id`` and a one-byte ``param``
(quality or compression level) so that a frame message can name it (`codec_from_id`). Errors in
encoding input raise `ValueError`; undecodable bytes raise `CodecError` (a `ValueError`).

kornia-rs 0.2 encodes JPEG from 3-channel images only, so a grey plane is encoded as a grey RGB
image (R = G = B): libjpeg-turbo's RGB-to-Y weights sum to exactly one in its fixed point, so the
luma is the plane itself, the chroma planes are a constant 128 that costs about 1.5 kB per
640 x 480 image, and the plane is decoded as luma only (``mode="mono"``).
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import struct
import threading
from typing import ClassVar

import numpy as np

from optional_extras import require

__all__ = [
    "COLOUR_CODECS",
    "DEPTH_CODECS",
    "CodecError",
    "ColourCodec",
    "DepthCodec",
    "JpegColour",
    "NoColour",
    "Png16",
    "RawColour",
    "RawDepth",
    "Rvl",
    "SplitJpeg",
    "codec_from_id",
    "decode_grey_jpeg",
    "depth_from_metres",
    "encode_grey_jpeg",
    "merge_depth",
    "split_depth",
]


class CodecError(ValueError):
    """Bytes that a codec cannot decode into an image of the expected shape."""


def _kornia_io():
    return require("kornia_rs").io


@contextlib.contextmanager
def _decoding(what: str):
    """Turn a decoder's failure into `CodecError`; kornia-rs raises `ValueError`, a bare
    `Exception`, or (on a Rust panic) pyo3's `PanicException`, a `BaseException`."""
    try:
        yield
    except CodecError:
        raise
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as err:
        raise CodecError(f"undecodable {what}: {err}") from err


def _check_quality(quality: int) -> None:
    if not (isinstance(quality, int | np.integer) and 1 <= quality <= 100):
        raise ValueError(f"JPEG quality must be an integer in 1..100, got {quality!r}")


def _check_depth(depth) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.dtype != np.uint16 or depth.ndim != 2 or depth.size == 0:
        raise ValueError(
            f"depth must be a non-empty (H, W) uint16 image, got {depth.dtype} {depth.shape}; "
            "convert metres with depth_from_metres"
        )
    return np.ascontiguousarray(depth)


def _check_colour(colour) -> np.ndarray:
    colour = np.asarray(colour)
    if colour.dtype != np.uint8 or colour.ndim != 3 or colour.shape[2] != 3 or colour.size == 0:
        raise ValueError(f"colour must be an (H, W, 3) uint8 image, got {colour.dtype} "
                         f"{colour.shape}")
    return np.ascontiguousarray(colour)


def _expect_shape(image: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
    if image.size != int(np.prod(shape)) or image.shape[: len(shape)] != tuple(shape):
        raise CodecError(f"{what} decoded to shape {image.shape}, expected {tuple(shape)}")
    return image.reshape(shape)


# --------------------------------------------------------------------------------------------
# Depth units and the two 8-bit planes.


def depth_from_metres(depth_m, depth_scale: float = 1000.0) -> np.ndarray:
    """Metres to 16-bit depth units: ``round(z * depth_scale)``; NaN, infinite or non-positive
    depth becomes 0 (no return).

    **Raises:** `ValueError` if a finite depth exceeds ``65535 / depth_scale`` metres (it would
    wrap), rather than silently clipping it, or for a `depth_scale` that is not finite and > 0.
    """
    if not (np.ndim(depth_scale) == 0 and np.isfinite(depth_scale) and depth_scale > 0):
        # 0 would zero every pixel, a negative scale wrap to 65536 - d: no error otherwise
        raise ValueError(f"depth_scale must be a finite number > 0, got {depth_scale!r}")
    z = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(z) & (z > 0)
    units = np.where(valid, np.rint(np.where(valid, z, 0.0) * depth_scale), 0.0)
    if units.max(initial=0.0) > 65535:
        raise ValueError(
            f"depth up to {np.nanmax(np.where(valid, z, np.nan)):.3f} m does not fit 16 bits at "
            f"{depth_scale} units per metre (max {65535 / depth_scale:.3f} m)"
        )
    return units.astype(np.uint16)


def _byte_planes(depth: np.ndarray) -> np.ndarray:
    """(H, W, 2) uint8 view of little-endian uint16 depth: ``[..., 0]`` lower, ``[..., 1]``
    upper byte (no copy on little-endian hosts)."""
    return depth.astype("<u2", copy=False).view(np.uint8).reshape(*depth.shape, 2)


def split_depth(depth) -> tuple[np.ndarray, np.ndarray]:
    """The upper and lower 8-bit planes of a uint16 depth image: ``(d >> 8, d & 0xFF)``."""
    planes = _byte_planes(_check_depth(depth))
    return np.ascontiguousarray(planes[..., 1]), np.ascontiguousarray(planes[..., 0])


def merge_depth(upper, lower) -> np.ndarray:
    """Inverse of `split_depth`: ``upper * 256 + lower`` as uint16."""
    upper, lower = np.asarray(upper), np.asarray(lower)
    if upper.shape != lower.shape or upper.dtype != np.uint8 or lower.dtype != np.uint8:
        raise ValueError(f"planes must be two uint8 images of one shape, got {upper.dtype} "
                         f"{upper.shape} and {lower.dtype} {lower.shape}")
    planes = np.empty((*upper.shape, 2), np.uint8)  # one allocation, no uint16 temporaries
    planes[..., 0] = lower
    planes[..., 1] = upper
    return planes.view("<u2").reshape(upper.shape).astype(np.uint16, copy=False)


# Per-thread scratch images for the grey-RGB route: a fresh 1 MB array per plane costs more in
# page faults than the JPEG encoding itself on a loaded VM. Never visible in any result.
_SCRATCH = threading.local()


def _grey_rgb(plane: np.ndarray) -> np.ndarray:
    cache = getattr(_SCRATCH, "images", None)
    if cache is None:
        cache = _SCRATCH.images = {}
    image = cache.get(plane.shape)
    if image is None:
        image = cache[plane.shape] = np.empty((*plane.shape, 3), np.uint8)
    for channel in range(3):  # 10x faster than one broadcast assignment of plane[..., None]
        image[..., channel] = plane
    return image


def encode_grey_jpeg(plane, quality: int) -> bytes:
    """JPEG bytes of an (H, W) uint8 plane (through a grey RGB image; see the module notes)."""
    _check_quality(quality)
    plane = np.asarray(plane)
    if plane.dtype != np.uint8 or plane.ndim != 2:
        raise ValueError(f"plane must be an (H, W) uint8 image, got {plane.dtype} {plane.shape}")
    return bytes(_kornia_io().encode_image_jpegturbo(_grey_rgb(plane), int(quality), "4:2:0"))


def decode_grey_jpeg(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    """The (H, W) uint8 luma plane of JPEG bytes; `CodecError` if undecodable or mis-sized."""
    with _decoding("JPEG plane"):
        plane = _kornia_io().decode_image_jpegturbo(bytes(data), "mono")
    return _expect_shape(np.asarray(plane), tuple(shape), "JPEG plane")


def _pack_parts(*parts: bytes) -> bytes:
    return b"".join(struct.pack("<I", len(p)) + p for p in parts)


def _unpack_parts(data: bytes, count: int, what: str) -> list[bytes]:
    parts, offset = [], 0
    for _ in range(count):
        if offset + 4 > len(data):
            raise CodecError(f"{what}: truncated before part {len(parts)}")
        (size,) = struct.unpack_from("<I", data, offset)
        offset += 4
        if offset + size > len(data):
            raise CodecError(f"{what}: part {len(parts)} needs {size} bytes, "
                             f"{len(data) - offset} left")
        parts.append(bytes(data[offset : offset + size]))
        offset += size
    if offset != len(data):
        raise CodecError(f"{what}: {len(data) - offset} trailing bytes")
    return parts


# --------------------------------------------------------------------------------------------
# Depth codecs.


@dataclasses.dataclass(frozen=True)
class _Codec(abc.ABC):
    """What every codec has: an id and name for the message header, a parameter, a label."""

    codec_id: ClassVar[int]
    name: ClassVar[str]

    @property
    def param(self) -> int:
        return 0

    @property
    def label(self) -> str:
        return self.name

    @abc.abstractmethod
    def encode(self, image) -> bytes: ...

    @abc.abstractmethod
    def decode(self, data: bytes, shape: tuple[int, int]) -> np.ndarray | None: ...


class DepthCodec(_Codec):
    """Base of the depth codecs: (H, W) uint16 images to bytes and back."""

    lossless: ClassVar[bool]


@dataclasses.dataclass(frozen=True)
class SplitJpeg(DepthCodec):
    """The thesis' scheme: upper and lower bytes as two grey JPEGs at one `quality` (1..100).

    Payload: ``[u32 n][upper JPEG][u32 m][lower JPEG]``. Lossy at every quality.
    """

    quality: int = 100
    codec_id: ClassVar[int] = 1
    name: ClassVar[str] = "jpeg-split"
    lossless: ClassVar[bool] = False

    def __post_init__(self):
        _check_quality(self.quality)

    @property
    def param(self) -> int:
        return self.quality

    @property
    def label(self) -> str:
        return f"{self.name} q{self.quality}"

    def encode(self, depth) -> bytes:
        planes = _byte_planes(_check_depth(depth))
        return _pack_parts(
            encode_grey_jpeg(planes[..., 1], self.quality),
            encode_grey_jpeg(planes[..., 0], self.quality),
        )

    def decode(self, data: bytes, shape: tuple[int, int]) -> np.ndarray:
        upper, lower = _unpack_parts(data, 2, "split-plane JPEG depth")
        return merge_depth(decode_grey_jpeg(upper, shape), decode_grey_jpeg(lower, shape))


@dataclasses.dataclass(frozen=True)
class Png16(DepthCodec):
    """Lossless 16-bit greyscale PNG; `compress_level` 0 (stored) .. 9 (smallest, slowest)."""

    compress_level: int = 1
    codec_id: ClassVar[int] = 2
    name: ClassVar[str] = "png16"
    lossless: ClassVar[bool] = True

    def __post_init__(self):
        if not (isinstance(self.compress_level, int) and 0 <= self.compress_level <= 9):
            raise ValueError(f"compress_level must be in 0..9, got {self.compress_level!r}")

    @property
    def param(self) -> int:
        return self.compress_level

    @property
    def label(self) -> str:
        return f"{self.name} level {self.compress_level}"

    def encode(self, depth) -> bytes:
        image = require("kornia_rs").image.Image(_check_depth(depth))
        return bytes(image.encode("png", compress_level=self.compress_level))

    def decode(self, data: bytes, shape: tuple[int, int]) -> np.ndarray:
        with _decoding("16-bit PNG"):
            depth = _kornia_io().decode_image_png_u16(bytes(data), tuple(shape), "mono")
        return _expect_shape(np.asarray(depth), tuple(shape), "16-bit PNG")


@dataclasses.dataclass(frozen=True)
class Rvl(DepthCodec):
    """Lossless RVL (Wilson 2017) from kornia-rs: a 12-byte header (``RVL1``, width, height)
    and the run-length / zig-zag-delta nibble stream."""

    codec_id: ClassVar[int] = 3
    name: ClassVar[str] = "rvl"
    lossless: ClassVar[bool] = True

    def encode(self, depth) -> bytes:
        return bytes(_kornia_io().encode_image_rvl(_check_depth(depth)[:, :, None]))

    def decode(self, data: bytes, shape: tuple[int, int]) -> np.ndarray:
        with _decoding("RVL"):
            depth = _kornia_io().decode_image_rvl(bytes(data))
        return _expect_shape(np.asarray(depth), tuple(shape), "RVL")


@dataclasses.dataclass(frozen=True)
class RawDepth(DepthCodec):
    """Uncompressed little-endian uint16 (the reference: 2 bytes per pixel)."""

    codec_id: ClassVar[int] = 4
    name: ClassVar[str] = "raw16"
    lossless: ClassVar[bool] = True

    def encode(self, depth) -> bytes:
        return _check_depth(depth).astype("<u2").tobytes()

    def decode(self, data: bytes, shape: tuple[int, int]) -> np.ndarray:
        if len(data) != 2 * int(np.prod(shape)):
            raise CodecError(f"raw depth of {len(data)} bytes does not fill {tuple(shape)}")
        return np.frombuffer(data, "<u2").astype(np.uint16).reshape(shape)


# --------------------------------------------------------------------------------------------
# Colour codecs.


class ColourCodec(_Codec):
    """Base of the colour codecs: (H, W, 3) uint8 RGB images to bytes and back."""


@dataclasses.dataclass(frozen=True)
class JpegColour(ColourCodec):
    """RGB JPEG (libjpeg-turbo through kornia-rs), 4:2:0 chroma as ROS' compressed transport."""

    quality: int = 100
    codec_id: ClassVar[int] = 1
    name: ClassVar[str] = "jpeg"

    def __post_init__(self):
        _check_quality(self.quality)

    @property
    def param(self) -> int:
        return self.quality

    @property
    def label(self) -> str:
        return f"{self.name} q{self.quality}"

    def encode(self, colour) -> bytes:
        colour = _check_colour(colour)
        return bytes(_kornia_io().encode_image_jpegturbo(colour, int(self.quality), "4:2:0"))

    def decode(self, data: bytes, shape: tuple[int, int]) -> np.ndarray:
        with _decoding("colour JPEG"):
            colour = _kornia_io().decode_image_jpegturbo(bytes(data), "rgb")
        return _expect_shape(np.asarray(colour), (*shape, 3), "colour JPEG")


@dataclasses.dataclass(frozen=True)
class RawColour(ColourCodec):
    """Uncompressed RGB, 3 bytes per pixel."""

    codec_id: ClassVar[int] = 2
    name: ClassVar[str] = "raw8"

    def encode(self, colour) -> bytes:
        return _check_colour(colour).tobytes()

    def decode(self, data: bytes, shape: tuple[int, int]) -> np.ndarray:
        if len(data) != 3 * int(np.prod(shape)):
            raise CodecError(f"raw colour of {len(data)} bytes does not fill {tuple(shape)}x3")
        return np.frombuffer(data, np.uint8).reshape(*shape, 3).copy()


@dataclasses.dataclass(frozen=True)
class NoColour(ColourCodec):
    """No colour image (a mono-coloured cloud, MC-PC): empty payload, decodes to None."""

    codec_id: ClassVar[int] = 0
    name: ClassVar[str] = "none"

    def encode(self, colour) -> bytes:
        return b""

    def decode(self, data: bytes, shape: tuple[int, int]) -> None:
        if data:
            raise CodecError(f"a colourless frame carries {len(data)} colour bytes")
        return None


DEPTH_CODECS: dict[int, type[DepthCodec]] = {c.codec_id: c for c in (SplitJpeg, Png16, Rvl,
                                                                      RawDepth)}
COLOUR_CODECS: dict[int, type[ColourCodec]] = {c.codec_id: c for c in (NoColour, JpegColour,
                                                                        RawColour)}


def codec_from_id(kind: str, codec_id: int, param: int) -> DepthCodec | ColourCodec:
    """The codec a message names by its one-byte id and parameter (`kind` "depth" or "colour").

    **Raises:** `CodecError` for an unknown id or an out-of-range parameter.
    """
    table = {"depth": DEPTH_CODECS, "colour": COLOUR_CODECS}[kind]
    if codec_id not in table:
        raise CodecError(f"unknown {kind} codec id {codec_id}; known: {sorted(table)}")
    cls = table[codec_id]
    try:
        if cls in (SplitJpeg, JpegColour):
            return cls(quality=int(param))
        if cls is Png16:
            return cls(compress_level=int(param))
        if param != 0:
            raise ValueError(f"{cls.name} takes no parameter, got {param}")
        return cls()
    except ValueError as err:
        raise CodecError(f"bad parameter for {kind} codec {cls.name}: {err}") from err
