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


# ----------------------------------------------------------------------------------------- readers
@pytest.fixture
def finished_run(tmp_path):
    run = tmp_path / "runs" / "r0"
    assert main([*TRAIN_OK, *TINY, "--steps", "300", "--no-necsa", "--out", str(run)]) == 0
    return run


@pytest.mark.parametrize("name", ["eval.csv", "config.json", "summary.json"])
def test_a_fifo_in_a_run_is_refused_by_the_report_not_waited_on(finished_run, tmp_path, name):
    (finished_run / name).unlink()
    os.mkfifo(finished_run / name)
    proc = run_cli(["report", str(finished_run.parent), "--out", str(tmp_path / "rep")], tmp_path)  # 120 s cap
    assert "Traceback" not in proc.stderr
    if name == "summary.json":  # an unreadable summary makes a run unfinished: skipped, said so
        assert "unfinished" in proc.stderr or "no finished runs" in proc.stderr
    else:
        assert proc.returncode == 2 and "a FIFO, not a file" in proc.stderr


def test_fifos_and_devices_are_refused_wherever_the_package_reads(tmp_path):
    from necsa import Necsa
    from necsa.experiments.config import load_config
    from necsa.io import read_text

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for read in (read_text, Necsa.load):
        with pytest.raises(ValueError, match="a FIFO, not a file"):
            read(fifo)
    (tmp_path / "cfg").mkdir()
    os.mkfifo(tmp_path / "cfg" / "config.json")
    with pytest.raises(ValueError, match="a FIFO, not a file"):
        load_config(tmp_path / "cfg")
    with pytest.raises(ValueError, match="a character device, not a file"):
        read_text("/dev/zero")
    proc = run_cli(["train", "--config", str(fifo), "--quiet"], tmp_path)
    assert_refused(proc, "a FIFO TOML file")


def test_a_sweep_refuses_a_fifo_log_instead_of_hanging(tmp_path):
    out = tmp_path / "S"
    run = out / "InvertedPendulum-v5-td3-0"
    run.mkdir(parents=True)
    os.mkfifo(run / "log.txt")
    proc = run_cli(["sweep", "--env", "InvertedPendulum-v5", "--method", "none", "--seeds", "0", "--steps", "200",
                    "--learning-starts", "200", "--quiet", "--out", str(out)], tmp_path)  # fmt: skip
    assert proc.returncode != 0 and "a FIFO, not a file" in proc.stderr and "Traceback" not in proc.stderr


# ----------------------------------------------------------------------------------------- resume
@pytest.fixture(scope="module")
def two_checkpoints(tmp_path_factory):
    """A run SIGKILLed after its second checkpoint (copied by each test that edits it)."""
    run = tmp_path_factory.mktemp("two") / "run"
    argv = [*TRAIN_OK, *TINY, "--steps", "1500", "--checkpoint-every", "300", "--no-necsa", "--out", str(run)]
    kill_after_first_checkpoint(argv, run, checkpoints=2)
    return run


def rehash(checkpoint: Path) -> None:
    """Rewrite a checkpoint's manifest for its files as they are now (what a crafted file would do)."""
    import hashlib
    import json

    files = {p.relative_to(checkpoint).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(checkpoint.rglob("*")) if p.is_file() and p.name != "manifest.json"}  # fmt: skip
    (checkpoint / "manifest.json").write_text(json.dumps({"files": files}))


def craft_pickle(path: Path, marker: Path) -> None:
    import torch

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"policy": Evil()}, path)


