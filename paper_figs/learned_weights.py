"""Learned utility weights (beyond the thesis): fit on training scenes, compare on held-out ones.

The thesis sets the weights of its utility by hand. `nbv.learn` fits them to a differentiable
surrogate of the episode objective (softmax policy over the candidates; expected coverage gain
and pick success; gradients through the GPIS variance), keeping them non-negative by a softplus.
Only the four weights a one-decision surrogate informs are fitted (`nbv.learn.TRAINABLE`);
travel and the failure penalty stay hand-set. Training decisions are every NBV decision of ours
in Table 4.2's development runs (`DEV_RUNS`, the hand-set weights); case 3's decisions are held
back for early stopping (the step with the best validation objective is kept, the hand-set
weights if none beats them); the fitted weights then run on the evaluation runs (`EVAL_RUNS`,
never tuned on) beside the hand-set ones: same scenes, keys, budget and loop, compared paired.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nbv.learn import TRAINABLE, fit, mean_surrogate  # noqa: E402
from nbv.utility import FACTORS, THESIS_NAMES, UtilityWeights  # noqa: E402
from paper_figs._nbv_runs import (  # noqa: E402
    CASES,
    EVAL_RUNS,
    SETTINGS,
    benchmark_records,
    cached,
    episode_spec,
    paired,
    paired_text,
    run_slots,
    spec_tag,
)
from paper_figs.registry import Row  # noqa: E402

TITLE = "Learned utility weights vs hand-set ones on held-out scenes"


def _flatten(decisions):
    """A `Decision` with leading axes ``[T, S]`` as one batch axis."""
    return jax.tree.map(lambda a: jnp.asarray(a).reshape(-1, *np.shape(a)[2:]), decisions)


def learned(out: Path, quick: bool) -> dict:
    """The fitted weights and the surrogate before and after (cached)."""
    spec = episode_spec(quick)

    def compute():
        # trained on the development runs' decisions (the baselines are not needed)
        res = benchmark_records(out, quick, methods=("ours",), split="dev")
        parts = [_flatten(res[k]["ours"]["decisions"]) for k in CASES]
        train = jax.tree.map(lambda *a: jnp.concatenate(a), *parts[:2])
        held_back = parts[2]  # case 3's decisions validate (early stopping)
        hand = UtilityWeights()
        result = fit(
            train,
            hand,
            validation=held_back,
            robot=spec.robot,
            spec=spec.utility,
            steps=60 if quick else 300,
            trainable=TRAINABLE,
        )
        j = jax.jit(lambda d, w: mean_surrogate(d, w, robot=spec.robot, spec=spec.utility))
        return {
            "weights": np.asarray(result.weights.as_array()),
            "history": np.asarray(result.history),
            "train_hand": float(j(train, hand)),
            "train_learned": float(j(train, result.weights)),
            "val_hand": float(j(held_back, hand)),
            "val_learned": float(j(held_back, result.weights)),
            "best_step": int(np.argmax(np.asarray(result.validation))),
            "validation": np.asarray(result.validation),
            "decisions": int(train.current.shape[0]),
            "validation_decisions": int(held_back.current.shape[0]),
        }

    return cached(out, f"nbv_learned_v3_{spec_tag(quick)}", compute)


def run(quick: bool, out: Path) -> list[Row]:
    out.mkdir(parents=True, exist_ok=True)
    fitted = learned(out, quick)
    weights = UtilityWeights.from_array(jnp.asarray(fitted["weights"]))
    runs = list(EVAL_RUNS)
    if quick:  # two held-out scenes, each with both weightings: one batch of four
        held = {1: [(1, runs[0])], 2: [(2, runs[0])]}
    else:
        held = {k: [(k, r) for r in runs[: SETTINGS[quick]["runs"]]] for k in CASES}
    hand_b, learn_b, hand_m, learn_m = [], [], [], []
    groups = [sum(held.values(), [])] if quick else list(held.values())
    for g, slots in enumerate(groups):
        n = len(slots)
        per_slot = [UtilityWeights()] * n + [weights] * n
        tag = "_".join(f"{w:.3f}" for w in fitted["weights"])
        r = run_slots(
            out,
            f"heldout_eval{g}_{tag}",
            slots + slots,
            "ours",
            quick,
            weights=per_slot,
        )
        hand_b += list(r["bricks_percent"][-1, :n])
        learn_b += list(r["bricks_percent"][-1, n:])
        hand_m += list(r["coverage_percent"][-1, :n])
        learn_m += list(r["coverage_percent"][-1, n:])
    hand_b, learn_b = np.asarray(hand_b), np.asarray(learn_b)
    hand_m, learn_m = np.asarray(hand_m), np.asarray(learn_m)
    n = len(hand_b)

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    hand_w = np.asarray(UtilityWeights().as_array())
    axes[0].bar(np.arange(6) - 0.2, hand_w, 0.4, color="#7f7f7f", label="hand-set")
    axes[0].bar(np.arange(6) + 0.2, fitted["weights"], 0.4, color="#2ca02c", label="learned")
    axes[0].legend(fontsize=7)
    axes[0].set_xticks(
        np.arange(6), [THESIS_NAMES[f] for f in FACTORS], rotation=40, ha="right", fontsize=7
    )
    axes[0].set_ylabel("weight")
    axes[1].plot(np.arange(1, len(fitted["history"]) + 1), fitted["history"], label="train")
    axes[1].plot(fitted["validation"], label="validation (case 3)")
    axes[1].axvline(fitted["best_step"], color="k", lw=0.8, ls="--")
    axes[1].set_xlabel("Adam step")
    axes[1].set_ylabel("surrogate J")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "learned_weights.png", dpi=120)
    plt.close(fig)

    note = f"{n} held-out scenes x {SETTINGS[quick]['cycles']} cycles"
    rows = [
        Row(
            "learned",
            f"weight: {THESIS_NAMES[f]}",
            f"{h:g} (hand-set; thesis: not given)",
            f"{w:.2f}",
        )
        for f, h, w in zip(FACTORS, hand_w, fitted["weights"], strict=True)
    ]
    rows += [
        Row(
            "learned",
            "surrogate J on training decisions",
            f"{fitted['train_hand']:.3f} (hand-set)",
            f"{fitted['train_learned']:.3f}",
            f"{fitted['decisions']} decisions (cases 1, 2)",
        ),
        Row(
            "learned",
            "surrogate J on validation decisions (early stopping)",
            f"{fitted['val_hand']:.3f} (hand-set)",
            f"{fitted['val_learned']:.3f}",
            f"{fitted['validation_decisions']} decisions (case 3); kept step "
            f"{fitted['best_step']} of {len(fitted['history'])} (0: the hand-set weights)",
        ),
        Row(
            "learned",
            "held-out bricks %: learned vs hand-set",
            "learned >= hand-set",
            f"{learn_b.mean():.0f} vs {hand_b.mean():.0f}",
            f"{note}; learned minus hand-set: {paired_text(paired(learn_b, hand_b), ' points')}",
        ),
        Row(
            "learned",
            "held-out map %: learned vs hand-set",
            "learned >= hand-set",
            f"{learn_m.mean():.0f} vs {hand_m.mean():.0f}",
            f"{note}; learned minus hand-set: {paired_text(paired(learn_m, hand_m), ' points')}",
        ),
    ]
    return rows
