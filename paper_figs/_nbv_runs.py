"""Shared runs of Chapter 4's NBV experiments: scenes, settled piles, cached episodes.

**Scenes.** The thesis' Gazebo worlds (Fig. 4.4) are not published; `scenes.piles` stands in for
them. With ``--full`` every case is `scenes.piles.fig4_4_scenario(k)`: 20 mixed bricks (8 green
0.6 m, 7 blue 1.2 m, 5 orange 1.8 m) in one pile (case 1), two piles (case 2) or three piles
(case 3). Depth frames carry the D435 noise model of `scenes.noise`. The quick mode keeps one
small model for every experiment: six green bricks, dropped
as one pile (case 1), two piles of three (case 2) or three piles of two (case 3), and the wall of
section 4.3.2.2. Piles are dropped from a key per run and settled by MJX.

**Perception.** The robot knows bricks only through a perceiver reading its 480 x 640 frames
(`nbv.perceivers`): `PERCEIVERS` names them, ``"system1"`` (Chapter 5's System 1 on the depth
and colour image, once per brick class the scenes hold: the green class alone in quick mode,
the thesis' three with ``--full``; the tables' main rows), ``"tag"`` (the thesis' AR tags,
modelled) and ``"oracle"`` (the renderer's object ids at the exact poses: an upper bound,
labelled so in every table).

**Seeds.** The loop's options and defaults were chosen from failure analyses of runs 0-4 of each
case: those are the *development* runs (`DEV_RUNS`). Tables report on *evaluation* runs
(`EVAL_RUNS`, runs 200-204, fixed here before any of them was run and never used for tuning),
and give the development runs beside them. Every arm of a comparison (method, perceiver,
weights) of a slot runs on the same drop, start and keys (`slot_keys`), so differences are
paired (`paired`: the mean difference, a bootstrap 95 % interval and a sign test).

**Batches.** A run is a *slot* ``(case, run)``: its pile is dropped from a key of its own and
its robot starts 2.4 m from the first pile, south of it, from a direction that turns with the
run. The slots
of one call run as one batch of `nbv.episode.run_episodes`. In quick mode every batch has
`QUICK_BATCH` slots (padded with extra runs), so that every experiment reuses the same compiled
programs (jit compiles once per batch shape; compiling MJX physics and GPIS fusion takes
minutes on a CPU). Every batch is computed once per output folder and cached there, since
Tables 4.1, 4.2, Fig. 4.5 and the learned weights share runs.
"""

from __future__ import annotations

import hashlib
import math
import zlib
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nbv.bound import pick_bound
from nbv.candidates import CandidateSpec
from nbv.episode import EpisodeSpec, Stages, run_episodes
from nbv.gpis_adapter import GPISMapSpec
from nbv.grid import GroundGrid
from nbv.perceivers import THESIS_CLASSES, System1Perceiver, TagPerceiver
from nbv.utility import UtilitySpec, UtilityWeights
from paper_figs._cache import cached
from scenes.bricks import GREEN
from scenes.noise import D435
from scenes.physics import init_state, settle
from scenes.piles import PileLayout, build_piles, drop_qpos, fig4_4_scenario

CASES = (1, 2, 3)
METHOD_NAMES = {
    "ours": "Ours (dynamic GPIS + full utility)",
    "frontier": "(1) OctoMap + dynamic + discrete gradient frontier",
    "random": "(2) OctoMap + dynamic + random",
}
QUICK_BATCH = 4
PERCEIVERS = ("system1", "tag", "oracle")
PERCEIVER_NAMES = {
    "system1": "System 1 perceiver",
    "tag": "tag perceiver (AR tags modelled)",
    "oracle": "object-id oracle (upper bound, no sensor)",
    "system1_noedges": "System 1 perceiver without its edge tests (ablation)",
}
MAIN_PERCEIVER = "system1"
DEV_RUNS = range(0, 5)  # tuned on
EVAL_RUNS = range(200, 205)  # fixed before they ran, never tuned on
SETTINGS = {
    True: dict(runs=1, cycles=5, pick_steps=100, settle_steps=1500, half=3.0, segments=24),
    False: dict(runs=5, cycles=24, pick_steps=300, settle_steps=3000, half=4.5, segments=50),
}
QUICK_PILES = {
    1: [(6, (0.0, 0.0))],
    2: [(3, (-1.3, 0.0)), (3, (1.3, 0.0))],
    3: [(2, (1.4 * math.cos(a), 1.4 * math.sin(a))) for a in (0.5, 0.5 + 2.094, 0.5 + 4.189)],
}
# Section 4.3.2.2: two rows of green bricks, the top two lying side by side.
WALL_BOTTOM = ((-0.9, 0.0), (-0.3, 0.0), (0.3, 0.0), (0.9, 0.0))
WALL_TOP = ((-0.35, 0.0), (0.35, 0.0))


