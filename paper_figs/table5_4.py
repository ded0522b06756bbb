"""Table 5.4: PCA eigenvalue ratio of a brick face against its squared length-to-height ratio.

Section 5.3.1.2's three piles of green (0.6 m), blue (1.2 m) and orange (1.8 m) bricks
(`scenes.coloured_piles`), each seen from three viewpoints. For a uniform L x H rectangle the
variances along its axes are `L^2 / 12` and `H^2 / 12`, so `lambda_1 / lambda_2 = (L / H)^2`
(9, 36 and 81 for the bricks' long faces). The thesis reports its ratios within 10 % of that
over nine tests, on the long faces of the bricks.

Frames are the D435's 640x480 (the thesis' sensor) in quick runs too. Two protocols, both
with System 1 run with the pile's colour and brick size:

- **Fully visible long face** (the thesis' setting): among System 1's surfaces in the view
  that pass its rectangle test, the best-scored one that lies on a long (L x H) face which
  the render shows whole. "Whole" is decided from the exact render for this selection only
  (`visible_faces`): every sample of a grid on the face, 1 cm in from its edges, projects to
  a pixel that shows this brick at the sample's depth (within 1 cm). The ratio is compared
  with the model's `(L / H)^2`.
- **System 1's own choice** (no ground truth): the best surface under the complete-face
  rectangle test, and, separately, surfaces that pass only the partial-occlusion test (one
  edge matches a model edge, the other is short, `Surfaces.partial`): their ratio is compared
  with `(w / h)^2` of their visible extents, the rectangle that is actually seen; and System
  1 with `partial_faces="visibility"` (partly hidden faces placed from their unoccluded
  edge), its best surface against its face's ratio.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from paper_figs import _pose_scenes as ps
from paper_figs.registry import Row
from paper_figs.table5_1_5_2 import SIZE, ground_truth_brick, system1_config
from pose import detect_surfaces
from scenes import BRICK_EXTENTS, coloured_piles

TITLE = "Table 5.4: eigenvalue ratio lambda1/lambda2 against (L/H)^2 for three brick classes"
HUES = {0: (100.0, 160.0), 1: (200.0, 250.0), 2: (15.0, 45.0)}  # green, blue, orange
NAMES = ("green", "blue", "orange")


def visible_faces(exact: dict, K: np.ndarray, centre, R, extent, brick: int, inset=0.01):
    """The share of each of the brick's six faces that the exact render shows (camera frame).

    **Arguments:** `exact` (the render: `depth`, `valid`, `object` images), `K` (3x3
    intrinsics), the brick's `centre` (3,), rotation `R` (3x3, columns its axes) and `extent`
    (3,), its object index `brick`, `inset` (m, the sample grid's margin from the edges).

    **Returns:** `float[3, 2]`: for axis `k` and side `s` (`-1`, `+1`), the share of grid
    samples on the face `s R[:, k]` that a pixel shows as this brick at the sample's depth
    (within 1 cm); 0 for faces turned away from the camera.
    """
    depth, valid, obj = (np.asarray(exact[k]) for k in ("depth", "valid", "object"))
    h, w = depth.shape
    obj = obj.reshape(h, w)
    out = np.zeros((3, 2))
    for k in range(3):
        u, v = [j for j in range(3) if j != k]
        gu = np.linspace(-extent[u] / 2 + inset, extent[u] / 2 - inset, 24)
        gv = np.linspace(-extent[v] / 2 + inset, extent[v] / 2 - inset, 8)
        a, b = (x.ravel() for x in np.meshgrid(gu, gv))
        for s, side in enumerate((-1.0, 1.0)):
            n = side * R[:, k]
            face = centre + n * extent[k] / 2
            if n @ face >= 0:  # turned away from the camera at the origin
                continue
            p = face + a[:, None] * R[:, u] + b[:, None] * R[:, v]
            col = np.round(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(int)
            row = np.round(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(int)
            inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (p[:, 2] > 0)
            r, c = np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)
            seen = inside & valid[r, c] & (obj[r, c] == brick)
            seen &= np.abs(depth[r, c] - p[:, 2]) <= 0.01
            out[k, s] = seen.mean()
    return out


def _face_of(normal, R):
    """The brick axis closest to a surface normal (sign-free)."""
    return int(np.argmax(np.abs(R.T @ normal)))


RING = 12  # camera positions per pile, 30 degrees apart
THESIS_VIEWS = (0, 4, 8)  # 120 degrees apart: `coloured_piles(per_pile=3)`'s views
ORDER = THESIS_VIEWS + (2, 6, 10, 1, 3, 5, 7, 9, 11)


def _long_face_seen(exact, K, centres, rots, extents, dims) -> bool:
    """Whether the render shows a long (L x H) face of a brick of this class whole."""
    for g in range(len(centres)):
        if not np.allclose(extents[g], dims):
            continue
        share = visible_faces(exact, K, centres[g], rots[g], extents[g], g)
        long_faces = [k for k in range(3) if not np.isclose(extents[g][k], dims[0])]
        if any(share[k].max() >= 0.99 for k in long_faces):
            return True
    return False


def run(quick: bool, out: Path) -> list[Row]:
    # the D435's 640x480 in quick runs too: at 320x240 the pixels (15 mm at 2.5 m) are
    # coarser than the 1 cm voxels, so the sampling over an oblique face is uneven and few
    # faces are seen whole at that resolution
    h, w = SIZE[False]
    sc = coloured_piles(height=h, width=w, per_pile=RING)
    q = ps.settled_qpos(out, sc, 20)
    rows, full_err, own_err, part_err, vis_err = [], [], [], [], []
    extents = np.asarray(sc.model.extents)
    for pile in range(3):
        dims = tuple(float(x) for x in BRICK_EXTENTS[pile])
        L, H = dims[0], dims[2]
        expected = (L / H) ** 2
        # protocol 1's views: the first three (thesis' views first) whose render shows a long
        # face of this class whole; protocol 2's: the thesis' three
        chosen, looked = [], 0
        for k in ORDER:
            index = RING * pile + k
            exact = ps.exact_frame(out, sc, q, index, "exact")
            K = np.asarray(sc.cameras.K[index], np.float64)
            centres, rots = ps.objects_in_camera(sc, q, index)
            looked += 1
            if _long_face_seen(exact, K, centres, rots, extents, dims):
                chosen.append(k)
            if len(chosen) == 3:
                break
        for k in sorted(set(chosen) | set(THESIS_VIEWS), key=ORDER.index):
            index = RING * pile + k
            exact = ps.exact_frame(out, sc, q, index, "exact")
            (cloud,), _ = ps.noisy_clouds(sc, exact, index, 1, seed=300 + index)
            T_bc = ps.base_from_camera(np.asarray(sc.cameras.T_world_cam[index]))
            cfg = system1_config(T_bc, dims=dims, hue=HUES[pile])
            frame = detect_surfaces(cloud, cfg)
            K = np.asarray(sc.cameras.K[index], np.float64)
            centres, rots = ps.objects_in_camera(sc, q, index)
            s = frame.surfaces
            lam = np.asarray(s.frames.eigenvalues)
            axes = np.asarray(s.frames.axes)
            face_c = np.asarray(s.centre, np.float64)
            score = np.asarray(s.scores)[:, 3]
            label = f"{NAMES[pile]} pile, camera at {45 + 30 * k} deg"
            if k in chosen:
                # protocol 1: the best System 1 rectangle on a fully visible long face
                best, best_score, why = None, -np.inf, ""
                for i in np.nonzero(np.asarray(s.is_rectangle))[0]:
                    g = ground_truth_brick(face_c[i], centres, rots, extents)
                    f = _face_of(axes[i, :, 2], rots[g])
                    if np.isclose(extents[g][f], L):  # an end face (H x H), not L x H
                        continue
                    side = int(rots[g][:, f] @ (face_c[i] - centres[g]) > 0)
                    share = visible_faces(exact, K, centres[g], rots[g], extents[g], g)[f, side]
                    if share >= 0.99 and score[i] > best_score:
                        best, best_score = i, score[i]
                        why = f"brick {g}, {100 * share:.0f} % seen"
                if best is None:
                    full_err.append(np.inf)
                    rows.append(
                        Row(
                            "5.4",
                            f"{label}: fully visible long face",
                            "within 10 %",
                            "no System 1 rectangle on the fully visible long faces",
                            "",
                        )
                    )
                else:
                    ratio = lam[best, 0] / lam[best, 1]
                    err = abs(ratio - expected) / expected
                    full_err.append(err)
                    rows.append(
                        Row(
                            "5.4",
                            f"{label}: lambda1/lambda2 vs (L/H)^2, fully visible long face",
                            "within 10 %",
                            f"{ratio:.1f} vs {expected:.0f} ({100 * err:.0f} %)",
                            f"face {float(s.width[best]):.2f} x {float(s.height[best]):.2f} m, "
                            + why,
                        )
                    )
            if k in THESIS_VIEWS:
                # protocol 2: System 1's own choice, against the model face it matched
                if bool(frame.best.found):
                    i = int(frame.best.index)
                    wd, ht = float(frame.best.width), float(frame.best.height)
                    faces = [(dims[0], dims[2]), (dims[1], dims[2])]
                    a, b = min(faces, key=lambda f: abs(f[0] - wd) + abs(f[1] - ht))
                    own_err.append(abs(lam[i, 0] / lam[i, 1] - (a / b) ** 2) / (a / b) ** 2)
                else:
                    own_err.append(np.inf)
                # System 1 that also places partly hidden faces: its choice against (L/H)^2
                vis = detect_surfaces(
                    cloud,
                    system1_config(T_bc, dims=dims, hue=HUES[pile], partial_faces="visibility"),
                )
                if bool(vis.best.found):
                    i = int(vis.best.index)
                    wd, ht = float(vis.best.width), float(vis.best.height)
                    lv = np.asarray(vis.surfaces.frames.eigenvalues)[i]
                    hidden = bool(vis.surfaces.placed[i])
                    a, b = (L, H) if hidden or wd > 1.5 * ht else (dims[1], dims[2])
                    vis_err.append((abs(lv[0] / lv[1] - (a / b) ** 2) / (a / b) ** 2, hidden))
                else:
                    vis_err.append((np.inf, False))
                # partial-occlusion test: the visible rectangle's own ratio
                for i in np.nonzero(np.asarray(s.partial))[0]:
                    wd, ht = float(s.width[i]), float(s.height[i])
                    part_err.append(abs(lam[i, 0] / lam[i, 1] - (wd / ht) ** 2) / (wd / ht) ** 2)
        rows.append(
            Row(
                "5.4",
                f"{NAMES[pile]} pile: views with a long face seen whole",
                "3",
                f"{len(chosen)} of the {looked} looked at",
                f"a ring of {RING} camera positions 2.5 m out; the thesis' three first",
            )
        )
    full = np.asarray(full_err)
    rows.append(
        Row(
            "5.4",
            "tests within 10 % of (L/H)^2, fully visible long faces",
            "9 of 9",
            f"{int(np.sum(full <= 0.10))} of {len(full)}",
            f"median error {100 * np.median(full[np.isfinite(full)]):.0f} %; views and faces "
            "chosen by visibility in the render (selection only)"
            if np.isfinite(full).any()
            else "",
        )
    )
    own = np.asarray(own_err)
    rows.append(
        Row(
            "5.4",
            "thesis' views, System 1's best surface within 10 % of its model face's ratio",
            "",
            f"{int(np.sum(own <= 0.10))} of {len(own)}",
            "no ground truth: partly hidden faces count; end faces against (W/H)^2 = 1",
        )
    )
    ve = np.asarray([e for e, _ in vis_err])
    n_hidden = sum(h for _, h in vis_err)
    rows.append(
        Row(
            "5.4",
            "thesis' views, System 1 placing partly hidden faces: best within 10 % of its face's",
            "",
            f"{int(np.sum(ve <= 0.10))} of {len(ve)}",
            f"{n_hidden} of them partly hidden (their visible part is shorter than L, so their "
            "ratio is below (L/H)^2)",
        )
    )
    rows.append(
        Row(
            "5.4",
            "thesis' views, partly hidden faces (partial-occlusion test): within 10 % of (w/h)^2",
            "",
            f"{int(np.sum(np.asarray(part_err) <= 0.10))} of {len(part_err)}",
            "w, h: the surface's visible extents; such a face is not a (L/H)^2 test"
            + (f"; median error {100 * np.median(part_err):.0f} %" if part_err else ""),
        )
    )
    return rows
