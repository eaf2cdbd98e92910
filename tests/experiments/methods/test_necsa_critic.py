"""NECSA's pattern memory as a critic target (issue 39 part 2) against plain references."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from necsa import Necsa
from necsa.cli import main
from necsa.experiments.config import TrainConfig
from necsa.experiments.methods.emac import memory_returns
from necsa.experiments.methods.necsa_critic import PatternCriticHooks, PatternReturns, pattern_buffer_class
from necsa.experiments.train import train
from tests.experiments.test_train import SMALL, kill_after_first_checkpoint, recorded, same_policy, tb_scalars

CRITIC_SMALL = dict(SMALL, method="necsa-critic", bounds=5.0, steps=2000, learning_starts=300, checkpoint_every=500)


# ----------------------------------------------------------------------------------------- the memory
@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.tuples(st.integers(0, 30), st.floats(-1e3, 1e3)), max_size=25), max_size=8),
       st.lists(st.integers(0, 40), max_size=20))  # fmt: skip
def test_pattern_memory_is_the_mean_return_of_every_occurrence(episodes, queries):
    memory, ref = PatternReturns(), {}
    for ep in episodes:
        memory.add(np.array([k for k, _ in ep], dtype=np.uint64), np.array([g for _, g in ep]))
        for k, g in ep:
            ref.setdefault(k, []).append(g)
    assert memory.keys.tolist() == sorted(ref)
    found, mean = memory.lookup(np.array(queries + sorted(ref), dtype=np.uint64))
    for q, f, m in zip(queries + sorted(ref), found, mean, strict=True):
        assert f == (q in ref)
        assert m == pytest.approx(np.mean(ref[q]) if q in ref else 0.0, rel=1e-9, abs=1e-9)
    back = PatternReturns.from_arrays(**memory.arrays())
    np.testing.assert_array_equal(back.lookup(memory.keys)[1], memory.lookup(memory.keys)[1])


@pytest.mark.parametrize(
    ("arrays", "message"),
    [(dict(keys=np.array([3, 2], np.uint64), sums=np.zeros(2), counts=np.ones(2, int)), "strictly increasing"),
     (dict(keys=np.array([1, 2], np.uint64), sums=np.zeros(2), counts=np.array([1, 0])), "counts >= 1"),
     (dict(keys=np.array([1, 2], np.uint64), sums=np.array([0, np.nan]), counts=np.ones(2, int)), "finite sums"),
     (dict(keys=np.array([1.0, 2.0]), sums=np.zeros(2), counts=np.ones(2, int)), "uint64 keys")],
)  # fmt: skip
def test_a_damaged_memory_is_refused(arrays, message):
    with pytest.raises(ValueError, match=message):
        PatternReturns.from_arrays(**arrays)


# ----------------------------------------------------------------------------------------- the buffer
OBS, ACT = 3, 2
obs_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
act_space = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))


def core(order=2):
    return Necsa(np.r_[-np.ones(OBS), act_space.low], np.r_[np.ones(OBS), act_space.high], grid=3, order=order)


@pytest.mark.parametrize("order", [1, 3])
def test_buffer_keys_each_ended_episodes_steps_and_remembers_their_returns(order):
    size = 50
    buf = pattern_buffer_class()(size, obs_space, act_space, "cpu", necsa=core(order))
    ref_core, ref = core(order), PatternReturns()
    rng = np.random.default_rng(0)
    slots, episode, ended = {}, [], 0  # slot -> (key or None) of the last transition written there
    for _ in range(230):
        obs = rng.uniform(-1.2, 1.2, OBS).astype(np.float32)
        a = rng.uniform(-1, 1, ACT).astype(np.float32)  # SB3's rescaled action
        r, done = float(rng.normal()), bool(rng.random() < 0.12)
        pos = buf.pos
        buf.add(obs[None], obs[None], a[None], np.array([r], np.float32), np.array([done]), [{}])
        env_a = act_space.low + 0.5 * (a.astype(np.float64) + 1) * (act_space.high - act_space.low)
        episode.append((pos, np.r_[obs.astype(np.float64), env_a], float(np.float32(r))))
        slots[pos] = None
        if done:
            x = np.stack([e[1] for e in episode])
            keys = ref_core.keys(x)
            ref.add(keys, memory_returns([e[2] for e in episode])[: len(keys)])
            for t, (p, _, _) in enumerate(episode):
                if t < len(keys) and p in slots and slots.get(p, "gone") is None:
                    slots[p] = int(keys[t])
            # a slot overwritten since its step was stored lost its key: only the last `size` steps count
            episode, ended = [], ended + 1
    assert ended > 10 and buf.full
    np.testing.assert_array_equal(buf.memory.keys, ref.keys)
    np.testing.assert_allclose(buf.memory.sums, ref.sums)
    np.testing.assert_array_equal(buf.memory.counts, ref.counts)
    open_slots = {p for p, _, _ in episode}
    for p in range(size):
        want = None if p in open_slots else slots[p]
        assert bool(buf.has_pattern[p, 0]) == (want is not None), p
        if want is not None:
            assert int(buf.patterns[p, 0]) == want
    buf.last_batch = np.arange(size)
    hit, q = buf.memory_values()
    found, mean = ref.lookup(buf.patterns[:, 0])
    np.testing.assert_array_equal(hit, buf.has_pattern[:, 0] & found)
    np.testing.assert_allclose(q, np.where(hit, mean, 0.0))


def test_the_loss_is_the_per_transition_mix_of_td_and_memory():
    class Buffer:
        n_adds = 5

        def memory_values(self):
            return np.array([True, False, True, True]), np.array([1.0, 0.0, -2.0, 0.5])

    hooks = PatternCriticHooks(alpha=0.3)
    hooks.buffer = Buffer()
    y = torch.tensor([[0.5], [1.0], [0.0], [2.0]])
    qs = (torch.tensor([[0.0], [2.0], [1.0], [1.0]]), torch.tensor([[1.0], [0.0], [-1.0], [0.5]]))
    got = hooks.critic_loss(None, qs, y)
    h, m = np.array([1, 0, 1, 1.0]), np.array([1.0, 0, -2, 0.5])
    want = sum(np.mean((1 - 0.3 * h) * (q.numpy().ravel() - y.numpy().ravel()) ** 2
                       + 0.3 * h * (q.numpy().ravel() - m) ** 2) for q in qs)  # fmt: skip
    assert float(got) == pytest.approx(want, rel=1e-6)
    assert hooks.summary()["hit_rate"] == [0.75]
    assert hooks.summary()["abs_q_gap"][0] == pytest.approx((1 + 3 + 0.5) / 3)


@pytest.mark.parametrize("algo", ["ddpg", "td3"])
def test_alpha_zero_trains_as_the_backbone_step_for_step(algo):
    """alpha = 0: the same replay, the same loss and gradient bit for bit as SB3's plain learner."""
    from stable_baselines3 import DDPG, TD3

    from necsa.experiments.backbones.learners import HookedDDPG, HookedTD3

    torch.set_num_threads(1)
    params = []
    for ours in (True, False):
        env = gym.make("InvertedPendulum-v5")
        kw = dict(learning_starts=100, batch_size=32, policy_kwargs=dict(net_arch=[16, 16]), seed=3, verbose=0)
        if ours:
            low = np.r_[-5 * np.ones(4), env.action_space.low]
            hooks = PatternCriticHooks(alpha=0.0)
            model = (HookedTD3 if algo == "td3" else HookedDDPG)(
                "MlpPolicy", env, hooks=hooks, replay_buffer_class=pattern_buffer_class(),
                replay_buffer_kwargs=dict(necsa=Necsa(low, -low, grid=5, order=1)), **kw)  # fmt: skip
            hooks.buffer = model.replay_buffer
        else:
            model = (TD3 if algo == "td3" else DDPG)("MlpPolicy", env, **kw)
        model.learn(600)
        params.append({k: v.clone() for k, v in model.policy.state_dict().items()})
        if ours:
            assert len(model.replay_buffer.memory) > 0 and hooks.summary()["hit_rate"][0] > 0.5
    assert all(torch.equal(params[0][k], params[1][k]) for k in params[0])


