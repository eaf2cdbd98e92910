"""Hostile input on the command line and damaged files on disk (issue 12): exit 2 with one line, no
traceback, nothing touched; a damaged newest checkpoint falls back to the one before."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from necsa.cli import main

TRAIN_OK = ["train", "--env", "InvertedPendulum-v5", "--steps", "300", "--quiet"]

# flag -> bad values; each alone on an otherwise good command line
BAD_TRAIN = {
    "--env": ["Nope-v0", "", "ALE/Nothing-v5"],
    "--algo": ["ppo", ""],
    "--seed": ["-1", "x", "1.5", str(2**40)],
    "--steps": ["0", "-5", "1e3", "x", str(2**60)],
    "--preset": ["fast"],
    "--grid": ["1", "0", "-3", "x"],
    "--order": ["0", "-1", "x"],
    "--epsilon": ["-1", "nan", "inf", "1e300", "x"],
    "--mode": ["pixels", "hidden"],
    "--revision": ["later"],
    "--measure": ["vibes"],
    "--projection-dim": ["0", "-2", "many", "99"],
    "--target-hit-rate": ["0", "1.5", "nan"],
    "--calibration-steps": ["0", "-1", "x"],
    "--bounds": ["0", "-1", "nan", "x"],
    "--score-range": ["5,1", "x", "1,2,3", "nan,1", "1e300,1e301"],
    "--baseline": ["median"],
    "--baseline-rate": ["0", "2", "nan"],
    "--form": ["multiplicative"],
    "--prior": ["-1", "nan", "1e20"],
    "--memory-capacity": ["0", "-5", "x"],
    "--eval-every": ["0", "-1"],
    "--eval-episodes": ["0"],
    "--learning-starts": ["-1"],
    "--learning-rate": ["0", "-1", "nan"],
    "--train-freq": ["0"],
    "--n-steps": ["0"],
    "--target-update": ["0"],
    "--exploration-steps": ["0"],
    "--batch-size": ["0", "-1"],
    "--buffer-size": ["0", "-10"],
    "--hidden-sizes": ["0", "-1", "x"],
    "--checkpoint-every": ["-1"],
    "--threads": ["0"],
    "--config": ["/does/not/exist.toml"],
}

BAD_SWEEP = [
    ["--seeds", "5-3"], ["--seeds", "x"], ["--seeds", "0,0"], ["--set", "grid"], ["--set", "nothing=1"],
    ["--set", "grid=1"], ["--set", "epsilon=1e300"], ["--set", "score_range=1"], ["--env", "Nope-v0"],
    ["--necsa", "maybe"], ["--workers", "0"], ["--set", "projection_dim=99"],
]  # fmt: skip


def tree(root: Path) -> dict[str, str]:
    """Every file under ``root`` with a hash of its content."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "necsa.cli", *args], cwd=cwd, capture_output=True, text=True,
                          env=env, timeout=120)  # fmt: skip


def assert_refused(proc: subprocess.CompletedProcess, what: str) -> None:
    err = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, f"{what}: exit {proc.returncode}, stderr {proc.stderr[-500:]}"
    assert len(err) == 1, f"{what}: expected one line, got {err}"
    assert "Traceback" not in proc.stderr and "error" in err[0], what


def test_every_train_flag_refuses_bad_values(tmp_path):
    """One process per case would take minutes: the flags are checked in-process through main(), and
    a sample of them in a real process (one line on stderr, exit 2)."""
    work = tmp_path / "work"
    work.mkdir()
    before = tree(work)
    cwd = os.getcwd()
    os.chdir(work)
    try:
        for flag, values in BAD_TRAIN.items():
            for v in values:
                argv = [*TRAIN_OK, "--out", "run"]
                if flag == "--hidden-sizes":
                    argv += [flag, v, "32"]
                elif flag == "--env":
                    argv = ["train", "--env", v, "--steps", "300", "--quiet", "--out", "run"]
                elif flag in ("--mode", "--n-steps", "--target-update", "--exploration-steps") and v == "hidden":
                    argv += [flag, v]
                else:
                    argv += [flag, v]
                try:
                    code = main(argv)
                except SystemExit as e:  # argparse's own refusals
                    code = e.code
                assert code == 2, f"{flag} {v}: exit {code}"
                assert tree(work) == before, f"{flag} {v} touched files"
    finally:
        os.chdir(cwd)
    for flag, v in [("--steps", "x"), ("--epsilon", "nan"), ("--score-range", "5,1"), ("--projection-dim", "99")]:
        assert_refused(run_cli([*TRAIN_OK, "--out", "run", flag, v], work), f"{flag} {v}")
    assert tree(work) == before


@pytest.mark.parametrize("bad", BAD_SWEEP, ids=lambda b: " ".join(b))
def test_sweep_refuses_bad_values_before_any_run(tmp_path, bad):
    out = tmp_path / "sweep"
    argv = ["sweep", "--env", "InvertedPendulum-v5", "--steps", "300", "--out", str(out), "--quiet"]
    if bad[0] == "--env":
        argv = ["sweep", "--steps", "300", "--out", str(out), "--quiet"]
    try:
        code = main([*argv, *bad])
    except SystemExit as e:
        code = e.code
    assert code == 2
    assert not out.exists(), "a refused sweep created its directory"