_MODELS: dict = {}


def quick_model():
    """The six-green-brick model of every quick case and of the wall."""
    if "quick" not in _MODELS:
        _MODELS["quick"], _ = build_piles([([GREEN] * 6, (0.0, 0.0))])
    return _MODELS["quick"]


def case_model(k: int, quick: bool):
    """`(model, layouts, pile centres)` of case `k` (``k = "wall"``: the wall)."""
    if quick or k == "wall":
        model = quick_model()
        if k == "wall":
            return model, (), [(0.0, 0.0)]
        layouts, start = [], 0
        for count, centre in QUICK_PILES[k]:
            layouts.append(PileLayout(tuple(range(start, start + count)), centre, 0.15))
            start += count
        return model, tuple(layouts), [c for _, c in QUICK_PILES[k]]
    key = f"full{k}"
    if key not in _MODELS:
        scenario = fig4_4_scenario(k)
        _MODELS[key] = (scenario.model, scenario.piles, [p.centre for p in scenario.piles])
    return _MODELS[key]


def make_perceiver(name: str, quick: bool):
    """The perceiver of a name of `PERCEIVER_NAMES` (None for the oracle): `PERCEIVERS`, and
    ``"system1_noedges"``, System 1 without its edge tests (`System1Perceiver.edges` off; the
    ablation of the thesis-size runs, not in the quick tables)."""
    classes = THESIS_CLASSES[:1] if quick else THESIS_CLASSES
    if name == "system1":
        return System1Perceiver(classes=classes)
    if name == "system1_noedges":
        return System1Perceiver(classes=classes, edges=False)
    if name == "tag":
        return TagPerceiver()
    if name == "oracle":
        return None
    raise ValueError(f"perceiver must be one of {tuple(PERCEIVER_NAMES)}, got {name!r}")


def episode_spec(quick: bool, perceiver: str = MAIN_PERCEIVER) -> EpisodeSpec:
    """The episode options of the experiments (the loop's own: `EpisodeSpec`'s defaults, with
    uncovered picks, detours and the closer rings) with the perceiver named `perceiver`."""
    s = SETTINGS[quick]
    return EpisodeSpec(
        grid=GroundGrid.around([0.0, 0.0], s["half"], 0.1),
        candidates=CandidateSpec(num_segments=s["segments"], ray_samples=48, max_radius=2.0),
        utility=UtilitySpec(),
        gpis=GPISMapSpec(
            max_points=8192 if quick else 16384,
            max_clusters=1024 if quick else 2048,
            height=1.2,
        ),
        max_piles=3,
        cycles=s["cycles"],
        pick_steps=s["pick_steps"],
        noise=D435,
        perceiver=make_perceiver(perceiver, quick),
    )


_SOURCE_PACKAGES = ("nbv", "gpis_jax", "scenes", "frontiers", "pose")


