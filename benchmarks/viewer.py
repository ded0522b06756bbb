"""Benchmark: the operator's browser viewer at the Table 6.2 settings, in headless Chromium.

For each of the nine settings (codec pair and quality, frame rate, share of points), the real
mOSD scans with System 2's boxes are streamed for `--seconds` at the setting's rate over the
127.0.0.1 link into an `OperatorViewer` whose page is open in headless Chromium (software
WebGL: SwiftShader, no GPU), and the page's own probe records when each frame was drawn
(`stream.viewer.testing`). Two arms in the same run, same page, same frames:

- **stream**: the full path, `FrameSender.send` (send time stamped) -> TCP -> the receiver's
  `unpack_message` + `decode_frame` -> jitted `reconstruct_world` + `subsample` ->
  `OperatorViewer.show_frame` -> websocket -> the page;
- **draw only** (the floor of the page and viser): the same frames' clouds, reconstructed
  beforehand, handed to `show_frame` at the same rate (time stamped at the call).

Reported per arm: latency from the stamp to the first animation frame after the page applied
the frame (median, 95th percentile), the page's frame rate (frames drawn over the time from the
first send to the last draw), and the share of sent frames the page drew (it skips frames when it
falls behind). Everything (sender, receiver, viser server, Chromium and its software
rasteriser) shares this machine's cores.

    python benchmarks/viewer.py --json viewer.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import _machine
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# (setting, description, fps, quality, share of points): Table 6.2, as paper_figs.table6_2.
from paper_figs.table6_2 import SETTINGS  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="streamed per setting")
    parser.add_argument("--settings", type=str, default="1,2,3,4,5,6,7,8,9")
    parser.add_argument("--size", type=str, default="960x640", help="the browser window")
    parser.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--json", type=Path, default=None)
    return parser.parse_args(argv)


def codecs(description, quality):
    from stream import JpegColour, NoColour, SplitJpeg

    return SplitJpeg(quality), NoColour() if description == "MC-PC" else JpegColour(quality)


def stats(viewer_drawn: dict[int, float], stamps: dict[int, float]) -> dict:
    seqs = sorted(s for s in viewer_drawn if s in stamps)
    lat = np.array([viewer_drawn[s] - stamps[s] for s in seqs])
    # the page's rate: frames drawn over the time from the first send to the last draw
    span = (max(viewer_drawn[s] for s in seqs) - min(stamps.values())) / 1e3 if seqs else 0.0
    return {
        "sent": len(stamps),
        "drawn": len(seqs),
        "latency_ms_median": float(np.median(lat)) if len(lat) else float("nan"),
        "latency_ms_p95": float(np.percentile(lat, 95)) if len(lat) else float("nan"),
        "page_fps": len(seqs) / span if span > 0 else 0.0,
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from stream import encode_frame, reconstruct_world, subsample
    from stream.link import FrameSender
    from stream.viewer import OperatorViewer
    from stream.viewer._demo import mosd_frames
    from stream.viewer.testing import BrowserPage

    info = _machine.machine_info("stream", "benchmarks/viewer.py")
    _machine.print_info(info)
    frames = mosd_frames(args.data_dir)
    width, height = (int(v) for v in args.size.split("x"))
    chosen = {int(s) for s in args.settings.split(",")}
    results = []
    seq = 0
    for setting, description, fps, quality, share in SETTINGS:
        if setting not in chosen:
            continue
        every = max(1, round(1 / share))
        depth_codec, colour_codec = codecs(description, quality)
        mono = description == "MC-PC"
        viewer = OperatorViewer(port=0, stream_port=0, every=every)
        page = BrowserPage(viewer.url, size=(width, height))
        count = max(2, int(round(fps * args.seconds)))
        row = {"setting": setting, "description": description, "fps": fps,
               "quality": quality, "share": share}
        try:
            # warm up: the receiver's compilation and the page's first draw of each shape
            with FrameSender("127.0.0.1", viewer.stream_port) as sender:
                for i, (f, b) in enumerate(frames):
                    sender.send(encode_frame(f.camera, f.depth, f.colour,
                                             depth_codec=depth_codec, colour_codec=colour_codec,
                                             seq=10**6 + seq + i, boxes=b))
                seq += len(frames)
                page.wait(lambda s=seq, p=page: any(k >= 10**6 + s - 1 for k in p.drawn_ms()), 120,
                          "the warm-up frames")
                # arm 1: the full stream path
                stamps: dict[int, float] = {}
                start = time.perf_counter()
                first = seq
                nbytes = 0
                for i in range(count):
                    time.sleep(max(0.0, start + i / fps - time.perf_counter()))
                    f, b = frames[i % len(frames)]
                    message = encode_frame(f.camera, f.depth, f.colour, depth_codec=depth_codec,
                                           colour_codec=colour_codec, seq=seq,
                                           capture_ns=time.time_ns(), boxes=b)
                    stamps[seq] = time.time() * 1e3
                    nbytes += sender.send(message)
                    seq += 1
            time.sleep(1.5)
            drawn = page.drawn_ms()
            row["stream"] = stats(drawn, stamps)
            row["kB_per_frame"] = nbytes / count / 1e3
            # arm 2: draw only, the same frames' clouds made beforehand
            clouds = []
            for f, b in frames:
                c = subsample(reconstruct_world(f.camera, jnp.asarray(f.depth),
                                                None if mono else jnp.asarray(f.colour)),
                              every=every)
                c = jax.device_get(c)
                ok = np.asarray(c.valid)
                clouds.append((np.asarray(c.points, np.float32)[ok],
                               None if mono else np.asarray(c.colours)[ok], b,
                               np.asarray(f.camera.T_world_depth)))
            row["points"] = int(np.mean([len(c[0]) for c in clouds]))
            stamps = {}
            start = time.perf_counter()
            for i in range(count):
                time.sleep(max(0.0, start + i / fps - time.perf_counter()))
                pts, col, b, T = clouds[i % len(clouds)]
                stamps[seq] = time.time() * 1e3
                viewer.show_frame(seq, pts, col, b, T)
                seq += 1
            time.sleep(1.5)
            drawn = {k: v for k, v in page.drawn_ms().items() if k >= first}
            row["draw_only"] = stats(drawn, stamps)
            ticks0, _ = page.animation_ticks()
            time.sleep(1.0)
            row["idle_raf_per_s"] = page.animation_ticks()[0] - ticks0
        finally:
            page.close()
            viewer.stop()
        s, d = row["stream"], row["draw_only"]
        print(f"setting {setting} {description} {fps} fps q{quality} {share:.0%}: "
              f"{row['points']} points, {row['kB_per_frame']:.0f} kB; stream: latency "
              f"{s['latency_ms_median']:.0f} / {s['latency_ms_p95']:.0f} ms, page "
              f"{s['page_fps']:.1f} fps, drew {s['drawn']}/{s['sent']}; draw only: "
              f"{d['latency_ms_median']:.0f} / {d['latency_ms_p95']:.0f} ms, "
              f"{d['page_fps']:.1f} fps, {d['drawn']}/{d['sent']}; page at rest "
              f"{row['idle_raf_per_s']} animation frames/s", flush=True)
        results.append(row)
    _machine.write_json(args.json, {"machine": info, "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
