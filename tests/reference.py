"""A plain, obviously correct NECSA (SPEC sections 2-6, 8's score range, 10's variants): tuples, dicts and loops.

The fast core is checked against this on many random episodes. Keep it boring.
"""

from __future__ import annotations

import math


class ReferenceNecsa:
    def __init__(
        self,
        low,
        high,
        grid,
        order,
        epsilon,
        projection=None,
        score_range=None,
        grid_bounds=None,
        baseline="all",
        baseline_rate=0.05,
        form="additive",
        gamma=0.99,
        backoff=False,
        prior=0.0,
        capacity=None,
    ):
        self.grid = grid
        self.order = order
        self.epsilon = epsilon
        self.baseline, self.baseline_rate, self.form, self.gamma = baseline, baseline_rate, form, gamma
        self.backoff, self.prior, self.capacity = backoff, prior, capacity
        self.last: dict[int, dict[tuple, int]] = {}  # order -> pattern -> index of the episode that last updated it
        self.projection = None if projection is None else [list(row) for row in projection]
        low, high = list(low), list(high)
        if self.projection is not None:
            d = len(self.projection[0])
            zl, zh = [0.0] * d, [0.0] * d
            for j, row in enumerate(self.projection):
                for k in range(d):
                    a, b = row[k] * low[j], row[k] * high[j]
                    zl[k] += min(a, b)
                    zh[k] += max(a, b)
            low, high = zl, zh
        if grid_bounds is not None:  # explicit bounds of the gridded vectors (SPEC 12)
            low, high = list(grid_bounds[0]), list(grid_bounds[1])
        self.low = low
        self.width = [((u - lo) / grid) or 1.0 for lo, u in zip(low, high, strict=True)]
        self.orders = list(range(1, order + 1)) if backoff else [order]
        self.tables: dict[int, dict[tuple, list]] = {k: {} for k in self.orders}  # order -> pattern -> [sum, count]
        self.memory = self.tables[order]
        self.g_min, self.g_max = (math.inf, -math.inf) if score_range is None else score_range
        self.returns: list[float] = []
        self.b = None  # the behaviour baseline

    def cell(self, x_row) -> tuple:
        z = list(x_row)
        if self.projection is not None:
            z = [sum(x_row[j] * self.projection[j][k] for j in range(len(x_row))) for k in range(len(self.low))]
        cell = []
        for k, v in enumerate(z):
            i = math.floor((v - self.low[k]) / self.width[k])
            cell.append(min(max(i, 0), self.grid - 1))
        return tuple(cell)

    def windows(self, xs) -> list[tuple]:
        cells = [self.cell(row) for row in xs]
        return [tuple(cells[t : t + self.order]) for t in range(len(cells) - self.order + 1)]

    def key(self, pattern) -> int:
        """The core's 64-bit key of a pattern (exact mixed-radix cells, chained): only for SPEC 11's tie-break."""
        import numpy as np

        from necsa.core.hashing import pattern_keys

        cells = [sum(i * self.grid**d for d, i in enumerate(cell)) for cell in pattern]
        return int(pattern_keys(np.array(cells, dtype=np.uint64), len(pattern))[0])

    def average(self, pattern, order=None) -> float:
        s, n = self.tables[order or self.order][pattern]
        g_mean = sum(self.returns) / len(self.returns) if self.returns else 0.0
        return (s + self.prior * g_mean) / (n + self.prior)

    def score(self, pattern, order=None) -> float:
        a = self.average(pattern, order)
        return min(1.0, max(0.0, (a - self.g_min) / (self.g_max - self.g_min)))

    def mean_score(self, order=None) -> float:
        table = self.tables[order or self.order]
        if not table or not self.g_max > self.g_min:
            return 0.0
        return sum(self.score(p, order) for p in table) / len(table)

    def process_episode(self, xs, rewards) -> list[float]:
        rewards = [float(r) for r in rewards]
        cells = [self.cell(row) for row in xs]
        n = len(cells)
        defined = self.g_max > self.g_min
        # the window used at each step, its score and its order's mean score
        used = [None] * n
        for t in range(n):
            for k in sorted(self.orders, reverse=True):
                if t + k <= n and tuple(cells[t : t + k]) in self.tables[k]:
                    p = tuple(cells[t : t + k])
                    used[t] = (self.score(p, k), self.mean_score(k)) if defined else (0.0, 0.0)
                    break
        self.found = [u is not None for u in used]  # the steps whose window was found, for the hit rate
        found_scores = [u[0] for u in used if u is not None]
        revised = list(rewards)
        if defined and found_scores:
            if self.baseline == "episode":
                b = [sum(found_scores) / len(found_scores)] * n
            elif self.baseline == "behaviour":
                b = None if self.b is None else [self.b] * n
            else:
                b = [u[1] if u is not None else 0.0 for u in used]
            if b is not None:
                phi = [used[t][0] - b[t] if used[t] is not None else 0.0 for t in range(n)] + [0.0]
                for t in range(n):
                    if self.form == "potential":
                        revised[t] = rewards[t] + self.epsilon * (self.gamma * phi[t + 1] - phi[t])
                    else:
                        revised[t] = rewards[t] + self.epsilon * phi[t]
        g = math.fsum(rewards)
        self.g_min = min(self.g_min, g)
        self.g_max = max(self.g_max, g)
        self.returns.append(g)
        episode = len(self.returns) - 1
        for k in self.orders:
            last = self.last.setdefault(k, {})
            for t in range(n - k + 1):
                entry = self.tables[k].setdefault(tuple(cells[t : t + k]), [0.0, 0])
                entry[0] += g
                entry[1] += 1
                last[tuple(cells[t : t + k])] = episode
            if self.capacity is not None and len(self.tables[k]) > self.capacity:
                # SPEC 11: least recently updated first, then the smaller count, then the smaller key
                order = sorted(self.tables[k], key=lambda p: (last[p], self.tables[k][p][1], self.key(p)))
                for p in order[: len(self.tables[k]) - self.capacity]:
                    del self.tables[k][p]
                    del last[p]
        if self.baseline == "behaviour" and defined and found_scores:
            mean = sum(found_scores) / len(found_scores)
            self.b = mean if self.b is None else (1 - self.baseline_rate) * self.b + self.baseline_rate * mean
        return revised


