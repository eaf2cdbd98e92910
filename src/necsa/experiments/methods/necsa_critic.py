"""NECSA's pattern memory used as EMAC uses its own: a critic target (``--method necsa-critic``).

EMAC keys each visited ``(s, a)`` by a random 4-d projection and puts the remembered return into the
critic's loss; NECSA keys episodes by grid patterns and adds a normalised score to the reward. This
method runs NECSA's key the way EMAC runs its memory, so that the two parts separate: on the DDPG
base with EMAC's settings the one difference from EMAC is the memory's key (grid pattern against
kNN over a projection).

- **Key**: the NECSA core's pattern of the window of ``m`` steps that starts at step ``t`` (grid cells
  of ``x = [s; a]``, the action in the env's range, as NECSA's replay buffer forms it; the task's
  preset gives the grid, the bounds and the projection; ``--order`` gives ``m``). The last ``m - 1``
  steps of an episode have no full window, so no key.
- **Memory** (:class:`PatternReturns`): per pattern, the mean of ``G_t = sum_j gamma^j r_{t+j}``
  (gamma 0.99, at most 1000 terms, not bootstrapped: EMAC's returns, :func:`~necsa.experiments.
  methods.emac.memory_returns`) over every occurrence of the pattern so far, written when the
  episode ends. NECSA's scoring (score range, epsilon, baseline) is not used; nothing is evicted.
- **Loss** (:class:`PatternCriticHooks`): on each sampled transition whose slot holds a pattern in
  memory (its episode has ended), ``(1 - alpha) (Q - y_TD)^2 + alpha (Q - Q_mem(p))^2``; TD alone on
  the others (the open episode's steps and the last ``m - 1`` of each episode); the mean over the
  batch, summed over the critics (each of TD3's twins). No reward revision.
- **Replay**: SB3's own buffer and sampling (a transition is stored as it happens, as in the DDPG and
  TD3 baselines; only its key waits for the episode's end), so ``alpha = 0`` is the backbone step
  for step.
- **Settings**: ``--critic-alpha`` (default EMAC's per task: Hopper 0.05, Walker2d 0.1, else 0.1). On
  the DDPG base, EMAC's backbone settings (lr 1e-3, its random start steps per task, batch 256); on
  TD3, TD3's own (10k start steps, lr 3e-4), so that it differs from TD3 by the memory term alone.

What it did goes to TensorBoard (``train/pattern_hit_rate``: the share of sampled transitions with a
pattern in memory; ``train/pattern_q_gap``: the mean ``|Q_1 - Q_mem|`` over them) and, per 10k env
steps, into ``summary.json`` (``critic_memory``).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from necsa.experiments.methods.base import Method
from necsa.experiments.methods.emac import EMAC_DEFAULT, EMAC_TASKS, MC_GAMMA, MC_HORIZON, memory_returns
from necsa.experiments.methods.necsa import AbstractionSettings
from necsa.io import atomic_write, read_text

if TYPE_CHECKING:
    from necsa import Necsa
    from necsa.experiments.config import TrainConfig

__all__ = ["PatternCriticHooks", "NecsaCriticMethod", "PatternReturns", "NecsaCriticSettings", "pattern_buffer_class"]

STATS_BIN = 10_000  # env steps per bin of summary.json's critic_memory
STATS_FILE = "critic_memory.json"


@dataclass
class NecsaCriticSettings(AbstractionSettings):
    """necsa-critic's settings: NECSA's abstraction (its keys), fixed for the whole run, and the weight
    of the memory's term; on DDPG the backbone settings default to EMAC's for the task."""

    critic_alpha: float | None = None
    """necsa-critic: weight of the pattern memory's term in the critic loss (EMAC's per task: Hopper 0.05,
    Walker2d 0.1; else 0.1)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        alpha, _k, _beta, starts = EMAC_TASKS.get(env.split("/")[-1].split("-")[0], EMAC_DEFAULT)
        out: dict[str, Any] = dict(super().defaults(env, algo, steps), critic_alpha=alpha)
        if algo == "ddpg":
            out.update(learning_rate=1e-3, learning_starts=starts, batch_size=256)
        return out

    def check(self, config: Any) -> None:
        super().check(config)
        if self.projection_dim == "auto":
            raise ValueError("--method necsa-critic keeps its keys for the whole run: give a fixed --projection-dim "
                             "or none, not auto (its cells change once it has calibrated)")  # fmt: skip
        if self.mode is not None and self.mode not in ("state_action", "state"):
            raise ValueError(f"--method necsa-critic keys state vectors: use --mode state_action or state, "
                             f"not {self.mode}")  # fmt: skip
        if self.critic_alpha is not None and not 0 <= self.critic_alpha <= 1:
            raise ValueError(f"--critic-alpha must be in [0, 1], got {self.critic_alpha}")


