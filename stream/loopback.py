"""A loopback streaming demo: a sender replays RGB-D frames, a receiver rebuilds the clouds.

`run_loopback` starts a receiver thread listening on ``127.0.0.1`` (an ephemeral port; nothing
else is ever bound or contacted) and a sender thread that connects to it, then replays frames at
a set rate: it stamps each frame's capture time, encodes it (`encode_frame`), stamps the send
time and writes the packed message with a 4-byte length prefix. The receiver reads each message,
checks and decodes it (`unpack_message`, `decode_frame`) and reconstructs the coloured cloud
(`reconstruct`, then `subsample` when `every > 1`), waiting for the device to finish. A zero
length ends the stream.

Both ends are bounded: the sender stops after `n_frames` frames or at its deadline (`timeout_s`
after the start), whichever comes first; the receiver has `drain_s` more to finish the frames in
flight. Every socket operation times out at its end's deadline, so neither end can wait for
ever, and the threads are joined with a timeout: a run takes at most about
``timeout_s + drain_s`` seconds. The reconstruction is compiled before the clock starts.

**Measured, per received frame** (`LoopbackStats`): end-to-end latency from capture to the
reconstructed cloud, and its parts: encoding (sender), transit (send stamp to the last byte
received, which includes waiting in the socket buffers when the receiver falls behind),
decoding, reconstruction; and the achieved frame rate, frames received over the time from the
first capture to the last reconstruction. Both threads share one Python process (and its GIL)
and the machine's cores, as two nodes on one host would share the cores.

    python -m stream --frames 90 --fps 30 --depth jpeg-split:80 --colour jpeg:80
"""

from __future__ import annotations

import argparse
import dataclasses
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np

from checks import check_count
from stream.codecs import ColourCodec, DepthCodec, JpegColour, SplitJpeg
from stream.frames import RGBDFrame
from stream.link import recv_exact
from stream.message import decode_frame, encode_frame, pack_message, unpack_message
from stream.reconstruction import ColouredCloud, reconstruct, subsample

__all__ = ["HOST", "LoopbackStats", "parse_codec", "run_loopback"]

HOST = "127.0.0.1"
_LENGTH = struct.Struct("<I")
_MAX_MESSAGE = 64 << 20
# Table 6.2's setting 1 (C-D, quality 80).
_SETTING_1_DEPTH = SplitJpeg(80)
_SETTING_1_COLOUR = JpegColour(80)


@dataclasses.dataclass(frozen=True)
class LoopbackStats:
    """What a loopback run measured. Times per received frame are in milliseconds."""

    requested: int
    sent: int
    received: int
    bytes_sent: int
    elapsed_s: float
    fps: float
    target_fps: float | None
    latency_ms: np.ndarray
    encode_ms: np.ndarray
    transit_ms: np.ndarray
    decode_ms: np.ndarray
    reconstruct_ms: np.ndarray
    seqs: tuple[int, ...]
    stopped: str
    errors: tuple[str, ...]

    def summary(self) -> dict:
        """Counts, the achieved rate and the median / 95th percentile of each time."""

        def stats(x):
            x = np.asarray(x, float)
            if x.size == 0:
                return {"median": float("nan"), "p95": float("nan")}
            return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95))}

        return {
            "requested": self.requested,
            "sent": self.sent,
            "received": self.received,
            "bytes_per_frame": self.bytes_sent / max(self.sent, 1),
            "fps": self.fps,
            "target_fps": self.target_fps,
            "elapsed_s": self.elapsed_s,
            "stopped": self.stopped,
            "errors": list(self.errors),
            **{
                name: stats(getattr(self, name))
                for name in ("latency_ms", "encode_ms", "transit_ms", "decode_ms",
                             "reconstruct_ms")
            },
        }


def parse_codec(text: str, kind: str) -> DepthCodec | ColourCodec:
    """A codec from ``name[:param]``: depth ``jpeg-split:Q``, ``png16[:LEVEL]``, ``rvl``,
    ``raw16``; colour ``jpeg:Q``, ``raw8``, ``none``."""
    from stream.codecs import COLOUR_CODECS, DEPTH_CODECS, codec_from_id

    table = {"depth": DEPTH_CODECS, "colour": COLOUR_CODECS}[kind]
    name, _, param = text.partition(":")
    for codec_id, cls in table.items():
        if cls.name == name:
            default = {"jpeg-split": 100, "jpeg": 100, "png16": 1}.get(name, 0)
            try:
                value = int(param) if param else default
            except ValueError:
                raise ValueError(f"{kind} codec {text!r}: the parameter after {name}: must be "
                                 f"an integer, got {param!r}") from None
            return codec_from_id(kind, codec_id, value)
    raise ValueError(f"unknown {kind} codec {name!r}; known: {[c.name for c in table.values()]}")


