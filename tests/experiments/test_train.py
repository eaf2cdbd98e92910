"""`necsa train`: short runs on InvertedPendulum-v5 and the checks made before training."""

from __future__ import annotations

import csv
import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from necsa import Necsa
from necsa.cli import main
from necsa.experiments.checkpoint import MANIFEST, latest_checkpoint
from necsa.experiments.train import TrainConfig, train

SMALL = dict(
    env="InvertedPendulum-v5",
    steps=1200,
    learning_starts=400,
    eval_every=400,
    eval_episodes=2,
    hidden_sizes=(32, 32),
    batch_size=64,
    quiet=True,
)


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_necsa_run_revises_and_logs(tmp_path):
    run = train(TrainConfig.make(**SMALL, out=str(tmp_path / "necsa")))
    evals = read_csv(run / "eval.csv")
    assert [int(r["step"]) for r in evals] == [400, 800, 1200]
    eps = read_csv(run / "episodes.csv")
    assert len(eps) > 10
    patterns = [int(r["patterns"]) for r in eps]
    assert patterns == sorted(patterns) and patterns[-1] > patterns[0]  # memory grows
    assert any(float(r["mean_abs_delta"]) > 0 for r in eps)
    assert any(float(r["revised_return"]) != float(r["raw_return"]) for r in eps)
    # each row's step is the env step at which its episode ended
    assert [int(r["step"]) for r in eps] == np.cumsum([int(r["length"]) for r in eps]).tolist()
    core = Necsa.load(run / "necsa_memory.npz")
    assert core.memory.n_episodes == len(eps)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["necsa_core"]["grid"] == 10 and cfg["versions"]["stable_baselines3"]
    assert cfg["versions"]["mujoco"] and cfg["versions"]["cpu"]  # what a seed reproduces a run on
    assert (run / "tb").is_dir()


def test_baseline_run_revises_nothing(tmp_path):
    run = train(TrainConfig.make(**SMALL, method="none", out=str(tmp_path / "td3")))
    eps = read_csv(run / "episodes.csv")
    assert len(eps) > 10
    assert all(r["raw_return"] == r["revised_return"] for r in eps)
    assert [int(r["step"]) for r in eps] == np.cumsum([int(r["length"]) for r in eps]).tolist()
    assert not (run / "necsa_memory.npz").exists()
    assert len(read_csv(run / "eval.csv")) == 3


