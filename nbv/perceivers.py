"""Perceivers: what the robot learns of bricks from one rendered RGB-D frame.

A perceiver turns one frame into `BrickDetections` (world frame). The robot's knowledge of
bricks comes only from these; the renderer's object ids are the simulated *sensor's* physics
(which pixels of which surface the camera saw), used here only where the modelled sensor would
physically read them (a printed tag's pixels), never handed to the robot as such.

**Interface** (equinox style, as optimistix's solvers): `AbstractPerceiver` names one method,
`perceive(frame, world, key) -> BrickDetections`; a new perceiver is one class. `frame` is the
rendered `scenes.render.RGBD` with its `scenes.camera.Camera`; `world` (`SensorWorld`) holds
what the modelled sensor interacts with physically (the bricks' true poses and sizes, which a
tag's printed pattern is attached to); a perceiver that works from the depth image alone ignores
it.

**`TagPerceiver`: the thesis' AR tags, modelled as the sensor behaves.** The thesis' bricks
"have AR tags labelling for easy pose detection" (section 4.2.2) and gives no size or detector;
this model states its own: every face of a brick carries a square tag of side `tag_size`
(m; at most `tag_margin` of the face's shorter side), centred on the face. A tag is read when
all of these hold:

- it faces the camera: the angle between its outward normal `n` and the direction to the
  camera is at most `max_angle` (rad; fiducial detectors lose tags seen obliquely);
- it is in front of the camera and its four corners project inside the image;
- it is large enough in the image: its projected area `A` (pixels², the shoelace area of the
  projected corners) is at least `min_side_px²` (a detector needs a minimum number of pixels
  per bit of the code);
- it is unoccluded: at least `min_visible` of `A` is seen, counting the pixels whose ray hits
  that brick (the render's object id, i.e. the physical surface) at a point inside the tag's
  square on that face (within `face_tolerance` m of its plane).

A brick whose tag is read is detected with its identity (the tag's code) and its pose with
stated noise: the true centre plus `N(0, position_sigma²)` per axis (m) and the true rotation
times `exp(N(0, rotation_sigma²) per axis)` (rad), drawn from `key`. Extents: the brick's
(the tag's code names the brick, whose size the robot knows, as the thesis' robot did).
At the loop's 72 x 96 camera (f = 72 px) a 0.15 m tag at 2 m is 5 px wide and is never read;
at the D435's 640 x 480 (f = 447 px) it is 34 px wide.

**`System1Perceiver`: Chapter 5's System 1 on the frame alone.** The frame's depth and colour
back-projected into a camera-frame cloud (`pose.from_depth`), then, for each brick class the
robot knows (`classes`: its extents and a hue window, as the thesis' bricks are known by size
and colour), `pose.detect_surfaces` with that class's extents and the thesis' colour filter
(eq. 5.17: the class's hue window, and a saturation floor that drops the grey ground; without
it a 480 x 640 frame of a pile on the ground at 2-3 m overflows System 1's neighbour search
and every frame is degraded): every surface that passes the rectangle test (or, with
`partial_faces="visibility"`, was placed from its unoccluded edge) is a detection at its object
centre (the face centre half the model depth inward) with the surface's frame (x along the
face's longer edge, z into the brick, away from the camera along the ray to the face), in the
world through the camera's pose, kept only where the frame shows the face's ends (square
end-face readings; partial long faces are placed from their one seen end; `edges`), unless its box
reaches below the ground the robot stands on (`ground_z`); its score is
eq. 5.22's `s_f`; extents are the model's, ordered along that frame (the matched face's longer
and shorter edges, then the depth behind it). No identity (`ident = -1`). A degraded frame
(capacity overflow, unfinished region growing) gives no detections. It reads no ground truth:
`world` is ignored. Detections of the classes are concatenated (`C` slots per class).

**`System2Perceiver`: Chapter 5's System 2 on the frame's depth.** The cloud as above, then
`pose.system2` (the supporting plane by RANSAC, the points above it clustered, a gravity box per
cluster): every valid box is a detection at the box's centre with its axes and measured extents,
in the world through the camera's pose, score 1, no identity. Its boxes are of *objects above the
ground*: bricks touching each other cluster into one box, so in a pile a detection is often a
group of bricks, not one. It reads no ground truth.
"""

