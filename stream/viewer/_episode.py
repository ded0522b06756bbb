"""NBV episodes in the viewer: what one cycle of one scene shows (the thesis' Fig. 4.3 in 3D).

`EpisodeRecorder` is `nbv.run_episodes`' ``on_cycle`` callback: after the first look and after every
cycle it takes a snapshot of one scene of the batch (`snapshot`) and sends it over the operator link
(`pack_snapshot`, `stream.link.FrameSender.send_snapshot`) to the viewer, which draws what arrives
(live, and a slider to replay), or hands it to a viewer in the same process. A snapshot holds only
what the robot has: its map (the GPIS zero level set, meshed, coloured by the map's variance; the
OctoMap methods, which have no GPIS, show their top surface), the map's frontier cells, the
candidate views coloured by utility with the chosen NBV, the base's pose and path, and the bricks it
believes in; the bricks it picked are drawn at their simulator pose when picked (a display of what
left the pile, labelled so in the panel).
"""

from __future__ import annotations

import dataclasses
import io
import json
import struct
import zlib

import numpy as np

from stream.viewer._scene import box_pose, quat_from_matrix, ramp

__all__ = [
    "EpisodeRecorder",
    "EpisodeSnapshot",
    "draw_snapshot",
    "pack_snapshot",
    "snapshot",
    "unpack_snapshot",
]

_MAGIC = b"APJE"
_VERSION = 1
_ARRAYS = ("pose", "camera", "path", "mesh_vertices", "mesh_faces", "mesh_colours", "frontier",
           "candidates", "utility", "belief", "picked")


@dataclasses.dataclass(frozen=True)
class EpisodeSnapshot:
    """One scene after one cycle (numpy, world frame, metres).

    **Fields:** `cycle` (0: after the first look); `pose` ``(x, y, yaw)`` and `camera`
    ``T_world_cam`` `(4, 4)` of the base after the cycle; `path` `(P, 3)`, the base positions
    so far (z 0); `mesh_vertices` `(V, 3)`, `mesh_faces` `(F, 3)`, `mesh_colours` `(V, 3)`
    uint8 (the map's variance, viridis: dark is certain); `frontier` `(Q, 3)`, frontier cells'
    surface points; `candidates` `(K, 4, 4)`, the valid candidates' camera poses,
    `utility` `(K,)` their utilities (NaN for the random planner, which has none) and `chosen`
    (the index of the chosen NBV among them, -1 none); `belief` `(B, 8, 3)`, the believed
    bricks' corners; `picked` `(P, 8, 3)`, the bricks picked so far (simulator pose when
    picked); `fov` ``(vertical field of view rad, aspect)``; `bricks_percent`,
    `coverage_percent`; `method`.
    """

    cycle: int
    pose: np.ndarray
    camera: np.ndarray
    path: np.ndarray
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    mesh_colours: np.ndarray
    frontier: np.ndarray
    candidates: np.ndarray
    utility: np.ndarray
    chosen: int
    belief: np.ndarray
    picked: np.ndarray
    fov: tuple[float, float]
    bricks_percent: float = 0.0
    coverage_percent: float = 0.0
    method: str = "ours"

    def caption(self) -> str:
        """The panel's text for this snapshot."""
        return (
            f"**{self.method}, cycle {self.cycle}:** {len(self.candidates)} candidates"
            f"{'' if self.chosen < 0 else f' (NBV {self.chosen})'}, {len(self.belief)} believed"
            f" bricks, {len(self.picked)} picked (drawn at their simulator pose), bricks "
            f"{self.bricks_percent:.0f} %, map {self.coverage_percent:.0f} %"
        )


def pack_snapshot(snap: EpisodeSnapshot) -> bytes:
    """The bytes of `snap` for the operator link: magic ``b"APJE"``, version (u8), the length
    of a JSON header (u32: cycle, chosen, fov, the percentages, method), the header, an
    uncompressed ``.npz`` of the arrays (no pickles), and a CRC-32 (zlib) of everything
    before it."""
    header = json.dumps({"cycle": int(snap.cycle), "chosen": int(snap.chosen),
                         "fov": [float(v) for v in snap.fov],
                         "bricks_percent": float(snap.bricks_percent),
                         "coverage_percent": float(snap.coverage_percent),
                         "method": str(snap.method)}).encode()
    arrays = io.BytesIO()
    np.savez(arrays, **{name: np.asarray(getattr(snap, name)) for name in _ARRAYS})
    body = _MAGIC + struct.pack("<BI", _VERSION, len(header)) + header + arrays.getvalue()
    return body + struct.pack("<I", zlib.crc32(body))