def test_episode_mode_buffer_matches_core(tmp_path):
    """Train through the library pieces directly and compare the buffer with a replayed core."""
    import gymnasium as gym
    from stable_baselines3 import TD3

    from necsa.adapters.sb3 import NecsaReplayBuffer
    from necsa.experiments.train import build_core

    cfg = TrainConfig.make(**SMALL)
    env = gym.make(cfg.env)
    core = build_core(cfg, env)
    model = TD3(
        "MlpPolicy",
        env,
        learning_starts=300,
        batch_size=64,
        policy_kwargs=dict(net_arch=[32, 32]),
        replay_buffer_class=NecsaReplayBuffer,
        replay_buffer_kwargs=dict(necsa=core),
        seed=0,
        device="cpu",
    )
    model.learn(1000)
    buf = model.replay_buffer
    ref = build_core(cfg, env)
    n = buf.pos - int(buf._ep_len[0])  # slots of finished episodes
    x = np.concatenate([buf.observations[:n, 0], buf.env_action(buf.actions[:n, 0])], axis=1)
    ends = np.flatnonzero(buf.dones[:n, 0]) + 1
    start = 0
    for end in ends:
        revised = ref.process_episode(x[start:end], buf.raw_rewards[start:end, 0].astype(np.float64))
        np.testing.assert_allclose(buf.rewards[start:end, 0], revised.astype(np.float32), atol=1e-6)
        start = end
    assert len(ref.memory) == len(core.memory) > 0
    assert (buf.rewards[:n] != buf.raw_rewards[:n]).any()
    assert set(np.unique(buf.raw_rewards[:n, 0]).tolist()) <= {0.0, 1.0}  # raw pendulum rewards stay raw


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "NoSuchEnv-v0"], "unknown env 'NoSuchEnv-v0'"),
        (["--env", "Hopper-v5", "--preset", "mine"], "unknown preset 'mine'"),
        (["--env", "Pusher-v5"], "no preset and its observation dimension 0 is unbounded: give --bounds B"),
        (["--env", "Hopper-v5", "--epsilon", "-1"], "--epsilon must be a finite number >= 0"),
        (["--env", "Hopper-v5", "--algo", "sac"], "invalid choice"),
    ],
)
def test_bad_settings_fail_before_training(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    try:
        rc = main(["train", "--quiet", "--steps", "10", "--out", str(out), *argv])
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (out / "eval.csv").exists()


def test_config_file_and_unknown_keys(tmp_path, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text('env = "InvertedPendulum-v5"\nsteps = 10\ngrdi = 5\n')
    assert main(["train", "--config", str(cfg), "--quiet", "--out", str(tmp_path / "r")]) == 2
    assert "unknown settings grdi" in capsys.readouterr().err


def tb_scalars(directory) -> dict[str, np.ndarray]:
    """The scalars of the TensorBoard event files in ``directory``, per tag in step order; a step
    logged twice stays twice. The accumulator gives them in the order it read the files, by name:
    a time in whole seconds, then the pid, so a killed child's file opened in the same second as
    the resuming test process's (a lower pid) is read after it."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(directory))
    events.Reload()
    return {
        tag: np.array([e.value for e in sorted(events.Scalars(tag), key=lambda e: e.step)])
        for tag in events.Tags()["scalars"]
    }


def recorded(run_dir) -> dict:
    """A run's ``config.json`` with its settings, nested by owner, read flat beside the rest."""
    record = json.loads((Path(run_dir) / "config.json").read_text())
    for part in record.pop("settings").values():
        record.update(part)
    return record


def same_policy(a, b):
    import torch

    pa, pb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
    return pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)


def kill_after_first_checkpoint(argv, run_dir, checkpoints=1):
    """Start ``necsa ARGV`` in a process, SIGKILL it once its first (or ``checkpoints``-th) checkpoint is complete."""
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "necsa.cli", *argv])
    deadline = time.monotonic() + 300
    while len(list((run_dir / "checkpoints").glob("step-*/state.json"))) < checkpoints and time.monotonic() < deadline:
        assert proc.poll() is None, "the run ended before its first checkpoint"
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (run_dir / "summary.json").exists(), "the run finished before it was killed"


@pytest.mark.parametrize("necsa, revision", [(True, "episode"), (True, "sample"), (False, "episode")])
def test_resume_after_sigkill_is_identical(tmp_path, necsa, revision):
    """Kill a run with SIGKILL after its first checkpoint, resume it: same logs, same final policy."""
    settings = dict(SMALL, steps=2000, checkpoint_every=500, method="necsa" if necsa else "none")
    if necsa:
        settings["revision"] = revision  # (a NECSA setting: the plain backbone's run refuses it)
    whole = train(TrainConfig.make(**settings, out=str(tmp_path / "whole")))
    assert not (whole / "checkpoints").exists()  # a finished run keeps no checkpoints

    killed = tmp_path / "killed"
    argv = ["train", "--out", str(killed)] + [
        f"--{k.replace('_', '-')}={v}" for k, v in settings.items() if k not in ("hidden_sizes", "quiet", "necsa")
    ]
    argv += ["--quiet", "--hidden-sizes", "32", "32"] + ([] if necsa else ["--no-necsa"])
    kill_after_first_checkpoint(argv, killed)
    state = latest_checkpoint(killed) / "run.json"
    cpu_before = json.loads(state.read_text())["cpu_seconds"]  # the killed process's CPU time
    if not necsa:  # a checkpoint from before the CPU time was kept: the total is unknown, not too small
        state.write_text(json.dumps({k: v for k, v in json.loads(state.read_text()).items() if k != "cpu_seconds"}))
        manifest = state.parent / MANIFEST
        files = dict(
            json.loads(manifest.read_text())["files"], **{"run.json": hashlib.sha256(state.read_bytes()).hexdigest()}
        )
        manifest.write_text(json.dumps({"files": files}))

    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(killed / "tb" / "sb3_1")) as w:  # as if the killed process wrote past its checkpoint
        w.add_scalar("train/critic_loss", 1e9, 1900)
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    a, b = tb_scalars(killed / "tb" / "sb3_1"), tb_scalars(whole / "tb" / "sb3_1")  # SB3's own: purged on resume
    assert a.keys() == b.keys() and "train/critic_loss" in b
    for tag in sorted(set(b) - {"time/fps", "time/time_elapsed"}):  # the wall-clock ones differ
        assert np.array_equal(a[tag], b[tag]), tag
    for name in ("eval.csv", "episodes.csv"):
        assert (killed / name).read_text() == (whole / name).read_text(), name
    assert same_policy(killed / "policy.pt", whole / "policy.pt")
    if necsa:
        a, b = Necsa.load(killed / "necsa_memory.npz"), Necsa.load(whole / "necsa_memory.npz")
        assert np.array_equal(a.memory.state().keys, b.memory.state().keys)
        assert np.array_equal(a.memory.state().sums, b.memory.state().sums)
    summary = json.loads((killed / "summary.json").read_text())
    assert summary["resumed_at"] and summary["resumed_at"][0] % 500 == 0
    assert len(summary["resumed_on"]) == len(summary["resumed_at"]) and all(summary["resumed_on"])
    whole_summary = json.loads((whole / "summary.json").read_text())
    assert 0 < whole_summary["cpu_seconds"] and 0 < whole_summary["wall_seconds"]
    assert cpu_before > 0
    assert summary["cpu_seconds"] is None if not necsa else summary["cpu_seconds"] > cpu_before  # both processes'
    assert main(["train", "--resume", str(killed)]) == 2  # finished: nothing to resume