from __future__ import annotations

import abc
import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from pose.cloud import from_depth
from pose.rotation_averaging import quaternion_exp, quaternion_to_matrix
from pose.system1 import System1Config, detect_surfaces
from pose.system2 import System2Config, system2
from scenes.camera import Camera, depth_to_points, project
from scenes.render import RGBD

__all__ = [
    "THESIS_CLASSES",
    "AbstractPerceiver",
    "BrickClass",
    "BrickDetections",
    "SensorWorld",
    "System1Perceiver",
    "System2Perceiver",
    "TagPerceiver",
    "tag_visibility",
]

# the six faces of a box: (local axis, sign)
_FACES = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0), (2, -1.0))


class BrickDetections(eqx.Module):
    """Bricks detected in one frame, in `D` slots (world frame, metres).

    **Fields:** `centre` `float[D, 3]`; `rotation` `float[D, 3, 3]` (world from brick);
    `extents` `float[D, 3]` (full box sizes); `ident` `int[D]` (the brick's identity where the
    sensor reads one, e.g. a tag's code; `-1` unknown); `score` `float[D]` (in `[0, 1]`, the
    weight of the detection in the belief); `valid` `bool[D]`. Invalid slots hold zeros and
    the identity rotation.
    """

    centre: Float[Array, "D 3"]
    rotation: Float[Array, "D 3 3"]
    extents: Float[Array, "D 3"]
    ident: Int[Array, " D"]
    score: Float[Array, " D"]
    valid: Bool[Array, " D"]


class SensorWorld(eqx.Module):
    """What a modelled sensor interacts with physically: the bricks' true `position`
    `float[n, 3]`, world-from-brick `rotation` `float[n, 3, 3]`, full `extents` `float[n, 3]`
    and `present` `bool[n]`. Only a perceiver's sensor model reads it."""

    position: Float[Array, "n 3"]
    rotation: Float[Array, "n 3 3"]
    extents: Float[Array, "n 3"]
    present: Bool[Array, " n"]


class AbstractPerceiver(eqx.Module):
    """A perceiver: one frame in, `BrickDetections` out (module docstring)."""

    @abc.abstractmethod
    def perceive(
        self, frame: RGBD, camera: Camera, world: SensorWorld, key: Array
    ) -> BrickDetections:
        """Detections in the frame `frame` of `camera` (single frame, single camera)."""
        raise NotImplementedError


def _tag_geometry(world: SensorWorld, tag_size, tag_margin):
    """Per brick and face: tag centre `(n, 6, 3)`, outward normal `(n, 6, 3)`, in-plane axes
    `(n, 6, 2, 3)` and the tag's half side `(n, 6)` (m)."""
    centres, normals, axes, halves = [], [], [], []
    for axis, sign in _FACES:
        others = [a for a in range(3) if a != axis]
        n = sign * world.rotation[:, :, axis]
        centres.append(world.position + n * world.extents[:, axis : axis + 1] / 2)
        normals.append(n)
        axes.append(
            jnp.stack([world.rotation[:, :, others[0]], world.rotation[:, :, others[1]]], 1)
        )
        shorter = jnp.minimum(world.extents[:, others[0]], world.extents[:, others[1]])
        halves.append(jnp.minimum(tag_size, tag_margin * shorter) / 2)
    return (
        jnp.stack(centres, 1),
        jnp.stack(normals, 1),
        jnp.stack(axes, 1),
        jnp.stack(halves, 1),
    )


