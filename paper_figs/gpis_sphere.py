"""GPIS accuracy on a sphere (GPisMap's benchmark, Lee et al. 2019; thesis §4.2.1's map).

A sphere of radius 0.1 m is seen by 8 depth cameras at 0.6 m (azimuths 45° apart, elevations
alternating ±30°), ray cast analytically (`paper_figs._analytic_scenes`), and fused into the
clustered map (`gpis_jax.fusion.integrate`) with the classic field (GPisMap's) and with
log-GPIS. Measured:

- the zero-crossing radius along rays from the centre: RMSE against 0.1 m (GPisMap: 0.23 mm);
- the median angle between the map's normal and the true normal on the surface (GPisMap:
  0.7°);
- the field (signed distance) error at ±1 and ±2 cm from the surface along the normal, for the
  classic field (metric only near the surface) and log-GPIS;
- the metric distance's error (`gpis_jax.nearest_surface`: the signed distance to the map's
  nearest fused point) from -5 cm to +50 cm along the normal, on the classic map.

Quick mode: 160 x 120 frames and 24 training points per cluster (full: 640 x 480, the size of
GPisMap's experiment, and 32), fewer rays.
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from gpis_jax import (  # noqa: E402
    ClassicField,
    LogField,
    Matern32,
    create_map,
    integrate,
    nearest_surface,
    query_map,
)
from paper_figs._analytic_scenes import (  # noqa: E402
    Scene,
    Sphere,
    intrinsics,
    orbit_views,
    render_depth,
    sample_sphere_surface,
)
from paper_figs.registry import Row  # noqa: E402

TITLE = "GPIS on a sphere (r = 0.1 m, 8 views at 0.6 m): zero-crossing radius, normals, field"
SPHERE = Sphere((0.0, 0.0, 0.0), 0.1)
OFFSETS = (-0.02, -0.01, 0.01, 0.02)
# where the metric distance (`gpis_jax.nearest_surface`) is read: near, and far off the surface
METRIC_OFFSETS = (-0.05, -0.02, -0.01, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5)
SETTINGS = {
    True: dict(width=160, height=120, rays=300, cluster_points=24),
    False: dict(width=640, height=480, rays=2000, cluster_points=32),
}


def build_map(field, frames, K, cluster_points):
    m = create_map(
        [-0.16] * 3,
        [0.16] * 3,
        kernel=Matern32(0.04),
        field=field,
        cell=0.05,
        leaf_per_cell=4,
        max_points=8192,
        max_clusters=1024,
        cluster_points=cluster_points,
        refit_batch=96,
        query_block=64,
        dtype=jnp.float64,
    )
    seconds = []
    for depth, T in frames:
        start = time.perf_counter()
        m, _ = integrate(m, depth, K, T)
        jax.block_until_ready(m.points)
        seconds.append(time.perf_counter() - start)
    return m, seconds


def distance(m, x, batch=8192):
    """Signed distances of the map at `x` (N, 3), in fixed-size batches (one compile)."""
    out = []
    for i in range(0, len(x), batch):
        part = x[i : i + batch]
        pad = np.concatenate([part, np.zeros((batch - len(part), 3))])
        out.append(query_map(m, pad))
    return type(out[0])(
        *(np.concatenate([np.asarray(o[k]) for o in out])[: len(x)] for k in range(len(out[0])))
    )


def zero_crossings(m, directions, r_lo=0.08, r_hi=0.12, step=0.001, iterations=20):
    """The zero of the distance along each ray from the centre nearest to r = 0.1 (NaN if none).

    A scan at `step` brackets the sign change, bisection refines it.
    """
    radii = np.arange(r_lo, r_hi + step / 2, step)
    d = distance(m, (directions[:, None, :] * radii[None, :, None]).reshape(-1, 3)).distance
    d = d.reshape(len(directions), len(radii))
    change = (d[:, :-1] <= 0) & (d[:, 1:] > 0)
    centre = np.abs(radii[:-1] - SPHERE.radius)
    score = np.where(change, centre[None, :], np.inf)
    k = np.argmin(score, axis=1)
    found = np.isfinite(score[np.arange(len(k)), k])
    lo, hi = radii[k], radii[k + 1]
    for _ in range(iterations):
        mid = (lo + hi) / 2
        inside = distance(m, directions * mid[:, None]).distance <= 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return np.where(found, (lo + hi) / 2, np.nan)


def evaluate(m, rng, rays):
    directions = rng.standard_normal((rays, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radius = zero_crossings(m, directions)
    p, n = sample_sphere_surface(SPHERE, rays, rng)
    s = distance(m, p)
    angle = np.degrees(np.arccos(np.clip(np.sum(s.normal * n, 1), -1, 1)))
    field = {off: distance(m, p + off * n).distance - off for off in OFFSETS}
    metric = {
        off: float(np.mean(np.abs(np.asarray(nearest_surface(m, p + off * n).distance) - off)))
        for off in METRIC_OFFSETS
    }
    return dict(
        metric=metric,
        rmse=float(np.sqrt(np.nanmean((radius - SPHERE.radius) ** 2))),
        found=float(np.mean(np.isfinite(radius))),
        normal=float(np.median(angle)),
        field={off: float(np.mean(np.abs(e))) for off, e in field.items()},
    )


def equator_slice(m, n=121):
    xs = np.linspace(-0.15, 0.15, n)
    grid = np.stack(np.meshgrid(xs, xs, indexing="xy"), -1).reshape(-1, 2)
    s = distance(m, np.concatenate([grid, np.zeros((len(grid), 1))], 1))
    return xs, s.distance.reshape(n, n), s.variance.reshape(n, n)


def run(quick: bool, out: Path) -> list[Row]:
    with jax.enable_x64(True):  # millimetre errors want float64; scoped to this experiment
        return _run(quick, out)


def _run(quick: bool, out: Path) -> list[Row]:
    cfg = SETTINGS[quick]
    shape = (cfg["height"], cfg["width"])
    K = intrinsics(cfg["width"], cfg["height"], 60.0)
    scene = Scene((SPHERE,))
    frames = [(render_depth(scene, K, shape, T), T) for T in orbit_views(SPHERE.centre, 0.6, 8)]
    results, slices, times = {}, {}, {}
    for name, field in (("classic", ClassicField()), ("log-GPIS", LogField())):
        m, seconds = build_map(field, frames, K, cfg["cluster_points"])
        results[name] = evaluate(m, np.random.default_rng(0), cfg["rays"])
        slices[name] = equator_slice(m)
        times[name] = seconds

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for ax, name in zip(axes[:2], slices, strict=True):
        xs, d, var = slices[name]
        im = ax.imshow(
            np.clip(d, -0.05, 0.05),
            extent=(xs[0], xs[-1], xs[0], xs[-1]),
            origin="lower",
            cmap="RdBu",
        )
        ax.contour(xs, xs, d, levels=[0.0], colors="k", linewidths=1)
        ax.add_patch(plt.Circle((0, 0), SPHERE.radius, fill=False, ls="--", color="g"))
        ax.set_title(f"{name}: signed distance, z = 0 (dashed: truth)")
        fig.colorbar(im, ax=ax, shrink=0.8)
    ax = axes[2]
    width = 0.35
    x = np.arange(len(OFFSETS))
    for i, name in enumerate(results):
        ax.bar(
            x + (i - 0.5) * width,
            [1e3 * results[name]["field"][o] for o in OFFSETS],
            width,
            label=name,
        )
    ax.set(
        xticks=x,
        xticklabels=[f"{100 * o:+.0f} cm" for o in OFFSETS],
        yscale="log",
        ylabel="mean |distance error| (mm)",
        title="field error off the surface",
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "gpis_sphere.png", dpi=120)
    plt.close(fig)

    size = f"{cfg['width']}x{cfg['height']}"
    rows = []
    for name, r in results.items():
        rows.append(
            Row(
                "GPisMap sphere",
                f"zero-crossing radius RMSE, {name}",
                "0.23 mm (GPisMap)",
                f"{1e3 * r['rmse']:.3f} mm",
                f"{100 * r['found']:.0f} % of "
                f"{cfg['rays']} rays cross zero; {size} noise-free frames, "
                f"{cfg['cluster_points']} points per cluster",
            )
        )
        rows.append(
            Row(
                "GPisMap sphere",
                f"median normal error, {name}",
                "0.7° (GPisMap)",
                f"{r['normal']:.2f}°",
            )
        )
        for off in OFFSETS:
            rows.append(
                Row(
                    "GPisMap sphere",
                    f"field error at {100 * off:+.0f} cm, {name}",
                    "classic field metric only within a few mm (issue)",
                    f"{1e3 * r['field'][off]:.2f} mm",
                )
            )
    for off, err in results["classic"]["metric"].items():
        rows.append(
            Row(
                "GPisMap sphere",
                f"metric distance error at {100 * off:+.0f} cm (nearest fused point)",
                "<= 5 mm within 5 cm, <= 10 % of d to 0.5 m (issue)",
                f"{1e3 * err:.2f} mm ({100 * err / abs(off):.2f} % of d)",
                "`gpis_jax.nearest_surface` of the classic map, mean over the surface samples",
            )
        )
    first, rest = times["classic"][0], np.median(times["classic"][1:])
    rows.append(
        Row(
            "GPisMap sphere",
            f"fusion time per {size} frame (CPU, classic)",
            "1.8 s per 640x480 frame (GPisMap, 2-core CPU)",
            f"{rest:.2f} s",
            f"first frame {first:.1f} s including compilation",
        )
    )
    return rows