def percentile(values, q) -> float:
    """numpy's default (linear) percentile, written out as numpy computes it, to the last bit: the
    index (n - 1) * (q / 100), and the interpolation from the nearer end (``b - (b - a) * (1 - t)``
    when t >= 0.5), so that a grid edge that falls exactly on a value falls the same way."""
    v = sorted(values)
    pos = (len(v) - 1) * (q / 100.0)
    lo = math.floor(pos)
    hi = min(lo + 1, len(v) - 1)
    t = pos - lo
    a, b = v[lo], v[hi]
    return b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t


def reference_calibrate(xs, low, high, grid, order, seed, target):
    """SPEC 12.2 with loops and dicts: (chosen dim, its grid bounds, [(dim, hit rate), ...])."""
    from necsa.core.abstraction import truncated_gaussian_projection

    dim_in = len(low)
    dims = [d for d in (24, 16, 12, 8, 6, 4, 3, 2) if d < dim_in]
    dims = [None, *dims] if dim_in <= 24 else [*dims, None]
    results = []
    for d in dims:
        if d is None:
            ref = ReferenceNecsa(low, high, grid, order, 0.0)
            bounds = (list(ref.low), [lo + w * grid for lo, w in zip(ref.low, ref.width, strict=True)])
        else:
            p = truncated_gaussian_projection(dim_in, d, seed).tolist()
            z = [[sum(row[j] * p[j][k] for j in range(dim_in)) for k in range(d)] for x in xs for row in x]
            bounds = ([percentile([v[k] for v in z], 1) for k in range(d)],
                      [percentile([v[k] for v in z], 99) for k in range(d)])  # fmt: skip
            ref = ReferenceNecsa(low, high, grid, order, 0.0, projection=p, grid_bounds=bounds)
        seen, hits, windows = set(), 0, 0
        for i, x in enumerate(xs):
            pats = ref.windows(x)
            if i > 0:
                hits += sum(1 for q in pats if q in seen)
                windows += len(pats)
            seen.update(pats)
        results.append((d, hits / windows if windows else 0.0, bounds))
    chosen = next((r for r in results if r[1] >= target), None)
    if chosen is None:
        best = max(r[1] for r in results)
        chosen = next(r for r in results if r[1] == best)
    return chosen[0], chosen[2], [(d, h) for d, h, _ in results]


class ReferenceAutoNecsa:
    """``projection_dim="auto"`` (SPEC 12): keep episodes until ``calibration_steps``, choose, replay."""

    def __init__(self, low, high, grid, order, epsilon, seed, target_hit_rate, calibration_steps, **variants):
        self.args = (list(low), list(high), grid, order, epsilon)
        self.seed, self.target, self.k, self.variants = seed, target_hit_rate, calibration_steps, variants
        self.kept: list = []
        self.inner = None
        self.choice = None

    def process_episode(self, xs, rewards) -> list[float]:
        if self.inner is not None:
            return self.inner.process_episode(xs, rewards)
        self.kept.append((xs, rewards))
        if sum(len(x) for x, _ in self.kept) >= self.k:
            low, high, grid, order, epsilon = self.args
            d, bounds, rates = reference_calibrate([x for x, _ in self.kept], low, high, grid, order, self.seed,
                                                   self.target)  # fmt: skip
            self.choice = (d, bounds, rates)
            from necsa.core.abstraction import truncated_gaussian_projection

            p = None if d is None else truncated_gaussian_projection(len(low), d, self.seed).tolist()
            self.inner = ReferenceNecsa(low, high, grid, order, epsilon, projection=p,
                                        grid_bounds=None if d is None else bounds, **self.variants)  # fmt: skip
            for x, r in self.kept:
                self.inner.process_episode(x, r)
        return [float(r) for r in rewards]
