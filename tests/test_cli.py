"""The command line: the core demonstration and its errors."""

from __future__ import annotations

from necsa import Necsa
from necsa.cli import main


def test_demo_runs_and_saves(tmp_path, capsys):
    out = tmp_path / "core.npz"
    assert main(["demo", "--episodes", "20", "--length", "50", "--save", str(out)]) == 0
    text = capsys.readouterr().out
    assert "patterns" in text and "us per env step" in text
    core = Necsa.load(out)
    assert core.memory.n_episodes == 20 and len(core.memory) > 0


def test_demo_bad_setting_is_a_clear_error(capsys):
    assert main(["demo", "--grid", "1"]) == 2
    assert "grid must be an integer >= 2" in capsys.readouterr().err
