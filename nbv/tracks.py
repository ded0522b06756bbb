"""A belief over bricks across views: detections associated to tracks, poses averaged.

`Tracks` holds `M` track slots. `update_tracks(tracks, detections, camera, frame)` folds one
frame's `nbv.perceivers.BrickDetections` in:

1. **Association.** A detection with an identity (`ident >= 0`, a tag's code) joins the track
   of that identity. One without joins, in the detections' order, the nearest live track of
   the same class (every extent within `class_tolerance` m, sorted, so a brick's axes may be
   permuted) whose centre lies within `gate` m, also one that another detection of the frame
   joined (System 1 reports each seen face of a brick, all at the brick's centre); no track
   within the gate: a new track is born in the first free slot (none free: the detection is
   dropped and `overflow` set). The gate must stay below the spacing of neighbouring bricks'
   centres (0.2 m for bricks side by side) and above the detections' error.
2. **Averaging.** A track's position is the score-weighted mean of its detections' centres
   (eq. 5.24 over the frames that saw it). Its rotation is the chordal L2 mean of eqs.
   5.25-5.28: the top eigenvector of `M = sum_t w_t q_t q_t^T` over its detections'
   quaternions `q_t`, weighted by their scores `w_t` (eq. 5.22's role), each detection first
   turned by the box's symmetry (the identity or a half turn about one of its axes) closest to
   the track's current rotation, so that the mean does not average two descriptions of the
   same box.
3. **Confirmation and fading.** A track is `confirmed` once it has `min_hits` detections. A
   live track not matched in a frame where it should have been seen (its centre projects
   inside the image, in front of the camera within `max_range` m, and the frame's depth there is
   not nearer than its centre by more than `occlusion_margin` m, i.e. nothing hides it) gains a
   miss; `max_misses` consecutive misses drop it. `remove_track(tracks, i)` drops a picked
   brick's track.

Static sizes; pure; `vmap` over scenes.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from checks import check_options
from nbv.perceivers import BrickDetections
from nbv.utility import BrickBelief
from pose.rotation_averaging import matrix_to_quaternion, quaternion_to_matrix
from scenes.camera import Camera, project

__all__ = ["TrackSpec", "Tracks", "remove_track", "tracks_belief", "update_tracks"]

# a box's rotational symmetries: the identity and the half turns about its x, y and z axes
_SYMMETRIES = jnp.asarray(
    [
        [1.0, 1.0, 1.0],
        [1.0, -1.0, -1.0],
        [-1.0, 1.0, -1.0],
        [-1.0, -1.0, 1.0],
    ]
)


class TrackSpec(eqx.Module):
    """The belief's numbers: `gate` (m, 0.1), `class_tolerance` (m, 0.05), `min_hits` (1),
    `max_misses` (2), `max_range` (m, 3.5), `occlusion_margin` (m, 0.15). Concrete ones are
    checked when the spec is made: `gate` and `max_range` finite and > 0, `class_tolerance` and
    `occlusion_margin` finite and >= 0, `min_hits` and `max_misses` integers >= 1 (0 would
    confirm every track at once, or drop it)."""

    gate: float | Array = 0.1
    class_tolerance: float | Array = 0.05
    min_hits: int | Array = 1
    max_misses: int | Array = 2
    max_range: float | Array = 3.5
    occlusion_margin: float | Array = 0.15

    def __check_init__(self):
        positive = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        nonnegative = (lambda v: np.isfinite(v) & (v >= 0), "finite and >= 0")
        count = (lambda v: (v >= 1) & (v == np.floor(v)), "an integer >= 1")
        check_options("TrackSpec", gate=(self.gate, *positive),
                      max_range=(self.max_range, *positive),
                      class_tolerance=(self.class_tolerance, *nonnegative),
                      occlusion_margin=(self.occlusion_margin, *nonnegative),
                      min_hits=(self.min_hits, *count), max_misses=(self.max_misses, *count))


class Tracks(eqx.Module):
    """`M` track slots (world frame).

    **Fields:** `position` `float[M, 3]`; `rotation` `float[M, 3, 3]`; `extents` `float[M, 3]`;
    `ident` `int[M]` (`-1`: none); `weight` `float[M]` (sum of the detections' scores);
    `outer` `float[M, 4, 4]` (`sum_t w_t q_t q_t^T`); `hits`, `misses` `int[M]`; `alive`
    `bool[M]`; `overflow` `bool[]` (a detection found no free slot).
    """

    position: Float[Array, "M 3"]
    rotation: Float[Array, "M 3 3"]
    extents: Float[Array, "M 3"]
    ident: Int[Array, " M"]
    weight: Float[Array, " M"]
    outer: Float[Array, "M 4 4"]
    hits: Int[Array, " M"]
    misses: Int[Array, " M"]
    alive: Bool[Array, " M"]
    overflow: Bool[Array, ""]

    @classmethod
    def empty(cls, slots: int, dtype=jnp.float32) -> Tracks:
        z = jnp.zeros
        return cls(
            z((slots, 3), dtype),
            jnp.broadcast_to(jnp.eye(3, dtype=dtype), (slots, 3, 3)),
            z((slots, 3), dtype),
            jnp.full((slots,), -1, jnp.int32),
            z((slots,), dtype),
            z((slots, 4, 4), dtype),
            z((slots,), jnp.int32),
            z((slots,), jnp.int32),
            z((slots,), bool),
            jnp.asarray(False),
        )

    def confirmed(self, spec: TrackSpec) -> Bool[Array, " M"]:
        return self.alive & (self.hits >= spec.min_hits)


def _symmetric_closest(R, reference):
    """`R S` for the box symmetry `S` closest to `reference` (largest `tr(reference^T R S)`)."""
    flips = _SYMMETRIES.astype(R.dtype)  # (4, 3): R S scales R's columns
    cand = R[None, :, :] * flips[:, None, :]
    score = jnp.einsum("ij,kij->k", reference, cand)
    return cand[jnp.argmax(score)]


def _expected_visible(position, camera: Camera, depth, spec: TrackSpec):
    """Which track centres the frame should have shown (module docstring, step 3)."""
    uv, z = project(position, camera)
    u, v = uv[:, 0], uv[:, 1]
    h, w = depth.shape
    inside = (z > 1e-6) & (z <= spec.max_range) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    ui = jnp.clip(jnp.round(u), 0, w - 1).astype(jnp.int32)
    vi = jnp.clip(jnp.round(v), 0, h - 1).astype(jnp.int32)
    d = depth[vi, ui]
    # no return there (d = 0) hides nothing; a return nearer than the centre by more than the
    # margin is an occluder
    hidden = (d > 0) & (d < z - spec.occlusion_margin)
    return inside & ~hidden


def update_tracks(
    tracks: Tracks,
    detections: BrickDetections,
    camera: Camera,
    depth: Float[Array, "H W"],
    spec: TrackSpec | None = None,
) -> Tracks:
    """Fold one frame's detections into the belief (module docstring).

    **Arguments:** `tracks`; `detections` (`D` slots, world frame); `camera` (the frame's
    camera) and `depth` (its z-depth image, 0 where no return), for the fading test; `spec`
    (default `TrackSpec()`).

    **Returns:** the updated `Tracks`.
    """
    spec = TrackSpec() if spec is None else spec
    dtype = tracks.position.dtype
    m = tracks.position.shape[0]
    rows = jnp.arange(m)

    def one(carry, det):
        tr, matched = carry
        centre, R, ext, ident, score, valid = det
        by_ident = tr.alive & (tr.ident == ident) & (ident >= 0)
        same_class = jnp.all(
            jnp.abs(jnp.sort(tr.extents, axis=1) - jnp.sort(ext)[None, :]) <= spec.class_tolerance,
            axis=1,
        )
        dist = jnp.linalg.norm(tr.position - centre[None, :], axis=1)
        near = tr.alive & same_class & (dist <= spec.gate) & (tr.ident < 0)
        near = near & (ident < 0)
        any_ident = jnp.any(by_ident)
        nearest = jnp.argmin(jnp.where(near, dist, jnp.inf))
        target = jnp.where(any_ident, jnp.argmax(by_ident), nearest)
        join = valid & (any_ident | jnp.any(near))
        free = ~tr.alive
        born = valid & ~join & jnp.any(free)
        slot = jnp.where(join, target, jnp.argmax(free))
        write = join | born
        overflow = tr.overflow | (valid & ~join & ~jnp.any(free))

        q = matrix_to_quaternion(
            jnp.where(join, _symmetric_closest(R, tr.rotation[slot]), R).astype(dtype)
        )
        w = jnp.asarray(score, dtype)
        old_w = jnp.where(join, tr.weight[slot], 0.0)
        new_w = old_w + w
        safe_w = jnp.where(new_w > 0, new_w, 1.0)
        old_p = jnp.where(join, tr.position[slot], 0.0)
        position = jnp.where(new_w > 0, (old_w * old_p + w * centre) / safe_w, centre)
        outer = jnp.where(join, tr.outer[slot], 0.0) + w * jnp.outer(q, q)
        top = jnp.linalg.eigh(outer)[1][:, -1]
        rotation = jnp.where(new_w > 0, quaternion_to_matrix(top), R)
        at = write & (rows == slot)

        def put(field, value):
            shape = (-1,) + (1,) * (field.ndim - 1)
            return jnp.where(at.reshape(shape), value[None].astype(field.dtype), field)

        tr = Tracks(
            position=put(tr.position, position),
            rotation=put(tr.rotation, rotation),
            extents=put(tr.extents, ext),
            ident=put(tr.ident, jnp.where(join, tr.ident[slot], ident)),
            weight=put(tr.weight, new_w),
            outer=put(tr.outer, outer),
            hits=put(tr.hits, jnp.where(join, tr.hits[slot], 0) + 1),
            misses=put(tr.misses, jnp.zeros((), jnp.int32)),
            alive=tr.alive | at,
            overflow=overflow,
        )
        return (tr, matched | at), None

    dets = (
        detections.centre.astype(dtype),
        detections.rotation.astype(dtype),
        detections.extents.astype(dtype),
        detections.ident,
        detections.score,
        detections.valid,
    )
    (tracks, matched), _ = lax.scan(one, (tracks, jnp.zeros(m, bool)), dets)
    should = _expected_visible(tracks.position, camera, depth, spec)
    missed = tracks.alive & ~matched & should
    misses = jnp.where(missed, tracks.misses + 1, jnp.where(matched, 0, tracks.misses))
    alive = tracks.alive & (misses < spec.max_misses)
    return eqx.tree_at(lambda t: (t.misses, t.alive), tracks, (misses, alive))


def remove_track(tracks: Tracks, index: Int[Array, ""]) -> Tracks:
    """`tracks` without track `index` (a picked brick leaves the belief; `-1`: unchanged)."""
    drop = jnp.arange(tracks.alive.shape[0]) == index
    return eqx.tree_at(lambda t: t.alive, tracks, tracks.alive & ~drop)


def tracks_belief(tracks: Tracks, spec: TrackSpec, footprints: bool = True) -> BrickBelief:
    """The bricks the robot believes in: the confirmed tracks, at their averaged poses, with
    their rotations and extents (and their footprints, `nbv.utility.footprints`, unless
    `footprints` is False). Slots are track slots, not brick identities."""
    valid = tracks.confirmed(spec)
    if footprints:
        return BrickBelief.from_poses(tracks.position, tracks.rotation, tracks.extents, valid)
    return BrickBelief(tracks.position, valid, None, None, tracks.rotation, tracks.extents)
