"""Cached NBV episodes are keyed by every episode-spec field and the library's source; the
arms of a comparison draw the same noise per slot."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import paper_figs._nbv_runs as runs
from nbv.episode import thesis_loop


def test_spec_tag_is_stable_and_changes_with_the_loop_options(monkeypatch):
    quick, full = runs.spec_tag(True), runs.spec_tag(False)
    assert quick.startswith("quick_") and full.startswith("full_") and quick[6:] != full[5:]
    assert runs.spec_tag(True) == quick  # the same spec, the same key
    default = runs.episode_spec
    monkeypatch.setattr(
        runs, "episode_spec", lambda q, p=runs.MAIN_PERCEIVER: thesis_loop(default(q, p))
    )
    assert runs.spec_tag(True) != quick  # a folder of the other loop's runs is not read back


def test_spec_tag_changes_with_a_traced_field(monkeypatch):
    # the stand-off is a number (a pytree leaf), not part of the spec's structure
    quick = runs.spec_tag(True)
    default = runs.episode_spec

    def farther(q, p=runs.MAIN_PERCEIVER):
        spec = default(q, p)
        cand = dataclasses.replace(spec.candidates, standoff=1.2)
        return dataclasses.replace(spec, candidates=cand)

    assert float(default(True).candidates.standoff) != 1.2
    monkeypatch.setattr(runs, "episode_spec", farther)
    assert runs.spec_tag(True) != quick


def test_spec_tag_changes_with_the_perceiver_and_its_numbers(monkeypatch):
    tags = {p: runs.spec_tag(True, p) for p in runs.PERCEIVERS}
    assert len(set(tags.values())) == len(tags)
    default = runs.episode_spec

    def keener(q, p=runs.MAIN_PERCEIVER):
        spec = default(q, p)
        if p != "tag":
            return spec
        return dataclasses.replace(
            spec, perceiver=dataclasses.replace(spec.perceiver, max_angle=1.2)
        )

    monkeypatch.setattr(runs, "episode_spec", keener)
    assert runs.spec_tag(True, "tag") != tags["tag"]
    assert runs.spec_tag(True, "oracle") == tags["oracle"]


def test_evaluation_and_development_runs_are_disjoint_and_fixed():
    assert list(runs.DEV_RUNS) == [0, 1, 2, 3, 4]
    assert list(runs.EVAL_RUNS) == [200, 201, 202, 203, 204]
    for quick in (True, False):
        ev = {s for v in runs.benchmark_slots(quick, "eval").values() for s in v}
        dev = {s for v in runs.benchmark_slots(quick, "dev").values() for s in v}
        assert ev and dev and not ev & dev
        assert all(r in runs.EVAL_RUNS for _, r in ev)
    with pytest.raises(ValueError, match="split"):
        runs.benchmark_slots(True, "test")


def test_paired_statistics_match_their_definitions():
    from scipy.stats import binomtest

    a = np.array([100.0, 95.0, 90.0, 100.0, 85.0, 100.0])
    b = np.array([80.0, 95.0, 70.0, 90.0, 90.0, 60.0])
    s = runs.paired(a, b)
    d = a - b
    assert s["mean"] == pytest.approx(d.mean())
    assert (s["wins"], s["losses"], s["ties"], s["n"]) == (4, 1, 1, 6)
    assert s["p"] == pytest.approx(binomtest(4, 5).pvalue)
    assert d.min() <= s["lo"] <= s["mean"] <= s["hi"] <= d.max()
    assert runs.paired(a, a)["p"] == 1.0 and runs.paired(a, a)["hi"] == 0.0
    # swapping the arms flips the difference and mirrors the interval
    r = runs.paired(b, a)
    assert r["mean"] == pytest.approx(-s["mean"]) and r["wins"] == s["losses"]


def test_spec_tag_changes_with_the_source(monkeypatch, tmp_path):
    quick = runs.spec_tag(True)
    for pkg in runs._SOURCE_PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "a.py").write_text("x = 1\n")
    fake = tmp_path / "paper_figs" / "_nbv_runs.py"
    fake.parent.mkdir()
    monkeypatch.setattr(runs, "__file__", str(fake))
    one = runs.spec_tag(True)
    assert one != quick
    (tmp_path / "nbv" / "a.py").write_text("x = 2\n")
    assert runs.spec_tag(True) != one


class _Stop(Exception):
    pass


def test_a_slot_gets_the_same_keys_in_any_batch(monkeypatch):
    seen = {}

    def fake_run_episodes(stages, sims, start, *, key, **kw):
        raise _Stop(np.asarray(jax.random.key_data(key)) if key.dtype != np.uint32 else key)

    monkeypatch.setattr(runs, "run_episodes", fake_run_episodes)
    monkeypatch.setattr(runs, "stages_for", lambda model, quick, perceiver: None)
    monkeypatch.setattr(runs, "slot_piles", lambda out, slots, quick: _Sims())
    monkeypatch.setattr(runs, "cached", lambda out, name, compute: compute())
    w = [runs.UtilityWeights()] * 4
    for order in ([(1, 0), (2, 0), (2, 1), (3, 0)], [(3, 0), (2, 1), (1, 0), (2, 0)]):
        with pytest.raises(_Stop) as stop:
            runs._run_batch(
                None, "x" * len(order[0]), order, w, "ours", True, False, None, "oracle"
            )
        keys = np.asarray(stop.value.args[0])
        for slot, k in zip(order, keys, strict=True):
            seen.setdefault(slot, []).append(k)
    for slot, ks in seen.items():
        np.testing.assert_array_equal(ks[0], ks[1], err_msg=str(slot))
    assert not np.array_equal(seen[(1, 0)][0], seen[(2, 0)][0])


class _Sims:
    class qpos:  # noqa: N801
        dtype = np.float32