def tag_visibility(
    frame: RGBD,
    camera: Camera,
    world: SensorWorld,
    *,
    tag_size,
    tag_margin,
    max_angle,
    face_tolerance,
) -> tuple[Float[Array, "n 6"], Float[Array, "n 6"], Bool[Array, "n 6"]]:
    """Per brick and face: the tag's projected area `A` (pixels², 0 unless every corner is
    in front of the camera and inside the image), its visible pixels (rays hitting that
    brick inside the tag's square), and whether it faces the camera within `max_angle`.

    **Arguments:** `frame` (one `RGBD`, `(H, W)`), `camera` (its camera), `world`; the tag
    model's numbers (`TagPerceiver`).
    """
    dtype = frame.depth.dtype
    c, n, ax, half = _tag_geometry(world, tag_size, tag_margin)
    camera = Camera(camera.K.astype(dtype), camera.T_world_cam.astype(dtype), *frame.depth.shape)
    eye = camera.position
    to_cam = eye[None, None, :] - c
    dist = jnp.linalg.norm(to_cam, axis=-1)
    facing = jnp.sum(n * to_cam, -1) >= jnp.cos(max_angle) * dist
    # the corners, projected
    signs = jnp.asarray([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype)
    corners = c[:, :, None, :] + jnp.einsum("kj,nfjd->nfkd", signs, ax) * half[..., None, None]
    uv, z = project(corners, camera)  # (n, 6, 4, 2), (n, 6, 4)
    u, v = uv[..., 0], uv[..., 1]
    inside = (
        (z > 1e-6)
        & (u >= -0.5)
        & (u <= camera.width - 0.5)
        & (v >= -0.5)
        & (v <= camera.height - 0.5)
    )
    shoelace = 0.5 * jnp.abs(
        jnp.sum(u * jnp.roll(v, -1, axis=-1) - jnp.roll(u, -1, axis=-1) * v, axis=-1)
    )
    area = jnp.where(jnp.all(inside, axis=-1), shoelace, 0.0)
    # the visible pixels: the ray's surface point on the hit brick, inside one of its tags
    points, returned = depth_to_points(frame.depth, frame.valid, camera)
    p = points.reshape(-1, 3)
    obj = frame.object.reshape(-1)
    hit = returned.reshape(-1) & (obj >= 0)
    b = jnp.clip(obj, 0, world.position.shape[0] - 1)
    rel = p[:, None, :] - c[b]  # (P, 6, 3)
    off_plane = jnp.abs(jnp.sum(rel * n[b], -1))
    along = jnp.einsum("pfd,pfkd->pfk", rel, ax[b])
    on_tag = (
        hit[:, None]
        & (off_plane <= face_tolerance)
        & jnp.all(jnp.abs(along) <= half[b][..., None], axis=-1)
    )
    visible = jax.ops.segment_sum(
        on_tag.astype(dtype),
        jnp.where(hit, b, world.position.shape[0]),
        world.position.shape[0] + 1,
    )[:-1]
    return area, visible, facing


class TagPerceiver(AbstractPerceiver):
    """The thesis' AR tags, modelled (module docstring). Numbers are traced.

    **Fields:** `tag_size` (m, default 0.15), `tag_margin` (share of a face's shorter side a
    tag may take, 0.8), `max_angle` (rad, 60 degrees), `min_side_px` (pixels, 20: a tag's
    projected area must be at least its square), `min_visible` (share of the projected area
    seen, 0.9), `face_tolerance` (m, 0.01), `position_sigma` (m, 0.01), `rotation_sigma`
    (rad, 0.02).
    """

    tag_size: float | Array = 0.15
    tag_margin: float | Array = 0.8
    max_angle: float | Array = 1.0471975511965976
    min_side_px: float | Array = 20.0
    min_visible: float | Array = 0.9
    face_tolerance: float | Array = 0.01
    position_sigma: float | Array = 0.01
    rotation_sigma: float | Array = 0.02

    def readable(self, frame: RGBD, camera: Camera, world: SensorWorld) -> Bool[Array, "n 6"]:
        """Which brick faces' tags are read in this frame."""
        area, visible, facing = tag_visibility(
            frame,
            camera,
            world,
            tag_size=self.tag_size,
            tag_margin=self.tag_margin,
            max_angle=self.max_angle,
            face_tolerance=self.face_tolerance,
        )
        big = area >= jnp.asarray(self.min_side_px, area.dtype) ** 2
        seen = visible >= self.min_visible * area
        return facing & big & seen & (area > 0) & world.present[:, None]

    def perceive(
        self, frame: RGBD, camera: Camera, world: SensorWorld, key: Array
    ) -> BrickDetections:
        read = jnp.any(self.readable(frame, camera, world), axis=1)
        n = world.position.shape[0]
        dtype = world.position.dtype
        kp, kr = jax.random.split(key)
        centre = world.position + self.position_sigma * jax.random.normal(kp, (n, 3), dtype)
        turn = quaternion_to_matrix(
            quaternion_exp(self.rotation_sigma * jax.random.normal(kr, (n, 3), dtype))
        )
        rotation = world.rotation @ turn
        eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), rotation.shape)
        return BrickDetections(
            centre=jnp.where(read[:, None], centre, 0),
            rotation=jnp.where(read[:, None, None], rotation, eye),
            extents=jnp.where(read[:, None], world.extents.astype(dtype), 0),
            ident=jnp.where(read, jnp.arange(n, dtype=jnp.int32), -1),
            score=read.astype(dtype),
            valid=read,
        )


