"""Adaptive abstraction (SPEC section 12): choose the projection and its bounds so that patterns recur.

With ``projection_dim="auto"`` the core keeps the first ``calibration_steps`` steps' episodes (every
delta is 0 meanwhile). At the end of the episode that reaches them, each candidate abstraction is
tried on that data: no projection (the given bounds), then random projections to 24, 16, 12, 8, 6,
4, 3 and 2 dimensions, each projected dimension bounded by the 1st and 99th percentiles of its
calibration values. A candidate's *cross-episode hit rate* is the fraction of the order-``m``
windows of every calibration episode but the first whose pattern occurred in an earlier calibration
episode. The first candidate that reaches the target hit rate is chosen, else the one with the
highest rate (the first of those on a tie). Everything is vectorised over steps: one projection
and one sort of pattern keys per candidate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from necsa.core.abstraction import GridAbstraction, truncated_gaussian_projection
from necsa.core.hashing import pattern_keys

__all__ = ["CANDIDATE_DIMS", "Calibration", "Candidate", "calibrate", "candidate_dims", "cross_episode_hit_rate"]

CANDIDATE_DIMS = (24, 16, 12, 8, 6, 4, 3, 2)


def candidate_dims(in_dim: int) -> list[int | None]:
    """The candidates in the order they are tried: ``None`` (no projection) first when ``D <= 24``,
    else last; then every projection width of :data:`CANDIDATE_DIMS` below ``D``."""
    dims: list[int | None] = [d for d in CANDIDATE_DIMS if d < in_dim]
    return [None, *dims] if in_dim <= 24 else [*dims, None]


@dataclass(frozen=True)
class Candidate:
    """One candidate abstraction and what it achieved on the calibration data."""

    dim: int | None  # projection width, None for no projection
    hit_rate: float
    low: tuple[float, ...]  # bounds of the gridded (projected) vectors
    high: tuple[float, ...]

    def to_dict(self) -> dict:
        return {"dim": self.dim, "hit_rate": self.hit_rate, "low": list(self.low), "high": list(self.high)}


@dataclass(frozen=True)
class Calibration:
    """The outcome of a calibration: every candidate tried, and which was chosen."""

    candidates: tuple[Candidate, ...]
    chosen: int  # index into candidates
    target_hit_rate: float
    steps: int  # calibration steps used
    episodes: int

    @property
    def choice(self) -> Candidate:
        return self.candidates[self.chosen]

    @property
    def reason(self) -> str:
        """Why the choice was made, in one line (for run logs)."""
        c = self.choice
        name = "no projection" if c.dim is None else f"projection to {c.dim}"
        rates = ", ".join(f"{'none' if k.dim is None else k.dim}: {k.hit_rate:.3f}" for k in self.candidates)
        why = (
            f"the first candidate reaching the target hit rate {self.target_hit_rate:g}"
            if c.hit_rate >= self.target_hit_rate
            else f"no candidate reached the target {self.target_hit_rate:g}: the highest hit rate"
        )
        return (
            f"{name} (hit rate {c.hit_rate:.3f}), {why}, over {self.episodes} episodes / {self.steps} steps [{rates}]"
        )

    def to_dict(self) -> dict:
        return {
            "candidates": [c.to_dict() for c in self.candidates],
            "chosen": self.chosen,
            "chosen_dim": self.choice.dim,
            "target_hit_rate": self.target_hit_rate,
            "steps": self.steps,
            "episodes": self.episodes,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        cands = tuple(
            Candidate(
                dim=None if c["dim"] is None else int(c["dim"]),
                hit_rate=float(c["hit_rate"]),
                low=tuple(float(v) for v in c["low"]),
                high=tuple(float(v) for v in c["high"]),
            )
            for c in d["candidates"]
        )
        chosen = int(d["chosen"])
        if not 0 <= chosen < len(cands):
            raise ValueError(f"calibration chooses candidate {chosen} of {len(cands)}")
        return cls(cands, chosen, float(d["target_hit_rate"]), int(d["steps"]), int(d["episodes"]))


def cross_episode_hit_rate(keys: np.ndarray, episode: np.ndarray) -> float:
    """Of the windows of every episode but the first (``episode > 0``), the fraction whose key
    occurred in an earlier episode. ``episode`` is the non-decreasing episode index of each window."""
    later = episode > 0
    if not later.any():
        return 0.0
    _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    hit = episode[first][inv] < episode  # the key's first episode is an earlier one
    return float(hit[later].mean())


def abstraction_for(
    low: np.ndarray, high: np.ndarray, grid: int, seed: int, dim: int | None, bounds=None
) -> GridAbstraction:
    """The grid of one candidate: given bounds without projection, else the seed's projection to ``dim``
    with explicit ``bounds`` of the projected vectors."""
    if dim is None:
        return GridAbstraction(low, high, grid)
    p = truncated_gaussian_projection(low.shape[0], dim, seed)
    return GridAbstraction(low, high, grid, dim, seed, projection=p, grid_bounds=bounds)


def calibrate(
    xs: list[np.ndarray], low: np.ndarray, high: np.ndarray, grid: int, order: int, seed: int, target: float
) -> Calibration:
    """Try every candidate on the calibration episodes ``xs`` (each ``(T_i, D)``) and choose one."""
    lengths = np.array([x.shape[0] for x in xs], dtype=np.int64)
    x = np.concatenate(xs) if xs else np.zeros((0, low.shape[0]))
    n = x.shape[0]
    # the windows that lie inside one episode: start s of episode e with s + order <= end of e
    episode_of_step = np.repeat(np.arange(len(xs)), lengths)
    ends = np.cumsum(lengths)
    starts = np.arange(max(n - order + 1, 0))
    inside = starts + order <= ends[episode_of_step[starts]] if starts.size else np.zeros(0, bool)
    window_episode = episode_of_step[starts[inside]] if starts.size else np.zeros(0, np.int64)
    candidates = []
    for dim in candidate_dims(low.shape[0]):
        if dim is None:
            ab = abstraction_for(low, high, grid, seed, None)
            lo, hi = ab.cell_low, ab.cell_high
        else:
            p = truncated_gaussian_projection(low.shape[0], dim, seed)
            z = x @ p
            lo, hi = np.percentile(z, [1, 99], axis=0) if n else (np.zeros(dim), np.ones(dim))
            ab = GridAbstraction(low, high, grid, dim, seed, projection=p, grid_bounds=(lo, hi))
        keys = pattern_keys(ab.cell_keys(x), order)[inside] if n >= order else np.zeros(0, np.uint64)
        rate = cross_episode_hit_rate(keys, window_episode)
        candidates.append(Candidate(dim, rate, tuple(map(float, lo)), tuple(map(float, hi))))
    rates = np.array([c.hit_rate for c in candidates])
    reach = np.flatnonzero(rates >= target)
    chosen = int(reach[0]) if reach.size else int(np.argmax(rates))
    return Calibration(tuple(candidates), chosen, float(target), int(n), len(xs))
