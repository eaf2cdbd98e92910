"""A plain, obviously correct NECSA (SPEC sections 2-6): tuples, dicts and loops, no numpy tricks.

The fast core is checked against this on many random episodes. Keep it boring.
"""

from __future__ import annotations

import math


class ReferenceNecsa:
    def __init__(self, low, high, grid, order, epsilon, projection=None):
        self.grid = grid
        self.order = order
        self.epsilon = epsilon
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
        self.low = low
        self.width = [((u - lo) / grid) or 1.0 for lo, u in zip(low, high, strict=True)]
        self.memory: dict[tuple, list] = {}  # pattern -> [sum of returns, count]
        self.g_min = math.inf
        self.g_max = -math.inf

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

    def score(self, pattern) -> float:
        s, n = self.memory[pattern]
        return min(1.0, max(0.0, (s / n - self.g_min) / (self.g_max - self.g_min)))

    def mean_score(self) -> float:
        if not self.memory or not self.g_max > self.g_min:
            return 0.0
        return sum(self.score(p) for p in self.memory) / len(self.memory)

    def process_episode(self, xs, rewards) -> list[float]:
        rewards = [float(r) for r in rewards]
        windows = self.windows(xs)
        revised = list(rewards)
        if self.g_max > self.g_min:
            c_bar = self.mean_score()
            for t, p in enumerate(windows):
                if p in self.memory:
                    revised[t] = rewards[t] + self.epsilon * (self.score(p) - c_bar)
        g = math.fsum(rewards)
        self.g_min = min(self.g_min, g)
        self.g_max = max(self.g_max, g)
        for p in windows:
            entry = self.memory.setdefault(p, [0.0, 0])
            entry[0] += g
            entry[1] += 1
        return revised
