"""What `python -m stream.viewer` runs: a sender replaying real frames, or a live NBV episode."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from stream.annotations import BoxAnnotations, box_corners
from stream.frames import RGBDFrame
from stream.link import FrameSender
from stream.message import encode_frame

__all__ = ["episode_demo", "main", "mosd_frames", "send_frames", "system2_boxes"]

_DATA = Path(__file__).resolve().parents[3] / "shared" / "data"


def system2_boxes(path: Path, seq: int = 0) -> BoxAnnotations:
    """System 2's boxes (`pose.system2`, the mOSD settings of Chapter 5) on an organised PCD
    scan, in the camera frame, as the robot's side sends them beside the frame."""
    import jax

    from pose import System2Config, load_pcd, system2

    config = System2Config(leaf=0.01, max_distance=2.0, ransac_threshold=0.01,
                           cluster_tolerance=0.02, min_cluster_size=50, capacity=16384)
    det = system2(jax.random.key(seq), load_pcd(path), config)
    valid = np.flatnonzero(np.asarray(det.valid))
    b = det.boxes
    corners = [np.asarray(box_corners(b.center[i], b.extent[i] / 2, b.rotation[i])) for i in valid]
    corners = np.asarray(corners, np.float32).reshape(-1, 8, 3)
    return BoxAnnotations.create(corners, np.full(len(valid), 1, np.uint16),
                                 np.ones(len(valid), np.float32), frame="camera", seq=seq)


def mosd_frames(data_dir: Path = _DATA) -> list[tuple[RGBDFrame, BoxAnnotations]]:
    """The shared mOSD scans (real Kinect frames of objects on a table) with System 2's boxes."""
    from stream.frames import load_organised_pcd

    paths = sorted((Path(data_dir) / "pointclouds" / "pcl_data" / "mOSD").glob("*.pcd"))
    if not paths:
        raise FileNotFoundError(f"no mOSD scans under {data_dir}")
    out = []
    for i, p in enumerate(paths):
        out.append((load_organised_pcd(p), system2_boxes(p, i)))
    return out


def send_frames(
    port: int,
    frames: list[tuple[RGBDFrame, BoxAnnotations | None]],
    *,
    host: str = "127.0.0.1",
    fps: float = 15.0,
    count: int = 60,
    depth_codec=None,
    colour_codec=None,
    on_selection=None,
) -> dict[int, int]:
    """Send `count` frames (cycling through `frames`) to a viewer's stream port at `fps`; the
    sequence numbers' send times (ns). `on_selection(sel)` is called for each selection that
    came back."""
    from stream.codecs import JpegColour, SplitJpeg

    depth_codec = SplitJpeg(80) if depth_codec is None else depth_codec
    colour_codec = JpegColour(80) if colour_codec is None else colour_codec
    sent: dict[int, int] = {}
    start = time.perf_counter()
    with FrameSender(host, port) as sender:
        for i in range(count):
            time.sleep(max(0.0, start + i / fps - time.perf_counter()))
            frame, boxes = frames[i % len(frames)]
            message = encode_frame(frame.camera, frame.depth, frame.colour,
                                   depth_codec=depth_codec, colour_codec=colour_codec, seq=i,
                                   capture_ns=time.time_ns(), boxes=boxes)
            sent[i] = time.time_ns()
            sender.send(message)
            for sel in sender.selections():
                if on_selection is not None:
                    on_selection(sel)
    return sent


def episode_demo(viewer, *, cycles: int = 4, scenes: int = 1):
    """A small NBV episode (two green bricks, ours), its snapshots sent over the operator
    link to `viewer`, which draws them as they arrive; the episode's result."""
    import jax
    import jax.numpy as jnp

    from nbv import EpisodeSpec, GroundGrid, Stages, run_episodes
    from nbv.candidates import CandidateSpec
    from nbv.gpis_adapter import GPISMapSpec
    from nbv.utility import UtilitySpec
    from scenes.bricks import GREEN
    from scenes.physics import init_state
    from scenes.piles import build_piles
    from stream.viewer._episode import EpisodeRecorder

    model, _ = build_piles([([GREEN, GREEN], (0.0, 0.0))])  # side by side, at rest
    spec = EpisodeSpec(
        grid=GroundGrid.around([0.0, 0.0], 1.6, 0.1),
        candidates=CandidateSpec(num_segments=12, ray_samples=32, max_radius=1.2),
        utility=UtilitySpec(occlusion_steps=2, annulus_samples=16),
        gpis=GPISMapSpec(max_points=2048, max_clusters=192, cluster_points=8, height=0.6),
        cycles=cycles, pick_steps=40,
    )  # fmt: skip
    q = model.qpos0()
    sims = jax.vmap(lambda qpos: init_state(model, qpos))(jnp.broadcast_to(q, (scenes, *q.shape)))
    start = jnp.asarray([[-1.3, -0.4, 0.3]] * scenes)
    stages = Stages(model, spec)
    with FrameSender("127.0.0.1", viewer.stream_port) as sender:
        recorder = EpisodeRecorder(stages, sender=sender)
        return run_episodes(stages, sims, start, method="ours", on_cycle=recorder)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m stream.viewer",
        description="The operator's browser viewer: open the printed address in a browser.",
    )
    parser.add_argument("--port", type=int, default=8080, help="the page's port")
    parser.add_argument("--stream-port", type=int, default=5005,
                        help="the port the viewer receives frame messages on")
    parser.add_argument("--demo", choices=("frames", "episode", "none"), default="frames",
                        help="frames: replay the shared mOSD scans with System 2's boxes; "
                             "episode: a small NBV episode, live; none: only listen")
    parser.add_argument("--fps", type=float, default=15.0)
    parser.add_argument("--frames", type=int, default=900, help="frames the demo sends")
    parser.add_argument("--every", type=int, default=2,
                        help="the receiver's subsampling step (2: 50 %% of the points)")
    parser.add_argument("--depth", default="jpeg-split:80")
    parser.add_argument("--colour", default="jpeg:80")
    parser.add_argument("--data-dir", type=Path, default=_DATA)
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: at Ctrl-C)")
    args = parser.parse_args(argv)
    if args.fps <= 0 or args.frames < 1 or args.every < 1:
        parser.error("--fps must be > 0, --frames and --every >= 1")
    from stream.loopback import parse_codec
    from stream.viewer._viewer import OperatorViewer

    viewer = OperatorViewer(port=args.port, stream_port=args.stream_port, every=args.every)
    print(f"viewer: {viewer.url} (frame messages on 127.0.0.1:{viewer.stream_port})",
          flush=True)
    end = None if args.duration is None else time.perf_counter() + args.duration
    try:
        if args.demo == "frames":
            frames = mosd_frames(args.data_dir)
            send_frames(viewer.stream_port, frames, fps=args.fps, count=args.frames,
                        depth_codec=parse_codec(args.depth, "depth"),
                        colour_codec=parse_codec(args.colour, "colour"),
                        on_selection=lambda s: print(f"robot side got: {s}", flush=True))
        elif args.demo == "episode":
            episode_demo(viewer)
        while end is None or time.perf_counter() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0
