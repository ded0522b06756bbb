"""The mobile manipulator's geometry: base pose, arm reach, and the camera under the arm.

The thesis' robot is a Neobotix MP-700 base (about 0.9 x 0.6 m; here a disc of `base_radius`)
with a UR5e arm (reach 0.85 m) at its front and an RGB-D camera at the front of the base, under
the arm, looking forward and down. A base pose is planar, ``(x, y, yaw)`` in the world frame
(z up); the base frame has x forward, y left, z up. The camera frame is OpenCV's (x right, y
down, z forward) and `camera_pose` gives ``T_world_cam``, the 4x4 camera-to-world transform.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from checks import check_finite, check_options, is_concrete

__all__ = [
    "RobotSpec",
    "arm_base",
    "camera_pose",
    "depth_to_world",
    "intrinsics",
    "planar_rotation",
]


class RobotSpec(eqx.Module):
    """Robot dimensions and camera model (numbers traced, image size static).

    **Fields:**

    - `base_radius`: radius of the disc the base occupies, metres.
    - `arm_offset`: arm base ahead of the base centre, metres.
    - `reach_min`, `reach_max`: the arm's reach annulus around the arm base (horizontal), m.
    - `reach_height`: highest reachable surface point above the ground, metres.
    - `camera_offset`, `camera_height`: camera ahead of the base centre and above the ground.
    - `camera_pitch`: downward tilt of the optical axis, radians.
    - `fx`, `fy`: focal lengths in pixels; the principal point is the image centre.
    - `near`, `far`: depth range of the camera, metres.
    - `image_size`: static ``(height, width)`` in pixels. The default 72 x 96 at 72 px focal
        length (a 67 x 53 degree field of view, about a D435's vertical one) puts a pixel
        2.8 cm apart at 2 m, under the OctoMap baseline's 3 cm leaf, so neither map starves.
    """

    base_radius: float | Array = 0.4
    arm_offset: float | Array = 0.3
    reach_min: float | Array = 0.25
    reach_max: float | Array = 0.85
    reach_height: float | Array = 0.9
    camera_offset: float | Array = 0.35
    camera_height: float | Array = 0.6
    camera_pitch: float | Array = 0.45
    fx: float | Array = 72.0
    fy: float | Array = 72.0
    near: float | Array = 0.2
    far: float | Array = 3.5
    image_size: tuple[int, int] = eqx.field(static=True, default=(72, 96))

    def __check_init__(self):
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"RobotSpec.image_size must be (height, width) >= 1, got "
                             f"{self.image_size}")
        positive = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        check_options(
            "RobotSpec", fx=(self.fx, *positive), fy=(self.fy, *positive),
            base_radius=(self.base_radius, *positive), reach_max=(self.reach_max, *positive),
            camera_height=(self.camera_height, *positive), near=(self.near, *positive),
            reach_height=(self.reach_height, *positive),
            reach_min=(self.reach_min, lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0"),
            camera_pitch=(self.camera_pitch, np.isfinite, "finite"),
            arm_offset=(self.arm_offset, np.isfinite, "finite"),
            camera_offset=(self.camera_offset, np.isfinite, "finite"),
        )
        check_options("RobotSpec", reach=(np.subtract(self.reach_max, self.reach_min)
                                          if is_concrete(self.reach_max)
                                          and is_concrete(self.reach_min) else self.reach_max,
                                          lambda v: v > 0, "reach_max > reach_min"),
                      far=(np.subtract(self.far, self.near) if is_concrete(self.far)
                           and is_concrete(self.near) else self.far,
                           lambda v: v > 0, "far > near"))


def planar_rotation(yaw: Float[Array, ""]) -> Float[Array, "2 2"]:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def arm_base(pose: Float[Array, "3"], robot: RobotSpec) -> Float[Array, "2"]:
    """World ``(x, y)`` of the arm base for base pose ``(x, y, yaw)``."""
    heading = jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])])
    return pose[:2] + robot.arm_offset * heading


def intrinsics(robot: RobotSpec) -> Float[Array, "3 3"]:
    """The camera matrix ``K`` with the principal point at the image centre."""
    h, w = robot.image_size
    fx = jnp.asarray(robot.fx, float)
    fy = jnp.asarray(robot.fy, float)
    zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
    return jnp.stack(
        [
            jnp.stack([fx, zero, zero + (w - 1) / 2]),
            jnp.stack([zero, fy, zero + (h - 1) / 2]),
            jnp.stack([zero, zero, one]),
        ]
    )


def camera_pose(pose: Float[Array, "3"], robot: RobotSpec) -> Float[Array, "4 4"]:
    """``T_world_cam`` of the camera for base pose ``(x, y, yaw)``.

    The optical axis points along the base's heading, tilted down by `camera_pitch`; image x
    points to the base's right. **Raises:** `ValueError` for a concrete `pose` that is not
    finite (a traced one, under `jax.jit` or `jax.vmap`, is not checked: its NaN stays NaN).
    """
    if is_concrete(pose):
        check_finite(pose, "camera_pose: pose")
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    cp, sp = jnp.cos(robot.camera_pitch), jnp.sin(robot.camera_pitch)
    forward = jnp.stack([c, s, jnp.zeros_like(c)])
    left = jnp.stack([-s, c, jnp.zeros_like(c)])
    up = jnp.asarray([0.0, 0.0, 1.0])
    z_cam = cp * forward - sp * up
    x_cam = -left
    y_cam = jnp.cross(z_cam, x_cam)
    rotation = jnp.stack([x_cam, y_cam, z_cam], axis=1)
    position = jnp.concatenate(
        [pose[:2] + robot.camera_offset * forward[:2], jnp.reshape(robot.camera_height, (1,))]
    )
    top = jnp.concatenate([rotation, position[:, None]], axis=1)
    return jnp.concatenate([top, jnp.asarray([[0.0, 0.0, 0.0, 1.0]])], axis=0)


def depth_to_world(
    depth: Float[Array, "H W"], K: Float[Array, "3 3"], t_world_cam: Float[Array, "4 4"]
) -> tuple[Float[Array, "H W 3"], Array]:
    """World points of a z-depth image and the mask of valid returns (finite, > 0).

    Pixel ``(u, v)`` at depth ``z`` is ``z ((u - cx)/fx, (v - cy)/fy, 1)`` in the camera frame.
    """
    h, w = depth.shape
    valid = jnp.isfinite(depth) & (depth > 0)
    z = jnp.where(valid, depth, 0.0)
    u = jnp.arange(w, dtype=z.dtype)[None, :]
    v = jnp.arange(h, dtype=z.dtype)[:, None]
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    cam = jnp.stack([x, y, z], -1)
    world = cam @ t_world_cam[:3, :3].T + t_world_cam[None, None, :3, 3]
    return world, valid
