"""Bad input to `stream`: every case gets an error naming the problem or a flagged result, the
same error eagerly and inside the package's own jitted entry points (the message first)."""

from __future__ import annotations

import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stream
from stream import (
    BoxAnnotations,
    CodecError,
    JpegColour,
    MessageError,
    Png16,
    RGBDCamera,
    Rvl,
    SplitJpeg,
    box_corners,
    boxes_from_labels,
    depth_error,
    depth_from_units,
    depth_to_points,
    encode_frame,
    every_for_share,
    fuse_clouds,
    intrinsics_from_fov,
    load_organised_pcd,
    load_tum_frame,
    pack_message,
    points_in_box,
    project_points,
    psnr,
    reconstruct,
    register_colour,
    rescale_depth,
    run_loopback,
    subsample,
    to_world,
    unpack_message,
)
from stream.link import Selection, pack_selection, unpack_selection

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
CAM = stream.primesense_camera(1000.0)
DEPTH = np.full((480, 640), 1000, np.uint16)
COLOUR = np.zeros((480, 640, 3), np.uint8)


def _k(fx=500.0, fy=500.0):
    k = K.copy()
    k[0, 0], k[1, 1] = fx, fy
    return jnp.asarray(k)


def _scaled(s):
    return jnp.diag(jnp.asarray([s, s, s, 1.0]))


def _cloud():
    return reconstruct(CAM, jnp.asarray(DEPTH))


def _pcd(tmp, text: bytes | str, name="bad.pcd") -> Path:
    path = Path(tmp) / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


_HEADER = ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
           "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {kind}\n")

