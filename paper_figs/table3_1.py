"""Table 3.1 regenerated: each property of each detector decided by a measured number.

The thesis' table is qualitative; here every cell states the criterion and the number behind our
Yes/No, from the replays of Figs. 3.6 to 3.9 and a few runs of their own (an unchanged map, calls
after every 5th scan, coarser and finer map resolutions).
"""

from __future__ import annotations

import inspect
import time
from pathlib import Path

import numpy as np

from frontiers import _detector_kernels as K
from frontiers.carmen import read_carmen_log
from frontiers.detectors import DETECTORS
from frontiers.evaluation import compare_detectors
from frontiers.replay import KeepLast, replay_log
from paper_figs._cache import cached
from paper_figs._data import data_dir
from paper_figs._frontier_runs import (
    ACTIVE_AREA,
    LOGS,
    NAMES,
    experiment1_run,
    log_run,
    per_iteration_ms,
)
from paper_figs.fig3_6 import RANGES_B, total_seconds
from paper_figs.registry import Row

TITLE = "Table 3.1: properties of the six detectors, each backed by a measurement"

THESIS = {  # Naive, NaiveAA, WFD, WFD-INC, EWFD, FTFD
    "stable as map size grows": "No No Yes Yes Yes Yes",
    "faster after no map change": "No No No No Yes Yes",
    "stable as active area increases": "N/A No N/A No Yes Yes*",
    "detects pockets": "Yes Yes Yes Yes No No",
    "easy to implement": "Yes* Yes No No No No",
    "must run after every scan": "No No No No No Yes",
    "high update rate": "No No No No Yes Yes*",
    "suits open maps": "No Not-ideal No No Not-ideal Yes",
    "suits corridors": "No Not-ideal No No Yes Yes",
    "suits low resolution": "No Yes No Yes Yes Yes",
    "suits high resolution": "No No No No Yes Yes*",
}
KERNELS = {
    "Naive": [K.naive_scan_box, K.is_frontier_rc],
    "NaiveAA": [K.naive_scan_box, K.is_frontier_rc],
    "WFD": [K.wfd_search, K.is_frontier_rc],
    "WFD-INC": [K.wfd_search, K.clear_in_box, K.is_frontier_rc],
    "EWFD": [
        K.ewfd_first,
        K.ewfd_update,
        K._expand_unvisited,
        K._frontiers_in_box,
        K.is_frontier_rc,
    ],
    "FTFD": [
        K.ewfd_first,
        K.ftfd_update,
        K._expand_unvisited,
        K._frontiers_in_box,
        K.is_frontier_rc,
    ],
}
QUICK_STOP = 600  # fr079 scans for the runs of this table alone (quick mode)


def _code_lines(functions) -> int:
    """Lines of code (no blank, comment or docstring lines) of a detector's kernels."""
    total = 0
    for f in functions:
        source = inspect.getsource(getattr(f, "py_func", f))
        body = source.split('"""')[-1] if '"""' in source else source
        head = source.split('"""')[0]
        lines = (head + body).splitlines()
        total += sum(1 for ln in lines if ln.strip() and not ln.strip().startswith(("#", "@")))
    return total


def _suitability(ratio: float) -> str:
    return "Yes" if ratio <= 2.0 else ("Not-ideal" if ratio <= 5.0 else "No")


def _recall(found: np.ndarray, reference: np.ndarray) -> float:
    """Share of the reference's frontier cells (Naive's) that `found` holds."""
    return float((found & reference).sum() / max(reference.sum(), 1))


def _unchanged_map_ratio(quick: bool, out: Path) -> dict[str, float]:
    """Time of a repeated call on an unchanged map (same active area and endpoints) over the
    mean time of the calls before it."""

    def compute():
        log = read_carmen_log(data_dir() / "maps" / "carmen_logs" / LOGS["fr079"]["file"])
        stop = QUICK_STOP if quick else len(log)
        tail = KeepLast(replay_log(log, max_range=15.0, stop=stop))
        runs = compare_detectors(tail, names=NAMES)
        step = tail.last
        ratios = {}
        for n in NAMES:
            det, state = DETECTORS[n](), runs[n].final
            kw = dict(
                robot=np.asarray(step.update.robot_cell),
                active_area=step.update.active_area,
                endpoints=step.update.endpoints,
            )
            times = []
            for _ in range(5):
                t0 = time.perf_counter()
                det(state, step.cells, **kw)
                times.append(time.perf_counter() - t0)
            ratios[n] = float(np.median(times) / np.mean(runs[n].seconds[-50:]))
        return ratios

    return cached(out, f"table3_1_unchanged_{'quick' if quick else 'full'}", compute)


