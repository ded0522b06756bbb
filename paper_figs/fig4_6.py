"""Fig. 4.6 analog (thesis §4.3.2.1): a pile of bricks mapped, one brick lifted, the map updated.

The thesis maps a real brick pile with its dynamic GPIS (initialise on the original scene,
update with one frame after a brick is removed), compares the signed distances with GPisMap
fed the second frame directly and with OctoMap (leaf 0.03 m), and finds ours as good as the
first and better than OctoMap. Real data are not available, so the pile here is analytic
(`paper_figs._analytic_scenes.box_pile`: eight 0.20 x 0.10 x 0.06 m bricks on the ground, ray
cast exactly) and the truth is the exact signed distance of the scene after the lift. Compared:

- *dynamic*: our map, with the 2.5D free-space removal test (`FusionConfig(remove=True)`);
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

from gpis_jax import ClassicField, FusionConfig, Matern32, create_map, integrate, query_map  # noqa: E402
from optional_extras import require  # noqa: E402
from paper_figs._analytic_scenes import (  # noqa: E402
    box_pile,
    camera_rays,
    intrinsics,
    look_at,
    render_depth,
    sample_box_surface,
    sdf,
)
from paper_figs.registry import Row  # noqa: E402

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


def frames(scene, eyes, K, shape):
    out = []
    for eye in eyes:
        T = look_at(eye, TARGET)
        out.append((render_depth(scene, K, shape, T), T))
    return out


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


def probes(scene, after, brick, K, rng, n):
    """Near-surface probes (on surfaces the after frames see, ±1 cm) and lifted-brick probes."""
    pts, nrm = [], []
    for depth, T in after:
        o, d = camera_rays(K, depth.shape, T)
        ok = depth > 0
        p = (o + depth[..., None] * d)[ok]
        inside = np.all((p > LOWER + 0.02) & (p < UPPER - 0.02), axis=1)
        pts.append(p[inside])
    p = np.concatenate(pts)
    p = p[rng.choice(len(p), size=min(n, len(p)), replace=False)]
    eps = 1e-5
    grad = np.stack(
        [(sdf(scene, p + eps * e) - sdf(scene, p - eps * e)) / (2 * eps) for e in np.eye(3)], 1
    )
    nrm = grad / np.linalg.norm(grad, axis=1, keepdims=True)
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

    configs = {"dynamic": FusionConfig(), "static": FusionConfig(remove=False)}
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

    rows = []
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