class PatternReturns:
    """Per pattern key: the sum and the count of the returns of its occurrences (sorted arrays).

    :meth:`add` merges one episode's ``(key, return)`` pairs; :meth:`lookup` gives, for a batch of keys,
    whether each is stored and its mean return.
    """

    def __init__(self) -> None:
        self.keys = np.zeros(0, dtype=np.uint64)  # strictly increasing
        self.sums = np.zeros(0, dtype=np.float64)
        self.counts = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.keys)

    def add(self, keys: np.ndarray, returns: np.ndarray) -> None:
        keys = np.asarray(keys, dtype=np.uint64).reshape(-1)
        returns = np.asarray(returns, dtype=np.float64).reshape(-1)
        if keys.shape != returns.shape:
            raise ValueError(f"{len(keys)} keys and {len(returns)} returns: give one return per key")
        if not len(keys):
            return
        merged, inverse = np.unique(np.concatenate([self.keys, keys]), return_inverse=True)
        sums = np.zeros(len(merged))
        np.add.at(sums, inverse, np.concatenate([self.sums, returns]))
        counts = np.zeros(len(merged), dtype=np.int64)
        np.add.at(counts, inverse, np.concatenate([self.counts, np.ones(len(keys), dtype=np.int64)]))
        self.keys, self.sums, self.counts = merged, sums, counts

    def lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(found, mean)`` per key: whether it is stored, and its mean return (0 where not)."""
        keys = np.asarray(keys, dtype=np.uint64).reshape(-1)
        if not len(self.keys):
            return np.zeros(len(keys), dtype=bool), np.zeros(len(keys))
        i = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        found = self.keys[i] == keys
        return found, np.where(found, self.sums[i] / np.maximum(self.counts[i], 1), 0.0)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"keys": self.keys, "sums": self.sums, "counts": self.counts}

    @classmethod
    def from_arrays(cls, keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> PatternReturns:
        """A memory from :meth:`arrays`, checked: one sum and count per key, keys strictly increasing,
        counts >= 1, sums finite."""
        keys, sums, counts = np.asarray(keys), np.asarray(sums, np.float64), np.asarray(counts)
        if keys.dtype != np.uint64 or keys.ndim != 1 or sums.shape != keys.shape or counts.shape != keys.shape:
            raise ValueError(f"a pattern memory needs uint64 keys with one sum and count each, got {keys.dtype} "
                             f"{keys.shape}, {sums.shape}, {counts.shape}")  # fmt: skip
        if len(keys) > 1 and not (keys[1:] > keys[:-1]).all():
            raise ValueError("a pattern memory's keys must be strictly increasing: the file is damaged")
        if (counts < 1).any() or not np.isfinite(sums).all():
            raise ValueError("a pattern memory needs counts >= 1 and finite sums: the file is damaged")
        out = cls()
        out.keys, out.sums, out.counts = keys.copy(), sums.copy(), counts.astype(np.int64)
        return out


@functools.cache
def pattern_buffer_class() -> type:
    """``PatternReturnReplayBuffer``, built on first use (it subclasses SB3's buffer, and this module is
    imported without SB3 when a report resolves a run's settings)."""
    from stable_baselines3.common.buffers import ReplayBuffer

    class PatternReturnReplayBuffer(ReplayBuffer):
        """SB3's replay buffer; when an episode ends, its steps' pattern keys go into their slots and
        their returns into the :class:`PatternReturns` memory (see the module docstring).

        :meth:`memory_values` gives, for the last sampled batch, which transitions have a pattern in
        memory and its mean return.
        """

        checkpoint_fields = ("patterns", "has_pattern")

        def __init__(self, buffer_size, observation_space, action_space, device="auto", n_envs=1,
                     optimize_memory_usage=False, handle_timeout_termination=True, *, necsa: Necsa,
                     mode: str = "state_action", gamma: float = MC_GAMMA,
                     horizon: int = MC_HORIZON) -> None:  # fmt: skip
            if n_envs != 1 or optimize_memory_usage:
                raise ValueError("the necsa-critic buffer takes one environment and no optimize_memory_usage")
            super().__init__(buffer_size, observation_space, action_space, device, n_envs,
                             optimize_memory_usage, handle_timeout_termination)  # fmt: skip
            if mode not in ("state_action", "state"):
                raise ValueError(f"mode must be 'state_action' or 'state', got {mode!r}")
            obs_dim = int(np.prod(observation_space.shape))
            want = obs_dim + (int(np.prod(action_space.shape)) if mode == "state_action" else 0)
            if necsa.dim != want:
                raise ValueError(f"the NECSA core takes vectors of width {necsa.dim}, mode {mode!r} gives {want}")
            self.core, self.mode, self.gamma, self.horizon = necsa, mode, float(gamma), int(horizon)
            self.memory = PatternReturns()
            self.patterns = np.zeros((self.buffer_size, 1), dtype=np.uint64)
            self.has_pattern = np.zeros((self.buffer_size, 1), dtype=bool)
            self._low = np.asarray(action_space.low, np.float64).reshape(-1)
            self._high = np.asarray(action_space.high, np.float64).reshape(-1)
            self._open: dict[str, list] = {"x": [], "r": [], "pos": [], "adds": []}
            self.n_adds = 0
            self.last_batch = np.zeros(0, dtype=np.int64)

        def add(self, obs, next_obs, action, reward, done, infos) -> None:
            pos = self.pos
            super().add(obs, next_obs, action, reward, done, infos)
            self.n_adds += 1
            self.has_pattern[pos, 0] = False  # the slot's previous transition and its key are gone
            x = np.asarray(obs, dtype=np.float64).reshape(-1)
            if self.mode == "state_action":  # SB3 stores Box actions rescaled to [-1, 1]; the core takes the env's
                a = np.asarray(action, dtype=np.float64).reshape(-1)
                x = np.concatenate([x, self._low + 0.5 * (a + 1.0) * (self._high - self._low)])
            for name, v in (("x", x), ("r", float(np.asarray(reward).reshape(-1)[0])), ("pos", pos),
                            ("adds", self.n_adds)):  # fmt: skip
                self._open[name].append(v)
            if bool(np.asarray(done).reshape(-1)[0]):
                self._finish()

        def _finish(self) -> None:
            ep, self._open = self._open, {"x": [], "r": [], "pos": [], "adds": []}
            keys = self.core.keys(np.stack(ep["x"]))
            n = len(keys)
            self.memory.add(keys, memory_returns(np.array(ep["r"]), self.gamma, self.horizon)[:n])
            pos, adds = np.array(ep["pos"][:n], dtype=np.int64), np.array(ep["adds"][:n], dtype=np.int64)
            live = self.n_adds - adds < self.buffer_size  # slots not overwritten since the step was stored
            self.patterns[pos[live], 0] = keys[live]
            self.has_pattern[pos[live], 0] = True

        def _get_samples(self, batch_inds, env=None):
            self.last_batch = np.asarray(batch_inds)
            return super()._get_samples(batch_inds, env=env)

        def memory_values(self) -> tuple[np.ndarray, np.ndarray]:
            """``(hit, Q_mem)`` of the last sampled batch: whether each transition's pattern is in
            memory, and its mean return there (0 where not)."""
            inds = self.last_batch
            found, q = self.memory.lookup(self.patterns[inds, 0])
            hit = self.has_pattern[inds, 0] & found
            return hit, np.where(hit, q, 0.0)

        def checkpoint_extra(self) -> dict[str, np.ndarray]:
            o, dim = self._open, self.core.dim
            return {
                "extra/open_x": np.stack(o["x"]) if o["x"] else np.zeros((0, dim)),
                "extra/open_r": np.array(o["r"], dtype=np.float64),
                "extra/open_pos": np.array(o["pos"], dtype=np.int64),
                "extra/open_adds": np.array(o["adds"], dtype=np.int64),
                "extra/n_adds": np.array([self.n_adds], dtype=np.int64),
                **{f"extra/memory_{k}": v for k, v in self.memory.arrays().items()},
            }

        def restore_extra(self, arrays: dict[str, np.ndarray]) -> None:
            x = np.asarray(arrays["extra/open_x"], dtype=np.float64)
            cols = [arrays[f"extra/open_{k}"] for k in ("r", "pos", "adds")]
            if x.ndim != 2 or x.shape[1] != self.core.dim or any(len(c) != len(x) for c in cols):
                raise ValueError(f"the checkpoint's open episode holds vectors of shape {x.shape} and "
                                 f"{[len(c) for c in cols]} steps; this run's core takes width "
                                 f"{self.core.dim}")  # fmt: skip
            mem = [arrays[f"extra/memory_{k}"] for k in ("keys", "sums", "counts")]
            self.memory = PatternReturns.from_arrays(*mem)
            self._open = {"x": list(x), "r": [float(v) for v in cols[0]], "pos": [int(v) for v in cols[1]],
                          "adds": [int(v) for v in cols[2]]}  # fmt: skip
            self.n_adds = int(arrays["extra/n_adds"][0])

    return PatternReturnReplayBuffer


class PatternCriticHooks:
    """The critic loss ``sum over critics of mean_i[(1 - alpha h_i) (Q_i - y_i)^2 + alpha h_i (Q_i - M_i)^2]``,
    ``h_i`` 1 where the transition's pattern is in memory (``M_i``: its mean return), 0 elsewhere.

    Written as SB3's loss plus ``alpha mean_i[h_i ((Q_i - M_i)^2 - (Q_i - y_i)^2)]``, so that with
    ``alpha = 0`` the loss and its gradient are SB3's bit for bit.
    """

    def __init__(self, alpha: float) -> None:
        self.alpha = float(alpha)
        self.buffer: Any = None  # PatternReturnReplayBuffer (NecsaCriticMethod.attach)
        self._terms: list[tuple[float, float, float]] = []  # per update: hit rate, mean |Q1 - M| on hits, mean M
        # per STATS_BIN env steps: [sampled transitions, hits, sum of |Q1 - M| over the hits]
        self.bins: dict[int, list[float]] = {}

    def critic_target(self, data, target_q):
        return target_q

    def critic_loss(self, data, current_q, target_q):
        import torch
        import torch.nn.functional as F

        hit, q_mem = self.buffer.memory_values()
        h = torch.as_tensor(hit, dtype=target_q.dtype, device=target_q.device).reshape(target_q.shape)
        m = torch.as_tensor(q_mem, dtype=target_q.dtype, device=target_q.device).reshape(target_q.shape)
        loss = sum(F.mse_loss(q, target_q) + self.alpha * (h * ((q - m) ** 2 - (q - target_q) ** 2)).mean()
                   for q in current_q)  # fmt: skip
        n_hit = int(hit.sum())
        gap = float((current_q[0].detach() - m).abs()[h.bool()].sum()) if n_hit else 0.0
        self._terms.append((n_hit / len(hit), gap / n_hit if n_hit else float("nan"),
                            float(q_mem[hit].mean()) if n_hit else float("nan")))  # fmt: skip
        b = self.bins.setdefault(int(self.buffer.n_adds - 1) // STATS_BIN, [0.0, 0.0, 0.0])
        b[0] += len(hit)
        b[1] += n_hit
        b[2] += gap
        return loss

    def record(self, logger) -> None:
        """The sampled transitions' hit rate, the mean ``|Q_1 - Q_mem|`` and ``Q_mem`` over the hits,
        averaged over the updates since the last call."""
        terms, self._terms = np.array(self._terms).reshape(-1, 3), []
        if not len(terms):
            return
        logger.record("train/pattern_hit_rate", float(terms[:, 0].mean()))
        hits = terms[np.isfinite(terms[:, 1])]
        if len(hits):
            logger.record("train/pattern_q_gap", float(hits[:, 1].mean()))
            logger.record("train/pattern_q_mem", float(hits[:, 2].mean()))

    def summary(self) -> dict[str, Any]:
        """Per :data:`STATS_BIN` env steps with updates: the hit rate of the sampled transitions and the
        mean ``|Q_1 - Q_mem|`` over the hits."""
        keys = sorted(self.bins)
        return {
            "bin_steps": STATS_BIN,
            "bins": [(k + 1) * STATS_BIN for k in keys],  # each bin's last env step
            "hit_rate": [self.bins[k][1] / self.bins[k][0] for k in keys],
            "abs_q_gap": [self.bins[k][2] / self.bins[k][1] if self.bins[k][1] else None for k in keys],
        }


class NecsaCriticMethod(Method):
    """NECSA's pattern memory as a critic target on SB3's DDPG or TD3 (see the module docstring)."""

    name: ClassVar[str] = "necsa-critic"

    def __init__(self, config: TrainConfig, env: Any = None) -> None:
        from necsa.experiments.methods.necsa import build_core

        super().__init__(config, env)
        if env is None:
            raise ValueError("--method necsa-critic needs a state-vector task (MuJoCo)")
        self.core = build_core(config, env)
        self.hooks = PatternCriticHooks(config.method_settings.critic_alpha)
        self.buffer: Any = None

    def record(self) -> dict[str, Any]:
        return {"necsa_core": self.core.config.to_dict()}  # the key's settings (its scoring is unused)

    def sb3_buffer(self) -> tuple[type | None, dict[str, Any]]:
        return pattern_buffer_class(), dict(necsa=self.core, mode=self.config.method_settings.mode)

    def learner_hooks(self) -> PatternCriticHooks:
        return self.hooks

    def attach(self, model: Any) -> None:
        self.buffer = model.replay_buffer
        self.hooks.buffer = self.buffer

    def progress(self) -> dict[str, Any]:
        return {"patterns": len(self.buffer.memory) if self.buffer is not None else 0}

    def save(self, directory: Path) -> None:
        bins = {str(k): v for k, v in self.hooks.bins.items()}
        atomic_write(directory / STATS_FILE, json.dumps({"bins": bins}))

    def restore(self, directory: Path) -> None:
        path = directory / STATS_FILE
        if not path.is_file():
            raise ValueError(f"{directory} has no {STATS_FILE}: it is not a checkpoint of a necsa-critic run")
        bins = json.loads(read_text(path))["bins"]
        self.hooks.bins = {int(k): [float(x) for x in v] for k, v in bins.items()}

    def finish(self, run_dir: Path) -> dict[str, Any]:
        return {"patterns": len(self.buffer.memory), "critic_memory": self.hooks.summary()}
