"""Occupancy grids: a pytree of cell states with resolution and origin, and ROS map loaders.

Cell states follow ROS ``nav_msgs/OccupancyGrid``: ``FREE = 0``, ``OCCUPIED = 100`` and
``UNKNOWN = -1``, stored as ``int8``. Row 0 is the *lowest* y (as in the ROS message; map_server
images have their first row at the top, so loading flips them). A 2D grid is indexed
``cells[row, col] = cells[y, x]``; a 3D grid ``cells[z, y, x]``. ``origin`` is the world position,
in metres and in ``(x, y[, z])`` order, of the outer corner of cell ``0``.
"""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import yaml
from jaxtyping import Array, Float, Int8
from PIL import Image

from checks import check_true

FREE = 0
OCCUPIED = 100
UNKNOWN = -1
STATES = (UNKNOWN, FREE, OCCUPIED)

__all__ = [
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "OccupancyGrid",
    "cell_to_world",
    "check_cells",
    "load_map_image",
    "load_map_yaml",
    "world_to_cell",
]


class OccupancyGrid(eqx.Module):
    """A 2D or 3D occupancy grid of trinary cell states.

    **Fields:**

    - `cells`: `int8[H, W]` or `int8[D, H, W]`, each `FREE`, `OCCUPIED` or `UNKNOWN`.
    - `resolution`: scalar, metres per cell edge.
    - `origin`: `float[ndim]`, world `(x, y[, z])` of the corner of cell 0, metres.
    """

    cells: Int8[Array, "*spatial"]
    resolution: Float[Array, ""]
    origin: Float[Array, " ndim"]

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.cells.shape)

    @property
    def ndim(self) -> int:
        return self.cells.ndim

    @classmethod
    def from_array(
        cls,
        cells,
        *,
        resolution: float = 0.05,
        origin=None,
    ) -> OccupancyGrid:
        """A grid from an array of cell states (checked eagerly; see `check_cells`)."""
        cells = check_cells(cells)
        if not np.isfinite(resolution) or resolution <= 0:
            raise ValueError(f"resolution must be a positive finite number, got {resolution!r}")
        if origin is None:
            origin = np.zeros(cells.ndim)
        origin = np.asarray(origin, dtype=float)
        if origin.shape != (cells.ndim,):
            raise ValueError(
                f"origin must have one coordinate per grid axis ({cells.ndim}), "
                f"got shape {origin.shape}"
            )
        if not np.all(np.isfinite(origin)):
            raise ValueError(f"origin must be finite, got {origin.tolist()}")
        return cls(jnp.asarray(cells), jnp.asarray(resolution, float), jnp.asarray(origin))


