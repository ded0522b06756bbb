"""Reading PCD files (PCL's point-cloud format) into numpy arrays and `Cloud`s.

`read_pcd` is a small numpy reader for the three encodings (`ascii`, `binary`,
`binary_compressed`, the last with an LZF decoder compiled by numba on first use). It keeps
every field, so the per-point ground-truth `label` of the mOSD scans, which Open3D drops, is
available. `read_pcd_open3d` reads through Open3D (the `pointcloud` extra) for comparison.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from optional_extras import require
from pose.cloud import Cloud, make_cloud

__all__ = ["PCD", "load_pcd", "read_pcd", "read_pcd_open3d", "unpack_rgb"]

_TYPES = {
    ("F", 4): np.float32,
    ("F", 8): np.float64,
    ("U", 1): np.uint8,
    ("U", 2): np.uint16,
    ("U", 4): np.uint32,
    ("U", 8): np.uint64,
    ("I", 1): np.int8,
    ("I", 2): np.int16,
    ("I", 4): np.int32,
    ("I", 8): np.int64,
}


@dataclasses.dataclass(frozen=True)
class PCD:
    """The content of a PCD file.

    - `fields`: field name -> array of shape `(points,)` (or `(points, count)` when a field has
      several values), in file order: row-major pixels for organised clouds.
    - `width`, `height`: the PCD header's; `height > 1` means an organised cloud.
    - `viewpoint`: the header's `VIEWPOINT` (tx ty tz qw qx qy qz).
    """

    fields: dict[str, np.ndarray]
    width: int
    height: int
    viewpoint: tuple[float, ...]

    @property
    def points(self) -> np.ndarray:
        """`float[P, 3]` x, y, z (NaN where the sensor had no return)."""
        return np.stack([self.fields[k] for k in ("x", "y", "z")], axis=-1)

    @property
    def rgb(self) -> np.ndarray | None:
        """`uint8[P, 3]` colours from an `rgb` or `rgba` field, or `None`."""
        for name in ("rgb", "rgba"):
            if name in self.fields:
                return unpack_rgb(self.fields[name])
        return None


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """PCL's packed colour (`float32` bits or `uint32`, 0x00RRGGBB) as `uint8[P, 3]`."""
    bits = np.ascontiguousarray(packed).view(np.uint32)
    return np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=-1).astype(np.uint8)


