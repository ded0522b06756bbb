"""The operator's viewer: the link's selection messages, box geometry, the receiver over TCP, the
episode snapshots, and the page itself in headless Chromium (what a person would see)."""

from __future__ import annotations

import os
import socket
import time
import zlib
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("viser", reason="the viewer needs the 'viewer' extra (viser)")

from stream import BoxAnnotations, Png16, RawColour, box_corners, encode_frame, pack_message  # noqa: E402
from stream.link import FrameSender, Selection, pack_selection, unpack_selection  # noqa: E402
from stream.reconstruction import reconstruct_world, subsample  # noqa: E402
from stream.viewer import (  # noqa: E402
    EpisodeSnapshot,
    OperatorViewer,
    box_pose,
    pack_snapshot,
    unpack_snapshot,
)
from stream.viewer._viewer import ray_box_hit  # noqa: E402
from stream.viewer.testing import BrowserPage, browser_available  # noqa: E402

IN_CI = os.environ.get("CI", "").lower() == "true"
EVERY = 2
# Where a test run's screenshots go (the README shows them); a temporary folder otherwise.
SHOTS = os.environ.get("APJ_SCREENSHOTS")


def _wait(predicate, timeout=30.0, what="a condition"):
    end = time.perf_counter() + timeout
    while not predicate():
        if time.perf_counter() > end:
            raise TimeoutError(f"{what} did not happen within {timeout} s")
        time.sleep(0.02)


def _rotation(angle, axis):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _corners(centre, half, R):
    return np.asarray(box_corners(jnp.asarray(centre), jnp.asarray(half), jnp.asarray(R)))


# ---------------------------------------------------------------- the link's selection message
def test_selection_round_trip_and_every_corruption_is_refused():
    sel = Selection(12, 3, 2, 0.75, (0.5, -1.25, 2.0), 1_700_000_000_000_000_000)
    data = pack_selection(sel)
    assert unpack_selection(data) == sel
    for i in range(len(data)):  # any flipped byte: the CRC (or the magic, version) refuses it
        bad = bytearray(data)
        bad[i] ^= 0x20
        with pytest.raises(ValueError):
            unpack_selection(bytes(bad))
    with pytest.raises(ValueError, match="bytes"):
        unpack_selection(data[:-1])
    body = b"XXXX" + data[4:-4]
    with pytest.raises(ValueError, match="not a selection"):
        unpack_selection(body + zlib.crc32(body).to_bytes(4, "little"))
    with pytest.raises(ValueError, match="finite"):
        pack_selection(Selection(1, 0, 0, 1.0, (np.nan, 0.0, 0.0), 0))
    with pytest.raises(ValueError, match="16-bit"):
        pack_selection(Selection(1, 70000, 0, 1.0, (0.0, 0.0, 0.0), 0))


