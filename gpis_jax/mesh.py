"""Meshes of a GPIS zero level set (scikit-image marching cubes) and PLY export.

- `evaluate_grid`: a field sampled on a regular grid, in jitted batches (`lax.map`);
- `marching_cubes`: the `level` set of a sampled volume with `skimage.measure.marching_cubes`
  (Lewiner), vertices in world coordinates, faces wound counter-clockwise seen from outside
  (the side where the volume is larger than `level`), an optional mask of voxels to mesh;
- `field_mesh`: both for a GPIS field, keeping only voxels whose variance is at most
  `max_variance` (so unexplored space, which reads as the prior, yields no surface) and taking
  vertex normals from the field itself (the GP's gradient, not the voxel gradient);
- `map_values`, `sample_map`, `map_mesh`: a `GPISMap` queried at many points from the host
  in padded batches of one shape (one compiled query), on a grid where only cells holding a
  cluster are queried (elsewhere: empty space), and its zero level set with the variance at
  the vertices;
- `write_ply`: a PLY file (binary little-endian or ASCII) with vertices, optional normals,
  colours, and faces, written with numpy alone.

scikit-image is an optional extra (`pointcloud`), imported when `marching_cubes` runs.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float

from gpis_jax.map import GPISMap, query_map
from optional_extras import require

__all__ = [
    "MapVolume",
    "Mesh",
    "evaluate_grid",
    "field_mesh",
    "grid_points",
    "map_mesh",
    "map_values",
    "marching_cubes",
    "sample_map",
    "write_ply",
]


class Mesh(NamedTuple):
    """A triangle mesh (numpy arrays, world frame).

    - `vertices`: `float32[V, 3]`; `faces`: `int32[F, 3]` vertex indices, counter-clockwise
      seen from outside; `normals`: `float32[V, 3]` outward unit vertex normals.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray

    @classmethod
    def empty(cls) -> Mesh:
        return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                   np.zeros((0, 3), np.float32))


def _box(lower, upper, shape) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    lower = np.asarray(lower, np.float64).reshape(-1)
    upper = np.asarray(upper, np.float64).reshape(-1)
    shape = tuple(int(s) for s in shape)
    if not (lower.shape == upper.shape == (3,) and len(shape) == 3):
        raise ValueError(f"need 3D lower/upper corners and a 3D shape, got {lower}, {upper}, "
                         f"{shape}")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(upper > lower)):
        raise ValueError(f"need finite corners with upper > lower, got {lower}, {upper}")
    if min(shape) < 2:
        raise ValueError(f"need at least 2 samples per axis, got {shape}")
    return lower, upper, shape


def grid_points(
    lower: ArrayLike, upper: ArrayLike, shape: tuple[int, int, int], *, dtype=None
) -> Float[Array, "nx ny nz 3"]:
    """The sample points `lower + i (upper - lower)/(n - 1)` of a regular grid (`ij` order)."""
    lower, upper, shape = _box(lower, upper, shape)
    axes = [jnp.linspace(lo, hi, n, dtype=dtype) for lo, hi, n in zip(lower, upper, shape,
                                                                      strict=True)]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)


def evaluate_grid(
    fn: Callable[[Array], object],
    lower: ArrayLike,
    upper: ArrayLike,
    shape: tuple[int, int, int],
    *,
    args: tuple = (),
    batch_size: int = 32768,
    dtype=None,
):
    """`fn(x, *args)` (one point `(3,)` to a pytree of arrays) at every grid point.

    **Returns:** the pytree with leading grid axes `shape`. Points are evaluated in jitted,
    vmapped batches of `batch_size` (`lax.map`), which bounds the memory of large grids.
    Pass large operands (a field) through `args` rather than closing over them, so they are not
    baked into the compiled program as constants.
    """
    pts = grid_points(lower, upper, shape, dtype=dtype).reshape(-1, 3)
    run = eqx.filter_jit(lambda p, a: lax.map(lambda x: fn(x, *a), p, batch_size=batch_size))
    out = run(pts, args)
    return jax.tree_util.tree_map(lambda a: a.reshape(*shape, *a.shape[1:]), out)