# ----------------------------------------------------------------------------------------- runs
def test_run_learns_with_the_memory_term_and_resumes_identically(tmp_path):
    whole = train(TrainConfig.make(**CRITIC_SMALL, out=str(tmp_path / "whole")))
    cfg = recorded(whole)
    got = (cfg["method"], cfg["algo"], cfg["critic_alpha"], cfg["learning_rate"])
    assert got == ("necsa-critic", "ddpg", 0.1, 1e-3)  # EMAC's settings for the task (no preset: alpha 0.1)
    assert cfg["necsa_core"]["order"] == cfg["order"] == 3  # the key's settings are recorded
    summary = json.loads((whole / "summary.json").read_text())
    memory = summary["critic_memory"]
    assert summary["patterns"] > 50 and memory["bins"] == [10_000] and 0.5 < memory["hit_rate"][0] < 1
    logged = tb_scalars(whole / "tb" / "sb3_1")
    assert (logged["train/pattern_hit_rate"] > 0).all() and np.isfinite(logged["train/pattern_q_gap"]).all()

    killed = tmp_path / "killed"
    argv = ["train", "--env", "InvertedPendulum-v5", "--method", "necsa-critic", "--bounds", "5", "--steps", "2000",
            "--learning-starts", "300", "--checkpoint-every", "500", "--eval-every", "400", "--eval-episodes", "2",
            "--hidden-sizes", "32", "32", "--batch-size", "64", "--quiet", "--out", str(killed)]  # fmt: skip
    kill_after_first_checkpoint(argv, killed, checkpoints=2)
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    assert same_policy(whole / "policy.pt", killed / "policy.pt")
    assert (whole / "eval.csv").read_text() == (killed / "eval.csv").read_text()
    resumed = json.loads((killed / "summary.json").read_text())
    assert resumed["critic_memory"] == memory and resumed["patterns"] == summary["patterns"]


