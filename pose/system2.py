"""System 2 (thesis section 5.2.3): bounding boxes of the objects standing on a surface.

distance filter -> voxel grid -> RANSAC plane (the supporting surface, assumed to fill much of
the view) -> Algorithm 1: keep the points off the plane on the camera's side -> Euclidean
clusters with a minimum size -> a box per cluster, 8 corners in the input frame.

Boxes (`System2Config.box`): `"gravity"` (default, `pose.footprint.gravity_boxes`): the
objects rest on the plane, so the box's vertical axis is the plane's normal turned to the
cameras' side, its horizontal axes the minimum-perimeter (or minimum-area) rectangle of the
cluster's footprint (its points projected on the plane), its bottom on the plane and its top
at the cluster's highest point. From a partial view (two faces meeting at an edge) this box
is the object's, where the PCA box of the same points is turned about 45 degrees and its centre
pulled towards the camera. With known class extents (`System2Config.extents`, the caller's
knowledge of the objects, e.g. a brick's size) the box keeps them and extends away from the
cameras: the faces a camera sees are taken as the near faces. `"pca"` is the thesis' box:
the extremes of the points along the cluster's principal axes (`boxes_per_label`).

Algorithm 1: with `p_j` the projection of the camera centre `c` on the plane, `v_pc = c - p_j`
and, for each point `p_i`, `v_pp = p_j - p_i`; `p_i` lies on the camera's side when
`v_pc . v_pp < 0` (this equals `-s_c s_i` for the signed plane distances `s`).

The thesis voxelises before the distance filter; the filter (a per-point mask) comes first
here so that the fixed voxel capacity holds only points in range (the two orders differ only
in voxels straddling the range limit).

Two calibrated cameras: `system2_fused` filters each camera's cloud by its own range, moves it
into the common frame with its `T_world_cam`, fuses them, and runs the same pipeline with the
first camera's centre for Algorithm 1; the gravity box uses all camera centres (up is the
normal's side of their mean; with class extents, a face is near when any camera sees it).

Every stage is a jit-compiled function with static capacities; the whole pipeline is one
compiled program (`system2`), vmappable over a batch of frames of the same shape.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from checks import check_count, check_options, is_concrete
from pose.boxes import OrientedBox, box_corners
from pose.cloud import Cloud, compaction_index, concatenate, select, transform
from pose.clustering import Clusters, euclidean_clusters
from pose.filters import distance_filter
from pose.footprint import gravity_boxes
from pose.pca import PCAFrame, pca_per_label
from pose.ransac import Plane, plane_distances, ransac_plane
from pose.voxel import voxel_downsample

__all__ = [
    "Detections",
    "System2Config",
    "boxes_per_label",
    "camera_side",
    "system2",
    "system2_fused",
]


class System2Config(eqx.Module):
    """Options of System 2 (numbers are traced; sizes and capacities static).

    - `leaf`: voxel edge (m). `max_distance`: range limit from the camera (m).
    - `ransac_threshold`: plane inlier distance (m); `ransac_iterations`, `probability`.
    - `cluster_tolerance`: Euclidean clustering radius (m); `min_cluster_size`,
      `max_cluster_size`: points (traced); `max_clusters`: output slots.
    - `capacity`: voxel-cloud slots; `max_neighbours`, `max_candidates`: neighbour search.
    - `cluster_slots`: when at most this many points lie above the plane, they are clustered
      in a compacted cloud of this many slots (same result, less work; `None`: never).
    - `box`: static, `"gravity"` (the plane's normal up, the footprint's rectangle across:
      `pose.footprint.gravity_boxes`) or `"pca"` (extremes along the cluster's principal axes,
      `boxes_per_label`).
    - `footprint`: static, the gravity box's footprint rectangle, `"perimeter"` (minimum
      perimeter) or `"area"` (minimum area).
    - `extents`: optional known class extents `(L, W, H)` in metres (traced; gravity box only):
      the boxes keep them and extend away from the cameras.
    - `faces`: static, where the gravity box puts a footprint side that a camera sees:
      `"mode"` (the density mode of the points near it, found by mean shift with kernel width
      `face_bandwidth`, m: the face itself, not its noise's outermost point) or `"extreme"`
      (the outermost point: the box then holds every point of its cluster).
    - `footprint_min_height`: the gravity box's footprint takes a cluster's points at least
      this high above the plane (m): ground noise left above the RANSAC threshold and
      clustered with an object stays out of it.
    - `footprint_slots`: static, the footprint search runs on the clusters' possible hull
      vertices packed into this many slots when they fit (`pose.footprint_rectangles`'
      `hull_slots`: the same boxes, less work; `None`: on every point).
    """

    leaf: float = 0.01
    max_distance: float = 3.0
    ransac_threshold: float = 0.01
    cluster_tolerance: float = 0.02
    probability: float = 0.99
    ransac_iterations: int = eqx.field(static=True, default=1000)
    min_cluster_size: int = 50
    max_cluster_size: int = 2**31 - 1
    max_clusters: int = eqx.field(static=True, default=32)
    capacity: int = eqx.field(static=True, default=32768)
    max_neighbours: int = eqx.field(static=True, default=32)
    max_candidates: int = eqx.field(static=True, default=128)
    cluster_slots: int | None = eqx.field(static=True, default=2048)
    box: str = eqx.field(static=True, default="gravity")
    footprint: str = eqx.field(static=True, default="perimeter")
    extents: tuple[float, float, float] | Float[Array, " 3"] | None = None
    faces: str = eqx.field(static=True, default="mode")
    face_bandwidth: float = 0.03
    footprint_min_height: float = 0.0
    footprint_slots: int | None = eqx.field(static=True, default=512)

    def __check_init__(self):
        # concrete numbers are checked when the config is made (traced ones are not), so the
        # compiled program needs no checks of its own
        positive = (lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
        check_options(
            "System2Config", leaf=(self.leaf, *positive),
            max_distance=(self.max_distance, *positive),
            ransac_threshold=(self.ransac_threshold, *positive),
            cluster_tolerance=(self.cluster_tolerance, *positive),
            probability=(self.probability, lambda v: (v > 0) & (v < 1), "in (0, 1)"),
            min_cluster_size=(self.min_cluster_size, lambda v: v >= 1, ">= 1"),
            face_bandwidth=(self.face_bandwidth, *positive),
            footprint_min_height=(self.footprint_min_height, np.isfinite, "finite"),
        )
        if all(is_concrete(v) for v in (self.min_cluster_size, self.max_cluster_size)) and (
                self.max_cluster_size < self.min_cluster_size):
            raise ValueError(f"System2Config.max_cluster_size must be >= min_cluster_size, got "
                             f"{self.max_cluster_size} and {self.min_cluster_size}")
        for name in ("ransac_iterations", "max_clusters", "capacity", "max_neighbours",
                     "max_candidates"):
            check_count(getattr(self, name), f"System2Config.{name}")
        for name in ("cluster_slots", "footprint_slots"):
            if getattr(self, name) is not None:
                check_count(getattr(self, name), f"System2Config.{name}")
        if self.box not in ("gravity", "pca"):
            raise ValueError(f"box must be 'gravity' or 'pca', got {self.box!r}")
        if self.faces not in ("mode", "extreme"):
            raise ValueError(f"faces must be 'mode' or 'extreme', got {self.faces!r}")
        if self.footprint not in ("perimeter", "area"):
            raise ValueError(f"footprint must be 'perimeter' or 'area', got {self.footprint!r}")
        if self.extents is not None:
            if self.box != "gravity":
                raise ValueError("class extents need the gravity box (box='gravity')")
            try:
                e = np.asarray(self.extents, float)
            except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
                return  # traced (a config built under jit): checked by `gravity_boxes`
            if e.shape != (3,) or not (np.isfinite(e).all() and (e > 0).all()):
                raise ValueError(f"extents must be 3 positive lengths, got {self.extents!r}")


class Detections(eqx.Module):
    """System 2's output for one frame.

    **Fields:**

    - `boxes`: `OrientedBox` with a leading axis of `C = max_clusters` (largest cluster
        first); `corners`: `float[C, 8, 3]` in the input (camera or world) frame.
    - `valid`: `bool[C]`, a cluster with a box (a gravity box is masked, and its slot invalid,
        for a degenerate footprint or a cluster not above the plane); `sizes`: `int32[C]`
        points per cluster; `count`: valid boxes.
    - `frames`: the clusters' `PCAFrame`s (whichever box is chosen).
    - `plane`: the RANSAC `Plane` (inliers over the voxel cloud).
    - `cloud`: the voxel cloud after the distance filter; `labels`: `int32[M]` cluster of each
        of its slots (`-1` none); `index`: `int32[N]` voxel slot of each input point.
    - `overflow`: a capacity ran out somewhere (voxels, neighbours or clusters).
    """

    boxes: OrientedBox
    corners: Float[Array, "C 8 3"]
    valid: Bool[Array, " C"]
    sizes: Int[Array, " C"]
    count: Int[Array, ""]
    frames: PCAFrame
    plane: Plane
    cloud: Cloud
    labels: Int[Array, " M"]
    index: Int[Array, " N"]
    overflow: Bool[Array, ""]


def camera_side(
    points: Float[Array, "N 3"], coefficients: Float[Array, " 4"], camera: Float[Array, " 3"]
) -> Bool[Array, " N"]:
    """Algorithm 1: whether each point lies on the camera's side of the plane (strictly)."""
    n, d = coefficients[:3], coefficients[3]
    p_j = camera - (jnp.dot(n, camera) + d) * n  # projection of the camera centre
    v_pc = camera - p_j
    v_pp = p_j[None, :] - points
    return v_pp @ v_pc < 0


def boxes_per_label(
    points: Float[Array, "N 3"], labels: Int[Array, " N"], n_labels: int
) -> tuple[OrientedBox, PCAFrame]:
    """A PCA box (extremes along the principal axes) for each label `0..n_labels-1`."""
    frames = pca_per_label(points, labels, n_labels)
    seg = jnp.where(labels >= 0, labels, n_labels)
    own = jnp.clip(seg, 0, n_labels - 1)
    local = jnp.einsum("nij,ni->nj", frames.axes[own], points - frames.mean[own])
    big = jnp.asarray(jnp.finfo(points.dtype).max, points.dtype)
    lo = jax.ops.segment_min(jnp.where(labels[:, None] >= 0, local, big), seg, n_labels + 1)
    hi = jax.ops.segment_max(jnp.where(labels[:, None] >= 0, local, -big), seg, n_labels + 1)
    has = frames.count > 0
    lo = jnp.where(has[:, None], lo[:n_labels], 0)
    hi = jnp.where(has[:, None], hi[:n_labels], 0)
    centre = frames.mean + jnp.einsum("cij,cj->ci", frames.axes, (lo + hi) / 2)
    return OrientedBox(center=centre, rotation=frames.axes, extent=hi - lo), frames


def _boxes(points, labels, plane: Plane, cameras, config: System2Config):
    """The clusters' PCA frames and boxes (`config.box`): `(boxes, fitted, frames)`, computed
    in `cluster_slots` compacted slots when the labelled points fit.

    The fits' per-point work (PCA moments; the gravity box's footprint projections and the
    faces' mean shift) scales with the slots it is given, and the clusters are few of the
    voxel cloud's slots: packing the labelled points (in order) gives the same boxes at a
    fraction of the work. A `lax.cond`, so under `vmap` both branches run.
    """

    def fit(p, lab):
        pca_boxes, frames = boxes_per_label(p, lab, config.max_clusters)
        if config.box == "pca":
            return pca_boxes, frames.count > 0, frames
        boxes, fitted = gravity_boxes(
            p,
            lab,
            config.max_clusters,
            plane.coefficients,
            cameras,
            config.extents,
            criterion=config.footprint,
            bandwidth=config.face_bandwidth if config.faces == "mode" else None,
            min_height=config.footprint_min_height,
            hull_slots=config.footprint_slots,
        )
        return boxes, fitted, frames

    slots = config.cluster_slots
    if slots is None or slots >= points.shape[0]:
        return fit(points, labels)
    labelled = labels >= 0

    def compacted(_):
        slot, _ = compaction_index(labelled, slots)
        p = jnp.zeros((slots, 3), points.dtype).at[slot].set(points, mode="drop")
        lab = jnp.full((slots,), -1, labels.dtype).at[slot].set(labels, mode="drop")
        return fit(p, lab)

    return lax.cond(jnp.sum(labelled) <= slots, compacted, lambda _: fit(points, labels), None)


def _detect(key, cloud: Cloud, index, camera, cameras, config: System2Config) -> Detections:
    plane = ransac_plane(
        key,
        cloud,
        config.ransac_threshold,
        max_iterations=config.ransac_iterations,
        probability=config.probability,
    )
    above = cloud.valid & ~plane.inliers & camera_side(cloud.points, plane.coefficients, camera)
    above = above & plane.success
    objects = select(cloud, above)
    clusters: Clusters = euclidean_clusters(
        objects,
        config.cluster_tolerance,
        min_size=config.min_cluster_size,
        max_size=config.max_cluster_size,
        max_clusters=config.max_clusters,
        max_neighbours=config.max_neighbours,
        max_candidates=config.max_candidates,
        slots=config.cluster_slots,
    )
    boxes, fitted, frames = _boxes(objects.points, clusters.labels, plane, cameras, config)
    valid = clusters.valid & fitted
    return Detections(
        boxes=boxes,
        corners=box_corners(boxes),
        valid=valid,
        sizes=clusters.sizes,
        count=jnp.sum(valid).astype(jnp.int32),
        frames=frames,
        plane=plane,
        cloud=cloud,
        labels=clusters.labels,
        index=index,
        overflow=cloud.overflow | clusters.overflow,
    )


@functools.partial(jax.jit, static_argnames=())
def _system2(key, cloud: Cloud, camera, config: System2Config) -> Detections:
    near = distance_filter(cloud, config.max_distance, origin=camera)
    vox = voxel_downsample(near, config.leaf, capacity=config.capacity)
    return _detect(key, vox.cloud, vox.index, camera, camera[None, :], config)


def system2(
    key: PRNGKeyArray,
    cloud: Cloud,
    config: System2Config | None = None,
    *,
    camera: Float[ArrayLike, " 3"] = (0.0, 0.0, 0.0),
) -> Detections:
    """System 2 on one cloud (module docstring).

    **Arguments:** `key` (RANSAC's random key), `cloud` (camera frame, or any frame with the
    camera centre given as `camera`), `config` (default
    `System2Config()`).

    **Returns:** `Detections`; no cluster (all `valid` false) when RANSAC finds no plane or
    nothing stands on it.
    """
    config = System2Config() if config is None else config
    dtype = cloud.points.dtype
    # a numpy centre for a Python one: `jnp.asarray` of a tuple costs about 0.5 ms a call
    camera = camera.astype(dtype) if isinstance(camera, jax.Array) else np.asarray(camera, dtype)
    return _system2(key, cloud, camera, config)


@jax.jit
def _system2_fused(key, clouds, T_world_cams, config: System2Config) -> Detections:
    moved = []
    for cloud, T in zip(clouds, T_world_cams, strict=True):
        near = distance_filter(cloud, config.max_distance)
        moved.append(transform(near, T))
    fused = concatenate(moved)
    vox = voxel_downsample(fused, config.leaf, capacity=config.capacity)
    cameras = jnp.stack([T[:3, 3] for T in T_world_cams])
    return _detect(key, vox.cloud, vox.index, cameras[0], cameras, config)


def system2_fused(
    key: PRNGKeyArray,
    clouds: list[Cloud],
    T_world_cams: list[Float[ArrayLike, "4 4"]],
    config: System2Config | None = None,
) -> Detections:
    """System 2 on several calibrated cameras' clouds, fused in the world frame.

    **Arguments:** `clouds` (each in its camera frame), `T_world_cams` (each camera-to-world
    4x4), `config`. Boxes and corners come out in the world frame; `index` maps the slots of
    the concatenated clouds, in order.
    """
    if len(clouds) != len(T_world_cams) or not clouds:
        raise ValueError("need one T_world_cam per cloud, and at least one cloud")
    config = System2Config() if config is None else config
    Ts = [jnp.asarray(T, clouds[0].points.dtype) for T in T_world_cams]
    return _system2_fused(key, list(clouds), Ts, config)


# `plane_distances` is re-exported for callers checking the plane against their points.
_ = plane_distances