class BrickClass(eqx.Module):
    """A brick class the robot knows: full `dims` (m) and the `hue_low`-`hue_high` window
    (degrees, HSV) of its colour."""

    dims: tuple[float, float, float]
    hue_low: float
    hue_high: float


# The thesis' classes (section 5.3.1; colours `scenes.bricks.BRICK_RGBA`: hues 129, 223, 29
# degrees), windows of +-40 degrees or so: a colour filter "does not have to be strict".
THESIS_CLASSES = (
    BrickClass((0.6, 0.2, 0.2), 90.0, 170.0),  # green
    BrickClass((1.2, 0.2, 0.2), 185.0, 260.0),  # blue
    BrickClass((1.8, 0.2, 0.2), 5.0, 55.0),  # orange
)


class System1Perceiver(AbstractPerceiver):
    """System 1 on the frame's depth and colour, once per brick class (module docstring).

    **Fields:** `classes` (the `BrickClass`es; default `THESIS_CLASSES`); `config`
    (`pose.System1Config`: every number but each class's `dims` and hue window; by default
    its colour filter on with `min_saturation` 0.3, the thesis' distance limit (eq. 5.16)
    `z_limit` 1.5 m, and `max_candidates` 512), `max_depth` (m, returns beyond are dropped
    before the cloud is built, 3.0), `ground_z` (m, the height of the ground the robot stands
    on, 0; `None`: no check) and `ground_tolerance` (m, 0.05): a detection whose box reaches
    more than `ground_tolerance` below the ground is dropped.

    The ground check: a square piece of a long brick's top face matches the class's square
    end face, which puts the brick upright with its centre half its length below the face, so
    under the ground (on a thesis-sized pile, every detection more than 0.2 m off was such a
    reading).

    **Edges** (`edges`, on by default; off: System 1's rectangles alone). A face's extent is
    known only where the frame shows where it ends. Each side of a surface is tested by
    `edge_samples` points along it at each of `edge_offsets` (m) past it, in the surface's
    plane, projected into the frame's depth image: the side is an *end* when at least
    `min_through` of those points lie inside the image with a return more than `edge_margin`
    (m) beyond them (the rays pass behind the plane, so the face stops there); a side out of
    the image, under an occluder or continuing in the plane is not. Then:

    - a rectangle matched to a square face (the class's end face, with the brick's length
      behind it) is kept only when every side is an end but the one facing down (where the
      ground or a brick below meets it): a square piece of a long face cut by the image
      border or an occluder matches that face too, and would put a brick where none is;
    - a partial surface (one full edge, the other short; `pose.Surfaces.partial`) of a long
      face (not the end face), its visible run at least the short edge, with one end along
      its short axis and the other not is placed from that end: the face runs the model
      edge from it, into the hidden side, provided at most `max_hidden_through` of the
      points along the hidden part's centre line are seen through. Long bricks near the
      camera, whose faces run out of the image, are read this way.

    Defaults: `edge_margin` 0.05 m (about twice the D435 model's sigma at 1.5 m),
    `edge_offsets` (0.03, 0.06) m, `edge_samples` 8, `min_through` 0.6,
    `max_hidden_through` 0.2. Every detection's inward axis (z, into the brick) points away
    from the camera along the ray to its face: System 1 orients it along the optical axis,
    which for a face seen obliquely near the image's edge can be the wrong side.

    The distance limit is the thesis' answer to depth noise that grows with range: the D435
    model's sigma is 1.1 cm at 1 m, 4.1 cm at 2 m and 9.1 cm at 3 m (`scenes.noise.D435`), too
    much for the rectangle test's planes beyond about 1.5 m; the noisy cloud's normal search
    needs 512 neighbour candidates where a clean one needs 256 (else it overflows, and a
    degraded frame gives no detections).
    """

    classes: tuple[BrickClass, ...] = THESIS_CLASSES
    config: System1Config = System1Config(
        use_hue=True, min_saturation=0.3, z_limit=1.5, max_candidates=512
    )
    max_depth: float = eqx.field(static=True, default=3.0)
    ground_z: float | None = 0.0
    ground_tolerance: float = 0.05
    edges: bool = eqx.field(static=True, default=True)
    edge_margin: float | Array = 0.05
    edge_offsets: tuple[float, ...] = eqx.field(static=True, default=(0.03, 0.06))
    edge_samples: int = eqx.field(static=True, default=8)
    min_through: float | Array = 0.6
    max_hidden_through: float | Array = 0.2

    def perceive(
        self, frame: RGBD, camera: Camera, world: SensorWorld, key: Array
    ) -> BrickDetections:
        del world, key  # the frame alone
        dtype = frame.depth.dtype
        cloud = from_depth(frame.depth, camera.K.astype(dtype), frame.rgb, max_depth=self.max_depth)
        parts = []
        for c in self.classes:
            config = dataclasses.replace(
                self.config, dims=c.dims, hue_low=c.hue_low, hue_high=c.hue_high
            )
            parts.append(self._one_class(cloud, frame.depth, camera, config))
        return jax.tree.map(lambda *a: jnp.concatenate(a), *parts)

    def _one_class(self, cloud, depth, camera: Camera, config: System1Config) -> BrickDetections:
        dtype = cloud.points.dtype
        out = detect_surfaces(cloud, config)
        s = out.surfaces
        ok = (s.is_rectangle | s.placed) & s.valid & ~out.degraded
        T = camera.T_world_cam.astype(dtype)
        face, R_cam = s.centre, s.frames.axes  # R_cam (C, 3, 3): x longer edge, z inward
        if self.edges:
            ok, face, R_cam = self._edge_checks(s, ok, out.degraded, depth, camera, config)
        # into the brick is away from the camera along the ray to the face, not along the
        # optical axis (System 1's `orient_towards`): a face seen obliquely near the image's
        # edge can have its normal across the optical axis; a half turn about y fixes it
        flip = jnp.sum(R_cam[:, :, 2] * face, axis=1) < 0
        half_turn = jnp.asarray([-1.0, 1.0, -1.0], dtype)[None, None, :]
        R_cam = jnp.where(flip[:, None, None], R_cam * half_turn, R_cam)
        centre_cam = face + (s.depth / 2)[:, None] * R_cam[:, :, 2]
        centre = centre_cam @ T[:3, :3].T + T[:3, 3][None, :]
        rotation = jnp.einsum("ij,cjk->cik", T[:3, :3], R_cam)
        dims = jnp.sort(jnp.asarray(config.dims, dtype))  # ascending
        # the matched face's edges: the model dimensions other than the depth behind it
        k = jnp.argmin(jnp.abs(dims[None, :] - s.depth[:, None]), axis=1)
        rest = jnp.where(jnp.arange(3)[None, :] == k[:, None], -jnp.inf, dims[None, :])
        a = jnp.max(rest, axis=1)
        b = jnp.sort(rest, axis=1)[:, 1]  # the middle value: the other remaining edge
        extents = jnp.stack([a, b, s.depth], axis=1)
        if self.ground_z is not None:
            # the robot stands on the ground: a box reaching below it is a wrong reading of
            # the face (a square piece of a long top face taken for an end face puts the brick
            # upright, its centre half its length under the ground)
            half_z = 0.5 * jnp.sum(jnp.abs(rotation[:, 2, :]) * extents, axis=1)
            ok = ok & (centre[:, 2] - half_z >= self.ground_z - self.ground_tolerance)
        eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), rotation.shape)
        return BrickDetections(
            centre=jnp.where(ok[:, None], centre, 0),
            rotation=jnp.where(ok[:, None, None], rotation, eye),
            extents=jnp.where(ok[:, None], extents, 0),
            ident=jnp.full(ok.shape, -1, jnp.int32),
            score=jnp.where(ok, s.scores[:, 3], 0).astype(dtype),
            valid=ok,
        )

    def _edge_checks(self, s, ok, degraded, depth, camera: Camera, config: System1Config):
        """The edge tests of the class docstring: which surfaces stay detections, their face
        centres and frames (camera frame; partial surfaces placed from their end)."""
        dtype = s.centre.dtype
        h, w = depth.shape
        T = camera.T_world_cam.astype(dtype)
        mean, axes, lo, hi = s.frames.mean, s.frames.axes, s.lower, s.upper
        n = self.edge_samples
        t = (jnp.arange(n, dtype=dtype) + 0.5) / n  # along a side, its ends left out
        margin = jnp.asarray(self.edge_margin, dtype)

        def sample(ux, uy):
            """The fraction of points `(ux, uy)` (in-plane, `(C, P)`) seen through, and of
            those inside the image with a return."""
            p = mean[:, None, :] + axes[:, None, :, 0] * ux[..., None]
            p = p + axes[:, None, :, 1] * uy[..., None]
            uv, z = project(p @ T[:3, :3].T + T[:3, 3][None, None, :], camera)
            u, v = uv[..., 0], uv[..., 1]
            inside = (z > 1e-6) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            ui = jnp.clip(jnp.round(u), 0, w - 1).astype(jnp.int32)
            vi = jnp.clip(jnp.round(v), 0, h - 1).astype(jnp.int32)
            d = depth[vi, ui]
            seen = inside & (d > 0)
            through = seen & (d > z + margin)
            count = ux.shape[-1]
            return jnp.sum(through, -1) / count, jnp.sum(seen, -1) / count

        def along(a, b):  # (C, n) points between a and b
            return a[:, None] + (b - a)[:, None] * t[None, :]

        ends = []
        for axis in (0, 1):
            other = 1 - axis
            for sign in (1.0, -1.0):
                edge = jnp.where(sign > 0, hi[:, axis], lo[:, axis])
                us, vs = [], []
                for off in self.edge_offsets:
                    us.append(jnp.broadcast_to((edge + sign * off)[:, None], (edge.shape[0], n)))
                    vs.append(along(lo[:, other], hi[:, other]))
                uk, uj = jnp.concatenate(us, 1), jnp.concatenate(vs, 1)
                ux, uy = (uk, uj) if axis == 0 else (uj, uk)
                through, _ = sample(ux, uy)
                ends.append(through >= self.min_through)
        end = jnp.stack(ends, 1)  # (C, 4): +x, -x, +y, -y
        # which side faces down in the world (where the ground or a brick below meets it)
        out_dirs = jnp.stack([axes[:, :, 0], -axes[:, :, 0], axes[:, :, 1], -axes[:, :, 1]], 1)
        down_z = jnp.einsum("j,cfj->cf", T[2, :3], out_dirs)
        down = jnp.argmin(down_z, axis=1)
        excused = (jnp.arange(4)[None, :] == down[:, None]) & (down_z < -0.5)
        dims = jnp.asarray(config.dims, dtype)
        # the matched face is the end face (the brick's length behind it), of a class that has
        # one (every brick here: 0.2 x 0.2 ends)
        behind_longest = s.depth > jnp.max(dims) * (1 - 1e-6)
        end_face = behind_longest & (jnp.max(dims) > jnp.min(dims))
        keep = ok & (~(s.is_rectangle & end_face) | jnp.all(end | excused, axis=1))

        # partial surfaces: placed from their one end along the short axis
        k = s.short_axis
        m = s.short_model
        plus = jnp.where(k == 0, end[:, 0], end[:, 2])
        minus = jnp.where(k == 0, end[:, 1], end[:, 3])
        lo_k = jnp.where(k == 0, lo[:, 0], lo[:, 1])
        hi_k = jnp.where(k == 0, hi[:, 0], hi[:, 1])
        mid_j = jnp.where(k == 0, (lo[:, 1] + hi[:, 1]) / 2, (lo[:, 0] + hi[:, 0]) / 2)
        # the face runs m from its end: [hi - m, hi] (its + end seen) or [lo, lo + m]
        centre_k = jnp.where(plus, hi_k - m / 2, lo_k + m / 2)
        # the hidden part's centre line must not be seen through
        a = jnp.where(plus, hi_k - m, lo_k + 0.05)
        b = jnp.where(plus, lo_k - 0.05, lo_k + m)
        line_k = along(a, b)
        line_j = jnp.broadcast_to(mid_j[:, None], line_k.shape)
        ux, uy = jnp.where((k == 0)[:, None], line_k, line_j), jnp.where(
            (k == 0)[:, None], line_j, line_k
        )
        through, seen = sample(ux, uy)
        hidden_ok = through <= self.max_hidden_through * jnp.maximum(seen, 1e-6)
        # only long faces are placed (a piece of an end face is too little to place a brick
        # its length behind), and only from a visible run at least the face's short edge
        placed = s.partial & s.valid & ~degraded & (plus ^ minus) & hidden_ok & ~behind_longest
        placed = placed & (hi_k - lo_k >= jnp.min(dims) * (1 - config.rect_tolerance))
        off = jnp.where(
            (k == 0)[:, None],
            jnp.stack([centre_k, mid_j], 1),
            jnp.stack([mid_j, centre_k], 1),
        )
        placed_centre = mean + jnp.einsum("cij,cj->ci", axes[:, :, :2], off)
        face = jnp.where(placed[:, None], placed_centre, s.centre)
        # the brick's frame has x along the face's long model edge: a quarter turn about z
        # where that edge is the cut one along y (a face cut along its long edge to less
        # than its short one)
        swap = placed & (k == 1) & (m > s.width * (1 + config.rect_tolerance))
        turned = jnp.stack([axes[:, :, 1], -axes[:, :, 0], axes[:, :, 2]], axis=2)
        axes_out = jnp.where(swap[:, None, None], turned, axes)
        return keep | placed, face, axes_out


