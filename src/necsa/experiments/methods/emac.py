"""EMAC (Kuznetsov & Filchenkov, IJCAI 2021) as its authors' code runs it (schatty/EMAC, HEAD 4efeed7).

Read from their ``models/EMAC.py``, ``models/mem.py`` and ``models/utils.py`` (file:line readings in
``docs/research/emac_gem.md``, section 1):

- **Base**: DDPG (one 256-256 critic and actor, actor updated every step, tau 0.005, Adam lr 1e-3,
  batch 256, exploration N(0, 0.1 max_action), gamma 0.99): ``--method emac`` runs on ``--algo
  ddpg`` by default. ``--algo td3`` is this project's port (the memory term on each twin critic,
  TD3's lr 3e-4), labelled ``EMAC-TD3 (port)``: the authors never ran it.
- **Memory**: key ``W^T [s; a]`` with ``W`` of shape ``(ds + da, 4)``, entries N(0, 1), drawn once per
  seed; value ``G``, the discounted return from that step to the episode's end (gamma 0.99, at most
  1000 terms, not bootstrapped); one entry per visited (s, a), written when its episode ends, never
  updated. Here the memory is the replay buffer's entries (``EmacReplayBuffer``, from
  :func:`emac_buffer_class`): like theirs, a transition reaches the buffer and the memory together,
  at its episode's end, so every sampled transition is in the memory; their capacity is the run's
  steps and nothing is evicted, as here while ``buffer_size`` >= ``steps`` (the default 1M).
- **Lookup**: the ``k`` nearest keys by L2 (exact, a k-d tree: ``scipy.spatial.cKDTree``, rebuilt
  when an episode is written), softmin weights ``w_j = exp(-d_j) / sum_l exp(-d_l)``,
  ``Q_mem = sum_j w_j G_j``. The sampled transition's own key is in the memory (distance 0), so
  ``Q_mem`` is mostly its own return: the term works as a Monte-Carlo regulariser.
- **Critic loss**: ``(1 - alpha) MSE(Q, y_TD) + alpha MSE(Q, Q_mem)`` (:class:`EmacHooks`).
- **Prioritised replay** (``emac_beta`` > 0): ``p_i`` proportional to ``(G_i + |min G|)^beta`` when
  the smallest return is negative, else ``G_i^beta``, recomputed as each episode is written, no
  importance weights; it switches on once the learner's gradient-step counter reaches the start
  steps (about twice the start steps in env steps), as their counter does.
- **Per task** (their scripts, :data:`EMAC_TASKS`): alpha, k, beta and the random start steps of the
  published curves (3000 on Hopper and Walker2d, 1000 elsewhere).

One choice differs from their code by default and is a setting: their buffer marks the time-limit
step terminal, so TD targets are not bootstrapped there; ``necsa`` keeps SB3's handling (bootstrap
at a truncation) unless ``--timeout-terminal`` is given. Their keys were float16 on the GPU (float32
when the curves were made); here they are float64.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from necsa.experiments.methods.base import BufferMemoryMethod
from necsa.experiments.settings import Settings

if TYPE_CHECKING:
    from necsa.experiments.config import TrainConfig

__all__ = ["EMAC_TASKS", "EmacHooks", "EmacMethod", "EmacSettings", "emac_buffer_class", "memory_returns"]

MC_GAMMA = 0.99  # their returns' discount, fixed in their buffer (not --gamma)
MC_HORIZON = 1000  # the most terms a return sums (their max episode length)

# task -> (alpha, k, beta, random start steps): their scripts/<Task>/train_EMAC.sh and the start steps of
# the published curves (research note 1.5); other tasks get their defaults (0.1, 2, no prioritisation, 1000)
EMAC_TASKS: dict[str, tuple[float, int, float, int]] = {
    "Hopper": (0.05, 2, 0.1, 3000),
    "Walker2d": (0.1, 2, 0.5, 3000),
    "Swimmer": (0.15, 1, 0.1, 1000),
    "InvertedPendulum": (0.1, 2, 0.5, 1000),
}
EMAC_DEFAULT = (0.1, 2, 0.0, 1000)


@dataclass
class EmacSettings(Settings):
    """EMAC's settings (Kuznetsov & Filchenkov 2021); a field left at ``None`` is the authors' value for
    the task (their ``scripts/<Task>/train_EMAC.sh``), which also sets their start steps and, on their
    DDPG, its optimiser (lr 1e-3; the TD3 port keeps TD3's lr)."""

    emac_alpha: float | None = None
    """EMAC: weight of the memory term in the critic loss (the authors' per task; 0.1)"""
    emac_k: int | None = None
    """EMAC: nearest neighbours a lookup averages (2; Swimmer 1)"""
    emac_beta: float | None = None
    """EMAC: prioritised replay's exponent, 0: uniform (Hopper 0.1, Walker2d 0.5; else 0)"""
    emac_key_dim: int = 4
    """EMAC: dimensions of the random projection of [s; a] (4)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        alpha, k, beta, starts = EMAC_TASKS.get(env.split("/")[-1].split("-")[0], EMAC_DEFAULT)
        out: dict[str, Any] = dict(emac_alpha=alpha, emac_k=k, emac_beta=beta, learning_starts=starts, batch_size=256)
        if algo == "ddpg":
            out["learning_rate"] = 1e-3  # PyTorch's Adam default: their EMAC passes no lr
        return out

    def check(self, config: Any) -> None:
        if self.emac_alpha is not None and not 0 <= self.emac_alpha <= 1:
            raise ValueError(f"--emac-alpha must be in [0, 1], got {self.emac_alpha}")
        if self.emac_beta is not None and not self.emac_beta >= 0:
            raise ValueError(f"--emac-beta must be >= 0, got {self.emac_beta}")
        if (self.emac_k is not None and self.emac_k < 1) or self.emac_key_dim < 1:
            raise ValueError(f"--emac-k and --emac-key-dim must be >= 1, got {self.emac_k}, {self.emac_key_dim}")


def memory_returns(rewards: np.ndarray, gamma: float = MC_GAMMA, horizon: int = MC_HORIZON) -> np.ndarray:
    """``G_i = sum_{j < min(T - i, horizon)} gamma^j r_{i+j}`` for every step of one episode (their buffer's)."""
    r = np.asarray(rewards, dtype=np.float64)
    g = np.zeros(len(r))
    # reverse recursion with the horizon cut: G_i = r_i + gamma G_{i+1} - gamma^horizon r_{i+horizon}
    acc = 0.0
    cut = gamma**horizon
    for i in range(len(r) - 1, -1, -1):
        acc = r[i] + gamma * acc
        if i + horizon < len(r):
            acc -= cut * r[i + horizon]
        g[i] = acc
    return g


@functools.cache
def emac_buffer_class() -> type:
    """``EmacReplayBuffer``, built on first use (it subclasses SB3's buffer: this module is imported
    without SB3 when a report resolves an EMAC run's settings)."""
    from necsa.experiments.backbones.learners import WholeEpisodeReplayBuffer

    class EmacReplayBuffer(WholeEpisodeReplayBuffer):
        """Whole episodes, each entry with its memory key and return (their ``EpisodicReplayBuffer``).

        An episode is written at its end: transitions, keys ``W^T [s; a]`` and returns together.
        :meth:`memory_values` is the kNN lookup of the last sampled batch; :meth:`sample` draws by
        the return priorities once the learner's gradient steps (``updates()``) reach ``prioritize_after``.
        """

        checkpoint_fields = ("keys", "returns")

        def __init__(self, buffer_size, observation_space, action_space, device="auto", n_envs=1,
                     optimize_memory_usage=False, handle_timeout_termination=True, *, projection: np.ndarray,
                     beta: float = 0.0, prioritize_after: int = 0) -> None:  # fmt: skip
            super().__init__(buffer_size, observation_space, action_space, device, n_envs,
                             optimize_memory_usage, handle_timeout_termination)  # fmt: skip
            self.projection = np.asarray(projection, dtype=np.float64)
            self.keys = np.zeros((self.buffer_size, self.projection.shape[1]))
            self.returns = np.zeros(self.buffer_size)
            self.beta, self.prioritize_after = float(beta), int(prioritize_after)
            self.updates = lambda: 0  # the learner's gradient steps (EmacMethod.attach)
            self._tree = None
            self._cdf: np.ndarray | None = None

        def write_episode(self, steps) -> None:
            """The transitions, their keys and returns, then the tree and the priorities."""
            x = np.stack([np.concatenate([np.asarray(s[0], np.float64).reshape(-1),
                                          np.asarray(s[2], np.float64).reshape(-1)]) for s in steps])  # fmt: skip
            keys, g = x @ self.projection, memory_returns(self.rewards_of(steps))
            for step, key, ret in zip(steps, keys, g, strict=True):
                self.keys[self.pos], self.returns[self.pos] = key, ret
                self.store(step)
            self._index()

        def _index(self) -> None:
            from scipy.spatial import cKDTree

            n = self.size
            self._tree = cKDTree(self.keys[:n], balanced_tree=False, compact_nodes=False) if n else None
            self._cdf = None
            if self.beta > 0 and n:
                g = self.returns[:n]
                low = float(g.min())
                base = g + abs(low) if low < 0 else g
                with np.errstate(over="ignore"):
                    p = base**self.beta  # theirs
                total = float(p.sum())
                if not np.isfinite(total) and float(base.max()) > 0:
                    # past float range (a large beta: this made sampling uniform without a word), the same
                    # distribution as exp(beta (log base - log max))
                    with np.errstate(divide="ignore"):
                        p = np.exp(self.beta * (np.log(base) - np.log(float(base.max()))))
                    total = float(p.sum())
                self._cdf = np.cumsum(p) / total if total > 0 else None

        def sample(self, batch_size: int, env=None):
            if self.size == 0:
                raise ValueError(
                    "EMAC's buffer holds finished episodes only and none has ended yet: raise --learning-starts"
                )
            if self._cdf is not None and self.updates() >= self.prioritize_after:
                u = np.random.random(batch_size)  # noqa: NPY002 (SB3's buffers draw from the global RNG)
                inds = np.minimum(np.searchsorted(self._cdf, u, side="right"), self.size - 1)
                return self._get_samples(inds, env=env)
            return super().sample(batch_size, env=env)

        def memory_values(self, k: int, batch_inds: np.ndarray | None = None) -> np.ndarray:
            """``Q_mem`` of the entries ``batch_inds`` (default: the last sampled batch), shape ``(B,)``."""
            inds = self.last_batch if batch_inds is None else np.asarray(batch_inds)
            k = min(k, self.size)
            d, j = self._tree.query(self.keys[inds], k=k)
            d, j = d.reshape(len(inds), k), j.reshape(len(inds), k)
            w = np.exp(-(d - d.min(axis=1, keepdims=True)))  # softmin, shifted: the same weights, no underflow
            return (w * self.returns[j]).sum(axis=1) / w.sum(axis=1)

        def restore_extra(self, arrays: dict[str, np.ndarray]) -> None:
            super().restore_extra(arrays)
            self._index()

    return EmacReplayBuffer


class EmacHooks:
    """The critic loss ``sum over critics of (1 - alpha) MSE(Q, y_TD) + alpha MSE(Q, Q_mem)``."""

    def __init__(self, alpha: float, k: int) -> None:
        self.alpha, self.k = float(alpha), int(k)
        self.buffer = None  # EmacReplayBuffer (EmacMethod.attach)
        self._terms: list[tuple[float, float, float]] = []  # per update: TD term, memory term, mean Q_mem

    def critic_target(self, data, target_q):
        return target_q

    def critic_loss(self, data, current_q, target_q):
        import torch
        import torch.nn.functional as F

        q_mem = torch.as_tensor(self.buffer.memory_values(self.k), dtype=target_q.dtype, device=target_q.device)
        q_mem = q_mem.reshape(target_q.shape)
        a = self.alpha
        td = [F.mse_loss(q, target_q) for q in current_q]
        mem = [F.mse_loss(q, q_mem) for q in current_q]
        self._terms.append((sum(t.item() for t in td), sum(m.item() for m in mem), q_mem.mean().item()))
        return sum((1 - a) * t + a * m for t, m in zip(td, mem, strict=True))

    def record(self, logger) -> None:
        """The two terms of the loss, unweighted (``critic_loss = (1 - alpha) td + alpha memory``), and
        the mean ``Q_mem``, averaged over the updates since the last call."""
        if self._terms:
            td, mem, q_mem = np.mean(self._terms, axis=0)
            logger.record("train/emac_td_loss", td)
            logger.record("train/emac_memory_loss", mem)
            logger.record("train/emac_q_mem", q_mem)
        self._terms = []


class EmacMethod(BufferMemoryMethod):
    """EMAC's memory and loss on SB3's DDPG (the authors') or TD3 (our port); see the module docstring."""

    name: ClassVar[str] = "emac"

    def __init__(self, config: TrainConfig, env: Any = None) -> None:
        super().__init__(config, env)
        s = config.method_settings
        dim = int(np.prod(env.observation_space.shape)) + int(np.prod(env.action_space.shape))
        self.projection = np.random.default_rng(config.seed).standard_normal((dim, s.emac_key_dim))
        self.hooks = EmacHooks(s.emac_alpha, s.emac_k)

    def sb3_buffer(self) -> tuple[type | None, dict[str, Any]]:
        c = self.config
        return emac_buffer_class(), dict(projection=self.projection, beta=c.method_settings.emac_beta,
                                         prioritize_after=c.backbone_settings.learning_starts)  # fmt: skip

    def learner_hooks(self) -> EmacHooks:
        return self.hooks

    def attach(self, model: Any) -> None:
        super().attach(model)
        self.buffer.updates = lambda: model._n_updates
        self.hooks.buffer = self.buffer
