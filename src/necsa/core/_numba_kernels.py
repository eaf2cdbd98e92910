"""The numba kernels of the episodic memory's lookups (imported only by :func:`necsa.core._kernels.kernels`).

Module-level functions, so that numba's on-disk cache serves them (a closure's is missed each time).
"""

from __future__ import annotations

import numba
import numpy as np

njit = numba.njit(cache=True, nogil=True, boundscheck=False)


@njit
def _lower_bound(keys, n, q):
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) >> 1
        if keys[mid] < q:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit
def _find_one(padded, n, directory, shift, window, q):
    """Position of ``q`` in a run of ``n`` sorted keys (``padded[:n]``), or -1."""
    if n == 0:
        return -1
    if directory.shape[0]:
        start = directory[q >> shift]
        for j in range(window):
            if padded[start + j] == q:
                return start + j if start + j < n else -1
        return -1
    p = _lower_bound(padded, n, q)
    return p if p < n and padded[p] == q else -1


@njit
def run_find(q, padded, n, directory, shift, window, pos, hit):
    """``_Run.find``: positions (clipped to ``n - 1``, as numpy's) and presence of the keys ``q``."""
    for i in range(q.shape[0]):
        p = _find_one(padded, n, directory, shift, window, q[i])
        if p >= 0:
            pos[i], hit[i] = p, True
        else:
            hit[i] = False
            if directory.shape[0]:
                pos[i] = 0 if n == 0 else min(directory[q[i] >> shift], n - 1)
            else:
                pos[i] = 0 if n == 0 else min(_lower_bound(padded, n, q[i]), n - 1)


@njit
def _gather(q, m_keys, m_n, m_dir, m_shift, m_window, m_sums, m_counts,
                 r_keys, r_n, r_dir, r_shift, r_window, r_sums, r_counts, s, c, found):  # fmt: skip
    """``_Table.gather(locate(q))``: return sums (0 where absent), counts (1 where absent), presence.

    A pattern is found in the main run, else in the recent run, with a count above 0 (an evicted
    pattern that is still a tombstone has count 0). In passes over the batch, each with loads
    that do not wait on one another (directory, first key of each window, window scan, sums and
    counts), so that the cache misses of the 256 keys overlap instead of following one another."""
    m = q.shape[0]
    pos = np.empty(m, np.int64)
    if m_n and m_dir.shape[0]:
        for i in range(m):
            pos[i] = m_dir[q[i] >> m_shift]
        touch = np.uint64(0)
        for i in range(m):
            touch ^= m_keys[pos[i]]
        for i in range(m):
            key, p = q[i], pos[i]
            end = p + m_window
            while p < end and m_keys[p] < key:
                p += 1
            pos[i] = p if p < m_n and m_keys[p] == key else -1
    else:
        for i in range(m):
            pos[i] = _find_one(m_keys, m_n, m_dir, m_shift, m_window, q[i])
    for i in range(m):
        p = pos[i]
        if p >= 0:
            s[i], c[i] = m_sums[p], m_counts[p]
    for i in range(m):
        if pos[i] < 0:
            p = _find_one(r_keys, r_n, r_dir, r_shift, r_window, q[i])
            if p >= 0:
                s[i], c[i] = r_sums[p], r_counts[p]
            else:
                c[i] = 0
    for i in range(m):
        found[i] = c[i] > 0
        if not found[i]:
            s[i], c[i] = 0.0, 1


@njit
def table_gather(q, m_keys, m_n, m_dir, m_shift, m_window, m_sums, m_counts,
                 r_keys, r_n, r_dir, r_shift, r_window, r_sums, r_counts, s, c, found):  # fmt: skip
    _gather(q, m_keys, m_n, m_dir, m_shift, m_window, m_sums, m_counts,
            r_keys, r_n, r_dir, r_shift, r_window, r_sums, r_counts, s, c, found)  # fmt: skip


@njit
def table_deltas(q, m_keys, m_n, m_dir, m_shift, m_window, m_sums, m_counts,
                 r_keys, r_n, r_dir, r_shift, r_window, r_sums, r_counts,
                 prior, g_mean, g_min, span, epsilon, b, out, found):  # fmt: skip
    """``EpisodicMemory.deltas``: ``epsilon * (clip((A_p - G_min) / span, 0, 1) - b)`` where found, else 0."""
    s, c = np.empty(q.shape[0]), np.empty(q.shape[0], np.int64)
    _gather(q, m_keys, m_n, m_dir, m_shift, m_window, m_sums, m_counts,
            r_keys, r_n, r_dir, r_shift, r_window, r_sums, r_counts, s, c, found)  # fmt: skip
    for i in range(s.shape[0]):
        if found[i]:
            a = s[i] / c[i] if prior == 0.0 else (s[i] + prior * g_mean) / (c[i] + prior)
            x = (a - g_min) / span
            x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)
            out[i] = epsilon * (x - b)
        else:
            out[i] = 0.0
