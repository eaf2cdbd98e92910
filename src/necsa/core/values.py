"""What the core's functions share: the bound on the values it takes, their checks, and :class:`Revision`.

Its own module so that the core's modules (``necsa.py``, ``stream.py``) import it and not each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LIMIT", "Revision", "as_floats", "check_finite"]

# Largest magnitude of any value the core takes (x, bounds, rewards, returns, values, epsilon). Every sum
# the memory keeps is at most 2^63 times such a value, so nothing it computes can overflow.
LIMIT = 1e280


def as_floats(name: str, a) -> np.ndarray:
    """``a`` as a float64 array, or a ValueError naming it (strings, objects, ragged lists...)."""
    try:
        return np.asarray(a, dtype=np.float64)
    except OverflowError:  # a Python int beyond float range
        raise ValueError(f"{name} holds a number beyond float range (at most about 1.8e308; scale it down)") from None
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be an array of numbers: {e}") from None


def check_finite(name: str, a: np.ndarray) -> None:
    """Raise a ValueError naming the first step (and dimension) holding NaN, inf or a value beyond +-LIMIT."""
    bad = ~np.isfinite(a)
    what = "a non-finite value"
    if not bad.any():
        bad = np.abs(a) > LIMIT
        what = f"a value beyond +-{LIMIT:g} (scale it down)"
    if bad.any():
        where = np.argwhere(bad)[0]
        value = a[tuple(where)]
        if a.ndim == 1:
            raise ValueError(f"{name} holds {what} ({value}) at step {where[0]}")
        raise ValueError(f"{name} holds {what} ({value}) at step {where[0]}, dimension {where[1]}")


@dataclass(frozen=True)
class Revision:
    """What processing one episode did.

    :ivar revised: revised rewards, shape ``(T,)``.
    :ivar deltas: ``revised - rewards``, shape ``(T,)`` (0 for steps without a full window).
    :ivar keys: pattern key of the order-``m`` window starting at each step, shape ``(max(T - m + 1, 0),)``.
    :ivar found: whether each window's pattern was in memory before this episode: one per order-``m``
        window, or with back-off one per step (whether any order's window starting there was found).
    :ivar episode_return: undiscounted sum of the raw rewards (correctly rounded, ``math.fsum``).
    :ivar orders: the keys of every stored order (order 1 first with back-off; ``(keys,)`` without).
    :ivar window_score: the mean score ``s_t`` of the found windows (None when none was found or the
        scores were undefined): what the ``behaviour`` baseline averages.
    :ivar calibrated: set only on the episode that ended an ``auto`` calibration: the order-``m``
        keys of every calibration episode (this one last) with the chosen abstraction, so that a
        replay buffer can replace the keys it stored for them.
    """

    revised: np.ndarray
    deltas: np.ndarray
    keys: np.ndarray
    found: np.ndarray
    episode_return: float
    orders: tuple[np.ndarray, ...] = ()
    window_score: float | None = None
    calibrated: tuple[np.ndarray, ...] | None = None

    @property
    def hit_rate(self) -> float:
        """Fraction of the episode's windows whose pattern was already in memory (0 if none)."""
        return float(self.found.mean()) if self.found.shape[0] else 0.0

    @property
    def mean_abs_delta(self) -> float:
        """Mean absolute reward change over the episode's steps."""
        return float(np.abs(self.deltas).mean()) if self.deltas.shape[0] else 0.0

    @property
    def mean_delta(self) -> float:
        """Mean (signed) reward change over the episode's steps: the familiarity bias shows here."""
        return float(self.deltas.mean()) if self.deltas.shape[0] else 0.0

    @property
    def positive_fraction(self) -> float:
        """Of the steps whose reward was changed, the fraction changed upwards (0 if none was)."""
        changed = np.count_nonzero(self.deltas)
        return float(np.count_nonzero(self.deltas > 0) / changed) if changed else 0.0
