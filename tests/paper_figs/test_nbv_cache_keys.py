"""Cached NBV episodes are keyed by the episode spec's static options."""

from __future__ import annotations

import paper_figs._nbv_runs as runs
from nbv.episode import thesis_loop


def test_spec_tag_is_stable_and_changes_with_the_loop_options(monkeypatch):
    quick, full = runs.spec_tag(True), runs.spec_tag(False)
    assert quick.startswith("quick_") and full.startswith("full_") and quick[6:] != full[5:]
    assert runs.spec_tag(True) == quick  # the same spec, the same key
    default = runs.episode_spec
    monkeypatch.setattr(runs, "episode_spec", lambda q: thesis_loop(default(q)))
    assert runs.spec_tag(True) != quick  # a folder of the other loop's runs is not read back
