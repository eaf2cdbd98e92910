"""Streaming: feed the steps of several environments as they happen, get each finished episode back.

The per-step work is only copying ``x`` and ``r`` into each environment's growing arrays; the
abstraction, keys, revision and memory update run once per finished episode, batched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from necsa.core.values import LIMIT, Revision, as_floats, check_finite

__all__ = ["EpisodeStream", "FinishedEpisode"]


class _Core(Protocol):
    """What a stream uses of its :class:`~necsa.core.necsa.Necsa` (named here so that this module
    does not import the one that builds streams)."""

    dim: int
    _guard: object

    def process(self, x: np.ndarray, rewards: np.ndarray) -> Revision: ...


@dataclass(frozen=True)
class FinishedEpisode:
    """An episode closed by :meth:`EpisodeStream.step` or :meth:`EpisodeStream.close`."""

    env: int
    revision: Revision

    @property
    def revised(self) -> np.ndarray:
        return self.revision.revised


class _Episode:
    __slots__ = ("x", "r", "t")

    def __init__(self, dim: int, capacity: int = 1024) -> None:
        self.x = np.empty((capacity, dim))
        self.r = np.empty(capacity)
        self.t = 0

    def append(self, x: np.ndarray, r: float) -> None:
        if self.t == self.r.shape[0]:
            self.x = np.concatenate([self.x, np.empty_like(self.x)])
            self.r = np.concatenate([self.r, np.empty_like(self.r)])
        self.x[self.t] = x
        self.r[self.t] = r
        self.t += 1


class EpisodeStream:
    """Collects the steps of ``n_envs`` environments and processes each episode when it ends.

    >>> from necsa import Necsa
    >>> core = Necsa(low=[-1.0], high=[1.0], grid=4, order=1)
    >>> s = core.stream(n_envs=2)
    >>> out = s.step(np.zeros((2, 1)), np.ones(2), np.array([False, True]))
    >>> [(e.env, e.revised.tolist()) for e in out]
    [(1, [1.0])]

    Episodes that end in the same call are processed in the order of their env index, each with
    the memory as the previous one left it, exactly as calling :meth:`Necsa.process_episode` in
    that order would.
    """

    def __init__(self, core: _Core, n_envs: int) -> None:
        if int(n_envs) != n_envs or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        self.core = core
        self.n_envs = int(n_envs)
        self._episodes = [_Episode(core.dim) for _ in range(self.n_envs)]

    def lengths(self) -> np.ndarray:
        """Steps collected so far in each env's open episode."""
        return np.array([e.t for e in self._episodes])

    def step(self, x, rewards, dones) -> list[FinishedEpisode]:
        """Record one step of every env; close the episodes where ``dones`` is true.

        :param x: vectors of this step, shape ``(n_envs, D)``.
        :param rewards: raw rewards of this step, shape ``(n_envs,)``.
        :param dones: termination *or* truncation, shape ``(n_envs,)``: both end a NECSA episode.
        """
        with self.core._guard:  # a core and its streams are single-threaded (Necsa's docstring)
            return self._step(x, rewards, dones)

    def _step(self, x, rewards, dones) -> list[FinishedEpisode]:
        x = as_floats("x", x)
        r = as_floats("rewards", rewards)
        try:
            d = np.asarray(dones).astype(bool)
        except (TypeError, ValueError) as e:
            raise ValueError(f"dones must be an array of booleans: {e}") from None
        n, dim = self.n_envs, self.core.dim
        if x.shape != (n, dim):
            raise ValueError(f"x must have shape ({n}, {dim}) (one row per env), got {x.shape}")
        if r.shape != (n,) or d.shape != (n,):
            raise ValueError(f"rewards and dones must have shape ({n},), got {r.shape} and {d.shape}")
        # the step is atomic: every env's data is checked before any episode changes or is processed
        for i in range(n):
            try:
                check_finite("x", x[i : i + 1])
                check_finite("rewards", r[i : i + 1])
            except ValueError as e:
                raise ValueError(f"env {i}: {str(e).replace('at step 0, ', 'at ').replace(' at step 0', '')}") from None
        for i in np.flatnonzero(d):
            ep = self._episodes[i]
            g = math.fsum([*ep.r[: ep.t].tolist(), float(r[i])])
            if abs(g) > LIMIT:
                raise ValueError(f"env {i}: the rewards sum to {g:g}, beyond +-{LIMIT:g}: scale the rewards down")
        for i, ep in enumerate(self._episodes):
            ep.append(x[i], r[i])
        return [self.close(int(i)) for i in np.flatnonzero(d)]

    def close(self, env: int) -> FinishedEpisode:
        """End env ``env``'s open episode now, process it, and start a new one."""
        with self.core._guard:
            return self._close(env)

    def _close(self, env: int) -> FinishedEpisode:
        ep = self._episodes[env]
        if ep.t == 0:
            raise ValueError(f"env {env} has no steps in its open episode: nothing to close")
        try:
            rev = self.core.process(ep.x[: ep.t], ep.r[: ep.t])
        except ValueError as e:
            ep.t = 0
            raise ValueError(f"env {env}: {e}") from None
        ep.t = 0
        return FinishedEpisode(env, rev)
