"""Primitive-object scenes: Table 5.5's box/sphere/cylinder trials and section 5.3.3's rough
ground, with two calibrated cameras.

**Table 5.5** (`table5_5_trial(k)`, k = 1..7; System 2, section 5.3.2.1): Gazebo's default
shapes (our assumption: a 1 m box, a sphere of radius 0.5 m, a cylinder of radius 0.5 m and
length 1 m, all resting on flat ground) placed so that their centres sit at the table's
bounding-box centres in the first camera's frame (the table lists x, y, z in the camera's
optical frame). Trials 1-3 hold one object, trials 4-7 three. The camera's height and tilt are
recovered from the centres: object centres rest 0.5 m above the ground, so with one object the
camera is level at height `0.5 + y`; with three, the plane through their centres fixes the
ground's normal in the camera frame. The camera looks along world +x from (0, 0, h); the second
camera of the calibrated pair stands 0.6 m to its right and 0.4 m higher, looking at the
objects' centroid. Objects are static (no physics needed), their poses exact ground truth.

**Rough ground** (`rough_ground_scenario`, Figure 5.9 and section 5.3.3.1): a height field of
smooth random bumps (`rough_ground`: a sum of Gaussian bumps, 3-6 cm high, 0.2-0.6 m wide, from
a seed), with a box, a sphere and a cylinder resting on it, clearly above the ground, 0.9 to 1.5 m
ahead of the RGB-D camera, which sits at (0, 0, 0.3) pitched down by 30 degrees about its y axis
(as the thesis states), looking along +x.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from scenes._raycast import hfield_height
from scenes.camera import Camera, look_at, realsense_d435, realsense_l515
from scenes.model import HeightField, build_scene, primitive
from scenes.piles import Scenario

__all__ = [
    "PRIMITIVE_RGBA",
    "TABLE5_5_CENTRES",
    "rough_ground",
    "rough_ground_scenario",
    "table5_5_trial",
]

BOX, SPHERE, CYLINDER = 0, 1, 2  # labels of the primitive objects
PRIMITIVE_RGBA = {
    "box": (0.80, 0.25, 0.20, 1.0),
    "sphere": (0.25, 0.70, 0.35, 1.0),
    "cylinder": (0.25, 0.40, 0.85, 1.0),
}
GAZEBO_EXTENTS = {"box": (1.0, 1.0, 1.0), "sphere": (1.0, 1.0, 1.0), "cylinder": (1.0, 1.0, 1.0)}

# Table 5.5: bounding-box centres (camera optical frame, metres) per trial.
TABLE5_5_CENTRES = {
    1: {"box": (0.000, -0.402, 2.836)},
    2: {"sphere": (0.263, -0.395, 4.494)},
    3: {"cylinder": (-0.124, -0.403, 4.198)},
    4: {
        "box": (0.003, -0.401, 3.836),
        "sphere": (-1.499, -0.394, 5.120),
        "cylinder": (1.400, -0.401, 4.797),
    },
    5: {
        "box": (0.001, -0.237, 3.956),
        "sphere": (-1.761, -0.685, 5.159),
        "cylinder": (1.770, -0.540, 4.864),
    },
    6: {
        "box": (0.000, -0.825, 3.689),
        "sphere": (-1.756, -1.902, 4.393),
        "cylinder": (1.761, -1.611, 4.236),
    },
    7: {
        "box": (0.000, -0.827, 3.684),
        "sphere": (-1.748, -1.903, 4.358),
        "cylinder": (1.753, -1.606, 4.230),
    },
}


def _camera_frame(centres: np.ndarray, rest: float) -> tuple[np.ndarray, float]:
    """World-from-camera rotation (OpenCV camera) and camera height from object centres."""
    if len(centres) >= 3:
        a, b, c = centres[:3]
        up = np.cross(b - a, c - a)
        up /= np.linalg.norm(up)
        if up[1] > 0:  # world up is image-up: camera -y
            up = -up
    else:
        up = np.array([0.0, -1.0, 0.0])
    s = float(np.mean(centres @ up))  # centres' height above the camera
    height = rest - s
    fwd = np.array([0.0, 0.0, 1.0]) - up[2] * up
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)
    R_wc = np.stack([fwd, left, up])  # rows: world x, y, z in camera coordinates
    return R_wc, height


def table5_5_trial(k: int, *, height: int = 480, width: int = 640) -> Scenario:
    """Table 5.5's trial `k` (1..7): static primitives and two calibrated D435 cameras."""
    if k not in TABLE5_5_CENTRES:
        raise ValueError(f"Table 5.5 has trials 1..7; got {k!r}")
    spec = TABLE5_5_CENTRES[k]
    names = list(spec)
    centres = np.array([spec[n] for n in names])
    R_wc, h = _camera_frame(centres, 0.5)
    world = centres @ R_wc.T + np.array([0.0, 0.0, h])
    labels = {"box": BOX, "sphere": SPHERE, "cylinder": CYLINDER}
    objects = [
        primitive(n, GAZEBO_EXTENTS[n], PRIMITIVE_RGBA[n], tuple(world[i]), label=labels[n])
        for i, n in enumerate(names)
    ]
    model = build_scene(objects)
    T1 = np.eye(4)
    T1[:3, :3] = R_wc  # p_world = R_wc p_cam + (0, 0, h): R_wc is the camera-to-world rotation
    T1[:3, 3] = (0.0, 0.0, h)
    eye2 = np.array([0.0, -0.6, h + 0.4])
    T2 = np.asarray(look_at(eye2, world.mean(0)))
    cam = realsense_d435(height=height, width=width)
    cams = Camera(
        jnp.broadcast_to(cam.K, (2, 3, 3)), jnp.asarray(np.stack([T1, T2])), height, width
    )
    return Scenario(
        f"table5_5_trial{k}",
        model,
        (),
        cams,
        f"Table 5.5 trial {k}: {', '.join(names)} (Gazebo unit shapes), two cameras",
    )


