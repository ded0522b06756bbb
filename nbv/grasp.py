"""Where the magnet lands and which brick, if any, it lifts: picks on the estimated pose.

The robot's gripper is the thesis' magnet, lowered vertically onto a brick's top face. It aims
at the **top-face centre of the brick as the belief holds it** (`top_face` of the believed
centre, rotation and extents: the face whose outward normal is nearest the world's up), and
descends at that ``(x, y)`` until it meets a surface (a guarded move). Against the true scene:

- the surface it meets is the highest true top face whose rectangle, shrunk by `edge_margin`
  on each side, contains the vertical line at the aimed ``(x, y)`` (the line meets the face's
  plane there);
- the pick succeeds when that face's brick is within the arm's reach (`nbv.utility
  .brick_reachable` of its true centre), the contact lies between `height_tolerance` below the
  aimed height and `approach_height` above it (the guarded move descends from a pre-grasp pose
  `approach_height` above the aimed face: one that meets nothing near where it expects a brick
  aborts, and a surface above the pre-grasp pose is met by the arm on its way there, a failed
  pick), the aimed point is within `centre_tolerance` of that face's centre (horizontally: a
  magnet far off the centre of mass lets the brick swing and drop) and the face's tilt (the
  angle of its normal from the vertical) is at most `max_tilt`;
- otherwise the pick fails and the scene is unchanged (the brick stays where it is).

The lifted brick is the one that was met, which need not be the one the belief meant: a brick
lying on the intended one is met first and, when the magnet lands near its centre, lifted. The
robot knows when that happened (`Grasp.early`: contact more than `height_tolerance` above where
it expected the face), not which brick it holds. All single-scene and pure; `vmap` over scenes.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from checks import check_options

__all__ = ["GRASP_REASONS", "Grasp", "GraspSpec", "grasp", "top_face"]

# Why a grasp failed (`Grasp.reason`), the first rule in this order that it broke.
GRASP_REASONS = (
    "lifted",  # 0: success
    "no attempt",  # 1: no believed brick was aimed at
    "nothing met",  # 2: the vertical line at the aim meets no top face
    "met too low",  # 3: the contact lies more than height_tolerance below the aimed face
    "met by the arm",  # 4: the contact lies above the pre-grasp pose (approach_height)
    "off centre",  # 5: the aim is farther than centre_tolerance from the met face's centre
    "tilted",  # 6: the met face is tilted beyond max_tilt
    "out of reach",  # 7: the met brick is beyond the arm's reach
)


class GraspSpec(eqx.Module):
    """The magnet's tolerances (metres, radians; traced): `centre_tolerance` (0.1),
    `height_tolerance` (0.1: how far below the aimed face the guarded move goes on, and how far
    above it a contact still counts as the aimed face), `approach_height` (0.3: the pre-grasp
    pose above the aimed face the guarded move starts from; a contact above the aimed face up
    to this height is a brick met early), `max_tilt` (0.35 rad, 20 degrees), `edge_margin`
    (0.03, the magnet's radius: the line must meet the face this far inside its edges).
    Concrete ones are checked when the spec is made: each finite and >= 0."""

    centre_tolerance: float | Array = 0.1
    height_tolerance: float | Array = 0.1
    approach_height: float | Array = 0.3
    max_tilt: float | Array = 0.35
    edge_margin: float | Array = 0.03

    def __check_init__(self):
        rule = (lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0")
        check_options("GraspSpec", **{name: (getattr(self, name), *rule) for name in (
            "centre_tolerance", "height_tolerance", "approach_height", "max_tilt",
            "edge_margin")})


class Grasp(eqx.Module):
    """A grasp attempt's outcome against the true scene.

    **Fields:** `brick` `int[]` (the true brick met, `-1` none); `success` `bool[]`; `aim`
    `float[3]` (the aimed top-face centre, world); `offset` `float[]` (m, horizontal distance
    from the aim to the met face's centre; to the nearest true top-face centre when none was
    met: the pose error at the pick); `tilt` `float[]` (rad, of the met face, 0 if none);
    `early` `bool[]` (contact more than `height_tolerance` above the aimed face: something lay
    on the believed brick; the robot senses this from where its guarded move stopped);
    `reason` `int[]` (why it failed, an index of `GRASP_REASONS`; 0 on success). Metrics only:
    the robot senses the contact height, not which rule failed.
    """

    brick: Int[Array, ""]
    success: Bool[Array, ""]
    aim: Float[Array, "3"]
    offset: Float[Array, ""]
    tilt: Float[Array, ""]
    early: Bool[Array, ""]
    reason: Int[Array, ""]


def top_face(
    centre: Float[Array, "*B 3"], rotation: Float[Array, "*B 3 3"], extents: Float[Array, "*B 3"]
) -> tuple[Float[Array, "*B 3"], Float[Array, "*B 3"], Int[Array, " *B"]]:
    """A box's top face: its centre (world), outward unit normal and the box axis it is normal to.

    The top face is the one whose outward normal has the largest world z: along box axis
    ``k = argmax_j |R[2, j]|``, on the side of ``sign(R[2, k])``; its centre is
    ``c + sign(R[2, k]) R[:, k] e_k / 2``.
    """
    up = rotation[..., 2, :]  # world z of each box axis
    k = jnp.argmax(jnp.abs(up), axis=-1)
    axis = jnp.take_along_axis(rotation, k[..., None, None], axis=-1)[..., 0]  # (..., 3)
    sign = jnp.where(jnp.take_along_axis(up, k[..., None], axis=-1)[..., 0] >= 0, 1.0, -1.0)
    half = jnp.take_along_axis(extents, k[..., None], axis=-1)[..., 0] / 2
    normal = sign[..., None] * axis
    return centre + normal * half[..., None], normal, k


def grasp(
    aim_centre: Float[Array, "3"],
    aim_rotation: Float[Array, "3 3"],
    aim_extents: Float[Array, "3"],
    true_centre: Float[Array, "n 3"],
    true_rotation: Float[Array, "n 3 3"],
    true_extents: Float[Array, "n 3"],
    present: Bool[Array, " n"],
    reachable: Bool[Array, " n"],
    attempt: Bool[Array, ""],
    spec: GraspSpec,
) -> Grasp:
    """The magnet aimed at the believed box's top face, against the true bricks (module docs).

    **Arguments:** the believed box (`aim_*`, world centre, world-from-brick rotation, full
    extents); the true bricks' boxes and `reachable` (present and within the arm's reach, from
    their true centres); `attempt` (False: no pick, `brick = -1`); `spec`.

    **Returns:** a `Grasp`.
    """
    dtype = true_centre.dtype
    aim, _, _ = top_face(aim_centre, aim_rotation, aim_extents)
    top, normal, k = top_face(true_centre, true_rotation, true_extents)
    # the vertical line at the aim's (x, y) meets each face's plane at height z
    nz = normal[:, 2]
    dxy = aim[None, :2] - top[:, :2]
    z = top[:, 2] - jnp.sum(normal[:, :2] * dxy, -1) / jnp.where(nz > 1e-6, nz, 1.0)
    hit = jnp.concatenate([jnp.broadcast_to(aim[:2], dxy.shape), z[:, None]], -1)
    rel = hit - top
    # in-plane coordinates along the face's two edges
    inside = jnp.ones(z.shape, bool)
    for j in range(3):
        coord = jnp.sum(rel * true_rotation[:, :, j], -1)
        half = true_extents[:, j] / 2 - spec.edge_margin
        inside = inside & ((k == j) | (jnp.abs(coord) <= half))
    met = present & inside & (nz > 1e-6)
    # the highest such face is met first (a brick lying across the intended one, say)
    highest = jnp.argmax(jnp.where(met, z, -jnp.inf))
    any_met = attempt & jnp.any(met)
    offset_all = jnp.linalg.norm(dxy, axis=-1)
    nearest = jnp.min(jnp.where(present, offset_all, jnp.inf))
    offset = jnp.where(any_met, offset_all[highest], jnp.where(jnp.any(present), nearest, 0.0))
    tilt = jnp.where(any_met, jnp.arccos(jnp.clip(nz[highest], -1.0, 1.0)), 0.0)
    rise = z[highest] - aim[2]  # where the contact is, above the aimed face
    rules = jnp.stack([
        attempt,
        any_met,
        rise >= -spec.height_tolerance,
        rise <= spec.approach_height,
        offset <= spec.centre_tolerance,
        tilt <= spec.max_tilt,
        reachable[highest],
    ])
    success = jnp.all(rules)
    reason = jnp.where(success, 0, 1 + jnp.argmin(rules))
    return Grasp(
        brick=jnp.where(any_met, highest, -1).astype(jnp.int32),
        success=success,
        aim=aim.astype(dtype),
        offset=offset.astype(dtype),
        tilt=tilt.astype(dtype),
        early=any_met & (rise > spec.height_tolerance),
        reason=reason.astype(jnp.int32),
    )
