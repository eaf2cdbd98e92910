"""The episodic memory C: per pattern the sum of returns and the count (SPEC section 5).

Storage is two sorted runs of ``(key, return sum, count)``: a large main run and a small recent run
that takes the new patterns of each episode. When the recent run grows past about
``32 * sqrt(len(main))`` entries it is merged into the main run. Lookups are binary searches
(``numpy.searchsorted``) in both runs; every operation is vectorised over the keys of an episode
or a batch. At 24 bytes per pattern, a million patterns take about 24 MB.

Scores are computed at lookup time from the current ``G_min`` / ``G_max`` (SPEC section 5,
"ours"), so they are never stale; the mean score ``c_bar`` is kept in O(1) per updated pattern
through the running sum of the pattern averages ``A_p``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["EpisodicMemory", "MemoryState"]

_MIN_RECENT = 4096


@dataclass(frozen=True)
class MemoryState:
    """A plain-array snapshot of the memory in storage order (what ``Necsa.save`` writes).

    ``keys[:main_size]`` and ``keys[main_size:]`` are the two sorted runs; ``sum_of_averages`` is
    the running ``sum_p A_p`` behind the mean score, kept so that a restored memory continues
    bit for bit like the original.
    """

    keys: np.ndarray  # uint64; each run strictly increasing
    sums: np.ndarray  # float64, E_p
    counts: np.ndarray  # int64, eta_p >= 1
    main_size: int
    sum_of_averages: float
    g_min: float
    g_max: float
    n_episodes: int


class _Run:
    """One sorted run of patterns."""

    __slots__ = ("keys", "sums", "counts")

    def __init__(self, keys=None, sums=None, counts=None) -> None:
        self.keys = np.empty(0, np.uint64) if keys is None else keys
        self.sums = np.empty(0, np.float64) if sums is None else sums
        self.counts = np.empty(0, np.int64) if counts is None else counts

    def __len__(self) -> int:
        return self.keys.shape[0]

    def find(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions of ``q`` in this run (clipped) and whether each key is present."""
        n = self.keys.shape[0]
        if n == 0:
            return np.zeros(q.shape[0], np.intp), np.zeros(q.shape[0], bool)
        pos = np.searchsorted(self.keys, q)
        np.minimum(pos, n - 1, out=pos)
        return pos, self.keys[pos] == q

    def insert(self, keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> None:
        """Insert sorted keys that are not in the run yet."""
        if len(self) == 0:
            self.keys, self.sums, self.counts = keys.copy(), sums.copy(), counts.copy()
            return
        pos = np.searchsorted(self.keys, keys)
        self.keys = np.insert(self.keys, pos, keys)
        self.sums = np.insert(self.sums, pos, sums)
        self.counts = np.insert(self.counts, pos, counts)


class EpisodicMemory:
    """Pattern key -> (sum of episode returns ``E_p``, occurrence count ``eta_p``).

    Every occurrence of a pattern in an episode counts (SPEC section 5, "ours"): a pattern seen
    three times in an episode with return ``G`` gains ``3 G`` in ``E_p`` and 3 in ``eta_p``.
    """

    def __init__(self) -> None:
        self._main = _Run()
        self._recent = _Run()
        self.g_min = math.inf
        self.g_max = -math.inf
        self.n_episodes = 0
        self._sum_avg = 0.0  # sum over patterns of A_p = E_p / eta_p

    # ----------------------------------------------------------------------------- queries
    def __len__(self) -> int:
        return len(self._main) + len(self._recent)

    @property
    def return_range(self) -> float:
        """``G_max - G_min``, or 0 while fewer than two distinct returns have been seen."""
        return self.g_max - self.g_min if self.g_max > self.g_min else 0.0

    @property
    def mean_score(self) -> float:
        """``c_bar``: the unweighted mean score over all stored patterns (0 when undefined)."""
        n = len(self)
        span = self.return_range
        if n == 0 or span == 0.0:
            return 0.0
        return min(1.0, max(0.0, (self._sum_avg / n - self.g_min) / span))

    def lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Average return ``A_p`` of each key (0 where absent) and whether it is stored."""
        q = np.asarray(keys, dtype=np.uint64)
        pos, found = self._main.find(q)
        avg = np.zeros(q.shape[0])
        if found.any():
            p = pos[found]
            avg[found] = self._main.sums[p] / self._main.counts[p]
        if len(self._recent):
            pos_r, found_r = self._recent.find(q)
            found_r &= ~found
            if found_r.any():
                p = pos_r[found_r]
                avg[found_r] = self._recent.sums[p] / self._recent.counts[p]
            found = found | found_r
        return avg, found

    def scores(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reward confidence scores ``c_p`` in [0, 1] (0 where absent) and whether each key is stored."""
        avg, found = self.lookup(keys)
        span = self.return_range
        if span == 0.0:
            return np.zeros_like(avg), found
        c = np.clip((avg - self.g_min) / span, 0.0, 1.0)
        c[~found] = 0.0
        return c, found

    def deltas(self, keys: np.ndarray, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
        """Reward deltas ``epsilon * (c_p - c_bar)`` (0 for absent keys) and the found mask."""
        c, found = self.scores(keys)
        if self.return_range == 0.0:
            return np.zeros(c.shape[0]), found
        d = epsilon * (c - self.mean_score)
        d[~found] = 0.0
        return d, found

    # ----------------------------------------------------------------------------- updates
    def add_episode(self, keys: np.ndarray, episode_return: float) -> None:
        """ADD / UPDATE: count every occurrence of each key with the episode's raw return.

        An episode without any full window (``keys`` empty) still updates ``G_min`` / ``G_max``.
        """
        g = float(episode_return)
        if not math.isfinite(g):
            raise ValueError(f"episode return must be finite, got {g!r}")
        self.g_min = min(self.g_min, g)
        self.g_max = max(self.g_max, g)
        self.n_episodes += 1
        q = np.asarray(keys, dtype=np.uint64)
        if q.shape[0] == 0:
            return
        u, cnt = np.unique(q, return_counts=True)
        cnt = cnt.astype(np.int64)
        todo = np.ones(u.shape[0], bool)
        for run in (self._main, self._recent):
            if len(run) == 0:
                continue
            pos, found = run.find(u)
            found &= todo
            if not found.any():
                continue
            p = pos[found]
            old = run.sums[p] / run.counts[p]
            run.sums[p] += g * cnt[found]
            run.counts[p] += cnt[found]
            self._sum_avg += float((run.sums[p] / run.counts[p] - old).sum())
            todo &= ~found
        if todo.any():
            new_cnt = cnt[todo]
            self._recent.insert(u[todo], g * new_cnt.astype(np.float64), new_cnt)
            self._sum_avg += g * int(todo.sum())
            if len(self._recent) > max(_MIN_RECENT, 32 * math.isqrt(len(self._main))):
                self._merge()

    def _merge(self) -> None:
        """Fold the recent run into the main run, and recompute ``sum A_p`` exactly."""
        r = self._recent
        self._main.insert(r.keys, r.sums, r.counts)
        self._recent = _Run()
        self._sum_avg = float((self._main.sums / self._main.counts).sum())

    # ----------------------------------------------------------------------------- state
    def state(self) -> MemoryState:
        """A snapshot (copies) of the whole memory, in storage order."""
        m, r = self._main, self._recent
        return MemoryState(
            keys=np.concatenate([m.keys, r.keys]),
            sums=np.concatenate([m.sums, r.sums]),
            counts=np.concatenate([m.counts, r.counts]),
            main_size=len(m),
            sum_of_averages=self._sum_avg,
            g_min=self.g_min,
            g_max=self.g_max,
            n_episodes=self.n_episodes,
        )

    @classmethod
    def from_state(cls, state: MemoryState) -> EpisodicMemory:
        """Rebuild a memory from a snapshot, checking that it is consistent."""
        keys = np.asarray(state.keys)
        sums = np.asarray(state.sums)
        counts = np.asarray(state.counts)
        if keys.dtype != np.uint64 or sums.dtype != np.float64 or counts.dtype != np.int64:
            raise ValueError(
                f"memory arrays have dtypes {keys.dtype}/{sums.dtype}/{counts.dtype}, expected uint64/float64/int64"
            )
        if not (keys.ndim == sums.ndim == counts.ndim == 1 and keys.shape == sums.shape == counts.shape):
            raise ValueError("memory arrays keys, sums and counts must be 1-D and of the same length")
        n, k = keys.shape[0], int(state.main_size)
        if not 0 <= k <= n:
            raise ValueError(f"memory main run size {k} is outside [0, {n}]: the file is corrupt")
        for run in (keys[:k], keys[k:]):
            if run.shape[0] > 1 and not np.all(run[1:] > run[:-1]):
                raise ValueError("memory keys are not strictly increasing: the file is corrupt")
        if k and n > k and _Run(keys[:k]).find(keys[k:])[1].any():
            raise ValueError("memory runs share keys: the file is corrupt")
        if n and (counts.min() < 1 or not np.isfinite(sums).all()):
            raise ValueError("memory has counts below 1 or non-finite return sums: the file is corrupt")
        if n and not (state.g_min <= state.g_max):
            raise ValueError("memory has patterns but no return range: the file is corrupt")
        if not math.isfinite(state.sum_of_averages):
            raise ValueError("memory's sum of averages is not finite: the file is corrupt")
        m = cls()
        m._main = _Run(keys[:k].copy(), sums[:k].copy(), counts[:k].copy())
        m._recent = _Run(keys[k:].copy(), sums[k:].copy(), counts[k:].copy())
        m.g_min, m.g_max, m.n_episodes = float(state.g_min), float(state.g_max), int(state.n_episodes)
        m._sum_avg = float(state.sum_of_averages)
        return m

    def counts(self) -> np.ndarray:
        """Occurrence counts ``eta_p`` of all stored patterns (for visit-density statistics)."""
        return np.concatenate([self._main.counts, self._recent.counts])

    @property
    def nbytes(self) -> int:
        """Bytes held by the memory's arrays."""
        return sum(a.nbytes for r in (self._main, self._recent) for a in (r.keys, r.sums, r.counts))

    def __repr__(self) -> str:
        return (
            f"EpisodicMemory(patterns={len(self)}, episodes={self.n_episodes}, "
            f"G_min={self.g_min:.6g}, G_max={self.g_max:.6g}, mean_score={self.mean_score:.4f})"
        )
