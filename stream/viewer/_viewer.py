"""The operator's viewer: a viser server drawing what arrives on the stream, and the receiver."""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from optional_extras import require
from stream.annotations import BOX_EDGES, BoxAnnotations
from stream.codecs import CodecError
from stream.link import Selection, pack_selection, recv_packet, send_packet
from stream.message import FrameMessage, MessageError, decode_frame, unpack_message
from stream.viewer._episode import _MAGIC as SNAPSHOT_MAGIC
from stream.viewer._episode import unpack_snapshot
from stream.viewer._scene import box_pose, class_colour, to_world_corners

__all__ = ["OperatorViewer", "StreamReceiver"]

log = logging.getLogger("stream.viewer")

_MONO = (90, 160, 230)  # a mono-coloured cloud's colour (MC-PC)
_SELECTED = (255, 0, 255)  # a selected box: magenta, unlike the class colours


def _edges(corners: np.ndarray, colours) -> tuple[np.ndarray, np.ndarray]:
    """The 12 edges of each box as line segments `(12 B, 2, 3)` and their colours."""
    edges = np.asarray(BOX_EDGES)
    segs = np.asarray(corners, np.float32)[:, edges].reshape(-1, 2, 3)
    cols = np.repeat(np.asarray(colours, np.uint8)[:, None, None, :], len(edges), 1)
    return segs, np.broadcast_to(cols, (len(corners), len(edges), 2, 3)).reshape(-1, 2, 3).copy()


def ray_box_hit(origin: np.ndarray, direction: np.ndarray, corners: np.ndarray) -> int:
    """The index of the first box (`corners` `(B, 8, 3)`, `stream.box_corners` order) the ray
    ``origin + t direction``, ``t >= 0``, meets (slab test in each box's frame), -1 none."""
    best, best_t = -1, np.inf
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    for i, c in enumerate(np.asarray(corners, np.float64)):
        centre, wxyz, dims = box_pose(c)
        from scipy.spatial.transform import Rotation

        R = Rotation.from_quat(wxyz, scalar_first=True).as_matrix()
        o = R.T @ (np.asarray(origin, np.float64) - centre)
        v = R.T @ d
        half = dims / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / v, (half - o) / v
        lo = np.where(v == 0, np.where(np.abs(o) <= half, -np.inf, np.inf), np.minimum(t1, t2))
        hi = np.where(v == 0, np.where(np.abs(o) <= half, np.inf, -np.inf), np.maximum(t1, t2))
        t_in, t_out = lo.max(), hi.min()
        if t_out >= max(t_in, 0.0) and max(t_in, 0.0) < best_t:
            best, best_t = i, max(t_in, 0.0)
    return best


