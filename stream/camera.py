"""RGB-D camera calibration: depth and colour intrinsics, the depth-to-colour extrinsic, the pose.

An RGB-D camera such as the RealSense D435 has two imagers: the depth camera (the stereo pair's
reference imager) and a colour camera a few centimetres beside it, each with its own intrinsics
and field of view (the thesis, Section 6.2.1.3: depth 85 x 58 degrees, colour 69 x 42 degrees).
`RGBDCamera` holds both, the rigid transform from the depth to the colour frame, the camera's
pose in the world and the depth units, as one pytree: the arrays are traced, the image shapes
static. All frames are OpenCV camera frames (x right, y down, z forward); ``T_a_b`` maps points
from frame ``b`` to frame ``a``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "D435_COLOUR_FOV_DEG",
    "D435_DEPTH_FOV_DEG",
    "RGBDCamera",
    "check_intrinsics",
    "check_transform",
    "d435_like_camera",
    "intrinsics_from_fov",
    "primesense_camera",
]

# The fields of view the thesis gives for its D435 (horizontal, vertical), Section 6.2.1.3.
D435_DEPTH_FOV_DEG = (85.0, 58.0)
D435_COLOUR_FOV_DEG = (69.0, 42.0)
# RealSense D435: the colour imager sits about 15 mm to the +x side of the left (depth) imager.
D435_BASELINE_M = 0.015


class RGBDCamera(eqx.Module):
    """Calibration of one RGB-D camera.

    **Fields:**

    - `K_depth`: `float[3, 3]`, depth-camera intrinsics `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    - `K_colour`: `float[3, 3]`, colour-camera intrinsics.
    - `T_colour_depth`: `float[4, 4]`, depth-camera frame to colour-camera frame.
    - `T_world_depth`: `float[4, 4]`, depth-camera frame to world frame (the camera's pose).
    - `depth_scale`: scalar, depth units per metre of the 16-bit depth image (1000 for a D435's
      millimetres, 5000 for TUM RGB-D's PNGs).
    - `depth_shape`, `colour_shape`: static `(height, width)` of the two images.
    """

    K_depth: Float[Array, "3 3"]
    K_colour: Float[Array, "3 3"]
    T_colour_depth: Float[Array, "4 4"]
    T_world_depth: Float[Array, "4 4"]
    depth_scale: Float[Array, ""]
    depth_shape: tuple[int, int] = eqx.field(static=True)
    colour_shape: tuple[int, int] = eqx.field(static=True)

    @classmethod
    def create(
        cls,
        K_depth,
        depth_shape: tuple[int, int],
        *,
        K_colour=None,
        colour_shape: tuple[int, int] | None = None,
        T_colour_depth=None,
        T_world_depth=None,
        depth_scale: float = 1000.0,
    ) -> RGBDCamera:
        """A checked calibration; the colour camera defaults to the depth camera (registered
        images, identity extrinsic), the pose to the identity.

        **Raises:** `ValueError` for a malformed intrinsic matrix or transform, a non-positive
        image size or depth scale.
        """
        K_depth = check_intrinsics(K_depth, "K_depth")
        depth_shape = _check_shape(depth_shape, "depth_shape")
        K_colour = K_depth if K_colour is None else check_intrinsics(K_colour, "K_colour")
        if colour_shape is None:
            colour_shape = depth_shape
        colour_shape = _check_shape(colour_shape, "colour_shape")
        T_colour_depth = check_transform(
            np.eye(4) if T_colour_depth is None else T_colour_depth, "T_colour_depth"
        )
        T_world_depth = check_transform(
            np.eye(4) if T_world_depth is None else T_world_depth, "T_world_depth"
        )
        if not (np.ndim(depth_scale) == 0 and np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale must be a positive number, got {depth_scale!r}")
        return cls(
            jnp.asarray(K_depth),
            jnp.asarray(K_colour),
            jnp.asarray(T_colour_depth),
            jnp.asarray(T_world_depth),
            jnp.asarray(float(depth_scale)),
            depth_shape,
            colour_shape,
        )

    def with_pose(self, T_world_depth) -> RGBDCamera:
        """The same camera placed at another pose."""
        T = jnp.asarray(check_transform(T_world_depth, "T_world_depth"))
        return eqx.tree_at(lambda c: c.T_world_depth, self, T)


def _check_shape(shape, what: str) -> tuple[int, int]:
    shape = tuple(int(s) for s in shape)
    if len(shape) != 2 or min(shape) <= 0 or max(shape) > 65535:
        raise ValueError(f"{what} must be (height, width) with 1..65535 pixels, got {shape}")
    return shape


def check_intrinsics(K, what: str = "K") -> np.ndarray:
    """`K` as a float64 numpy array, checked to be a pinhole intrinsic matrix.

    **Raises:** `ValueError` unless `K` is `3 x 3`, finite, with positive focal lengths, zero skew
    and last row `(0, 0, 1)`.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"{what} must be a finite 3x3 intrinsic matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or K[1, 0] != 0:
        raise ValueError(f"{what} must have positive focal lengths and zero skew, got\n{K}")
    if not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{what} must have last row (0, 0, 1), got {K[2]}")
    return K


def check_transform(T, what: str = "T") -> np.ndarray:
    """`T` as a float64 numpy array, checked to be a rigid 4x4 homogeneous transform.

    **Raises:** `ValueError` unless the rotation block is orthonormal with determinant +1 (to
    1e-6) and the last row is `(0, 0, 0, 1)`.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} must be a finite 4x4 transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{what} must have a rotation block (orthonormal, det +1), got\n{R}")
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{what} must have last row (0, 0, 0, 1), got {T[3]}")
    return T


def intrinsics_from_fov(shape: tuple[int, int], fov_deg: tuple[float, float]) -> np.ndarray:
    """Pinhole intrinsics of an image of `shape = (height, width)` with the full fields of view
    `fov_deg = (horizontal, vertical)`, principal point at the image centre.

    `f_x = (W / 2) / tan(h / 2)`, `f_y = (H / 2) / tan(v / 2)`, `c = ((W - 1) / 2, (H - 1) / 2)`
    (pixel centres at integer coordinates).
    """
    height, width = _check_shape(shape, "shape")
    h, v = (math.radians(a) for a in fov_deg)
    if not (0 < h < math.pi and 0 < v < math.pi):
        raise ValueError(f"fields of view must be in (0, 180) degrees, got {fov_deg}")
    fx = (width / 2) / math.tan(h / 2)
    fy = (height / 2) / math.tan(v / 2)
    return np.array([[fx, 0.0, (width - 1) / 2], [0.0, fy, (height - 1) / 2], [0.0, 0.0, 1.0]])


def primesense_camera(depth_scale: float = 5000.0) -> RGBDCamera:
    """Kinect v1 / PrimeSense defaults (Open3D's `PrimeSenseDefault`, the TUM RGB-D frame and the
    mOSD scans): 640 x 480, `fx = fy = 525`, `c = (319.5, 239.5)`, registered colour."""
    K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
    return RGBDCamera.create(K, (480, 640), depth_scale=depth_scale)


def d435_like_camera(
    depth_shape: tuple[int, int] = (480, 640),
    colour_shape: tuple[int, int] = (480, 640),
    *,
    T_world_depth=None,
) -> RGBDCamera:
    """A D435-like pair with the thesis' fields of view (depth 85 x 58, colour 69 x 42 degrees),
    the colour imager `D435_BASELINE_M` along +x of the depth imager, depth in millimetres.

    The fields of view give non-square pixels at 640 x 480 (the real D435 streams 848 x 480 depth);
    what matters here is that the colour camera sees less than the depth camera.
    """
    T_colour_depth = np.eye(4)
    T_colour_depth[0, 3] = -D435_BASELINE_M  # a point at the depth origin is -b along colour x
    return RGBDCamera.create(
        intrinsics_from_fov(depth_shape, D435_DEPTH_FOV_DEG),
        depth_shape,
        K_colour=intrinsics_from_fov(colour_shape, D435_COLOUR_FOV_DEG),
        colour_shape=colour_shape,
        T_colour_depth=T_colour_depth,
        T_world_depth=T_world_depth,
        depth_scale=1000.0,
    )
