"""`python -m paper_figs`' command line: its help names the experiments, bad options exit 2."""

from __future__ import annotations

import pytest

from paper_figs.__main__ import main
from paper_figs.registry import EXPERIMENTS


def test_help_lists_every_experiment(capsys):
    with pytest.raises(SystemExit) as err:
        main(["--help"])
    assert err.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert all(name in out for name in EXPERIMENTS) and "--out" in out and "--only" in out


@pytest.mark.parametrize("argv, text", [
    (["--only", "no_such_experiment"], "invalid choice"),
    (["--out", "/proc/not/writable"], "is not a writable folder"),
])
def test_bad_options_exit_2_with_the_reason(argv, text, capsys):
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    assert text in capsys.readouterr().err


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys):
    path = tmp_path / "a_file"
    path.write_text("")
    with pytest.raises(SystemExit) as err:
        main(["--out", str(path)])
    assert err.value.code == 2 and "is not a writable folder" in capsys.readouterr().err
