"""EVA on SB3's DQN: exact neighbours, the plan's backup against a plain reference, acting, lambda = 1
is DQN step for step, and a killed run resumes exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from necsa.experiments.config import TrainConfig
from necsa.experiments.methods.eva import EvaMethod, ValueBuffer, eva_buffer_class, nearest, plan_values


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 60), st.integers(1, 8), st.integers(1, 7), st.integers(0, 2**31 - 1))
def test_nearest_is_brute_force(n, d, k, seed):
    rng = np.random.default_rng(seed)
    keys, queries = rng.normal(size=(n, d)), rng.normal(size=(3, d))
    got = nearest(torch.as_tensor(keys), torch.as_tensor(queries), k).numpy()
    dist = ((queries[:, None, :] - keys[None, :, :]) ** 2).sum(-1)
    want = np.sort(dist, axis=1)[:, : min(k, n)]
    np.testing.assert_allclose(np.take_along_axis(dist, got, axis=1), want, rtol=1e-9, atol=1e-9)


def test_the_plan_backs_up_from_the_end():
    q = np.array([[1.0, 2.0], [0.5, 0.0], [3.0, -1.0]])
    out = plan_values(q, actions=np.array([0, 1, 0]), rewards=np.array([1.0, 0.0, 2.0]), v_end=10.0, gamma=0.5)
    # from the end: Q[2, 0] = 2 + 0.5 * 10 = 7; V = 7. Q[1, 1] = 0 + 0.5 * 7 = 3.5; V = 3.5. Q[0, 0] = 1 + 1.75
    np.testing.assert_allclose(out, [[2.75, 2.0], [0.5, 3.5], [7.0, -1.0]])
    assert np.array_equal(q, [[1.0, 2.0], [0.5, 0.0], [3.0, -1.0]])  # the network's values are not changed


def _cartpole_eva(**settings):
    """EVA attached to an SB3 DQN on CartPole (vector features: the same code path as Atari's)."""
    import gymnasium as gym
    from stable_baselines3 import DQN
    from stable_baselines3.dqn.policies import MlpPolicy

    from necsa.experiments.backbones.learners import acting_policy

    config = TrainConfig.make(env="ALE/Pong-v5", algo="dqn", method="eva", n_steps=1, **settings)
    method = EvaMethod(config)
    cls, kw = method.sb3_buffer()
    model = DQN(acting_policy(MlpPolicy), gym.make("CartPole-v1"), replay_buffer_class=cls, replay_buffer_kwargs=kw,
                learning_starts=10**6, buffer_size=500, policy_kwargs=dict(net_arch=[8]), seed=0)  # fmt: skip
    method.attach(model)
    model.policy.q_net.act_hook = method.act_values
    return method, model


def _reference_plan(method, model, obs):
    """EVA's plan written out plainly: brute-force neighbours, each path walked step by step."""
    s, buf = method.settings, model.replay_buffer
    n = buf.buffer_size if buf.full else buf.pos
    query = method._embed(obs)[0]
    order = np.argsort(((buf.keys[:n] - query) ** 2).sum(1), kind="stable")[: s.eva_k]
    keys, values = [], []
    for i in order:
        path, t = [], int(i)
        while len(path) < s.eva_horizon:
            path.append(t)
            if buf.dones[t, 0] or t == buf.pos - 1:
                break
            t += 1
        with torch.no_grad():
            feats = model.q_net.extract_features(
                torch.as_tensor(buf.observations[path, 0]), model.q_net.features_extractor
            )
            q = model.q_net.q_net(feats).numpy().astype(np.float64)
            nxt = torch.as_tensor(buf.next_observations[path[-1:], 0])
            v = float(model.q_net(nxt).max()) if not (buf.dones[path[-1], 0] and not buf.timeouts[path[-1], 0]) else 0.0
        for j in range(len(path) - 1, -1, -1):
            q[j, int(buf.actions[path[j], 0, 0])] = float(buf.rewards[path[j], 0]) + 0.99 * v
            v = q[j].max()
        take = range(1) if s.eva_write == "first" else range(len(path))
        keys += [buf.keys[path[j]] for j in take]
        values += [q[j] for j in take]
    return np.array(keys), np.array(values)


@pytest.mark.parametrize("write", ["first", "path"])
def test_a_plan_and_the_acting_values_match_the_reference(write):
    method, model = _cartpole_eva(eva_write=write, eva_horizon=6, eva_k=3, eva_memory=40)
    env, rng = model.env, np.random.default_rng(0)
    obs = env.reset()
    for _ in range(60):  # a buffer of several episodes, keys written at insertion
        action = np.array([rng.integers(2)])
        nxt, reward, done, info = env.step(action)
        model.replay_buffer.add(obs, nxt, action, reward, done, info)
        obs = nxt
    stored = model.replay_buffer.keys[:60].copy()
    np.testing.assert_allclose(stored, method._embed(model.replay_buffer.observations[:60, 0]), rtol=1e-6)
    method.plan(obs)
    want_keys, want_values = _reference_plan(method, model, obs)
    size = method.values.size
    assert size == len(want_keys) == (3 if write == "first" else len(want_keys))
    np.testing.assert_allclose(method.values.keys[:size], want_keys, rtol=1e-6)
    np.testing.assert_allclose(method.values.values[:size], want_values, rtol=1e-5, atol=1e-6)
    # acting: lambda Q + (1 - lambda) the mean of the k nearest value-buffer entries
    with torch.no_grad():
        feats = model.q_net.extract_features(torch.as_tensor(obs), model.q_net.features_extractor)
        q = model.q_net.q_net(feats)
    mixed = method.act_values(feats, q).numpy()[0]
    near = np.argsort(((method.values.keys[:size] - feats.numpy()[0]) ** 2).sum(1))[:3]
    np.testing.assert_allclose(mixed, 0.5 * q.numpy()[0] + 0.5 * method.values.values[near].mean(0), rtol=1e-5)


def test_the_value_buffer_is_fifo_and_round_trips(tmp_path):
    vb = ValueBuffer(3, 2, 2)
    vb.add(np.arange(10, dtype=np.float32).reshape(5, 2), np.arange(10, dtype=np.float32).reshape(5, 2) * 10)
    assert vb.size == 3 and vb.pos == 2 and vb.keys[:, 0].tolist() == [6.0, 8.0, 4.0]  # the oldest two overwritten
    vb.save(tmp_path / "v.npz")
    other = ValueBuffer(3, 2, 2)
    other.restore(tmp_path / "v.npz")
    assert np.array_equal(other.keys, vb.keys) and (other.size, other.pos) == (3, 2)
    with pytest.raises(ValueError, match="another shape"):
        ValueBuffer(2, 2, 2).restore(tmp_path / "v.npz")


def test_settings_are_checked_by_name():
    with pytest.raises(ValueError, match=r"--eva-lambda must be in \[0, 1\], got 1.5"):
        TrainConfig.make(env="ALE/Pong-v5", method="eva", eva_lambda=1.5)
    with pytest.raises(ValueError, match="--eva-k 9 is more than the value buffer holds"):
        TrainConfig.make(env="ALE/Pong-v5", method="eva", eva_k=9, eva_memory=8)
    with pytest.raises(ValueError, match="--method eva runs on dqn, not --algo rainbow"):
        TrainConfig.make(env="ALE/Pong-v5", method="eva", algo="rainbow")
    assert TrainConfig.make(env="ALE/Pong-v5", method="eva").algo == "dqn"
    assert eva_buffer_class() is eva_buffer_class()


# ----------------------------------------------------------------------------------------- runs on a game
GAME = dict(env="ALE/SpaceInvaders-v5", algo="dqn", steps=1200, learning_starts=400, buffer_size=2000,
            eval_every=1200, eval_episodes=1, checkpoint_every=600, quiet=True)  # fmt: skip


def test_lambda_1_is_dqn_step_for_step(tmp_path):
    pytest.importorskip("ale_py")
    from necsa.experiments.train import train
    from tests.experiments.test_train import read_csv, same_policy

    plain = train(TrainConfig.make(**GAME, method="none", out=str(tmp_path / "dqn")))
    eva = train(TrainConfig.make(**GAME, method="eva", eva_lambda=1.0, out=str(tmp_path / "eva")))
    assert same_policy(plain / "policy.pt", eva / "policy.pt")
    assert read_csv(plain / "eval.csv") == read_csv(eva / "eval.csv")


def test_eva_plans_acts_and_resumes_after_sigkill_exactly(tmp_path):
    pytest.importorskip("ale_py")
    import json

    from necsa.cli import main
    from necsa.experiments.train import train
    from tests.experiments.test_train import kill_after_first_checkpoint, same_policy

    small = dict(eva_memory=30, eva_k=3)
    whole = train(TrainConfig.make(**GAME, method="eva", **small, out=str(tmp_path / "whole")))
    summary = json.loads((whole / "summary.json").read_text())
    assert summary["value_buffer"] == 30  # (1200 - 400) / 20 plans, 3 first states each: the buffer is full
    killed = tmp_path / "killed"
    argv = ["train", "--out", str(killed), "--method", "eva", "--eva-memory", "30", "--eva-k", "3"] + [
        f"--{k.replace('_', '-')}={v}" for k, v in GAME.items() if k != "quiet"
    ]
    kill_after_first_checkpoint([*argv, "--quiet"], killed)
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    assert same_policy(whole / "policy.pt", killed / "policy.pt")
    for name in ("eval.csv", "episodes.csv"):
        assert (whole / name).read_text() == (killed / name).read_text()
