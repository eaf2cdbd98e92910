"""The SB3 backbone's checkpoints hold what each algorithm declares it saves (``_get_torch_save_params``)."""

from __future__ import annotations

import json

import gymnasium as gym
import pytest
import torch

from necsa.experiments.backbones.sb3 import load_torch_state, torch_state


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    return a == b


def _trained(cls, seed=0, **kw):
    model = cls("MlpPolicy", gym.make("Pendulum-v1"), learning_starts=50, seed=seed, verbose=0,
                policy_kwargs=dict(net_arch=[16, 16]), **kw)  # fmt: skip
    model.learn(120)
    return model


def test_an_algorithm_with_an_entropy_coefficient_resumes_it_and_its_optimizer():
    """SAC (as CrossQ) trains ``log_ent_coef`` with its own optimizer: probing for ``actor`` and
    ``critic`` optimizers missed both, so a resumed run went on with a fresh coefficient."""
    from stable_baselines3 import SAC

    model = _trained(SAC)
    blob = torch_state(model)
    assert {"sb3/actor.optimizer", "sb3/critic.optimizer", "sb3/ent_coef_optimizer", "sb3/log_ent_coef"} <= set(blob)
    fresh = SAC("MlpPolicy", gym.make("Pendulum-v1"), seed=1, verbose=0, policy_kwargs=dict(net_arch=[16, 16]))
    assert not torch.equal(fresh.log_ent_coef, model.log_ent_coef)
    load_torch_state(fresh, blob)
    assert torch.equal(fresh.log_ent_coef, model.log_ent_coef)
    assert fresh.ent_coef_optimizer.param_groups[0]["params"][0] is fresh.log_ent_coef  # still trained by it
    assert _same(fresh.ent_coef_optimizer.state_dict(), model.ent_coef_optimizer.state_dict())
    assert _same(fresh.actor.optimizer.state_dict(), model.actor.optimizer.state_dict())
    assert _same(fresh.policy.state_dict(), model.policy.state_dict())


@pytest.mark.parametrize("algo", ["TD3", "DQN"])
def test_checkpoints_written_under_the_old_keys_still_load(algo):
    """Before, the optimizers were saved as ``optimizer/actor``, ``optimizer/critic`` (TD3, DDPG) and
    ``optimizer/policy`` (DQN): a run checkpointed then resumes now."""
    import stable_baselines3

    cls = getattr(stable_baselines3, algo)
    env = gym.make("CartPole-v1") if algo == "DQN" else gym.make("Pendulum-v1")
    model = cls("MlpPolicy", env, learning_starts=50, seed=0, verbose=0, policy_kwargs=dict(net_arch=[16, 16]))
    model.learn(120)
    legacy = {"policy": model.policy.state_dict()}
    if algo == "TD3":
        names = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    else:
        names = {"policy": model.policy.optimizer}
    legacy.update({f"optimizer/{k}": opt.state_dict() for k, opt in names.items()})
    fresh = cls("MlpPolicy", env, seed=1, verbose=0, policy_kwargs=dict(net_arch=[16, 16]))
    load_torch_state(fresh, legacy)
    assert _same(torch_state(fresh), torch_state(model))


def test_a_methods_own_buffer_that_does_not_do_the_asked_n_step_returns_is_refused(tmp_path):
    """A method that brings its own SB3 buffer used to drop ``--n-steps`` silently (DQN then trained on
    1-step returns); the buffer built must compute the returns asked for."""
    from stable_baselines3.common.buffers import ReplayBuffer

    from necsa.experiments.backbones.sb3 import _build_model
    from necsa.experiments.config import TrainConfig
    from necsa.experiments.envs import make_env
    from necsa.experiments.methods.base import Method

    class OwnBuffer(Method):
        name = "own"

        def sb3_buffer(self):
            return ReplayBuffer, {}

    with pytest.raises(ValueError, match="--n-steps is read by --algo dqn, --algo rainbow, --algo drqv2, not by"):
        TrainConfig.make(env="Pendulum-v1", method="none", algo="td3", n_steps=3)  # TD3 has no n-step returns
    config = TrainConfig.make(env="ALE/Pong-v5", method="none", algo="dqn", n_steps=3, buffer_size=1000)
    with pytest.raises(ValueError, match=r"--n-steps 3: .* replay buffer \(ReplayBuffer\) computes 1-step"):
        _build_model(config, make_env("ALE/Pong-v5"), OwnBuffer(config), tmp_path)
    config.backbone_settings.n_steps = 1
    assert _build_model(config, make_env("ALE/Pong-v5"), OwnBuffer(config), tmp_path).replay_buffer.n_envs == 1


