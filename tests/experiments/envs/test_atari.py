"""Atari: hidden features, NECSA-DQN on a game for a few hundred steps, raw-score evaluation, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("ale_py")

import torch  # noqa: E402

from necsa import Necsa  # noqa: E402
from necsa.adapters.features import HiddenFeatures  # noqa: E402
from necsa.cli import main  # noqa: E402
from necsa.experiments.envs.atari import make_atari_env  # noqa: E402
from necsa.experiments.report import write_report  # noqa: E402
from necsa.experiments.train import TrainConfig, build_core, train  # noqa: E402
from tests.experiments.test_train import kill_after_first_checkpoint, read_csv, recorded, same_policy, tb_scalars  # noqa: E402

GAME = "ALE/SpaceInvaders-v5"  # random play ends a game in a few hundred steps, without FIRE
SMALL = dict(
    env=GAME,
    algo="dqn",
    steps=2000,
    learning_starts=1600,
    buffer_size=3000,
    eval_every=1000,
    eval_episodes=1,
    checkpoint_every=1000,
    quiet=True,
)


def test_hidden_features_shape_range_and_seed():
    trunk = torch.nn.Sequential(torch.nn.Conv2d(4, 8, 8, stride=8), torch.nn.Flatten())
    obs = np.random.default_rng(0).integers(0, 256, (37, 4, 84, 84), dtype=np.uint8)
    feats = HiddenFeatures(trunk, in_dim=800, out_dim=64, seed=3, batch_size=16)
    state = torch.get_rng_state()
    x = feats(obs)
    assert torch.equal(state, torch.get_rng_state())  # its own generator: the learner's RNG is untouched
    assert x.shape == (37, 64) and (x > 0).all() and (x < 1).all()
    np.testing.assert_allclose(HiddenFeatures(trunk, 800, 64, seed=3, batch_size=5)(obs), x, atol=1e-6)
    assert not np.allclose(HiddenFeatures(trunk, 800, 64, seed=4)(obs), x)
    with pytest.raises(ValueError, match="the trunk gives 800 features"):
        HiddenFeatures(trunk, in_dim=3136)(obs)


def test_training_env_ends_at_a_life_eval_env_plays_full_games():
    """Same seed, same actions: the training env ends at the first life lost, the eval env plays on."""
    train_env, eval_env = make_atari_env(GAME, training=True), make_atari_env(GAME, training=False)
    o1, _ = train_env.reset(seed=0)
    o2, _ = eval_env.reset(seed=0)
    assert o1.shape == (4, 84, 84) and o1.dtype == np.uint8 and np.array_equal(o1, o2)
    rng = np.random.default_rng(0)
    raw, clipped = 0.0, 0.0
    for _ in range(5000):
        a = int(rng.integers(0, 6))
        _, r1, term1, trunc1, _ = train_env.step(a)
        _, r2, term2, trunc2, info = eval_env.step(a)
        assert r1 == np.sign(r2)  # training rewards are clipped, evaluation rewards raw
        raw, clipped = raw + r2, clipped + r1
        if term1 or trunc1:
            break
    assert term1 and not (term2 or trunc2) and info["lives"] == 2  # one life of three lost
    assert raw > clipped > 0  # SpaceInvaders scores 5 to 30 points an invader


def test_dqn_buffer_revises_lives_as_the_core_says():
    """No learning (learning_starts > steps): the trunk is fixed, so a replayed core must agree."""
    from stable_baselines3 import DQN

    from necsa.adapters.sb3 import NecsaNStepReplayBuffer

    cfg = TrainConfig.make(**SMALL)
    env = make_atari_env(GAME, training=True)
    core, ref = build_core(cfg, env), build_core(cfg, env)
    model = DQN(
        "CnnPolicy",
        env,
        buffer_size=3000,
        learning_starts=10_000,
        replay_buffer_class=NecsaNStepReplayBuffer,
        replay_buffer_kwargs=dict(necsa=core, mode="hidden", n_steps=3, gamma=0.99),
        seed=0,
        device="cpu",
    )
    trunk = model.q_net.features_extractor.cnn
    model.replay_buffer.feature_fn = features = HiddenFeatures(trunk, 3136, 64, seed=0)
    model.learn(2500)
    buf = model.replay_buffer
    n = buf.pos - int(buf._ep_len[0])
    x = features(buf.observations[:n, 0])
    assert x.shape == (n, 64) and x.min() >= 0 and x.max() <= 1
    ends = np.flatnonzero(buf.dones[:n, 0]) + 1
    assert len(ends) >= 2  # several lives
    start = 0
    for end in ends:
        revised = ref.process_episode(x[start:end], buf.raw_rewards[start:end, 0].astype(np.float64))
        np.testing.assert_allclose(buf.rewards[start:end, 0], revised.astype(np.float32), atol=1e-6)
        start = end
    assert len(core.memory) == len(ref.memory) > 0
    assert core.config.projection_dim == 24 and core.config.grid == 6


def test_necsa_dqn_run_and_resume_after_sigkill(tmp_path):
    whole = train(TrainConfig.make(**SMALL, out=str(tmp_path / "whole")))
    eps = read_csv(whole / "episodes.csv")
    patterns = [int(r["patterns"]) for r in eps]
    assert len(eps) >= 3 and patterns[-1] > 0 and patterns == sorted(patterns)  # memory grows
    assert any(float(r["mean_abs_delta"]) > 0 for r in eps)  # lives were revised
    # rows are lives: each ends at its own env step
    assert [int(r["step"]) for r in eps] == np.cumsum([int(r["length"]) for r in eps]).tolist()
    evals = read_csv(whole / "eval.csv")
    assert [int(r["step"]) for r in evals] == [1000, 2000]
    assert all(float(r["mean"]) == int(float(r["mean"])) >= 0 for r in evals)  # raw game scores
    cfg = json.loads((whole / "config.json").read_text())["settings"]
    assert cfg["necsa"]["mode"] == "hidden"
    assert (cfg["dqn"]["n_steps"], cfg["dqn"]["target_update"], cfg["dqn"]["learning_rate"]) == (3, 500, 1e-4)
    core = Necsa.load(whole / "necsa_memory.npz")
    assert core.dim == 64 and core.config.projection_dim == 24
    report = write_report(tmp_path, tmp_path / "report", reps=100)  # Atari runs read like MuJoCo runs
    assert (
        report["table"][0]["method"] == "NECSA-DQN"
        and (tmp_path / "report" / "curves_ALE_SpaceInvaders-v5.png").exists()
    )
    assert "no TD3 reference" in report["normalization"]["per_task"][GAME]["skipped"]

    killed = tmp_path / "killed"
    argv = ["train", "--env", GAME, "--algo", "dqn", "--steps", "2000", "--learning-starts", "1600"]
    argv += ["--buffer-size", "3000", "--eval-every", "1000", "--eval-episodes", "1", "--checkpoint-every", "1000"]
    kill_after_first_checkpoint([*argv, "--quiet", "--out", str(killed)], killed)
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    for name in ("eval.csv", "episodes.csv"):
        assert (killed / name).read_text() == (whole / name).read_text(), name
    assert same_policy(killed / "policy.pt", whole / "policy.pt")


def test_atari_settings_are_checked(capsys):
    assert main(["train", "--env", GAME, "--algo", "td3", "--steps", "10", "--quiet"]) == 2
    assert "is an Atari game: use --algo dqn" in capsys.readouterr().err
    assert main(["train", "--env", GAME, "--algo", "dqn", "--mode", "state", "--steps", "10", "--quiet"]) == 2
    assert "use --mode hidden" in capsys.readouterr().err
    assert main(["train", "--env", "ALE/NoSuchGame-v5", "--algo", "dqn", "--steps", "10", "--quiet"]) == 2
    assert "unknown Atari game" in capsys.readouterr().err


def test_necsa_rainbow_run_and_resume_after_sigkill(tmp_path):
    killed = tmp_path / "rainbow"
    argv = ["train", "--env", GAME, "--algo", "rainbow", "--steps", "2000", "--learning-starts", "1600"]
    argv += ["--buffer-size", "3000", "--eval-every", "1000", "--eval-episodes", "1", "--checkpoint-every", "1000"]
    kill_after_first_checkpoint([*argv, "--quiet", "--out", str(killed)], killed)
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    evals = read_csv(killed / "eval.csv")
    assert [int(r["step"]) for r in evals] == [1000, 2000]  # no duplicated or missing evaluation rows
    assert all(float(r["mean"]) == int(float(r["mean"])) >= 0 for r in evals)  # raw game scores
    eps = read_csv(killed / "episodes.csv")
    steps = [int(r["step"]) for r in eps]
    assert steps == sorted(steps) and len(eps) >= 3
    assert any(float(r["mean_abs_delta"]) > 0 for r in eps)
    core = Necsa.load(killed / "necsa_memory.npz")
    assert core.memory.n_episodes == len(eps)  # each finished life in the memory once, none twice
    assert json.loads((killed / "summary.json").read_text())["resumed_at"] == [1000]
    cfg = recorded(killed)
    assert (cfg["algo"], cfg["learning_rate"], cfg["n_steps"], cfg["train_freq"]) == ("rainbow", 6.25e-5, 3, 10)
    # Tianshou's loss, written as a run that went through writes it (the running average is checkpointed):
    # the first update's at 1600, then the average over the updates up to 2000
    losses = tb_scalars(killed / "tb" / "run_1")["train/loss"]
    assert losses.shape == (2,) and np.isfinite(losses).all() and (losses > 0).all()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--algo", "dqn", "--revision", "sample"], "works with 1-step returns only"),
        (["--algo", "rainbow", "--revision", "sample", "--n-steps", "1"], "not supported with rainbow"),
        (["--algo", "dqn", "--measure", "q"], "needs a critic"),
    ],
)
def test_unsupported_combinations_fail_before_training(tmp_path, capsys, extra, message):
    assert main(["train", "--env", GAME, "--steps", "10", "--quiet", "--out", str(tmp_path / "r"), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
