"""Pinhole RGB-D cameras: intrinsics, poses, pixel rays, organised point clouds.

Conventions (shared by the whole project): the camera frame is OpenCV's (x right, y down, z
forward); `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` with pixel `(u, v) = (column, row)` and
pixel centres at integer coordinates; `T_world_cam` is the 4x4 camera-to-world transform; depth
images hold z-depth (not range) in metres, shape `(H, W)`, with `0` where there is no return and
a separate `valid` mask. A `Camera` is a pytree; a batch of cameras with the same image size is a
`Camera` with a leading axis on `K` and `T_world_cam` (vmap over it).

**RealSense intrinsics** (`realsense_d435`, `realsense_l515`): from the datasheets' depth fields
of view, D435: 87 x 58 degrees at 848 x 480 (Intel RealSense D400 Series datasheet), so
`f = 424 / tan(43.5 deg) = 447 px` at 480 rows; L515: 70 x 55 degrees at 640 x 480 (Intel
RealSense LiDAR Camera L515 datasheet), `f = 320 / tan(35 deg) = 457 px`. Other image sizes keep
the vertical field of view (the 4:3 modes crop the sides), so `f` scales with the height; the
principal point is the image centre `((W - 1) / 2, (H - 1) / 2)`. Real units differ by a few
pixels per unit (factory calibration): these are nominal values.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from checks import check_intrinsics, check_pose, check_true, is_concrete

__all__ = [
    "Camera",
    "camera_pair",
    "depth_to_points",
    "intrinsics",
    "look_at",
    "pixel_rays",
    "project",
    "realsense_d435",
    "realsense_l515",
]


class Camera(eqx.Module):
    """A pinhole camera: intrinsics `K` (3x3), pose `T_world_cam` (4x4), image size (static)."""

    K: Float[Array, "3 3"]
    T_world_cam: Float[Array, "4 4"]
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)

    def __check_init__(self):
        if int(self.height) < 1 or int(self.width) < 1:
            raise ValueError(f"Camera needs height and width >= 1, got {self.height} x "
                             f"{self.width}")
        # one camera's concrete calibration (a batch, or traced values, are left to the
        # functions that read them)
        if np.shape(self.K) == (3, 3) and is_concrete(self.K):
            check_intrinsics(self.K, np.float64, what="Camera.K", convert=False)
        if np.shape(self.T_world_cam) == (4, 4) and is_concrete(self.T_world_cam):
            check_pose(self.T_world_cam, np.float64, what="Camera.T_world_cam", convert=False)

    @property
    def position(self) -> Float[Array, " 3"]:
        return self.T_world_cam[..., :3, 3]

    @property
    def rotation(self) -> Float[Array, "3 3"]:
        return self.T_world_cam[..., :3, :3]

    def __getitem__(self, index) -> Camera:
        """One camera (or a sub-batch) of a batch of cameras: `cameras[0]`."""
        return Camera(self.K[index], self.T_world_cam[index], self.height, self.width)

    def with_pose(self, T_world_cam: ArrayLike) -> Camera:
        return Camera(self.K, jnp.asarray(T_world_cam, self.K.dtype), self.height, self.width)


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> Float[Array, "3 3"]:
    """`K` from focal lengths and principal point (pixels)."""
    return jnp.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _realsense(f480: float, height: int, width: int, T_world_cam) -> Camera:
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height} x {width}")
    f = f480 * height / 480.0
    K = intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0)
    T = jnp.eye(4) if T_world_cam is None else jnp.asarray(T_world_cam, K.dtype)
    return Camera(K, T, int(height), int(width))


def realsense_d435(*, height: int = 480, width: int = 640, T_world_cam=None) -> Camera:
    """A RealSense D435 depth camera (nominal intrinsics, see the module docstring)."""
    return _realsense(424.0 / math.tan(math.radians(43.5)), height, width, T_world_cam)


def realsense_l515(*, height: int = 480, width: int = 640, T_world_cam=None) -> Camera:
    """A RealSense L515 LiDAR camera (nominal intrinsics, see the module docstring)."""
    return _realsense(320.0 / math.tan(math.radians(35.0)), height, width, T_world_cam)


def _normalise(v, eps=1e-12):
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    return v / jnp.where(n > eps, n, 1.0)


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> Array:
    """`T_world_cam` of a camera at `eye` looking at `target` (OpenCV frame), `up` roughly up.

    The camera's z axis points at the target, x is `forward x up` (right in the image) and y
    completes the frame (down in the image). When the view is parallel to `up` (straight down,
    say), the world y axis serves as `up` instead. `eye == target`, and a point or `up` that is
    not finite, are errors (a `ValueError` eagerly, `equinox.error_if` under `jit`).
    """
    eye, target, up = (jnp.asarray(a, float) for a in (eye, target, up))
    forward = target - eye
    finite = jnp.all(jnp.isfinite(eye)) & jnp.all(jnp.isfinite(target)) & jnp.all(
        jnp.isfinite(up))
    # eagerly a ValueError, under `jit` `equinox.error_if` (`checks.check_true`)
    forward = check_true(finite, "look_at: eye, target and up must be finite", forward)
    forward = check_true(jnp.linalg.norm(forward) >= 1e-9, "look_at: the eye equals the target",
                         forward)
    z = _normalise(forward)
    parallel = jnp.linalg.norm(jnp.cross(z, _normalise(up))) < 1e-6
    up = jnp.where(parallel, jnp.array([0.0, 1.0, 0.0], z.dtype), up)
    x = _normalise(jnp.cross(z, up))
    y = jnp.cross(z, x)
    T = jnp.eye(4, dtype=z.dtype)
    T = T.at[:3, 0].set(x).at[:3, 1].set(y).at[:3, 2].set(z).at[:3, 3].set(eye)
    return T


def camera_pair(
    camera: Camera,
    target: ArrayLike,
    *,
    distance: float = 3.0,
    height: float = 1.0,
    azimuth: float = 0.0,
    separation: float = math.radians(40.0),
) -> Camera:
    """Two calibrated cameras looking at `target` from `separation` radians apart.

    Both sit `distance` metres from the target horizontally and `height` metres above it, at
    azimuths `azimuth -/+ separation / 2` (radians, from the world x axis, measured at the
    target); their views overlap around the target. Returns a `Camera` batch of 2 (the
    intrinsics of `camera` shared); the extrinsic calibration is `T_world_cam` of each.
    """
    target = jnp.asarray(target, float)
    poses = []
    for a in (azimuth - separation / 2, azimuth + separation / 2):
        offset = jnp.array([distance * math.cos(a), distance * math.sin(a), height])
        poses.append(look_at(target + offset, target))
    K = jnp.broadcast_to(camera.K, (2, 3, 3))
    return Camera(K, jnp.stack(poses), camera.height, camera.width)


def pixel_rays(camera: Camera) -> tuple[Float[Array, " 3"], Float[Array, "H W 3"]]:
    """The world-frame origin and per-pixel ray directions of a camera.

    Directions are scaled so that their camera-frame z component is 1: a point at ray
    parameter `t` has z-depth `t`, so a ray-cast distance along them is the depth directly.
    """
    K = camera.K
    v, u = jnp.meshgrid(
        jnp.arange(camera.height, dtype=K.dtype),
        jnp.arange(camera.width, dtype=K.dtype),
        indexing="ij",
    )
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    d_cam = jnp.stack([x, y, jnp.ones_like(x)], axis=-1)
    d_world = d_cam @ camera.rotation.T
    return camera.position, d_world


def depth_to_points(
    depth: Float[Array, "H W"],
    valid: Bool[Array, "H W"],
    camera: Camera,
    *,
    frame: str = "world",
) -> tuple[Float[Array, "H W 3"], Bool[Array, "H W"]]:
    """An organised point cloud from a depth image.

    **Arguments:**

    - `depth`: z-depth in metres, `(H, W)`.
    - `valid`: which pixels hold a return; others (and non-finite or non-positive depths) are
        masked and their points set to 0.
    - `camera`: the camera that took it.
    - `frame`: `"world"` or `"camera"` (OpenCV frame).

    **Returns:** `(points (H, W, 3), valid (H, W))`.
    """
    if depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"depth shape {depth.shape} does not match the camera ({camera.height}, {camera.width})"
        )
    if frame not in ("world", "camera"):
        raise ValueError(f"frame must be 'world' or 'camera', got {frame!r}")
    ok = valid & jnp.isfinite(depth) & (depth > 0)
    z = jnp.where(ok, depth, 0.0)
    K = camera.K
    v, u = jnp.meshgrid(
        jnp.arange(camera.height, dtype=z.dtype),
        jnp.arange(camera.width, dtype=z.dtype),
        indexing="ij",
    )
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    p_cam = jnp.stack([x * z, y * z, z], axis=-1)
    if frame == "camera":
        return jnp.where(ok[..., None], p_cam, 0.0), ok
    p = p_cam @ camera.rotation.T + camera.position[None, None, :]
    return jnp.where(ok[..., None], p, 0.0), ok


def project(
    points: Float[Array, "*batch 3"], camera: Camera
) -> tuple[Float[Array, "*batch 2"], Float[Array, "*batch"]]:
    """Project world points to pixel coordinates `(u, v)` and z-depth.

    Points behind the camera get `z <= 0`; their `(u, v)` are not meaningful.
    """
    R, t = camera.rotation, camera.position
    p_cam = (points - t.reshape((1,) * (points.ndim - 1) + (3,))) @ R
    z = p_cam[..., 2]
    zs = jnp.where(jnp.abs(z) > 1e-12, z, 1e-12)
    uvw = p_cam @ camera.K.T
    return uvw[..., :2] / zs[..., None], z
