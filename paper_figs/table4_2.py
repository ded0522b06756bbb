"""Table 4.2 regenerated: bricks picked and map coverage, ours against the two OctoMap baselines.

Three scenarios like Fig. 4.4 (`paper_figs._nbv_runs`), five runs each (quick: one, two for
case 2), the same scenes, start poses, keys and budget of cycles for every method; mean ±
standard deviation over the runs of the bricks picked (% of the pile) and the map coverage (% of
the pile's top surface the map has held within 5 cm) at the end of the budget.

The robot knows bricks only through its perceiver (`PERCEIVERS`): the main rows are System 1's
on the 480 x 640 depth frame; the tag perceiver (the thesis' AR tags, modelled) and the
object-id oracle (an upper bound, no sensor) follow. Each pick aims at the believed pose and
lifts a brick only where it lands on that brick's true top face (`nbv.grasp`; a brick lying on
the aimed one is met first and lifted when the magnet lands near its centre): pick success is
the share of aimed picks that lifted a brick. Every table is on the evaluation runs
(`EVAL_RUNS`, never tuned on); the development runs (`DEV_RUNS`, on which the loop was tuned)
follow for the main perceiver. Ours against each baseline is a paired difference over every
scene of the three cases (`paired`).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from paper_figs._nbv_runs import (  # noqa: E402
    CASES,
    MAIN_PERCEIVER,
    METHOD_NAMES,
    PERCEIVER_NAMES,
    PERCEIVERS,
    SETTINGS,
    benchmark_records,
    bound_records,
    mean_std,
    paired,
    paired_text,
)
from paper_figs.registry import Row  # noqa: E402

TITLE = "Table 4.2: benchmark test, ours vs OctoMap + gradient frontier vs OctoMap + random"

THESIS = {  # case -> method -> (bricks %, map %)
    1: {
        "ours": ("95 ± 5.0", "100 ± 10"),
        "frontier": ("63 ± 17", "100 ± 5.0"),
        "random": ("45 ± 12", "90 ± 10"),
    },
    2: {
        "ours": ("100 ± 6.0", "82 ± 8.5"),
        "frontier": ("72 ± 8.0", "85 ± 9.0"),
        "random": ("61 ± 12", "71 ± 19"),
    },
    3: {
        "ours": ("100 ± 3.0", "61 ± 3.5"),
        "frontier": ("66 ± 13", "70 ± 16"),
        "random": ("57 ± 6.8", "57 ± 12"),
    },
}


def _figure(res, out: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    width = 0.25
    for j, method in enumerate(METHOD_NAMES):
        b = [res[k][method]["bricks_percent"][-1] for k in CASES]
        c = [res[k][method]["coverage_percent"][-1] for k in CASES]
        x = np.arange(len(CASES)) + (j - 1) * width
        axes[0].bar(x, [v.mean() for v in b], width, yerr=[v.std() for v in b], label=method)
        axes[1].bar(x, [v.mean() for v in c], width, yerr=[v.std() for v in c], label=method)
    for ax, name in zip(axes, ("bricks picked (%)", "map coverage (%)"), strict=True):
        ax.set_xticks(np.arange(len(CASES)), [f"case {k}" for k in CASES])
        ax.set_ylabel(name)
        ax.set_ylim(0, 105)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "table4_2.png", dpi=120)
    plt.close(fig)


def pick_stats(r) -> tuple[int, int, float, int]:
    """Aimed picks, successful ones, the median aim offset (m) of the aimed picks, and the
    successful ones that lifted a brick met above the aimed one (`nbv.grasp.Grasp.early`)."""
    attempted = np.asarray(r["attempted"], bool)
    lifted = np.asarray(r["picked"], bool) & attempted
    offsets = np.asarray(r["pick_offset"])[attempted]
    median = float(np.median(offsets)) if offsets.size else 0.0
    early = int((np.asarray(r["lifted_early"], bool) & lifted).sum())
    return int(attempted.sum()), int(lifted.sum()), median, early


def _rows(res, quick: bool, label: str, section: str) -> list[Row]:
    s = SETTINGS[quick]
    kind = "quick: 6 green bricks" if quick else "20 mixed bricks (Fig. 4.4 stand-ins)"
    rows = []
    for k in CASES:
        for method, name in METHOD_NAMES.items():
            r = res[k][method]
            runs = r["bricks_percent"].shape[1]
            note = f"{label}; {runs} run(s) x {s['cycles']} cycles; {kind}"
            collisions = int(np.asarray(r["collision"]).any(axis=0).sum())
            falls = np.asarray(r["falls"]).sum(0)
            aimed, lifted, offset, early = pick_stats(r)
            phantoms = int(np.asarray(r["phantoms"])[-1].sum())
            thesis_b, thesis_m = THESIS[k][method]
            extra = (
                f"{note}; picks lifted {lifted}/{aimed} aimed ({early} a brick met above the "
                f"aimed one; median aim offset {1000 * offset:.0f} mm); falls per run max "
                f"{int(falls.max())} (total {int(falls.sum())}); runs with a collision: "
                f"{collisions}/{runs}; phantom bricks believed at the end: {phantoms}"
            )
            rows.append(
                Row(
                    f"4.2 case {k}{section}",
                    f"{name}: bricks %",
                    thesis_b,
                    mean_std(r["bricks_percent"][-1]),
                    extra,
                )
            )
            rows.append(
                Row(
                    f"4.2 case {k}{section}",
                    f"{name}: map %",
                    thesis_m,
                    mean_std(r["coverage_percent"][-1]),
                    note,
                )
            )
    ours = np.concatenate([res[k]["ours"]["bricks_percent"][-1] for k in CASES])
    for baseline in ("frontier", "random"):
        other = np.concatenate([res[k][baseline]["bricks_percent"][-1] for k in CASES])
        rows.append(
            Row(
                f"4.2 paired{section}",
                f"ours - {baseline}: bricks % (every scene of the three cases, {label})",
                "ours above both baselines",
                paired_text(paired(ours, other), " points"),
                "same drops, starts, keys and budget for both arms",
            )
        )
    return rows


def _bound_rows(bound, res, quick: bool, label: str, section: str) -> list[Row]:
    """The perfect-knowledge pick bound per case, and the main perceiver's loop against it."""
    s = SETTINGS[quick]
    rows = []
    for k in CASES:
        b = bound[k]
        falls = np.asarray(b["falls"]).sum(0)
        stuck = int((np.asarray(b["brick"]) < 0).sum())
        rows.append(Row(
            f"4.2 case {k}{section}",
            "perfect-knowledge pick bound (no sensor, no views): bricks %",
            THESIS[k]["ours"][0],
            mean_std(b["bricks_percent"][-1]),
            f"{label}; the true poses every cycle, the highest brick the magnet lifts from a "
            f"base pose of the loop's rings, {s['cycles']} picks at most (`nbv.bound`); cycles "
            f"with no such brick: {stuck}; falls per run max {int(falls.max())} (total "
            f"{int(falls.sum())})",
        ))
    ours = np.concatenate([res[k]["ours"]["bricks_percent"][-1] for k in CASES])
    top = np.concatenate([bound[k]["bricks_percent"][-1] for k in CASES])
    rows.append(Row(
        f"4.2 paired{section}",
        f"bound - ours: bricks % (every scene of the three cases, {label})",
        "",
        paired_text(paired(top, ours), " points"),
        "what perception and planning lose against the same piles and budget",
    ))
    return rows


def run(quick: bool, out: Path) -> list[Row]:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for perceiver in PERCEIVERS:
        res = benchmark_records(out, quick, perceiver=perceiver)
        if perceiver == MAIN_PERCEIVER:
            _figure(res, out)
        section = "" if perceiver == MAIN_PERCEIVER else f" ({perceiver})"
        rows += _rows(res, quick, f"{PERCEIVER_NAMES[perceiver]}, evaluation runs", section)
        if perceiver == MAIN_PERCEIVER:
            bound = bound_records(out, quick)
            rows += _bound_rows(bound, res, quick, "evaluation runs", section)
    dev = benchmark_records(out, quick, split="dev", perceiver=MAIN_PERCEIVER)
    rows += _rows(dev, quick, f"{PERCEIVER_NAMES[MAIN_PERCEIVER]}, development runs", " (dev)")
    return rows