def source_digest() -> str:
    """A digest of the library's source that episodes run (the `.py` files of
    `_SOURCE_PACKAGES`, by relative path and content): a changed loop, map or scene gives
    another cache key, so episodes of older code are not read back as this code's."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in _SOURCE_PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:12]


def spec_digest(spec) -> str:
    """A digest of every field of an episode spec: its pytree structure (static options,
    sizes, budgets) and the value of every leaf (stand-off, weights, noise, ...)."""
    leaves, treedef = jax.tree_util.tree_flatten(spec)
    h = hashlib.sha256(str(treedef).encode())
    for leaf in leaves:
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:12]


def spec_tag(quick: bool, perceiver: str = MAIN_PERCEIVER) -> str:
    """``quick`` or ``full``, a digest of every episode-spec field (`spec_digest`, the
    perceiver's numbers too) and of the library's source (`source_digest`): cached episodes of
    another spec (another stand-off, a folder filled before the loop's defaults changed) or of
    other code are not read back."""
    mode = "quick" if quick else "full"
    return f"{mode}_{perceiver}_{spec_digest(episode_spec(quick, perceiver))}_{source_digest()}"


_STAGES: dict = {}
_SETTLE: dict = {}


def stages_for(model, quick: bool, perceiver: str = MAIN_PERCEIVER) -> Stages:
    """The compiled stages of a model (one set per model, setting and perceiver)."""
    key = (id(model), quick, perceiver)
    if key not in _STAGES:
        _STAGES[key] = Stages(model, episode_spec(quick, perceiver))
    return _STAGES[key]


def _settle_fn(model, steps: int):
    key = (id(model), steps)
    if key not in _SETTLE:
        _SETTLE[key] = jax.jit(jax.vmap(lambda s: settle(model, s, max_steps=steps).state))
    return _SETTLE[key]


def wall_qpos(model) -> jnp.ndarray:
    """The wall's bricks at rest poses: four along x on the ground, two on top."""
    q = np.asarray(model.qpos0(), float).copy()
    spots = [(x, y, 0.1) for x, y in WALL_BOTTOM] + [(x, y, 0.3) for x, y in WALL_TOP]
    for adr, (x, y, z) in zip(model.qpos_adr, spots, strict=True):
        q[adr : adr + 7] = [x, y, z, 1.0, 0.0, 0.0, 0.0]
    return jnp.asarray(q)


def slot_piles(out: Path, slots: Sequence[tuple], quick: bool):
    """Settled `SimState`s of the slots (one model), batched and cached."""
    model, _, _ = case_model(slots[0][0], quick)
    steps = SETTINGS[quick]["settle_steps"]
    name = "_".join(f"{k}-{r}" for k, r in slots)

    def compute():
        qs = []
        for k, r in slots:
            if k == "wall":
                qs.append(wall_qpos(model))
            else:
                _, layouts, _ = case_model(k, quick)
                qs.append(drop_qpos(jax.random.PRNGKey(1000 * r + 17 * k), model, layouts))
        sims = jax.vmap(lambda q: init_state(model, q))(jnp.stack(qs))
        return jax.device_get(_settle_fn(model, steps)(sims))

    state = cached(out, f"nbv_piles_{'quick' if quick else 'full'}_{name}", compute)
    return jax.tree.map(jnp.asarray, state)


def start_pose(k, r: int, quick: bool) -> np.ndarray:
    """Start pose of slot ``(k, r)``: 2.4 m south of the first pile (turning by 0.5 rad with the
    run, and further until 1.8 m clear of every pile and on the grid), facing it."""
    if k == "wall":  # facing the top two bricks from the -y side, as the thesis' robot
        return np.array([-0.35 + 0.7 * (r % 2), -1.35, np.pi / 2])
    _, _, centres = case_model(k, quick)
    cx, cy = centres[0]
    half = SETTINGS[quick]["half"] - 0.5
    for j in range(16):  # turn further until clear of every pile (1.8 m) and on the grid
        a = -np.pi / 2 + 0.5 * (r % 4) - 0.75 + 0.4 * j
        eye = np.array([cx + 2.4 * np.cos(a), cy + 2.4 * np.sin(a)])
        clear = min(np.hypot(*(eye - np.asarray(c))) for c in centres) >= 1.8
        if clear and np.all(np.abs(eye) <= half):
            break
    return np.array([*eye, np.arctan2(cy - eye[1], cx - eye[0])])


def slot_keys(slots: Sequence[tuple]) -> jnp.ndarray:
    """One key per slot, from the slot alone: a slot sees the same sensor noise (and random
    choices) in every batch, method and weighting, so comparisons are paired."""
    return jnp.stack([jax.random.PRNGKey(zlib.crc32(f"{k}-{r}".encode())) for k, r in slots])


def pad_slots(slots: list[tuple], quick: bool) -> list[tuple]:
    """The slots, padded in quick mode to `QUICK_BATCH` with extra runs of the last case."""
    if not quick or len(slots) >= QUICK_BATCH:
        return list(slots)
    k = slots[-1][0]
    extra = [(k, 100 + i) for i in range(QUICK_BATCH - len(slots))]
    return list(slots) + extra


def run_slots(
    out: Path,
    name: str,
    slots: Sequence[tuple],
    method: str,
    quick: bool,
    *,
    weights: Sequence[UtilityWeights] | None = None,
    record: bool = False,
    cycles: int | None = None,
    perceiver: str = MAIN_PERCEIVER,
) -> dict:
    """Per-cycle records (numpy ``[T, slots]``) of `method` on the slots (cached as `name`),
    with the perceiver named `perceiver` (`PERCEIVERS`).

    `weights` are per slot (default: all 1). With ``record=True`` the NBV decisions come back
    too (``"decisions"``, leading axes ``[T, slots]``). In quick mode the slots run in batches
    of `QUICK_BATCH` (the last one padded; padding slots are dropped).
    """
    slots = list(slots)
    weights = list(weights) if weights is not None else [UtilityWeights()] * len(slots)
    size = QUICK_BATCH if quick else len(slots)
    parts = []
    for i, start in enumerate(range(0, len(slots), size)):
        chunk = slots[start : start + size]
        parts.append(
            _run_batch(
                out,
                f"{name}{i}",
                chunk,
                weights[start : start + size],
                method,
                quick,
                record,
                cycles,
                perceiver,
            )
        )
    return _concat(parts)


def _run_batch(out, name, slots, weights, method, quick, record, cycles, perceiver) -> dict:
    real = len(slots)
    padded = pad_slots(list(slots), quick)

    def compute():
        model, _, _ = case_model(padded[0][0], quick)
        stages = stages_for(model, quick, perceiver)
        sims = slot_piles(out, padded, quick)
        start = jnp.asarray(np.stack([start_pose(k, r, quick) for k, r in padded]), sims.qpos.dtype)
        w = list(weights) + [weights[-1]] * (len(padded) - real)
        stacked = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x, float) for x in a]), *w)
        result = run_episodes(
            stages,
            sims,
            start,
            method=method,
            weights=stacked,
            key=slot_keys(padded),  # a slot's noise and choices, whatever batch it is in
            progress=True,
            record=record,
            cycles=cycles,
        )
        r = jax.device_get(result.records)
        records = {f: np.asarray(getattr(r, f))[:, :real] for f in r.__dataclass_fields__}
        records["initial_coverage"] = np.asarray(result.initial_coverage)[:real]
        records["bricks"] = np.asarray(result.state.initial).sum(-1)[:real]
        if record:
            records["decisions"] = jax.tree.map(
                lambda a: np.asarray(a)[:, :real], jax.device_get(result.decisions)
            )
        return records

    return cached(out, f"nbv_{spec_tag(quick, perceiver)}_{name}_{method}", compute)