def rough_ground(
    seed: int = 0,
    *,
    half: tuple[float, float] = (5.0, 5.0),
    centre: tuple[float, float] = (4.0, 0.0),
    spacing: float = 0.1,
    bumps: int = 250,
    amplitude: tuple[float, float] = (0.03, 0.06),
    width: tuple[float, float] = (0.2, 0.6),
    base: float = 0.2,
) -> HeightField:
    """A rough-ground `HeightField`: random Gaussian bumps and dips on z = 0 (numpy, seeded).
    **Raises:** `ValueError` for a `spacing` or half size that is not finite and > 0."""
    sizes = np.asarray([spacing, *half], np.float64)
    if sizes.shape != (3,) or not np.all(np.isfinite(sizes) & (sizes > 0)):
        raise ValueError(f"rough_ground: spacing and half sizes must be finite and > 0, got "
                         f"spacing={spacing}, half={half}")
    rng = np.random.default_rng(seed)
    ncol = int(round(2 * half[0] / spacing)) + 1
    nrow = int(round(2 * half[1] / spacing)) + 1
    x = centre[0] - half[0] + np.arange(ncol) * (2 * half[0] / (ncol - 1))
    y = centre[1] - half[1] + np.arange(nrow) * (2 * half[1] / (nrow - 1))
    X, Y = np.meshgrid(x, y)
    H = np.zeros_like(X)
    for _ in range(bumps):
        cx = rng.uniform(x[0], x[-1])
        cy = rng.uniform(y[0], y[-1])
        a = rng.uniform(*amplitude) * rng.choice([-1.0, 1.0])
        w = rng.uniform(*width)
        H += a * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * w * w))
    return HeightField(H, half[0], half[1], base, centre)


def _rest_z(ground: HeightField, shape: str, extents, xy, spacing: float = 0.005) -> float:
    """Centre height of an upright object resting on the height field (its triangulated
    surface, sampled every `spacing` metres under the object's footprint)."""
    r = max(extents[0], extents[1]) / 2 * (math.sqrt(2) if shape == "box" else 1.0)
    g = np.arange(-r, r + spacing, spacing)
    dx, dy = (a.ravel() for a in np.meshgrid(g, g))
    if shape == "box":
        keep = (np.abs(dx) <= extents[0] / 2) & (np.abs(dy) <= extents[1] / 2)
    else:
        keep = dx**2 + dy**2 <= (extents[0] / 2) ** 2
    dx, dy = dx[keep], dy[keep]
    nrow, ncol = np.shape(ground.heights)
    origin = (ground.centre[0] - ground.half_x, ground.centre[1] - ground.half_y)
    step = (2 * ground.half_x / (ncol - 1), 2 * ground.half_y / (nrow - 1))
    pts = np.stack([xy[0] + dx, xy[1] + dy], -1)
    h = np.asarray(
        jax.vmap(lambda q: hfield_height(jnp.asarray(ground.heights), origin, step, q)[0])(
            jnp.asarray(pts)
        )
    )
    if shape == "sphere":
        rad = extents[0] / 2
        return float(np.max(h + np.sqrt(np.maximum(rad**2 - dx**2 - dy**2, 0.0))))
    return float(np.max(h) + extents[2] / 2)


def rough_ground_scenario(
    seed: int = 0, *, height: int = 480, width: int = 640, camera: str = "l515"
) -> Scenario:
    """Figure 5.9: a box, a sphere and a cylinder on rough ground, one RGB-D camera.

    `camera` is `"l515"` (the thesis' real-world sensor) or `"d435"`.
    """
    ground = rough_ground(seed)
    # In view: the camera sees the ground from 0.2 m to about 7 m ahead, objects near 1 m.
    layout = [
        ("box", (0.25, 0.25, 0.25), (0.9, -0.35)),
        ("sphere", (0.26, 0.26, 0.26), (1.2, 0.35)),
        ("cylinder", (0.2, 0.2, 0.3), (1.5, -0.05)),
    ]
    labels = {"box": BOX, "sphere": SPHERE, "cylinder": CYLINDER}
    objects = [
        primitive(
            n,
            e,
            PRIMITIVE_RGBA[n],
            (xy[0], xy[1], _rest_z(ground, n, e, xy) + 0.005),
            label=labels[n],
        )
        for n, e, xy in layout
    ]
    model = build_scene(objects, ground=ground)
    # At (0, 0, 0.3), rotated 30 degrees about y (x forward, z up, as Gazebo): looking down.
    pitch = math.radians(30.0)
    target = (math.cos(pitch), 0.0, 0.3 - math.sin(pitch))
    T = look_at((0.0, 0.0, 0.3), target)
    make = {"l515": realsense_l515, "d435": realsense_d435}
    if camera not in make:
        raise ValueError(f"camera must be 'l515' or 'd435', got {camera!r}")
    cam = make[camera](height=height, width=width)
    cams = Camera(cam.K[None], T[None], height, width)
    return Scenario(
        f"rough_ground_seed{seed}",
        model,
        (),
        cams,
        "Fig. 5.9: box, sphere and cylinder on rough ground, camera at (0, 0, 0.3), pitch 30 deg",
    )
