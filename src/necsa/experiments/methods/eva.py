"""EVA (Hansen, Sprechmann, Pritzel, Barreto, Blundell, NeurIPS 2018: ephemeral value adjustment) on SB3's DQN.

EVA changes only how a DQN agent acts; its learning is DQN's. No code from EVA's authors exists; NECSA's
README links a course project as "EVA" (AnnaNikitaRL/EVA), and where the paper is silent this is built
as that code runs it (``docs/research/atari_episodic.md`` sections 1.2-1.3):

- **Keys.** Every transition enters the replay buffer with the embedding the Q-network gives its
  state when it is inserted, never recomputed: here the features its head reads (NatureCNN's 512
  units; the course code's network has a 256-unit layer there, read before its ReLU, which SB3's
  DQN does not have).
- **Trajectory-centric planning** every ``eva_plan_every`` (20) env steps: the ``eva_k`` (5) stored
  states nearest the current state's embedding (exact L2, batched torch), each followed forward up to
  ``eva_horizon`` (50) stored steps, stopping at an episode's end; every state on the paths evaluated
  by the current Q-network and backed up from the end: ``V_np(s_T) = max_a Q(s_T, a)`` (0 after a
  terminal), along the path ``Q_np(s_t, a_t) = r_t + gamma V_np(s_{t+1})`` with the other actions'
  ``Q(s_t, a)`` kept, ``V_np(s_t) = max_a Q_np(s_t, a)``. What a plan writes goes to a value buffer of
  ``eva_memory`` (2000) entries, FIFO, keyed by the stored embedding: the first state of each path (the
  course code; ``eva_write = "path"``: every state of the paths, as the pfrl port).
- **Acting** (training and evaluation, through :meth:`Method.act_values`): ``Q = lambda Q_theta +
  (1 - lambda) Q_np``, ``Q_np`` the mean of the ``eva_k`` value-buffer entries nearest the current
  embedding; ``lambda`` 0.5, both ports' value (the paper's own is unverified here).
- **When.** The course code plans only once its 400k replay is full and mixes only once the value
  buffer is, so under 400k steps it is plain DQN. By default (``eva_start = "learning"``) planning
  starts with learning and mixing once the value buffer holds ``eva_k`` entries, so EVA acts within
  the budget; ``eva_start = "replay_full"`` is the course code's.

Its state: the keys live in the replay buffer (checkpointed with it), the value buffer in
``eva_values.npz`` in each checkpoint; planning uses no random numbers, so a resumed run is the same
run. With ``eva_lambda = 1`` the agent is SB3's DQN step for step.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

from necsa.experiments.methods.base import Method
from necsa.experiments.settings import Settings
from necsa.io import synced_write

if TYPE_CHECKING:
    from necsa.experiments.config import TrainConfig

__all__ = ["EvaMethod", "EvaSettings", "ValueBuffer", "eva_buffer_class", "nearest", "plan_values"]

VALUES_FILE = "eva_values.npz"


@dataclass
class EvaSettings(Settings):
    """EVA's settings (Hansen et al. 2018), the constants both ports of it share."""

    eva_lambda: float = 0.5
    """EVA: weight of the Q-network's values in the values acted on (0.5, both ports'; the paper's unverified)"""
    eva_k: int = 5
    """EVA: nearest neighbours: stored states a plan starts from, value-buffer entries an action mixes (5)"""
    eva_horizon: int = 50
    """EVA: stored steps a plan follows forward, stopping at an episode's end (T, 50)"""
    eva_plan_every: int = 20
    """EVA: env steps between plans (20)"""
    eva_memory: int = 2000
    """EVA: entries of the value buffer, first in first out (2000)"""
    eva_write: Literal["first", "path"] = "first"
    """EVA: what a plan writes to the value buffer: the first state of each path (the course code) or every
    state of the paths (the pfrl port)"""
    eva_start: Literal["learning", "replay_full"] = "learning"
    """EVA: planning starts with learning and mixing once the value buffer holds k entries (default), or as the
    course code: planning once the replay is full, mixing once the value buffer is"""

    def check(self, config: Any) -> None:
        if not 0 <= self.eva_lambda <= 1:
            raise ValueError(f"--eva-lambda must be in [0, 1], got {self.eva_lambda}")
        for name in ("eva_k", "eva_horizon", "eva_plan_every", "eva_memory"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.eva_k > self.eva_memory:
            raise ValueError(
                f"--eva-k {self.eva_k} is more than the value buffer holds (--eva-memory {self.eva_memory})"
            )


def nearest(keys: Any, queries: Any, k: int) -> Any:
    """Indices ``(B, min(k, N))`` of the ``k`` rows of ``keys`` (N, d) nearest each of ``queries`` (B, d)
    by Euclidean distance, nearest first (torch tensors, exact: one matrix product)."""
    import torch

    d2 = (keys * keys).sum(1)[None, :] - 2.0 * queries @ keys.T + (queries * queries).sum(1)[:, None]
    return torch.topk(d2, min(k, keys.shape[0]), dim=1, largest=False).indices


def plan_values(q: np.ndarray, actions: np.ndarray, rewards: np.ndarray, v_end: float, gamma: float) -> np.ndarray:
    """``Q_np`` (L, A) along one stored path: ``q`` (L, A) the Q-network's values of its states,
    ``actions`` and ``rewards`` (L,) the stored ones, ``v_end`` the value after its last step (0
    after a terminal). Backed up from the end: ``Q_np[t, a_t] = r_t + gamma V_np(t + 1)``, the other
    actions' values kept, ``V_np(t) = max_a Q_np[t]``."""
    out = np.array(q, dtype=np.float64)
    v = float(v_end)
    for t in range(len(out) - 1, -1, -1):
        out[t, int(actions[t])] = float(rewards[t]) + gamma * v
        v = float(out[t].max())
    return out


class ValueBuffer:
    """EVA's value buffer: ``capacity`` (key, Q_np) entries, first in first out."""

    def __init__(self, capacity: int, key_dim: int, n_actions: int) -> None:
        self.keys = np.zeros((capacity, key_dim), dtype=np.float32)
        self.values = np.zeros((capacity, n_actions), dtype=np.float32)
        self.size = self.pos = 0

    def add(self, keys: np.ndarray, values: np.ndarray) -> None:
        for key, value in zip(keys, values, strict=True):
            self.keys[self.pos], self.values[self.pos] = key, value
            self.pos = (self.pos + 1) % len(self.keys)
            self.size = min(self.size + 1, len(self.keys))

    def save(self, path: Path) -> None:
        arrays = dict(keys=self.keys[: self.size], values=self.values[: self.size], pos=np.array(self.pos))
        synced_write(path, lambda f: np.savez(f, **arrays))

    def restore(self, path: Path) -> None:
        with np.load(path, allow_pickle=False) as f:
            n = len(f["keys"])
            if n > len(self.keys) or f["keys"].shape[1:] != self.keys.shape[1:]:
                raise ValueError(f"{path} holds a value buffer of another shape: it is not this run's checkpoint")
            self.keys[:n], self.values[:n], self.size, self.pos = f["keys"], f["values"], n, int(f["pos"])


@functools.cache
def eva_buffer_class() -> type:
    """SB3's n-step replay buffer that also stores each transition's key (its state's embedding when
    it was inserted); ``embed`` (obs -> (1, d) float32) is set when the model is built."""
    from stable_baselines3.common.buffers import NStepReplayBuffer

    class EvaReplayBuffer(NStepReplayBuffer):
        checkpoint_fields = ("keys",)  # saved and restored with the buffer's arrays

        def __init__(self, *args: Any, key_dim: int = 512, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            if self.n_envs != 1:
                raise ValueError("--method eva runs one env (its keys are per transition)")
            self.keys = np.zeros((self.buffer_size, key_dim), dtype=np.float32)
            self.embed: Any = None

        def add(self, obs, next_obs, action, reward, done, infos) -> None:
            self.keys[self.pos] = self.embed(obs)[0]
            super().add(obs, next_obs, action, reward, done, infos)

    return EvaReplayBuffer


class EvaMethod(Method):
    """EVA on SB3's DQN (see the module docstring)."""

    name: ClassVar[str] = "eva"

    def __init__(self, config: TrainConfig, env: Any = None) -> None:
        super().__init__(config, env)
        self.settings: EvaSettings = config.method_settings
        self.model: Any = None
        self.values: ValueBuffer | None = None

    def sb3_buffer(self) -> tuple[type | None, dict[str, Any]]:
        b = self.config.backbone_settings
        return eva_buffer_class(), dict(n_steps=b.n_steps, gamma=b.gamma)

    def attach(self, model: Any) -> None:
        import torch

        self.model = model
        n_actions = int(model.action_space.n)
        with torch.no_grad():
            probe = torch.as_tensor(model.observation_space.sample()[None], device=model.device)
            key_dim = int(model.q_net.extract_features(probe, model.q_net.features_extractor).shape[1])
        if model.replay_buffer.keys.shape[1] != key_dim:
            model.replay_buffer.keys = np.zeros((model.replay_buffer.buffer_size, key_dim), dtype=np.float32)
        model.replay_buffer.embed = self._embed
        self.values = ValueBuffer(self.settings.eva_memory, key_dim, n_actions)

    # ------------------------------------------------------------------ the network's view
    def _features(self, obs: np.ndarray) -> Any:
        import torch

        q_net = self.model.q_net
        with torch.no_grad():
            t = torch.as_tensor(np.asarray(obs), device=self.model.device)
            return q_net.extract_features(t, q_net.features_extractor)

    def _embed(self, obs: np.ndarray) -> np.ndarray:
        return self._features(obs).cpu().numpy().astype(np.float32)

    def _q(self, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.model.q_net.q_net(self._features(obs)).cpu().numpy()

    # ------------------------------------------------------------------ acting
    def _mixing(self) -> bool:
        s, values = self.settings, self.values
        if values is None or s.eva_lambda == 1.0:
            return False
        return values.size == len(values.keys) if s.eva_start == "replay_full" else values.size >= s.eva_k

    def act_values(self, features: Any, q_values: Any) -> Any:
        if not self._mixing():
            return q_values
        import torch

        values = self.values
        keys = torch.as_tensor(values.keys[: values.size], device=features.device)
        idx = nearest(keys, features.float(), self.settings.eva_k)
        q_np = torch.as_tensor(values.values[: values.size], device=features.device)[idx].mean(dim=1)
        lam = self.settings.eva_lambda
        return lam * q_values + (1.0 - lam) * q_np.to(q_values.dtype)

    # ------------------------------------------------------------------ planning
    def advanced(self, run_dir: Path, state: dict[str, Any]) -> None:
        """After each chunk of stored steps: plan at each multiple of ``eva_plan_every`` env steps
        crossed, once planning has started (the multiple last planned at is in the run's checkpointed
        ``state``)."""
        s, model = self.settings, self.model
        step = int(model.num_timesteps)
        due = step // s.eva_plan_every
        if due <= state.get("eva_planned", 0):
            return
        state["eva_planned"] = due
        buf = model.replay_buffer
        started = buf.full if s.eva_start == "replay_full" else step >= model.learning_starts
        if started and (buf.full or buf.pos > 0):
            self.plan(np.asarray(model._last_obs))

    def plan(self, obs: np.ndarray) -> None:
        """One trajectory-centric plan from the state ``obs`` (1, ...): see the module docstring."""
        import torch

        s, buf = self.settings, self.model.replay_buffer
        n = buf.buffer_size if buf.full else buf.pos
        query = self._features(obs).float()
        starts = nearest(torch.as_tensor(buf.keys[:n], device=query.device), query, s.eva_k)[0].cpu().numpy()
        paths = [self._path(int(i), n) for i in starts]
        flat = np.concatenate(paths)
        q = self._q(buf.observations[flat, 0])
        ends = [p[-1] for p in paths]
        q_end = self._q(buf.next_observations[ends, 0]).max(axis=1)
        gamma = self.config.backbone_settings.gamma
        keys, values, at = [], [], 0
        for p, last, v_end in zip(paths, ends, q_end, strict=True):
            terminal = bool(buf.dones[last, 0]) and not bool(buf.timeouts[last, 0])
            q_np = plan_values(q[at : at + len(p)], buf.actions[p, 0].reshape(-1), buf.rewards[p, 0],
                               0.0 if terminal else float(v_end), gamma)  # fmt: skip
            at += len(p)
            take = slice(0, 1) if s.eva_write == "first" else slice(None)
            keys.append(buf.keys[p][take])
            values.append(q_np[take])
        self.values.add(np.concatenate(keys), np.concatenate(values).astype(np.float32))

    def _path(self, start: int, n: int) -> np.ndarray:
        """The stored steps from ``start`` forward: at most ``eva_horizon``, up to the episode's end or
        the newest stored step (the ring's write position)."""
        buf, out, t = self.model.replay_buffer, [], start
        newest = (buf.pos - 1) % buf.buffer_size
        for _ in range(self.settings.eva_horizon):
            out.append(t)
            if buf.dones[t, 0] or t == newest:
                break
            t = (t + 1) % n if buf.full else t + 1
        return np.asarray(out)

    # ------------------------------------------------------------------ checkpoints and the end
    def progress(self) -> dict[str, Any]:
        return {"values": self.values.size if self.values is not None else 0}

    def save(self, directory: Path) -> None:
        self.values.save(directory / VALUES_FILE)

    def restore(self, directory: Path) -> None:
        path = directory / VALUES_FILE
        if not path.is_file():
            raise ValueError(f"{directory} has no {VALUES_FILE}: it is not a checkpoint of an eva run")
        self.values.restore(path)

    def finish(self, run_dir: Path) -> dict[str, Any]:
        return {"value_buffer": int(self.values.size)}