def unpack_snapshot(data: bytes) -> EpisodeSnapshot:
    """Parse `pack_snapshot` bytes. **Raises:** `ValueError` for a wrong magic, version,
    length or CRC, a missing array or one of the wrong shape."""
    data = bytes(data)
    if len(data) < 13 or data[:4] != _MAGIC:
        raise ValueError("not an episode snapshot message")
    if zlib.crc32(data[:-4]) != struct.unpack_from("<I", data, len(data) - 4)[0]:
        raise ValueError("episode snapshot corrupt: CRC-32 mismatch")
    version, size = struct.unpack_from("<BI", data, 4)
    if version != _VERSION or 9 + size > len(data) - 4:
        raise ValueError(f"episode snapshot of version {version}, header {size} bytes: unreadable")
    try:
        header = json.loads(data[9 : 9 + size])
        with np.load(io.BytesIO(data[9 + size : -4]), allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in _ARRAYS}
        snap = EpisodeSnapshot(**arrays, cycle=int(header["cycle"]),
                               chosen=int(header["chosen"]),
                               fov=tuple(float(v) for v in header["fov"]),
                               bricks_percent=float(header["bricks_percent"]),
                               coverage_percent=float(header["coverage_percent"]),
                               method=str(header["method"]))
    except (KeyError, TypeError, ValueError, OSError) as err:
        raise ValueError(f"episode snapshot unreadable: {err}") from err
    n = len(snap.candidates)
    ok = snap.pose.shape == (3,) and snap.camera.shape == (4, 4)
    ok &= snap.candidates.shape[1:] == (4, 4) and snap.utility.shape == (n,)
    ok &= -1 <= snap.chosen < max(n, 1)
    ok &= snap.mesh_vertices.shape[1:] == (3,) and snap.mesh_faces.shape[1:] == (3,)
    ok &= snap.mesh_colours.shape == snap.mesh_vertices.shape
    ok &= snap.belief.shape[1:] == (8, 3) and snap.picked.shape[1:] == (8, 3)
    ok &= not len(snap.mesh_faces) or int(snap.mesh_faces.max()) < len(snap.mesh_vertices)
    if not ok:
        raise ValueError("episode snapshot arrays of inconsistent shapes")
    return snap


def _take(tree, scene: int):
    import jax

    return jax.tree.map(lambda x: np.asarray(x)[scene], tree)


def _corners(position, rotation, extents) -> np.ndarray:
    """`stream.box_corners` of boxes `(B, 3)`, `(B, 3, 3)`, full extents `(B, 3)`: `(B, 8, 3)`."""
    import jax
    import jax.numpy as jnp

    from stream.annotations import box_corners

    half = jnp.asarray(extents, jnp.float32) / 2
    return np.asarray(jax.vmap(box_corners)(jnp.asarray(position, jnp.float32), half,
                                            jnp.asarray(rotation, jnp.float32)), np.float64)


def _gpis_mesh(m, lower, upper, resolution: float, chunk: int = 8192):
    """The zero level set of the GPIS map `m` in the box (`gpis_jax.map_mesh`: only cells
    with a cluster queried) and the variance at its vertices."""
    from gpis_jax import map_mesh

    mesh, variance = map_mesh(m, lower, upper, resolution, chunk=chunk)
    if len(mesh.vertices) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0)
    return mesh.vertices, mesh.faces, variance


def _height_mesh(view):
    """The map view's top surface as a mesh over the cells with something mapped, and its
    normalised variance per vertex (the OctoMap methods' map)."""
    from nbv.grid import cell_centres

    h = np.asarray(view.height)
    xy = np.asarray(cell_centres(view.grid))
    rows, cols = h.shape
    idx = np.arange(rows * cols).reshape(rows, cols)
    mapped = h > 0
    quad = mapped[:-1, :-1] & mapped[1:, :-1] & mapped[:-1, 1:] & mapped[1:, 1:]
    a, b, c, d = (idx[:-1, :-1][quad], idx[1:, :-1][quad], idx[:-1, 1:][quad],
                  idx[1:, 1:][quad])
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int32)
    verts = np.concatenate([xy.reshape(-1, 2), h.reshape(-1, 1)], 1).astype(np.float32)
    return verts, faces, np.asarray(view.variance).reshape(-1)


