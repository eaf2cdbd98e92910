"""The episodic memory C: per pattern the sum of returns and the count (SPEC section 5).

Storage is two sorted runs of ``(key, return sum, count)``: a large main run and a small recent run
that takes the new patterns of each episode. When the recent run grows past about
``64 * sqrt(len(main))`` entries it is merged into the main run. The main run is looked up through
a bucket directory over the keys' top bits, the small recent run by binary search; every operation
is vectorised over the keys of an episode or a batch. 24 bytes per pattern plus 2 to 4 for the
directory: a million patterns take about 26 MB.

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


_MIN_INDEXED = 4096  # runs shorter than this use a plain binary search
_MAX_WINDOW = 32  # a run whose fullest bucket holds more keys than this uses a binary search


class _Run:
    """One sorted run of patterns; the main run (``indexed``) has a bucket directory over the keys' top bits.

    Pattern keys are 64-bit hashes, spread evenly: the directory maps the top ``b`` bits of a key
    (``2^b <= n``, so 1 to 2 keys per bucket on average) to the start of its bucket, and a lookup
    compares one short, contiguous window of keys (as wide as the fullest bucket, about 10 for a
    million keys) instead of running a binary search (one cache miss instead of about 20). Keys
    that are not spread evenly (say small integers) stay correct: the run falls back to
    ``numpy.searchsorted`` when its fullest bucket is wider than ``_MAX_WINDOW``.
    """

    __slots__ = ("keys", "sums", "counts", "indexed", "_padded", "_dir", "_shift", "_window")

    def __init__(self, keys=None, sums=None, counts=None, indexed: bool = False) -> None:
        self.keys = np.empty(0, np.uint64) if keys is None else keys
        self.sums = np.empty(0, np.float64) if sums is None else sums
        self.counts = np.empty(0, np.int64) if counts is None else counts
        self.indexed = indexed
        self._build_directory()

    def _build_directory(self) -> None:
        n = self.keys.shape[0]
        self._dir = None
        if not self.indexed or n < _MIN_INDEXED:
            return
        bits = n.bit_length() - 1  # 2^bits <= n < 2^(bits + 1)
        shift = np.uint64(64 - bits)
        sizes = np.bincount((self.keys >> shift).astype(np.intp), minlength=1 << bits)
        window = int(sizes.max())
        if window > _MAX_WINDOW:
            return
        self._shift = shift
        self._window = np.arange(window)
        self._dir = np.zeros(1 << bits, np.int32 if n < 2**31 else np.int64)
        np.cumsum(sizes[:-1], out=self._dir[1:])
        # pad with copies of the last key so that every window stays inside the array; the keys
        # become a view of the padded array, so they are not stored twice
        self._padded = np.concatenate([self.keys, np.full(window, self.keys[-1])])
        self.keys = self._padded[:n]

    def __len__(self) -> int:
        return self.keys.shape[0]

    @property
    def nbytes(self) -> int:
        if self._dir is None:
            return self.keys.nbytes + self.sums.nbytes + self.counts.nbytes
        # self.keys is a view of self._padded: count the padded array, once
        return self._padded.nbytes + self._dir.nbytes + self.sums.nbytes + self.counts.nbytes

    def find(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions of ``q`` in this run (always valid indices) and whether each key is present."""
        n = self.keys.shape[0]
        if n == 0:
            return np.zeros(q.shape[0], np.intp), np.zeros(q.shape[0], bool)
        if self._dir is None:
            pos = np.searchsorted(self.keys, q)
            np.minimum(pos, n - 1, out=pos)
            return pos, self.keys[pos] == q
        start = self._dir[q >> self._shift].astype(np.intp)
        # keys are unique, so a key equal to q anywhere in the window is q itself
        hit = self._padded[start[:, None] + self._window] == q[:, None]
        pos = start + hit.argmax(axis=1)
        np.minimum(pos, n - 1, out=pos)
        return pos, hit.any(axis=1)

    def insert(self, keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> None:
        """Insert sorted keys that are not in the run yet."""
        if len(self) == 0:
            self.keys, self.sums, self.counts = keys.copy(), sums.copy(), counts.copy()
        else:
            n, m = self.keys.shape[0], keys.shape[0]
            at = np.searchsorted(self.keys, keys) + np.arange(m)  # where the new keys land
            old = np.ones(n + m, bool)
            old[at] = False
            for name, new in (("keys", keys), ("sums", sums), ("counts", counts)):
                cur = getattr(self, name)
                out = np.empty(n + m, cur.dtype)
                out[at] = new
                out[old] = cur
                setattr(self, name, out)
        self._build_directory()


class EpisodicMemory:
    """Pattern key -> (sum of episode returns ``E_p``, occurrence count ``eta_p``).

    Every occurrence of a pattern in an episode counts (SPEC section 5, "ours"): a pattern seen
    three times in an episode with return ``G`` gains ``3 G`` in ``E_p`` and 3 in ``eta_p``.
    """

    def __init__(self, score_range: tuple[float, float] | None = None) -> None:
        """:param score_range: ``None`` (G_min/G_max are the returns seen) or ``(lo, hi)``: the range
        starts at ``[lo, hi]`` and only widens (the authors' code, SPEC section 8)."""
        self._main = _Run(indexed=True)
        self._recent = _Run()
        self.g_min, self.g_max = (math.inf, -math.inf) if score_range is None else map(float, score_range)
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

    def _locate(self, q: np.ndarray):
        """Positions and presence of keys ``q`` in the main run and (where not in main) the recent run."""
        pos_m, in_m = self._main.find(q)
        pos_r, in_r = self._recent.find(q)
        in_r &= ~in_m
        return pos_m, in_m, pos_r, in_r

    def _gather(self, located) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sums, counts (1 where absent, so that ``s / c`` is defined) and presence of located keys."""
        pos_m, in_m, pos_r, in_r = located
        main, recent = self._main, self._recent
        s = np.where(in_m, main.sums[pos_m] if len(main) else 0.0, recent.sums[pos_r] if len(recent) else 0.0)
        c = np.where(in_m, main.counts[pos_m] if len(main) else 1, recent.counts[pos_r] if len(recent) else 1)
        found = in_m | in_r
        c[~found] = 1
        return s, c, found

    def _scores(self, s, c, found) -> np.ndarray:
        """``c_p = clip((A_p - G_min) / (G_max - G_min), 0, 1)``, 0 where absent or with no return range."""
        span = self.return_range
        if span == 0.0:
            return np.zeros(found.shape[0])
        return np.where(found, np.clip((s / c - self.g_min) / span, 0.0, 1.0), 0.0)

    def _deltas(self, s, c, found, epsilon: float) -> np.ndarray:
        if self.return_range == 0.0 or not found.any():
            return np.zeros(found.shape[0])
        return np.where(found, epsilon * (self._scores(s, c, found) - self.mean_score), 0.0)

    def lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Average return ``A_p`` of each key (0 where absent) and whether it is stored."""
        s, c, found = self._gather(self._locate(np.asarray(keys, dtype=np.uint64)))
        return np.where(found, s / c, 0.0), found

    def scores(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reward confidence scores ``c_p`` in [0, 1] (0 where absent) and whether each key is stored."""
        s, c, found = self._gather(self._locate(np.asarray(keys, dtype=np.uint64)))
        return self._scores(s, c, found), found

    def deltas(self, keys: np.ndarray, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
        """Reward deltas ``epsilon * (c_p - c_bar)`` (0 for absent keys) and the found mask."""
        s, c, found = self._gather(self._locate(np.asarray(keys, dtype=np.uint64)))
        return self._deltas(s, c, found, epsilon), found

    # ----------------------------------------------------------------------------- updates
    def add_episode(self, keys: np.ndarray, episode_return: float, values: np.ndarray | None = None) -> None:
        """ADD / UPDATE: count every occurrence of each key with the episode's raw return.

        An episode without any full window (``keys`` empty) still updates ``G_min`` / ``G_max``.
        With ``values`` (one per key, the Q-value measurement of SPEC section 9), each occurrence adds
        its own value instead of the return, and the normalising range is that of the values.
        """
        self._update(keys, episode_return, None, values)

    def revise_and_add(
        self, keys: np.ndarray, episode_return: float, epsilon: float, values: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``deltas(keys, epsilon)`` with the memory as it stands, then ``add_episode`` — in one pass.

        Returns the deltas and the found mask, exactly as :meth:`deltas` would before the update.
        """
        return self._update(keys, episode_return, float(epsilon), values)

    def _update(self, keys, episode_return, epsilon, values=None):
        g = float(episode_return)
        if not math.isfinite(g):
            raise ValueError(f"episode return must be finite, got {g!r}")
        q = np.asarray(keys, dtype=np.uint64)
        u, inv, cnt = np.unique(q, return_inverse=True, return_counts=True)
        if values is None:  # every occurrence adds the return: the sum per key is g * count
            add = g * cnt
            lo = hi = g
        else:  # every occurrence adds its own value (the Q-value measurement)
            values = np.asarray(values, dtype=np.float64)
            if values.shape != q.shape or not np.isfinite(values).all():
                raise ValueError(f"values must be finite with one per key, shape {q.shape}, got {values.shape}")
            add = np.bincount(inv, weights=values, minlength=u.shape[0])
            lo, hi = (float(values.min()), float(values.max())) if values.size else (math.inf, -math.inf)
        main, recent = self._main, self._recent
        located = self._locate(u)
        pos_m, in_m, pos_r, in_r = located
        out = None
        if epsilon is not None:
            s, c, found = self._gather(located)
            out = (self._deltas(s, c, found, epsilon)[inv], found[inv])
        self.g_min = min(self.g_min, lo)
        self.g_max = max(self.g_max, hi)
        self.n_episodes += 1
        if u.shape[0] == 0:
            return out
        for run, pos, present in ((main, pos_m, in_m), (recent, pos_r, in_r)):
            if present.any():
                p = pos[present]
                old = run.sums[p] / run.counts[p]
                run.sums[p] += add[present]
                run.counts[p] += cnt[present]
                self._sum_avg += float((run.sums[p] / run.counts[p] - old).sum())
        new = ~(in_m | in_r)
        if new.any():
            new_cnt = cnt[new].astype(np.int64)
            recent.insert(u[new], add[new], new_cnt)
            # a new key's average is g exactly (not g * count / count) when it adds the return
            self._sum_avg += g * int(new_cnt.shape[0]) if values is None else float((add[new] / new_cnt).sum())
            if len(recent) > max(_MIN_RECENT, 64 * math.isqrt(len(main))):
                self._merge()
        return out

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
        if k and n > k and np.isin(keys[k:], keys[:k]).any():
            raise ValueError("memory runs share keys: the file is corrupt")
        if n and (counts.min() < 1 or not np.isfinite(sums).all()):
            raise ValueError("memory has counts below 1 or non-finite return sums: the file is corrupt")
        if n and not (state.g_min <= state.g_max):
            raise ValueError("memory has patterns but no return range: the file is corrupt")
        if not math.isfinite(state.sum_of_averages):
            raise ValueError("memory's sum of averages is not finite: the file is corrupt")
        m = cls()
        m._main = _Run(keys[:k].copy(), sums[:k].copy(), counts[:k].copy(), indexed=True)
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
        return self._main.nbytes + self._recent.nbytes

    def __repr__(self) -> str:
        return (
            f"EpisodicMemory(patterns={len(self)}, episodes={self.n_episodes}, "
            f"G_min={self.g_min:.6g}, G_max={self.g_max:.6g}, mean_score={self.mean_score:.4f})"
        )