# (id, call, exception, text the message must hold). Calls take the tmp folder.
ERRORS = [
    ("depth_to_points fx = 0", lambda t: depth_to_points(jnp.ones((4, 4)), _k(fx=0.0)),
     ValueError, "fx, fy > 0"),
    ("depth_to_points fx < 0 (a mirror)", lambda t: depth_to_points(jnp.ones((4, 4)), _k(-500.0)),
     ValueError, "fx, fy > 0"),
    ("depth_to_points fy = 0", lambda t: depth_to_points(jnp.ones((4, 4)), _k(fy=0.0)),
     ValueError, "fx, fy > 0"),
    ("depth_to_points K NaN", lambda t: depth_to_points(jnp.ones((4, 4)), jnp.full((3, 3), np.nan)),
     ValueError, "finite"),
    ("depth_to_points K 4 x 4", lambda t: depth_to_points(jnp.ones((4, 4)), jnp.eye(4)),
     ValueError, "shape (3, 3)"),
    ("depth_to_points depth 3-D", lambda t: depth_to_points(jnp.ones((4, 4, 1)), _k()),
     ValueError, "2 dimensions"),
    ("depth_from_units scale 0", lambda t: depth_from_units(jnp.ones((4, 4)), 0.0),
     ValueError, "depth_scale must be finite and > 0"),
    ("depth_from_units scale < 0", lambda t: depth_from_units(jnp.ones((4, 4)), -1.0),
     ValueError, "depth_scale must be finite and > 0"),
    ("depth_from_units scale NaN", lambda t: depth_from_units(jnp.ones((4, 4)), np.nan),
     ValueError, "depth_scale must be finite and > 0"),
    ("to_world scaled pose", lambda t: to_world(_cloud(), _scaled(3.0)),
     ValueError, "not a rigid transform"),
    ("to_world mirrored pose", lambda t: to_world(_cloud(), jnp.diag(jnp.asarray([1.0, 1, -1, 1]))),
     ValueError, "not a rigid transform"),
    ("to_world NaN pose", lambda t: to_world(_cloud(), jnp.full((4, 4), np.nan)),
     ValueError, "not finite"),
    ("to_world 3 x 3 pose", lambda t: to_world(_cloud(), jnp.eye(3)),
     ValueError, "4x4"),
    ("project_points K = 0", lambda t: project_points(jnp.ones((4, 3)), jnp.zeros((3, 3))),
     ValueError, "fx, fy > 0"),
    ("project_points 2-D points", lambda t: project_points(jnp.ones((4, 2)), _k()),
     ValueError, "(..., 3)"),
    ("reconstruct float colour",
     lambda t: reconstruct(CAM, jnp.asarray(DEPTH), jnp.zeros((480, 640, 3))), ValueError, "uint8"),
    ("register_colour grey image", lambda t: register_colour(
        jnp.zeros((4, 3)), jnp.ones(4, bool), jnp.zeros((8, 8), jnp.uint8), _k(), jnp.eye(4)),
     ValueError, "3 dimensions"),
    ("reconstruct wrong depth shape", lambda t: reconstruct(CAM, jnp.ones((10, 10))),
     ValueError, "not the camera's"),
    ("camera fx = 0", lambda t: RGBDCamera.create(np.asarray(_k(fx=0.0)), (480, 640)),
     ValueError, "positive focal lengths"),
    ("camera depth_scale 0", lambda t: RGBDCamera.create(K, (480, 640), depth_scale=0.0),
     ValueError, "depth_scale must be a positive number"),
    ("camera scaled pose",
     lambda t: RGBDCamera.create(K, (480, 640), T_world_depth=np.diag([3.0, 3, 3, 1])),
     ValueError, "orthonormal"),
    ("camera empty image", lambda t: RGBDCamera.create(K, (0, 640)),
     ValueError, "1..65535 pixels"),
    ("field of view 0", lambda t: intrinsics_from_fov((480, 640), (0.0, 40.0)),
     ValueError, "(0, 180) degrees"),
    ("field of view 180", lambda t: intrinsics_from_fov((480, 640), (180.0, 40.0)),
     ValueError, "(0, 180) degrees"),
    ("subsample every 0", lambda t: subsample(_cloud(), every=0),
     ValueError, "positive integer"),
    ("every_for_share NaN", lambda t: every_for_share(float("nan")),
     ValueError, "share must be in (0, 1]"),
    ("fuse_clouds of nothing", lambda t: fuse_clouds(), ValueError, "at least one cloud"),
    ("JPEG depth quality 0", lambda t: SplitJpeg(0).encode(DEPTH), ValueError, "1..100"),
    ("JPEG colour quality 101", lambda t: JpegColour(101).encode(COLOUR), ValueError, "1..100"),
    ("PNG level 10", lambda t: Png16(10).encode(DEPTH), ValueError, "0..9"),
    ("RVL of float depth", lambda t: Rvl().encode(DEPTH.astype(np.float32)),
     ValueError, "uint16"),
    ("RVL payload truncated", lambda t: Rvl().decode(Rvl().encode(DEPTH)[:-5], (480, 640)),
     CodecError, "undecodable RVL"),
    ("colour JPEG garbage", lambda t: JpegColour(80).decode(b"garbage", (480, 640)),
     CodecError, "undecodable colour JPEG"),
    ("encode_frame seq -1", lambda t: encode_frame(CAM, DEPTH, COLOUR, seq=-1),
     ValueError, "seq must fit an unsigned 32-bit"),
    ("encode_frame seq 2^33", lambda t: encode_frame(CAM, DEPTH, COLOUR, seq=2**33),
     ValueError, "seq must fit an unsigned 32-bit"),
    ("encode_frame capture time < 0", lambda t: encode_frame(CAM, DEPTH, COLOUR, capture_ns=-5),
     ValueError, "capture_ns must fit"),
    ("encode_frame metres as depth", lambda t: encode_frame(CAM, DEPTH / 1000.0, COLOUR),
     ValueError, "uint16"),
    ("encode_frame colour of another shape", lambda t: encode_frame(CAM, DEPTH, COLOUR[:10]),
     ValueError, "not the camera's"),
    ("message truncated",
     lambda t: unpack_message(pack_message(encode_frame(CAM, DEPTH, COLOUR))[:-9]),
     MessageError, ""),
    ("message empty", lambda t: unpack_message(b""), MessageError, "truncated"),
    ("message foreign", lambda t: unpack_message(b"x" * 1000), MessageError, "not a frame message"),
    ("box scores NaN",
     lambda t: BoxAnnotations.create(np.zeros((1, 8, 3)), score=np.array([np.nan])),
     ValueError, "scores must be finite"),
    ("box corners NaN", lambda t: BoxAnnotations.create(np.full((1, 8, 3), np.nan)),
     ValueError, "corners must be finite"),
    ("box of 4 corners", lambda t: BoxAnnotations.create(np.zeros((1, 4, 3))),
     ValueError, "(N, 8, 3)"),
    ("box frame unknown", lambda t: BoxAnnotations.create(np.zeros((1, 8, 3)), frame="robot"),
     ValueError, "frame must be one of"),
    ("box_corners negative half", lambda t: box_corners(jnp.zeros(3), -jnp.ones(3), jnp.eye(3)),
     ValueError, "half extents"),
    ("box_corners scaled rotation",
     lambda t: box_corners(jnp.zeros(3), jnp.ones(3), 3 * jnp.eye(3)),
     ValueError, "box rotation is not a rigid transform"),
    ("boxes_from_labels labels short", lambda t: boxes_from_labels(
        np.zeros((10, 3)), np.zeros(9, int), np.ones(10, bool)), ValueError, "one entry a point"),
    ("points_in_box 4 corners", lambda t: points_in_box(np.zeros((3, 3)), np.zeros((4, 3))),
     ValueError, "corners (8, 3)"),
    ("psnr shapes differ", lambda t: psnr(COLOUR, COLOUR[:10]), ValueError, "one shape"),
    ("psnr of floats", lambda t: psnr(COLOUR.astype(float), COLOUR.astype(float) + 300),
     ValueError, "uint8"),
    ("depth_error shapes differ", lambda t: depth_error(CAM, DEPTH, DEPTH[:10]),
     ValueError, "not the camera's"),
    ("TUM frame missing", lambda t: load_tum_frame(Path(t) / "no.png", Path(t) / "no2.png"),
     FileNotFoundError, "not found"),
    ("PCD says 10 points, holds 6", lambda t: load_organised_pcd(_pcd(
        t, _HEADER.format(n=10, kind="ascii") + "0.1 0.2 0.3\n" * 6)),
     ValueError, "the header says 10 points"),
    ("PCD says 6 points, holds 10", lambda t: load_organised_pcd(_pcd(
        t, _HEADER.format(n=6, kind="ascii") + "0.1 0.2 0.3\n" * 10)),
     ValueError, "the header says 6 points"),
    ("PCD binary truncated", lambda t: load_organised_pcd(_pcd(
        t, _HEADER.format(n=10, kind="binary").encode() + b"\0" * 100)),
     ValueError, "truncated binary PCD"),
    ("PCD garbage", lambda t: load_organised_pcd(_pcd(t, b"\x00garbage\xff" * 20)),
     ValueError, "not a PCD file"),
    ("PCD empty", lambda t: load_organised_pcd(_pcd(t, b"")), ValueError, "not a PCD file"),
    ("PCD header without fields", lambda t: load_organised_pcd(_pcd(t, "VERSION .7\nDATA ascii\n")),
     ValueError, "malformed PCD header"),
    ("PCD POINTS against WIDTH x HEIGHT", lambda t: load_organised_pcd(_pcd(
        t, _HEADER.format(n=6, kind="ascii").replace("WIDTH 6", "WIDTH 5") + "0 0 1\n" * 6)),
     ValueError, "inconsistent PCD header"),
    ("PCD of the wrong size", lambda t: load_organised_pcd(_pcd(
        t, _HEADER.format(n=6, kind="ascii") + "0 0 1\n" * 6)),
     ValueError, "not an organised 640x480 cloud"),
    ("rescale to 0 units", lambda t: rescale_depth(stream.RGBDFrame(DEPTH, COLOUR, CAM), 0.0),
     ValueError, "depth_scale must be a positive number"),
    ("loopback of no frames", lambda t: run_loopback([]), ValueError, "at least one frame"),
    ("loopback fps 0", lambda t: run_loopback([stream.RGBDFrame(DEPTH, COLOUR, CAM)], fps=0.0),
     ValueError, "fps > 0"),
    ("selection message garbage", lambda t: unpack_selection(b"abc"), ValueError, "41 bytes"),
    ("selection centre NaN", lambda t: pack_selection(Selection(0, 0, 0, 1.0, (np.nan, 0, 0), 0)),
     ValueError, "finite"),
]


