"""Table 6.2: the nine visualisation settings, measured as a data path, and the lossless codecs.

The thesis' user study varied what a VR operator saw (colour and depth images, C-D; a mono-
coloured cloud, MC-PC; a coloured cloud, C-PC), the frame rate, the JPEG quality and the share
of points. The study itself cannot be re-run; its data path can. For every setting this measures,
on the real TUM RGB-D frame (depth re-quantised to millimetres, a D435's units) and the mOSD
organised scans (Kinect, millimetres):

- bytes per frame message (header, depth, colour when the setting shows colour), and the
  bandwidth at the setting's frame rate;
- encode and decode time (median of repeats, this machine's CPU) and reconstruction time;
- the error of the decoded depth on the setting's points (`stream.depth_error`): mean and
  maximum point error in mm, the share of points off by more than 1 cm, spurious points (no
  return turned into depth) and lost points; the colour PSNR where colour is sent;
- the same for the lossless depth codecs (16-bit PNG, RVL), a sweep of JPEG qualities (the rate
  against the error, `table6_2_rate_distortion.png`), error maps (`table6_2_error_maps.png`), and
  a short loopback run per setting over 127.0.0.1 (achieved frame rate, end-to-end latency).

It writes `table6_2.md` (every number per frame) and answers two questions with measured numbers:
is the split-plane JPEG scheme lossless, as the thesis calls it, and which codec should a user
pick for a given bandwidth.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from paper_figs._data import data_dir  # noqa: E402
from paper_figs._timing import median_seconds
from paper_figs.registry import Row  # noqa: E402
from stream import (  # noqa: E402
    JpegColour,
    NoColour,
    Png16,
    Rvl,
    SplitJpeg,
    decode_frame,
    depth_error,
    encode_frame,
    load_organised_pcd,
    load_tum_frame,
    pack_message,
    psnr,
    reconstruct,
    rescale_depth,
    subsample,
    unpack_message,
)
from stream.annotations import BOX_EDGES as BOX_EDGES_FOR_PLOTS  # noqa: E402
from stream.loopback import run_loopback  # noqa: E402

TITLE = "Table 6.2: bytes, bandwidth, codec time and depth error of the nine settings"

# (setting, description, fps, quality, share of points) as Table 6.2 lists them.
SETTINGS = [
    (1, "C-D", 30, 80, 1.0),
    (2, "C-D", 5, 80, 1.0),
    (3, "C-D", 30, 5, 1.0),
    (4, "MC-PC", 5, 100, 1.0),
    (5, "MC-PC", 15, 100, 0.5),
    (6, "MC-PC", 25, 100, 0.33),
    (7, "C-PC", 5, 100, 1.0),
    (8, "C-PC", 15, 100, 0.5),
    (9, "C-PC", 25, 100, 0.33),
]
SCANS = {True: ("learn0",), False: ("learn0", "learn5", "learn17", "test0")}
SWEEP = {True: (5, 50, 80, 95, 100), False: (5, 20, 40, 60, 80, 90, 95, 98, 100)}
LOSSLESS = (Rvl(), Png16(1), Png16(6))
REPEATS = {True: 3, False: 10}
LOOPBACK_FRAMES = {True: 15, False: 90}
BUDGETS_MBIT = (10, 25, 50, 100, 1000)  # operator link budgets, at 30 fps; 1000: Gigabit


def load_frames(quick: bool):
    rgbd = data_dir() / "pointclouds"
    tum = load_tum_frame(
        rgbd / "open3d_testdata" / "TUM_color.png", rgbd / "open3d_testdata" / "TUM_depth.png"
    )
    frames = [rescale_depth(tum, 1000.0)._replace(name="TUM fr1")]
    frames += [load_organised_pcd(rgbd / "pcl_data" / "mOSD" / f"{n}.pcd") for n in SCANS[quick]]
    return frames


def measure(frame, depth_codec, colour_codec, every, repeats):
    """One frame through one codec pair: sizes, times, errors."""
    camera = frame.camera
    with_colour = not isinstance(colour_codec, NoColour)

    def encode():
        message = encode_frame(
            camera, frame.depth, frame.colour, depth_codec=depth_codec, colour_codec=colour_codec
        )
        return message, pack_message(message)

    message, data = encode()
    decoded = decode_frame(unpack_message(data))

    def rebuild():
        cloud = reconstruct(camera, decoded.depth, decoded.colour if with_colour else None)
        return jax.block_until_ready(subsample(cloud, every=every) if every > 1 else cloud)

    error = depth_error(camera, frame.depth, decoded.depth, every=every)
    return {
        "frame": frame.name,
        "bytes": len(data),
        "depth_bytes": len(message.depth),
        "colour_bytes": len(message.colour),
        "encode_ms": 1e3 * median_seconds(encode, repeats),
        "decode_ms": 1e3 * median_seconds(lambda: decode_frame(unpack_message(data)), repeats),
        "reconstruct_ms": 1e3 * median_seconds(rebuild, repeats),
        "error": error,
        "psnr": psnr(frame.colour, decoded.colour) if with_colour else float("nan"),
        "decoded": decoded.depth,
    }


def _setting_codecs(description, quality):
    colour = NoColour() if description == "MC-PC" else JpegColour(quality)
    return SplitJpeg(quality), colour


def _mean(results, key):
    return float(np.mean([r[key] for r in results]))


def _err(results, key):
    return float(np.mean([getattr(r["error"], key) for r in results]))


def _error_text(results):
    by_frame = "; ".join(
        f"{r['frame']}: {r['error'].mean_mm:.1f} mm mean, {r['error'].max_mm:.0f} max, "
        f"{100 * r['error'].share_over:.1f}% > 1 cm, {100 * r['error'].spurious_share:.1f}% "
        f"spurious"
        for r in results
    )
    return by_frame


def rate_distortion(frames, quick, out):
    sweep = {q: [measure(f, SplitJpeg(q), NoColour(), 1, 1) for f in frames]
             for q in SWEEP[quick]}  # fmt: skip
    lossless = {c.label: [measure(f, c, NoColour(), 1, REPEATS[quick]) for f in frames]
                for c in LOSSLESS}  # fmt: skip
    fig, (ax_share, ax_mean) = plt.subplots(1, 2, figsize=(11, 4))
    floor = 1e-2  # % of points; exact codecs sit below the axis
    for i, frame in enumerate(frames):
        kb = [sweep[q][i]["depth_bytes"] / 1e3 for q in sweep]
        shares = [max(100 * sweep[q][i]["error"].share_over, floor) for q in sweep]
        ax_share.plot(kb, shares, "o-", label=frame.name)
        ax_mean.plot(kb, [sweep[q][i]["error"].mean_mm for q in sweep], "o-", label=frame.name)
        for q, x, y in zip(sweep, kb, shares, strict=True):
            ax_share.annotate(f"q{q}", (x, y), fontsize=7)
    for label, results in lossless.items():
        for ax in (ax_share, ax_mean):
            for r in results:
                ax.axvline(r["depth_bytes"] / 1e3, color="grey", lw=0.6, ls=":")
            ax.text(
                results[0]["depth_bytes"] / 1e3,
                0.03,
                f" {label} (exact)",
                rotation=90,
                fontsize=7,
                color="grey",
                transform=ax.get_xaxis_transform(),
            )
    ax_share.set(
        xscale="log",
        yscale="log",
        ylim=(floor, 150),
        xlabel="depth kB per frame",
        ylabel="% of points off by > 1 cm",
        title="split-plane JPEG, q5..q100 (lossless codecs dotted)",
    )
    ax_mean.set(
        xscale="log",
        yscale="log",
        xlabel="depth kB per frame",
        ylabel="mean point error (mm)",
        title="mean error of the decoded depth",
    )
    for ax in (ax_share, ax_mean):
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax_share.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "table6_2_rate_distortion.png", dpi=120)
    plt.close(fig)
    return sweep, lossless


def error_maps(frame, results_by_quality, out):
    fig, axes = plt.subplots(1, len(results_by_quality) + 1,
                             figsize=(3.6 * (1 + len(results_by_quality)), 2.6),
                             layout="constrained")  # fmt: skip
    axes[0].imshow(
        np.where(frame.depth > 0, frame.depth, np.nan) / 1e3,
        cmap=plt.get_cmap("viridis").with_extremes(bad="0.75"),
    )
    axes[0].set_title(f"{frame.name}: sent depth (m)")
    for ax, (q, r) in zip(axes[1:], results_by_quality.items(), strict=True):
        diff = np.abs(r["decoded"].astype(float) - frame.depth)
        diff[(frame.depth == 0) & (r["decoded"] == 0)] = np.nan
        cmap = plt.get_cmap("magma").with_extremes(bad="0.75")  # grey: no return in either
        im = ax.imshow(diff, cmap=cmap, vmin=0, vmax=50)
        ax.set_title(f"|error| mm, split JPEG q{q}")
    for ax in axes:
        ax.axis("off")
    fig.colorbar(im, ax=axes[1:], shrink=0.8, label="mm (clipped at 50)")
    fig.savefig(out / "table6_2_error_maps.png", dpi=110)
    plt.close(fig)


SYSTEM2_CODECS = (
    ("sent", None),
    ("rvl", Rvl()),
    ("q100", SplitJpeg(100)),
    ("q80", SplitJpeg(80)),
    ("q5", SplitJpeg(5)),
)


def system2_on_decoded(frames, out):
    """`pose` System 2 (Section 5.2.3) on each labelled scan as sent and as decoded: boxes found,
    against the ground-truth boxes of the scan's labels (centre distance, phantom boxes > 5 cm
    from every ground-truth centre). None when `pose.system2` is not available."""
    try:
        from pose.cloud import make_cloud
        from pose.system2 import system2
    except ImportError:
        return None
    from stream import boxes_from_labels

    scans = [f for f in frames if f.labels is not None]
    results = {}
    fig, axes = plt.subplots(len(scans), len(SYSTEM2_CODECS),
                             figsize=(3.2 * len(SYSTEM2_CODECS), 2.6 * len(scans)),
                             squeeze=False, layout="constrained")  # fmt: skip
    for row, frame in enumerate(scans):
        sent_cloud = reconstruct(frame.camera, frame.depth, None)
        gt = boxes_from_labels(
            np.asarray(sent_cloud.points), frame.labels, np.asarray(sent_cloud.valid)
        )
        gt_centres = gt.corners.mean(axis=1)
        K = np.asarray(frame.camera.K_depth)
        for col, (label, codec) in enumerate(SYSTEM2_CODECS):
            depth = (
                frame.depth
                if codec is None
                else codec.decode(codec.encode(frame.depth), frame.depth.shape)
            )
            cloud = reconstruct(frame.camera, depth, None).flatten()
            found = system2(jax.random.key(0), make_cloud(cloud.points, None, cloud.valid))
            valid = np.asarray(found.valid)
            corners = np.asarray(found.corners)[valid]
            centres = corners.mean(axis=1)
            gap = np.linalg.norm(centres[:, None] - gt_centres[None], axis=-1)
            nearest = gap.min(axis=0) if len(centres) else np.full(len(gt_centres), np.inf)
            phantom = int((gap.min(axis=1) > 0.05).sum()) if len(gt_centres) else len(centres)
            results[(frame.name, label)] = {
                "found": len(centres),
                "gt": gt.count,
                "centre_mm": 1e3 * nearest,
                "phantom": phantom,
            }
            ax = axes[row, col]
            ax.imshow(np.where(depth > 0, depth, np.nan) / 1e3, cmap="viridis", vmin=0.4, vmax=1.4)
            for box in corners:
                uv = box[:, :2] / box[:, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]
                for a, b in BOX_EDGES_FOR_PLOTS:
                    ax.plot(*uv[[a, b]].T, color="red", lw=0.8)
            ax.set(xlim=(0, depth.shape[1]), ylim=(depth.shape[0], 0))
            ax.set_title(f"{frame.name}, {label}: {len(centres)} boxes ({gt.count} GT)", fontsize=8)
            ax.axis("off")
    fig.savefig(out / "table6_2_system2.png", dpi=110)
    plt.close(fig)
    return results


def recommend(sweep, lossless, fps=30):
    """For each link budget, the measured depth codec to pick at `fps` (means over the frames):
    the fastest lossless codec (encode + decode) whose depth fits, else the highest JPEG
    quality that fits."""
    lines = []
    for budget in BUDGETS_MBIT:
        limit = budget * 1e6 / 8 / fps
        fitting = [(label, rs) for label, rs in lossless.items()
                   if _mean(rs, "depth_bytes") <= limit]  # fmt: skip
        if fitting:
            label, rs = min(fitting, key=lambda o: _mean(o[1], "encode_ms")
                            + _mean(o[1], "decode_ms"))  # fmt: skip
            lines.append((budget, label, _mean(rs, "depth_bytes"), 0.0, "lossless"))
            continue
        qs = [q for q in sweep if _mean(sweep[q], "depth_bytes") <= limit]
        smallest, rs = min(lossless.items(), key=lambda o: _mean(o[1], "depth_bytes"))
        slower = f"or {smallest} (exact) at {budget * 1e6 / 8 / _mean(rs, 'depth_bytes'):.0f} fps"
        if qs:
            q = max(qs)
            share = 100 * _err(sweep[q], "share_over")
            lines.append(
                (
                    budget,
                    f"jpeg-split q{q} ({share:.1f}% > 1 cm), {slower}",
                    _mean(sweep[q], "depth_bytes"),
                    share,
                    "lossy",
                )
            )
        else:
            lines.append((budget, "none fits", float("nan"), float("nan"), "-"))
    return lines


def run(quick: bool, out: Path) -> list[Row]:
    out.mkdir(parents=True, exist_ok=True)
    frames = load_frames(quick)
    repeats = REPEATS[quick]
    per_setting = {}
    for setting, description, _fps, quality, share in SETTINGS:
        depth_codec, colour_codec = _setting_codecs(description, quality)
        every = max(1, round(1 / share))
        per_setting[setting] = [measure(f, depth_codec, colour_codec, every, repeats)
                                for f in frames]  # fmt: skip
    lossless_cpc = {c.label: [measure(f, c, JpegColour(100), 1, repeats) for f in frames]
                    for c in LOSSLESS}  # fmt: skip
    sweep, lossless = rate_distortion(frames, quick, out)
    error_maps(frames[0], {q: sweep[q][0] for q in (100, 80, 5)}, out)
    loops = {}
    for setting, description, fps, quality, share in SETTINGS:
        if quick and setting not in (1, 4, 9):
            continue
        depth_codec, colour_codec = _setting_codecs(description, quality)
        loops[setting] = run_loopback(
            frames, n_frames=LOOPBACK_FRAMES[quick], fps=fps, timeout_s=LOOPBACK_FRAMES[quick]
            / fps + 5.0, depth_codec=depth_codec, colour_codec=colour_codec,
            every=max(1, round(1 / share)),
        ).summary()  # fmt: skip
    advice = recommend(sweep, lossless)
    detections = system2_on_decoded(frames, out)

    rows, md = (
        [],
        [
            "# Table 6.2 measured (split-plane JPEG depth, JPEG colour)",
            "",
            f"Frames: {', '.join(f.name for f in frames)} (640x480, depth in mm). Times: median of "
            f"{repeats} on this CPU. Error: decoded against sent depth on the setting's points.",
            "",
            "| setting | frame | kB/frame (depth + colour) | Mbit/s | enc ms | dec ms | recon ms | "
            "mean mm | p95 mm | max mm | > 1 cm | spurious | lost | PSNR dB |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ],
    )
    for setting, description, fps, quality, share in SETTINGS:
        results = per_setting[setting]
        kb = _mean(results, "bytes") / 1e3
        mbit = _mean(results, "bytes") * 8 * fps / 1e6
        name = f"setting {setting}: {description} {fps} fps q{quality} {share:.0%}"
        for r in results:
            e = r["error"]
            md.append(
                f"| {setting} {description} {fps} fps q{quality} {share:.0%} | {r['frame']} | "
                f"{r['bytes'] / 1e3:.1f} ({r['depth_bytes'] / 1e3:.1f} + "
                f"{r['colour_bytes'] / 1e3:.1f}) | {r['bytes'] * 8 * fps / 1e6:.1f} | "
                f"{r['encode_ms']:.2f} | {r['decode_ms']:.2f} | {r['reconstruct_ms']:.2f} | "
                f"{e.mean_mm:.2f} | {e.p95_mm:.1f} | {e.max_mm:.0f} | {100 * e.share_over:.2f}% | "
                f"{100 * e.spurious_share:.2f}% | {100 * e.lost_share:.2f}% | {r['psnr']:.1f} |"
            )
        loop = loops.get(setting)
        loop_text = (
            f"; loopback {loop['fps']:.1f}/{fps} fps, latency {loop['latency_ms']['median']:.0f} ms"
            if loop
            else ""
        )
        rows.append(Row(
            "Table 6.2", name,
            f"{description}, {fps} fps, quality {quality}, {share:.0%}; no size, bandwidth or "
            "error reported",
            f"{kb:.0f} kB/frame, {mbit:.1f} Mbit/s; enc {_mean(results, 'encode_ms'):.1f} / "
            f"dec {_mean(results, 'decode_ms'):.1f} / recon "
            f"{_mean(results, 'reconstruct_ms'):.1f} ms{loop_text}",
            _error_text(results),
        ))  # fmt: skip
    md += ["", "## Lossless depth (with q100 JPEG colour, as C-PC), at 30 fps", "",
           "| codec | frame | kB/frame (depth + colour) | Mbit/s at 30 fps | enc ms | dec ms | "
           "exact |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for label, results in lossless_cpc.items():
        for r in results:
            md.append(
                f"| {label} | {r['frame']} | {r['bytes'] / 1e3:.1f} "
                f"({r['depth_bytes'] / 1e3:.1f} + {r['colour_bytes'] / 1e3:.1f}) | "
                f"{r['bytes'] * 8 * 30 / 1e6:.1f} | {r['encode_ms']:.2f} | "
                f"{r['decode_ms']:.2f} | {r['error'].exact} |"
            )
        rows.append(Row(
            "Table 6.2", f"lossless depth: {label} (+ q100 colour)", "not used in the thesis",
            f"{_mean(results, 'bytes') / 1e3:.0f} kB/frame, "
            f"{_mean(results, 'bytes') * 8 * 30 / 1e6:.1f} Mbit/s at 30 fps; enc "
            f"{_mean(results, 'encode_ms'):.1f} / dec {_mean(results, 'decode_ms'):.1f} ms",
            f"exact on every frame: {all(r['error'].exact for r in results)}",
        ))  # fmt: skip
    md += [
        "",
        "## Depth only: split-plane JPEG quality sweep against the lossless codecs",
        "",
        "| codec | mean depth kB | mean mm | > 1 cm | spurious |",
        "|---|---|---|---|---|",
    ]
    for q, results in sweep.items():
        md.append(
            f"| jpeg-split q{q} | {_mean(results, 'depth_bytes') / 1e3:.1f} | "
            f"{_err(results, 'mean_mm'):.2f} | {100 * _err(results, 'share_over'):.2f}% | "
            f"{100 * np.mean([r['error'].spurious_share for r in results]):.2f}% |"
        )
    for label, results in lossless.items():
        md.append(f"| {label} | {_mean(results, 'depth_bytes') / 1e3:.1f} | 0 | 0% | 0% |")

    q100 = sweep[100]
    best_lossless = min(lossless.items(), key=lambda kv: _mean(kv[1], "depth_bytes"))
    rows.append(Row(
        "6.2.1.2 / Fig. 6.2", "is the split-plane JPEG at the highest quality lossless?",
        "'lossless colour and depth image data compression' (Fig. 6.2); JPEG at the highest "
        "quality 'to minimise data loss'",
        f"No: at q100 {100 * _err(q100, 'share_over'):.2f}% of points are off by > 1 cm (max "
        f"{max(r['error'].max_mm for r in q100):.0f} mm: a one-level miss of the upper byte is "
        f"256 mm), {100 * np.mean([r['error'].spurious_share for r in q100]):.2f}% spurious; "
        f"and its depth is {_mean(q100, 'depth_bytes') / 1e3:.0f} kB against "
        f"{_mean(best_lossless[1], 'depth_bytes') / 1e3:.0f} kB for the exact "
        f"{best_lossless[0]}",
        "mean over the frames; the lower byte's 0-255 saw-tooth defeats JPEG",
    ))  # fmt: skip
    md += ["", "## Which depth codec for a link budget (30 fps, mean depth bytes over the "
           "frames; colour extra)", "", "| budget Mbit/s | pick | depth kB | > 1 cm | kind |",
           "|---|---|---|---|---|"]  # fmt: skip
    for budget, label, size, share_over, kind in advice:
        md.append(f"| {budget} | {label} | {size / 1e3:.1f} | {share_over:.2f}% | {kind} |")
    rows.append(Row(
        "6.2.1.2", "depth codec to pick for a link budget at 30 fps",
        "split-plane JPEG for every setting",
        "; ".join(f"{b} Mbit/s: {label}" for b, label, *_ in advice),
        "best measured option that fits the depth alone; lossless whenever it fits",
    ))  # fmt: skip
    if detections is not None:
        md += ["", "## pose System 2 on the sent and decoded depth (labelled scans)", "",
               "| scan | depth | boxes found | ground-truth boxes | centre error mm | phantom |",
               "|---|---|---|---|---|---|"]  # fmt: skip
        for (name, label), d in detections.items():
            md.append(
                f"| {name} | {label} | {d['found']} | {d['gt']} | "
                f"{', '.join(f'{x:.0f}' for x in d['centre_mm'])} | {d['phantom']} |"
            )
        for label, _ in SYSTEM2_CODECS:
            ds = [d for (_, lab), d in detections.items() if lab == label]
            worst = max(float(np.max(d["centre_mm"])) for d in ds)
            worst_text = (f"worst centre error {worst:.0f} mm" if np.isfinite(worst)
                          else "a GT box has no detection")  # fmt: skip
            rows.append(Row(
                "6.2.3 / 5.2.3", f"System 2 boxes on {label} depth (mOSD, GT from labels)",
                "boxes computed from the transmitted clouds, shown in VR",
                f"{sum(d['found'] for d in ds)} boxes for {sum(d['gt'] for d in ds)} GT, "
                f"{sum(d['phantom'] for d in ds)} phantom; {worst_text}",
                "pose.system2 with default options on each scan; phantom: > 5 cm from every GT",
            ))  # fmt: skip
    (out / "table6_2.md").write_text("\n".join(md) + "\n")
    return rows
