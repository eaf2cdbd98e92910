"""Tianshou 2.x: replay buffers that revise each finished episode's rewards with a NECSA core.

>>> buffer = NecsaPrioritizedReplayBuffer(100_000, alpha=0.5, beta=0.4, ignore_obs_next=True,  # doctest: +SKIP
...                                       necsa=core, feature_fn=HiddenFeatures(trunk, 3136))
>>> collector = Collector(algorithm, train_envs, buffer)  # doctest: +SKIP

The buffer's ``add`` is the hook: Tianshou's collector adds every step, so the buffer sees where
each transition of the open episode went; when a step ends the episode (terminated or truncated)
the episode's observations are mapped to vectors by ``feature_fn`` in one batched call (``hidden``
mode) -- or taken as they are (``state`` mode) -- revised by the core, and the revised rewards are
written into the episode's slots (SPEC section 7, ``episode`` mode). Tianshou computes n-step
returns from the buffer's rewards when it samples, so they see the revised rewards. Raw rewards are
kept in ``raw_rew``. One environment per buffer (a collector over one env).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tianshou.data import PrioritizedReplayBuffer, ReplayBuffer

from necsa.adapters.record import EpisodeRecord
from necsa.core import Necsa

__all__ = ["NecsaTianshouMixin", "NecsaTianshouReplayBuffer", "NecsaPrioritizedReplayBuffer"]


class NecsaTianshouMixin:
    """NECSA for a Tianshou ``ReplayBuffer`` subclass (see the module docstring).

    :param necsa: the core.
    :param feature_fn: maps a batch of stored observations to the vectors the core abstracts
        (``hidden`` mode); ``None`` uses the flattened observations (``state`` mode).
    """

    def __init__(self, size: int, *args, necsa: Necsa, feature_fn: Callable | None = None, **kwargs) -> None:
        super().__init__(size, *args, **kwargs)
        self.necsa = necsa
        self.feature_fn = feature_fn
        self.raw_rew = np.zeros(size, dtype=np.float64)
        self._ep_ptrs: list[int] = []
        self._ep_rews: list[float] = []
        self.finished: list[EpisodeRecord] = []
        self.n_adds = 0

    def add(self, batch, buffer_ids=None):
        out = super().add(batch, buffer_ids)
        ptrs = np.asarray(out[0]).reshape(-1)
        if ptrs.shape[0] != 1:
            raise ValueError("a NECSA Tianshou buffer takes one env: use one collector env per buffer")
        p = int(ptrs[0])
        r = float(np.asarray(batch.rew).reshape(-1)[0])
        done = bool(np.asarray(batch.terminated).reshape(-1)[0] or np.asarray(batch.truncated).reshape(-1)[0])
        self.n_adds += 1
        self.raw_rew[p] = r
        self._ep_ptrs.append(p)
        self._ep_rews.append(r)
        if done:
            self._finish()
        return out

    def _finish(self) -> None:
        ptrs, rews = np.asarray(self._ep_ptrs), np.asarray(self._ep_rews)
        self._ep_ptrs, self._ep_rews = [], []
        if ptrs.shape[0] > self.maxsize:
            raise ValueError(f"an episode of {ptrs.shape[0]} steps does not fit the buffer ({self.maxsize})")
        obs = self.obs[ptrs]
        x = obs.reshape(len(ptrs), -1) if self.feature_fn is None else self.feature_fn(obs)
        rev = self.necsa.process(np.asarray(x, dtype=np.float64), rews)
        self.rew[ptrs] = rev.revised
        self.finished.append(EpisodeRecord.of(rev, self.necsa, env=0, added=self.n_adds))

    def drop_open_episode(self) -> None:
        """Forget the open episode (a resumed run restarts its env); its slots keep raw rewards."""
        self._ep_ptrs, self._ep_rews = [], []

    def checkpoint_extra(self) -> dict[str, np.ndarray]:
        """What a checkpoint needs beyond Tianshou's own buffer state: the raw rewards and the add count
        (the same protocol as the SB3 buffers': ``extra/`` arrays saved beside the buffer)."""
        return {"extra/raw_rew": self.raw_rew, "extra/n_adds": np.array([self.n_adds], np.int64)}

    def restore_extra(self, arrays: dict[str, np.ndarray]) -> None:
        """Undo :meth:`checkpoint_extra`; the open episode is dropped (a resumed run restarts its env)."""
        self.raw_rew[:] = arrays["extra/raw_rew"]
        self.n_adds = int(arrays["extra/n_adds"][0])
        self.drop_open_episode()

    def pop_finished(self) -> list[EpisodeRecord]:
        """The episodes finished since the last call (for logging)."""
        out, self.finished = self.finished, []
        return out


class NecsaTianshouReplayBuffer(NecsaTianshouMixin, ReplayBuffer):
    """Tianshou's ``ReplayBuffer`` with NECSA episode revision."""


class NecsaPrioritizedReplayBuffer(NecsaTianshouMixin, PrioritizedReplayBuffer):
    """Tianshou's ``PrioritizedReplayBuffer`` (Rainbow) with NECSA episode revision."""
