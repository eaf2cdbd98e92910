"""NECSA-DrQ-v2 on DMControl pixels: short runs, the revised buffer against a replayed core, resume."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pytest.importorskip("dm_control")

from necsa import Necsa  # noqa: E402
from necsa.cli import main  # noqa: E402
from necsa.experiments.train import TrainConfig, build_core, train  # noqa: E402
from tests.experiments.test_train import tb_scalars  # noqa: E402

TASK = "dm_control/cartpole-balance-v0"
# one episode is 1000 frames (500 agent steps); tiny batches keep the conv updates cheap on CPU
SMALL = dict(env=TASK, algo="drqv2", eval_every=1000, eval_episodes=1, batch_size=8, quiet=True, device="cpu")


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def keep_backbone(monkeypatch) -> dict:
    """``seen["backbone"]``: the DrQ-v2 backbone of the next run, kept for inspection after it trains."""
    from necsa.experiments.backbones import drqv2

    seen = {}
    original = drqv2.DrQv2Backbone.train

    def keep(self, run):
        seen["backbone"] = self
        return original(self, run)

    monkeypatch.setattr(drqv2.DrQv2Backbone, "train", keep)
    return seen


def test_dmc_env_pixels_and_action_repeat():
    from necsa.experiments.envs.dmc import make_dmc_env

    env = make_dmc_env(TASK)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9, 84, 84) and obs.dtype == np.uint8
    assert np.array_equal(obs[:3], obs[6:])  # the stack starts with the first frame repeated
    steps, done = 0, False
    while not done:
        obs, r, terminated, truncated, _ = env.step(env.action_space.sample())
        assert 0.0 <= r <= 2.0  # two control steps of reward in [0, 1]
        steps, done = steps + 1, terminated or truncated
    assert steps == 500 and truncated and not terminated
    with pytest.raises(ValueError, match="DMControl"):
        make_dmc_env("dm_control/cartpole-nothing-v0")


def test_necsa_drqv2_run_revises_the_buffer_as_a_replayed_core(tmp_path, monkeypatch):
    """Three episodes, no update (so the features do not drift): the buffer's rewards are those a fresh
    core gives when the same features and raw rewards are replayed through it (from the third episode
    on, patterns differ in score and the revision is not zero)."""
    seen = keep_backbone(monkeypatch)
    config = TrainConfig.make(**SMALL, steps=3000, learning_starts=3000, out=str(tmp_path / "necsa"))
    run = train(config)
    for name in ("config.json", "eval.csv", "episodes.csv", "summary.json", "policy.pt", "necsa_memory.npz"):
        assert (run / name).exists(), name
    assert read_csv(run / "eval.csv")[0].keys() >= {"frame", "mean"}  # the unit is frames
    episodes = read_csv(run / "episodes.csv")
    assert [int(r["frame"]) for r in episodes] == [1000, 2000, 3000]
    recorded = json.loads((run / "config.json").read_text())["necsa_core"]
    assert recorded["projection_dim"] == 24 and recorded["grid"] == 5 and recorded["order"] == 3

    backbone = seen["backbone"]
    buf = backbone.buffer
    ref = build_core(config, None)
    revised_any = False
    for ep in range(3):
        slots = np.flatnonzero((buf.episode[: buf.size] == ep) & buf.has_next[: buf.size])
        rev = ref.process(backbone.features(buf.stacks(slots)), buf.raw_reward[slots].astype(np.float64))
        assert np.allclose(buf.reward[slots], rev.revised.astype(np.float32))
        revised_any |= not np.allclose(rev.revised, buf.raw_reward[slots])
    assert revised_any, "the third episode should revisit the first ones' cells"
    core = Necsa.load(run / "necsa_memory.npz")
    assert len(core.memory) == len(ref.memory)


def test_baseline_drqv2_run_learns_and_revises_nothing(tmp_path, monkeypatch):
    from necsa.experiments.backbones.drqv2 import DrQv2Backbone

    updates = []
    update = DrQv2Backbone.update
    monkeypatch.setattr(DrQv2Backbone, "update", lambda self: updates.append(self.step) or update(self))
    run = train(TrainConfig.make(**SMALL, steps=1200, learning_starts=1000, method="none", out=str(tmp_path / "plain")))
    # the authors' rate: update_every_steps 2 agent steps = one update per 4 frames after the seed frames
    assert updates == list(range(1000, 1200, 4))
    (row,) = read_csv(run / "episodes.csv")
    assert row["raw_return"] == row["revised_return"] and int(row["length"]) == 500
    assert [int(r["frame"]) for r in read_csv(run / "eval.csv")] == [1000, 1200]
    assert json.loads((run / "summary.json").read_text())["unit"] == "frame"
    logged = tb_scalars(run / "tb" / "run_1")  # the updates' diagnostics (DrQ-v2 is ours: it logs them itself)
    assert {"train/critic_loss", "train/actor_loss", "train/q_values", "train/target_q"} <= logged.keys()
    assert all(np.isfinite(v).all() and len(v) == 1 for k, v in logged.items() if k.startswith("train/"))


def test_drqv2_resume_after_sigkill_is_identical(tmp_path):
    from tests.experiments.test_train import kill_after_first_checkpoint, same_policy

    settings = dict(SMALL, steps=1400, learning_starts=1000, checkpoint_every=1100)
    whole = train(TrainConfig.make(**settings, out=str(tmp_path / "whole")))
    killed = tmp_path / "killed"
    argv = ["train", "--out", str(killed), "--quiet"] + [
        f"--{k.replace('_', '-')}={v}" for k, v in settings.items() if k != "quiet"
    ]
    kill_after_first_checkpoint(argv, killed)
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    for name in ("eval.csv", "episodes.csv"):
        assert (killed / name).read_text() == (whole / name).read_text(), name
    assert same_policy(killed / "policy.pt", whole / "policy.pt")
    a, b = Necsa.load(killed / "necsa_memory.npz"), Necsa.load(whole / "necsa_memory.npz")
    assert np.array_equal(a.memory.state().keys, b.memory.state().keys)
    assert json.loads((killed / "summary.json").read_text())["resumed_at"][0] >= 1100


def test_drqv2_settings_are_checked_before_training(tmp_path, capsys):
    out = str(tmp_path / "r")
    assert main(["train", "--env", TASK, "--algo", "td3", "--quiet", "--out", out]) == 2
    assert "DMControl" in capsys.readouterr().err
    assert main(["train", "--env", "Hopper-v5", "--algo", "drqv2", "--quiet", "--out", out]) == 2
    assert "--algo drqv2 is for DMControl" in capsys.readouterr().err
    assert main(["train", "--env", TASK, "--algo", "drqv2", "--revision", "sample", "--quiet", "--out", out]) == 2
    assert "--revision sample" in capsys.readouterr().err
    # a first update with no complete 3-step transition stored was a RuntimeError traceback at frame 2
    assert main(["train", "--env", TASK, "--algo", "drqv2", "--learning-starts", "0", "--quiet", "--out", out]) == 2
    assert "--learning-starts 0 is too few frames for DrQ-v2's first update" in capsys.readouterr().err
    assert main(["train", "--env", TASK, "--algo", "drqv2", "--train-freq", "3", "--quiet", "--out", out]) == 2
    assert "--train-freq must be a multiple of 2, got 3" in capsys.readouterr().err


def test_random_shift_keeps_the_shape_and_moves_within_the_pad():
    """DrQ's augmentation: each image shifted by up to 4 pixels, edges replicated; a non-square image is an error."""
    import torch

    from necsa.experiments.backbones.drqv2 import random_shift

    torch.manual_seed(0)
    x = torch.arange(2 * 3 * 12 * 12, dtype=torch.float32).reshape(2, 3, 12, 12)
    y = random_shift(x)
    assert y.shape == x.shape
    # an integer shift of the replicate-padded image: every output pixel is an input pixel
    assert torch.isin(torch.round(y), x).all()
    with pytest.raises(ValueError, match="square images, got 12x10"):
        random_shift(x[..., :10])
