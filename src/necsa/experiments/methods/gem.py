"""GEM (Hu et al., ICML 2021) as its authors' code runs it (MouseHu/GEM, gem_mujoco, HEAD a9f0c68).

Read from their ``td3_mem_gem.py``, ``td3_mem_backprop.py``, ``episodic_memory*.py`` and
``policies.py`` (file:line readings in ``docs/research/emac_gem.md``, section 2):

- **The memory is the replay buffer**: the last 100k transitions, raw states, stored a whole episode
  at a time (:class:`GemReplayBuffer`, from :func:`gem_buffer_class`); each entry holds two return
  estimates ``(R_A, R_B)``, the critics' only targets. Sampling is uniform. An old episode partly
  overwritten by the ring is no longer refreshed; its remaining entries keep their last values
  until they are overwritten too, as in their code.
- **Networks** (:class:`GemPolicy`): four critics, pairs (1, 2) and (3, 4), and an actor, 400-300
  with LayerNorm; a critic sees ``[s; a]``, then the action again after its first layer.
- **Every 100 env steps** (``train_freq`` 100, ``gradient_steps`` 200): one target update with the
  coefficient ``1 - (1 - tau)^200``; then, for every stored episode, the state values
  ``v1 = min(Q'1, Q'2)`` and ``v2 = min(Q'3, Q'4)`` at target-policy-smoothed actions of every next
  state, and :func:`episode_targets`: n-step returns ``y_g(t, n)`` bootstrapped with ``v_g`` for every
  horizon up to the episode's end (at most 1000) plus the Monte-Carlo return; each pair picks its
  best horizon and is scored with the other pair's return (``R_A = y_2`` at ``argmax_n y_1``,
  ``R_B = y_1`` at ``argmax_n y_2``), floored at the one-step target; then 200 gradient steps (two
  updates per env step), the actor on every second.
- **Critic loss**: no TD term; an asymmetric square of ``u = target - Q``: ``0.5 u^2`` when the critic
  is below, ``2 u^2`` above (alpha 0.5). Their targets ``[R_A, R_A, R_B, R_B]`` (B, 4) meet the
  critics' ``(4, B, 1)`` output by broadcasting, so every critic is trained on both ``R_A`` and
  ``R_B`` with weight 1/2: reproduced by default (``--gem-pairing broadcast``); ``paired`` trains
  critics 1-2 on ``R_A`` and 3-4 on ``R_B``, what their code evidently meant.
- **Actor loss**: minus the mean of the four critics at ``pi(s)``; batch 128, Adam lr 3e-4, 25k
  random start steps, exploration N(0, 0.1), target smoothing N(0, 0.2) clipped at 0.5.

GEM runs on this project's TD3 backbone (``--method gem``, label ``GEM-TD3``), which is what their
``TD3MemGEM`` extends. Truncation: their entries carry ``truly_done`` (terminated, not cut by the
time limit), so a cut episode is bootstrapped in every column but the Monte-Carlo one; SB3's
timeouts give the same here (``--timeout-terminal`` would treat cuts as terminal).
"""

from __future__ import annotations

import functools
import typing
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

from necsa.experiments.methods.base import BufferMemoryMethod
from necsa.experiments.settings import Settings

if TYPE_CHECKING:
    from necsa.experiments.config import TrainConfig

__all__ = [
    "PAIRINGS",
    "GemMethod",
    "asymmetric_loss",
    "episode_targets",
    "gem_buffer_class",
    "gem_critic_loss",
    "GemSettings",
    "gem_learner_class",
]

Pairing = Literal["broadcast", "paired"]
PAIRINGS: tuple[str, ...] = typing.get_args(Pairing)
MAX_HORIZON = 1000  # their max_step
ALPHA = 0.5  # the asymmetric loss's alpha (their train.py at HEAD)
REFRESH_CHUNK = 16_384  # states per draw of a refresh's target-smoothing noise (one randn per chunk)
# states per forward pass of a refresh: a block's activations (1024 x 403 floats, 1.6 MB) stay in the
# core's cache, where 16k-state passes went to memory and took 1.9x as long (BENCHMARKS "GEM's refresh")
FORWARD_BLOCK = 1024