def test_report_refuses_damaged_and_partial_logs(tmp_path, capsys):
    from necsa.experiments.train import TrainConfig, train

    small = dict(env="InvertedPendulum-v5", steps=300, learning_starts=100, eval_every=100, eval_episodes=1)
    run = train(TrainConfig.make(**small, hidden_sizes=(16,), batch_size=16, quiet=True, out=str(tmp_path / "r")))
    eval_csv = run / "eval.csv"
    good = eval_csv.read_text()
    # a finished run whose last row was cut in half: an error naming the file and the line
    eval_csv.write_text(good[:-7])
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "rep"), "--reps", "50"]) == 2
    err = capsys.readouterr().err
    assert "eval.csv, line 4" in err and "partial" in err
    # a live run (no summary.json): the partial last row is skipped with a warning, the rest is read
    (run / "summary.json").unlink()
    with pytest.warns(UserWarning, match="eval.csv, line 4: partial last row of a live run"):
        code = main(["report", str(tmp_path), "--out", str(tmp_path / "rep"), "--reps", "50", "--include-unfinished"])
    assert code == 0
    # a malformed row in the middle is an error even in a live run
    lines = good.splitlines(keepends=True)
    eval_csv.write_text(lines[0] + lines[1] + "100,abc,0,0,0\n" + "".join(lines[3:]))
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "rep"), "--include-unfinished"]) == 2
    assert "eval.csv, line 3: malformed row" in capsys.readouterr().err
    # a damaged config.json names the file
    eval_csv.write_text(good)
    (run / "config.json").write_text("{not json")
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "rep"), "--include-unfinished"]) == 2
    assert "config.json: not a readable run config" in capsys.readouterr().err


def test_foreign_out_directory_is_refused_untouched(tmp_path, capsys):
    foreign = tmp_path / "mine"
    (foreign / "checkpoints" / "keep").mkdir(parents=True)
    (foreign / "checkpoints" / "keep" / "data.bin").write_bytes(b"precious")
    (foreign / "episodes.csv").write_text("my own notes\n")
    before = tree(foreign)
    assert main([*TRAIN_OK, "--out", str(foreign)]) == 2
    assert "is not empty and holds no run" in capsys.readouterr().err
    assert tree(foreign) == before
    (tmp_path / "afile").write_text("x")
    assert main([*TRAIN_OK, "--out", str(tmp_path / "afile")]) == 2
    assert "is a file" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([*TRAIN_OK, "--out", str(empty), "--learning-starts", "100", "--eval-every", "300",
                 "--eval-episodes", "1", "--hidden-sizes", "16"]) == 0  # fmt: skip
    assert (empty / "summary.json").exists()
    assert main([*TRAIN_OK, "--out", str(empty)]) == 2  # a finished run is not overwritten
    assert "holds a finished run" in capsys.readouterr().err


def test_damaged_newest_checkpoint_falls_back_to_the_one_before(tmp_path, capfd):
    """SIGKILL after the second checkpoint, alter 100 bytes of the newest model.pt: the resume says
    so, uses the one before, and the run ends identical to one that was never stopped."""
    from necsa.experiments.train import TrainConfig, train
    from tests.experiments.test_train import SMALL, kill_after_first_checkpoint, same_policy

    settings = dict(SMALL, steps=2000, checkpoint_every=500)
    whole = train(TrainConfig.make(**settings, out=str(tmp_path / "whole")))
    killed = tmp_path / "killed"
    argv = ["train", "--out", str(killed)] + [
        f"--{k.replace('_', '-')}={v}" for k, v in settings.items() if k not in ("hidden_sizes", "quiet")
    ] + ["--quiet", "--hidden-sizes", "32", "32"]  # fmt: skip
    kill_after_first_checkpoint(argv, killed, checkpoints=2)
    newest = sorted((killed / "checkpoints").glob("step-*"))[-1]
    model = newest / "model.pt"
    data = bytearray(model.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 100] = bytes(100)
    model.write_bytes(bytes(data))
    capfd.readouterr()
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    err = capfd.readouterr().err
    assert f"checkpoint {newest.name} failed its check (model.pt does not match its SHA-256" in err
    for name in ("eval.csv", "episodes.csv"):
        assert (killed / name).read_text() == (whole / name).read_text(), name
    assert same_policy(killed / "policy.pt", whole / "policy.pt")


def test_no_checkpoint_passing_its_check_is_an_error(tmp_path):
    from necsa.experiments.checkpoint import latest_checkpoint, write_checkpoint_dir

    for step in (500, 1000, 1500):
        write_checkpoint_dir(tmp_path, step, lambda d: (d / "state.json").write_text("{}"))
    kept = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert kept == ["step-000001000", "step-000001500"]  # the newest two
    assert latest_checkpoint(tmp_path).name == "step-000001500"
    for p in (tmp_path / "checkpoints").iterdir():
        (p / "state.json").write_text("{ }")
    with pytest.raises(ValueError, match="no checkpoint passes its check"):
        latest_checkpoint(tmp_path)


def test_any_byte_flip_or_cut_in_a_checkpoint_fails_its_check(tmp_path):
    import numpy as np

    from necsa.experiments.checkpoint import check_checkpoint, write_checkpoint_dir

    def write(d):
        np.savez(d / "buffer.npz", a=np.arange(100.0))
        (d / "state.json").write_text('{"step": 500}')
        (d / "model.pt").write_bytes(bytes(range(256)) * 4)

    ck = write_checkpoint_dir(tmp_path, 500, write)
    assert check_checkpoint(ck) is None
    rng = np.random.default_rng(0)
    for name in ("buffer.npz", "state.json", "model.pt"):
        path = ck / name
        good = path.read_bytes()
        for pos in rng.integers(0, len(good), 25):
            bad = bytearray(good)
            bad[pos] ^= 1 << int(rng.integers(0, 8))
            path.write_bytes(bytes(bad))
            assert name in check_checkpoint(ck)
        path.write_bytes(good[: len(good) // 3])
        assert name in check_checkpoint(ck)
        path.write_bytes(good)
    (ck / "extra.bin").write_bytes(b"x")
    assert "extra.bin unexpected" in check_checkpoint(ck)
