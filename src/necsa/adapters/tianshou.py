"""Tianshou 2.x: replay buffers that revise each finished episode's rewards with a NECSA core.

>>> buffer = NecsaVectorReplayBuffer(100_000, buffer_num=4, necsa=core)  # doctest: +SKIP
>>> collector = Collector(algorithm, train_envs, buffer)  # 4 training envs  # doctest: +SKIP

Four buffers, one per Tianshou buffer class that a collector takes:

- :class:`NecsaVectorReplayBuffer` / :class:`NecsaPrioritizedVectorReplayBuffer`: Tianshou's
  ``VectorReplayBuffer`` / ``PrioritizedVectorReplayBuffer``, one sub-buffer per env of a vector
  collector, all feeding **one** core (the memory is one memory);
- :class:`NecsaTianshouReplayBuffer` / :class:`NecsaPrioritizedReplayBuffer`: the single-env
  ``ReplayBuffer`` / ``PrioritizedReplayBuffer`` (a collector over one env).

The buffer's ``add`` is the hook: Tianshou's collector adds every step, so the buffer sees where
each env's transition went; when a step ends an env's episode (terminated or truncated) the
episode's observations are mapped to vectors by ``feature_fn`` -- one batched call over all the
episodes that end in that ``add`` (``hidden`` mode) -- or taken as they are, flattened (``state``
mode), revised by the core in env order, and the revised rewards are written into the episode's
slots (SPEC section 7, ``episode`` mode). Tianshou computes n-step returns from the buffer's rewards
when it samples, so they see the revised rewards. Raw rewards are kept in ``raw_rew``.

An episode longer than its (sub-)buffer is revised whole, as the SB3 adapter does: the vectors of
its oldest steps are taken just before the buffer overwrites them, the core processes every step,
and the revised rewards go into the slots that still hold the episode. A vector reward of ``k``
components (Tianshou allows one per step) is revised per component, each by a core of its own:
give ``necsa`` a list of ``k`` cores, or one core, which then revises component 0 while copies of
it made at the first ``add`` (settings and memory as they stood then) revise the others
(``buffer.cores``). A reward whose shape differs from the first one's is refused before the
buffer changes.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import numpy as np
from tianshou.data import PrioritizedReplayBuffer, PrioritizedVectorReplayBuffer, ReplayBuffer, VectorReplayBuffer

from necsa.adapters.record import EpisodeRecord
from necsa.core import Necsa

__all__ = [
    "NecsaTianshouMixin",
    "NecsaTianshouReplayBuffer",
    "NecsaPrioritizedReplayBuffer",
    "NecsaVectorReplayBuffer",
    "NecsaPrioritizedVectorReplayBuffer",
]


class _OpenEpisode:
    """One env's open episode: global slot of each step, raw rewards (``(k,)`` each), and the vectors
    of its first steps (taken early only where the buffer was about to overwrite them)."""

    __slots__ = ("ptrs", "rews", "x")

    def __init__(self) -> None:
        self.ptrs: list[int] = []
        self.rews: list[np.ndarray] = []
        self.x: list[np.ndarray] = []  # chunks of vectors, in step order

    @property
    def done_x(self) -> int:
        return sum(len(c) for c in self.x)


class NecsaTianshouMixin:
    """NECSA for a Tianshou ``ReplayBuffer`` subclass or buffer manager (see the module docstring).

    :param necsa: the core, shared by every env of the buffer; for a vector reward, a list of
        cores, one per component (or one core, copied for the other components at the first add).
    :param feature_fn: maps a batch of stored observations to the vectors the core abstracts
        (``hidden`` mode, e.g. :class:`necsa.adapters.features.HiddenFeatures`); ``None`` uses the
        flattened observations (``state`` mode).
    Other parameters are those of the Tianshou buffer class.
    """

    def __init__(self, size: int, *args, necsa: Necsa | Sequence[Necsa], feature_fn: Callable | None = None,
                 **kwargs) -> None:  # fmt: skip
        cores = [necsa] if isinstance(necsa, Necsa) else list(necsa) if isinstance(necsa, list | tuple) else None
        if not cores or not all(isinstance(c, Necsa) for c in cores):
            raise TypeError(f"necsa must be a necsa.Necsa core or a list of them, got {necsa!r:.80}")
        if len({c.dim for c in cores}) > 1:
            raise ValueError(f"the cores take vectors of different widths {[c.dim for c in cores]}: give them one")
        super().__init__(size, *args, **kwargs)
        self.cores = cores
        self.feature_fn = feature_fn
        self._components: int | None = None if len(cores) == 1 else len(cores)  # fixed at the first add
        self.raw_rew = np.zeros(self.maxsize, dtype=np.float64)
        self._open = [_OpenEpisode() for _ in range(self.n_envs)]
        self.finished: list[EpisodeRecord] = []
        self.n_adds = 0  # transitions added so far (over all envs)

    @property
    def necsa(self) -> Necsa:
        """The core (of reward component 0)."""
        return self.cores[0]

    # ------------------------------------------------------------------ layout
    @property
    def n_envs(self) -> int:
        """Sub-buffers (envs): ``buffer_num`` of a buffer manager, 1 otherwise."""
        return int(getattr(self, "buffer_num", 1))

    def _sub_size(self, env: int) -> int:
        return int(self.buffers[env].maxsize) if hasattr(self, "buffer_num") else int(self.maxsize)

    # ------------------------------------------------------------------ Tianshou hooks
    def add(self, batch, buffer_ids=None):
        envs = self._envs_of(buffer_ids)
        rew = self._rewards(batch, buffer_ids, len(envs))
        done = np.logical_or(np.asarray(batch.terminated), np.asarray(batch.truncated)).reshape(-1)
        if self.maxsize == 0:  # nothing is stored, so nothing can be revised
            return super().add(batch, buffer_ids)
        if self.feature_fn is None:  # state mode: the observations' width is checked before they are stored
            width = int(np.prod(np.shape(batch.obs)[1 if self._stacked(buffer_ids) else 0 :]))
            if width != self.necsa.dim:
                raise ValueError(
                    f"state mode takes the flattened observations of width {width}, but the NECSA core takes "
                    f"{self.necsa.dim}: give a core of that width, or a feature_fn"
                )
        # the vectors of open-episode steps that this add would overwrite are taken first
        self._take_vectors([e for e in envs if self._overwrites_own_step(e)])
        out = super().add(batch, buffer_ids)
        ptrs = np.asarray(out[0]).reshape(-1)
        for k, e in enumerate(envs):
            p = int(ptrs[k])
            self.raw_rew[p] = rew[k] if rew.shape[1] > 1 else rew[k, 0]
            self._open[e].ptrs.append(p)
            self._open[e].rews.append(rew[k])
        self.n_adds += len(envs)
        ended = sorted(e for k, e in enumerate(envs) if done[k])
        if ended:
            self._finish(ended)
        return out

    def update(self, buffer):
        """Tianshou's ``update`` (copy another buffer's data in); the raw rewards come along (the
        source's ``raw_rew`` if it has one), and the open episodes are dropped (their slots moved)."""
        stack_num, buffer.stack_num = buffer.stack_num, 1
        from_indices = buffer.sample_indices(0) if len(buffer) else np.array([], int)
        buffer.stack_num = stack_num
        to = super().update(buffer)
        if len(to):
            src = buffer.raw_rew if "raw_rew" in buffer.__dict__ else np.asarray(buffer.rew, dtype=np.float64)
            self._set_components(1 if src.ndim == 1 else src.shape[1])
            self.raw_rew[to] = src[from_indices]
        self.drop_open_episode()
        return to

    def reset(self, keep_statistics: bool = False) -> None:
        super().reset(keep_statistics=keep_statistics)
        if "_open" in self.__dict__:  # Tianshou's own constructors may reset before ours has run
            self.raw_rew[:] = 0.0
            self.drop_open_episode()

    # ------------------------------------------------------------------ NECSA
    def _envs_of(self, buffer_ids) -> list[int]:
        if hasattr(self, "buffer_num"):
            ids = np.arange(self.buffer_num) if buffer_ids is None else np.asarray(buffer_ids).reshape(-1)
            return [int(i) for i in ids]
        return [0]

    def _stacked(self, buffer_ids) -> bool:
        """Whether an added batch holds one row per transition (a manager, or ``buffer_ids`` given)."""
        return hasattr(self, "buffer_num") or buffer_ids is not None

    def _rewards(self, batch, buffer_ids, n: int) -> np.ndarray:
        """The batch's rewards as ``(n, k)``, checked against the buffer's reward shape before it changes."""
        rew = np.asarray(batch.rew, dtype=np.float64)
        shape = rew.shape[1:] if self._stacked(buffer_ids) else rew.shape
        if len(shape) > 1:
            raise ValueError(f"NECSA revises a scalar reward or a vector of rewards per step, got shape {shape}")
        k = int(shape[0]) if shape else 1
        self._set_components(k, shape)
        return rew.reshape(n, k)

    def _set_components(self, k: int, shape: tuple = ()) -> None:
        if self._components is None:  # the first add fixes the reward's shape
            if k > 1:  # one core per component: copies of the one given, as it stands now
                self.cores += [copy.deepcopy(self.cores[0]) for _ in range(k - 1)]
                self.raw_rew = np.zeros((self.maxsize, k), dtype=np.float64)
            self._components = k
        elif k != self._components:
            want = f"rewards of {self._components} components" if self._components > 1 else "scalar rewards"
            raise ValueError(
                f"this buffer takes {want} ({len(self.cores)} core{'s' if len(self.cores) > 1 else ''}), "
                f"this step's reward has shape {shape or (k,)}"
            )
        if k > 1 and self.raw_rew.ndim == 1:  # cores given per component: the raw rewards' array follows
            self.raw_rew = np.zeros((self.maxsize, k), dtype=np.float64)

    def _overwrites_own_step(self, env: int) -> bool:
        """Whether the next add to ``env`` overwrites a step of its open episode whose vector is not taken."""
        ep = self._open[env]
        return len(ep.ptrs) - ep.done_x >= self._sub_size(env)

    def _take_vectors(self, envs: list[int]) -> None:
        """The vectors of every open-episode step of ``envs`` not taken yet, in one ``feature_fn`` call."""
        spans = [(e, self._open[e].done_x, len(self._open[e].ptrs)) for e in envs]
        spans = [(e, a, b) for e, a, b in spans if b > a]
        if not spans:
            return
        ptrs = np.concatenate([np.asarray(self._open[e].ptrs[a:b], dtype=np.int64) for e, a, b in spans])
        x = self._vectors(ptrs)
        i = 0
        for e, a, b in spans:
            self._open[e].x.append(x[i : i + b - a])
            i += b - a

    def _vectors(self, ptrs: np.ndarray) -> np.ndarray:
        obs = self.obs[ptrs]
        if self.feature_fn is None:
            x = np.asarray(obs, dtype=np.float64).reshape(len(ptrs), -1)
        else:
            x = np.asarray(self.feature_fn(obs), dtype=np.float64)
        if x.shape != (len(ptrs), self.necsa.dim):
            how = "feature_fn gives" if self.feature_fn is not None else "the flattened observations have"
            raise ValueError(f"{how} shape {x.shape}, but the NECSA core takes ({len(ptrs)}, {self.necsa.dim})")
        return x

    def _finish(self, envs: list[int]) -> None:
        self._take_vectors(envs)  # every finished episode's remaining vectors in one batch
        for e in envs:
            ep = self._open[e]
            self._open[e] = _OpenEpisode()
            x = np.concatenate(ep.x)
            rews = np.stack(ep.rews)  # (T, k)
            keep = min(len(ep.ptrs), self._sub_size(e))  # the slots that still hold the episode
            slots = np.asarray(ep.ptrs[-keep:])
            for j, core in enumerate(self.cores):
                rev = core.process(x, rews[:, j])
                if rews.shape[1] == 1:
                    self.rew[slots] = rev.revised[-keep:]
                else:
                    self.rew[slots, j] = rev.revised[-keep:]
                self.finished.append(EpisodeRecord.of(rev, core, env=e, added=self.n_adds))

    def drop_open_episode(self) -> None:
        """Forget every env's open episode (a resumed run restarts its envs); their slots keep raw rewards."""
        self._open = [_OpenEpisode() for _ in range(self.n_envs)]

    def checkpoint_extra(self) -> dict[str, np.ndarray]:
        """What a checkpoint needs beyond Tianshou's own buffer state: the raw rewards and the add count
        (the same protocol as the SB3 buffers': ``extra/`` arrays saved beside the buffer)."""
        return {"extra/raw_rew": self.raw_rew, "extra/n_adds": np.array([self.n_adds], np.int64)}

    def restore_extra(self, arrays: dict[str, np.ndarray]) -> None:
        """Undo :meth:`checkpoint_extra`; the open episodes are dropped (a resumed run restarts its envs)."""
        raw = np.asarray(arrays["extra/raw_rew"])
        if raw.shape[0] != self.maxsize or raw.ndim > 2:
            raise ValueError(f"the checkpoint holds raw rewards of shape {raw.shape}, this buffer has "
                             f"{self.maxsize} slots")  # fmt: skip
        self._set_components(1 if raw.ndim == 1 else raw.shape[1], raw.shape[1:])
        self.raw_rew[:] = raw
        self.n_adds = int(arrays["extra/n_adds"][0])
        self.drop_open_episode()

    def pop_finished(self) -> list[EpisodeRecord]:
        """The episodes finished since the last call (for logging): one record per episode and reward
        component, components in order."""
        out, self.finished = self.finished, []
        return out


class NecsaTianshouReplayBuffer(NecsaTianshouMixin, ReplayBuffer):
    """Tianshou's ``ReplayBuffer`` with NECSA episode revision (a collector over one env)."""


class NecsaPrioritizedReplayBuffer(NecsaTianshouMixin, PrioritizedReplayBuffer):
    """Tianshou's ``PrioritizedReplayBuffer`` (Rainbow) with NECSA episode revision (one env)."""


class NecsaVectorReplayBuffer(NecsaTianshouMixin, VectorReplayBuffer):
    """Tianshou's ``VectorReplayBuffer`` (``total_size``, ``buffer_num``) with NECSA episode revision:
    one sub-buffer per env of a vector collector, one core for all."""


class NecsaPrioritizedVectorReplayBuffer(NecsaTianshouMixin, PrioritizedVectorReplayBuffer):
    """Tianshou's ``PrioritizedVectorReplayBuffer`` (``total_size``, ``buffer_num``, ``alpha``,
    ``beta``) with NECSA episode revision: one sub-buffer per env, one core for all."""
