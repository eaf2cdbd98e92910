"""Hardening, round two (issue 24): one writer for every file, one writer per run directory, resume and
load that check what they trust, and one-line errors where tracebacks were."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from necsa import Necsa
from necsa.cli import main
from tests.experiments.test_faults import TRAIN_OK, assert_refused, run_cli, tree

TINY = ["--learning-starts", "100", "--eval-every", "300", "--eval-episodes", "1", "--hidden-sizes", "16"]


def files(root: Path) -> dict[str, str]:
    """:func:`tree` without the lock file (whose holder line each process rewrites)."""
    return {k: v for k, v in tree(root).items() if k != ".lock"}


def small_core(**kw) -> Necsa:
    rng = np.random.default_rng(0)
    core = Necsa(-np.ones(3), np.ones(3), grid=4, order=2, **kw)
    for _ in range(20):
        core.process(rng.uniform(-1, 1, (30, 3)), rng.normal(size=30))
    return core


# ----------------------------------------------------------------------------------------- one writer
def test_save_refuses_targets_that_are_not_files(tmp_path, capsys):
    core = small_core()
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    link = tmp_path / "link-to-fifo"
    link.symlink_to(fifo)
    folder = tmp_path / "folder"
    folder.mkdir()
    for target in (fifo, link, folder):
        with pytest.raises(ValueError, match="not a file"):
            core.save(target)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and link.is_symlink() and folder.is_dir()
    assert main(["demo", "--episodes", "3", "--save", str(fifo)]) == 2
    assert "is a FIFO, not a file" in capsys.readouterr().err
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo", "folder", "link-to-fifo"]  # no temporary files


def test_save_through_a_link_replaces_the_file_it_points_to(tmp_path):
    core = small_core()
    target = tmp_path / "real.npz"
    target.write_bytes(b"old")
    link = tmp_path / "link.npz"
    link.symlink_to(target)
    core.save(link)
    assert link.is_symlink() and Necsa.load(target).memory.n_episodes == 20


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_written_files_keep_the_umask(tmp_path, umask):
    from necsa.io import atomic_write

    old = os.umask(umask)
    try:
        small_core().save(tmp_path / "core.npz")
        atomic_write(tmp_path / "notes.txt", "x")
    finally:
        os.umask(old)
    for name in ("core.npz", "notes.txt"):
        assert stat.S_IMODE(os.stat(tmp_path / name).st_mode) == 0o666 & ~umask, name
    (tmp_path / "notes.txt").chmod(0o640)  # a file that is replaced keeps its mode
    atomic_write(tmp_path / "notes.txt", "y")
    assert stat.S_IMODE(os.stat(tmp_path / "notes.txt").st_mode) == 0o640


def _disk_full_for(monkeypatch, fragment: str) -> None:
    """Every write into a file whose name holds ``fragment`` fails as on a full disk."""
    from necsa import io as nio

    original = nio._File.write

    def write(self, b):
        if fragment in str(self.name):
            self.error = OSError(errno.ENOSPC, "No space left on device")
            raise self.error
        return original(self, b)

    monkeypatch.setattr(nio._File, "write", write)


@pytest.mark.parametrize("fragment", ["policy.pt", "model.pt", "necsa_memory.npz", "summary.json"])
def test_disk_full_is_one_line_and_leaves_nothing_half_written(tmp_path, capsys, monkeypatch, fragment):
    """The final policy, a checkpoint's torch file (torch wraps the failure in a RuntimeError), the final
    memory, the summary: exit 2 with one line naming the file, no truncated file, the run resumable."""
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        _disk_full_for(m, fragment)
        code = main([*TRAIN_OK, *TINY, "--steps", "700", "--checkpoint-every", "300", "--out", str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(err) == 1, err
    assert "No space left on device" in err[0] and fragment in err[0] and "nothing was written" in err[0]
    assert not (out / "summary.json").exists()  # not marked finished
    assert not list(out.rglob(f".{fragment}*")) and not list(out.rglob("*.tmp"))  # no leftovers
    if fragment != "model.pt":  # failed at the end: a checkpoint from step 300 or 600 is there
        assert (out / "checkpoints").is_dir()
    if fragment == "policy.pt":
        assert not (out / "policy.pt").exists()  # never a truncated policy
    assert main(["train", "--resume", str(out), "--quiet"]) == 0  # with space again, it finishes
    assert (out / "summary.json").exists()
    assert Necsa.load(out / "necsa_memory.npz").memory.n_episodes > 0


# ----------------------------------------------------------------------------------------- one writer per run
LOCK_HOLDER = """
import sys, time
from necsa.experiments.lock import run_lock
with run_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(120)
"""


@pytest.fixture
def held(tmp_path):
    """A run directory whose lock another process holds."""
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    yield run_dir, proc.pid
    proc.kill()
    proc.wait()


def test_train_and_sweep_refuse_a_run_directory_another_process_writes(held, capsys):
    from necsa.experiments.sweep import run_one
    from necsa.experiments.train import TrainConfig

    run_dir, pid = held
    before = tree(run_dir)
    assert main([*TRAIN_OK, *TINY, "--out", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert f"is being written by pid {pid} on " in err and "since" in err
    config = TrainConfig.make(env="InvertedPendulum-v5", steps=300, out=str(run_dir), quiet=True)
    assert run_one(config) == "busy"
    assert tree(run_dir) == before  # neither wrote anything


def test_a_sweep_reports_a_run_another_process_trains_as_busy_not_failed(tmp_path, capsys):
    """Two sweeps over one --out share the work (run locks): the run the other holds is ``busy``, with
    no error.txt to point at; the sweep still exits 1, as not every run finished here."""
    out = tmp_path / "sweep"
    run_dir = out / "InvertedPendulum-v5-td3-0"
    proc = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(run_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        # the locked run never starts: no training flags needed
        argv = ["sweep", "--env", "InvertedPendulum-v5", "--necsa", "off", "--seeds", "0", "--steps", "300",
                "--workers", "1", "--quiet", "--out", str(out)]  # fmt: skip
        assert main(argv) == 1
    finally:
        proc.kill()
        proc.wait()
    printed = capsys.readouterr().out
    assert "1 busy" in printed and f"busy: {run_dir}" in printed and "failed:" not in printed
    assert not (run_dir / "error.txt").exists()


def test_two_train_processes_on_one_out(tmp_path):
    """The second `necsa train` on the same --out is refused at once, naming the first; the first
    finishes alone, and its directory is one run."""
    out = tmp_path / "run"
    argv = [*TRAIN_OK, *TINY, "--steps", "3000", "--out", str(out)]
    first = subprocess.Popen([sys.executable, "-m", "necsa.cli", *argv], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "config.json").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    second = run_cli(argv, tmp_path)
    assert_refused(second, "second writer")
    assert f"pid {first.pid}" in second.stderr
    assert first.wait(timeout=300) == 0
    assert (out / "summary.json").exists()


# ----------------------------------------------------------------------------------------- resume checks
@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    """A --no-necsa run SIGKILLed after its first checkpoint (copied for each test that edits it)."""
    from tests.experiments.test_train import kill_after_first_checkpoint

    run_dir = tmp_path_factory.mktemp("interrupted") / "run"
    argv = [*TRAIN_OK, *TINY, "--steps", "100000", "--checkpoint-every", "300", "--no-necsa", "--out", str(run_dir)]
    kill_after_first_checkpoint(argv, run_dir)
    return run_dir


@pytest.mark.parametrize(
    "field, value, named",
    [("seed", 1, "seed"), ("learning_rate", 0.001, "learning_rate"), ("steps", 200, "steps"),
     ("env", "Hopper-v5", "env"), ("gamma", 0.9, "gamma")],
)  # fmt: skip
def test_resume_refuses_a_config_that_no_longer_matches_its_checkpoint(interrupted, tmp_path, capsys, field,
                                                                       value, named):  # fmt: skip
    run_dir = tmp_path / "run"
    shutil.copytree(interrupted, run_dir)
    path = run_dir / "config.json"
    record = json.loads(path.read_text())
    owner = next((part for part in record["settings"].values() if field in part), record)  # nested by owner
    owner[field] = value
    path.write_text(json.dumps(record))
    before = files(run_dir)
    assert main(["train", "--resume", str(run_dir), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert files(run_dir) == before
    # a sweep over the directory with the edited settings is refused the same way
    from necsa.experiments.sweep import run_one
    from necsa.experiments.train import load_config

    config = dataclasses.replace(load_config(run_dir), out=str(run_dir))
    assert run_one(config) == "failed"
    assert named in (run_dir / "error.txt").read_text()


def test_checkpoints_record_the_settings_they_were_trained_with(interrupted, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(interrupted, run_dir)
    record = json.loads((run_dir / "config.json").read_text())
    record["steps"] = 900  # (the checkpoint's own settings say 100000)
    (run_dir / "config.json").write_text(json.dumps(record))
    assert main(["train", "--resume", str(run_dir), "--quiet"]) == 2
    record["steps"] = 100000
    (run_dir / "config.json").write_text(json.dumps(record))
    checkpoint = sorted((run_dir / "checkpoints").glob("step-*"))[-1]
    saved = json.loads((checkpoint / "run.json").read_text())["config"]
    assert saved["seed"] == 0 and saved["steps"] == 100000 and saved["method"] == "none"


# ----------------------------------------------------------------------------------------- the report
def _fake_run(run_dir: Path, seed: int = 0, **settings) -> None:
    from necsa.experiments.train import TrainConfig

    run_dir.mkdir(parents=True)
    record = TrainConfig.make(env="InvertedPendulum-v5", seed=seed, steps=1000, **settings).to_record()
    (run_dir / "config.json").write_text(json.dumps(record))
    (run_dir / "eval.csv").write_text("step,mean,std,min,max\n500,10,0,10,10\n1000,20,0,20,20\n")
    (run_dir / "summary.json").write_text("{}")


def test_report_refuses_two_copies_of_one_run(tmp_path, capsys):
    root = tmp_path / "runs"
    _fake_run(root / "a-0", seed=0)
    _fake_run(root / "a-1", seed=1)
    _fake_run(root / "b-0", seed=0, method="none")
    assert main(["report", str(root), "--out", str(tmp_path / "report"), "--reps", "50"]) == 0
    shutil.copytree(root / "a-1", root / "backup" / "a-1")
    assert main(["report", str(root), "--out", str(tmp_path / "report2"), "--reps", "50"]) == 2
    err = capsys.readouterr().err
    assert "a-1" in err and "backup" in err and "the same run" in err
    # another evaluation cadence or checkpoint interval does not make it another run
    shutil.rmtree(root / "backup")
    _fake_run(root / "c-1", seed=1, eval_every=250, checkpoint_every=0)
    assert main(["report", str(root), "--out", str(tmp_path / "report3"), "--reps", "50"]) == 2


def test_report_says_which_run_directories_it_did_not_read(tmp_path, capsys):
    """An unfinished run, one with nothing evaluated, or one whose summary.json is damaged is left out
    of a report: the report says so (one line each), and with nothing readable the error says what it
    found instead of "no runs"."""
    root = tmp_path / "runs"
    _fake_run(root / "a-0", seed=0)
    _fake_run(root / "a-1", seed=1)
    (root / "a-1" / "summary.json").unlink()  # still training
    _fake_run(root / "a-2", seed=2)
    (root / "a-2" / "eval.csv").write_text("step,mean,std,min,max\n")  # finished, but never evaluated
    _fake_run(root / "a-3", seed=3)
    (root / "a-3" / "summary.json").write_text('{"final": ')  # damaged: not read as a finished run
    assert main(["report", str(root), "--out", str(tmp_path / "report"), "--reps", "50"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert [line for line in err if "not read" in line] == [
        f"  not read: {root / 'a-1'}: unfinished (no summary.json; --include-unfinished reads it)",
        f"  not read: {root / 'a-2'}: no evaluation yet (eval.csv missing or empty)",
        f"  not read: {root / 'a-3'}: summary.json is damaged (not a JSON object): restore it, or delete it "
        "and read the run with --include-unfinished",
    ]
    assert (root / "a-3" / "summary.json").read_text() == '{"final": '  # a report never writes into a run
    assert main(["report", str(root / "a-1"), "--out", str(tmp_path / "report2"), "--reps", "50"]) == 2
    assert "no finished runs" in (err := capsys.readouterr().err) and ": 1 unfinished (no summary.json" in err


# ----------------------------------------------------------------------------------------- the core
def test_the_core_refuses_a_second_thread_and_stays_consistent(tmp_path, monkeypatch):
    core = small_core()
    inside, release = threading.Event(), threading.Event()
    observe = core.memory.observe

    def slow_observe(*args, **kwargs):
        inside.set()
        release.wait(10)
        return observe(*args, **kwargs)

    monkeypatch.setattr(core.memory, "observe", slow_observe)
    rng = np.random.default_rng(1)
    x, r = rng.uniform(-1, 1, (30, 3)), rng.normal(size=30)
    first = threading.Thread(target=core.process, args=(x, r))
    first.start()
    assert inside.wait(10)
    stream = core.stream(1)
    for call in (lambda: core.process(x, r), lambda: core.deltas(core.keys(x)), lambda: core.save(tmp_path / "m.npz"),
                 lambda: stream.step(x[:1], r[:1], [True])):  # fmt: skip
        errors = []
        t = threading.Thread(target=_catch, args=(call, errors))
        t.start()
        t.join(10)
        assert len(errors) == 1 and isinstance(errors[0], RuntimeError) and "single-threaded" in str(errors[0])
    release.set()
    first.join(10)
    assert core.memory.n_episodes == 21  # the first thread's episode, and none of the refused calls
    core.save(tmp_path / "m.npz")
    assert Necsa.load(tmp_path / "m.npz").memory.n_episodes == 21


def _catch(call, errors):
    try:
        call()
    except Exception as e:
        errors.append(e)


def _edit(src: Path, dst: Path, meta=None, arrays=None) -> Path:
    with np.load(src) as f:
        a = {k: f[k] for k in f.files}
    m = json.loads(str(a["meta"]))
    if meta:
        meta(m)
    if arrays:
        arrays(a)
    a["meta"] = np.array(json.dumps(m))
    np.savez(dst, **a)
    return dst


def _set(d, key, value):
    d[key] = value


EDITS = {
    "running sum": (dict(meta=lambda m: m["tables"][0].update(sum_of_averages=m["tables"][0]["sum_of_averages"] + 3)),
                    "sum_of_averages"),
    "g_max inf": (dict(meta=lambda m: _set(m, "g_max", float("inf"))), "g_max"),
    "g_min nan": (dict(meta=lambda m: _set(m, "g_min", float("nan"))), "g_min"),
    "count near 2^63": (dict(arrays=lambda a: a["counts"].__setitem__(0, 2**63 - 2)), "counts"),
    "a sum edited": (dict(arrays=lambda a: a["sums"].__setitem__(0, a["sums"][0] + 1e6)), "averages"),
    "n_episodes float": (dict(meta=lambda m: _set(m, "n_episodes", 20.5)), "n_episodes"),
    "n_episodes 0": (dict(meta=lambda m: _set(m, "n_episodes", 0)), "n_episodes"),
    "nan projection": (dict(arrays=lambda a: a["projection"].__setitem__((0, 0), np.nan)), "projection"),
    "projection shape": (dict(arrays=lambda a: a.__setitem__("projection", a["projection"][:, :1])), "projection"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(EDITS))
def test_load_checks_every_invariant_it_relies_on(tmp_path, case):
    small_core(projection_dim=2).save(tmp_path / "good.npz")
    edit, field = EDITS[case]
    bad = _edit(tmp_path / "good.npz", tmp_path / "bad.npz", **edit)
    with pytest.raises(ValueError) as e:
        Necsa.load(bad)
    assert str(bad) in str(e.value) and field in str(e.value), str(e.value)
    core = small_core(projection_dim=2)
    before = core.memory.state()
    with pytest.raises(ValueError):
        core.load_memory(bad)
    assert core.memory.state().n_episodes == before.n_episodes  # unchanged


def test_load_checks_bounded_and_prior_memories(tmp_path):
    small_core(capacity=15, prior=1.0).save(tmp_path / "good.npz")
    Necsa.load(tmp_path / "good.npz")
    for edit, field in [
        (dict(meta=lambda m: m["tables"][0].update(sum_of_weights=m["tables"][0]["sum_of_weights"] * 2)),
         "sum_of_weights"),
        (dict(arrays=lambda a: a["last"].__setitem__(np.flatnonzero(a["last"] >= 0)[0], 10**6)), "last updated"),
    ]:  # fmt: skip
        bad = _edit(tmp_path / "good.npz", tmp_path / "bad.npz", **edit)
        with pytest.raises(ValueError, match=field):
            Necsa.load(bad)


def test_load_refuses_an_empty_calibration_episode(tmp_path):
    core = Necsa(-np.ones(3), np.ones(3), grid=4, order=2, projection_dim="auto", calibration_steps=10**6)
    rng = np.random.default_rng(0)
    for _ in range(3):
        core.process(rng.uniform(-1, 1, (30, 3)), rng.normal(size=30))
    core.save(tmp_path / "good.npz")
    assert Necsa.load(tmp_path / "good.npz").calibrating

    def add_empty(a):
        a["calib_lengths"] = np.concatenate([a["calib_lengths"], [0]]).astype(np.int64)
        a["calib_has_values"] = np.concatenate([a["calib_has_values"], [False]])

    bad = _edit(tmp_path / "good.npz", tmp_path / "bad.npz", arrays=add_empty)
    with pytest.raises(ValueError, match="calib_lengths"):
        Necsa.load(bad)


@pytest.mark.parametrize("name", ["epsilon", "prior", "gamma", "baseline_rate", "target_hit_rate", "calibration_steps"])
def test_integers_beyond_float_range_are_value_errors(name):
    with pytest.raises(ValueError, match=name):
        Necsa([0, 0], [1, 1], **{name: 10**400})
    with pytest.raises(ValueError, match="beyond float range"):
        Necsa([0, 0], [10**400, 1])
    with pytest.raises(ValueError, match="score_range"):
        Necsa([0, 0], [1, 1], score_range=(0, 10**400))
    with pytest.raises(ValueError, match="beyond float range"):
        small_core().process(np.zeros((5, 3)), [10**400] * 5)


# ----------------------------------------------------------------------------------------- one-line errors
def test_non_box_spaces_are_refused_in_one_line(tmp_path):
    for env in ("FrozenLake-v1", "Blackjack-v1", "CartPole-v1"):
        proc = run_cli(["train", "--env", env, "--steps", "300", "--quiet", "--out", "run"], tmp_path)
        assert_refused(proc, env)
        assert "Box" in proc.stderr
        proc = run_cli(["sweep", "--env", env, "--out", "sweep", "--dry-run"], tmp_path)
        assert_refused(proc, f"sweep {env}")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no directory left behind


SWEEP_FILES = {
    "set = 3": "set = 3",
    "fixed = 3": "fixed = 3",
    "unknown key": "nope = 3",
    "unknown [set] name": "[set]\nnothing = [1, 2]",
    "unknown [fixed] name": "[fixed]\nnothing = 1",
    "a nested [set] value": "[set]\norder = [[1], [2]]",
    "env = 3": "env = 3",
    "bad seeds": 'seeds = [0, "x"]',
    "workers text": 'workers = "two"',
    "broken TOML": "env = [",
}


@pytest.mark.parametrize("case", list(SWEEP_FILES))
def test_malformed_sweep_files_are_one_line_errors(tmp_path, capsys, case):
    body = SWEEP_FILES[case]
    head = "" if body.startswith("env") else 'env = "InvertedPendulum-v5"\n'
    path = tmp_path / "sweep.toml"
    path.write_text(f'out = "{tmp_path / "out"}"\n{head}{body}\n')
    assert main(["sweep", "--file", str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0], err
    assert not (tmp_path / "out").exists()


def test_a_sweep_file_necsa_text_is_one_value(tmp_path, capsys):
    path = tmp_path / "sweep.toml"
    path.write_text(f'env = "InvertedPendulum-v5"\nout = "{tmp_path / "out"}"\nnecsa = "on"\nseeds = "0-1"\n')
    assert main(["sweep", "--file", str(path), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == "2 runs" and all("necsa-td3" in line for line in lines[:-1])


def test_cli_refusals_that_were_tracebacks(tmp_path, capsys):
    config = tmp_path / "run.toml"
    config.write_text('env = "InvertedPendulum-v5"\nsteps = 300\nhidden_sizes = 64\n')
    cases = [
        ["train", "--config", str(config), "--quiet", "--out", str(tmp_path / "r")],
        ["report", str(tmp_path), "--out", str(tmp_path / "rep"), "--reps", "0"],
        ["demo", "--episodes", "0"],
        ["demo", "--length", "0"],
        ["sweep", "--env", "InvertedPendulum-v5", "--out", str(tmp_path / "s"), "--set", "order=1", "--set",
         "order=2", "--dry-run"],
    ]  # fmt: skip
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "necsa: error" in err[0], (argv, err)
    assert not (tmp_path / "r").exists() and not (tmp_path / "s").exists()


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_cuda_is_refused(tmp_path):
    proc = run_cli([*TRAIN_OK, "--device", "cuda", "--out", "run"], tmp_path)
    assert_refused(proc, "--device cuda")
    assert "CUDA" in proc.stderr and not (tmp_path / "run").exists()


def test_ctrl_c_is_one_line_exit_130_and_the_run_stays_resumable(tmp_path):
    from necsa.experiments.checkpoint import latest_checkpoint

    out = tmp_path / "run"
    argv = [*TRAIN_OK, *TINY, "--steps", "100000", "--checkpoint-every", "300", "--out", str(out)]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    # a shell's background job (`bash .ci/run &`, nohup) ignores SIGINT, and so would the run, which
    # inherits it: give the run the default disposition, as a terminal's Ctrl-C finds it
    proc = subprocess.Popen([sys.executable, "-m", "necsa.cli", *argv], stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    deadline = time.monotonic() + 120
    while latest_checkpoint(out) is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert latest_checkpoint(out) is not None, "no checkpoint within 120 s: the interrupt would land anywhere"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=180)
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 130 and len(lines) == 1 and "Traceback" not in err, err
    assert "interrupted" in lines[0] and "--resume" in lines[0]
    assert latest_checkpoint(out) is not None and not (out / "summary.json").exists()