def run(quick: bool, out: Path) -> list[Row]:
    logs = {name: log_run(name, quick, out) for name in LOGS}
    exp1 = {r: experiment1_run(quick, out, r) for r in RANGES_B[quick]}
    sparse = log_run("fr079", quick, out, every=5)
    coarse = log_run("fr079", quick, out, resolution=0.2)
    fine = log_run("fr079", quick, out, resolution=0.025)
    unchanged = _unchanged_map_ratio(quick, out)

    ms = {k: {n: per_iteration_ms(v["runs"][n]) for n in NAMES} for k, v in logs.items()}
    cells = {k: v["cells"].size for k, v in logs.items()}
    growth = cells["campus"] / cells["fr079"]
    lo, hi = min(exp1), max(exp1)
    lines = {n: _code_lines(fs) for n, fs in KERNELS.items()}

    def ratio_to_best(run_ms: dict[str, float], n: str) -> float:
        return run_ms[n] / min(run_ms.values())

    rows = []

    def add(prop: str, n: str, ours: str, note: str):
        thesis = THESIS[prop].split()[NAMES.index(n)]
        rows.append(Row("Table 3.1", f"{prop}: {n}", thesis, ours, note))

    for n in NAMES:
        r = ms["campus"][n] / ms["fr079"][n]
        add(
            "stable as map size grows",
            n,
            f"{'Yes' if r < growth / 10 else 'No'} (x{r:.1f})",
            f"ms/iteration campus / fr079; map x{growth:.0f}; Yes if < x{growth / 10:.1f}",
        )
    for n in NAMES:
        r = unchanged[n]
        add(
            "faster after no map change",
            n,
            f"{'Yes' if r < 0.5 else 'No'} (x{r:.2f})",
            "repeat call on the unchanged fr079 map / mean of the last 50 calls; Yes if < x0.5",
        )
    for n in NAMES:
        if n not in ACTIVE_AREA:
            add("stable as active area increases", n, "N/A", "uses no active area")
            continue
        r = total_seconds(exp1[hi]["runs"][n]) / total_seconds(exp1[lo]["runs"][n])
        add(
            "stable as active area increases",
            n,
            f"{'Yes' if r < 5 else 'No'} (x{r:.1f})",
            f"Exp. 1 total time, range {hi} / {lo} cells (area x{(hi / lo) ** 2:.0f}); Yes < x5",
        )
    for n in NAMES:
        recalls = [
            _recall(v["runs"][n]["final"], v["runs"]["Naive"]["final"]) for v in logs.values()
        ]
        worst = min(recalls)
        missed = sum(
            int((v["runs"]["Naive"]["final"] & ~v["runs"][n]["final"]).sum()) for v in logs.values()
        )
        add(
            "detects pockets",
            n,
            f"{'Yes' if missed == 0 else 'No'} ({100 * worst:.2f}%)",
            f"worst share of Naive's final frontier cells found over the 3 logs; {missed} missed",
        )
    base = lines["Naive"]
    fewest = min(lines.values())
    for n in NAMES:
        ok = (
            "Yes*"
            if lines[n] == fewest and n == "Naive"
            else ("Yes" if lines[n] <= 1.5 * base else "No")
        )
        add(
            "easy to implement",
            n,
            f"{ok} ({lines[n]} lines)",
            f"lines of numba kernel code; Yes if <= 1.5 x Naive's {base}",
        )
    for n in NAMES:
        dense = _recall(logs["fr079"]["runs"][n]["final"], logs["fr079"]["runs"]["Naive"]["final"])
        every5 = _recall(sparse["runs"][n]["final"], sparse["runs"]["Naive"]["final"])
        drop = 100 * (dense - every5)
        add(
            "must run after every scan",
            n,
            f"{'Yes' if drop > 0.1 else 'No'} ({drop:+.2f} pt)",
            "recall lost on fr079 calling after every 5th scan, not every scan; Yes if > 0.1 pt",
        )
    fastest = min(ms["campus"], key=ms["campus"].get)
    for n in NAMES:
        hz = 1e3 / ms["campus"][n]
        ok = "Yes*" if n == fastest and hz >= 20 else ("Yes" if hz >= 20 else "No")
        add(
            "high update rate",
            n,
            f"{ok} ({hz:.3g} Hz)",
            "iterations/s on the campus replay; Yes if >= 20 Hz (10 x the 2 Hz SLAM update)",
        )
    for n in NAMES:
        r = ratio_to_best(ms["campus"], n)
        add(
            "suits open maps",
            n,
            f"{_suitability(r)} (x{r:.1f})",
            "campus mean ms / fastest detector's; Yes <= x2, Not-ideal <= x5",
        )
    for n in NAMES:
        r = float(np.mean([ratio_to_best(ms[k], n) for k in ("fr079", "intel")]))
        add(
            "suits corridors",
            n,
            f"{_suitability(r)} (x{r:.1f})",
            "fr079 and intel mean ms / fastest detector's (averaged); Yes <= x2, Not-ideal <= x5",
        )
    for prop, res, run_ in (
        ("suits low resolution", 0.2, coarse),
        ("suits high resolution", 0.025, fine),
    ):
        run_ms = {n: per_iteration_ms(run_["runs"][n]) for n in NAMES}
        for n in NAMES:
            r = ratio_to_best(run_ms, n)
            add(
                prop,
                n,
                f"{_suitability(r)} (x{r:.1f})",
                f"fr079 at {res} m: mean ms / fastest detector's; Yes <= x2, Not-ideal <= x5",
            )
    _write_table(rows, out)
    return rows


def _write_table(rows: list[Row], out: Path) -> None:
    """Table 3.1 laid out as the thesis has it, ours beside theirs in each cell."""
    props = list(THESIS)
    lines = ["| property | " + " | ".join(NAMES) + " |", "|---" * (len(NAMES) + 1) + "|"]
    cell = {(r.quantity.split(": ")[0], r.quantity.split(": ")[1]): r for r in rows}
    for p in props:
        entries = [f"{cell[p, n].thesis} / {cell[p, n].ours}" for n in NAMES]
        lines.append(f"| {p} | " + " | ".join(entries) + " |")
    text = "# Table 3.1 (thesis / ours)\n\n" + "\n".join(lines) + "\n"
    (out / "table3_1.md").write_text(text)
