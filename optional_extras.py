"""Import an optional extra lazily, with an error that names the extra to install.

Packages import their extras (open3d, pyoctomap, scikit-image, kornia-rs, kornia, viser) inside the
functions that need them, so `import gpis_jax` works on a machine without them::

    skimage_measure = require("skimage.measure", extra="pointcloud")
"""

from __future__ import annotations

import importlib
from types import ModuleType

EXTRA_OF = {
    "mujoco": "sim",
    "open3d": "pointcloud",
    "pyoctomap": "pointcloud",
    "skimage": "pointcloud",
    "kornia_rs": "vision",
    "kornia": "kornia",
    "torch": "kornia",
    "viser": "viewer",
    "selenium": "viewer",
}


def require(module: str, *, extra: str | None = None) -> ModuleType:
    """`importlib.import_module(module)`, or an ImportError naming the extra that provides it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        top = module.split(".")[0]
        extra = extra or EXTRA_OF.get(top, "all")
        raise ImportError(
            f"{module!r} is needed here but is not installed; it comes with the "
            f"{extra!r} extra: pip install -e \".[{extra}]\""
        ) from err
