"""What an adapter reports for each finished episode."""

from __future__ import annotations

from dataclasses import asdict, dataclass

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
    mean_delta: float = 0.0  # signed: a familiarity bonus shows as a positive mean
    positive_fraction: float = 0.0  # of the changed rewards, the fraction raised
    added: int = 0  # the buffer's add() calls when the episode ended (to place it among env steps)

    def to_dict(self) -> dict:
        """The record's fields by name (the columns of ``episodes.csv`` and a few more)."""
        return asdict(self)

    @classmethod
    def plain(cls, episode_return: float, length: int, env: int = 0) -> EpisodeRecord:
        """The record of a baseline's episode: no revision, so the revised return is the raw one."""
        g = float(episode_return)
        return cls(env=env, length=int(length), raw_return=g, revised_return=g, patterns=0, mean_score=0.0,
                   hit_rate=0.0, mean_abs_delta=0.0)  # fmt: skip

    @classmethod
    def of(cls, rev, necsa, env: int, added: int) -> EpisodeRecord:
        """The record of a :class:`~necsa.core.Revision` just processed by ``necsa``."""
        return cls(
            env=env,
            length=int(rev.revised.shape[0]),
            raw_return=rev.episode_return,
            revised_return=float(rev.revised.sum()),
            patterns=len(necsa.memory),
            mean_score=necsa.memory.mean_score,
            hit_rate=rev.hit_rate,
            mean_abs_delta=rev.mean_abs_delta,
            mean_delta=rev.mean_delta,
            positive_fraction=rev.positive_fraction,
            added=added,
        )