@dataclass
class GemSettings(Settings):
    """GEM's settings (Hu et al. 2021); its backbone settings default to their run script's
    (``run/train.py``) on every task: 25k start steps, batch 128, lr 3e-4, a 100k buffer, 200 gradient
    steps every 100 env steps, networks of 400 and 300 units."""

    gem_pairing: Pairing = "broadcast"
    """GEM's critic targets: broadcast (their code: every critic on R_A and R_B, default) or paired (critics
    1-2 on R_A, 3-4 on R_B)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        return dict(learning_starts=25_000, batch_size=128, learning_rate=3e-4, buffer_size=100_000, train_freq=100,
                    gradient_steps=200, hidden_sizes=(400, 300), tau=0.005)  # fmt: skip

    def check(self, config: Any) -> None:
        sizes = config.backbone_settings.hidden_sizes
        if sizes is not None and len(sizes) != 2:
            raise ValueError(f"GEM's networks have two hidden layers: give two --hidden-sizes, got {sizes}")


def episode_targets(
    rewards: np.ndarray, truly_done: np.ndarray, v1: np.ndarray, v2: np.ndarray, gamma: float,
    max_horizon: int = MAX_HORIZON,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """``(R_A, R_B)`` for every step of one stored episode (their twin back-propagation).

    ``rewards``, ``truly_done`` (terminated, not cut), and ``v1``, ``v2`` (the two pairs' values of
    each step's next state), all of shape ``(T,)``. Column ``n`` (1..min(T - t, max_horizon)) is
    ``sum_{m<n} gamma^m r_{t+m} + gamma^n (1 - d_{t+n-1}) v_g[t+n-1]``; the Monte-Carlo return is one
    more column where ``T - t < max_horizon``.
    """
    r = np.asarray(rewards, dtype=np.float64)
    d = np.asarray(truly_done, dtype=np.float64)
    v1, v2 = np.asarray(v1, np.float64), np.asarray(v2, np.float64)
    T = len(r)
    powers = gamma ** np.arange(T + 1)
    c = np.concatenate([[0.0], np.cumsum(r * powers[:T])])  # c[i] = sum_{j<i} gamma^j r_j
    mc = (c[T] - c[:T]) / powers[:T]  # the un-bootstrapped return to the episode's end
    with_mc = (T - np.arange(T)) < max_horizon
    one1, one2 = r + gamma * (1 - d) * v1, r + gamma * (1 - d) * v2  # the one-step targets (the floors)
    if T <= max_horizon:
        r_a, r_b = _targets_by_suffix(c, d, v1, v2, powers, mc, with_mc)
    else:
        r_a, r_b = _targets_by_matrix(c, d, v1, v2, powers, mc, with_mc, max_horizon)
    return np.maximum(r_a, one1), np.maximum(r_b, one2)


def _targets_by_suffix(c, d, v1, v2, powers, mc, with_mc):
    """Every horizon reaches the episode's end: ``y_g(t, n) = gamma^-t (A_g[j] - c[t])`` with ``j = t + n - 1``
    and ``A_g[j] = c[j+1] + gamma^(j+1) (1 - d_j) v_g[j]``, so the best horizon of every step is a suffix
    argmax of ``A_g``: O(T) instead of the T x T matrix (first maximum on ties, as ``np.argmax``)."""
    T = len(d)
    t = np.arange(T)
    a1 = c[1:] + powers[1:] * (1 - d) * v1
    a2 = c[1:] + powers[1:] * (1 - d) * v2

    def suffix_argmax(a):
        rev = a[::-1]
        best = np.maximum.accumulate(rev)
        previous = np.concatenate([[-np.inf], best[:-1]])
        new = np.where(rev >= previous, np.arange(T), -1)  # ties move to the later reversed index: the smaller j
        return (T - 1 - np.maximum.accumulate(new))[::-1]

    def value(j, v):  # y(t, n) at the bootstrap step j, written as the matrix version computes it
        return (c[j + 1] - c[t]) / powers[t] + powers[j - t + 1] * (1 - d[j]) * v[j]

    j1, j2 = suffix_argmax(a1), suffix_argmax(a2)
    mc_first1 = with_mc & (c[T] > a1[j1])  # the Monte-Carlo column wins only when strictly larger
    mc_first2 = with_mc & (c[T] > a2[j2])
    r_a = np.where(mc_first1, mc, value(j1, v2))
    r_b = np.where(mc_first2, mc, value(j2, v1))
    return r_a, r_b


def _targets_by_matrix(c, d, v1, v2, powers, mc, with_mc, h):
    """Episodes longer than the horizon: the T x h matrices of every (step, horizon), as their code builds them."""
    T = len(d)
    t = np.arange(T)[:, None]
    n = np.arange(1, h + 1)[None, :]
    valid = t + n <= T
    last = np.minimum(t + n - 1, T - 1)  # the step whose next state bootstraps column n
    partial = (c[np.minimum(t + n, T)] - c[t]) / powers[t]  # sum_{m<n} gamma^m r_{t+m}
    boot = powers[np.minimum(n, T)] * (1 - d[last])
    y1 = np.where(valid, partial + boot * v1[last], -np.inf)
    y2 = np.where(valid, partial + boot * v2[last], -np.inf)
    y1 = np.concatenate([y1, np.where(with_mc, mc, -np.inf)[:, None]], axis=1)
    y2 = np.concatenate([y2, np.where(with_mc, mc, -np.inf)[:, None]], axis=1)
    rows = np.arange(T)
    return y2[rows, np.argmax(y1, axis=1)], y1[rows, np.argmax(y2, axis=1)]


def asymmetric_loss(u, alpha: float = ALPHA):
    """``(1/alpha) leaky_relu(-u, alpha)^2``: ``alpha u^2`` for ``u > 0``, ``u^2 / alpha`` for ``u < 0`` (torch)."""
    import torch.nn.functional as F

    return F.leaky_relu(-u, alpha) ** 2 / alpha


def gem_critic_loss(q, y, pairing: str = "broadcast"):
    """The critics' loss (torch): ``q`` of shape ``(4, B, 1)``, ``y`` the targets ``(B, 2)`` (R_A, R_B).

    ``broadcast`` (their code): targets ``[R_A, R_A, R_B, R_B]`` of shape ``(B, 4)`` minus ``(4, B, 1)``
    broadcast to ``(4, B, 4)``, the mean over all: every critic on both targets, 1/2 each.
    ``paired``: critics 1-2 on ``R_A``, 3-4 on ``R_B``.
    """
    if pairing == "broadcast":
        u = y.repeat_interleave(2, dim=1)[None, :, :] - q
    else:
        u = y.T.repeat_interleave(2, dim=0)[:, :, None] - q
    return asymmetric_loss(u).mean()


@functools.cache
def gem_buffer_class() -> type:
    """``GemReplayBuffer``, built on first use (it subclasses SB3's buffer)."""
    from necsa.experiments.backbones.learners import WholeEpisodeReplayBuffer

    class GemReplayBuffer(WholeEpisodeReplayBuffer):
        """Whole episodes, each entry with its two return estimates ``values`` (R_A, R_B).

        :attr:`episodes` lists the ``(start, length)`` of the stored whole episodes (one the ring has
        started to overwrite is dropped from it); :meth:`refresh` recomputes ``values`` for all of them.
        """

        checkpoint_fields = ("values",)

        def __init__(self, buffer_size, observation_space, action_space, device="auto", n_envs=1,
                     optimize_memory_usage=False, handle_timeout_termination=True, *,
                     gamma: float = 0.99) -> None:  # fmt: skip
            super().__init__(buffer_size, observation_space, action_space, device, n_envs,
                             optimize_memory_usage, handle_timeout_termination)  # fmt: skip
            self.gamma = float(gamma)
            self.values = np.zeros((self.buffer_size, 2))
            self.episodes: list[tuple[int, int]] = []

        def write_episode(self, steps) -> None:
            length = len(steps)
            if length > self.buffer_size:
                raise ValueError(f"an episode of {length} steps does not fit GEM's buffer of {self.buffer_size}")
            start = self.pos
            written = set(self._slots(start, length).tolist())
            self.episodes = [(s, n) for s, n in self.episodes if not written & set(self._slots(s, n).tolist())]
            zeros = np.zeros(length)
            g = episode_targets(self.rewards_of(steps), zeros, zeros, zeros, self.gamma)[0]
            for step, ret in zip(steps, g, strict=True):
                self.values[self.pos] = ret  # until the next refresh: the Monte-Carlo return (their initial value)
                self.store(step)
            self.episodes.append((start, length))

        def _slots(self, start: int, length: int) -> np.ndarray:
            return (start + np.arange(length)) % self.buffer_size

        def refresh(self, state_values) -> None:
            """Recompute ``(R_A, R_B)`` of every stored episode; ``state_values(next_obs) -> (v1, v2)``."""
            if not self.episodes:
                return
            slots = np.concatenate([self._slots(s, n) for s, n in self.episodes])
            v1, v2 = state_values(self.next_observations[slots, 0])
            at = 0
            for s, n in self.episodes:
                idx = self._slots(s, n)
                truly = self.dones[idx, 0] * (1 - self.timeouts[idx, 0])
                r_a, r_b = episode_targets(self.rewards[idx, 0], truly, v1[at : at + n], v2[at : at + n], self.gamma)
                self.values[idx, 0], self.values[idx, 1] = r_a, r_b
                at += n

        def checkpoint_extra(self) -> dict[str, np.ndarray]:
            return {**super().checkpoint_extra(), "extra/episodes": np.array(self.episodes, np.int64).reshape(-1, 2)}

        def restore_extra(self, arrays: dict[str, np.ndarray]) -> None:
            super().restore_extra(arrays)
            self.episodes = [(int(s), int(n)) for s, n in arrays["extra/episodes"]]

    return GemReplayBuffer


def _gem_modules(obs_dim: int, act_dim: int, sizes: tuple[int, int]):
    """Their actor body and critic (``policies.py``): 400-300 with LayerNorm, the action fed twice."""
    from torch import nn

    class GemCritic(nn.Module):
        """Q(s, a) from ``[s; a]``: Dense, then [h; a] -> LayerNorm -> ReLU, Dense -> LayerNorm -> ReLU, Dense 1."""

        def __init__(self) -> None:
            super().__init__()
            self.l1 = nn.Linear(obs_dim + act_dim, sizes[0])
            self.ln1 = nn.LayerNorm(sizes[0] + act_dim)
            self.l2 = nn.Linear(sizes[0] + act_dim, sizes[1])
            self.ln2 = nn.LayerNorm(sizes[1])
            self.out = nn.Linear(sizes[1], 1)

        def forward(self, x):
            import torch

            a = x[:, -act_dim:]
            h = torch.relu(self.ln1(torch.cat([self.l1(x), a], dim=1)))
            return self.out(torch.relu(self.ln2(self.l2(h))))

    def actor_body():
        return nn.Sequential(nn.Linear(obs_dim, sizes[0]), nn.LayerNorm(sizes[0]), nn.ReLU(),
                             nn.Linear(sizes[0], sizes[1]), nn.LayerNorm(sizes[1]), nn.ReLU(),
                             nn.Linear(sizes[1], act_dim), nn.Tanh())  # fmt: skip

    return GemCritic, actor_body


@functools.cache
def gem_learner_class() -> type:
    """``GemTD3``: SB3's TD3 with GEM's networks, memory refresh and losses (built on first use)."""
    import torch as th
    from stable_baselines3 import TD3
    from stable_baselines3.common.preprocessing import get_action_dim, get_flattened_obs_dim
    from stable_baselines3.common.utils import polyak_update
    from stable_baselines3.td3.policies import TD3Policy

    class GemPolicy(TD3Policy):
        """TD3's policy with four critics and their LayerNorm networks (the sizes: ``net_arch``)."""

        def _gem(self):
            sizes = tuple(self.net_arch) if isinstance(self.net_arch, list) else tuple(self.net_arch["pi"])
            return _gem_modules(get_flattened_obs_dim(self.observation_space), get_action_dim(self.action_space), sizes)

        def make_actor(self, features_extractor=None):
            actor = super().make_actor(features_extractor)
            actor.mu = self._gem()[1]().to(self.device)
            return actor

        def make_critic(self, features_extractor=None):
            critic = super().make_critic(features_extractor)
            critic_cls = self._gem()[0]
            for i in range(critic.n_critics):
                q = critic_cls().to(self.device)
                setattr(critic, f"qf{i}", q)
                critic.q_networks[i] = q
            return critic

    class GemTD3(TD3):
        """TD3 trained as GEM: a refresh of the memory's targets, then ``gradient_steps`` updates."""

        pairing: str = "broadcast"

        def train(self, gradient_steps: int, batch_size: int = 100) -> None:
            self.policy.set_training_mode(True)
            self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
            rate = 1 - (1 - self.tau) ** gradient_steps  # their one target update per refresh
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), rate)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), rate)
            buf = self.replay_buffer
            buf.refresh(self._state_values)
            critic_losses, actor_losses, q_values, targets = [], [], [], []
            for _ in range(gradient_steps):
                self._n_updates += 1
                data = buf.sample(batch_size, env=self._vec_normalize_env)
                y = th.as_tensor(buf.values[buf.last_batch], dtype=th.float32, device=self.device)  # (B, 2)
                q = th.stack(self.critic(data.observations, data.actions))  # (4, B, 1)
                critic_loss = gem_critic_loss(q, y, self.pairing)
                critic_losses.append(critic_loss.item())
                q_values.append(q.mean().item())
                targets.append(y.mean().item())
                self.critic.optimizer.zero_grad()
                critic_loss.backward()
                self.critic.optimizer.step()
                if self._n_updates % self.policy_delay == 0:
                    pi = self.actor(data.observations)
                    actor_loss = -th.stack(self.critic(data.observations, pi)).mean()
                    actor_losses.append(actor_loss.item())
                    self.actor.optimizer.zero_grad()
                    actor_loss.backward()
                    self.actor.optimizer.step()
            self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
            if actor_losses:
                self.logger.record("train/actor_loss", np.mean(actor_losses))
            self.logger.record("train/critic_loss", np.mean(critic_losses))
            self.logger.record("train/q_values", np.mean(q_values))  # the four critics on the batches
            self.logger.record("train/gem_target", np.mean(targets))  # the memory's (R_A, R_B) on the batches

        def _state_values(self, next_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """``min(Q'1, Q'2)`` and ``min(Q'3, Q'4)`` at smoothed target actions, for each state."""
            v = []
            blocks = lambda n: range(0, n, FORWARD_BLOCK)  # noqa: E731
            with th.no_grad():
                for i in range(0, len(next_obs), REFRESH_CHUNK):
                    s = th.as_tensor(next_obs[i : i + REFRESH_CHUNK], dtype=th.float32, device=self.device)
                    a = th.cat([self.actor_target(s[j : j + FORWARD_BLOCK]) for j in blocks(len(s))])
                    noise = (th.randn_like(a) * self.target_policy_noise).clamp(-self.target_noise_clip,
                                                                                self.target_noise_clip)  # fmt: skip
                    a = (a + noise).clamp(-1, 1)
                    for j in blocks(len(s)):
                        q = th.cat(self.critic_target(s[j : j + FORWARD_BLOCK], a[j : j + FORWARD_BLOCK]), dim=1)
                        v.append(th.stack([q[:, :2].min(1).values, q[:, 2:].min(1).values], dim=1).cpu().numpy())
            out = np.concatenate(v).astype(np.float64)
            return out[:, 0], out[:, 1]

    return GemTD3, GemPolicy


class GemMethod(BufferMemoryMethod):
    """GEM on SB3's TD3 (see the module docstring)."""

    name: ClassVar[str] = "gem"

    def __init__(self, config: TrainConfig, env: Any = None) -> None:
        super().__init__(config, env)

    def sb3_buffer(self) -> tuple[type | None, dict[str, Any]]:
        return gem_buffer_class(), dict(gamma=self.config.backbone_settings.gamma)

    def sb3_learner(self) -> tuple[type, dict[str, Any]]:
        learner, policy = gem_learner_class()
        return learner, dict(
            policy=policy, policy_kwargs=dict(net_arch=list(self.config.backbone_settings.hidden_sizes), n_critics=4)
        )

    def attach(self, model: Any) -> None:
        super().attach(model)
        model.pairing = self.config.method_settings.gem_pairing
