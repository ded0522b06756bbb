"""Analytic scenes for the Chapter 4 GPIS experiments: exact ray-cast depth and signed distance.

Scenes are unions of spheres, oriented boxes and a ground plane (world frame z up, metres,
ground z = 0). `render_depth` casts one ray per pixel through an OpenCV pinhole camera
(x right, y down, z forward; pixel centres at integer (u, v) = (column, row)) and returns the
z-depth of the first hit (0 where a ray hits nothing), as the depth images of the shared
conventions. `sdf` is the exact signed distance of each primitive, combined by `min` (exact
outside the union and at its surface, a bound inside where primitives overlap). Everything is
plain numpy in float64: these are the oracles the maps are measured against.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = [
    "Box",
    "Ground",
    "Scene",
    "Sphere",
    "add_depth_noise",
    "box_pile",
    "intrinsics",
    "look_at",
    "orbit_views",
    "render_depth",
    "sample_box_surface",
    "sample_sphere_surface",
    "sdf",
    "slide_pile",
]


@dataclasses.dataclass(frozen=True)
class Sphere:
    centre: tuple[float, float, float]
    radius: float

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - np.asarray(self.centre), axis=-1) - self.radius

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Smallest t > 0 with |o + t d - c| = r for rays o + t d (d: (..., 3)); inf if none."""
        oc = o - np.asarray(self.centre)
        a = np.einsum("...i,...i->...", d, d)
        b = 2.0 * np.einsum("...i,...i->...", d, oc)
        c = oc @ oc - self.radius**2
        disc = b * b - 4.0 * a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        t0 = (-b - root) / (2.0 * a)
        t1 = (-b + root) / (2.0 * a)
        t = np.where(t0 > 0, t0, t1)
        return np.where((disc >= 0) & (t > 0), t, np.inf)


@dataclasses.dataclass(frozen=True)
class Box:
    """A box of half-sizes `half` centred at `centre`, turned by `yaw` (radians) about z."""

    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def to_local(self, p: np.ndarray) -> np.ndarray:
        return (p - np.asarray(self.centre)) @ self.rotation

    def sdf(self, p: np.ndarray) -> np.ndarray:
        q = np.abs(self.to_local(p)) - np.asarray(self.half)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(axis=-1), 0.0)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Slab test in the box frame: smallest t > 0 on the box surface; inf if none."""
        ol = self.to_local(o)
        dl = d @ self.rotation
        h = np.asarray(self.half)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1 = (-h - ol) * inv
            t2 = (h - ol) * inv
        lo = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
        hi = np.where(np.isnan(t2), np.inf, np.maximum(t1, t2))
        # A ray parallel to a slab and outside it never enters.
        parallel_out = (dl == 0) & (np.abs(ol) > h)
        t_near = lo.max(axis=-1)
        t_far = hi.min(axis=-1)
        hit = (t_far >= np.maximum(t_near, 0.0)) & ~parallel_out.any(axis=-1)
        t = np.where(t_near > 0, t_near, t_far)
        return np.where(hit & (t > 0), t, np.inf)

    def corners(self) -> np.ndarray:
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        return (signs * np.asarray(self.half)) @ self.rotation.T + np.asarray(self.centre)


@dataclasses.dataclass(frozen=True)
class Ground:
    """The half-space z <= height (its surface: the plane z = height)."""

    height: float = 0.0

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return p[..., 2] - self.height

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.height - o[2]) / d[..., 2]
        return np.where((d[..., 2] != 0) & (t > 0), t, np.inf)


Primitive = Sphere | Box | Ground


@dataclasses.dataclass(frozen=True)
class Scene:
    primitives: tuple[Primitive, ...]

    def without(self, index: int) -> Scene:
        return Scene(tuple(p for i, p in enumerate(self.primitives) if i != index))


def sdf(scene: Scene, points) -> np.ndarray:
    """Signed distance of `points` (..., 3) to the union of the scene's primitives."""
    p = np.asarray(points, np.float64)
    return np.min(np.stack([prim.sdf(p) for prim in scene.primitives]), axis=0)


