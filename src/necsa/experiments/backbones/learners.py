"""SB3's TD3 and DDPG with hooks where a method changes the critic's target or loss.

:class:`HookedTD3` and :class:`HookedDDPG` are Stable-Baselines3's ``TD3`` and ``DDPG`` whose
``train`` is SB3's (2.x) line for line, except that the critic's target goes through
``hooks.critic_target`` and its loss through ``hooks.critic_loss``. With the default
:class:`LearnerHooks` they compute exactly what SB3's classes compute, step for step
(``tests/experiments/test_methods.py`` checks it against SB3 itself, so a change in SB3 is caught).
A method (EMAC) subclasses :class:`LearnerHooks`. :class:`WholeEpisodeReplayBuffer` is the replay
buffer EMAC's and GEM's memories build on: like their authors' buffers, it stores an episode once it
has ended.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.utils import polyak_update

__all__ = ["HookedDDPG", "HookedTD3", "LearnerHooks", "WholeEpisodeReplayBuffer", "acting_policy"]


@functools.cache
def acting_policy(base: type) -> type:
    """SB3's DQN policy class ``base`` (``CnnPolicy``, ``MlpPolicy``) whose online Q-network acts on
    ``act_hook(features, q_values)`` where one is set (:meth:`Method.act_values`): SB3's DQN acts
    through ``q_net._predict`` in training (when epsilon does not explore) and in ``predict``, and
    never for its targets or loss, which call the networks themselves. Without a hook it is SB3's."""
    from stable_baselines3.dqn.policies import QNetwork

    class ActingQNetwork(QNetwork):
        act_hook = None  # set on the online network by the backbone: method.act_values

        def _predict(self, observation, deterministic: bool = True):
            if self.act_hook is None:
                return super()._predict(observation, deterministic)
            features = self.extract_features(observation, self.features_extractor)
            return self.act_hook(features, self.q_net(features)).argmax(dim=1).reshape(-1)

    class ActingPolicy(base):
        def make_q_net(self):
            net_args = self._update_features_extractor(self.net_args, features_extractor=None)
            return ActingQNetwork(**net_args).to(self.device)

    ActingPolicy.__name__ = ActingPolicy.__qualname__ = f"Acting{base.__name__}"
    return ActingPolicy


class LearnerHooks:
    """Where a method changes TD3/DDPG's critic update; these defaults are SB3's own."""

    def critic_target(self, data: Any, target_q: th.Tensor) -> th.Tensor:
        """The critic's regression target, given the batch and SB3's ``r + gamma (1 - d) min Q'(s', a')``."""
        return target_q

    def critic_loss(self, data: Any, current_q: tuple[th.Tensor, ...], target_q: th.Tensor) -> th.Tensor:
        """The critic loss of the batch: the sum over critics of the MSE to the target."""
        return sum(F.mse_loss(q, target_q) for q in current_q)

    def record(self, logger: Any) -> None:
        """At the end of each ``train`` call: log what the method's terms were (SB3's ``logger.record``)."""


