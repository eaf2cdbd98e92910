"""What an adapter reports for each finished episode."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EpisodeRecord"]


@dataclass(frozen=True)
class EpisodeRecord:
    """What NECSA did with one finished episode (one row of a run's ``episodes.csv``)."""

    env: int
    length: int
    raw_return: float
    revised_return: float
    patterns: int
    mean_score: float
    hit_rate: float
    mean_abs_delta: float
    added: int = 0  # the buffer's add() calls when the episode ended (to place it among env steps)