def check_cells(cells) -> np.ndarray:
    """Check that `cells` is an integer array of 2 or 3 dims holding only the three states.

    **Returns:** the cells as a numpy `int8` array. **Raises:** `TypeError` for a non-integer
    dtype, `ValueError` for a wrong rank or any other value (the error lists them).
    """
    arr = np.asarray(cells)
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(
            f"occupancy cells must be an integer array of states FREE=0, OCCUPIED=100, "
            f"UNKNOWN=-1 (int8); got dtype {arr.dtype}"
        )
    if arr.ndim not in (2, 3):
        raise ValueError(f"occupancy cells must be a 2D or 3D array, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"occupancy grid is empty (shape {arr.shape})")
    bad = ~np.isin(arr, STATES)
    if bad.any():
        values = np.unique(arr[bad])[:8].tolist()
        raise ValueError(
            f"occupancy cells hold values other than FREE=0, OCCUPIED=100, UNKNOWN=-1: "
            f"{values} ({int(bad.sum())} cells); threshold or map them first"
        )
    return arr.astype(np.int8, copy=False)


def _classify_occupancy(p: np.ndarray, free_thresh: float, occupied_thresh: float) -> np.ndarray:
    """Trinary states from occupancy probabilities, with map_server's strict inequalities."""
    cells = np.full(p.shape, UNKNOWN, np.int8)
    cells[p > occupied_thresh] = OCCUPIED
    cells[p < free_thresh] = FREE
    return cells


def load_map_image(
    path: str | Path,
    *,
    resolution: float = 0.05,
    origin=(0.0, 0.0),
    negate: bool = False,
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
    mode: str = "trinary",
) -> OccupancyGrid:
    """Load a ROS map_server image (PGM, PNG, ...) as a grid, as map_server classifies it.

    With `negate` false a pixel value `v` (the mean of the colour channels) has occupancy
    `p = (255 - v) / 255`; with it true, `p = v / 255`. `p > occupied_thresh` is occupied,
    `p < free_thresh` is free, anything between is unknown (`mode="trinary"` and `"scale"`; in
    `"scale"` a transparent pixel is unknown too). `mode="raw"` reads the value itself: `0` free,
    `100` occupied, `255` (or any other value) unknown. Grey-level maps such as Willow Garage's
    are read with the same thresholds. The image's top row becomes the grid's last row (max y).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"map image not found: {path}")
    if mode not in ("trinary", "scale", "raw"):
        raise ValueError(f"mode must be 'trinary', 'scale' or 'raw', got {mode!r}")
    if not 0.0 <= free_thresh <= occupied_thresh <= 1.0:
        raise ValueError(
            f"need 0 <= free_thresh <= occupied_thresh <= 1, got {free_thresh}, {occupied_thresh}"
        )
    try:
        with Image.open(path) as image:
            has_alpha = image.mode in ("LA", "RGBA", "PA")
            pixels = np.asarray(image.convert("RGBA" if has_alpha else "L"))
    except (OSError, ValueError, SyntaxError) as err:  # PIL's errors for bad headers, data
        raise ValueError(f"{path}: unreadable map image ({type(err).__name__}: {err})") from err
    if mode == "raw":
        value = pixels[..., 0] if pixels.ndim == 3 else pixels
        cells = np.full(value.shape, UNKNOWN, np.int8)
        cells[value == 0] = FREE
        cells[value == 100] = OCCUPIED
    else:
        alpha = pixels[..., 3] if has_alpha else None
        grey = pixels[..., :3].mean(axis=-1) if has_alpha else pixels.astype(float)
        p = grey / 255.0 if negate else (255.0 - grey) / 255.0
        cells = _classify_occupancy(p, free_thresh, occupied_thresh)
        if mode == "scale" and alpha is not None:
            cells[alpha == 0] = UNKNOWN
    return OccupancyGrid.from_array(
        np.ascontiguousarray(cells[::-1]), resolution=resolution, origin=np.asarray(origin)[:2]
    )


def load_map_yaml(path: str | Path) -> OccupancyGrid:
    """Load a map from its ROS map_server YAML (`image`, `resolution`, `origin`, thresholds).

    The yaw in `origin` must be zero (map_server ignores it too, with a warning).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"map yaml not found: {path}")
    try:
        meta = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a YAML file ({err})") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: a map yaml must be a mapping with image and resolution, got "
                         f"{type(meta).__name__}")
    missing = {"image", "resolution"} - set(meta)
    if missing:
        raise ValueError(f"{path}: map yaml lacks {sorted(missing)}")
    try:
        origin = [float(v) for v in meta.get("origin", [0.0, 0.0, 0.0])]
        resolution = float(meta["resolution"])
        occupied = float(meta.get("occupied_thresh", 0.65))
        free = float(meta.get("free_thresh", 0.196))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: origin, resolution and thresholds must be numbers ({err})"
                         ) from err
    if len(origin) not in (2, 3) or not np.all(np.isfinite(origin)):
        raise ValueError(f"{path}: origin must be 2 or 3 finite numbers, got {origin}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"{path}: resolution must be a positive number, got {resolution}")
    if not 0 <= free <= occupied <= 1:
        raise ValueError(f"{path}: need 0 <= free_thresh <= occupied_thresh <= 1, got {free} "
                         f"and {occupied}")
    if len(origin) > 2 and origin[2] != 0.0:
        raise ValueError(f"{path}: rotated map origins (yaw {origin[2]}) are not supported")
    negate = meta.get("negate", 0)
    if negate not in (0, 1):  # False and True too; map_server reads an int
        raise ValueError(f"{path}: negate must be 0 or 1, got {negate!r}")
    return load_map_image(
        path.parent / str(meta["image"]),
        resolution=resolution,
        origin=origin[:2],
        negate=bool(negate),
        occupied_thresh=occupied,
        free_thresh=free,
        mode=str(meta.get("mode", "trinary")),
    )


def world_to_cell(grid: OccupancyGrid, point: Float[Array, " ndim"]) -> Array:
    """Index (row-major: `(row, col)` or `(z, row, col)`) of the cell holding world `point`.

    `point` is `(x, y[, z])` in metres. No bounds check is made here; a point that is not
    finite is a `ValueError` (eagerly, or when a caller's `jit` runs).
    """
    point = check_true(jnp.all(jnp.isfinite(jnp.asarray(point))),
                       "world_to_cell: the point must be finite", jnp.asarray(point))
    xyz = (point - grid.origin) / grid.resolution
    return jnp.floor(xyz[::-1]).astype(jnp.int32)


def cell_to_world(grid: OccupancyGrid, index) -> Array:
    """World `(x, y[, z])` of the centre of the cell at row-major `index`."""
    return grid.origin + (jnp.asarray(index)[::-1] + 0.5) * grid.resolution