def _concat(parts: list[dict]) -> dict:
    if len(parts) == 1:
        return parts[0]
    out = {}
    for key in parts[0]:
        if key == "decisions":
            out[key] = jax.tree.map(lambda *a: np.concatenate(a, axis=1), *[p[key] for p in parts])
        elif key in ("initial_coverage", "bricks"):
            out[key] = np.concatenate([p[key] for p in parts])
        else:
            out[key] = np.concatenate([p[key] for p in parts], axis=1)
    return out


def benchmark_slots(quick: bool, split: str = "eval") -> dict:
    """Table 4.2's slots: ``{case: [(case, run), ...]}`` of the `split` (``"eval"``: `EVAL_RUNS`,
    ``"dev"``: `DEV_RUNS`; quick: the first run of each case, two for case 2)."""
    if split not in ("eval", "dev"):
        raise ValueError(f"split must be 'eval' or 'dev', got {split!r}")
    pool = list(EVAL_RUNS if split == "eval" else DEV_RUNS)
    runs = pool[: SETTINGS[quick]["runs"]]
    slots = {k: [(k, r) for r in runs] for k in CASES}
    if quick:  # the batch's fourth slot: a second run of case 2 (Fig. 4.5's spread)
        slots[2].append((2, pool[1]))
    return slots


def benchmark_records(
    out: Path,
    quick: bool,
    methods: Sequence[str] = tuple(METHOD_NAMES),
    *,
    split: str = "eval",
    perceiver: str = MAIN_PERCEIVER,
) -> dict:
    """``{case: {method: records}}`` of Table 4.2 on the `split`'s slots with `perceiver` (ours
    with its decisions recorded).

    `methods` picks a subset (the learned weights need ours alone); each method's batches are
    cached on their own, so a subset reads and writes the same caches as the whole.
    """
    slots = benchmark_slots(quick, split)
    res = {k: {} for k in CASES}
    for method in methods:
        if quick:  # every case in one batch: one compiled program for all
            flat = [s for k in CASES for s in slots[k]]
            r = run_slots(
                out,
                f"benchmark_{split}",
                flat,
                method,
                quick,
                record=(method == "ours"),
                perceiver=perceiver,
            )
            start = 0
            for k in CASES:
                part = slice(start, start + len(slots[k]))
                res[k][method] = _part(r, part)
                start += len(slots[k])
        else:
            for k in CASES:
                res[k][method] = run_slots(
                    out,
                    f"benchmark_{split}_case{k}",
                    slots[k],
                    method,
                    quick,
                    record=(method == "ours"),
                    perceiver=perceiver,
                )
    return res


