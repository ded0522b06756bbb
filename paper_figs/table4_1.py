"""Table 4.1 regenerated: the ablation of the utility, one factor removed at a time.

Case 1 (one pile; `paper_figs._nbv_runs`), every variant run on the same settled piles, start
poses and budget; a factor is removed by setting its weight to 0 (`UtilityWeights.without`),
which makes it neutral in the product of normalised scores. All variants run as one batch (the
weights are per scene). Reported per variant: bricks picked (mean count), map coverage (%), falls
(mean count per run) and whether any run collided. The runs are case 1's evaluation runs
(`EVAL_RUNS`, never tuned on) with the main perceiver (System 1: the robot knows bricks only
from its frames); every variant of a run shares its drop, start and keys, so each variant is
compared with the full utility paired, run by run.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nbv.utility import FACTORS, THESIS_NAMES, UtilityWeights  # noqa: E402
from paper_figs._nbv_runs import (  # noqa: E402
    EVAL_RUNS,
    MAIN_PERCEIVER,
    PERCEIVER_NAMES,
    SETTINGS,
    paired,
    paired_text,
    run_slots,
)
from paper_figs.registry import Row  # noqa: E402

TITLE = "Table 4.1: ablation of the utility factors"
CASE = 1
# Thesis, Table 4.1 (bricks #, map %, falls #, collision); "?" where the source text lost it.
THESIS = {
    "none": ("17", "100", "0", "N"),
    "manipulability": ("14.5", "100", "2", "N"),
    "pick_order": ("13", "100", "? (high)", "N"),
    "travel": ("11", "80", "3", "Y"),
    "info_gain": ("15", "100", "?", "N"),
    "frontier": ("16", "90", "?", "?"),
    "failure": ("?", "60", "?", "N"),
}
VARIANTS = ("none",) + FACTORS


def ablation(out: Path, quick: bool) -> dict:
    """Per variant: bricks picked, final coverage, falls, collided, one entry per run."""
    runs = {v: (1 if quick else 3) for v in VARIANTS}
    if quick:
        runs["none"] = 2  # fills the second batch of four
    full = UtilityWeights()
    slots, weights, owner = [], [], []
    for v in VARIANTS:
        for r in list(EVAL_RUNS)[: runs[v]]:
            slots.append((CASE, r))
            weights.append(full if v == "none" else full.without(v))
            owner.append(v)
    r = run_slots(out, "ablation_eval", slots, "ours", quick, weights=weights)
    owner = np.asarray(owner)
    pick = {v: owner == v for v in VARIANTS}
    return {
        "runs": runs,
        "bricks": int(r["bricks"][0]),
        "picked": {v: r["picked"][:, m].sum(0) for v, m in pick.items()},
        "coverage": {v: r["coverage_percent"][-1, m] for v, m in pick.items()},
        "falls": {v: r["falls"][:, m].sum(0) for v, m in pick.items()},
        "collision": {v: r["collision"][:, m].any(0) for v, m in pick.items()},
    }


def run(quick: bool, out: Path) -> list[Row]:
    out.mkdir(parents=True, exist_ok=True)
    a = ablation(out, quick)
    s = SETTINGS[quick]
    rows = []
    names = ["NONE"] + [THESIS_NAMES[f] for f in FACTORS]
    mean = {
        k: np.array([a[k][v].mean() for v in VARIANTS]) for k in ("picked", "coverage", "falls")
    }
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    for ax, key, label in zip(
        axes,
        ("picked", "coverage", "falls"),
        ("bricks picked (#)", "map coverage (%)", "falls (#)"),
        strict=True,
    ):
        ax.bar(np.arange(len(VARIANTS)), mean[key], color=["#d62728"] + ["#1f77b4"] * 6)
        ax.set_xticks(np.arange(len(VARIANTS)), names, rotation=60, ha="right", fontsize=7)
        ax.set_ylabel(label)
    axes[0].set_title("part removed", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "table4_1.png", dpi=120)
    plt.close(fig)
    for i, (variant, name) in enumerate(zip(VARIANTS, names, strict=True)):
        tb, tm, tf, tc = THESIS[variant]
        ours = (
            f"{mean['picked'][i]:.1f}",
            f"{mean['coverage'][i]:.0f}",
            f"{mean['falls'][i]:.1f}",
            "Y" if a["collision"][variant].any() else "N",
        )
        note = (
            f"case {CASE}, {a['bricks']} bricks, {a['runs'][variant]} run(s) x {s['cycles']} "
            f"cycles, evaluation runs, {PERCEIVER_NAMES[MAIN_PERCEIVER]}"
        )
        if variant != "none":
            n = a["runs"][variant]  # its runs are the full utility's first n, paired
            full_p = np.asarray(a["picked"]["none"][:n], float)
            full_f = np.asarray(a["falls"]["none"][:n], float)
            note += (
                f"; full minus this, bricks #: "
                f"{paired_text(paired(full_p, a['picked'][variant]))}; falls #: "
                f"{paired_text(paired(a['falls'][variant], full_f))} (this minus full)"
            )
        rows.append(
            Row(
                "4.1",
                f"{name} removed: bricks # / map % / falls # / collision",
                f"{tb} / {tm} / {tf} / {tc}",
                " / ".join(ours),
                note,
            )
        )
    full = (
        mean["picked"][0] >= mean["picked"].max(),
        mean["coverage"][0] >= mean["coverage"].max(),
        mean["falls"][0] <= mean["falls"].min(),
        not a["collision"]["none"].any(),
    )
    rows.append(
        Row(
            "4.1",
            "full utility best in every column (bricks, map, falls, no collision)",
            "yes (17, 100, 0, N)",
            " / ".join("yes" if f else "no" for f in full),
        )
    )
    return rows