# ---------------------------------------------------------------- box geometry
@pytest.mark.parametrize("seed", range(8))
def test_box_pose_gives_back_the_box_corners(seed):
    """Oracle: `stream.box_corners` of the recovered centre, extents and rotation."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    centre, half = rng.normal(size=3), rng.uniform(0.05, 1.0, 3)
    corners = _corners(centre, half, R)
    c, wxyz, dims = box_pose(corners)
    back = _corners(c, dims / 2, Rotation.from_quat(wxyz, scalar_first=True).as_matrix())
    np.testing.assert_allclose(back, corners, atol=1e-5)
    assert wxyz[0] >= 0 and np.isclose(np.linalg.norm(wxyz), 1)
    # a mirrored corner list (left-handed axes) is the same box
    mirrored = corners[[4, 5, 6, 7, 0, 1, 2, 3]]
    c2, w2, d2 = box_pose(mirrored)
    back2 = _corners(c2, d2 / 2, Rotation.from_quat(w2, scalar_first=True).as_matrix())
    np.testing.assert_allclose(np.sort(back2, axis=0), np.sort(corners, axis=0), atol=1e-5)


def test_a_click_ray_selects_the_nearest_box_it_meets():
    R = _rotation(0.7, [0.2, 1.0, 0.3])
    near = _corners([0.0, 0.0, 1.0], [0.1, 0.2, 0.15], R)
    far = _corners([0.0, 0.0, 2.0], [0.3, 0.3, 0.3], np.eye(3))
    boxes = np.stack([far, near])
    assert ray_box_hit(np.zeros(3), np.array([0.0, 0.0, 1.0]), boxes) == 1
    assert ray_box_hit(np.zeros(3), np.array([0.0, 0.0, -1.0]), boxes) == -1  # behind
    assert ray_box_hit(np.array([0.25, 0.25, 0.0]), np.array([0.0, 0.0, 1.0]), boxes) == 0
    assert ray_box_hit(np.array([0.0, 0.0, 2.0]), np.array([1.0, 0.0, 0.0]), boxes) == 0  # inside
    assert ray_box_hit(np.array([5.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), boxes) == -1


def _snapshot(cycle, k):
    """A hand-made snapshot with `k` candidates (a tetrahedron for a map)."""
    cams = np.tile(np.eye(4), (k, 1, 1))
    cams[:, 0, 3] = np.linspace(-1, 1, k)
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    return EpisodeSnapshot(
        cycle=cycle, pose=np.array([0.5 * cycle, -1.0, 0.3]), camera=np.eye(4),
        path=np.array([[0.5 * t, -1.0, 0.0] for t in range(cycle + 1)]),
        mesh_vertices=verts, mesh_faces=np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
        mesh_colours=np.full((4, 3), 120, np.uint8), frontier=np.zeros((2, 3), np.float32),
        candidates=cams, utility=np.arange(k, dtype=float), chosen=k - 1,
        belief=np.zeros((1, 8, 3)) + _corners([0, 0, 0.1], [0.3, 0.1, 0.1], np.eye(3)),
        picked=np.zeros((cycle, 8, 3)) + _corners([1, 1, 0.1], [0.3, 0.1, 0.1], np.eye(3)),
        fov=(1.0, 4 / 3),
    )  # fmt: skip


# ---------------------------------------------------------------- the receiver over TCP
# the camera's pose in the world: turned about the vertical and raised, so that the camera
# frame and the world frame differ (boxes are sent in the camera frame, drawn in the world's)
T_WORLD_CAM = np.eye(4)
T_WORLD_CAM[:3, :3] = _rotation(0.5, [0.0, 1.0, 0.0])
T_WORLD_CAM[:3, 3] = [0.4, -0.2, 1.1]


def _frame_and_boxes(tum_mm):
    """The TUM frame (real RGB-D) posed at `T_WORLD_CAM`, and two camera-frame boxes in front
    of it."""
    import equinox as eqx

    camera = eqx.tree_at(lambda c: c.T_world_depth, tum_mm.camera,
                         jnp.asarray(T_WORLD_CAM, tum_mm.camera.T_world_depth.dtype))
    tum_mm = tum_mm._replace(camera=camera)
    boxes = BoxAnnotations.create(
        np.stack([_corners([0.0, 0.0, 1.0], [0.08, 0.06, 0.05], _rotation(0.4, [0, 0, 1])),
                  _corners([0.35, 0.15, 1.4], [0.1, 0.1, 0.1], np.eye(3))]).astype(np.float32),
        np.array([3, 1], np.uint16), np.array([0.9, 0.6], np.float32), frame="camera",
    )  # fmt: skip
    return tum_mm, boxes


def _message(frame, boxes, seq):
    return encode_frame(frame.camera, frame.depth, frame.colour, depth_codec=Png16(1),
                        colour_codec=RawColour(), seq=seq, capture_ns=time.time_ns(),
                        boxes=boxes)


def _expected_points(frame):
    cloud = subsample(reconstruct_world(frame.camera, jnp.asarray(frame.depth),
                                        jnp.asarray(frame.colour)), every=EVERY)
    return np.asarray(cloud.points)[np.asarray(cloud.valid)]


@pytest.fixture(scope="module")
def link(tum_mm):
    """A viewer with its receiver, and a sender connected to it."""
    viewer = OperatorViewer(port=0, stream_port=0, every=EVERY)
    sender = FrameSender("127.0.0.1", viewer.stream_port)
    yield viewer, sender
    sender.close()
    viewer.stop()


def test_the_receiver_draws_what_arrives_and_selections_go_back(link, tum_mm):
    viewer, sender = link
    frame, boxes = _frame_and_boxes(tum_mm)
    before = viewer.receiver.received
    sender.send(_message(frame, boxes, 5))
    _wait(lambda: viewer.receiver.received > before, what="the frame's drawing")
    assert viewer.shown_seqs[-1] == 5
    np.testing.assert_allclose(viewer._cloud.points, _expected_points(frame), atol=1e-6)
    sel = viewer.select(1)
    _wait(lambda: bool(sender._selections), what="the selection's arrival")
    (got,) = sender.selections()
    assert (got.seq, got.box, got.class_id) == (5, 1, 1)
    assert got.score == pytest.approx(0.6)
    centre = T_WORLD_CAM[:3, :3] @ [0.35, 0.15, 1.4] + T_WORLD_CAM[:3, 3]  # in the world
    np.testing.assert_allclose(got.centre, centre, atol=1e-5)
    assert got == sel and viewer.select(7) is None  # no such box: nothing sent


def test_bad_messages_are_reported_and_the_receiver_goes_on(link, tum_mm, caplog):
    import logging

    caplog.set_level(logging.WARNING, logger="stream.viewer")
    viewer, sender = link
    frame, boxes = _frame_and_boxes(tum_mm)
    data = bytearray(pack_message(_message(frame, boxes, 6)))
    data[500] ^= 0xFF
    errors, received = len(viewer.errors), viewer.receiver.received
    sender.send(None, raw=bytes(data))  # corrupt
    sender.send(None, raw=bytes(data[:300]))  # truncated inside its packet
    sender.send(_message(frame, boxes, 7))
    _wait(lambda: viewer.receiver.received > received, what="the next good frame")
    assert viewer.shown_seqs[-1] == 7
    new = viewer.errors[errors:]
    assert len(new) == 2 and "CRC" in new[0] and "truncated" in new[1], new
    logged = [r.getMessage() for r in caplog.records if r.name == "stream.viewer"]
    wanted = [f"stream error: {e}" for e in new]
    assert [m for m in logged if "CRC" in m or "truncated" in m] == wanted


def test_a_sender_that_drops_mid_message_is_reported_and_the_next_is_accepted(link, tum_mm):
    viewer, _ = link
    frame, boxes = _frame_and_boxes(tum_mm)
    errors = len(viewer.errors)
    data = pack_message(_message(frame, boxes, 8))
    # another sender, while the fixture's is connected: it waits for the first to finish,
    # so drop the fixture's sender's turn by using a fresh viewer port with a raw socket
    raw = socket.create_connection(("127.0.0.1", viewer.stream_port))
    raw.sendall(len(data).to_bytes(4, "little") + data[:1000])
    raw.close()
    assert viewer.errors[errors:] == []  # not served yet: one sender at a time
    link[1].close()  # the fixture's sender leaves; the dropped one is served and reported
    _wait(lambda: len(viewer.errors) > errors, what="the report of the drop")
    assert "connection lost" in viewer.errors[-1] and "closed" in viewer.errors[-1]
    with FrameSender("127.0.0.1", viewer.stream_port) as again:
        received = viewer.receiver.received
        again.send(_message(frame, boxes, 9))
        _wait(lambda: viewer.receiver.received > received, what="a reconnected sender's frame")
    assert viewer.shown_seqs[-1] == 9


def _assert_same_snapshot(a, b):
    for field in a.__dataclass_fields__:
        x, y = getattr(a, field), getattr(b, field)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=field)
        else:
            assert x == y, field


def test_episode_snapshots_round_trip_and_corruption_is_refused():
    snap = _snapshot(2, 5)
    data = pack_snapshot(snap)
    _assert_same_snapshot(unpack_snapshot(data), snap)
    rng = np.random.default_rng(0)
    for i in rng.choice(len(data), 40, replace=False):
        bad = bytearray(data)
        bad[i] ^= 0x01
        with pytest.raises(ValueError):
            unpack_snapshot(bytes(bad))
    with pytest.raises(ValueError):
        unpack_snapshot(data[:-7])
    import dataclasses

    wrong = dataclasses.replace(snap, utility=np.zeros(4))  # 5 candidates, 4 utilities
    with pytest.raises(ValueError, match="inconsistent"):
        unpack_snapshot(pack_snapshot(wrong))


def test_snapshots_sent_on_the_link_join_the_replay(link):
    viewer, _ = link
    viewer.clear_snapshots()
    link[1].close()  # the receiver serves one sender at a time
    got = viewer.receiver.snapshots
    with FrameSender("127.0.0.1", viewer.stream_port) as sender:
        for t in range(3):
            sender.send_snapshot(_snapshot(t, 3 + t))
        _wait(lambda: viewer.receiver.snapshots == got + 3, what="three snapshots")
    assert [s.cycle for s in viewer.snapshots] == [0, 1, 2]
    _assert_same_snapshot(viewer.snapshots[1], _snapshot(1, 4))
    assert viewer._shown_snapshot == 2  # follow live


def test_show_frame_refuses_what_it_cannot_draw():
    viewer = OperatorViewer(port=0, stream_port=None)
    try:
        with pytest.raises(ValueError, match="finite"):
            viewer.show_frame(0, np.array([[0.0, np.nan, 1.0]]))
        with pytest.raises(ValueError, match="colours"):
            viewer.show_frame(0, np.zeros((3, 3)), np.zeros((2, 3), np.uint8))
        camera_boxes = BoxAnnotations.create(_corners([0, 0, 1], [0.1] * 3, np.eye(3))[None],
                                             frame="camera")
        with pytest.raises(ValueError, match="T_world_camera"):
            viewer.show_frame(0, np.zeros((3, 3)), None, camera_boxes)
    finally:
        viewer.stop()
    with pytest.raises(ValueError, match="every"):
        OperatorViewer(port=0, stream_port=None, every=0)


# ---------------------------------------------------------------- in a real browser
@pytest.fixture(scope="module")
def page_link(tum_mm):
    ok, why = browser_available()
    if not ok:
        if IN_CI:
            pytest.fail(f"CI must run the browser tests: {why}")
        pytest.skip(why)
    viewer = OperatorViewer(port=0, stream_port=0, every=EVERY)
    sender = FrameSender("127.0.0.1", viewer.stream_port)
    page = BrowserPage(viewer.url, size=(960, 640))
    yield viewer, sender, page
    page.close()
    sender.close()
    viewer.stop()


def _shot(page, tmp_path, name):
    folder = Path(SHOTS) if SHOTS else tmp_path
    folder.mkdir(parents=True, exist_ok=True)
    return page.screenshot(folder / f"{name}.png")


def _status_shows(page, seq):
    return lambda: f"frame {seq}," in page.text()


def test_the_page_shows_the_points_and_boxes_that_were_sent(page_link, tum_mm, tmp_path):
    viewer, sender, page = page_link
    frame, boxes = _frame_and_boxes(tum_mm)
    sender.send(_message(frame, boxes, 0))
    page.wait(_status_shows(page, 0), 60, "frame 0")
    nodes = page.nodes()
    assert nodes["/frame/cloud"]["points"] == len(_expected_points(frame))
    assert nodes["/frame/boxes"]["segments"] == 12 * boxes.count
    assert nodes["/frame/boxes"]["visible"]
    time.sleep(0.5)  # the camera's move to the robot's viewpoint
    image = _shot(page, tmp_path, "viewer_frame")
    # not blank: much of the window is the cloud, not the white background
    assert (image.std(axis=2) + (255 - image.mean(axis=2)) > 40).mean() > 0.1
    # each box is drawn where it projects with the page's camera: the same frame without its
    # boxes differs there (the page's line shading changes their colours, so the colours
    # themselves are not compared), on most of the midpoints of each box's 12 edges, and
    # nowhere else much
    sender.send(_message(frame, None, 100))
    page.wait(_status_shows(page, 100), 60, "frame 100 (no boxes)")
    time.sleep(0.3)
    bare = page.screenshot().astype(float)
    changed = np.abs(image.astype(float) - bare).sum(axis=2) > 60
    from stream.annotations import BOX_EDGES

    near = np.zeros_like(changed)
    world = boxes.corners @ T_WORLD_CAM[:3, :3].T + T_WORLD_CAM[:3, 3]
    for b in range(boxes.count):
        px = page.project_points(world[b][BOX_EDGES].mean(axis=1))
        hits = 0
        for x, y, _ in px:
            x, y = int(round(x)), int(round(y))
            hits += bool(changed[max(y - 2, 0) : y + 3, max(x - 2, 0) : x + 3].any())
        assert hits >= 9, (b, hits)
        corners = page.project_points(world[b])
        lo, hi = np.floor(corners[:, :2].min(0)).astype(int), np.ceil(corners[:, :2].max(0))
        near[max(lo[1] - 4, 0) : int(hi[1]) + 5, max(lo[0] - 4, 0) : int(hi[0]) + 5] = True
    assert changed[~near].mean() < 0.002  # the rest of the page is the same


def test_a_click_on_a_box_reaches_the_robot_side(page_link, tum_mm, tmp_path):
    viewer, sender, page = page_link
    frame, boxes = _frame_and_boxes(tum_mm)
    sender.send(_message(frame, boxes, 1))
    page.wait(_status_shows(page, 1), 60, "frame 1")
    sender.selections()
    centre = T_WORLD_CAM[:3, :3] @ box_pose(boxes.corners[0])[0] + T_WORLD_CAM[:3, 3]
    (x, y, _), = page.project_points(centre[None])
    page.click(x, y)
    _wait(lambda: bool(sender._selections), 30, "the selection at the robot's side")
    (sel,) = sender.selections()
    assert (sel.seq, sel.box, sel.class_id) == (1, 0, 3)
    np.testing.assert_allclose(sel.centre, centre, atol=1e-5)
    page.wait(lambda: "Selected: box 0 of frame 1" in page.text(), 30, "the selection's name")
    _shot(page, tmp_path, "viewer_selected")


def test_a_corrupt_message_is_shown_in_the_page_and_the_viewer_goes_on(page_link, tum_mm):
    viewer, sender, page = page_link
    frame, boxes = _frame_and_boxes(tum_mm)
    data = bytearray(pack_message(_message(frame, boxes, 2)))
    data[-10] ^= 0x55
    sender.send(None, raw=bytes(data))
    page.wait(lambda: "Stream error" in page.text() and "CRC" in page.text(), 30, "the error")
    sender.send(_message(frame, None, 3))
    page.wait(_status_shows(page, 3), 60, "frame 3 after the error")
    page.wait(lambda: not page.nodes()["/frame/boxes"]["visible"], 30, "no boxes in frame 3")


def test_a_page_that_reconnects_gets_the_current_scene(page_link, tum_mm):
    viewer, sender, page = page_link
    frame, boxes = _frame_and_boxes(tum_mm)
    sender.send(_message(frame, boxes, 4))
    page.wait(_status_shows(page, 4), 60, "frame 4")
    page.driver.get("about:blank")
    page.open()
    page.wait(_status_shows(page, 4), 60, "frame 4 after reconnecting")
    page.wait(lambda: page.nodes().get("/frame/cloud", {}).get("points"), 30, "the cloud")
    assert page.nodes()["/frame/cloud"]["points"] == len(_expected_points(frame))
    assert page.nodes()["/frame/boxes"]["segments"] == 12 * boxes.count


def _candidates_in_page(page):
    return sum(1 for n in page.nodes() if n.startswith("/episode/candidates/c"))


def test_an_episode_replays_with_the_cycle_slider(page_link, tmp_path):
    viewer, sender, page = page_link
    viewer.clear_snapshots()
    for t, k in enumerate((3, 5, 8)):  # over the link, as `EpisodeRecorder(sender=...)` sends
        sender.send_snapshot(_snapshot(t, k))
    page.wait(lambda: _candidates_in_page(page) == 8, 30, "the live snapshot's 8 candidates")
    nodes = page.nodes()
    assert nodes["/episode/map"]["vertices"] >= 4 and len(
        [n for n in nodes if n.startswith("/episode/picked/p")]) == 2
    # the operator drags the slider back: the page's own slider, by keyboard
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    thumb = page.driver.find_element(By.CSS_SELECTOR, "[role=slider]")
    thumb.send_keys(Keys.HOME)
    page.wait(lambda: _candidates_in_page(page) == 3, 30, "cycle 0's 3 candidates")
    assert viewer._shown_snapshot == 0
    thumb.send_keys(Keys.ARROW_RIGHT)
    page.wait(lambda: _candidates_in_page(page) == 5, 30, "cycle 1's 5 candidates")
    _shot(page, tmp_path, "viewer_episode")


def test_the_command_line_serves_and_refuses_bad_options(capsys):
    from stream.viewer._demo import main

    assert main(["--demo", "none", "--duration", "0.2", "--port", "0", "--stream-port", "0"]) == 0
    out = capsys.readouterr().out
    assert "viewer: http://127.0.0.1:" in out and "frame messages on 127.0.0.1:" in out
    for bad in (["--fps", "0"], ["--every", "0"], ["--demo", "nope"]):
        with pytest.raises(SystemExit) as err:
            main(bad)
        assert err.value.code == 2