def _tum(tmp, depth_bytes=None, depth=None):
    from PIL import Image

    Image.fromarray(COLOUR).save(Path(tmp) / "c.png")
    Image.fromarray(DEPTH if depth is None else depth).save(Path(tmp) / "d.png")
    if depth_bytes is not None:
        (Path(tmp) / "d.png").write_bytes(depth_bytes(Path(tmp) / "d.png"))
    return load_tum_frame(Path(tmp) / "c.png", Path(tmp) / "d.png")


def _half(path: Path) -> bytes:
    data = path.read_bytes()
    return data[: len(data) // 2]


# found by the fresh probes of issue 27 (.devout/probes27.py): each was silent or obscure
ERRORS += [
    ("metres to units, scale < 0", lambda t: stream.depth_from_metres(np.ones((2, 2)), -1000.0),
     ValueError, "depth_scale must be a finite number > 0"),
    ("metres to units, scale 0", lambda t: stream.depth_from_metres(np.ones((2, 2)), 0.0),
     ValueError, "depth_scale must be a finite number > 0"),
    ("metres to units, scale NaN", lambda t: stream.depth_from_metres(np.ones((2, 2)), np.nan),
     ValueError, "depth_scale must be a finite number > 0"),
    ("box annotations seq -1",
     lambda t: stream.pack_boxes(BoxAnnotations.create(np.zeros((1, 8, 3)), seq=-1)),
     ValueError, "seq must fit an unsigned 32-bit integer"),
    ("box class id 2.7",
     lambda t: BoxAnnotations.create(np.zeros((1, 8, 3)), class_id=np.array([2.7])),
     ValueError, "class ids must be integers"),
    ("points_in_box of a collapsed box",
     lambda t: points_in_box(np.zeros((3, 3)), np.zeros((8, 3))),
     ValueError, "a degenerate box"),
    ("subsample every 2.5", lambda t: subsample(_cloud(), every=2.5),
     ValueError, "every must be a positive integer, got 2.5"),
    ("fuse_clouds of a list", lambda t: fuse_clouds(_cloud(), [1, 2, 3]),
     ValueError, "argument 1 is a list"),
    ("encode_frame colour codec for depth",
     lambda t: encode_frame(CAM, DEPTH, COLOUR, depth_codec=JpegColour(80)),
     ValueError, "depth_codec must be a depth codec"),
    ("selection score NaN",
     lambda t: pack_selection(Selection(0, 0, 0, float("nan"), (0.0, 0.0, 0.0), 0)),
     ValueError, "score must be finite"),
    ("loopback every 0",
     lambda t: run_loopback([stream.RGBDFrame(DEPTH, COLOUR, CAM)], n_frames=1, every=0),
     ValueError, "run_loopback: every must be an integer >= 1"),
    ("TUM frame with a truncated PNG", lambda t: _tum(t, depth_bytes=_half),
     ValueError, "d.png: unreadable image"),
    ("depth_error every 0", lambda t: depth_error(CAM, DEPTH, DEPTH, every=0),
     ValueError, "depth_error: every must be an integer >= 1"),
    ("depth_error threshold < 0", lambda t: depth_error(CAM, DEPTH, DEPTH, threshold_m=-0.01),
     ValueError, "threshold_m must be finite and >= 0"),
    ("psnr of empty images",
     lambda t: psnr(np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0, 3), np.uint8)),
     ValueError, "psnr of empty images"),
    ("camera depth_scale of two numbers",
     lambda t: RGBDCamera.create(K, (480, 640), depth_scale=np.array([1000.0, 2.0])),
     ValueError, "depth_scale must be a positive number"),
    ("codec parameter not a number", lambda t: __import__("stream.loopback").loopback.parse_codec(
        "jpeg:abc", "colour"), ValueError, "must be an integer, got 'abc'"),
    ("register_colour valid of another shape", lambda t: register_colour(
        jnp.ones((4, 3)), jnp.ones(3, bool), jnp.zeros((8, 8, 3), jnp.uint8), _k(), jnp.eye(4)),
     ValueError, "valid must have the points' shape (4,)"),
]