def marching_cubes(
    volume: ArrayLike,
    lower: ArrayLike,
    upper: ArrayLike,
    *,
    level: float = 0.0,
    mask: ArrayLike | None = None,
) -> Mesh:
    """The `level` set of a volume sampled on the grid of `grid_points(lower, upper, shape)`.

    Faces wind counter-clockwise seen from the side where `volume > level` (outside, for a
    signed distance). Normals are those of scikit-image, flipped to point outwards. A volume
    that does not cross `level` (inside the mask) gives an empty mesh.
    """
    measure = require("skimage.measure")
    if not np.isfinite(level):  # a NaN level crosses nothing: an empty mesh would hide it
        raise ValueError(f"marching_cubes: level must be finite, got {level}")
    volume = np.asarray(volume, np.float64)
    lower, upper, shape = _box(lower, upper, volume.shape)
    if not np.all(np.isfinite(volume)):
        raise ValueError("volume holds non-finite values; mask them out or clamp them")
    mask = None if mask is None else np.asarray(mask, bool)
    if mask is not None and mask.shape != volume.shape:
        raise ValueError(f"mask shape {mask.shape} differs from volume shape {volume.shape}")
    inside = volume if mask is None else volume[mask]
    if inside.size == 0 or not (inside.min() < level < inside.max()):
        return Mesh.empty()
    spacing = (upper - lower) / (np.asarray(shape) - 1)
    with warnings.catch_warnings():
        # scikit-image 0.26 sets `ndarray.shape` when it decodes its lookup tables, which
        # numpy >= 2.5 deprecates; harmless, and not ours to fix.
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"skimage\.")
        verts, faces, normals, _ = measure.marching_cubes(
            volume, level, spacing=tuple(spacing), allow_degenerate=False, mask=mask
        )
    return Mesh((verts + lower).astype(np.float32), faces.astype(np.int32),
                (-normals).astype(np.float32))


def field_mesh(
    field,
    lower: ArrayLike,
    upper: ArrayLike,
    shape: tuple[int, int, int],
    *,
    level: float = 0.0,
    max_variance: float | None = None,
    batch_size: int = 32768,
) -> Mesh:
    """Mesh the `level` set of a GPIS field's signed distance on a grid.

    **Arguments:** `field`, a `ClassicGPIS`/`LogGPIS` or any callable (an `equinox.Module`
    for best compilation) from a point `(3,)` to a `FieldSample`; the grid's `lower`/`upper`
    corners and `shape`; `max_variance`: mesh only voxels whose field variance is at most
    this; `batch_size`.

    **Returns:** a `Mesh` whose vertex normals are the field's outward normals at the vertices.
    """

    def distance_and_variance(x, f):
        s = f(x)
        return s.distance, s.variance

    if max_variance is not None and not max_variance >= 0:  # NaN too: it would mask all
        raise ValueError(f"field_mesh: max_variance must be >= 0 or None, got {max_variance}")
    values = evaluate_grid(distance_and_variance, lower, upper, shape, args=(field,),
                           batch_size=batch_size)
    distance, variance = (np.asarray(a) for a in values)
    mask = None if max_variance is None else variance <= max_variance
    mesh = marching_cubes(distance, lower, upper, level=level, mask=mask)
    if len(mesh.vertices) == 0:
        return mesh
    at = jnp.asarray(mesh.vertices, distance.dtype)
    normals = eqx.filter_jit(jax.vmap(lambda x, f: f(x).normal, (0, None)))(at, field)
    normals = np.asarray(normals, np.float32)
    # where the field's gradient vanishes, keep the voxel normal
    bad = np.linalg.norm(normals, axis=1) < 0.5
    normals[bad] = mesh.normals[bad]
    return mesh._replace(normals=normals)


def map_values(
    m: GPISMap, x: ArrayLike, *, chunk: int = 65536
) -> tuple[np.ndarray, np.ndarray]:
    """The map's signed distance and variance at the points `x` (`(N, 3)`, world), queried in
    padded batches of `chunk` points (one compiled `query_map` for every call of that size).

    **Returns:** `(distance, variance)`, float64 numpy arrays of shape `(N,)`.
    """
    x = np.asarray(x, np.float64).reshape(-1, 3)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    distance, variance = np.empty(len(x)), np.empty(len(x))
    for i in range(0, len(x), chunk):
        part = x[i : i + chunk]
        pad = np.zeros((chunk, 3), np.dtype(m.dtype))
        pad[: len(part)] = part
        sample = query_map(m, jnp.asarray(pad))
        distance[i : i + len(part)] = np.asarray(sample.distance)[: len(part)]
        variance[i : i + len(part)] = np.asarray(sample.variance)[: len(part)]
    return distance, variance


class MapVolume(NamedTuple):
    """`sample_map`'s grid: corners `lower`, `upper` (float64 `(3,)`, world; `upper` snapped to
    the resolution), `distance` and `variance` (`(nx, ny, nz)` float64) and `queried` (the share
    of grid points that lay in a cluster's cell and were queried)."""

    lower: np.ndarray
    upper: np.ndarray
    distance: np.ndarray
    variance: np.ndarray
    queried: float