def snapshot(
    stages,
    carry,
    record=None,
    candidates=None,
    utility=None,
    *,
    scene: int = 0,
    cycle: int = 0,
    path: np.ndarray | None = None,
    picked: np.ndarray | None = None,
    method: str = "ours",
    mesh_resolution: float = 0.05,
    frontier_share: float = 0.5,
) -> EpisodeSnapshot:
    """A snapshot of `scene` of a batched episode (`nbv.run_episodes`' carry after a cycle).

    **Arguments:** `stages` (`nbv.Stages`: model and spec); `carry` (`nbv.LoopCarry`, batched);
    `record`, `candidates`, `utility` (the cycle's `CycleRecord`, candidates and utility; None
    after the first look); `scene`; `cycle`; `path` `(P, 3)` and `picked` `(P, 8, 3)` so far;
    `method`; `mesh_resolution` (m, the GPIS mesh's grid); `frontier_share` (cells whose
    frontier score is at least this share of the largest are frontier cells).
    """
    import jax
    import jax.numpy as jnp

    from nbv.robot import camera_pose

    spec = stages.spec
    robot = spec.robot
    state = _take(carry.state, scene)
    view = _take(carry.view, scene)
    pose = np.asarray(state.pose, np.float64)
    cam = np.asarray(camera_pose(pose, robot), np.float64)
    grid = spec.grid
    if carry.maps is not None:  # ours: the GPIS map
        m = _take(carry.maps, scene)
        lo = np.asarray(grid.origin, np.float64)
        ext = float(grid.resolution) * np.asarray(grid.shape[::-1], np.float64)
        top = float(np.max(np.asarray(view.height), initial=0.0))
        verts, faces, var = _gpis_mesh(m, [lo[0], lo[1], -0.05],
                                       [lo[0] + ext[0], lo[1] + ext[1], top + 0.15],
                                       mesh_resolution)
    else:
        verts, faces, var = _height_mesh(view)
    colours = ramp(var)
    fr = np.asarray(view.frontier)
    from nbv.grid import cell_centres

    xy = np.asarray(cell_centres(view.grid))
    on = fr >= frontier_share * max(float(fr.max(initial=0.0)), 1e-12)
    on &= fr > 0
    frontier = np.concatenate([xy[on], np.asarray(view.height)[on][:, None]], 1)
    if candidates is not None:
        c = _take(candidates, scene)
        valid = np.asarray(c.valid, bool)
        poses = np.asarray(c.pose, np.float64)[valid]
        cams = np.asarray(jax.vmap(camera_pose, (0, None))(jnp.asarray(poses), robot))
        if utility is not None:
            util = np.asarray(_take(utility, scene).total, np.float64)[valid]
        else:
            util = np.full(len(poses), np.nan)
        nbv = int(np.asarray(record.nbv)[scene]) if record is not None else -1
        chosen = int(np.sum(valid[:nbv])) if nbv >= 0 and valid[nbv] else -1
    else:
        cams, util, chosen = np.zeros((0, 4, 4)), np.zeros(0), -1
    b = state.belief
    ok = np.asarray(b.valid, bool)
    if b.rotation is not None and ok.any():
        belief = _corners(np.asarray(b.position)[ok], np.asarray(b.rotation)[ok],
                          np.asarray(b.extents)[ok])
    else:
        belief = np.zeros((0, 8, 3))
    h, w = robot.image_size
    fov = (2 * float(np.arctan(h / 2 / float(robot.fy))), w / h)
    path = pose[None, :2] if path is None else path
    return EpisodeSnapshot(
        cycle=int(cycle),
        pose=pose,
        camera=cam,
        path=np.concatenate([np.asarray(path)[:, :2], np.zeros((len(path), 1))], 1),
        mesh_vertices=np.asarray(verts, np.float32),
        mesh_faces=np.asarray(faces, np.int32),
        mesh_colours=colours,
        frontier=frontier.astype(np.float32),
        candidates=cams,
        utility=util,
        chosen=chosen,
        belief=belief,
        picked=np.zeros((0, 8, 3)) if picked is None else np.asarray(picked),
        fov=fov,
        bricks_percent=0.0 if record is None else float(np.asarray(record.bricks_percent)[scene]),
        coverage_percent=(0.0 if record is None
                          else float(np.asarray(record.coverage_percent)[scene])),
        method=method,
    )