def _remaining(deadline: float) -> float:
    return deadline - time.perf_counter()


def _warm_up(frame: RGBDFrame, every: int, with_colour: bool) -> Callable:
    def rebuild(camera, depth, colour) -> ColouredCloud:
        cloud = reconstruct(camera, depth, colour)
        return subsample(cloud, every=every) if every > 1 else cloud

    colour = frame.colour if with_colour else None
    jax.block_until_ready(rebuild(frame.camera, frame.depth, colour))
    return rebuild


def run_loopback(
    frames: Sequence[RGBDFrame],
    *,
    n_frames: int = 30,
    fps: float | None = 30.0,
    timeout_s: float = 10.0,
    depth_codec: DepthCodec = _SETTING_1_DEPTH,
    colour_codec: ColourCodec = _SETTING_1_COLOUR,
    every: int = 1,
    on_frame: Callable | None = None,
    drain_s: float = 1.0,
) -> LoopbackStats:
    """Stream `n_frames` frames (cycling through `frames`) over a 127.0.0.1 TCP socket at `fps`
    (None: as fast as possible) and rebuild each one's cloud; stop at `timeout_s` seconds at
    the latest.

    **Arguments:** `frames`, RGB-D frames of one camera shape; the codecs; `every`, the
    receiver's subsampling step (1: 100 %, 2: 50 %, 3: 33 % of the points); `on_frame`, called
    by the receiver as ``on_frame(decoded_frame, cloud)`` for each frame; `drain_s`, the
    receiver's time past the sender's deadline.

    **Returns:** a `LoopbackStats`.
    """
    if not frames:
        raise ValueError("run_loopback needs at least one frame to replay")
    if n_frames < 1 or timeout_s <= 0 or drain_s < 0 or (fps is not None and fps <= 0):
        raise ValueError(f"need n_frames >= 1, timeout_s > 0, drain_s >= 0, fps > 0 or None; "
                         f"got {n_frames}, {timeout_s}, {drain_s}, {fps}")
    every = check_count(every, "run_loopback: every")
    from stream.codecs import NoColour

    with_colour = not isinstance(colour_codec, NoColour)
    rebuild = _warm_up(frames[0], every, with_colour)
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind((HOST, 0))
    server.listen(1)
    port = server.getsockname()[1]
    errors: list[str] = []
    sent_info: dict[int, float] = {}
    received: list[dict] = []
    state = {"sent": 0, "bytes": 0, "sender_stop": "count"}
    start = time.perf_counter()
    deadline = start + timeout_s
    receiver_deadline = deadline + drain_s
    sockets: list[socket.socket] = [server]

    def sender():
        try:
            sock = socket.create_connection((HOST, port), timeout=max(_remaining(deadline), 0.01))
            sockets.append(sock)
            for i in range(n_frames):
                due = start + (i / fps if fps else 0.0)
                if due > deadline or _remaining(deadline) <= 0:
                    state["sender_stop"] = "time"
                    break
                time.sleep(max(0.0, due - time.perf_counter()))
                frame = frames[i % len(frames)]
                capture_ns = time.time_ns()
                t0 = time.perf_counter()
                message = encode_frame(
                    frame.camera, frame.depth, frame.colour, depth_codec=depth_codec,
                    colour_codec=colour_codec, seq=i, capture_ns=capture_ns,
                )  # fmt: skip
                data = pack_message(message.with_send_time(time.time_ns()))
                sent_info[i] = (time.perf_counter() - t0) * 1e3
                sock.settimeout(max(_remaining(receiver_deadline), 0.01))
                sock.sendall(_LENGTH.pack(len(data)) + data)
                state["sent"] += 1
                state["bytes"] += len(data)
            sock.settimeout(max(_remaining(receiver_deadline), 0.01))
            sock.sendall(_LENGTH.pack(0))
            sock.close()
        except (OSError, ValueError) as err:
            errors.append(f"sender: {type(err).__name__}: {err}")
            state["sender_stop"] = "error"

    def receiver():
        try:
            server.settimeout(max(_remaining(receiver_deadline), 0.01))
            conn, _ = server.accept()
            sockets.append(conn)
            while True:
                head = recv_exact(conn, _LENGTH.size, receiver_deadline)
                if head is None:
                    break
                (size,) = _LENGTH.unpack(head)
                if size == 0:
                    break
                if size > _MAX_MESSAGE:
                    raise ValueError(f"message of {size} bytes exceeds {_MAX_MESSAGE}")
                data = recv_exact(conn, size, receiver_deadline)
                if data is None:
                    raise ConnectionError("sender closed mid-message")
                t_recv = time.time_ns()
                t0 = time.perf_counter()
                message = unpack_message(data)
                decoded = decode_frame(message)
                t1 = time.perf_counter()
                cloud = rebuild(decoded.camera, decoded.depth, decoded.colour)
                jax.block_until_ready(cloud)
                t_done = time.time_ns()
                received.append(dict(
                    seq=message.seq, latency=(t_done - message.capture_ns) / 1e6,
                    transit=(t_recv - message.send_ns) / 1e6, decode=(t1 - t0) * 1e3,
                    reconstruct=(time.perf_counter() - t1) * 1e3, done=time.perf_counter(),
                ))  # fmt: skip
                if on_frame is not None:
                    on_frame(decoded, cloud)
            conn.close()
        except (OSError, ValueError) as err:  # TimeoutError and ConnectionError are OSErrors
            errors.append(f"receiver: {type(err).__name__}: {err}")

    threads = [threading.Thread(target=f, name=f"loopback-{f.__name__}", daemon=True)
               for f in (receiver, sender)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=max(_remaining(receiver_deadline), 0.0) + 1.0)
    for s in sockets:  # unblocks a thread still inside a socket call
        s.close()
    for t in threads:
        t.join(timeout=2.0)
    if any(t.is_alive() for t in threads):
        errors.append("a thread did not stop within 3 s of the deadline")

    if state["sent"] == 0:  # said first: the other errors follow from it
        errors.insert(0, f"no frame was sent within timeout_s = {timeout_s} s")
    seqs = tuple(r["seq"] for r in received)
    elapsed = (received[-1]["done"] - start) if received else time.perf_counter() - start
    stopped = "error" if errors else state["sender_stop"]
    return LoopbackStats(
        requested=n_frames,
        sent=state["sent"],
        received=len(received),
        bytes_sent=state["bytes"],
        elapsed_s=float(elapsed),
        fps=len(received) / elapsed if received and elapsed > 0 else 0.0,
        target_fps=fps,
        latency_ms=np.array([r["latency"] for r in received]),
        encode_ms=np.array([sent_info.get(s, np.nan) for s in seqs]),
        transit_ms=np.array([r["transit"] for r in received]),
        decode_ms=np.array([r["decode"] for r in received]),
        reconstruct_ms=np.array([r["reconstruct"] for r in received]),
        seqs=seqs,
        stopped=stopped,
        errors=tuple(errors),
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stream", description=__doc__)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--fps", type=float, default=30.0, help="0: as fast as possible")
    parser.add_argument("--timeout", type=float, default=20.0)
    parser.add_argument("--depth", default="jpeg-split:80")
    parser.add_argument("--colour", default="jpeg:80")
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--data-dir", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared" / "data")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.timeout <= 0 or args.fps < 0 or args.every < 1:
        parser.error("--frames and --every must be >= 1, --timeout > 0, --fps >= 0")
    from stream.frames import load_organised_pcd, load_tum_frame, rescale_depth

    rgbd = args.data_dir / "pointclouds"
    frames = [rescale_depth(load_tum_frame(rgbd / "open3d_testdata" / "TUM_color.png",
                                           rgbd / "open3d_testdata" / "TUM_depth.png"), 1000.0)]
    frames += [load_organised_pcd(p) for p in sorted((rgbd / "pcl_data" / "mOSD").glob("*.pcd"))]
    stats = run_loopback(
        frames, n_frames=args.frames, fps=args.fps or None, timeout_s=args.timeout,
        depth_codec=parse_codec(args.depth, "depth"),
        colour_codec=parse_codec(args.colour, "colour"), every=args.every,
    )  # fmt: skip
    for key, value in stats.summary().items():
        print(f"{key}: {value}")
    return 0 if not stats.errors and stats.received > 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