class System2Perceiver(AbstractPerceiver):
    """System 2 on the frame's depth (module docstring).

    **Fields:** `config` (`pose.System2Config`; default 2 cm voxels, points within 2 m, a 3 cm
    RANSAC threshold and 4 cm clustering radius, for the D435's noise at the loop's range),
    `max_depth` (m, returns beyond are dropped before the cloud is built, 3.0).
    """

    config: System2Config = System2Config(
        leaf=0.02, max_distance=2.0, ransac_threshold=0.03, cluster_tolerance=0.04
    )
    max_depth: float = eqx.field(static=True, default=3.0)

    def perceive(
        self, frame: RGBD, camera: Camera, world: SensorWorld, key: Array
    ) -> BrickDetections:
        del world  # the frame alone
        dtype = frame.depth.dtype
        cloud = from_depth(frame.depth, camera.K.astype(dtype), frame.rgb, max_depth=self.max_depth)
        out = system2(key, cloud, self.config)
        ok = out.valid
        T = camera.T_world_cam.astype(dtype)
        b = out.boxes
        centre = b.center @ T[:3, :3].T + T[:3, 3][None, :]
        rotation = jnp.einsum("ij,cjk->cik", T[:3, :3], b.rotation)
        eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), rotation.shape)
        return BrickDetections(
            centre=jnp.where(ok[:, None], centre, 0),
            rotation=jnp.where(ok[:, None, None], rotation, eye),
            extents=jnp.where(ok[:, None], b.extent, 0),
            ident=jnp.full(ok.shape, -1, jnp.int32),
            score=ok.astype(dtype),
            valid=ok,
        )