class _Hooked:
    """SB3's ``TD3.train`` with the two hooks (DDPG is TD3 with one critic, no delay, no smoothing)."""

    hooks: LearnerHooks = LearnerHooks()

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_losses, critic_losses, q_values = [], [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            # for n-step replay the discount is gamma ** n (when no early termination)
            discounts = replay_data.discounts if getattr(replay_data, "discounts", None) is not None else self.gamma
            with th.no_grad():
                noise = replay_data.actions.clone().data.normal_(0, self.target_policy_noise)
                noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                next_actions = (self.actor_target(replay_data.next_observations) + noise).clamp(-1, 1)
                next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values
                target_q_values = self.hooks.critic_target(replay_data, target_q_values)
            current_q_values = self.critic(replay_data.observations, replay_data.actions)
            critic_loss = self.hooks.critic_loss(replay_data, current_q_values, target_q_values)
            critic_losses.append(critic_loss.item())
            q_values.append(current_q_values[0].mean().item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            if self._n_updates % self.policy_delay == 0:
                actor_loss = -self.critic.q1_forward(
                    replay_data.observations, self.actor(replay_data.observations)
                ).mean()
                actor_losses.append(actor_loss.item())
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if len(actor_losses) > 0:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/q_values", np.mean(q_values))  # the first critic on the batches (CleanRL's)
        self.hooks.record(self.logger)


class HookedTD3(_Hooked, TD3):
    """SB3's TD3 with :class:`LearnerHooks` (``hooks=None``: SB3's own update)."""

    def __init__(self, *args: Any, hooks: LearnerHooks | None = None, **kwargs: Any) -> None:
        self.hooks = hooks or LearnerHooks()
        super().__init__(*args, **kwargs)


class HookedDDPG(_Hooked, DDPG):
    """SB3's DDPG with :class:`LearnerHooks` (``hooks=None``: SB3's own update)."""

    def __init__(self, *args: Any, hooks: LearnerHooks | None = None, **kwargs: Any) -> None:
        self.hooks = hooks or LearnerHooks()
        super().__init__(*args, **kwargs)


class WholeEpisodeReplayBuffer(ReplayBuffer):
    """SB3's replay buffer that stores an episode only once it has ended (EMAC's and GEM's memories).

    :meth:`add` keeps the open episode's steps aside; at its last step :meth:`write_episode` gets
    them all (a subclass computes what it keeps per entry, then calls :meth:`store` per step). The
    open episode goes into checkpoints (``checkpoint_extra``/``restore_extra``, read by sb3.py), and
    :attr:`last_batch` holds the indices of the last sampled batch.
    """

    _STEP = ("obs", "next_obs", "action", "reward", "done", "timeout")

    def __init__(self, buffer_size, observation_space, action_space, device="auto", n_envs=1,
                 optimize_memory_usage=False, handle_timeout_termination=True) -> None:  # fmt: skip
        if n_envs != 1 or optimize_memory_usage:
            raise ValueError(f"{type(self).__name__} takes one environment and no optimize_memory_usage")
        super().__init__(buffer_size, observation_space, action_space, device, n_envs,
                         optimize_memory_usage, handle_timeout_termination)  # fmt: skip
        self.last_batch = np.zeros(0, dtype=np.int64)
        self._open: list[tuple[np.ndarray, ...]] = []

    @property
    def size(self) -> int:
        return self.buffer_size if self.full else self.pos

    def add(self, obs, next_obs, action, reward, done, infos) -> None:
        timeout = bool(infos[0].get("TimeLimit.truncated", False)) if infos else False
        self._open.append(tuple(np.array(a, copy=True) for a in (obs, next_obs, action, reward, done, [timeout])))
        if bool(np.asarray(done).reshape(-1)[0]):
            steps, self._open = self._open, []
            self.write_episode(steps)

    def write_episode(self, steps: list[tuple[np.ndarray, ...]]) -> None:
        """Store a finished episode's steps (obs, next_obs, action, reward, done, [timeout]) in order."""
        for step in steps:
            self.store(step)

    def store(self, step: tuple[np.ndarray, ...]) -> None:
        """Write one step into the ring (at :attr:`pos`), as SB3's ``add`` does."""
        obs, next_obs, action, reward, done, timeout = step
        super().add(obs, next_obs, action, reward, done, [{"TimeLimit.truncated": bool(timeout[0])}])

    @staticmethod
    def rewards_of(steps: list[tuple[np.ndarray, ...]]) -> np.ndarray:
        return np.array([float(np.asarray(s[3]).reshape(-1)[0]) for s in steps])

    def sample(self, batch_size: int, env=None):
        if self.size == 0:  # SB3's own message would be numpy's "high <= 0"
            raise ValueError(
                "the method's buffer holds finished episodes only and none has ended by the first update: "
                "raise --learning-starts above the task's episode length"
            )
        return super().sample(batch_size, env=env)

    def _get_samples(self, batch_inds, env=None):
        self.last_batch = np.asarray(batch_inds)
        return super()._get_samples(batch_inds, env=env)

    def checkpoint_extra(self) -> dict[str, np.ndarray]:
        out = {}
        for i, name in enumerate(self._STEP):
            rows = [s[i] for s in self._open]
            out[f"extra/open_{name}"] = np.stack(rows) if rows else np.zeros((0,))
        return out

    def restore_extra(self, arrays: dict[str, np.ndarray]) -> None:
        cols = [arrays[f"extra/open_{n}"] for n in self._STEP]
        self._open = [tuple(np.array(c[t], copy=True) for c in cols) for t in range(len(cols[0]))]
