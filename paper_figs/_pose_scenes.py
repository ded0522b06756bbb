"""Simulated RGB-D frames for the Chapter 5 experiments, from `scenes` (MJX/MuJoCo).

Piles are dropped from a fixed key and settled with MuJoCo C (`scenes.settle_mujoco`),
rendered once per camera by ray casting (`scenes.render`), then given independent depth noise
per frame (`scenes.add_depth_noise`): System 1's frames from a still camera. Frames become
camera-frame organised `pose.Cloud`s (OpenCV axes) with the rendered colours. Settled poses and
exact renders are cached under `out/cache` (delete it to recompute).

Noise: the thesis' Gazebo camera noise is not stated. `GAZEBO` (our assumption) is a Gaussian
of 3 mm plus 0.1 % of z^2 (7 mm at 2 m), with D435 quantisation and grazing dropouts;
`scenes.D435` (2 % at 2 m, the datasheet's worst case) is the harder setting.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from paper_figs._cache import cached
from pose import Cloud, from_depth
from scenes import (
    Camera,
    DepthNoise,
    add_depth_noise,
    drop_qpos,
    object_poses,
    quat_to_matrix,
    render,
    settle_mujoco,
)

GAZEBO = DepthNoise(sigma_0=0.003, sigma_z2=0.001)

_render_one = jax.jit(render)
_noisy = jax.jit(jax.vmap(add_depth_noise, in_axes=(0, None, None, None)))


def camera(scenario, index: int) -> Camera:
    c = scenario.cameras
    return Camera(c.K[index], c.T_world_cam[index], c.height, c.width)


def settled_qpos(out: Path, scenario, seed: int) -> np.ndarray:
    """The scenario's piles dropped with `jax.random.key(seed)` and settled (MuJoCo C)."""

    def compute():
        if not scenario.piles:
            return np.asarray(scenario.model.qpos0())
        q = np.asarray(drop_qpos(jax.random.key(seed), scenario.model, scenario.piles))
        res = settle_mujoco(scenario.model, q[None], max_steps=3000)
        return np.asarray(res.qpos[0])

    return cached(out, f"pose_qpos_{scenario.name}_{seed}", compute)


def exact_frame(out: Path, scenario, qpos: np.ndarray, index: int, tag: str):
    """The exact render of camera `index` (cached), as a dict of numpy arrays."""

    def compute():
        f = _render_one(scenario.model, jnp.asarray(qpos), camera(scenario, index))
        return {
            k: np.asarray(getattr(f, k))
            for k in ("depth", "valid", "geom", "object", "normal", "rgb")
        }

    h, w = scenario.cameras.height, scenario.cameras.width
    pose = np.asarray(scenario.cameras.T_world_cam[index], np.float64)
    digest = hashlib.sha1(np.round(pose, 6).tobytes() + np.asarray(qpos).tobytes()).hexdigest()
    return cached(out, f"pose_render_{scenario.name}_{tag}_{index}_{h}x{w}_{digest[:10]}", compute)


def noisy_clouds(
    scenario, frame: dict, index: int, n_frames: int, seed: int, noise: DepthNoise = GAZEBO
) -> tuple[list[Cloud], np.ndarray]:
    """`n_frames` noisy camera-frame clouds of one exact frame, and the object id per pixel."""
    from scenes import RGBD

    rgbd = RGBD(
        *(jnp.asarray(frame[k]) for k in ("depth", "valid", "geom", "object", "normal", "rgb"))
    )
    keys = jax.random.split(jax.random.key(seed), n_frames)
    noisy = _noisy(keys, rgbd, camera(scenario, index), noise)
    K = np.asarray(scenario.cameras.K[index])
    clouds = []
    for t in range(n_frames):
        depth = np.where(np.asarray(noisy.valid[t]), np.asarray(noisy.depth[t]), 0.0)
        clouds.append(
            from_depth(
                depth.astype(np.float32), K.astype(np.float32), frame["rgb"].astype(np.float32)
            )
        )
    return clouds, frame["object"].reshape(-1)


def objects_in_camera(scenario, qpos: np.ndarray, index: int):
    """Object centres `(n, 3)` and rotations `(n, 3, 3)` in camera `index`'s frame."""
    pos, quat = (np.asarray(x, np.float64) for x in object_poses(scenario.model, jnp.asarray(qpos)))
    T = np.asarray(scenario.cameras.T_world_cam[index], np.float64)
    R_wc, t_wc = T[:3, :3], T[:3, 3]
    centres = (pos - t_wc) @ R_wc
    rot = np.einsum("ji,njk->nik", R_wc, np.asarray(quat_to_matrix(jnp.asarray(quat)), np.float64))
    return centres, rot


def base_from_camera(T_world_cam: np.ndarray) -> np.ndarray:
    """Camera-to-base 4x4 for a mobile base under the camera: the base origin on the ground
    below the camera, its x axis the camera's horizontal viewing direction, z up."""
    T = np.asarray(T_world_cam, np.float64)
    fwd = T[:3, 2].copy()
    fwd[2] = 0
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 0.0, 1.0])
    left = np.cross(up, fwd)
    T_wb = np.eye(4)
    T_wb[:3, :3] = np.stack([fwd, left, up], 1)
    T_wb[:3, 3] = [T[0, 3], T[1, 3], 0.0]
    return np.linalg.inv(T_wb) @ T
