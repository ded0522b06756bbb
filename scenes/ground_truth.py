"""Ground truth of a scene: object poses and extents, the scene's signed distance, visibility.

- `ground_truth(model, state)`: poses (position + quaternion `(w, x, y, z)`), extents, labels
  and which objects are present, as a `GroundTruth`.
- `scene_sdf(model, qpos, points)`: the signed distance of the scene (the union of the present
  objects and, optionally, the ground) at query points, negative inside. Boxes, spheres and
  cylinders are exact Euclidean signed distances; the plane ground is `z`; a height field
  ground is the *vertical* distance `z - h(x, y)` (exact sign and zero set, an upper bound on the
  Euclidean distance that equals it on flat patches). The union of exact SDFs is exact outside
  the objects and a bound inside where they overlap (they do not, in a settled scene).
  Differentiable in the points and the poses (double-`where` at the kinks).
- `visible_masks`, `visible_pixels`, `visible_area`: what each object shows in a rendered frame
  (its pixels, their count, and the surface area they cover in m^2).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from checks import is_concrete
from scenes import _raycast
from scenes._geometry import quat_to_matrix, safe_norm
from scenes.camera import Camera, pixel_rays
from scenes.model import SceneModel
from scenes.physics import SimState, object_positions, object_quaternions
from scenes.render import RGBD

__all__ = [
    "GroundTruth",
    "box_sdf",
    "cylinder_sdf",
    "ground_truth",
    "object_poses",
    "quat_to_matrix",
    "scene_sdf",
    "visible_area",
    "visible_masks",
    "visible_pixels",
]


class GroundTruth(eqx.Module):
    """Ground truth of one scene's objects (n of them).

    **Fields:** `position` `float[n, 3]` (world, m), `quaternion` `float[n, 4]` (`w, x, y, z`),
    `extents` `float[n, 3]` (full lengths along the object's axes), `label` `int[n]` (brick class),
    `present` `bool[n]` (not removed).
    """

    position: Float[Array, "n 3"]
    quaternion: Float[Array, "n 4"]
    extents: Float[Array, "n 3"]
    label: Int[Array, " n"]
    present: Bool[Array, " n"]


def object_poses(model: SceneModel, qpos: Float[Array, " nq"]):
    """`(position (n, 3), quaternion (n, 4))` of every object."""
    return object_positions(model, qpos), object_quaternions(model, qpos)


def ground_truth(model: SceneModel, state: SimState) -> GroundTruth:
    """The ground truth of one scene (vmap over states)."""
    pos, quat = object_poses(model, state.qpos)
    return GroundTruth(pos, quat, model.extents, model.label, ~state.removed)


def box_sdf(half: Float[Array, " 3"], p: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """Exact signed distance to a box of half extents `half` centred at the origin."""
    q = jnp.abs(p) - jnp.reshape(half, (1,) * (p.ndim - 1) + (3,))
    return safe_norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q, axis=-1), 0.0)


def cylinder_sdf(radius, half_length, p: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """Exact signed distance to a cylinder along z (radius, half length), centred."""
    d = jnp.stack([safe_norm(p[..., :2]) - radius, jnp.abs(p[..., 2]) - half_length], -1)
    return safe_norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d, axis=-1), 0.0)


def _object_sdf(shape: str, extents, p_local):
    if shape == "box":
        return box_sdf(extents / 2, p_local)
    if shape == "sphere":
        return safe_norm(p_local) - extents[0] / 2
    return cylinder_sdf(extents[0] / 2, extents[2] / 2, p_local)


def scene_sdf(
    model: SceneModel,
    qpos: Float[Array, " nq"],
    points: Float[Array, "P 3"],
    *,
    removed: Bool[Array, " n"] | None = None,
    include_ground: bool = True,
) -> Float[Array, " P"]:
    """Signed distance of the scene at world `points` (metres; negative inside).

    **Arguments:**

    - `model`, `qpos`: one scene.
    - `points`: `(P, 3)` world query points.
    - `removed`: objects to leave out (picked); default none.
    - `include_ground`: union with the ground (plane `z = 0` or the height field).

    **Returns:** `(P,)` signed distances (see the module docstring for the ground's).
    """
    if jnp.ndim(points) != 2 or jnp.shape(points)[1] != 3:
        raise ValueError(f"scene_sdf: points must have shape (P, 3), got {jnp.shape(points)}")
    pos, quat = object_poses(model, qpos)
    R = quat_to_matrix(quat)
    present = jnp.ones(model.n_objects, bool) if removed is None else ~removed
    # object-local coordinates of every point: (n, P, 3)
    local = jnp.einsum("nji,npj->npi", R, points[None, :, :] - pos[:, None, :])
    d = jnp.stack([_object_sdf(s, model.extents[i], local[i]) for i, s in enumerate(model.shapes)])
    d = jnp.where(present[:, None], d, jnp.inf)
    out = jnp.min(d, axis=0)
    if include_ground:
        if model.hfield is None:
            g = points[:, 2]
        else:
            h, _ = jax.vmap(
                lambda q: _raycast.hfield_height(
                    model.hfield, model.hfield_origin, model.hfield_step, q
                )
            )(points[:, :2])
            g = points[:, 2] - h
        out = jnp.minimum(out, g)
    return out


def visible_masks(frame: RGBD, n_objects: int) -> Bool[Array, "n H W"]:
    """Per object, the pixels of a frame that see it (valid returns only)."""
    ids = jnp.arange(n_objects)[:, None, None]
    return (frame.object[None] == ids) & frame.valid[None]


def visible_pixels(frame: RGBD, n_objects: int) -> Int[Array, " n"]:
    """Per object, how many valid pixels see it."""
    return jnp.sum(visible_masks(frame, n_objects), axis=(1, 2)).astype(jnp.int32)


def visible_area(
    frame: RGBD, camera: Camera, n_objects: int, *, min_cos: float = 0.05
) -> Float[Array, " n"]:
    """Per object, the surface area (m^2) its visible pixels cover.

    A pixel at z-depth `z` with ray direction `d` (camera-frame z component 1) covers
    `z^2 / (fx fy |d| cos(theta))` of a surface seen at incidence `theta`; `cos(theta)` is clipped
    below at `min_cos` (grazing pixels would otherwise count without bound). **Raises:**
    `ValueError` for a `min_cos` outside (0, 1].
    """
    if is_concrete(min_cos) and not 0 < float(min_cos) <= 1:
        raise ValueError(f"visible_area: min_cos must be in (0, 1], got {min_cos}")
    _, dirs = pixel_rays(camera)
    norm_d = jnp.linalg.norm(dirs, axis=-1)
    cos = jnp.abs(jnp.sum(dirs * frame.normal, -1)) / norm_d
    area = frame.depth**2 / (camera.K[0, 0] * camera.K[1, 1] * norm_d * jnp.maximum(cos, min_cos))
    area = jnp.where(frame.valid, area, 0.0)
    masks = visible_masks(frame, n_objects)
    return jnp.sum(jnp.where(masks, area[None], 0.0), axis=(1, 2))