class _CountingBackbone:
    """A backbone without a learner, for the run's own bookkeeping: each 10 steps are one update,
    whose loss it reports to :meth:`Run.learned`; ``stop_at`` raises there, past a checkpoint, after
    the run has written events beyond it (the checkpoint holds the step, the run holds the rest)."""

    unit = "step"
    stop_at: int | None = None

    def __init__(self, config, method, run_dir):
        self.config, self.step = config, 0

    def train(self, run):
        while self.step < self.config.steps:
            self.step += 10
            run.learned({"loss": float(self.step % 170)}, self.step)
            if self.step == self.stop_at:
                raise KeyboardInterrupt
            run.advanced(self.step)

    def evaluate(self, episodes):
        return [float(self.step % 300)] * episodes

    def save(self, directory):
        (directory / "state.json").write_text(json.dumps({"step": self.step}))

    def restore(self, directory):
        self.step = json.loads((directory / "state.json").read_text())["step"]

    def save_policy(self, path):
        path.write_text("{}")


def test_a_resumed_run_writes_the_tensorboard_scalars_of_one_that_ran_through(tmp_path, monkeypatch):
    """The events a stopped process wrote after its checkpoint are purged on resume, and the updates'
    diagnostics averaged since their last write are checkpointed: the resumed run's ``train/*``
    averages cover the same updates as the uninterrupted run's (checkpoints at 700 and 1400, stopped
    at 1650, the average written at 2000 covers 1010-2000 either way)."""
    from necsa.experiments.methods.base import Method
    from necsa.experiments.run import execute

    def config(name):
        return TrainConfig.make(env="Pendulum-v1", method="none", steps=3000, eval_every=250, eval_episodes=1,
                           checkpoint_every=700, quiet=True, out=str(tmp_path / name))  # fmt: skip

    whole = execute(config("whole"), _CountingBackbone, Method(config("whole")), resume=False)
    monkeypatch.setattr(_CountingBackbone, "stop_at", 1650)
    with pytest.raises(KeyboardInterrupt):
        execute(config("killed"), _CountingBackbone, Method(config("killed")), resume=False)
    assert tb_scalars(tmp_path / "killed" / "tb" / "run_1")["eval/mean_return"].size == 1650 // 250  # past 1400
    monkeypatch.setattr(_CountingBackbone, "stop_at", None)
    killed = execute(config("killed"), _CountingBackbone, Method(config("killed")), resume=True)
    assert json.loads((killed / "summary.json").read_text())["resumed_at"] == [1400]
    a, b = tb_scalars(killed / "tb" / "run_1"), tb_scalars(whole / "tb" / "run_1")
    assert a.keys() == b.keys() == {"eval/mean_return", "train/loss"}
    for tag in b:
        assert np.array_equal(a[tag], b[tag]), tag
    assert b["train/loss"].size == 3