@pytest.mark.parametrize("call, kind, text", [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_bad_input_raises_a_clear_error(call, kind, text, tmp_path):
    with pytest.raises(kind) as err:
        call(tmp_path)
    assert text in str(err.value)
    # the message comes first: not a traceback of a callback
    assert "CpuCallback" not in str(err.value) and "Traceback" not in str(err.value)


def test_there_are_thirty_cases_or_more():
    assert len(ERRORS) >= 30


@pytest.mark.parametrize("bad", ["fx", "pose", "scale", "half"])
def test_inside_a_users_jit_the_message_is_there_too(bad):
    """Jitted again in the user's own program, the check still fires when it runs (JAX then
    wraps the message: `checks.clear_errors` applies at the package's entry points)."""
    if bad == "fx":
        fn, args, text = depth_to_points, (jnp.ones((4, 4)), _k(fx=0.0)), "fx, fy > 0"
    elif bad == "pose":
        fn, args, text = (lambda T: to_world(_cloud(), T)), (_scaled(2.0),), "not a rigid"
    elif bad == "scale":
        fn, args, text = depth_from_units, (jnp.ones((4, 4)), jnp.asarray(0.0)), "depth_scale"
    else:
        fn = jax.vmap(lambda h: box_corners(jnp.zeros(3), h, jnp.eye(3)))
        args, text = (-jnp.ones((2, 3)),), "half extents"
    try:
        jax.block_until_ready(jax.jit(fn)(*args))
    except Exception as err:  # JAX's runtime error around the check's message
        assert text in str(err)
    else:
        pytest.fail("no error")


def test_bad_depths_are_masked_not_passed_on():
    depth = jnp.asarray([[1.0, 0.0], [-2.0, jnp.nan], [jnp.inf, 3.0]])
    points, valid = depth_to_points(depth, _k())
    np.testing.assert_array_equal(np.asarray(valid), [[True, False], [False, False],
                                                      [False, True]])
    assert np.all(np.asarray(points)[~np.asarray(valid)] == 0)
    assert np.all(np.isfinite(np.asarray(points)))
    cloud = reconstruct(CAM, jnp.zeros((480, 640), jnp.uint16))
    assert int(cloud.count) == 0 and not np.asarray(cloud.has_colour).any()


def test_a_corrupt_message_never_parses():
    data = bytearray(pack_message(encode_frame(CAM, DEPTH, COLOUR, depth_codec=Rvl())))
    for i in (0, 5, 100, len(data) // 2, len(data) - 1):
        bad = bytearray(data)
        bad[i] ^= 0x10
        with pytest.raises(MessageError):
            unpack_message(bytes(bad))
    body = bytes(data[:-4])
    assert zlib.crc32(body).to_bytes(4, "little") == bytes(data[-4:])


def test_a_loopback_that_sends_nothing_is_flagged_and_its_command_fails():
    frame = stream.RGBDFrame(DEPTH, COLOUR, CAM)
    stats = run_loopback([frame], n_frames=3, timeout_s=1e-6, drain_s=0.0)
    assert stats.sent == 0 and stats.stopped == "error"
    assert any("no frame was sent" in e for e in stats.errors)
    from stream.loopback import main

    for bad in (["--timeout", "0"], ["--frames", "0"], ["--every", "0"]):
        with pytest.raises(SystemExit) as err:
            main(bad)
        assert err.value.code == 2
