"""Fig. 4.6 analog (thesis §4.3.2.1): a pile of bricks mapped, one brick lifted, the map updated.

The thesis maps a real brick pile with its dynamic GPIS (initialise on the original scene,
update with one frame after a brick is removed), compares the signed distances with GPisMap
fed the second frame directly and with OctoMap (leaf 0.03 m), and finds ours as good as the
first and better than OctoMap. Real data are not available, so the pile here is analytic
(`paper_figs._analytic_scenes.box_pile`: eight 0.20 x 0.10 x 0.06 m bricks on the ground, ray
cast exactly) and the truth is the exact signed distance of the scene after the lift. Compared:

- *dynamic*: our map, with the 2.5D free-space removal test, its tolerance from the frames'
  noise (`gpis_jax.sensor_margins`: the frames are exact, so its 2 mm floor);
- *static*: the same fusion without removal, as GPisMap (points are only ever merged/added);
- *fresh*: a map of the after-lift frames alone (the thesis' "GPisMap fed step 2");
- *OctoMap*: `pyoctomap` with leaf 0.03 m and ray-cast free-space updates
  (`insertPointCloud`), its signed distance from the occupancy grid (Euclidean distance
  transforms of occupied and free voxels, interpolated trilinearly).

Measured on probes of the after-lift scene: the mean absolute signed-distance error near the
remaining surfaces (probes at -1, 0, +1 cm along the true normal of visible surface points)
and at the lifted brick's place, and the share of probes on the lifted brick (its faces away
from any remaining surface by > 2 cm) still read as surface after one and after two frames:
|d| < 1 cm for the GPIS maps, an occupied voxel for OctoMap (GPisMap, i.e. *static*: 100 %).

**Removal trials** (the issue's complete-removal targets): the share of the moved brick's
probes read as surface after one and two frames, among the probes those frames showed to be
free space (the exact after-frame's ray at a probe's pixel passes behind it: a frame removes
only what it sees), and the largest share of the static surface
(mapped points more than 1 cm from the moved brick's old box) that one frame's test removes, for
the dynamic map with the sensor's tolerance and with `FusionConfig`'s fixed default (1 cm + 1 %
of the depth), on this scene and on a second one not used to choose anything
(`paper_figs._analytic_scenes.slide_pile`: another layout, a brick slid rather than lifted),
with exact frames and with `scenes.D435`'s depth noise (`scenes.depth_sigma`, σ = 1 mm +
0.01 z², its 1 mm steps; no dropouts) on every frame, the tolerance then `sensor_margins` of
the same model.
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
    FusionConfig,
    Matern32,
    create_map,
    free_space_test,
    integrate,
    nearest_surface,
    query_map,
    sensor_margins,
)
from optional_extras import require  # noqa: E402
from paper_figs._analytic_scenes import (  # noqa: E402
    Scene,
    add_depth_noise,
    box_pile,
    camera_rays,
    intrinsics,
    look_at,
    render_depth,
    sample_box_surface,
    sdf,
    slide_pile,
)
from paper_figs.registry import Row  # noqa: E402
from scenes import D435, depth_sigma  # noqa: E402

TITLE = "Fig. 4.6 analog: dynamic GPIS vs static fusion vs OctoMap after a brick is lifted"
LOWER, UPPER = np.array([-0.42, -0.3, -0.06]), np.array([0.42, 0.3, 0.22])
TARGET = (0.0, 0.0, 0.05)
INIT_EYES = [(0.55, -0.5, 0.45), (-0.55, -0.5, 0.45), (0.0, 0.6, 0.5)]
AFTER_EYES = [(0.45, -0.55, 0.5), (-0.3, 0.55, 0.5)]
SURFACE_TOL = 0.01  # |d| below this reads as surface
OCTO_LEAF = 0.03
SETTINGS = {
    True: dict(width=160, height=120, probes=600),
    False: dict(width=640, height=480, probes=3000),
}


EXACT = FusionConfig(**sensor_margins(0.0, 0.0))  # exact frames: the 2 mm floor
NOISY = FusionConfig(**sensor_margins(D435.sigma_0, D435.sigma_z2))


def frames(scene, eyes, K, shape, noise_seed=None):
    """Depth frames of `scene` from `eyes`; with `noise_seed`, D435 noise on each (module
    docstring)."""
    rng = None if noise_seed is None else np.random.default_rng(noise_seed)
    out = []
    for eye in eyes:
        T = look_at(eye, TARGET)
        depth = render_depth(scene, K, shape, T)
        if rng is not None:
            noisy = add_depth_noise(depth, depth_sigma(D435, depth), rng)
            depth = np.round(noisy / D435.quantum) * D435.quantum
        out.append((depth, T))
    return out


def removal_trial(before, after_scene, moved, K, shape, config, noise_seed, n):
    """Per after-frame, the share of the moved brick's probes read as surface among those the
    after-frames so far showed to be free space (their exact depth passes behind the probe),
    and the largest share of static mapped points one after-frame's removal test flags (module
    docstring)."""
    init = frames(before, INIT_EYES, K, shape, noise_seed)
    exact = frames(after_scene, AFTER_EYES, K, shape)
    after = exact if noise_seed is None else frames(after_scene, AFTER_EYES, K, shape,
                                                     noise_seed + 1)
    _, lifted = probes(after_scene, exact, moved, K, np.random.default_rng(0), n)
    m = new_map()
    for depth, T in init:
        m, _ = integrate(m, depth, K, T, config=config)
    seen = np.asarray(m.points)[np.asarray(m.valid)]
    lifted = lifted[require("scipy.spatial").cKDTree(seen).query(lifted)[0] < float(m.leaf)]
    brick = Scene((moved,))
    shown = np.zeros(len(lifted), bool)
    shares, static_share = [], 0.0
    for (depth, T), (truth, _) in zip(after, exact, strict=True):
        static = np.asarray(m.valid) & (sdf(brick, np.asarray(m.points)) > 0.01)
        flagged = free_space_test(
            m.points, static, depth, K, T, margin=config.margin, relative=config.relative,
            quadratic=config.quadratic, window=config.window, min_depth=config.min_depth,
            max_depth=config.max_depth,
        )
        static_share = max(static_share, float(np.sum(flagged) / max(np.sum(static), 1)))
        m, _ = integrate(m, depth, K, T, config=config)
        shown |= np.asarray(free_space_test(lifted, np.ones(len(lifted), bool), truth, K, T,
                                            margin=0.0, relative=0.0, window=0))
        read = np.abs(gpis_distance(m, lifted[shown])) < SURFACE_TOL
        shares.append((float(np.mean(read)) if shown.any() else 0.0, int(shown.sum())))
    return shares, static_share, len(lifted)


def new_map():
    return create_map(
        LOWER,
        UPPER,
        kernel=Matern32(0.04),
        field=ClassicField(),
        cell=0.05,
        leaf_per_cell=4,
        max_points=16384,
        max_clusters=2048,
        cluster_points=24,
        refit_batch=128,
        query_block=64,
        dtype=jnp.float64,
    )


def gpis_distance(m, x, batch=4096):
    out = []
    for i in range(0, len(x), batch):
        part = x[i : i + batch]
        pad = np.concatenate([part, np.zeros((batch - len(part), 3))])
        out.append(np.asarray(query_map(m, pad).distance)[: len(part)])
    return np.concatenate(out)


class OctoMapBaseline:
    """pyoctomap with ray-cast updates; signed distance from its occupancy grid."""

    def __init__(self, leaf=OCTO_LEAF):
        self.octomap = require("pyoctomap")
        self.tree = self.octomap.OcTree(leaf)
        self.leaf = leaf

    def insert(self, depth, K, T):
        o, d = camera_rays(K, depth.shape, T)
        ok = depth > 0
        points = (o + depth[..., None] * d)[ok]
        self.tree.insertPointCloud(
            np.ascontiguousarray(points, np.float64), np.asarray(o, np.float64)
        )

    def occupied(self, x):
        out = np.zeros(len(x), bool)
        for i, p in enumerate(np.asarray(x, np.float64)):
            node = self.tree.search(p)
            out[i] = node is not None and self.tree.isNodeOccupied(node)
        return out

    def signed_distance(self, x):
        ndi = require("scipy.ndimage")
        shape = np.ceil((UPPER - LOWER) / self.leaf).astype(int) + 1
        centres = LOWER + self.leaf * np.stack(np.indices(shape), -1).reshape(-1, 3)
        occ = self.occupied(centres).reshape(shape)
        outside = ndi.distance_transform_edt(~occ) * self.leaf - self.leaf / 2
        inside = ndi.distance_transform_edt(occ) * self.leaf - self.leaf / 2
        grid = np.where(occ, -inside, outside)
        coords = ((np.asarray(x) - LOWER) / self.leaf).T
        return ndi.map_coordinates(grid, coords, order=1, mode="nearest")


METRIC_OFFSETS = (-0.02, -0.01, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5)


def metric_rows(m, scene, rng, n):
    """The metric distance of the mapped pile (`gpis_jax.nearest_surface` over the known ground
    `z = 0`) and the classic field, against the exact signed distance, at probes offset along
    the true normal of `n` mapped points (the issue's targets: 5 mm within 5 cm, 10 % of the
    distance to 0.5 m)."""
    pts = np.asarray(m.points)[np.asarray(m.valid)]
    p = pts[rng.choice(len(pts), size=min(n, len(pts)), replace=False)]
    normal = true_normals(scene, p, 1e-6)
    rows = []
    for off in METRIC_OFFSETS:
        x = p + off * normal
        truth = sdf(scene, x)
        err = np.abs(np.asarray(nearest_surface(m, x, ground_z=0.0).distance) - truth)
        inside = np.all((x > LOWER) & (x < UPPER), axis=1)
        field = np.abs(gpis_distance(m, x[inside]) - truth[inside]) if inside.any() else None
        rel = err / np.maximum(np.abs(truth), 1e-3)
        rows.append(Row(
            "metric distance",
            f"nearest-surface distance error at {100 * off:+.0f} cm (pile, known ground)",
            "<= 5 mm within 5 cm, <= 10 % of d to 0.5 m (issue)",
            f"{1e3 * np.mean(err):.1f} mm" + (f" ({100 * np.mean(rel):.2f} % of d)"
                                              if abs(off) > 0.05 else ""),
            f"p95 {1e3 * np.quantile(err, 0.95):.1f} mm over {len(p)} probes; the classic "
            + (f"field errs {1e3 * np.mean(field):.1f} mm at the {inside.sum()} inside the map"
               if field is not None else "field has no probe inside the map"),
        ))
    return rows


def true_normals(scene, p, eps):
    """Unit gradients of the scene's exact signed distance at `p` (central differences)."""
    grad = np.stack(
        [(sdf(scene, p + eps * e) - sdf(scene, p - eps * e)) / (2 * eps) for e in np.eye(3)], 1
    )
    return grad / np.linalg.norm(grad, axis=1, keepdims=True)


