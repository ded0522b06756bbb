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
    monkeypatch.setattr(runs, "episode_spec", lambda q: thesis_loop(default(q)))
    assert runs.spec_tag(True) != quick  # a folder of the other loop's runs is not read back


def test_spec_tag_changes_with_a_traced_field(monkeypatch):
    # the stand-off is a number (a pytree leaf), not part of the spec's structure
    quick = runs.spec_tag(True)
    default = runs.episode_spec

    def farther(q):
        spec = default(q)
        cand = dataclasses.replace(spec.candidates, standoff=1.2)
        return dataclasses.replace(spec, candidates=cand)

    assert float(default(True).candidates.standoff) != 1.2
    monkeypatch.setattr(runs, "episode_spec", farther)
    assert runs.spec_tag(True) != quick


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
    monkeypatch.setattr(runs, "stages_for", lambda model, quick: None)
    monkeypatch.setattr(runs, "slot_piles", lambda out, slots, quick: _Sims())
    monkeypatch.setattr(runs, "cached", lambda out, name, compute: compute())
    w = [runs.UtilityWeights()] * 4
    for order in ([(1, 0), (2, 0), (2, 1), (3, 0)], [(3, 0), (2, 1), (1, 0), (2, 0)]):
        with pytest.raises(_Stop) as stop:
            runs._run_batch(None, "x" * len(order[0]), order, w, "ours", True, False, None)
        keys = np.asarray(stop.value.args[0])
        for slot, k in zip(order, keys, strict=True):
            seen.setdefault(slot, []).append(k)
    for slot, ks in seen.items():
        np.testing.assert_array_equal(ks[0], ks[1], err_msg=str(slot))
    assert not np.array_equal(seen[(1, 0)][0], seen[(2, 0)][0])


class _Sims:
    class qpos:  # noqa: N801
        dtype = np.float32