def test_dqn_acts_on_the_methods_values_and_is_sb3s_without_a_hook():
    """``Method.act_values`` decides the greedy actions of training and evaluation (what EVA mixes its
    memory into); without one, and with the identity, the agent is SB3's DQN step for step; the
    targets and the loss never see the hook."""
    import numpy as np
    from stable_baselines3 import DQN
    from stable_baselines3.dqn.policies import MlpPolicy

    from necsa.experiments.backbones.learners import acting_policy

    def run(policy, hook=None, steps=400):
        env = gym.make("CartPole-v1")
        model = DQN(policy, env, learning_starts=100, exploration_fraction=0.1, seed=0, verbose=0,
                    policy_kwargs=dict(net_arch=[16]), train_freq=1, target_update_interval=50)  # fmt: skip
        if hook is not None:
            model.policy.q_net.act_hook = hook
        model.learn(steps)
        obs = np.random.default_rng(0).normal(size=(32, 4)).astype(np.float32)
        return model, model.predict(obs, deterministic=True)[0]

    plain, acts = run("MlpPolicy")
    same, acts_same = run(acting_policy(MlpPolicy), hook=lambda f, q: q)
    assert acting_policy(MlpPolicy) is acting_policy(MlpPolicy)
    np.testing.assert_array_equal(acts, acts_same)
    assert _same(plain.policy.state_dict(), same.policy.state_dict())  # the same learning, step for step
    seen = []

    def toward_0(features, q):
        seen.append(features.shape)
        return q + torch.tensor([1e6, 0.0])

    steered, acts_0 = run(acting_policy(MlpPolicy), hook=toward_0)
    assert (acts_0 == 0).all() and not (acts == 0).all()
    assert seen[0][1] == 4 and len(seen) > 100  # greedy steps of training too; the extractor's output (obs)
    assert steered.q_net_target.act_hook is None


# ----------------------------------------------------------------------------------------- CrossQ (sb3-contrib)
def test_crossq_resumes_after_sigkill_exactly(tmp_path):
    """CrossQ is a backbone by its builder and its registry row: its checkpoint holds what it declares
    (the entropy coefficient and its optimizer, the batch renormalisation statistics in the policy),
    so a run killed after a checkpoint and resumed ends with the same policy and logs."""
    pytest.importorskip("sb3_contrib")
    from necsa.cli import main
    from necsa.experiments.config import TrainConfig
    from necsa.experiments.train import train
    from tests.experiments.test_train import kill_after_first_checkpoint, same_policy

    settings = dict(env="InvertedPendulum-v5", algo="crossq", method="necsa", steps=1200, learning_starts=400,
                    eval_every=600, eval_episodes=2, checkpoint_every=500, batch_size=32)  # fmt: skip
    small = ["--hidden-sizes", "32", "32", "--critic-sizes", "64", "64"]
    whole = train(TrainConfig.make(**settings, hidden_sizes=(32, 32), critic_sizes=(64, 64), quiet=True,
                                   out=str(tmp_path / "whole")))  # fmt: skip
    record = json.loads((whole / "config.json").read_text())
    assert (
        record["settings"]["crossq"]["critic_sizes"] == [64, 64] and record["settings"]["crossq"]["policy_delay"] == 3
    )
    killed = tmp_path / "killed"
    argv = ["train", "--out", str(killed), "--quiet", *small] + [
        f"--{k.replace('_', '-')}={v}" for k, v in settings.items()
    ]
    kill_after_first_checkpoint(argv, killed)
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    assert same_policy(whole / "policy.pt", killed / "policy.pt")
    for name in ("eval.csv", "episodes.csv"):
        assert (whole / name).read_text() == (killed / name).read_text()


def test_crossq_refuses_what_it_does_not_read():
    from necsa.experiments.config import TrainConfig

    with pytest.raises(ValueError, match="--tau is read by --algo td3, --algo ddpg, --algo drqv2, not by this run"):
        TrainConfig.make(env="Hopper-v5", algo="crossq", tau=0.01)
    with pytest.raises(ValueError, match="--method emac runs on ddpg or td3, not --algo crossq"):
        TrainConfig.make(env="Hopper-v5", algo="crossq", method="emac")