def probes(scene, after, brick, K, rng, n):
    """Near-surface probes (on surfaces the after frames see, ±1 cm) and lifted-brick probes."""
    pts = []
    for depth, T in after:
        o, d = camera_rays(K, depth.shape, T)
        ok = depth > 0
        p = (o + depth[..., None] * d)[ok]
        inside = np.all((p > LOWER + 0.02) & (p < UPPER - 0.02), axis=1)
        pts.append(p[inside])
    p = np.concatenate(pts)
    p = p[rng.choice(len(p), size=min(n, len(p)), replace=False)]
    nrm = true_normals(scene, p, 1e-5)
    near = np.concatenate([p + off * nrm for off in (-0.01, 0.0, 0.01)])
    q, _ = sample_box_surface(brick, 4 * n, rng)
    lifted = q[sdf(scene, q) > 0.02][:n]
    return near, lifted


def run(quick: bool, out: Path) -> list[Row]:
    with jax.enable_x64(True):  # millimetre errors want float64; scoped to this experiment
        return _run(quick, out)


def _run(quick: bool, out: Path) -> list[Row]:
    cfg = SETTINGS[quick]
    shape = (cfg["height"], cfg["width"])
    K = intrinsics(cfg["width"], cfg["height"], 60.0)
    pile, index = box_pile()
    brick = pile.primitives[index]
    after_scene = pile.without(index)
    init = frames(pile, INIT_EYES, K, shape)
    after = frames(after_scene, AFTER_EYES, K, shape)
    rng = np.random.default_rng(0)
    near, lifted = probes(after_scene, after, brick, K, rng, cfg["probes"])
    lifted_all = lifted
    truth_near = sdf(after_scene, near)

    configs = {"dynamic": EXACT, "static": FusionConfig(remove=False)}
    maps, seconds = {}, []
    for name, config in configs.items():
        m = new_map()
        for depth, T in init:
            m, _ = integrate(m, depth, K, T, config=config)
        maps[name] = [m]
        for depth, T in after:
            start = time.perf_counter()
            m, _ = integrate(m, depth, K, T, config=config)
            jax.block_until_ready(m.points)
            seconds.append(time.perf_counter() - start)
            maps[name].append(m)
    fresh = new_map()
    for depth, T in after:
        fresh, _ = integrate(fresh, depth, K, T)
    octo = OctoMapBaseline()
    octo_lifted = []
    for depth, T in init:
        octo.insert(depth, K, T)
    for depth, T in after:
        octo.insert(depth, K, T)
        octo_lifted.append(octo.occupied(lifted))

    # Only the lifted brick's faces the initial views saw (within a leaf of a mapped point).
    seen = maps["static"][0]
    seen_points = np.asarray(seen.points)[np.asarray(seen.valid)]
    kd = require("scipy.spatial").cKDTree(seen_points)
    lifted = lifted[kd.query(lifted)[0] < float(seen.leaf)]
    truth_lifted = sdf(after_scene, lifted)
    octo_lifted = [o[kd.query(lifted_all)[0] < float(seen.leaf)] for o in octo_lifted]
    est = {
        name: (gpis_distance(ms[-1], near), gpis_distance(ms[-1], lifted))
        for name, ms in maps.items()
    }
    est["fresh"] = (gpis_distance(fresh, near), gpis_distance(fresh, lifted))
    est["OctoMap"] = (octo.signed_distance(near), octo.signed_distance(lifted))
    err = {k: (np.abs(v[0] - truth_near), np.abs(v[1] - truth_lifted)) for k, v in est.items()}
    surface = {
        name: [float(np.mean(np.abs(gpis_distance(m, lifted)) < SURFACE_TOL)) for m in ms[1:]]
        for name, ms in maps.items()
    }
    surface["OctoMap"] = [float(np.mean(o)) for o in octo_lifted]

    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(12, 4.2))
    names = list(err)
    ax_a.boxplot([1e3 * err[k][0] for k in names], tick_labels=names, showfliers=False)
    ax_a.set(
        ylabel="|signed distance error| (mm)", title="near the remaining surfaces (-1, 0, +1 cm)"
    )
    x = np.arange(len(surface))
    for i, step in enumerate(("after 1 frame", "after 2 frames")):
        ax_b.bar(x + (i - 0.5) * 0.35, [100 * surface[k][i] for k in surface], 0.35, label=step)
    ax_b.set(
        xticks=x,
        xticklabels=list(surface),
        ylabel="% of probes read as surface",
        title="probes on the lifted brick",
    )
    ax_b.legend()
    fig.tight_layout()
    fig.savefig(out / "fig4_6.png", dpi=120)
    plt.close(fig)

    rows = metric_rows(maps["static"][0], pile, np.random.default_rng(1), cfg["probes"])
    thesis_err = {
        "dynamic": "insignificant vs GPisMap on step 2 (Fig. 4.6e)",
        "static": "(GPisMap keeps the brick)",
        "fresh": "reference (GPisMap, step 2)",
        "OctoMap": "worse than dynamic GPIS (Fig. 4.6e)",
    }
    for k in names:
        rows.append(
            Row(
                "4.6e",
                f"mean |SDF error| near surfaces, {k}",
                thesis_err[k],
                f"{1e3 * np.mean(err[k][0]):.2f} mm",
                f"at the lifted brick: {1e3 * np.mean(err[k][1]):.1f} mm",
            )
        )
    thesis_share = {
        "dynamic": "goal 0 % after one frame",
        "static": "100 % (GPisMap)",
        "OctoMap": "(not in the thesis)",
    }
    for k, (one, two) in surface.items():
        rows.append(
            Row(
                "4.6c",
                f"lifted-brick probes read as surface, {k}",
                thesis_share[k],
                f"{100 * one:.0f} % / {100 * two:.0f} %",
                "after 1 / 2 frames",
            )
        )
    lift, slide = (pile, after_scene, brick), slide_pile()
    trials = {
        ("Fig. 4.6 pile, lifted", "exact", "sensor"): (lift, EXACT, None),
        ("Fig. 4.6 pile, lifted", "exact", "fixed"): (lift, FusionConfig(), None),
        ("second pile, slid", "exact", "sensor"): (slide, EXACT, None),
        ("second pile, slid", "exact", "fixed"): (slide, FusionConfig(), None),
        ("Fig. 4.6 pile, lifted", "D435", "sensor"): (lift, NOISY, 10),
        ("Fig. 4.6 pile, lifted", "D435", "fixed"): (lift, FusionConfig(), 10),
        ("second pile, slid", "D435", "sensor"): (slide, NOISY, 10),
    }
    for (scene_name, frames_kind, tol), ((before, after_s, moved), config, seed) in trials.items():
        ((one, n_one), (two, n_two)), static_share, n_probes = removal_trial(
            before, after_s, moved, K, shape, config, seed, cfg["probes"]
        )
        tol_text = "sensor's tolerance" if tol == "sensor" else "fixed 1 cm + 1 %"
        rows.append(
            Row(
                "4.6c",
                f"removal: {scene_name}, {frames_kind} frames, {tol_text}",
                "goal 0 % after one frame; <= 0.5 % static removed",
                f"{100 * one:.1f} % / {100 * two:.1f} %",
                f"of the moved brick's probes the frames showed free ({n_one} / {n_two} of "
                f"{n_probes}), read as surface after 1 / 2 frames; static surface removed by "
                f"one frame: at most {100 * static_share:.2f} %",
            )
        )
    rows.append(
        Row(
            "4.6",
            "dynamic map update time per frame (CPU)",
            "(not reported)",
            f"{np.median(seconds):.2f} s",
            f"{cfg['width']}x{cfg['height']} frames",
        )
    )
    return rows