def sample_map(
    m: GPISMap, lower: ArrayLike, upper: ArrayLike, resolution: float, *, chunk: int = 65536
) -> MapVolume:
    """The map's distance and variance on the grid of spacing `resolution` from `lower` to
    (at most) `upper`. Only points in a cell holding a cluster are queried (`map_values`);
    the others are empty space: distance `resolution`, variance 1 (the prior's, normalised).
    """
    lower = np.asarray(lower, np.float64)
    upper = np.asarray(upper, np.float64)
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be finite and > 0, got {resolution}")
    shape = tuple(int(np.floor((h - lo) / resolution)) + 1
                  for lo, h in zip(lower, upper, strict=True))
    upper = lower + resolution * (np.asarray(shape) - 1)
    x = np.asarray(grid_points(lower, upper, shape)).reshape(-1, 3)
    cells = np.floor((x - np.asarray(m.origin)) / float(m.cell)).astype(int)
    inside = np.all((cells >= 0) & (cells < np.asarray(m.grid)), axis=1)
    cells = np.clip(cells, 0, np.asarray(m.grid) - 1)
    slot = np.asarray(m.cluster_slot)[cells[:, 0], cells[:, 1], cells[:, 2]]
    ask = np.flatnonzero(inside & (slot >= 0))
    distance = np.full(len(x), float(resolution))
    variance = np.ones(len(x))
    if len(ask):
        distance[ask], variance[ask] = map_values(m, x[ask], chunk=chunk)
    return MapVolume(lower, upper, distance.reshape(shape), variance.reshape(shape),
                     len(ask) / len(x))


def map_mesh(
    m: GPISMap,
    lower: ArrayLike,
    upper: ArrayLike,
    resolution: float,
    *,
    max_variance: float | None = None,
    chunk: int = 65536,
) -> tuple[Mesh, np.ndarray]:
    """The zero level set of the map on `sample_map`'s grid (`marching_cubes`; with
    `max_variance`, only voxels whose variance is at most it), and the map's variance at its
    vertices.

    **Returns:** `(mesh, vertex_variance)`; an empty mesh and an empty array when nothing is
    mapped in the box.
    """
    volume = sample_map(m, lower, upper, resolution, chunk=chunk)
    mask = None if max_variance is None else volume.variance <= max_variance
    mesh = marching_cubes(np.nan_to_num(volume.distance, nan=resolution), volume.lower,
                          volume.upper, mask=mask)
    if len(mesh.vertices) == 0:
        return mesh, np.zeros(0)
    return mesh, map_values(m, mesh.vertices, chunk=chunk)[1]


def write_ply(
    path: str | Path,
    vertices: ArrayLike,
    faces: ArrayLike | None = None,
    *,
    normals: ArrayLike | None = None,
    colors: ArrayLike | None = None,
    binary: bool = True,
) -> Path:
    """Write a PLY file: `vertices (V, 3)`, optional `faces (F, 3)`, `normals (V, 3)` and
    `colors (V, 3)` (uint8, or floats in [0, 1]); binary little-endian or ASCII.

    Vertices and normals are stored as float32, faces as `list uchar int`. **Returns:** the path.
    """
    path = Path(path)
    v = np.asarray(vertices, np.float32)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    columns = [v]
    if normals is not None:
        n = np.asarray(normals, np.float32)
        if n.shape != v.shape:
            raise ValueError(f"normals must have shape {v.shape}, got {n.shape}")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        columns.append(n)
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != v.shape:
            raise ValueError(f"colors must have shape {v.shape}, got {c.shape}")
        if not np.issubdtype(c.dtype, np.integer):
            if not np.all(np.isfinite(c)):  # NaN would be cast to an arbitrary byte
                raise ValueError("colors must be finite")
            c = np.round(np.clip(c, 0, 1) * 255)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns.append(c.astype(np.uint8))
    f = np.zeros((0, 3), np.int32) if faces is None else np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer with shape (F, 3), got {f.dtype} {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("faces index vertices out of range")

    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              "comment written by gpis_jax.mesh.write_ply", f"element vertex {len(v)}"]
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    if faces is not None:
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with path.open("wb") as out:
        out.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            record = np.empty(len(v), dtype=fields)
            start = 0
            for col in columns:
                for j in range(col.shape[1]):
                    record[fields[start + j][0]] = col[:, j]
                start += col.shape[1]
            out.write(record.tobytes())
            if faces is not None:
                face_record = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
                face_record["n"] = 3
                face_record["i"] = f
                out.write(face_record.tobytes())
        else:
            table = np.concatenate([c.astype(np.float64) for c in columns], 1)
            fmt = ["%.17g" if t == "<f4" else "%d" for _, t in fields]  # exact float32 values
            np.savetxt(out, table, fmt=fmt)
            if faces is not None:
                np.savetxt(out, np.concatenate([np.full((len(f), 1), 3), f], 1), fmt="%d")
    return path