class EpisodeRecorder:
    """`nbv.run_episodes`' ``on_cycle`` callback: a snapshot of `scene` after the first look
    and after every cycle, kept in `snapshots` and, as it is taken, sent over the operator
    link (`sender`, a `stream.link.FrameSender`: the viewer draws what arrives) or handed to
    a `viewer` in the same process.

    **Arguments:** `stages` (the episode's `nbv.Stages`); `viewer` (an `OperatorViewer` or
    None); `sender` (a `FrameSender` or None); `scene`; `method`; `mesh_resolution`."""

    def __init__(self, stages, viewer=None, *, sender=None, scene: int = 0,
                 method: str = "ours", mesh_resolution: float = 0.05):
        self.stages = stages
        self.viewer = viewer
        self.sender = sender
        self.scene = int(scene)
        self.method = method
        self.mesh_resolution = float(mesh_resolution)
        self.snapshots: list[EpisodeSnapshot] = []
        self._path: list[np.ndarray] = []
        self._picked: list[np.ndarray] = []
        self._previous = None

    def __call__(self, cycle: int, carry, record=None, candidates=None, utility=None) -> None:
        from nbv.sensing import sensor_world

        s = self.scene
        if record is not None and bool(np.asarray(record.picked)[s]) and self._previous is not None:
            brick = int(np.asarray(record.brick)[s])
            sim = _take(self._previous.state.sim, s)
            world = sensor_world(self.stages.model, sim)
            self._picked.append(_corners(np.asarray(world.position)[brick][None],
                                         np.asarray(world.rotation)[brick][None],
                                         np.asarray(world.extents)[brick][None])[0])
        self._path.append(np.asarray(carry.state.pose)[s, :2])
        snap = snapshot(
            self.stages, carry, record, candidates, utility, scene=s, cycle=cycle,
            path=np.stack(self._path),
            picked=np.stack(self._picked) if self._picked else None,
            method=self.method, mesh_resolution=self.mesh_resolution,
        )  # fmt: skip
        self._previous = carry
        self.snapshots.append(snap)
        if self.viewer is not None:
            self.viewer.add_snapshot(snap)
        if self.sender is not None:
            self.sender.send_snapshot(snap)


def draw_snapshot(scene, snap: EpisodeSnapshot) -> None:
    """Draw `snap` on a viser scene under ``/episode`` (replacing what was there)."""
    import trimesh

    scene.remove_by_name("/episode")
    if len(snap.mesh_faces):
        mesh = trimesh.Trimesh(snap.mesh_vertices, snap.mesh_faces, process=False)
        mesh.visual.vertex_colors = np.concatenate(
            [snap.mesh_colours, np.full((len(snap.mesh_colours), 1), 255, np.uint8)], 1)
        scene.add_mesh_trimesh("/episode/map", mesh)
    if len(snap.frontier):
        scene.add_point_cloud("/episode/frontier", snap.frontier, (255, 60, 200),
                              point_size=0.025, point_shape="circle")
    colours = ramp(snap.utility, cmap="plasma")
    fov, aspect = snap.fov
    for k, T in enumerate(snap.candidates):
        chosen = k == snap.chosen
        scene.add_camera_frustum(
            f"/episode/candidates/c{k}", fov=fov, aspect=aspect, scale=0.2 if chosen else 0.08,
            color=(255, 0, 0) if chosen else tuple(int(v) for v in colours[k]),
            wxyz=quat_from_matrix(T[:3, :3]), position=T[:3, 3],
            thickness=0.012 if chosen else 0.005,
        )  # fmt: skip
    x, y, yaw = snap.pose
    scene.add_frame("/episode/robot", axes_length=0.3, axes_radius=0.015,
                    wxyz=(np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)), position=(x, y, 0.0))
    scene.add_cylinder("/episode/robot/base", radius=0.4, height=0.05, color=(120, 120, 120),
                       wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 0.025), opacity=0.6)
    if len(snap.path) > 1:
        seg = np.stack([snap.path[:-1], snap.path[1:]], 1) + np.array([0, 0, 0.01])
        scene.add_line_segments("/episode/path", seg.astype(np.float32), (20, 20, 20),
                                thickness=0.02)
    for i, corners in enumerate(snap.belief):
        centre, wxyz, dims = box_pose(corners)
        scene.add_box(f"/episode/belief/b{i}", color=(30, 144, 255), dimensions=dims,
                      wxyz=wxyz, position=centre, wireframe=True)
    for i, corners in enumerate(snap.picked):
        centre, wxyz, dims = box_pose(corners)
        scene.add_box(f"/episode/picked/p{i}", color=(50, 205, 50), dimensions=dims,
                      wxyz=wxyz, position=centre, opacity=0.3)