def intrinsics(width: int = 640, height: int = 480, fov_x_deg: float = 60.0) -> np.ndarray:
    """A 3x3 pinhole K with square pixels, principal point at the image centre."""
    f = (width / 2.0) / math.tan(math.radians(fov_x_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam (4x4, camera to world) of an OpenCV camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`: any perpendicular x will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def camera_rays(K, shape, T_world_cam) -> tuple[np.ndarray, np.ndarray]:
    """Ray origin (3,) and per-pixel directions (H, W, 3) in the world with unit camera z."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    K = np.asarray(K, np.float64)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    T = np.asarray(T_world_cam, np.float64)
    return T[:3, 3], d_cam @ T[:3, :3].T


def render_depth(scene: Scene, K, shape, T_world_cam, *, max_depth: float = np.inf):
    """z-depth image (H, W) of the scene: nearest hit along each pixel's ray, 0 where none.

    Ray directions have unit z in the camera frame, so the ray parameter is the z-depth.
    """
    o, d = camera_rays(K, shape, T_world_cam)
    t = np.min(np.stack([prim.intersect(o, d) for prim in scene.primitives]), axis=0)
    return np.where(np.isfinite(t) & (t <= max_depth), t, 0.0)


def add_depth_noise(depth, sigma, rng: np.random.Generator) -> np.ndarray:
    """Gaussian z noise of standard deviation `sigma` (metres) on the valid pixels."""
    depth = np.asarray(depth, np.float64)
    noisy = depth + sigma * rng.standard_normal(depth.shape)
    return np.where(depth > 0, noisy, 0.0)


def orbit_views(target, distance: float, n: int, *, elevations=(-30.0, 30.0)) -> list[np.ndarray]:
    """`n` cameras at `distance` from `target`, alternating elevations, evenly spaced in azimuth.

    With the default +-30 degrees the views see the whole of a sphere between them.
    """
    target = np.asarray(target, np.float64)
    poses = []
    for i in range(n):
        az = 2.0 * math.pi * i / n
        el = math.radians(elevations[i % len(elevations)])
        eye = target + distance * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        poses.append(look_at(eye, target))
    return poses


def box_pile(seed: int = 0) -> tuple[Scene, int]:
    """A small pile of bricks on the ground (Fig. 4.6's scene, scaled to a table top).

    Returns the scene (ground first, then the bricks) and the index of the brick to remove:
    one on top of the pile, so that it can be lifted away without touching the others.
    Bricks are 0.20 x 0.10 x 0.06 m, in two layers.
    """
    rng = np.random.default_rng(seed)
    half = (0.10, 0.05, 0.03)
    bricks = []
    for i, x in enumerate((-0.21, 0.0, 0.21)):
        yaw = float(rng.uniform(-0.08, 0.08))
        bricks.append(Box((x, -0.06 + 0.01 * i, 0.03), half, yaw))
        bricks.append(Box((x + 0.01, 0.07, 0.03), half, float(rng.uniform(-0.08, 0.08))))
    bricks.append(Box((-0.1, 0.0, 0.09), half, 0.05))
    bricks.append(Box((0.11, 0.01, 0.09), half, -0.1))
    primitives = (Ground(0.0), *bricks)
    return Scene(primitives), len(primitives) - 1


def slide_pile() -> tuple[Scene, Scene, Box]:
    """A second pile for the removal test, laid out unlike `box_pile` (a crossed stack: four
    bricks side by side across x, two along x on top), and the same pile after its back top
    brick slid 8 cm along x, within 2 degrees of its long axis (still resting on the lower
    layer).

    Returns the scene before, the scene after, and the slid brick where it was.
    """
    half = (0.10, 0.05, 0.03)
    lower = [Box((x, 0.0, 0.03), half, np.pi / 2 + t)
             for x, t in zip((-0.17, -0.055, 0.06, 0.175), (0.03, -0.02, 0.0, 0.04), strict=True)]
    front = Box((-0.02, -0.05, 0.09), half, 0.04)
    back = Box((-0.01, 0.055, 0.09), half, -0.03)
    slid = Box((0.07, 0.055, 0.09), half, -0.03)
    before = Scene((Ground(0.0), *lower, front, back))
    after = Scene((Ground(0.0), *lower, front, slid))
    return before, after, back


def sample_sphere_surface(sphere: Sphere, n: int, rng: np.random.Generator):
    """`n` uniformly random points on the sphere and their outward normals."""
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return np.asarray(sphere.centre) + sphere.radius * v, v


def sample_box_surface(box: Box, n: int, rng: np.random.Generator):
    """`n` points uniformly on the box's surface (area-weighted faces) and outward normals."""
    h = np.asarray(box.half)
    areas = np.array([h[1] * h[2], h[1] * h[2], h[0] * h[2], h[0] * h[2], h[0] * h[1], h[0] * h[1]])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    local = rng.uniform(-1.0, 1.0, (n, 3)) * h
    local[np.arange(n), axis] = sign * h[axis]
    normal = np.zeros((n, 3))
    normal[np.arange(n), axis] = sign
    R = box.rotation
    return local @ R.T + np.asarray(box.centre), normal @ R.T
