"""The command line: the core demonstration, its errors and the library's log."""

from __future__ import annotations

import logging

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


def test_the_library_log_is_one_necsa_line_on_stderr(capsys):
    """Library code logs to logger ``necsa`` (no prints); the command line shows INFO and up as
    ``necsa: MESSAGE`` on stderr, once however often main() runs in a process."""
    for _ in range(2):
        assert main(["demo", "--grid", "1"]) == 2
    capsys.readouterr()
    log = logging.getLogger("necsa.experiments.train")
    log.warning("runs/x holds this run, unfinished: continuing it")
    log.info("x: auto abstraction: chose 16")
    log.debug("not shown")
    out = capsys.readouterr()
    assert out.err == "necsa: runs/x holds this run, unfinished: continuing it\nnecsa: x: auto abstraction: chose 16\n"
    assert out.out == ""