@pytest.mark.parametrize("craft", ["pickle", "zeros", "wrong_keys", "step"])
def test_a_checkpoint_that_passes_its_manifest_but_does_not_load_falls_back(two_checkpoints, tmp_path, craft):
    import json

    import torch

    from necsa.experiments.checkpoint import checkpoint_dirs

    run = tmp_path / "run"
    shutil.copytree(two_checkpoints, run)
    newest = checkpoint_dirs(run)[-1]
    marker = tmp_path / "PWNED"
    if craft == "pickle":
        craft_pickle(newest / "model.pt", marker)
    elif craft == "zeros":
        (newest / "model.pt").write_bytes(bytes(100))
    elif craft == "wrong_keys":
        blob = torch.load(newest / "model.pt", weights_only=True)
        blob["policy"] = {"nonsense": torch.zeros(3)}
        torch.save(blob, newest / "model.pt")
    else:
        state = json.loads((newest / "state.json").read_text())
        state["num_timesteps"] = -100
        (newest / "state.json").write_text(json.dumps(state))
    rehash(newest)
    proc = run_cli(["train", "--resume", str(run), "--quiet"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "weights_only" not in proc.stderr and not marker.exists()
    assert f"{newest.name} failed its check" in proc.stderr and "cannot be loaded" not in proc.stdout
    steps = [int(line.split(",")[0]) for line in (run / "eval.csv").read_text().splitlines()[1:]]
    assert steps == [300, 600, 900, 1200, 1500]
    assert json.loads((run / "summary.json").read_text())["resumed_at"] == [300]  # from the one before


def test_every_checkpoint_unreadable_is_one_line(two_checkpoints, tmp_path):
    from necsa.experiments.checkpoint import checkpoint_dirs

    run = tmp_path / "run"
    shutil.copytree(two_checkpoints, run)
    for ckpt in checkpoint_dirs(run):
        (ckpt / "model.pt").write_bytes(bytes(100))
        rehash(ckpt)
    proc = run_cli(["train", "--resume", str(run), "--quiet"], tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr  # the newest's warning, then the error
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("necsa: error:") and "no checkpoint passes its check" in last
    assert "model.pt holds something other" in last and "weights_only" not in proc.stderr


@pytest.mark.parametrize("damage", ["eval_deleted", "episodes_cut"])
def test_a_resume_refuses_logs_with_fewer_rows_than_its_checkpoint(two_checkpoints, tmp_path, damage):
    run = tmp_path / "run"
    shutil.copytree(two_checkpoints, run)
    before = tree(run)
    if damage == "eval_deleted":
        (run / "eval.csv").unlink()
    else:
        lines = (run / "episodes.csv").read_text().splitlines(keepends=True)
        (run / "episodes.csv").write_text("".join(lines[:3]))
    changed = tree(run)
    proc = run_cli(["train", "--resume", str(run), "--quiet"], tmp_path)
    assert_refused(proc, damage)
    assert "deleted or cut" in proc.stderr
    after = {k: v for k, v in tree(run).items() if k != ".lock"}
    assert after == {k: v for k, v in changed.items() if k != ".lock"} and before


def test_resume_overrides_are_checked_like_new_settings(two_checkpoints, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(two_checkpoints, run)
    for bad in ("0", "-3"):
        proc = run_cli(["train", "--resume", str(run), "--threads", bad, "--quiet"], tmp_path)
        assert_refused(proc, f"--threads {bad}")
        assert "--threads must be in [1, 256]" in proc.stderr


# ----------------------------------------------------------------------------------------- numbers
@pytest.mark.parametrize("beta", [0.5, 200.0, 300.0, 2000.0])
def test_emac_priorities_stay_prioritised_for_any_beta(beta):
    """``G ** beta`` overflowed to inf for a large beta and sampling fell back to uniform, silently."""
    import numpy as np

    from tests.experiments.test_methods import _buffer

    buf, _ = _buffer(beta=beta)
    for t in range(200):  # one episode of 200 rewards of 1: returns up to 86.6
        buf.add(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 2)), np.array([1.0]), np.array([t == 199]), [{}])
    assert buf._cdf is not None and np.isfinite(buf._cdf).all()
    g = buf.returns[: buf.size]
    logp = beta * (np.log(g) - np.log(g.max()))
    want = np.exp(logp) / np.exp(logp).sum()
    np.testing.assert_allclose(np.diff(buf._cdf, prepend=0.0), want, rtol=1e-6, atol=1e-12)  # (a cdf's differences)


@pytest.mark.parametrize(
    ("typed", "stored", "core_range"),
    [("0,1234567", "0,1234567", (0.0, 1234567.0)), ("1000000,1000001", "1000000,1000001", (1e6, 1000001.0)),
     ("0:1000.001", "0,1000.001", (0.0, 1000.001)), ("-0.1,0.3", "-0.1,0.3", (-0.1, 0.3))],
)  # fmt: skip
def test_a_score_range_is_kept_exactly_as_typed(typed, stored, core_range):
    import gymnasium as gym

    from necsa.experiments.config import TrainConfig
    from necsa.experiments.methods.necsa import build_core

    config = TrainConfig.make(env="Hopper-v5", score_range=typed)
    assert config.method_settings.score_range == stored
    assert tuple(build_core(config, gym.make("Hopper-v5")).config.score_range) == core_range


def test_a_sweep_over_nearby_score_ranges_makes_one_run_each(tmp_path, capsys):
    values = "0:1000,0:1000.001,0:1234567,0:1234568"
    assert main(["sweep", "--env", "Hopper-v5", "--method", "necsa", "--set", f"score_range={values}", "--seeds", "0",
                 "--dry-run", "--out", str(tmp_path / "S")]) == 0  # fmt: skip
    out = capsys.readouterr().out
    for name in ("score_range=0,1000-", "score_range=0,1000.001-", "score_range=0,1234567-", "score_range=0,1234568-"):
        assert name in out, out


# ----------------------------------------------------------------------------------------- sweeps
def test_a_sweep_never_hands_back_a_finished_run_of_other_settings(tmp_path):
    out = tmp_path / "S"
    base = ["sweep", "--env", "InvertedPendulum-v5", "--method", "none", "--seeds", "0", "--eval-episodes", "1",
            "--quiet", "--out", str(out)]  # fmt: skip
    assert main([*base, "--steps", "300", "--learning-starts", "300"]) == 0
    before = tree(out)
    proc = run_cli([*base, "--steps", "400", "--learning-starts", "300"], tmp_path)
    assert_refused(proc, "a finished run with other --steps")
    assert "finished run with other settings (steps differ)" in proc.stderr
    assert {k: v for k, v in tree(out).items() if not k.endswith(".lock")} == {
        k: v for k, v in before.items() if not k.endswith(".lock")
    }
    assert main([*base, "--steps", "300", "--learning-starts", "300"]) == 0  # the same settings: skipped


@pytest.mark.parametrize("how", ["cli", "toml"])
def test_a_crossed_setting_no_method_of_the_sweep_reads_is_refused(tmp_path, capsys, how):
    if how == "cli":
        argv = ["sweep", "--env", "InvertedPendulum-v5", "--method", "necsa", "none", "--set", "emac_k=1,3"]
    else:
        spec = tmp_path / "s.toml"
        spec.write_text('env = ["InvertedPendulum-v5"]\nmethod = ["necsa"]\n[set]\nemac_alpha = [0.1, 0.5]\n')
        argv = ["sweep", "--file", str(spec)]
    assert main([*argv, "--dry-run", "--out", str(tmp_path / "S")]) == 2
    err = capsys.readouterr().err
    assert "no run of this sweep reads it (--method emac does)" in err
    assert not (tmp_path / "S").exists()


def test_a_sweeps_progress_counts_each_running_runs_steps(tmp_path):
    from necsa.experiments.config import TrainConfig
    from necsa.experiments.sweep import steps_done

    config = TrainConfig.make(env="InvertedPendulum-v5", out=str(tmp_path / "r"))
    assert steps_done(config) == 0  # not started
    (tmp_path / "r").mkdir()
    rows = "".join(f"{s},1.0,1.0,10,0,0,0,0,0,0\n" for s in range(10, 5001, 10))
    (tmp_path / "r" / "episodes.csv").write_text("step,raw_return,revised_return,length,a,b,c,d,e,f\n" + rows)
    assert steps_done(config) == 5000  # read from the file's end, however long it is
    with open(tmp_path / "r" / "episodes.csv", "a") as f:
        f.write("5010,1.0,1.")  # a row being written
    assert steps_done(config) == 5000
    (tmp_path / "r" / "episodes.csv").unlink()
    os.mkfifo(tmp_path / "r" / "episodes.csv")
    assert steps_done(config) == 0  # never waited on


def test_a_sweeps_bar_shows_steps_while_runs_train(tmp_path):
    argv = ["sweep", "--env", "InvertedPendulum-v5", "--method", "none", "--seeds", "0-1", "--steps", "600",
            "--learning-starts", "600", "--eval-episodes", "1", "--out", str(tmp_path / "S")]  # fmt: skip
    proc = run_cli(argv, tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.replace("\r", "\n").strip().splitlines()
    assert "sweep of 2" in lines[-1] and "1.20k/1.20k" in lines[-1] and "done=2" in lines[-1], lines[-1]
    import re

    shown = [m.group(1) for line in lines if (m := re.search(r"\| *([0-9.]+k?)/1\.20k", line))]
    assert any(v not in ("0", "1.20k") for v in shown), shown  # it moved while the runs trained


# ----------------------------------------------------------------------------------------- reports
RECORDS = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "runs" / "episodic"


def some_runs(*tasks: str) -> list[Path]:
    return [RECORDS / f"{t}-{kind}-{s}" for t in tasks for kind in ("emac-ddpg", "ddpg-learning_rate=0.001")
            for s in (0, 1)]  # fmt: skip


def test_a_report_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    import necsa.experiments.report as report

    out = tmp_path / "O"
    report.write_report(some_runs("Hopper-v5", "Walker2d-v5"), out, reps=50)
    before = tree(out)
    assert "curves_Walker2d-v5.png" in before and "report.md" in before

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(report, "plot_ablations", full_disk)  # after the curves and aggregates were drawn
    with pytest.raises(OSError):
        report.write_report(some_runs("Hopper-v5"), out, reps=50)
    assert tree(out) == before and not list(out.glob(".report-*"))
    monkeypatch.undo()
    report.write_report(some_runs("Hopper-v5"), out, reps=50)  # one task now: the other's figures go
    after = tree(out)
    assert "curves_Walker2d-v5.png" not in after and "curves_Hopper-v5.png" in after
    listed = __import__("json").loads((out / "report.json").read_text())["figures"]
    assert sorted(k for k in after if k.endswith(".png")) == sorted(listed)


def test_a_runs_config_holds_no_path_of_the_machine_that_wrote_it(finished_run):
    import json

    record = json.loads((finished_run / "config.json").read_text())
    assert record["out"] == "r0"  # the run directory's own name
    assert str(finished_run.parent) not in (finished_run / "config.json").read_text()


# ----------------------------------------------------------------------------------------- one-line errors
def test_an_episodic_buffer_empty_at_the_first_update_says_what_to_raise(tmp_path):
    proc = run_cli(["train", "--env", "Pendulum-v1", "--method", "gem", "--steps", "300", "--learning-starts", "1",
                    "--quiet", "--out", str(tmp_path / "g")], tmp_path)  # fmt: skip
    assert_refused(proc, "GEM with no finished episode")
    assert "raise --learning-starts" in proc.stderr and "high <= 0" not in proc.stderr


def test_seeds_with_no_common_evaluation_step_are_named():
    import numpy as np

    from necsa.experiments.report.runs import Run
    from necsa.experiments.report.statistics import summarize

    cfg = {"env": "InvertedPendulum-v5", "method": "none", "algo": "td3", "seed": 0}
    runs = [Run(Path("a"), dict(cfg), np.array([1000, 2000, 3000]), np.ones(3), 0.0, True),
            Run(Path("b"), dict(cfg, seed=1), np.array([700, 1400]), np.ones(2), 0.0, False)]  # fmt: skip
    for r in runs:
        r.label = "TD3"
    with pytest.raises(ValueError, match=r"share no evaluation step.*a \(1000\.\.\), b \(700\.\.\)"):
        summarize(runs)


def test_a_file_at_a_runs_path_stops_the_sweep_before_any_run_starts(tmp_path):
    out = tmp_path / "S"
    out.mkdir()
    (out / "InvertedPendulum-v5-td3-1").write_text("not a run\n")
    proc = run_cli(["sweep", "--env", "InvertedPendulum-v5", "--method", "none", "--seeds", "0-1", "--steps", "200",
                    "--learning-starts", "200", "--workers", "2", "--quiet", "--out", str(out)], tmp_path)  # fmt: skip
    assert_refused(proc, "a file at a run's path")
    assert "is a file, not a run directory" in proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["InvertedPendulum-v5-td3-1"]  # no run began


@pytest.mark.parametrize("edit", ["swapped", "nan", "equal"])
def test_a_saved_auto_abstraction_with_impossible_grid_bounds_is_refused(tmp_path, edit):
    import json

    import numpy as np

    from necsa import Necsa

    rng = np.random.default_rng(0)
    core = Necsa(-np.ones(6), np.ones(6), grid=4, order=2, projection_dim="auto", calibration_steps=200, seed=1)
    while core.calibrating:
        core.process(rng.uniform(-1, 1, (50, 6)), rng.normal(size=50))
    if core.calibration.choice.dim is None:
        pytest.skip("this calibration kept the raw grid: no chosen bounds to damage")
    core.save(tmp_path / "core.npz")
    with np.load(tmp_path / "core.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    chosen = meta["calibration"]["candidates"][meta["calibration"]["chosen"]]
    lo, hi = chosen["low"], chosen["high"]
    chosen["low"], chosen["high"] = {"swapped": (hi, lo), "nan": ([float("nan")] * len(lo), hi),
                                     "equal": (lo, lo)}[edit]  # fmt: skip
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "bad.npz", **arrays)
    Necsa.load(tmp_path / "core.npz")  # the file as saved loads
    with pytest.raises(ValueError, match="grid bounds"):
        Necsa.load(tmp_path / "bad.npz")


@pytest.mark.parametrize(("key", "value"), [("order", 3), ("grid", 8), ("low", "wide"), ("projection_dim", 2)])
def test_a_saved_core_whose_cell_settings_were_edited_is_refused(tmp_path, key, value):
    """Red-team D63: a core file whose order, grid, bounds or projection were edited loaded, and its stored
    keys then missed (hits 0) or hit the wrong cells, with no word. The file holds a fingerprint of the
    keys its settings make; ``epsilon`` may still differ (a setting of the revision, not of the cells)."""
    import json

    import numpy as np

    from necsa import Necsa

    rng = np.random.default_rng(0)
    core = Necsa(-np.ones(3), np.ones(3), grid=4, order=2, epsilon=0.5)
    for _ in range(5):
        core.process(rng.uniform(-1, 1, (30, 3)), rng.normal(size=30))
    core.save(tmp_path / "core.npz")
    with np.load(tmp_path / "core.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    ok = dict(meta, config=dict(meta["config"], epsilon=2.0))
    np.savez(tmp_path / "eps.npz", **dict(arrays, meta=np.array(json.dumps(ok))))
    assert Necsa.load(tmp_path / "eps.npz").epsilon == 2.0
    cfg = dict(meta["config"])
    if value == "wide":
        cfg["low"], cfg["high"] = [-100.0] * 3, [100.0] * 3
    else:
        cfg[key] = value
    edited = dict(arrays, meta=np.array(json.dumps(dict(meta, config=cfg))))
    if key == "projection_dim":
        edited["projection"] = np.random.default_rng(1).standard_normal((3, 2))
    np.savez(tmp_path / "bad.npz", **edited)
    with pytest.raises(ValueError, match="do not make the keys it was saved with"):
        Necsa.load(tmp_path / "bad.npz")


@pytest.mark.parametrize("baseline", [1e300, -50.0, 1.5, float("nan")])
def test_a_saved_behaviour_baseline_outside_the_score_range_is_refused(tmp_path, baseline):
    """Red-team D61: a ``baseline="behaviour"`` core whose saved baseline was edited to 1e300 loaded and
    revised by about 1e300. The baseline averages window scores, so it lies in [0, 1]."""
    import json

    import numpy as np

    from necsa import Necsa

    rng = np.random.default_rng(0)
    core = Necsa(-np.ones(3), np.ones(3), grid=3, order=1, epsilon=0.5, baseline="behaviour")
    for _ in range(8):
        core.process(rng.uniform(-1, 1, (30, 3)), rng.normal(size=30))
    assert core.memory.baseline is not None
    core.save(tmp_path / "core.npz")
    with np.load(tmp_path / "core.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    meta["baseline"] = baseline
    np.savez(tmp_path / "bad.npz", **dict(arrays, meta=np.array(json.dumps(meta))))
    assert Necsa.load(tmp_path / "core.npz").memory.baseline == core.memory.baseline
    with pytest.raises(ValueError, match=r"baseline is .* outside \[0, 1\]"):
        Necsa.load(tmp_path / "bad.npz")


@pytest.mark.parametrize("threads", [0, -3, 257, 100_000])
def test_thread_counts_outside_what_a_process_can_hold_are_refused(threads):
    """Red-team D14: ``--threads 100000`` exhausted the address space with thread stacks, and the
    failed ``import mujoco`` that followed blamed the installation."""
    from necsa.experiments.config import TrainConfig

    with pytest.raises(ValueError, match=r"--threads must be in \[1, 256\]"):
        TrainConfig.make(env="InvertedPendulum-v5", threads=threads)
    TrainConfig.make(env="InvertedPendulum-v5", threads=256)


def test_a_run_that_stopped_before_its_first_checkpoint_can_be_rerun_with_other_settings(tmp_path, capsys):
    """Red-team D3: EMAC's "raise --learning-starts" came after config.json, the CSVs and tb/ were
    written, and the retry with a larger --learning-starts was refused as "a run with other settings",
    so the user had to delete the directory by hand. A run with no checkpoint has nothing to resume:
    the new settings replace it (rows, config and events), with a warning."""
    import json

    out = tmp_path / "e"
    base = ["train", "--env", "InvertedPendulum-v5", "--method", "emac", "--steps", "300", "--eval-every", "300",
            "--eval-episodes", "1", "--hidden-sizes", "16", "--quiet", "--out", str(out)]  # fmt: skip
    assert main([*base, "--learning-starts", "1"]) == 2
    assert "raise --learning-starts" in capsys.readouterr().err
    assert (out / "config.json").exists()
    assert main([*base, "--learning-starts", "200"]) == 0
    err = capsys.readouterr().err
    assert err.count("never reached a checkpoint or logged a row: replacing it") == 1
    assert json.loads((out / "config.json").read_text())["settings"]["ddpg"]["learning_starts"] == 200
    assert sorted(p.name for p in (out / "tb").iterdir()) == ["run_1", "sb3_1"]  # the failed start's (_1) are gone
    # a run with a logged row (or a checkpoint) is never replaced by other settings
    (out / "summary.json").unlink()
    assert main([*base, "--learning-starts", "250"]) == 2
    assert "holds a run with other settings (learning_starts differ)" in capsys.readouterr().err


def test_a_writers_leftover_temporary_file_neither_blocks_nor_stays(tmp_path):
    """Red-team D26: a kill -9 inside atomic_write leaves ``.config.json.k2j3h4.tmp``; the directory was
    then refused as "not empty and holds no run" for good. A leftover is no run, and is removed under
    the lock; other files (a link named like one, a foreign file) stay, and still block."""
    from necsa.io import is_leftover

    run = tmp_path / "r"
    run.mkdir()
    (run / ".lock").write_text("")
    (run / ".config.json.k2j3h4_x.tmp").write_text("{")
    assert is_leftover(".config.json.k2j3h4_x.tmp") and not is_leftover("config.json.tmp")
    assert main([*TRAIN_OK, *TINY, "--steps", "300", "--no-necsa", "--out", str(run)]) == 0
    assert not list(run.glob(".*.tmp")) and (run / "summary.json").exists()
    other = tmp_path / "o"
    other.mkdir()
    (other / ".run.json.abcdefgh.tmp").symlink_to(tmp_path / "r" / "summary.json")
    (other / "notes.txt").write_text("mine\n")
    assert main([*TRAIN_OK, *TINY, "--steps", "300", "--no-necsa", "--out", str(other)]) == 2
    assert (other / ".run.json.abcdefgh.tmp").is_symlink() and (other / "notes.txt").exists()


# ----------------------------------------------------------------------------------------- sweeps across methods
def _expand(tmp_path, **kw):
    from necsa.experiments.sweep import expand

    kw.setdefault("envs", ["InvertedPendulum-v5"])
    return expand(tmp_path / "S", **kw)


def test_a_fixed_method_setting_goes_to_its_methods_runs_only(tmp_path):
    """Red-team D35: TOML ``method = ["emac", "none"]`` with ``[fixed] emac_alpha = 0.5`` was refused
    ("belongs to --method emac, not to this --method none run"); a fixed setting that no method of the
    sweep reads is refused by name, as a crossed one is."""
    runs = {c.method: c.flat() for c in _expand(tmp_path, methods=["emac", "none"], emac_alpha=0.5)}
    assert runs["emac"]["emac_alpha"] == 0.5 and "emac_alpha" not in runs["none"]
    with pytest.raises(ValueError, match=r"setting emac_k: no run of this sweep reads it \(--method emac does\)"):
        _expand(tmp_path, methods=["necsa", "none"], emac_k=3)


def test_a_setting_both_crossed_and_fixed_and_a_repeated_method_are_refused(tmp_path):
    """Red-team D37: ``[set]`` silently won over ``[fixed]``, and ``method = ["emac", "emac"]`` collapsed."""
    with pytest.raises(ValueError, match="learning_starts: both crossed"):
        _expand(tmp_path, methods=["none"], grid={"learning_starts": [100, 200]}, learning_starts=300)
    with pytest.raises(ValueError, match="--method emac given twice"):
        _expand(tmp_path, methods=["emac", "emac"])
    with pytest.raises(ValueError, match="--env InvertedPendulum-v5 given twice"):
        _expand(tmp_path, envs=["InvertedPendulum-v5"] * 2, methods=["none"])


def test_a_sweep_over_backbones_leaves_out_the_pairs_a_method_cannot_run(tmp_path, caplog):
    """Red-team D36: ``method = ["gem", "necsa"]`` with ``algo = ["td3", "ddpg"]`` was refused whole."""
    runs = _expand(tmp_path, methods=["gem", "necsa"], algos=["td3", "ddpg"])
    assert sorted(c.tag for c in runs) == ["gem-td3", "necsa-ddpg", "necsa-td3"]
    assert "not run (the method does not run on that backbone): gem on ddpg" in caplog.text
    with pytest.raises(ValueError, match="--method gem runs on td3, and this sweep's --algo is ddpg"):
        _expand(tmp_path, methods=["gem", "necsa"], algos=["ddpg"])


def test_the_plain_backbone_runs_on_every_backbone_the_sweeps_methods_use(tmp_path):
    """Red-team D38: ``--method emac none`` made EMAC-DDPG and TD3, so EMAC had no baseline."""
    assert sorted(c.tag for c in _expand(tmp_path, methods=["emac", "none"])) == ["ddpg", "emac-ddpg"]
    tags = sorted(c.tag for c in _expand(tmp_path, methods=["emac", "necsa", "none"]))
    assert tags == ["ddpg", "emac-ddpg", "necsa-td3", "td3"]
    assert [c.tag for c in _expand(tmp_path, methods=["none"])] == ["td3"]


def test_a_run_another_sweep_finished_meanwhile_counts_as_finished(tmp_path, monkeypatch):
    """Red-team D32: of two identical sweeps, the second ended rc 1 ("1 busy") though the other had
    finished that run by then, and a worker's ``skipped`` was counted as ``finished``."""
    import necsa.experiments.sweep as sweep

    configs = _expand(tmp_path, methods=["none"], steps=300, learning_starts=300, eval_every=300, eval_episodes=1,
                      hidden_sizes=(16,))  # fmt: skip
    other = tmp_path / "other"
    assert (
        main([*TRAIN_OK, *TINY, "--steps", "300", "--learning-starts", "300", "--no-necsa", "--out", str(other)]) == 0
    )

    def another_process_trains_it(todo, workers, status, bar, show):
        for c in todo:  # locked by the other sweep when this one tried; finished by it since
            status[c.out] = "busy"
            shutil.copytree(other, c.run_dir, dirs_exist_ok=True)

    monkeypatch.setattr(sweep, "_run_local", another_process_trains_it)
    result = sweep.run_sweep(configs, workers=1, progress=False)
    assert result.failed == [] and str(result) == "1 skipped"
    assert sweep._EXIT_STATUS[4] == "skipped" and sweep._EXIT_STATUS[0] == "finished"


# ----------------------------------------------------------------------------------------- reports
def test_a_report_says_when_the_runs_of_a_task_had_different_budgets():
    """Red-team D48: runs of 3000 and 1500 steps were compared side by side with no word."""
    from types import SimpleNamespace

    from necsa.experiments.report import budget_note

    run = lambda label, steps: SimpleNamespace(env="Hopper-v5", label=label, config={"steps": steps}, unit="step")  # noqa: E731
    assert budget_note([run("TD3", 3000), run("NECSA-TD3", 3000)]) == ""
    note = budget_note([run("TD3", 3000), run("DDPG", 1500), run("NECSA-TD3", 1500)])
    assert "Budgets differ within a task" in note and "Hopper-v5: DDPG 1500, NECSA-TD3 1500, TD3 3000" in note


@pytest.mark.parametrize("damage", ["eval.csv cut mid-row", "config.json cut"])
def test_a_damaged_finished_run_is_left_out_of_the_report_not_the_report_stopped(finished_run, tmp_path, damage):
    """Red-team D51: one finished run with a cut eval.csv or config.json stopped the whole report, while a
    damaged summary.json only left its run out. Now every damaged file leaves its run out, said so."""
    from necsa.experiments.report import write_report

    bad = finished_run.parent / "r1"
    shutil.copytree(finished_run, bad)
    name = damage.split()[0]
    text = (bad / name).read_text()
    (bad / name).write_text(text[: len(text) - 7] if name == "eval.csv" else text[:300])
    left: list = []
    report = write_report(finished_run.parent, tmp_path / "rep", reps=50, on_skip=lambda d, why: left.append((d, why)))
    assert report["runs"] == 1 and [d.name for d, _ in left] == ["r1"]
    assert "a damaged file" in left[0][1] and "restore it or remove the run" in left[0][1]


# ----------------------------------------------------------------------------------------- links
def test_a_loop_of_links_or_a_link_to_nowhere_at_out_is_one_clear_error(tmp_path, capsys):
    """Red-team D60: ``ln -s loopA loopA; train --out loopA`` said ``[Errno 17] File exists``, ``--out
    loopA/sub`` ``[Errno 40] Too many levels of symbolic links``, and the sweep drew its bar first."""
    loop, dangling = tmp_path / "loopA", tmp_path / "dangling"
    loop.symlink_to(loop)
    dangling.symlink_to(tmp_path / "nowhere")
    for out in (loop, loop / "sub", dangling):
        assert main([*TRAIN_OK, *TINY, "--no-necsa", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "a loop of symbolic links" in err or "which does not exist" in err
        assert "Errno" not in err
    assert main(["sweep", "--env", "InvertedPendulum-v5", "--method", "none", "--out", str(loop), "--quiet"]) == 2
    captured = capsys.readouterr()
    assert "a loop of symbolic links" in captured.err and "sweep of" not in captured.err + captured.out
    assert main(["report", str(tmp_path), "--out", str(loop / "rep")]) == 2
    assert "a loop of symbolic links" in capsys.readouterr().err


def test_a_report_replaces_a_linked_report_file_never_writes_through_it(finished_run, tmp_path):
    """Red-team D55: ``O/report.md`` a link to another file: the report replaces the link (each file is
    moved into place by a rename), the file it pointed to is untouched."""
    from necsa.experiments.report import write_report

    out, victim = tmp_path / "O", tmp_path / "victim_r.md"
    out.mkdir()
    victim.write_text("mine\n")
    (out / "report.md").symlink_to(victim)
    write_report(finished_run.parent, out, reps=50)
    assert victim.read_text() == "mine\n"
    assert not (out / "report.md").is_symlink() and (out / "report.md").read_text().startswith("# NECSA report")
