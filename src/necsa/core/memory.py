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

from necsa.core._kernels import kernels

__all__ = ["EpisodicMemory", "MemoryState", "TableState"]

_MIN_RECENT = 4096
# the last-update episode of each pattern of a bounded memory, in memory (saved as int64)
_LAST = np.int32
_MAX_EPISODES = 2**31 - 1  # episodes a bounded memory can count
_NEVER = 2**62  # an episode index later than any real one
_MAX_COUNT = 2**53  # occurrence counts and episode counts beyond this would lose exactness (and later wrap)
_SUM_TOLERANCE = 1e-6  # relative: how far a saved running sum may be from the one its patterns give
_NO_DIR = np.zeros(0, np.int64)  # a run without a directory (a binary search), to the compiled kernels
# where the compiled kernels are used: batches of at least _COMPILED_FROM keys (below, a call costs more than
# it saves) in a table of at least _COMPILED_PATTERNS patterns (below, numpy's lookup is a few us slower at
# most, and a process that never gets there does not pay numba's import and cache load, about 1.3 s)
_COMPILED_FROM = 64
_COMPILED_PATTERNS = 65_536


def _compiled(batch: int, patterns: int):
    """The compiled kernels where they pay, else None (the numpy path)."""
    return kernels() if batch >= _COMPILED_FROM and patterns >= _COMPILED_PATTERNS else None


@dataclass(frozen=True)
class TableState:
    """A plain-array snapshot of one pattern table (one order ``k``), in storage order.

    ``keys[:main_size]`` and ``keys[main_size:]`` are the two sorted runs; ``sum_of_averages`` and
    ``sum_of_weights`` are the running ``sum_p E_p / (eta_p + n0)`` and ``sum_p 1 / (eta_p + n0)``
    behind the mean score (SPEC sections 5 and 10.2), kept so that a restored memory continues bit
    for bit like the original.
    """

    keys: np.ndarray  # uint64; each run strictly increasing
    sums: np.ndarray  # float64, E_p
    counts: np.ndarray  # int64, eta_p >= 1
    main_size: int
    sum_of_averages: float
    sum_of_weights: float = 0.0
    last: np.ndarray | None = None  # int64, bounded memories only: last updating episode, -1 = evicted