def _parse_header(raw: bytes) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise ValueError("PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, pos


def read_pcd(path: str | Path) -> PCD:
    """Read a PCD file (v0.7 and v0.6; ascii, binary or binary_compressed).

    **Returns:** a `PCD` with every field as a numpy array.

    **Raises:** `ValueError` naming the file and the reason for anything it cannot read
    faithfully: no header, a malformed or inconsistent one (POINTS against WIDTH x HEIGHT,
    field lists of different lengths), fewer or more ascii rows than POINTS, truncated or
    corrupt binary data, no x, y, z fields.
    """
    raw = Path(path).read_bytes()
    try:
        header, offset = _parse_header(raw)
    except ValueError as err:
        raise ValueError(f"{path}: not a PCD file ({err})") from err
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        width, height = int(header["WIDTH"][0]), int(header["HEIGHT"][0])
        n = int(header.get("POINTS", [width * height])[0])
        encoding = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise ValueError(f"{path}: malformed PCD header ({err})") from err
    if not (len(names) == len(sizes) == len(types) == len(counts)) or n != width * height or (
            n < 0):
        raise ValueError(f"{path}: inconsistent PCD header (FIELDS/SIZE/TYPE/COUNT of "
                         f"{len(names)}/{len(sizes)}/{len(types)}/{len(counts)} entries, POINTS "
                         f"{n}, WIDTH x HEIGHT {width} x {height})")
    dtypes = []
    for name, size, kind in zip(names, sizes, types, strict=True):
        if (kind, size) not in _TYPES:
            raise ValueError(f"{path}: unsupported field type {kind}{size} for {name!r}")
        dtypes.append(np.dtype(_TYPES[(kind, size)]))
    try:
        viewpoint = tuple(float(v) for v in header.get("VIEWPOINT", "0 0 0 1 0 0 0".split()))
    except ValueError as err:
        raise ValueError(f"{path}: malformed PCD header (VIEWPOINT: {err})") from err
    if len(viewpoint) != 7 or not np.all(np.isfinite(viewpoint)):
        raise ValueError(f"{path}: malformed PCD header (VIEWPOINT must be 7 finite numbers, "
                         f"got {viewpoint})")
    fields: dict[str, np.ndarray] = {}
    if encoding == "ascii":
        try:
            rows = [line for line in raw[offset:].decode("ascii").splitlines() if line.strip()]
            table = (np.loadtxt(rows, dtype=np.float64, ndmin=2) if rows
                     else np.zeros((0, sum(counts))))  # loadtxt warns on no data
        except ValueError as err:
            raise ValueError(f"{path}: unreadable ascii PCD data ({err})") from err
        if table.shape != (n, sum(counts)) and not (n == 0 and table.size == 0):
            raise ValueError(f"{path}: the header says {n} points of {sum(counts)} values, the "
                             f"data holds {table.shape[0]} rows of {table.shape[1]}")
        col = 0
        for name, dt, c in zip(names, dtypes, counts, strict=True):
            values = table[:, col : col + c]
            col += c
            if np.issubdtype(dt, np.integer):
                info = np.iinfo(dt)
                if not np.all(np.isfinite(values) & (values == np.round(values))
                              & (values >= info.min) & (values <= info.max)):
                    raise ValueError(f"{path}: integer field {name!r} ({dt}) holds values that "
                                     f"are not {dt} integers (NaN, fractions or out of range)")
                values = values.astype(np.int64).astype(dt)
            else:
                with np.errstate(over="ignore"):  # the overflow is reported below
                    cast = values.astype(dt)
                if np.any(np.isfinite(values) & ~np.isfinite(cast)):
                    raise ValueError(f"{path}: a value of field {name!r} does not fit its type "
                                     f"{dt} (it would read as infinite)")
                values = cast
            fields[name] = values[:, 0] if c == 1 else values
    elif encoding == "binary":
        record = np.dtype(
            [(f"f{i}", dt, (c,)) for i, (dt, c) in enumerate(zip(dtypes, counts, strict=True))]
        )
        if len(raw) - offset < n * record.itemsize:
            raise ValueError(f"{path}: truncated binary PCD: {n} points need "
                             f"{n * record.itemsize} bytes, the file holds {len(raw) - offset}")
        table = np.frombuffer(raw, record, count=n, offset=offset)
        for i, (name, c) in enumerate(zip(names, counts, strict=True)):
            values = np.ascontiguousarray(table[f"f{i}"])
            fields[name] = values[:, 0] if c == 1 else values
    elif encoding == "binary_compressed":
        from pose._lzf import lzf_decompress

        if len(raw) - offset < 8:
            raise ValueError(f"{path}: truncated binary_compressed PCD (no sizes)")
        compressed, size = np.frombuffer(raw, np.uint32, count=2, offset=offset)
        need = sum(dt.itemsize * c for dt, c in zip(dtypes, counts, strict=True)) * n
        if len(raw) - offset - 8 < int(compressed) or int(size) != need:
            raise ValueError(f"{path}: truncated or inconsistent binary_compressed PCD "
                             f"({compressed} compressed bytes declared, "
                             f"{len(raw) - offset - 8} present; {size} uncompressed, "
                             f"{need} needed)")
        try:
            data = lzf_decompress(raw[offset + 8 : offset + 8 + int(compressed)], int(size))
        except Exception as err:  # the decompressor's own error, whatever its type
            raise ValueError(f"{path}: corrupt binary_compressed PCD ({err})") from err
        pos = 0
        for name, dt, c in zip(names, dtypes, counts, strict=True):
            nbytes = dt.itemsize * c * n
            values = np.frombuffer(data[pos : pos + nbytes].tobytes(), dt).reshape(n, c)
            pos += nbytes
            fields[name] = values[:, 0] if c == 1 else values
    else:
        raise ValueError(f"{path}: unknown PCD DATA encoding {encoding!r}")
    for key in ("x", "y", "z"):
        if key not in fields:
            raise ValueError(f"{path}: PCD has no {key!r} field")
    return PCD(fields=fields, width=width, height=height, viewpoint=viewpoint)


def load_pcd(path: str | Path, *, organised: bool = True) -> Cloud:
    """A PCD file as a `Cloud` (NaN points masked; colours from `rgb`/`rgba` if present).

    An organised file (`HEIGHT > 1`) keeps its image layout when `organised` is true.
    """
    pcd = read_pcd(path)
    shape = (pcd.height, pcd.width) if organised and pcd.height > 1 else None
    return make_cloud(pcd.points, pcd.rgb, image_shape=shape)


def read_pcd_open3d(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Points and colours (`float64`, finite only) as Open3D reads them (the peer's reader)."""
    o3d = require("open3d")
    cloud = o3d.io.read_point_cloud(str(path)).remove_non_finite_points()
    return np.asarray(cloud.points), np.asarray(cloud.colors)