class OperatorViewer:
    """The remote operator's view (thesis Chapter 6) in a browser, on viser.

    What it draws arrives on the stream (frames, and NBV episode snapshots) (`StreamReceiver`,
    started with `stream_port`): each frame's reconstructed cloud and System 2's boxes from the
    frame's annotations, under ``/frame`` (each frame replaces the last in one update,
    `show_frame`); until `set_view` is called the page starts at the first frame's camera
    (`view_from_camera`). Clicking a box selects it (the click's ray against the boxes,
    `ray_box_hit`): it turns magenta, the panel names it, and a `Selection` goes back to the robot's
    side over the same connection (`stream.link.FrameSender.selections`) and to every `on_select`
    callback. NBV episode snapshots (`add_snapshot`, `stream.viewer.EpisodeSnapshot`) draw under
    ``/episode`` with a cycle slider; with "follow live" on, each new snapshot is shown as it
    arrives. A client that connects later, or reconnects, gets the current scene (viser keeps it).
    Bad messages are reported in the page's panel, as a notification and in the log
    (`report_error`); the viewer keeps running.

    **Arguments:** `host`, `port` (the page; 0: a free port); `stream_port` (the stream
    receiver's port on `host`; 0: a free one; None: no receiver, draw with `show_frame`);
    `every` (the receiver's subsampling step, `stream.subsample`: 2 is 50 % of the points);
    `point_size` (m); `precision` (``"float32"`` or ``"float16"``: the positions sent to the
    page; float16 halves the bytes, but the page (software WebGL, `benchmarks/viewer.py`'s
    machine) applied a 96k-point update in 350 ms median against 270 ms for float32).
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        stream_port: int | None = 0,
        every: int = 1,
        point_size: float = 0.006,
        precision: str = "float32",
    ):
        viser = require("viser")
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        if precision not in ("float16", "float32"):
            raise ValueError(f"precision must be 'float16' or 'float32', got {precision!r}")
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host = host
        self.point_size = float(point_size)
        self.precision = precision
        self._lock = threading.RLock()
        self._cloud = None
        self._cloud_mono = False
        self._view_set = False
        self._lines = None
        self._corners: np.ndarray | None = None
        self._colours: list = []
        self._box_info: dict[int, tuple[int, int, int, float, np.ndarray]] = {}
        self._selected: int | None = None
        self._callbacks: list[Callable[[Selection], None]] = []
        self._snapshots: list = []
        self._shown_snapshot: int | None = None
        self.errors: list[str] = []
        self.frames_shown = 0
        self.shown_seqs: list[int] = []
        self.selections: list[Selection] = []

        gui = self.server.gui
        self._status = gui.add_markdown("**Stream:** waiting for frames")
        self._error_md = gui.add_markdown("")
        self._selected_md = gui.add_markdown("**Selected:** none (click a box)")
        with gui.add_folder("Episode"):
            self._episode_md = gui.add_markdown("no episode")
            self._slider = gui.add_slider("cycle", min=0, max=1, step=1, initial_value=0,
                                          disabled=True)
            self._follow = gui.add_checkbox("follow live", initial_value=True)
        self._slider.on_update(lambda _: self._on_slider())
        self.server.scene.on_click()(self._scene_clicked)
        self.receiver = (
            None if stream_port is None else StreamReceiver(self, host, stream_port, every)
        )

    # ------------------------------------------------------------------ addresses
    @property
    def port(self) -> int:
        """The page's port."""
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        """The page's address."""
        return f"http://{self.host}:{self.port}"

    @property
    def stream_port(self) -> int | None:
        """The stream receiver's port (None without a receiver)."""
        return None if self.receiver is None else self.receiver.port

    # ------------------------------------------------------------------ the view
    def set_view(self, position, look_at, up=None) -> None:
        """Point every page's camera (and a page that connects later) from `position` at
        `look_at` (world frame, metres), with `up` the world direction drawn upwards (and
        orbited about; None: keep the scene's, +z by default)."""
        position = tuple(float(v) for v in np.asarray(position, np.float64).reshape(3))
        look_at = tuple(float(v) for v in np.asarray(look_at, np.float64).reshape(3))
        if up is not None:
            up = np.asarray(up, np.float64).reshape(3)
            self.server.scene.set_up_direction(tuple(float(v) for v in up / np.linalg.norm(up)))
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = look_at
        for client in self.server.get_clients().values():
            client.camera.position = position
            client.camera.look_at = look_at
        self._view_set = True

    def view_from_camera(self, T_world_camera, distance: float = 1.5) -> None:
        """`set_view` from a camera's pose (OpenCV axes: z forward, y down): the page looks
        along its optical axis at `distance` m ahead, from 0.3 m behind it, its -y up."""
        T = np.asarray(T_world_camera, np.float64)
        self.set_view(T[:3, 3] - 0.3 * T[:3, 2], T[:3, 3] + distance * T[:3, 2], -T[:3, 1])

    # ------------------------------------------------------------------ frames
    def show_frame(
        self,
        seq: int,
        points: np.ndarray,
        colours: np.ndarray | None = None,
        boxes: BoxAnnotations | None = None,
        T_world_camera: np.ndarray | None = None,
    ) -> None:
        """Draw one frame: `points` `(N, 3)` (world frame, metres), `colours` `(N, 3)` uint8
        (None: mono-coloured), `boxes` (their corners in the world frame, or in the camera's
        with ``boxes.frame == "camera"``, mapped by `T_world_camera`).

        The frame replaces the last one in one update: the cloud node ``/frame/cloud`` and the
        box nodes ``/frame/boxes/b<i>`` are updated in place (a pool: a box node is added only
        when a frame has more boxes than any before, hidden when it has fewer, and only changed
        properties are sent; new scene nodes cost the page far more than new data), and the
        panel's status line names the frame (``frame <seq>``)."""
        points = np.asarray(points, np.float32).reshape(-1, 3)
        if not np.all(np.isfinite(points)):
            raise ValueError("show_frame needs finite points (drop the invalid ones first)")
        if colours is not None:
            colours = np.asarray(colours, np.uint8).reshape(-1, 3)
            if len(colours) != len(points):
                raise ValueError(f"{len(colours)} colours for {len(points)} points")
        poses, corners = [], None
        if boxes is not None and boxes.count:
            corners = np.asarray(boxes.corners, np.float64)
            if boxes.frame == "camera":
                if T_world_camera is None:
                    raise ValueError("camera-frame boxes need T_world_camera")
                corners = to_world_corners(corners, T_world_camera)
            poses = [box_pose(c) for c in corners]
        scene = self.server.scene
        with self._lock, self.server.atomic():
            mono = colours is None
            if self._cloud is None or self._cloud_mono != mono:
                if self._cloud is not None:
                    self._cloud.remove()
                self._cloud = scene.add_point_cloud(
                    "/frame/cloud", points, _MONO if mono else colours,
                    point_size=self.point_size, precision=self.precision, point_shape="square",
                )  # fmt: skip
                self._cloud_mono = mono
            else:
                self._cloud.points = points
                if not mono:
                    self._cloud.colors = colours
            # all boxes as one line-segments node, updated in place: a mesh per box would
            # cost the page a lit, transparent material (seconds of shader compilation in
            # software WebGL, and a fraction of its frame rate)
            if poses:
                colours_ = [class_colour(int(c)) for c in boxes.class_id]
                if self._selected is not None and self._selected < len(poses):
                    colours_[self._selected] = _SELECTED
                segs, cols = _edges(corners, colours_)
            else:
                segs, cols = np.zeros((1, 2, 3), np.float32), np.zeros((1, 2, 3), np.uint8)
            if self._lines is None:
                self._lines = scene.add_line_segments("/frame/boxes", segs, cols,
                                                      thickness=4.0, thickness_units="screen")
            else:
                self._lines.points, self._lines.colors = segs, cols
            self._lines.visible = bool(poses)
            self._corners = corners if poses else None
            self._colours = colours_ if poses else []
            self._box_info = {
                i: (int(seq), i, int(boxes.class_id[i]), float(boxes.score[i]), centre)
                for i, (centre, _, _) in enumerate(poses)
            }
            self._selected = None
            self.frames_shown += 1
            self.shown_seqs.append(int(seq))
            self._status.content = (f"**Stream:** frame {int(seq)}, {len(points)} points, "
                                    f"{len(poses)} boxes")

    def _scene_clicked(self, event) -> None:
        with self._lock:
            corners = self._corners
        if corners is None:
            return
        hit = ray_box_hit(np.asarray(event.ray_origin), np.asarray(event.ray_direction), corners)
        if hit >= 0:
            self.select(hit)

    def select(self, index: int) -> Selection | None:
        """Select box `index` of the frame shown (what a click on it does): it turns magenta, the
        panel names it, and the `Selection` goes to the robot's side and the callbacks. None
        if the frame has no such box."""
        with self._lock:
            info = self._box_info.get(int(index))
            if info is None:
                return None
            seq, box, class_id, score, centre = info
            self._selected = box
            colours = list(self._colours)
            colours[box] = _SELECTED
            self._lines.colors = _edges(self._corners, colours)[1]
            # as the link carries it (float32), so both ends hold the same selection
            sel = Selection(seq, box, class_id, float(np.float32(score)),
                            tuple(float(c) for c in np.float32(centre)), time.time_ns())
            self.selections.append(sel)
            self._selected_md.content = (
                f"**Selected:** box {box} of frame {seq} (class {class_id}, score {score:.2f}) "
                f"at ({centre[0]:.2f}, {centre[1]:.2f}, {centre[2]:.2f}) m"
            )
            callbacks = list(self._callbacks)
        if self.receiver is not None:
            self.receiver.send_selection(sel)
        for cb in callbacks:
            cb(sel)
        return sel

    def on_select(self, callback: Callable[[Selection], None]) -> Callable:
        """Call `callback(selection)` whenever the operator clicks a box; returns it (usable
        as a decorator)."""
        with self._lock:
            self._callbacks.append(callback)
        return callback

    def report_error(self, text: str) -> None:
        """Show a stream error in the page (panel and notification) and the log."""
        log.warning("stream error: %s", text)
        with self._lock:
            self.errors.append(text)
            self._error_md.content = f"**Stream error** ({len(self.errors)}): {text}"
        for client in self.server.get_clients().values():
            client.add_notification("Stream error", text, auto_close_seconds=10.0,
                                    color="red")

    # ------------------------------------------------------------------ episodes
    def add_snapshot(self, snapshot) -> int:
        """Append an episode snapshot (`stream.viewer.EpisodeSnapshot`) to the replay; shown
        at once with "follow live" on. Returns its index on the slider."""
        with self._lock:
            self._snapshots.append(snapshot)
            n = len(self._snapshots)
            self._slider.max = max(n - 1, 1)
            self._slider.disabled = n < 2
            follow = self._follow.value or self._shown_snapshot is None
        if follow:
            self.show_snapshot(n - 1)
        return n - 1

    def clear_snapshots(self) -> None:
        """Forget the replay and remove the episode from the scene."""
        with self._lock:
            self._snapshots = []
            self._shown_snapshot = None
            self.server.scene.remove_by_name("/episode")
            self._episode_md.content = "no episode"

    @property
    def snapshots(self) -> list:
        """The replay's snapshots, in order."""
        return list(self._snapshots)

    def _on_slider(self) -> None:
        index = int(self._slider.value)
        if index != self._shown_snapshot and 0 <= index < len(self._snapshots):
            self.show_snapshot(index)

    def show_snapshot(self, index: int) -> None:
        """Draw the replay's snapshot `index` under ``/episode`` and move the slider there."""
        from stream.viewer._episode import draw_snapshot

        with self._lock:
            snap = self._snapshots[index]
            with self.server.atomic():
                draw_snapshot(self.server.scene, snap)
            self._shown_snapshot = index
            if int(self._slider.value) != index:
                self._slider.value = index
            self._episode_md.content = snap.caption()

    # ------------------------------------------------------------------ lifetime
    def stop(self) -> None:
        """Stop the receiver and the page's server."""
        if self.receiver is not None:
            self.receiver.stop()
        self.server.stop()

    def __enter__(self) -> OperatorViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class StreamReceiver:
    """The operator's end of the link: a thread that accepts one sender at a time on
    ``host:port``, reads its frame messages (`stream.link.recv_packet`), checks and decodes
    them (`unpack_message`, `decode_frame`), rebuilds the cloud in the world frame
    (`stream.reconstruct_world`, then `stream.subsample` with `every`) and draws it with the
    boxes of the frame's annotations (`OperatorViewer.show_frame`). A message that does not
    parse or decode is reported (`OperatorViewer.report_error`) and skipped; a sender that
    drops mid-message is reported and the next one is accepted. NBV episode snapshots
    (`stream.viewer.pack_snapshot`) join the viewer's replay (`OperatorViewer.add_snapshot`).
    Selections go back on the current connection (`send_selection`). `received` counts frames
    drawn, `snapshots` the snapshots; `send_ns` maps
    each drawn frame's sequence number to its send time (ns)."""

    def __init__(self, viewer: OperatorViewer, host: str, port: int, every: int):
        self.viewer = viewer
        self.every = int(every)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, int(port)))
        self._sock.listen(4)
        self.port = int(self._sock.getsockname()[1])
        self._conn: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._rebuild: dict[tuple, Callable] = {}
        self.received = 0
        self.snapshots = 0
        self.packets = 0
        self.send_ns: dict[int, int] = {}
        self.drawn_ns: dict[int, int] = {}
        self._thread = threading.Thread(target=self._run, name="stream-receiver", daemon=True)
        self._thread.start()

    def _cloud(self, decoded):
        import jax

        from stream.reconstruction import reconstruct_world, subsample

        # the entry point, not inside a jit of ours: it checks the (already unpacked and
        # checked) calibration eagerly and runs its program without traced checks
        cloud = reconstruct_world(decoded.camera, decoded.depth, decoded.colour)
        fn = self._rebuild.get(decoded.camera.depth_shape)
        if fn is None:
            fn = self._rebuild[decoded.camera.depth_shape] = jax.jit(
                lambda c, every=self.every: subsample(c, every=every))
        cloud = jax.device_get(fn(cloud))
        ok = np.asarray(cloud.valid)
        colours = None if decoded.colour is None else np.asarray(cloud.colours)[ok]
        return np.asarray(cloud.points, np.float32)[ok], colours

    def _handle(self, message: FrameMessage) -> None:
        decoded = decode_frame(message)
        points, colours = self._cloud(decoded)
        if not self.viewer._view_set:  # the operator starts at the robot's viewpoint
            self.viewer.view_from_camera(np.asarray(decoded.camera.T_world_depth))
        self.viewer.show_frame(message.seq, points, colours, decoded.boxes,
                               np.asarray(decoded.camera.T_world_depth))
        self.received += 1
        self.send_ns[message.seq] = message.send_ns
        self.drawn_ns[message.seq] = time.time_ns()

    def _serve(self, conn: socket.socket) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([conn], [], [], 0.2)
            if not ready:
                continue
            try:
                data = recv_packet(conn, time.perf_counter() + 30.0)
            except (OSError, ValueError) as err:
                self.viewer.report_error(f"connection lost: {type(err).__name__}: {err}")
                return
            if data is None:
                return
            self.packets += 1
            try:
                if data[:4] == SNAPSHOT_MAGIC:
                    self.viewer.add_snapshot(unpack_snapshot(data))
                    self.snapshots += 1
                else:
                    self._handle(unpack_message(data))
            except (MessageError, CodecError, ValueError) as err:
                self.viewer.report_error(f"message {self.packets} skipped: {err}")

    def _run(self) -> None:
        self._sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(None)
            with self._send_lock:
                self._conn = conn
            try:
                self._serve(conn)
            finally:
                with self._send_lock:
                    self._conn = None
                conn.close()

    def send_selection(self, sel: Selection) -> bool:
        """Send `sel` to the connected sender; False when none is connected."""
        with self._send_lock:
            if self._conn is None:
                return False
            try:
                send_packet(self._conn, pack_selection(sel))
            except OSError as err:
                log.warning("selection not sent: %s", err)
                return False
        return True

    def stop(self) -> None:
        """Stop accepting and close the listening socket (the thread ends within 0.2 s)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()
