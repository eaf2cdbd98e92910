"""Hardening, round three (issue 40): nothing is deleted or rewritten through a link the package did
not make, and checkpoints are ordered by their step as a number."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from necsa.cli import main
from necsa.experiments.checkpoint import checkpoint_dirs, latest_checkpoint, remove_checkpoints, write_checkpoint_dir
from tests.experiments.test_faults import TRAIN_OK, assert_refused, run_cli, tree
from tests.experiments.test_train import kill_after_first_checkpoint

TINY = ["--learning-starts", "100", "--eval-every", "300", "--eval-episodes", "1", "--hidden-sizes", "16"]


def foreign_entries(root: Path, outside: Path) -> None:
    """What another program keeps beside a run's checkpoints: files, a directory, a ``step-`` named
    file, a ``step-`` named link to a directory elsewhere, a ``.tmp-`` named link."""
    root.mkdir(parents=True)
    (root / "notes.txt").write_text("mine\n")
    (root / "other_run_ckpt").mkdir()
    (root / "other_run_ckpt" / "model.pt").write_bytes(b"x" * 10)
    (root / "step-000000005").write_text("a file\n")
    outside.mkdir()
    (outside / "keep.txt").write_text("keep\n")
    (root / "step-000000007").symlink_to(outside, target_is_directory=True)
    (root / ".tmp-notmine").symlink_to(outside, target_is_directory=True)


def test_rotation_deletes_only_its_own_checkpoints_through_a_linked_directory(tmp_path):
    big, outside, run = tmp_path / "big" / "ckpts", tmp_path / "outside", tmp_path / "run"
    foreign_entries(big, outside)
    before = tree(big.parent) | tree(outside)
    run.mkdir()
    (run / "checkpoints").symlink_to(big, target_is_directory=True)  # moved to a bigger disk
    (big / ".tmp-abc123").mkdir()  # a killed write's leftover: the package's own
    for step in (100, 999_999_999, 1_000_000_000, 1_000_001_000):  # past 10^9 the names get a digit longer
        write_checkpoint_dir(run, step, lambda d: (d / "state.json").write_text("{}"))
    assert [p.name for p in checkpoint_dirs(run)] == ["step-1000000000", "step-1000001000"]
    assert latest_checkpoint(run).name == "step-1000001000"  # not step-999999999 (sorted as text)
    assert not (big / ".tmp-abc123").exists()
    after = tree(big.parent) | tree(outside)
    assert {k: v for k, v in after.items() if "step-1000" not in k} == before
    remove_checkpoints(run)  # the finished run's cleanup
    assert not (run / "checkpoints").exists() and (tree(big.parent) | tree(outside)) == before


def test_a_resumed_run_with_linked_checkpoints_keeps_the_targets_other_files(tmp_path):
    run, big, outside = tmp_path / "run", tmp_path / "big" / "ckpts", tmp_path / "outside"
    argv = [*TRAIN_OK, *TINY, "--steps", "1500", "--checkpoint-every", "300", "--no-necsa", "--out", str(run)]
    kill_after_first_checkpoint(argv, run)
    foreign_entries(big, outside)
    before = tree(big.parent) | tree(outside)
    for p in (run / "checkpoints").iterdir():
        shutil.move(str(p), big / p.name)
    (run / "checkpoints").rmdir()
    (run / "checkpoints").symlink_to(big, target_is_directory=True)
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert (run / "summary.json").is_file() and not os.path.lexists(run / "checkpoints")
    assert (tree(big.parent) | tree(outside)) == before  # the run's step directories went, nothing else


@pytest.mark.parametrize("kind", ["symlink", "hardlink", "fifo", "dangling"])
def test_the_lock_is_never_a_link_or_a_special_file(tmp_path, kind):
    victim, out = tmp_path / "victim.txt", tmp_path / "D"
    victim.write_text("line 1\nline 2\n")
    out.mkdir()
    lock = out / ".lock"
    if kind == "symlink":
        lock.symlink_to(victim)
    elif kind == "hardlink":
        os.link(victim, lock)
    elif kind == "fifo":
        os.mkfifo(lock)
    else:
        lock.symlink_to(tmp_path / "missing" / "created.txt")
    proc = run_cli([*TRAIN_OK, "--steps", "200", "--learning-starts", "200", "--no-necsa", "--out", str(out)], tmp_path)
    assert_refused(proc, kind)
    assert ".lock" in proc.stderr and "remove it" in proc.stderr or "cannot open" in proc.stderr
    assert victim.read_text() == "line 1\nline 2\n" and sorted(p.name for p in out.iterdir()) == [".lock"]
    assert not (tmp_path / "missing").exists()