def test_settings_follow_emac_on_ddpg_and_td3_on_td3():
    ddpg = TrainConfig.make(env="Walker2d-v5", method="necsa-critic").flat()
    assert (ddpg["algo"], ddpg["critic_alpha"], ddpg["learning_rate"], ddpg["learning_starts"]) == (
        "ddpg",
        0.1,
        1e-3,
        3000,
    )
    td3 = TrainConfig.make(env="Hopper-v5", method="necsa-critic", algo="td3").flat()
    assert (td3["critic_alpha"], td3["learning_rate"], td3["learning_starts"]) == (0.05, 3e-4, 10_000)


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--projection-dim", "auto"], "not auto"), (["--critic-alpha", "1.5"], r"--critic-alpha must be in \[0, 1\]")],
)  # fmt: skip
def test_bad_settings_are_refused_by_name(tmp_path, capsys, argv, message):
    code = main(["train", "--env", "Hopper-v5", "--method", "necsa-critic", *argv, "--steps", "100", "--quiet",
                 "--out", str(tmp_path / "r")])  # fmt: skip
    assert code == 2
    assert message.replace("\\", "") in capsys.readouterr().err.replace("\\", "")


def test_its_alpha_is_refused_for_another_method(capsys, tmp_path):
    assert main(["train", "--env", "Hopper-v5", "--method", "emac", "--critic-alpha", "0.2", "--quiet",
                 "--out", str(tmp_path / "r")]) == 2  # fmt: skip
    assert "--critic-alpha" in capsys.readouterr().err
