"""Stable-Baselines3: a replay buffer that puts NECSA into any off-policy algorithm (SPEC section 7).

>>> from stable_baselines3 import TD3  # doctest: +SKIP
>>> model = TD3("MlpPolicy", env, replay_buffer_class=NecsaReplayBuffer,  # doctest: +SKIP
...             replay_buffer_kwargs=dict(necsa=core, revision="episode"))

Every ``add`` records where each env's transition went; when an env's episode ends (termination
or truncation) the buffer hands that episode's vectors and raw rewards to the core in one call:

- ``revision="episode"`` (paper): the revised rewards are written into that env's slots of the
  buffer (only the slots that still hold the episode, so wrap-around is safe);
- ``revision="sample"``: the buffer keeps raw rewards and each transition's pattern key; deltas
  are looked up with the current memory when a batch is sampled.

Bootstrapping is untouched: SB3 still treats truncation as non-terminal through ``timeouts``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from necsa.adapters.record import EpisodeRecord
from necsa.core import Necsa

__all__ = ["NecsaReplayBuffer", "NecsaNStepReplayBuffer", "EpisodeRecord"]

Mode = Literal["state_action", "state", "hidden"]
RevisionMode = Literal["episode", "sample"]


class NecsaReplayBuffer(ReplayBuffer):
    """An SB3 ``ReplayBuffer`` whose rewards are revised by a :class:`~necsa.Necsa` core.

    :param necsa: the core; its width must be ``obs_dim + act_dim`` (``state_action``) or
        ``obs_dim`` (``state``).
    :param mode: ``state_action`` (x = concat(s, a), with a the action sent to the env, in the
        env's own range) or ``state`` (x = s).
    :param revision: ``episode`` or ``sample`` (see the module docstring).
    :param feature_fn: ``hidden`` mode: maps a batch of stored observations to the vectors the core
        abstracts (for example :class:`necsa.adapters.features.HiddenFeatures` on the Q-network's
        conv trunk); called once per ``add`` that ends episodes, on all their observations, and,
        for an episode longer than the buffer, on its oldest steps just before they are overwritten
        (so such an episode is revised whole, as in the other modes).
    :param measure: ``returns`` (NECSA) or ``q`` (the paper's ablation: a pattern is scored by the
        average critic value of its steps). ``q`` needs ``value_fn(observations, buffer_actions)``
        returning Q for a batch; it may be set after the model is built (``buffer.value_fn = ...``).
        For an episode longer than the buffer, the steps no longer stored take the first stored value.
    Other parameters are those of ``stable_baselines3.common.buffers.ReplayBuffer``.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: Any = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        necsa: Necsa,
        mode: Mode = "state_action",
        revision: RevisionMode = "episode",
        measure: Literal["returns", "q"] = "returns",
        value_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        feature_fn: Callable[[np.ndarray], np.ndarray] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            **kwargs,
        )
        if mode not in ("state_action", "state", "hidden"):
            raise ValueError(f"mode must be 'state_action', 'state' or 'hidden', got {mode!r}")
        if revision == "sample" and getattr(self, "n_steps", 1) > 1:
            raise ValueError(
                "revision='sample' works with 1-step returns only: use revision='episode' with n_steps > 1"
            )
        if revision not in ("episode", "sample"):
            raise ValueError(f"revision must be 'episode' or 'sample', got {revision!r}")
        if revision == "sample":
            necsa.check_lookup()  # sample mode looks windows up one at a time, with no whole episode
        if measure not in ("returns", "q"):
            raise ValueError(f"measure must be 'returns' or 'q', got {measure!r}")
        if not isinstance(observation_space, spaces.Box):
            raise ValueError("NecsaReplayBuffer needs a Box observation space (use hidden features otherwise)")
        obs_dim = int(np.prod(observation_space.shape))
        act_dim = int(np.prod(action_space.shape)) if isinstance(action_space, spaces.Box) else 0
        if mode == "state_action" and not isinstance(action_space, spaces.Box):
            raise ValueError("mode 'state_action' needs a Box action space; use mode 'state' or 'hidden'")
        want = {"state_action": obs_dim + act_dim, "state": obs_dim, "hidden": necsa.dim}[mode]
        if necsa.dim != want:
            raise ValueError(
                f"the NECSA core takes vectors of width {necsa.dim}, but mode {mode!r} gives {want} "
                f"(observation {obs_dim}" + (f" + action {act_dim})" if mode == "state_action" else ")")
            )
        self.necsa = necsa
        self.mode = mode
        self.revision = revision
        self.measure = measure
        self.value_fn = value_fn
        self.feature_fn = feature_fn
        self.raw_rewards = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        if revision == "sample":
            self.pattern_keys = np.zeros((self.buffer_size, self.n_envs), dtype=np.uint64)
            self.has_key = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        self._act_low = self._act_high = None
        if isinstance(action_space, spaces.Box):
            self._act_low = action_space.low.astype(np.float64).reshape(-1)
            self._act_high = action_space.high.astype(np.float64).reshape(-1)
        # open episode of each env: vectors, raw rewards and buffer positions, grown as needed. In
        # hidden mode a step's vector is computed late: at the episode's end, in one batch, or just
        # before the buffer would overwrite the step's observation (an episode longer than the
        # buffer); ``_ep_taken`` counts the steps whose vectors are in ``_ep_x``.
        self._ep_x = np.zeros((self.n_envs, 1024, want))
        self._ep_r = np.zeros((self.n_envs, 1024))
        self._ep_pos = np.zeros((self.n_envs, 1024), dtype=np.int64)
        self._ep_len = np.zeros(self.n_envs, dtype=np.int64)
        self._ep_taken = np.zeros(self.n_envs, dtype=np.int64)
        # adds an observation survives in the buffer: SB3 with optimize_memory_usage also writes the
        # next observation into the following slot
        self._obs_life = self.buffer_size - 1 if optimize_memory_usage else self.buffer_size
        self.finished: list[EpisodeRecord] = []
        self.n_adds = 0  # add() calls so far
        # sample mode with an auto abstraction: per episode finished while it calibrates, its env, slots
        # and the add() count at each step, so that its keys can be replaced by the chosen grid's
        self._calib_eps: list[tuple[int, np.ndarray, np.ndarray]] = []

    # --------------------------------------------------------------------------- SB3 hooks
    def add(self, obs, next_obs, action, reward, done, infos) -> None:
        if np.size(reward) != self.n_envs:  # SB3 stores one scalar reward per env: (buffer_size, n_envs)
            raise ValueError(
                f"NECSA's SB3 buffer takes one scalar reward per env ({self.n_envs}), got shape {np.shape(reward)}: "
                "SB3's buffers hold no vector rewards (the Tianshou buffers revise them per component)"
            )
        pos = self.pos
        if self.mode == "hidden":  # the vectors of open-episode steps this add would overwrite, first
            self._take_hidden(np.flatnonzero(self._ep_len - self._ep_taken >= self._obs_life))
        super().add(obs, next_obs, action, reward, done, infos)
        self.n_adds += 1
        r = np.asarray(reward, dtype=np.float64).reshape(self.n_envs)
        self.raw_rewards[pos] = r
        if self.revision == "sample":
            self.has_key[pos] = False  # the slot's previous transition and its key are gone
        t = self._ep_len
        if t.max() == self._ep_r.shape[1]:
            self._grow()
        envs = np.arange(self.n_envs)
        if self.mode != "hidden":
            x = np.asarray(obs, dtype=np.float64).reshape(self.n_envs, -1)
            if self.mode == "state_action":
                x = np.concatenate([x, self.env_action(np.asarray(action).reshape(self.n_envs, -1))], axis=1)
            self._ep_x[envs, t] = x
        self._ep_r[envs, t] = r
        self._ep_pos[envs, t] = pos
        self._ep_len += 1
        ended = np.flatnonzero(np.asarray(done).reshape(self.n_envs))
        if self.mode == "hidden" and len(ended):
            self._take_hidden(ended)  # every ending episode's remaining vectors in one batch
        for i in ended:
            self._finish(int(i))

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> ReplayBufferSamples:
        if self.revision == "episode":  # the revised rewards are in the buffer: sample as the base class does
            return super()._get_samples(batch_inds, env)
        # the global numpy RNG, as SB3 itself uses (seeded by set_random_seed)
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))  # noqa: NPY002
        if self.optimize_memory_usage:
            next_obs = self.observations[(batch_inds + 1) % self.buffer_size, env_indices, :]
        else:
            next_obs = self.next_observations[batch_inds, env_indices, :]
        rewards = self.rewards[batch_inds, env_indices].astype(np.float64)
        keys = self.pattern_keys[batch_inds, env_indices]
        rewards = rewards + np.where(self.has_key[batch_inds, env_indices], self.necsa.deltas(keys), 0.0)
        data = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            self._normalize_obs(next_obs, env),
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(rewards.astype(np.float32).reshape(-1, 1), env),
        )
        return ReplayBufferSamples(*tuple(map(self.to_torch, data)))

    # --------------------------------------------------------------------------- NECSA
    def env_action(self, buffer_action: np.ndarray) -> np.ndarray:
        """The action sent to the env: SB3 stores Box actions rescaled to [-1, 1] for TD3/DDPG/SAC."""
        a = np.asarray(buffer_action, dtype=np.float64)
        return self._act_low + 0.5 * (a + 1.0) * (self._act_high - self._act_low)

    def _grow(self) -> None:
        self._ep_x = np.concatenate([self._ep_x, np.zeros_like(self._ep_x)], axis=1)
        self._ep_r = np.concatenate([self._ep_r, np.zeros_like(self._ep_r)], axis=1)
        self._ep_pos = np.concatenate([self._ep_pos, np.zeros_like(self._ep_pos)], axis=1)

    def _take_hidden(self, envs: np.ndarray) -> None:
        """Hidden mode: the vectors of the open-episode steps of ``envs`` not taken yet, in one
        ``feature_fn`` call over all of them."""
        spans = [(int(e), int(self._ep_taken[e]), int(self._ep_len[e])) for e in envs]
        spans = [(e, a, b) for e, a, b in spans if b > a]
        if not spans:
            return
        if self.feature_fn is None:
            raise ValueError("mode='hidden' needs feature_fn (the network's features): set buffer.feature_fn")
        obs = np.concatenate([self.observations[self._ep_pos[e, a:b], e] for e, a, b in spans])
        x = np.asarray(self.feature_fn(obs), dtype=np.float64)
        if x.shape != (len(obs), self.necsa.dim):
            raise ValueError(f"feature_fn gave shape {x.shape}, the core needs ({len(obs)}, {self.necsa.dim})")
        i = 0
        for e, a, b in spans:
            self._ep_x[e, a:b] = x[i : i + b - a]
            self._ep_taken[e] = b
            i += b - a

    def _finish(self, env: int) -> None:
        t = int(self._ep_len[env])
        self._ep_len[env] = self._ep_taken[env] = 0
        x, r, pos = self._ep_x[env, :t], self._ep_r[env, :t], self._ep_pos[env, :t]
        # only the last buffer_size steps of an episode can still be in the buffer
        keep = slice(max(0, t - self.buffer_size), t)
        values = None
        if self.measure == "q":
            if self.value_fn is None:
                raise ValueError("measure='q' needs value_fn (the critic): set buffer.value_fn before training")
            p = pos[keep]
            q = np.asarray(self.value_fn(self.observations[p, env], self.actions[p, env]), dtype=np.float64)
            values = np.concatenate([np.full(t - q.shape[0], q[0]), q.reshape(-1)])
        rev = self.necsa.process(x, r, values=values)
        if self.revision == "episode":
            self.rewards[pos[keep], env] = rev.revised[keep]
        else:
            if rev.calibrated is not None:  # the abstraction was just chosen: earlier keys are stale
                # newest first: the buffer may have seen fewer of the calibration episodes than the core
                pairs = zip(reversed(self._calib_eps), reversed(rev.calibrated[:-1]), strict=False)
                for (e, p, adds), keys in pairs:
                    self._write_keys(e, p, adds, keys)
                self._calib_eps = []
            adds = self.n_adds - (t - 1 - np.arange(t))  # the add() count at which each step was stored
            self._write_keys(env, pos.copy(), adds, rev.keys)
            if self.necsa.calibrating:
                self._calib_eps.append((env, pos.copy(), adds))
        self.finished.append(EpisodeRecord.of(rev, self.necsa, env=env, added=self.n_adds))

    def _write_keys(self, env: int, pos: np.ndarray, adds: np.ndarray, keys: np.ndarray) -> None:
        """Store an episode's pattern keys in the slots of its steps that have not been overwritten since."""
        j = np.arange(pos.shape[0])
        live = self.n_adds - adds < self.buffer_size
        self.has_key[pos[live], env] = False
        with_key = j[live & (j < keys.shape[0])]
        self.pattern_keys[pos[with_key], env] = keys[with_key]
        self.has_key[pos[with_key], env] = True

    # --------------------------------------------------------------------------- checkpoints
    @property
    def checkpoint_fields(self) -> tuple[str, ...]:
        """Per-slot arrays that a checkpoint saves beside SB3's own (see ``necsa.experiments.checkpoint``)."""
        return ("raw_rewards", "pattern_keys", "has_key") if self.revision == "sample" else ("raw_rewards",)

    def checkpoint_extra(self) -> dict[str, np.ndarray]:
        """The open episodes, which are revised when they end after a resume."""
        t = int(self._ep_len.max())
        cal = self._calib_eps
        return {
            "extra/ep_x": self._ep_x[:, :t],
            "extra/ep_r": self._ep_r[:, :t],
            "extra/ep_pos": self._ep_pos[:, :t],
            "extra/ep_len": self._ep_len,
            "extra/ep_taken": self._ep_taken,
            "extra/n_adds": np.array(self.n_adds),
            "extra/calib_env": np.array([e for e, _, _ in cal], dtype=np.int64),
            "extra/calib_len": np.array([p.shape[0] for _, p, _ in cal], dtype=np.int64),
            "extra/calib_pos": np.concatenate([p for _, p, _ in cal]) if cal else np.zeros(0, np.int64),
            "extra/calib_adds": np.concatenate([a for _, _, a in cal]) if cal else np.zeros(0, np.int64),
        }

    def restore_extra(self, arrays: dict[str, np.ndarray]) -> None:
        t = arrays["extra/ep_r"].shape[1]
        while self._ep_r.shape[1] < t:
            self._grow()
        ep_x = arrays["extra/ep_x"]
        if ep_x.shape[2] != self._ep_x.shape[2] and not (self.mode == "hidden" and ep_x.shape[2] == 0):
            raise ValueError(f"the checkpoint's open episodes hold vectors of width {ep_x.shape[2]}, "
                             f"this buffer's core takes {self._ep_x.shape[2]}")  # fmt: skip
        self._ep_r[:, :t] = arrays["extra/ep_r"]
        self._ep_pos[:, :t] = arrays["extra/ep_pos"]
        self._ep_len[:] = arrays["extra/ep_len"]
        # hidden-mode checkpoints from before late featurization hold no vectors (none taken)
        self._ep_taken[:] = arrays["extra/ep_taken"] if "extra/ep_taken" in arrays else 0
        if ep_x.shape[2]:
            self._ep_x[:, :t] = ep_x
        self.n_adds = int(arrays["extra/n_adds"])
        self._calib_eps = []
        if "extra/calib_len" in arrays:  # checkpoints from before the auto abstraction have none
            edges = np.concatenate([[0], np.cumsum(arrays["extra/calib_len"])])
            for e, a, b in zip(arrays["extra/calib_env"], edges[:-1], edges[1:], strict=True):
                self._calib_eps.append(
                    (int(e), arrays["extra/calib_pos"][a:b].copy(), arrays["extra/calib_adds"][a:b].copy())
                )

    def pop_finished(self) -> list[EpisodeRecord]:
        """The episodes finished since the last call (for logging)."""
        out, self.finished = self.finished, []
        return out


class NecsaNStepReplayBuffer(NecsaReplayBuffer, NStepReplayBuffer):
    """:class:`NecsaReplayBuffer` with SB3's n-step returns (``n_steps``, ``gamma`` keyword arguments).

    The n-step return is computed at sampling time from the buffer's rewards, which ``episode``
    revision has already revised. ``sample`` revision is not supported with ``n_steps > 1``.
    """
