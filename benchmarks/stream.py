"""Benchmark: RGB-D frame encode + decode and point-cloud reconstruction, per 640x480 frame.

Two parts, each beside the peer a user would otherwise pick, measured in the same run:

- **codecs** (always on the host CPU): for each Table 6.2 codec pair and the lossless depth
  codecs, the sender's `encode_frame` + `pack_message` and the receiver's `unpack_message` +
  `decode_frame` on the real TUM RGB-D frame (depth in millimetres) and an mOSD scan; the round
  trip's frame rate; and Pillow doing the same image work (colour JPEG and the two grey depth
  planes at the same quality; 16-bit PNG) as the peer. RVL has no Pillow peer.
- **reconstruction** (on `--device`): the jitted `reconstruct` (depth to points, eq. 6.1, and
  colour registration, eq. 6.2, through the D435-like camera's own colour intrinsics and
  extrinsic), mono and coloured, with `subsample` to 33 %, and a vmapped batch of frames; peer:
  Open3D's `PointCloud.create_from_rgbd_image` (CPU, registered colour only).

Times are medians of `--repeats` runs after a warm-up, with `block_until_ready`. By default the
process is pinned to one CPU core (`--cores 1`; the target is a 60 fps round trip on one core).

    python benchmarks/stream.py --device cpu --json out.json
    python benchmarks/stream.py --device gpu --cores 0      # 0: leave the affinity alone
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import os
import statistics
from pathlib import Path

import _machine

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "pointclouds"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    parser.add_argument("--cores", type=int, default=None,
                        help="pin to this many CPU cores (default 1 on cpu, 0 = all on gpu)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--batch", type=int, default=8, help="frames in the vmapped batch")
    parser.add_argument("--quick", action="store_true", help="few repeats, TUM frame only")
    parser.add_argument("--data-dir", type=Path, default=SHARED, help="the pointclouds folder")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    return parser.parse_args(argv)


def machine_info(cores):
    return _machine.machine_info("stream", "benchmarks/stream.py", pinned_cores=cores)


def median_ms(fn, repeats, with_min=False):
    """Median (and, with `with_min`, minimum: the least disturbed run on a shared machine)."""
    times = _machine.wall_times(fn, repeats, warmup=True)
    if with_min:
        return 1e3 * statistics.median(times), 1e3 * min(times)
    return 1e3 * statistics.median(times)


def pillow_round_trip(frame, depth_kind, quality, with_colour):
    """The peer: Pillow encodes and decodes the same images (JPEG planes or 16-bit PNG)."""
    import numpy as np
    from PIL import Image

    from stream import split_depth

    def jpeg(array):
        buffer = io.BytesIO()
        Image.fromarray(array).save(buffer, "JPEG", quality=quality)
        return buffer.getvalue()

    def encode():
        parts = []
        if depth_kind == "jpeg-split":
            parts += [jpeg(p) for p in split_depth(frame.depth)]
        else:
            buffer = io.BytesIO()
            Image.fromarray(frame.depth).save(buffer, "PNG", compress_level=depth_kind)
            parts.append(buffer.getvalue())
        if with_colour:
            parts.append(jpeg(frame.colour))
        return parts

    parts = encode()

    def decode():
        return [np.asarray(Image.open(io.BytesIO(p))) for p in parts]

    return encode, decode, sum(len(p) for p in parts)


def bench_codecs(frames, repeats):
    from stream import (
        JpegColour,
        NoColour,
        Png16,
        Rvl,
        SplitJpeg,
        decode_frame,
        encode_frame,
        pack_message,
        unpack_message,
    )

    pairs = [
        ("C-D q80 (settings 1-2)", SplitJpeg(80), JpegColour(80), ("jpeg-split", 80)),
        ("C-D q5 (setting 3)", SplitJpeg(5), JpegColour(5), ("jpeg-split", 5)),
        ("MC-PC q100 (settings 4-6)", SplitJpeg(100), NoColour(), ("jpeg-split", 100)),
        ("C-PC q100 (settings 7-9)", SplitJpeg(100), JpegColour(100), ("jpeg-split", 100)),
        ("RVL + colour q80", Rvl(), JpegColour(80), None),
        ("PNG16 level 1 + colour q80", Png16(1), JpegColour(80), (1, 80)),
        ("RVL depth only", Rvl(), NoColour(), None),
    ]
    print(f"\n{'codecs':30s} {'frame':8s} {'kB':>7s} {'enc ms':>8s} {'dec ms':>8s} "
          f"{'fps':>7s} {'best fps':>9s} {'Pillow ms':>10s} {'Pillow kB':>10s} {'speed-up':>9s}")
    rows = []
    for name, depth_codec, colour_codec, peer in pairs:
        for frame in frames:
            with_colour = not isinstance(colour_codec, NoColour)

            def encode(frame=frame, dc=depth_codec, cc=colour_codec):
                return pack_message(encode_frame(frame.camera, frame.depth, frame.colour,
                                                 depth_codec=dc, colour_codec=cc))

            data = encode()
            enc, enc_min = median_ms(encode, repeats, True)
            dec, dec_min = median_ms(lambda data=data: decode_frame(unpack_message(data)),
                                     repeats, True)
            row = {"codecs": name, "frame": frame.name, "bytes": len(data), "encode_ms": enc,
                   "decode_ms": dec, "round_trip_fps": 1e3 / (enc + dec),
                   "encode_min_ms": enc_min, "decode_min_ms": dec_min,
                   "best_round_trip_fps": 1e3 / (enc_min + dec_min)}
            if peer is not None:
                kind, quality = peer  # depth: "jpeg-split" or a PNG level; JPEG quality
                p_enc, p_dec, p_bytes = pillow_round_trip(frame, kind, quality, with_colour)
                row["pillow_ms"] = median_ms(p_enc, repeats) + median_ms(p_dec, repeats)
                row["pillow_bytes"] = p_bytes
                row["speedup"] = row["pillow_ms"] / (enc + dec)
            rows.append(row)
            peer_text = (f"{row['pillow_ms']:>10.2f} {row['pillow_bytes'] / 1e3:>10.1f} "
                         f"{row['speedup']:>8.1f}x" if peer is not None else "")
            print(f"{name:30s} {frame.name[:8]:8s} {len(data) / 1e3:>7.1f} {enc:>8.2f} "
                  f"{dec:>8.2f} {row['round_trip_fps']:>7.0f} {row['best_round_trip_fps']:>9.0f} "
                  f"{peer_text}", flush=True)
    return rows


def bench_reconstruction(frames, repeats, batch):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from optional_extras import require
    from stream import d435_like_camera, reconstruct, subsample

    try:
        o3d = require("open3d")
    except ImportError:  # the GPU machine has no open3d: time numpy's back-projection instead
        o3d = None
    frame = frames[0]
    registered = frame.camera
    d435 = d435_like_camera()
    depth = jax.device_put(jnp.asarray(frame.depth))
    colour = jax.device_put(jnp.asarray(frame.colour))

    def timed(fn):
        jax.block_until_ready(fn())
        return median_ms(lambda: jax.block_until_ready(fn()), repeats, True)

    rebuild_33 = jax.jit(lambda c, d, col: subsample(reconstruct(c, d, col), every=3))
    cases = {
        "mono (MC-PC 100 %)": lambda: reconstruct(registered, depth, None),
        "registered colour (C-PC 100 %)": lambda: reconstruct(registered, depth, colour),
        "D435 colour intrinsics + extrinsic": lambda: reconstruct(d435, depth, colour),
        "D435 colour, subsample 33 %": lambda: rebuild_33(d435, depth, colour),
    }
    depths = jnp.stack([depth] * batch)
    colours = jnp.stack([colour] * batch)
    batched = jax.jit(jax.vmap(reconstruct, in_axes=(None, 0, 0)))
    cases[f"batch of {batch}, D435 colour (per frame)"] = lambda: batched(d435, depths, colours)

    scale = float(registered.depth_scale)
    if o3d is not None:
        peer_name = "Open3D"
        intrinsic = o3d.camera.PinholeCameraIntrinsic(640, 480, 525.0, 525.0, 319.5, 239.5)
        colour_image = o3d.geometry.Image(np.ascontiguousarray(frame.colour))
        depth_image = o3d.geometry.Image(np.ascontiguousarray(frame.depth))

        def peer_cloud():
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                colour_image, depth_image, depth_scale=scale, depth_trunc=1e4,
                convert_rgb_to_intensity=False,
            )  # fmt: skip
            return o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic)
    else:
        peer_name = "numpy"
        depth_np = np.asarray(frame.depth)
        colour_np = np.asarray(frame.colour)
        v, u = np.indices(depth_np.shape)

        def peer_cloud():  # eq. 6.1 with the same intrinsics, registered colour, valid points
            z = depth_np / scale
            keep = z > 0
            x = (u[keep] - 319.5) * z[keep] / 525.0
            y = (v[keep] - 239.5) * z[keep] / 525.0
            return np.stack([x, y, z[keep]], axis=1), colour_np[keep]

    peer = median_ms(peer_cloud, max(3, repeats // 3))
    print(f"peer: {peer_name} (CPU)")
    print(f"\n{'reconstruction':40s} {'ms':>8s} {'min ms':>8s} {peer_name + ' ms':>10s} "
          f"{'speed-up':>9s}")
    rows = []
    for name, fn in cases.items():
        per = batch if name.startswith("batch") else 1
        ms, ms_min = (t / per for t in timed(fn))
        rows.append({"case": name, "ms": ms, "min_ms": ms_min, "peer": peer_name,
                     "peer_ms": peer, "speedup": peer / ms})
        print(f"{name:40s} {ms:>8.3f} {ms_min:>8.3f} {peer:>10.2f} {peer / ms:>8.1f}x",
              flush=True)
    return rows


def main(argv=None):
    args = parse_args(argv)
    _machine.use_platform(args.device)
    cores = args.cores if args.cores is not None else (1 if args.device == "cpu" else 0)
    if cores:
        allowed = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(allowed[:cores]))
    from stream import load_organised_pcd, load_tum_frame, rescale_depth

    repeats = 5 if args.quick else args.repeats
    tum = load_tum_frame(args.data_dir / "open3d_testdata" / "TUM_color.png",
                         args.data_dir / "open3d_testdata" / "TUM_depth.png")
    frames = [rescale_depth(tum, 1000.0)._replace(name="TUM")]
    if not args.quick and importlib.util.find_spec("open3d") is not None:
        frames.append(load_organised_pcd(args.data_dir / "pcl_data" / "mOSD" / "learn0.pcd"))
    info = machine_info(cores)
    _machine.print_info(info)
    results = {
        "machine": info,
        "codecs": bench_codecs(frames, repeats),
        "reconstruction": bench_reconstruction(frames, repeats, args.batch),
    }
    _machine.write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