@dataclass(frozen=True)
class MemoryState:
    """A plain-array snapshot of the whole memory (what ``Necsa.save`` writes).

    ``tables`` holds one :class:`TableState` per stored order (one without back-off; orders 1..m
    with it, the pattern order ``m`` last). ``keys``, ``sums``, ``counts``, ``main_size`` and
    ``sum_of_averages`` are those of the last table.
    """

    tables: tuple[TableState, ...]
    g_min: float
    g_max: float
    n_episodes: int
    return_sum: float = 0.0  # sum of the episode returns added (G_mean = return_sum / n_episodes)
    baseline: float | None = None  # the behaviour baseline b (SPEC 10.3), None while unset

    keys = property(lambda self: self.tables[-1].keys)
    sums = property(lambda self: self.tables[-1].sums)
    counts = property(lambda self: self.tables[-1].counts)
    main_size = property(lambda self: self.tables[-1].main_size)
    sum_of_averages = property(lambda self: self.tables[-1].sum_of_averages)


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

    __slots__ = ("keys", "sums", "counts", "last", "indexed", "lazy", "_padded", "_dir", "_shift", "_window",
                 "_kargs")  # fmt: skip

    def __init__(self, keys=None, sums=None, counts=None, indexed: bool = False, last=None, lazy: bool = False):
        self.keys = np.empty(0, np.uint64) if keys is None else keys
        self.sums = np.empty(0, np.float64) if sums is None else sums
        self.counts = np.empty(0, np.int64) if counts is None else counts
        # bounded memories only: the episode that last updated each pattern, -1 once it is evicted
        self.last = last
        self.indexed = indexed
        # lazy (the recent run, which changes every episode): the directory is built by the first compiled
        # lookup after a change, so that a memory that is only updated (episode revision) never builds it
        self.lazy = lazy
        self._build_directory()

    def _build_directory(self, now: bool = False) -> None:
        n = self.keys.shape[0]
        self._dir = self._kargs = None
        if not self.indexed or n < _MIN_INDEXED or (self.lazy and not now):
            return
        bits = n.bit_length() - 1  # 2^bits <= n < 2^(bits + 1)
        shift = np.uint64(64 - bits)
        sizes = np.bincount((self.keys >> shift).view(np.int64), minlength=1 << bits)  # top bits: a free view
        window = int(sizes.max())
        if window > _MAX_WINDOW:
            return
        self._shift = shift
        self._window = np.arange(window)
        self._dir = np.zeros(1 << bits, np.int32 if n < 2**31 else np.int64)
        self._dir[1:] = np.cumsum(sizes[:-1])  # (an int32 out= array would take the slow casting path)
        # pad with copies of the last key so that every window stays inside the array; the keys
        # become a view of the padded array, so they are not stored twice
        self._padded = np.concatenate([self.keys, np.full(window, self.keys[-1])])
        self.keys = self._padded[:n]

    def __len__(self) -> int:
        return self.keys.shape[0]

    @property
    def nbytes(self) -> int:
        extra = 0 if self.last is None else self.last.nbytes
        if self._dir is None:
            return self.keys.nbytes + self.sums.nbytes + self.counts.nbytes + extra
        # self.keys is a view of self._padded: count the padded array, once
        return self._padded.nbytes + self._dir.nbytes + self.sums.nbytes + self.counts.nbytes + extra

    def kernel_args(self) -> tuple:
        """The run as the compiled kernels take it: padded keys, length, directory, shift, window, sums, counts.

        Kept until the run changes shape (``_build_directory`` runs after every insert); the sums
        and counts are updated in place, so the tuple stays valid between inserts."""
        if self._kargs is None:
            if self.lazy and self._dir is None:
                self._build_directory(now=True)
            if self._dir is None:
                self._kargs = (self.keys, self.keys.shape[0], _NO_DIR, np.uint64(0), 0, self.sums, self.counts)
            else:
                n, w = self.keys.shape[0], self._window.shape[0]
                self._kargs = (self._padded, n, self._dir, self._shift, w, self.sums, self.counts)
        return self._kargs

    def find(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions of ``q`` in this run (always valid indices) and whether each key is present."""
        n = self.keys.shape[0]
        if n == 0:
            return np.zeros(q.shape[0], np.intp), np.zeros(q.shape[0], bool)
        k = _compiled(q.shape[0], n)
        if k is not None:
            pos, hit = np.empty(q.shape[0], np.intp), np.empty(q.shape[0], bool)
            k.run_find(q, *self.kernel_args()[:5], pos, hit)
            return pos, hit
        return self.find_numpy(q)

    def find_numpy(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`find` in numpy (the reference of the compiled kernel)."""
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

    def insert(self, keys: np.ndarray, sums: np.ndarray, counts: np.ndarray, last=None, track: bool = False):
        """Insert sorted keys that are not in the run yet (with their ``last`` in a bounded memory).

        With ``track``, returns the new positions of the entries that were there before."""
        fields = [("keys", keys), ("sums", sums), ("counts", counts)]
        if self.last is not None:
            fields.append(("last", last))
        moved = np.arange(len(self)) if track else None
        if len(self) == 0:
            for name, new in fields:
                setattr(self, name, new.copy())
        else:
            n, m = self.keys.shape[0], keys.shape[0]
            at = np.searchsorted(self.keys, keys) + np.arange(m)  # where the new keys land
            old = np.ones(n + m, bool)
            old[at] = False
            for name, new in fields:
                cur = getattr(self, name)
                out = np.empty(n + m, cur.dtype)
                out[at] = new
                out[old] = cur
                setattr(self, name, out)
            moved = np.flatnonzero(old) if track else None
        self._build_directory()
        return moved


class _Table:
    """The patterns of one order: two sorted runs and the running sums behind their mean score.

    A bounded table (``bounded=True``, SPEC section 11) also keeps, per pattern, the episode that
    last updated it; an evicted pattern stays in its run as a tombstone (``last = -1`` and count 0,
    absent to every lookup) until the next merge compacts the runs, and is reset if its key comes back.
    """

    __slots__ = ("main", "recent", "sum_a", "sum_w", "bounded", "n_dead", "hist", "oldest", "recent_floor",
                 "queue", "queue_last", "queue_horizon", "queue_next")  # fmt: skip

    def __init__(self, bounded: bool = False) -> None:
        self.bounded = bounded
        self.main = self._run(indexed=True)
        self.recent = self._run(indexed=True, lazy=True)
        self.sum_a = 0.0  # sum_p E_p / (eta_p + n0): with n0 = 0 the sum of the pattern averages A_p
        self.sum_w = 0.0  # sum_p 1 / (eta_p + n0), kept only when n0 > 0
        self.n_dead = 0  # tombstones of evicted patterns in the runs
        # bounded: live patterns per last-updating episode, and the oldest episode that still has one,
        # so that an eviction finds its cut without sorting the table
        self.hist = np.zeros(1024 if bounded else 0, np.int64)
        self.oldest = 0
        # bounded: no live pattern of the recent run was last updated before this episode
        self.recent_floor = _NEVER
        # bounded: the eviction queue, the live main-run patterns last updated up to episode
        # queue_horizon, in eviction order (SPEC 11: last update, count, key) as of when it was built;
        # an entry whose last update has changed since (updated, or evicted) is stale and skipped
        self.queue: np.ndarray | None = None
        self.queue_last = self.queue_horizon = self.queue_next = None

    def _run(self, indexed: bool = False, lazy: bool = False) -> _Run:
        return _Run(indexed=indexed, last=np.empty(0, _LAST) if self.bounded else None, lazy=lazy)

    def __len__(self) -> int:
        return len(self.main) + len(self.recent) - self.n_dead

    def locate(self, q: np.ndarray):
        """Positions and presence of keys ``q`` in the main run and (where not in main) the recent run."""
        pos_m, in_m = self.main.find(q)
        pos_r, in_r = self.recent.find(q)
        in_r &= ~in_m
        return pos_m, in_m, pos_r, in_r

    def gather(self, located) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sums (0 where absent), counts (1 where absent, so that ``s / c`` is defined) and presence of located keys."""
        pos_m, in_m, pos_r, in_r = located
        main, recent = self.main, self.recent
        s = np.where(in_m, main.sums[pos_m] if len(main) else 0.0, recent.sums[pos_r] if len(recent) else 0.0)
        c = np.where(in_m, main.counts[pos_m] if len(main) else 1, recent.counts[pos_r] if len(recent) else 1)
        found = in_m | in_r
        if self.n_dead:  # a tombstone (an evicted pattern not compacted away yet) has count 0: absent
            found &= c > 0
        c[~found] = 1
        s[~found] = 0.0
        return s, c, found

    def kernels_for(self, batch: int):
        """The compiled kernels for a lookup of ``batch`` keys in this table, or None (the numpy path)."""
        return _compiled(batch, len(self.main) + len(self.recent))

    def lookup(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``gather(locate(q))``: in one compiled pass over the keys where numba is there."""
        k = self.kernels_for(q.shape[0])
        if k is None:
            return self.gather(self.locate(q))
        m = q.shape[0]
        s, c, found = np.empty(m), np.empty(m, np.int64), np.empty(m, bool)
        k.table_gather(q, *self.main.kernel_args(), *self.recent.kernel_args(), s, c, found)
        return s, c, found

    def add(self, u, add, cnt, located, n0: float, exact: float | None, episode: int = 0) -> None:
        """Add ``add`` to the return sums and ``cnt`` to the counts of the unique keys ``u``.

        ``exact``: the return that every occurrence added (a new key's average is then exactly it).
        ``episode``: the index of the episode (a bounded table records it as each key's last update).
        """
        pos_m, in_m, pos_r, in_r = located
        for run, pos, present in ((self.main, pos_m, in_m), (self.recent, pos_r, in_r)):
            if not present.any():
                continue
            ip = np.flatnonzero(present)
            p, a, c = pos[ip], add[ip], cnt[ip]
            if self.bounded:
                prev = run.last[p]
                dead = prev < 0
                if dead.any():  # tombstones that come back start afresh
                    pd, ad, cd = p[dead], a[dead], c[dead]
                    self._count(episode, pd.shape[0])
                    run.sums[pd] = ad
                    run.counts[pd] = cd
                    run.last[pd] = episode
                    w = 1.0 / (cd + n0)
                    self.sum_a += float((ad * w).sum())
                    if n0:
                        self.sum_w += float(w.sum())
                    self.n_dead -= pd.shape[0]
                    keep = ~dead
                    p, a, c, prev = p[keep], a[keep], c[keep], prev[keep]
                    if not p.shape[0]:
                        continue
            if n0 == 0.0:
                old = run.sums[p] / run.counts[p]
                run.sums[p] += a
                run.counts[p] += c
                self.sum_a += float((run.sums[p] / run.counts[p] - old).sum())
            else:
                old_w = 1.0 / (run.counts[p] + n0)
                old = run.sums[p] * old_w
                run.sums[p] += a
                run.counts[p] += c
                new_w = 1.0 / (run.counts[p] + n0)
                self.sum_a += float((run.sums[p] * new_w - old).sum())
                self.sum_w += float((new_w - old_w).sum())
            if self.bounded:  # (bincount: np.subtract.at is slow)
                self.hist[: prev.max() + 1] -= np.bincount(prev, minlength=prev.max() + 1)
                self._count(episode, p.shape[0])
                run.last[p] = episode
        new = ~(in_m | in_r)
        if new.any():
            new_cnt = cnt[new].astype(np.int64)
            last = None
            if self.bounded:
                last = np.full(new_cnt.shape[0], episode, _LAST)
                self._count(episode, new_cnt.shape[0])
                self.recent_floor = min(self.recent_floor, episode)
            self.recent.insert(u[new], add[new], new_cnt, last)
            if n0 == 0.0:
                # a new key's average is g exactly (not g * count / count) when it adds the return
                self.sum_a += exact * int(new_cnt.shape[0]) if exact is not None else float((add[new] / new_cnt).sum())
            else:
                w = 1.0 / (new_cnt + n0)
                self.sum_a += float((add[new] * w).sum())
                self.sum_w += float(w.sum())
            if len(self.recent) > max(_MIN_RECENT, 64 * math.isqrt(len(self.main))):
                self.merge(n0)

    def _count(self, episode: int, n: int) -> None:
        """``n`` more live patterns were last updated by ``episode``."""
        if episode >= self.hist.shape[0]:
            self.hist = np.concatenate([self.hist, np.zeros(max(episode + 1, 2 * self.hist.shape[0]), np.int64)])
        self.hist[episode] += n

    def evict(self, capacity: int, n0: float, episode: int) -> None:
        """SPEC 11: while more than ``capacity`` patterns are stored, evict the least recently updated
        (ties: smaller count first, then smaller key); their averages leave the running sums.
        ``episode``: the index of the episode just added (no pattern was updated later)."""
        excess = len(self) - capacity
        if excess <= 0:
            return
        # the cut: the oldest episodes whose live patterns add up to the excess (from the histogram)
        cut, total = self.oldest, 0
        while True:
            total += int(self.hist[cut])
            if total >= excess:
                break
            cut += 1
        main, recent = self.main, self.recent
        if self.queue is None or cut > self.queue_horizon:
            self._build_queue(cut, 32 * excess, episode)
        if self.queue is not None:
            i_m, i_r = self._pop_queue(excess), None
            sums, cnts, last = main.sums[i_m], main.counts[i_m], main.last[i_m]
        else:  # the candidates reach into the recent run: scan both runs
            cands = [np.flatnonzero((r.last <= cut) & (r.last >= 0)) for r in (main, recent)]
            keys = np.concatenate([main.keys[cands[0]], recent.keys[cands[1]]])
            counts = np.concatenate([main.counts[cands[0]], recent.counts[cands[1]]])
            last = np.concatenate([main.last[cands[0]], recent.last[cands[1]]])
            gone = np.lexsort((keys, counts, last))[:excess]
            n_main = cands[0].shape[0]
            i_m, i_r = cands[0][gone[gone < n_main]], cands[1][gone[gone >= n_main] - n_main]
            sums = np.concatenate([main.sums[i_m], recent.sums[i_r]])
            cnts = np.concatenate([main.counts[i_m], recent.counts[i_r]])
            last = np.concatenate([main.last[i_m], recent.last[i_r]])
        if n0:
            w = 1.0 / (cnts + n0)
            self.sum_a -= float((sums * w).sum())
            self.sum_w -= float(w.sum())
        else:
            self.sum_a -= float((sums / cnts).sum())
        self.hist[self.oldest : cut + 1] -= np.bincount(last - self.oldest, minlength=cut + 1 - self.oldest)
        for run, i in ((main, i_m), (recent, i_r)):
            if i is not None:
                run.last[i], run.counts[i] = -1, 0  # (count 0: the tombstone mark that lookups read)
        self.n_dead += excess
        while self.oldest < self.hist.shape[0] - 1 and self.hist[self.oldest] == 0:
            self.oldest += 1
        if self.n_dead > max(_MIN_RECENT, len(self)):  # mostly tombstones: compact now
            self.merge(n0)

    def _build_queue(self, cut: int, target: int, episode: int) -> None:
        """Queue the live main-run patterns of the oldest episodes, about ``target`` of them and at
        least those up to ``cut``, in eviction order: one scan of the main run serves the evictions
        of many episodes (the next ones update patterns after ``episode``, past the queue's horizon).
        Only possible while the recent run holds none of them (else no queue)."""
        horizon, total = cut, int(self.hist[self.oldest : cut + 1].sum())
        while total < target and horizon + 1 < min(episode + 1, self.recent_floor):
            horizon += 1
            total += int(self.hist[horizon])
        if horizon >= self.recent_floor:
            self.queue = None
            return
        main = self.main
        c = np.flatnonzero((main.last <= horizon) & (main.last >= 0))  # in key order: the run is sorted
        last, counts = main.last[c].astype(np.int64) - self.oldest, main.counts[c]
        top = int(counts.max()) + 1 if counts.size else 1
        if (horizon - self.oldest + 1) * top <= 2**16:  # one stable sort of (last, count), radix on 16 bits
            order = np.argsort((last * top + counts).astype(np.uint16), kind="stable")
        elif top <= 2**32:  # on 64 bits: last - oldest < 2^31 (int32)
            order = np.argsort((last << 32) | counts, kind="stable")
        else:
            order = np.lexsort((counts, last))  # (lexsort is stable: ties stay in key order)
        self.queue = c[order]
        self.queue_last = main.last[self.queue]
        self.queue_horizon, self.queue_next = horizon, 0

    def _pop_queue(self, n: int) -> np.ndarray:
        """Main-run positions of the next ``n`` live entries of the eviction queue (stale ones skipped).

        The queue holds every live pattern last updated up to its horizon (an update since moves a
        pattern past the horizon, a new pattern starts past it), so its first ``n`` live entries
        are the ``n`` least recently updated patterns of the table when the cut is within it.
        """
        queue, queue_last, at, taken = self.queue, self.queue_last, self.queue_next, []
        while n:
            if at >= queue.shape[0]:
                raise RuntimeError("eviction queue exhausted before its horizon: memory bookkeeping is broken")
            chunk = slice(at, min(at + n + n // 2 + 16, queue.shape[0]))
            live = np.flatnonzero(self.main.last[queue[chunk]] == queue_last[chunk])[:n]
            taken.append(queue[chunk][live])
            n -= live.shape[0]
            at = chunk.start + int(live[-1]) + 1 if n == 0 else chunk.stop
        self.queue_next = at
        return np.concatenate(taken)

    def merge(self, n0: float) -> None:
        """Fold the recent run into the main run (dropping tombstones), and recompute the running sums exactly."""
        r, queue = self.recent, self.queue
        if queue is not None:  # the eviction queue's live entries, to follow to their new positions
            queue, queue_last = queue[self.queue_next :], self.queue_last[self.queue_next :]
            live = self.main.last[queue] == queue_last
            queue, queue_last = queue[live], queue_last[live]
        if self.bounded and self.n_dead:
            keep_m, keep_r = self.main.last >= 0, r.last >= 0
            m = self.main
            self.main = _Run(m.keys[keep_m], m.sums[keep_m], m.counts[keep_m], last=m.last[keep_m])
            self.main.indexed = True  # (its directory is built once, by the insert below)
            r = _Run(r.keys[keep_r], r.sums[keep_r], r.counts[keep_r], last=r.last[keep_r])
            self.n_dead = 0
            if queue is not None:
                queue = (np.cumsum(keep_m) - 1)[queue]
        moved = self.main.insert(r.keys, r.sums, r.counts, r.last, track=queue is not None)
        self.recent = self._run(indexed=True, lazy=True)
        self.recent_floor = _NEVER
        if queue is not None:  # (the queue's horizon stays: every pattern up to it is still in the main run)
            self.queue, self.queue_last, self.queue_next = moved[queue], queue_last, 0
        if n0 == 0.0:
            self.sum_a = float((self.main.sums / self.main.counts).sum())
        else:
            w = 1.0 / (self.main.counts + n0)
            self.sum_a, self.sum_w = float((self.main.sums * w).sum()), float(w.sum())

    def state(self) -> TableState:
        m, r = self.main, self.recent
        counts = np.concatenate([m.counts, r.counts])
        return TableState(
            keys=np.concatenate([m.keys, r.keys]),
            sums=np.concatenate([m.sums, r.sums]),
            counts=np.maximum(counts, 1) if self.n_dead else counts,  # (a tombstone's 0 is saved as 1)
            main_size=len(m),
            sum_of_averages=self.sum_a,
            sum_of_weights=self.sum_w,
            last=np.concatenate([m.last, r.last]).astype(np.int64) if self.bounded else None,
        )

    @classmethod
    def from_state(cls, state: TableState, copy: bool = True) -> _Table:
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
        if k and n > k:  # both runs are sorted: look the (small) recent run up in the main run
            pos = np.minimum(np.searchsorted(keys[:k], keys[k:]), k - 1)
            if (keys[:k][pos] == keys[k:]).any():
                raise ValueError("memory runs share keys: the file is corrupt")
        if n and (counts.min() < 1 or counts.max() > _MAX_COUNT):
            raise ValueError(
                f"memory's counts must be in [1, 2^53], found {counts.min()}..{counts.max()}: the file is corrupt"
            )
        if n and not np.isfinite(sums).all():
            raise ValueError("memory's sums hold non-finite values: the file is corrupt")
        if not (math.isfinite(state.sum_of_averages) and math.isfinite(state.sum_of_weights)):
            raise ValueError("memory's running sums are not finite: the file is corrupt")
        last = None if state.last is None else np.asarray(state.last)
        if last is not None and (last.dtype != np.int64 or last.shape != keys.shape
                                 or (n and (last.min() < -1 or last.max() >= _MAX_EPISODES))):  # fmt: skip
            raise ValueError("memory's last-update array does not fit its keys: the file is corrupt")
        t = cls(bounded=last is not None)
        own = own_counts = (lambda a: a.copy()) if copy else (lambda a: a)
        lm, lr = (None, None) if last is None else (last[:k].astype(_LAST), last[k:].astype(_LAST))
        dead = None if last is None else last < 0
        t.n_dead = 0 if dead is None else int(dead.sum())
        if t.n_dead:  # tombstones: count 0 in memory, in a new array (so not copied again)
            counts, own_counts = np.where(dead, 0, counts), (lambda a: a)
        t.main = _Run(own(keys[:k]), own(sums[:k]), own_counts(counts[:k]), indexed=True, last=lm)
        t.recent = _Run(own(keys[k:]), own(sums[k:]), own_counts(counts[k:]), indexed=True, last=lr, lazy=True)
        t.sum_a, t.sum_w = float(state.sum_of_averages), float(state.sum_of_weights)
        if last is not None:
            live = last[~dead]
            t.hist = np.bincount(live, minlength=1024).astype(np.int64)
            t.oldest = int(live.min()) if live.size else 0
            live_recent = last[k:][~dead[k:]]
            t.recent_floor = int(live_recent.min()) if live_recent.size else _NEVER
        return t


def _check_table(t: _Table, i: int, n0: float, g_min: float, g_max: float, n_episodes: int) -> None:
    """The invariants a restored table must hold, or a ValueError naming the field: every average
    ``E_p / eta_p`` lies in the return range, the running sums are those its patterns give, and no
    pattern was last updated by an episode that has not happened."""
    sums = np.concatenate([t.main.sums, t.recent.sums])
    counts = np.concatenate([t.main.counts, t.recent.counts])
    live = counts > 0  # (tombstones of a bounded table have count 0)
    s, c = sums[live], counts[live].astype(np.float64)
    if not s.shape[0]:
        return
    avg = s / c
    slack = 1e-9 * (abs(g_min) + abs(g_max) + 1.0)
    if avg.min() < g_min - slack or avg.max() > g_max + slack:
        raise ValueError(
            f"table {i}: pattern averages (sums / counts) span [{avg.min():.6g}, {avg.max():.6g}], outside the "
            f"return range [g_min, g_max] = [{g_min:.6g}, {g_max:.6g}] they were made in: the file is corrupt"
        )
    terms = avg if n0 == 0.0 else s / (c + n0)
    exact = float(terms.sum())
    if abs(t.sum_a - exact) > _SUM_TOLERANCE * (float(np.abs(terms).sum()) + 1.0):
        raise ValueError(
            f"table {i}: sum_of_averages is {t.sum_a!r}, but its patterns give {exact!r}: the file is corrupt"
        )
    if n0 != 0.0:
        w = float((1.0 / (c + n0)).sum())
        if abs(t.sum_w - w) > _SUM_TOLERANCE * (w + 1.0):
            raise ValueError(
                f"table {i}: sum_of_weights is {t.sum_w!r}, but its patterns give {w!r}: the file is corrupt"
            )
    if t.bounded:
        last = np.concatenate([t.main.last, t.recent.last])[live]
        if last.max() >= max(n_episodes, 1):
            raise ValueError(
                f"table {i}: a pattern was last updated by episode {int(last.max())}, but only {n_episodes} "
                "episodes were added: the file is corrupt"
            )


class EpisodicMemory:
    """Pattern key -> (sum of episode returns ``E_p``, occurrence count ``eta_p``), one table per order.

    Every occurrence of a pattern in an episode counts (SPEC section 5, "ours"): a pattern seen
    three times in an episode with return ``G`` gains ``3 G`` in ``E_p`` and 3 in ``eta_p``.

    :param score_range: ``None`` (``G_min``/``G_max`` are the returns seen) or ``(lo, hi)``: the
        range starts at ``[lo, hi]`` and only widens (the authors' code, SPEC section 8).
    :param prior: ``n0 >= 0`` pseudo-occurrences at the mean return ``G_mean``:
        ``A_p = (E_p + n0 G_mean) / (eta_p + n0)`` (SPEC section 10.2; 0 is section 5).
    :param capacity: ``None`` (unbounded) or the most patterns each table holds; after each
        episode the least recently updated are evicted (SPEC section 11).
    :param tables: how many pattern tables (orders) the memory holds: 1, or ``m`` with back-off
        (table ``k - 1`` holds the order-``k`` patterns). They share ``G_min``, ``G_max``,
        ``G_mean`` and the episode count. The single-table methods (``lookup``, ``scores``,
        ``deltas``, ``mean_score``, ``len``) are those of the last table.
    """

    def __init__(
        self,
        score_range: tuple[float, float] | None = None,
        prior: float = 0.0,
        tables: int = 1,
        capacity: int | None = None,
    ) -> None:
        self.prior = float(prior)
        self.capacity = None if capacity is None else int(capacity)
        self._tables = [_Table(bounded=capacity is not None) for _ in range(int(tables))]
        self.g_min, self.g_max = (math.inf, -math.inf) if score_range is None else map(float, score_range)
        self.n_episodes = 0
        self.return_sum = 0.0  # sum of the episode returns added
        self.baseline: float | None = None  # the behaviour baseline b (SPEC 10.3), kept by the core

    # ----------------------------------------------------------------------------- queries
    def __len__(self) -> int:
        return len(self._tables[-1])

    @property
    def n_tables(self) -> int:
        return len(self._tables)

    def table_sizes(self) -> list[int]:
        """Patterns stored per table (per order with back-off, order 1 first)."""
        return [len(t) for t in self._tables]

    @property
    def return_range(self) -> float:
        """``G_max - G_min``, or 0 while fewer than two distinct returns have been seen."""
        return self.g_max - self.g_min if self.g_max > self.g_min else 0.0

    @property
    def g_mean(self) -> float:
        """``G_mean``: the mean of the episode returns added so far (0 before the first)."""
        return self.return_sum / self.n_episodes if self.n_episodes else 0.0

    @property
    def mean_score(self) -> float:
        """``c_bar``: the unweighted mean score over all stored patterns (0 when undefined)."""
        return self._mean_score(self._tables[-1])

    def mean_scores(self) -> list[float]:
        """``c_bar`` of each table (order 1 first with back-off)."""
        return [self._mean_score(t) for t in self._tables]

    def _mean_score(self, table: _Table) -> float:
        n = len(table)
        span = self.return_range
        if n == 0 or span == 0.0:
            return 0.0
        # prior * sum_w (at most the number of patterns) first, so that the product cannot overflow
        mean_a = table.sum_a / n if self.prior == 0.0 else (table.sum_a + self.prior * table.sum_w * self.g_mean) / n
        return min(1.0, max(0.0, (mean_a - self.g_min) / span))

    def _averages(self, s, c, found) -> np.ndarray:
        if self.prior == 0.0:
            return s / c
        return np.where(found, (s + self.prior * self.g_mean) / (c + self.prior), s / c)

    def _scores(self, s, c, found) -> np.ndarray:
        """``c_p = clip((A_p - G_min) / (G_max - G_min), 0, 1)``, 0 where absent or with no return range."""
        span = self.return_range
        if span == 0.0:
            return np.zeros(found.shape[0])
        return np.where(found, np.clip((self._averages(s, c, found) - self.g_min) / span, 0.0, 1.0), 0.0)

    def _find(self, keys, table: int = -1):
        return self._tables[table].lookup(np.ascontiguousarray(keys, dtype=np.uint64))

    def lookup(self, keys: np.ndarray, table: int = -1) -> tuple[np.ndarray, np.ndarray]:
        """Average return ``A_p`` of each key (0 where absent) and whether it is stored."""
        s, c, found = self._find(keys, table)
        return np.where(found, self._averages(s, c, found), 0.0), found

    def scores(self, keys: np.ndarray, table: int = -1) -> tuple[np.ndarray, np.ndarray]:
        """Reward confidence scores ``c_p`` in [0, 1] (0 where absent) and whether each key is stored."""
        s, c, found = self._find(keys, table)
        return self._scores(s, c, found), found

    def deltas(self, keys: np.ndarray, epsilon: float, baseline: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Reward deltas ``epsilon * (c_p - b)`` (0 for absent keys) and the found mask.

        ``b`` is ``c_bar`` (the paper), or ``baseline`` where given.
        """
        q = np.ascontiguousarray(keys, dtype=np.uint64)
        span = self.return_range
        t = self._tables[-1]
        k = t.kernels_for(q.shape[0]) if span != 0.0 else None
        if k is None:
            s, c, found = self._find(q)
            if span == 0.0 or not found.any():
                return np.zeros(found.shape[0]), found
            b = self.mean_score if baseline is None else baseline
            return np.where(found, epsilon * (self._scores(s, c, found) - b), 0.0), found
        b = self._mean_score(t) if baseline is None else baseline
        out, found = np.empty(q.shape[0]), np.empty(q.shape[0], bool)
        k.table_deltas(q, *t.main.kernel_args(), *t.recent.kernel_args(), self.prior, self.g_mean, self.g_min, span,
                       float(epsilon), float(b), out, found)  # fmt: skip
        return out, found

    # ----------------------------------------------------------------------------- updates
    def observe(self, keys: list[np.ndarray], episode_return: float, values: list[np.ndarray] | None = None,
                add: bool = True) -> list[tuple[np.ndarray, np.ndarray, float]]:  # fmt: skip
        """The scores, found masks and ``c_bar`` of each table's ``keys`` as the memory stands, then ADD/UPDATE.

        ``keys`` holds one array per table. Every occurrence of a key adds the episode's raw return,
        or, with ``values`` (one array per table, one value per key: the Q-value measurement), its own
        value, and the normalising range is that of the values. An episode without any full window
        still updates ``G_min`` / ``G_max``. With ``add=False`` nothing changes (a lookup only).
        """
        if len(keys) != len(self._tables):
            raise ValueError(f"give one key array per table: {len(self._tables)}, got {len(keys)}")
        g = float(episode_return)
        if not math.isfinite(g):
            raise ValueError(f"episode return must be finite, got {g!r}")
        if values is not None and self.prior != 0.0:
            raise ValueError("prior > 0 shrinks towards the mean episode return: it cannot score per-step values")
        prepared, out = [], []
        lo, hi = g, g
        if values is not None:  # the normalising range is that of the values
            flat = np.concatenate([np.asarray(v, dtype=np.float64).reshape(-1) for v in values])
            lo, hi = (float(flat.min()), float(flat.max())) if flat.size else (math.inf, -math.inf)
        for i, (table, k) in enumerate(zip(self._tables, keys, strict=True)):
            q = np.asarray(k, dtype=np.uint64)
            u, inv, cnt = np.unique(q, return_inverse=True, return_counts=True)
            if values is None:  # every occurrence adds the return: the sum per key is g * count
                total = g * cnt
            else:  # every occurrence adds its own value (the Q-value measurement)
                v = np.asarray(values[i], dtype=np.float64)
                if v.shape != q.shape or not np.isfinite(v).all():
                    raise ValueError(f"values must be finite with one per key, shape {q.shape}, got {v.shape}")
                total = np.bincount(inv, weights=v, minlength=u.shape[0])
            located = table.locate(u)
            s, c, found = table.gather(located)
            out.append((self._scores(s, c, found)[inv], found[inv], self._mean_score(table)))
            prepared.append((u, total, cnt, located))
        if not add:
            return out
        episode = self.n_episodes  # this episode's index, the last update of its patterns
        if self.capacity is not None and episode >= _MAX_EPISODES:
            raise ValueError(f"a bounded memory holds at most {_MAX_EPISODES} episodes; start a new memory")
        self.g_min = min(self.g_min, lo)
        self.g_max = max(self.g_max, hi)
        self.n_episodes += 1
        self.return_sum += g
        for table, (u, total, cnt, located) in zip(self._tables, prepared, strict=True):
            if u.shape[0]:
                table.add(u, total, cnt, located, self.prior, g if values is None else None, episode)
            if self.capacity is not None:
                table.evict(self.capacity, self.prior, episode)
        return out

    def add_episode(self, keys: np.ndarray, episode_return: float, values: np.ndarray | None = None) -> None:
        """ADD / UPDATE one table's keys (a single-table memory): see :meth:`observe`."""
        self.observe([keys], episode_return, None if values is None else [values])

    def revise_and_add(
        self, keys: np.ndarray, episode_return: float, epsilon: float, values: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``deltas(keys, epsilon)`` with the memory as it stands, then ``add_episode`` — in one pass.

        Returns the deltas and the found mask, exactly as :meth:`deltas` would before the update.
        """
        span = self.return_range
        ((score, found, c_bar),) = self.observe([keys], episode_return, None if values is None else [values])
        if span == 0.0 or not found.any():
            return np.zeros(found.shape[0]), found
        return np.where(found, float(epsilon) * (score - c_bar), 0.0), found

    def _merge(self) -> None:
        """Fold every table's recent run into its main run (done by itself as the recent runs grow)."""
        for t in self._tables:
            t.merge(self.prior)

    # ----------------------------------------------------------------------------- state
    def state(self) -> MemoryState:
        """A snapshot (copies) of the whole memory, in storage order."""
        return MemoryState(
            tables=tuple(t.state() for t in self._tables),
            g_min=self.g_min,
            g_max=self.g_max,
            n_episodes=self.n_episodes,
            return_sum=self.return_sum,
            baseline=self.baseline,
        )

    @classmethod
    def from_state(
        cls, state: MemoryState, prior: float = 0.0, copy: bool = True, capacity: int | None = None
    ) -> EpisodicMemory:
        """Rebuild a memory from a snapshot, checking that it is consistent.

        ``copy=False`` adopts the snapshot's arrays (they must not be used elsewhere afterwards).
        """
        tables = []
        for i, t in enumerate(state.tables):
            try:
                tables.append(_Table.from_state(t, copy))
            except ValueError as e:
                raise ValueError(f"table {i}: {e}") from None
        if not tables:
            raise ValueError("memory has no pattern table: the file is corrupt")
        for name in ("g_min", "g_max", "return_sum"):
            v = getattr(state, name)
            if not isinstance(v, int | float) or math.isnan(v) or (name == "return_sum" and not math.isfinite(v)):
                raise ValueError(f"{name} is {v!r}, not a number: the file is corrupt")
        unset = state.g_min == math.inf and state.g_max == -math.inf  # no return seen yet (and no score range)
        if not unset and not (math.isfinite(state.g_min) and math.isfinite(state.g_max)):
            raise ValueError(
                f"the return range [g_min, g_max] = [{state.g_min}, {state.g_max}] is not finite: the file is corrupt"
            )
        if any(len(t) for t in tables) and not (state.g_min <= state.g_max):
            raise ValueError("memory has patterns but no return range (g_min, g_max): the file is corrupt")
        n_ep = state.n_episodes
        if isinstance(n_ep, bool) or not isinstance(n_ep, int | np.integer) or not 0 <= n_ep <= _MAX_COUNT:
            raise ValueError(f"n_episodes is {n_ep!r}, not an integer in [0, 2^53]: the file is corrupt")
        if any(len(t) for t in tables) and n_ep < 1:
            raise ValueError("memory has patterns but n_episodes is 0: the file is corrupt")
        if unset and n_ep > 0:
            raise ValueError(f"n_episodes is {n_ep} but no return range was saved: the file is corrupt")
        # the behaviour baseline is a moving average of window scores, which lie in [0, 1] (SPEC 10.3)
        if state.baseline is not None and not 0.0 <= state.baseline <= 1.0:
            raise ValueError(
                f"baseline is {state.baseline!r}, outside [0, 1] (it averages window scores, which lie in [0, 1]): "
                "the file is corrupt"
            )
        bounded = {t.bounded for t in tables}
        if len(bounded) > 1 or (bounded == {True}) != (capacity is not None):
            raise ValueError("memory's bounded tables do not fit its capacity setting: the file is corrupt")
        if capacity is not None and any(len(t) > capacity for t in tables):
            raise ValueError(f"memory holds more patterns than its capacity {capacity}: the file is corrupt")
        for i, t in enumerate(tables):
            _check_table(t, i, prior, state.g_min, state.g_max, n_ep)
        m = cls(prior=prior, tables=len(tables), capacity=capacity)
        m._tables = tables
        m.g_min, m.g_max, m.n_episodes = float(state.g_min), float(state.g_max), int(state.n_episodes)
        m.return_sum = float(state.return_sum)
        m.baseline = None if state.baseline is None else float(state.baseline)
        return m

    def counts(self, table: int = -1) -> np.ndarray:
        """Occurrence counts ``eta_p`` of all stored patterns (for visit-density statistics)."""
        t = self._tables[table]
        c = np.concatenate([t.main.counts, t.recent.counts])
        return c[np.concatenate([t.main.last, t.recent.last]) >= 0] if t.bounded else c

    def visit_histogram(self, max_count: int = 10, table: int = -1) -> np.ndarray:
        """How many stored patterns were seen 1, 2, ..., ``max_count`` or more times (index i: i + 1 times)."""
        if max_count < 1:
            raise ValueError(f"max_count must be >= 1, got {max_count}")
        counts = self.counts(table)
        return np.bincount(np.minimum(counts, max_count), minlength=max_count + 1)[1:]

    @property
    def nbytes(self) -> int:
        """Bytes held by the memory's arrays."""
        return sum(t.main.nbytes + t.recent.nbytes for t in self._tables)

    def __repr__(self) -> str:
        return (
            f"EpisodicMemory(patterns={len(self)}, episodes={self.n_episodes}, "
            f"G_min={self.g_min:.6g}, G_max={self.g_max:.6g}, mean_score={self.mean_score:.4f})"
        )
