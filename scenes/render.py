"""RGB-D rendering by ray casting the MJX scene: depth, segmentation, normals, colour.

`render(model, qpos, camera)` casts one ray per pixel. Boxes, spheres and the ground plane go
through `mujoco.mjx.ray` (after `mjx.kinematics`; one ray per call, vmapped over pixels: in
mujoco-mjx 3.17 it needs at least one `<material>` in the model, which `scenes.model` adds);
`mjx.ray` ignores cylinders and height fields, so those are intersected analytically
(`scenes._raycast`), and the nearest hit wins. MuJoCo C's `mj_ray` is the test oracle. Depth is
differentiable with respect to the objects' poses (through `mjx.ray`'s distances).

Outputs follow the project's conventions: z-depth in metres with `0` where `valid` is False (no
return, or beyond `max_depth`); per-pixel MuJoCo geom id and object index (`-1`: none / the
ground); world-frame unit normals facing the camera; colour: the geom's RGBA shaded by a fixed
sun and a head light (flat ground: a 1 m checker of two greys), for figures and colour-based
segmentation (the thesis' hue filter). Removed (parked) objects are 1 km away and beyond any
`max_depth` up to that.

Everything here takes one scene and one camera; vmap over cameras (`in_axes=(None, None, 0)`)
and scenes (`in_axes=(None, 0, None)`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from checks import is_concrete, rigid_error, rigid_tolerance
from scenes import _mjx, _raycast
from scenes._geometry import quat_to_matrix
from scenes._mjx import mjx
from scenes.camera import Camera, pixel_rays
from scenes.model import SceneModel

__all__ = ["RGBD", "SUN", "cast_rays", "render"]

SUN = (0.35, 0.25, 0.9)  # direction towards the sun (normalised inside)
AMBIENT, DIFFUSE, HEAD = 0.3, 0.55, 0.25
CHECKER = (0.62, 0.50)  # ground shades


class RGBD(eqx.Module):
    """A rendered frame (a batch: leading axes on every field).

    **Fields:**

    - `depth`: `float[H, W]`, z-depth in metres; `0` where not `valid`.
    - `valid`: `bool[H, W]`, a return within range.
    - `geom`: `int32[H, W]`, MuJoCo geom id hit (`-1` none).
    - `object`: `int32[H, W]`, the scene object (brick) index hit (`-1`: none or the ground).
    - `normal`: `float[H, W, 3]`, world-frame unit surface normal facing the camera (0 if none).
    - `rgb`: `float[H, W, 3]`, shaded colour in [0, 1] (black where nothing was hit).
    """

    depth: Float[Array, "H W"]
    valid: Bool[Array, "H W"]
    geom: Int[Array, "H W"]
    object: Int[Array, "H W"]
    normal: Float[Array, "H W 3"]
    rgb: Float[Array, "H W 3"]


def _kinematics(model: SceneModel, qpos) -> mjx.Data:
    m = model.mjx_model
    d = _mjx.make_data(m)
    if model.nq == 0:
        # mjx.kinematics refuses models without degrees of freedom; every geom is then on the
        # world body, where its world pose is its model pose.
        return d.replace(geom_xpos=m.geom_pos, geom_xmat=quat_to_matrix(m.geom_quat))
    d = d.replace(qpos=jnp.asarray(qpos, d.qpos.dtype))
    return _mjx.kinematics(m, d)


def cast_rays(
    model: SceneModel,
    qpos: Float[Array, " nq"],
    origin: Float[Array, " 3"],
    directions: Float[Array, "*rays 3"],
) -> tuple[Float[Array, "*rays"], Int[Array, "*rays"]]:
    """Ray parameter `t` of the first hit (`inf`: none) and geom id (`-1`) for each direction.

    Rays are `origin + t * direction`; `t` is in units of the direction's length.
    """
    return _cast(model, _kinematics(model, qpos), origin, directions)


def _cast(model: SceneModel, d: mjx.Data, origin, directions):
    m = model.mjx_model
    gtype = np.asarray(m.geom_type)
    cylinders = np.flatnonzero(gtype == mjx.GeomType.CYLINDER)
    hfields = np.flatnonzero(gtype == mjx.GeomType.HFIELD)
    shape = directions.shape[:-1]
    vecs = directions.reshape(-1, 3)

    def one(vec):
        dist, gid = _mjx.ray(m, d, origin, vec)
        t = jnp.where(gid >= 0, dist, jnp.inf)
        for g in cylinders:  # static loop: a scene has few cylinders
            R, x = d.geom_xmat[g], d.geom_xpos[g]
            tc = _raycast.ray_cylinder_local(m.geom_size[g, :2], R.T @ (origin - x), R.T @ vec)
            gid = jnp.where(tc < t, g, gid)
            t = jnp.minimum(t, tc)
        for g in hfields:
            th = _raycast.ray_hfield(
                model.hfield,
                model.hfield_origin,
                model.hfield_step,
                model.hfield_base,
                origin,
                vec,
            )
            gid = jnp.where(th < t, g, gid)
            t = jnp.minimum(t, th)
        return t, jnp.where(jnp.isfinite(t), gid, -1)

    t, gid = jax.vmap(one)(vecs)
    return t.reshape(shape), gid.reshape(shape)


def _normals(model: SceneModel, d: mjx.Data, gid, points):
    """World normals at hit points `points (P, 3)` on geoms `gid (P,)` (ignored where -1)."""
    m = model.mjx_model
    g = jnp.maximum(gid, 0)
    R = d.geom_xmat[g]
    q = jnp.einsum("pji,pj->pi", R, points - d.geom_xpos[g])  # R^T (p - x)
    size = m.geom_size[g]
    gtype = jnp.asarray(np.asarray(m.geom_type))[g]
    n_box = jax.vmap(_raycast.box_normal_local)(jnp.maximum(size, 1e-9), q)
    n_sph = jax.vmap(_raycast.sphere_normal_local)(size[:, 0], q)
    n_cyl = jax.vmap(_raycast.cylinder_normal_local)(jnp.maximum(size[:, :2], 1e-9), q)
    n_plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], q.dtype), q.shape)
    n_local = jnp.select(
        [
            (gtype == mjx.GeomType.BOX)[:, None],
            (gtype == mjx.GeomType.SPHERE)[:, None],
            (gtype == mjx.GeomType.CYLINDER)[:, None],
        ],
        [n_box, n_sph, n_cyl],
        n_plane,
    )
    n = jnp.einsum("pij,pj->pi", R, n_local)
    if model.hfield is not None:
        n_h = jax.vmap(
            lambda p: _raycast.hfield_normal(
                model.hfield, model.hfield_origin, model.hfield_step, model.hfield_base, p
            )
        )(points)
        n = jnp.where((gtype == mjx.GeomType.HFIELD)[:, None], n_h, n)
    return n


def _camera_ok(camera: Camera) -> Bool[Array, ""]:
    """Whether a (traced) camera is one: `K` finite with `fx, fy > 0`, the pose finite and
    rigid (the rules `Camera` checks on concrete values, `checks.check_intrinsics` and
    `checks.check_pose`)."""
    K, T = camera.K, camera.T_world_cam
    err, det = rigid_error(T)
    return (jnp.all(jnp.isfinite(K)) & (K[0, 0] > 0) & (K[1, 1] > 0) & jnp.all(jnp.isfinite(T))
            & (err <= rigid_tolerance(T.dtype)) & (det > 0))


def render(
    model: SceneModel,
    qpos: Float[Array, " nq"],
    camera: Camera,
    *,
    max_depth: float = 10.0,
) -> RGBD:
    """Render one scene from one camera.

    **Arguments:**

    - `model`: the scene.
    - `qpos`: its generalised positions (`SimState.qpos`; ignored for a scene without free
        objects).
    - `camera`: a single `Camera` (vmap for batches).
    - `max_depth`: returns farther than this (z-depth, metres) are invalid (D435: about 10 m).

    **Returns:** an `RGBD` of shape `(camera.height, camera.width)`. A camera made inside
    `jit` (traced, so `Camera` could not check it) whose `K` is not finite with `fx, fy > 0`
    or whose pose is not finite and rigid renders nothing (`valid` all false), rather than a
    mirrored or distorted frame; a concrete one was checked when it was made. **Raises:**
    `ValueError` for a `max_depth` that is not > 0.
    """
    if camera.K.shape != (3, 3) or camera.T_world_cam.shape != (4, 4):
        raise ValueError(
            "render takes one camera (K (3, 3), T_world_cam (4, 4)); vmap over a batch, got "
            f"{camera.K.shape}, {camera.T_world_cam.shape}"
        )
    if is_concrete(max_depth) and not float(max_depth) > 0:  # NaN too
        raise ValueError(f"render: max_depth must be > 0, got {max_depth}")
    d = _kinematics(model, qpos)
    origin, dirs = pixel_rays(camera)
    t, gid = _cast(model, d, origin, dirs)
    valid = jnp.isfinite(t) & (t > 0) & (t <= max_depth)
    if not (is_concrete(camera.K) and is_concrete(camera.T_world_cam)):
        valid = valid & _camera_ok(camera)
    depth = jnp.where(valid, t, 0.0)
    gid = jnp.where(valid, gid, -1)
    obj = jnp.where(gid >= 0, model.geom_object[jnp.maximum(gid, 0)], -1)

    flat_dirs = dirs.reshape(-1, 3)
    points = origin[None, :] + depth.reshape(-1, 1) * flat_dirs
    n = _normals(model, d, gid.reshape(-1), points)
    # face the camera (planes and height-field sides can be seen from behind)
    n = jnp.where(jnp.sum(n * flat_dirs, -1, keepdims=True) > 0, -n, n)
    n = jnp.where(valid.reshape(-1, 1), n, 0.0)

    rgba = jnp.asarray(model.mjx_model.geom_rgba)[jnp.maximum(gid.reshape(-1), 0)]
    # a checker on the flat ground plane (the rough ground shows its own shading)
    ground = (gid.reshape(-1) == model.ground_geom) & (model.hfield is None)
    parity = (jnp.floor(points[:, 0]) + jnp.floor(points[:, 1])) % 2
    grey = jnp.where(parity > 0, CHECKER[0], CHECKER[1])
    albedo = jnp.where(ground[:, None], grey[:, None] * jnp.ones((1, 3)), rgba[:, :3])
    sun = jnp.asarray(SUN) / np.linalg.norm(SUN)
    view = flat_dirs / jnp.linalg.norm(flat_dirs, axis=-1, keepdims=True)
    shade = AMBIENT + DIFFUSE * jnp.maximum(n @ sun, 0.0) + HEAD * jnp.abs(jnp.sum(n * view, -1))
    rgb = jnp.clip(albedo * shade[:, None], 0.0, 1.0)
    rgb = jnp.where(valid.reshape(-1, 1), rgb, 0.0)
    H, W = camera.height, camera.width
    return RGBD(
        depth,
        valid,
        gid.astype(jnp.int32),
        obj.astype(jnp.int32),
        n.reshape(H, W, 3),
        rgb.reshape(H, W, 3),
    )