def test_resume_refuses_new_settings(tmp_path, capsys):
    run = train(TrainConfig.make(**dict(SMALL, steps=100, learning_starts=50, eval_every=50), out=str(tmp_path / "r")))
    (run / "summary.json").unlink()
    assert main(["train", "--resume", str(run), "--grid", "4"]) == 2
    assert "grid cannot change" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path / "nothing")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_half_written_checkpoints_are_ignored(tmp_path):
    root = tmp_path / "checkpoints"
    (root / ".tmp-abc").mkdir(parents=True)  # a write killed before its rename
    (root / "step-000000500").mkdir()  # no state.json: not complete
    assert latest_checkpoint(tmp_path) is None
    (root / "step-000000500" / "state.json").write_text("{}")
    (root / "step-000001000").mkdir()
    assert latest_checkpoint(tmp_path) == root / "step-000000500"


def test_q_measure_run_scores_patterns_by_the_critic(tmp_path):
    run = train(TrainConfig.make(**SMALL, measure="q", out=str(tmp_path / "q")))
    core = Necsa.load(run / "necsa_memory.npz")
    eps = read_csv(run / "episodes.csv")
    returns = [float(r["raw_return"]) for r in eps]
    assert len(core.memory) > 0 and core.memory.n_episodes == len(eps)
    # the range is that of the critic's window values, not of the episode returns
    assert (core.memory.g_min, core.memory.g_max) != (min(returns), max(returns))
    assert any(float(r["mean_abs_delta"]) > 0 for r in eps)
    assert json.loads((run / "config.json").read_text())["settings"]["necsa"]["measure"] == "q"


@pytest.mark.parametrize("revision", ["episode", "sample"])
def test_auto_abstraction_checkpointed_while_calibrating_resumes_identically(tmp_path, revision, caplog):
    """projection_dim auto (SPEC 12): killed after a checkpoint taken during the calibration, resumed:
    the same logs, the same policy and memory; config.json and the log say what was chosen and why."""
    settings = dict(SMALL, steps=1600, checkpoint_every=500, projection_dim="auto", calibration_steps=700,
                    revision=revision)  # fmt: skip
    caplog.set_level(logging.INFO, logger="necsa")
    whole = train(TrainConfig.make(**settings, out=str(tmp_path / "whole")))
    assert [r.levelname for r in caplog.records if "auto abstraction: " in r.getMessage()] == ["INFO"]
    cal = json.loads((whole / "config.json").read_text())["calibration"]
    assert cal["steps"] >= 700 and cal["chosen_dim"] in (None, 4, 3, 2) and len(cal["candidates"]) >= 2
    killed = tmp_path / "killed"
    argv = ["train", "--out", str(killed)] + [
        f"--{k.replace('_', '-')}={v}" for k, v in settings.items() if k not in ("hidden_sizes", "quiet")
    ] + ["--quiet", "--hidden-sizes", "32", "32"]  # fmt: skip
    kill_after_first_checkpoint(argv, killed)  # at step 500: still calibrating
    assert "calibration" not in json.loads((killed / "config.json").read_text())
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    for name in ("eval.csv", "episodes.csv"):
        assert (killed / name).read_text() == (whole / name).read_text(), name
    assert same_policy(killed / "policy.pt", whole / "policy.pt")
    a, b = Necsa.load(killed / "necsa_memory.npz"), Necsa.load(whole / "necsa_memory.npz")
    assert a.calibration == b.calibration
    assert np.array_equal(a.memory.state().keys, b.memory.state().keys)
    assert json.loads((killed / "config.json").read_text())["calibration"] == cal


def test_a_log_resumed_by_a_newer_version_keeps_its_columns(tmp_path):
    """episodes.csv written before mean_delta / positive_fraction existed: resumed rows fit its header."""
    from necsa.experiments.run import EPISODE_COLUMNS, CsvLog

    old = [c for c in EPISODE_COLUMNS if c not in ("mean_delta", "positive_fraction")]
    path = tmp_path / "episodes.csv"
    path.write_text(",".join(old) + "\n" + ",".join("1" for _ in old) + "\n")
    log = CsvLog(path, EPISODE_COLUMNS)
    log.write(dict.fromkeys(EPISODE_COLUMNS, 2))
    log.close()
    rows = path.read_text().splitlines()
    assert rows[0] == ",".join(old) and rows[2] == ",".join("2" for _ in old)