def bound_records(out: Path, quick: bool, split: str = "eval") -> dict:
    """``{case: records}`` of the perfect-knowledge pick bound (`nbv.bound.pick_bound`) on
    Table 4.2's slots of `split`, with the loop's spec, piles and cycle budget: per cycle
    ``[T, runs]`` the cumulative `bricks_percent`, `falls`, `brick` (-1 none) and `pickable`
    (bricks liftable and in reach before the pick). No sensor, no views, no driving: a bound,
    labelled so in every table."""
    slots = benchmark_slots(quick, split)
    groups = [[s for k in CASES for s in slots[k]]] if quick else [slots[k] for k in CASES]
    res = {}
    for i, group in enumerate(groups):

        def compute(group=group):
            model, _, _ = case_model(group[0][0], quick)
            spec = episode_spec(quick, "oracle")
            sims = slot_piles(out, group, quick)
            bound = jax.device_get(jax.jit(jax.vmap(lambda s: pick_bound(model, s, spec)))(sims))
            brick = np.asarray(bound.brick).T  # [T, runs]
            initial = np.asarray(bound.initial).sum(-1)
            return {
                "bricks_percent": 100.0 * np.cumsum(brick >= 0, 0) / np.maximum(initial, 1),
                "falls": np.asarray(bound.falls).T,
                "brick": brick,
                "pickable": np.asarray(bound.pickable).T,
                "healthy": np.asarray(bound.healthy).T,
            }

        r = cached(out, f"nbv_{spec_tag(quick, 'oracle')}_bound_{split}{i}", compute)
        if quick:
            start = 0
            for k in CASES:
                res[k] = {f: v[:, start : start + len(slots[k])] for f, v in r.items()}
                start += len(slots[k])
        else:
            res[CASES[i]] = r
    return res


def _part(records: dict, part: slice) -> dict:
    """The slots `part` of batched records (axis 1 per cycle, axis 0 for per-run arrays)."""
    out = {}
    for key, value in records.items():
        if key == "decisions":
            out[key] = jax.tree.map(lambda a: a[:, part], value)
        elif key in ("initial_coverage", "bricks"):
            out[key] = value[part]
        else:
            out[key] = value[:, part]
    return out


def mean_std(values) -> str:
    values = np.asarray(values, float)
    return f"{values.mean():.0f} ± {values.std():.1f}"


def paired(a, b, *, resamples: int = 10000, seed: int = 0) -> dict:
    """A paired comparison of `a` against `b` (one value per scene, same scenes and keys):
    the mean difference ``a - b``, its bootstrap 95 % interval (percentile, `resamples` resamples
    of the scenes, a fixed `seed`), and a two-sided sign test's p over the non-zero differences
    (`scipy.stats.binomtest`; 1.0 when every difference is 0)."""
    from scipy.stats import binomtest

    d = np.asarray(a, float) - np.asarray(b, float)
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, (resamples, d.size))].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    wins, losses = int((d > 0).sum()), int((d < 0).sum())
    p = binomtest(wins, wins + losses).pvalue if wins + losses else 1.0
    return {
        "mean": float(d.mean()),
        "lo": float(lo),
        "hi": float(hi),
        "wins": wins,
        "losses": losses,
        "ties": int(d.size - wins - losses),
        "p": float(p),
        "n": int(d.size),
    }


def paired_text(stats: dict, unit: str = "") -> str:
    """`paired`'s result as a table cell."""
    return (
        f"{stats['mean']:+.1f}{unit} [95% CI {stats['lo']:+.1f}, {stats['hi']:+.1f}]; "
        f"{stats['wins']}/{stats['losses']}/{stats['ties']} win/loss/tie, sign test p = "
        f"{stats['p']:.3f} (n = {stats['n']})"
    )
