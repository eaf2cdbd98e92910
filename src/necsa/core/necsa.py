"""The NECSA core: abstraction, patterns, episodic memory and reward revision in one object."""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from necsa.core.abstraction import PROJECTION_RULES, GridAbstraction
from necsa.core.calibration import Calibration, abstraction_for, calibrate
from necsa.core.hashing import pattern_keys
from necsa.core.memory import EpisodicMemory, MemoryState, TableState
from necsa.core.stream import EpisodeStream
from necsa.core.values import LIMIT, Revision, as_floats, check_finite
from necsa.io import atomic_savez, open_regular

__all__ = ["Necsa", "NecsaConfig", "Revision", "FORMAT_VERSION", "BASELINES", "FORMS", "PROJECTION_RULES"]

BASELINES = ("all", "behaviour", "episode")  # SPEC 10.3
FORMS = ("additive", "potential")  # SPEC 10.5
# settings that change how rewards are revised but not what the memory holds (a saved memory may
# be loaded into a core that differs in them)
_REVISION_ONLY = ("epsilon", "baseline", "baseline_rate", "form", "gamma")

# 2: settings of SPEC 8-10 in the config; 3: projection_rule. Earlier versions load with the defaults
FORMAT_VERSION = 3
_READABLE_VERSIONS = (1, 2, 3)
_MAX_PRIOR = 1e12  # pseudo-occurrences
_FORMAT_NAME = "necsa-core"


def _as_keys(keys) -> np.ndarray:
    """Pattern keys as a 1-D uint64 array, or a ValueError (floats, negatives, text are no keys)."""
    if type(keys) is np.ndarray and keys.dtype == np.uint64 and keys.ndim == 1:  # the replay buffers' fast path
        return keys
    a = np.asarray(keys)
    if a.ndim != 1 or not (a.dtype == np.uint64 or (np.issubdtype(a.dtype, np.integer) and (a >= 0).all())):
        raise ValueError(
            f"keys must be a 1-D array of uint64 pattern keys (from Necsa.keys), got dtype {a.dtype}, shape {a.shape}"
        )
    return a.astype(np.uint64, copy=False)


def _is_integer(v) -> bool:
    """An int (or numpy integer, or a float with an integral value), not a bool."""
    if isinstance(v, bool | np.bool_):
        return False
    if isinstance(v, int | np.integer):
        return True
    return isinstance(v, float | np.floating) and math.isfinite(v) and float(v).is_integer()


def _real(name: str, v) -> float:
    """``v`` as a finite float, or a ValueError naming the setting."""
    try:
        ok = not isinstance(v, bool) and isinstance(v, int | float | np.integer | np.floating) and math.isfinite(v)
    except OverflowError:  # a Python int beyond float range
        ok = False
    if not ok:
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return float(v)


class _OneThread:
    """A core's guard against use from two threads at once (the core is single-threaded).

    Entering it from a second thread while another thread is inside raises ``RuntimeError`` at once,
    before anything changes; the thread inside may enter again (``process_episode`` calls ``process``).
    """

    __slots__ = ("_lock", "_owner", "_depth")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._owner: int | None = None
        self._depth = 0

    def __enter__(self) -> _OneThread:
        me = threading.get_ident()
        if self._owner == me:
            self._depth += 1
            return self
        if not self._lock.acquire(blocking=False):
            raise RuntimeError(
                "this Necsa core is in use by another thread: a core is single-threaded, so give each thread "
                "its own core or serialise the calls with a lock (nothing was changed)"
            )
        self._owner, self._depth = me, 1
        return self

    def __exit__(self, *exc) -> None:
        self._depth -= 1
        if not self._depth:
            self._owner = None
            self._lock.release()


def _one_thread(method):
    """Run a :class:`Necsa` method inside the core's :class:`_OneThread` guard."""

    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        with self._guard:
            return method(self, *args, **kwargs)

    return guarded


@dataclass(frozen=True)
class NecsaConfig:
    """Settings of a NECSA core, validated at construction.

    :param low: per-dimension lower bounds of the abstracted vector ``x`` (before projection).
    :param high: per-dimension upper bounds; must exceed ``low`` everywhere.
    :param grid: intervals per dimension ``N`` (``>= 2``).
    :param order: pattern length ``m`` in steps (``>= 1``).
    :param epsilon: revision multiplier (``>= 0``); ``r_hat = r + epsilon * (c_p - c_bar)``.
    :param projection_dim: project ``x`` to this many dimensions first (``None``: no projection), or
        ``"auto"``: choose the projection and its bounds on the first ``calibration_steps`` steps
        so that patterns recur at ``target_hit_rate`` (SPEC section 12).
    :param seed: seed of the projection matrix.
    :param projection_rule: how a fixed ``projection_dim`` projection is drawn and bounded (SPEC 2):
        ``"gaussian"`` (the paper: truncated-Gaussian entries, interval-arithmetic bounds) or
        ``"uniform"`` (the authors' DrQ-v2 fork: U(-1, 1) entries, the bounds spanned by the images of
        ``low`` and ``high``, about 7x narrower per dimension for 50 features in [-1, 1]).
    :param target_hit_rate: the cross-episode hit rate the ``auto`` calibration aims for, in ``(0, 1]``.
    :param calibration_steps: steps kept for the ``auto`` calibration (every delta is 0 until then).
    :param score_range: ``None`` (the paper: ``G_min``/``G_max`` are the smallest and largest
        returns seen) or ``(lo, hi)`` with ``lo < hi`` (the authors' code: the range starts at
        ``[lo, hi]`` and only widens), SPEC section 8.
    :param baseline: what a window's score is compared with (SPEC 10.3): ``"all"`` (the paper:
        ``c_bar`` of all stored patterns), ``"behaviour"`` (a moving average of the agent's own
        episodes' mean scores), ``"episode"`` (the mean score of this episode's found windows).
    :param baseline_rate: the rate ``beta`` in ``(0, 1]`` of the ``behaviour`` moving average.
    :param form: ``"additive"`` (the paper: ``delta_t = epsilon Phi_t``) or ``"potential"``
        (``delta_t = epsilon (gamma Phi_{t+1} - Phi_t)``, potential-based shaping), SPEC 10.5.
    :param gamma: the discount of the ``potential`` form (pass the learner's discount).
    :param backoff: keep the patterns of every order ``1..m`` and revise each step by the longest
        one in memory (SPEC 10.1).
    :param prior: ``n0 >= 0`` pseudo-occurrences at the mean return: ``A_p = (E_p + n0 G_mean) /
        (eta_p + n0)`` (SPEC 10.2).
    :param capacity: ``None`` (unbounded) or the most patterns the memory holds (per order with
        back-off); the least recently updated are evicted after each episode (SPEC 11).
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    grid: int = 5
    order: int = 3
    epsilon: float = 1.0
    projection_dim: int | str | None = None
    seed: int = 0
    score_range: tuple[float, float] | None = None
    target_hit_rate: float = 0.2
    calibration_steps: int = 10_000
    baseline: str = "all"
    baseline_rate: float = 0.05
    form: str = "additive"
    gamma: float = 0.99
    backoff: bool = False
    prior: float = 0.0
    capacity: int | None = None
    projection_rule: str = "gaussian"
    dim: int = field(init=False)

    def __post_init__(self) -> None:
        low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        if low.shape != high.shape:
            raise ValueError(f"low has {low.shape[0]} dimensions but high has {high.shape[0]}: give one bound each")
        if low.shape[0] == 0:
            raise ValueError("low and high are empty: give one bound per dimension of x")
        for name, b in (("low", low), ("high", high)):
            bad = np.flatnonzero(~np.isfinite(b) | (np.abs(b) > LIMIT))
            if bad.size:
                raise ValueError(
                    f"{name}[{bad[0]}] is {b[bad[0]]}: every bound must be finite "
                    f"and within +-{LIMIT:g} (give explicit bounds for unbounded dimensions)"
                )
        bad = np.flatnonzero(low >= high)
        if bad.size:
            k = bad[0]
            raise ValueError(f"low[{k}] = {low[k]} is not below high[{k}] = {high[k]}: each low must be < its high")
        if not _is_integer(self.grid) or self.grid < 2 or self.grid > 2**31:
            raise ValueError(f"grid must be an integer >= 2 (intervals per dimension), got {self.grid!r}")
        if not _is_integer(self.order) or self.order < 1 or self.order > 2**31:
            raise ValueError(f"order must be an integer >= 1 (steps per pattern), got {self.order!r}")
        try:
            eps = _real("epsilon", self.epsilon)
        except ValueError:
            eps = math.nan
        if not 0 <= eps <= LIMIT:
            raise ValueError(f"epsilon must be a finite number >= 0 (at most {LIMIT:g}), got {self.epsilon!r}")
        pd = self.projection_dim
        if pd is not None and pd != "auto" and (isinstance(pd, bool) or not isinstance(pd, int | np.integer) or pd < 1):
            raise ValueError(f"projection_dim must be None or an integer >= 1 (or 'auto'), got {pd!r}")
        if pd is not None and pd != "auto" and pd > low.shape[0]:
            raise ValueError(
                f"projection_dim must be None or an integer >= 1 and at most the {low.shape[0]} dimensions of x "
                f"(a projection reduces them), got {pd!r}"
            )
        if self.projection_rule not in PROJECTION_RULES:
            raise ValueError(
                f"projection_rule must be one of {', '.join(PROJECTION_RULES)}, got {self.projection_rule!r}"
            )
        if self.projection_rule != "gaussian" and (pd is None or pd == "auto"):
            raise ValueError(
                f"projection_rule={self.projection_rule!r} draws and bounds a fixed projection: give an integer "
                f"projection_dim (got {pd!r}), or leave projection_rule at 'gaussian'"
            )
        target = _real("target_hit_rate", self.target_hit_rate)
        if not 0.0 < target <= 1.0:
            raise ValueError(f"target_hit_rate must be in (0, 1] (a fraction of windows), got {target!r}")
        object.__setattr__(self, "target_hit_rate", target)
        k = self.calibration_steps
        if _is_integer(k) and k > 2**53:
            raise ValueError(f"calibration_steps must be at most 2^53, got {k!r}")
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
            raise ValueError(f"calibration_steps must be an integer >= 1, got {k!r}")
        object.__setattr__(self, "calibration_steps", int(k))
        if self.score_range is not None:
            try:
                lo, hi = (float(v) for v in self.score_range)
            except (TypeError, ValueError, OverflowError):
                raise ValueError(
                    f"score_range must be None or a pair (lo, hi) of numbers, got {self.score_range!r}"
                ) from None
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi and max(abs(lo), abs(hi)) <= LIMIT):
                raise ValueError(f"score_range must be a pair (lo, hi) of finite numbers with lo < hi, got {lo}, {hi}")
            object.__setattr__(self, "score_range", (lo, hi))
        if self.baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {', '.join(BASELINES)}, got {self.baseline!r}")
        if self.form not in FORMS:
            raise ValueError(f"form must be one of {', '.join(FORMS)}, got {self.form!r}")
        rate = _real("baseline_rate", self.baseline_rate)
        if not 0.0 < rate <= 1.0:
            raise ValueError(f"baseline_rate must be in (0, 1] (the behaviour moving average's rate), got {rate!r}")
        gamma = _real("gamma", self.gamma)
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1] (the learner's discount), got {gamma!r}")
        if not isinstance(self.backoff, bool | np.bool_):
            raise ValueError(f"backoff must be True or False, got {self.backoff!r}")
        prior = _real("prior", self.prior)
        if not 0 <= prior <= _MAX_PRIOR:
            raise ValueError(
                f"prior must be a finite number >= 0 (pseudo-occurrences n0, at most {_MAX_PRIOR:g}), got {prior!r}"
            )
        if self.capacity is not None and (not _is_integer(self.capacity) or not 1 <= self.capacity <= 2**62):
            raise ValueError(
                f"capacity must be None (unbounded) or an integer >= 1 (patterns kept), got {self.capacity!r}"
            )
        if self.capacity is not None:
            object.__setattr__(self, "capacity", int(self.capacity))
        for name, v in (("baseline_rate", rate), ("gamma", gamma), ("prior", prior), ("backoff", bool(self.backoff))):
            object.__setattr__(self, name, v)
        object.__setattr__(self, "low", tuple(float(v) for v in low))
        object.__setattr__(self, "high", tuple(float(v) for v in high))
        object.__setattr__(self, "grid", int(self.grid))
        object.__setattr__(self, "order", int(self.order))
        object.__setattr__(self, "epsilon", float(self.epsilon))
        if not _is_integer(self.seed) or not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be an integer in [0, 2^63), got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        if self.projection_dim is not None and self.projection_dim != "auto":
            object.__setattr__(self, "projection_dim", int(self.projection_dim))
        object.__setattr__(self, "dim", int(low.shape[0]))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["low"], d["high"] = list(self.low), list(self.high)
        if self.score_range is not None:
            d["score_range"] = list(self.score_range)
        del d["dim"]
        return d


class Necsa:
    """NECSA for any agent: abstract, key, revise, remember (SPEC sections 1-6).

    >>> core = Necsa(low=[-1, -1], high=[1, 1], grid=4, order=2, epsilon=1.0)
    >>> x = np.random.default_rng(0).uniform(-1, 1, (50, 2))
    >>> revised = core.process_episode(x, np.ones(50))  # memory was empty: nothing changes
    >>> len(core.memory) > 0
    True

    :param low: per-dimension lower bounds of ``x`` (before any projection).
    :param high: per-dimension upper bounds of ``x``.
    :param grid: intervals per dimension ``N`` (``>= 2``).
    :param order: pattern length ``m`` (``>= 1``).
    :param epsilon: revision multiplier (``>= 0``), with no hidden factor (SPEC section 6).
    :param projection_dim: project ``x`` to this many dimensions first (``None``: no projection),
        or ``"auto"``: choose the projection on the first ``calibration_steps`` steps so that
        patterns recur at ``target_hit_rate`` (SPEC 12; keyword settings of the same names).
    :param seed: seed of the projection matrix.
    :param score_range: ``None`` (returns seen) or ``(lo, hi)``, the initial return range (SPEC 8).
    :param baseline, baseline_rate, form, gamma, backoff, prior: the variants of SPEC section 10
        (keyword only; the defaults are the paper's method), see :class:`NecsaConfig`.
    :param capacity: bound the memory to this many patterns, least recently updated evicted (SPEC 11).
    :param projection_rule: ``"gaussian"`` (the paper) or ``"uniform"`` (the authors' DrQ-v2 fork): how
        a fixed projection is drawn and bounded, see :class:`NecsaConfig` and SPEC 2.

    A core is single-threaded: feed it from one thread (or serialise the calls). Its methods that
    read or change the memory (``process``, ``revise``, ``add``, ``deltas``, ``save``,
    ``load_memory``, a stream's ``step``) raise ``RuntimeError``, changing nothing, when called while
    another thread is inside one of them.
    """

    def __init__(
        self,
        low,
        high,
        grid: int = 5,
        order: int = 3,
        epsilon: float = 1.0,
        projection_dim: int | str | None = None,
        seed: int = 0,
        score_range: tuple[float, float] | None = None,
        *,
        target_hit_rate: float = 0.2,
        calibration_steps: int = 10_000,
        baseline: str = "all",
        baseline_rate: float = 0.05,
        form: str = "additive",
        gamma: float = 0.99,
        backoff: bool = False,
        prior: float = 0.0,
        capacity: int | None = None,
        projection_rule: str = "gaussian",
        _projection: np.ndarray | None = None,
    ) -> None:
        self.config = NecsaConfig(
            low=tuple(as_floats("low", low).reshape(-1)),
            high=tuple(as_floats("high", high).reshape(-1)),
            grid=grid,
            order=order,
            epsilon=epsilon,
            projection_dim=projection_dim,
            seed=seed,
            score_range=score_range,
            target_hit_rate=target_hit_rate,
            calibration_steps=calibration_steps,
            baseline=baseline,
            baseline_rate=baseline_rate,
            form=form,
            gamma=gamma,
            backoff=backoff,
            prior=prior,
            capacity=capacity,
            projection_rule=projection_rule,
        )
        c = self.config
        self._guard = _OneThread()
        self.calibration: Calibration | None = None  # the auto abstraction's choice, once made
        self._calibration_data: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] | None = None
        if c.projection_dim == "auto":  # until calibrated: the given bounds, no projection (keys unused)
            self.abstraction = GridAbstraction(np.asarray(c.low), np.asarray(c.high), c.grid)
            self._calibration_data = []
        else:
            self.abstraction = GridAbstraction(
                np.asarray(c.low),
                np.asarray(c.high),
                c.grid,
                c.projection_dim,
                c.seed,
                projection=_projection,
                projection_rule=c.projection_rule,
            )
        self.memory = EpisodicMemory(c.score_range, c.prior, tables=c.order if c.backoff else 1, capacity=c.capacity)

    # ------------------------------------------------------------------ settings
    @property
    def dim(self) -> int:
        """Width ``D`` of the vectors ``x`` this core takes."""
        return self.config.dim

    @property
    def order(self) -> int:
        return self.config.order

    @property
    def epsilon(self) -> float:
        return self.config.epsilon

    @epsilon.setter
    def epsilon(self, value: float) -> None:
        """Change epsilon in place (the memory does not depend on it)."""
        d = self.config.to_dict()
        d["epsilon"] = value
        self.config = NecsaConfig(**d)

    # ------------------------------------------------------------------ the method
    def _check_x(self, x) -> np.ndarray:
        x = as_floats("x", x)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(
                f"x must have shape (T, {self.dim}) (one row per step, {self.dim} values each), got {x.shape}"
            )
        check_finite("x", x)
        return x

    def keys(self, x) -> np.ndarray:
        """Pattern keys of every full window of ``x`` (shape ``(max(T - m + 1, 0),)``, uint64)."""
        x = self._check_x(x)
        return pattern_keys(self.abstraction.cell_keys(x), self.order)

    def cell_keys(self, x) -> np.ndarray:
        """Grid-cell key of each step of ``x`` (shape ``(T,)``, uint64)."""
        return self.abstraction.cell_keys(self._check_x(x))

    def check_lookup(self) -> None:
        """Raise a ValueError naming the setting if revising single windows (:meth:`deltas`) cannot work.

        The ``sample`` replay-buffer mode and the online wrapper look windows up one at a time, with
        no whole episode: the ``episode`` baseline, the ``potential`` form and back-off need one.
        """
        c = self.config
        if getattr(self, "_lookup_checked", None) is c:  # the config is frozen: one check per config
            return
        for bad, name in (
            (c.baseline == "episode", "baseline='episode' (the mean over the whole episode)"),
            (c.form == "potential", "form='potential' (the next step's window)"),
            (c.backoff, "backoff=True (the windows of every order)"),
        ):
            if bad:
                raise ValueError(
                    f"{name} needs the whole episode at revision time: revise whole episodes "
                    "(process / the 'episode' revision mode) or leave the setting at its default"
                )
        self._lookup_checked = c

    @_one_thread
    def deltas(self, keys) -> np.ndarray:
        """Batch lookup for replay buffers: ``epsilon * (c_p - b)`` per key, 0 for unknown keys.

        ``b`` is ``c_bar`` (``baseline="all"``) or the behaviour baseline (0 deltas while it is unset).
        """
        self.check_lookup()
        keys = _as_keys(keys)
        if self.config.baseline == "behaviour":
            if self.memory.baseline is None:
                return np.zeros(keys.shape[0])
            return self.memory.deltas(keys, self.epsilon, baseline=self.memory.baseline)[0]
        return self.memory.deltas(keys, self.epsilon)[0]

    def _episode(self, x, rewards, values=None):
        """Checked ``x`` and rewards, the keys of each stored order, the return, and the window values per order."""
        x = self._check_x(x)
        r = as_floats("rewards", rewards)
        if r.ndim != 1 or r.shape[0] != x.shape[0]:
            raise ValueError(f"rewards must have shape ({x.shape[0]},) to match x, got {r.shape}")
        if r.shape[0] == 0:
            raise ValueError("the episode is empty (T = 0): an episode needs at least one step")
        check_finite("rewards", r)
        g = math.fsum(r.tolist())
        if abs(g) > LIMIT:
            raise ValueError(f"the rewards sum to {g:g}, beyond +-{LIMIT:g}: scale the rewards down")
        m = self.order
        ks = range(1, m + 1) if self.config.backoff else (m,)
        cells = self.abstraction.cell_keys(x)
        keys = [pattern_keys(cells, k) for k in ks]
        window_values = None
        if values is not None:
            v = as_floats("values", values)
            if v.shape != r.shape:
                raise ValueError(f"values must have shape {r.shape} (one per step), got {v.shape}")
            check_finite("values", v)
            if self.config.prior:
                raise ValueError("prior > 0 shrinks towards the mean return: it cannot be used with values (measure q)")
            c = np.concatenate([[0.0], np.cumsum(v)])
            window_values = [(c[k:] - c[:-k]) / k if v.shape[0] >= k else np.zeros(0) for k in ks]
        return x, r, keys, g, window_values

    def _revise(self, r, keys, g, window_values, add: bool) -> Revision:
        """SPEC sections 6 and 10: the deltas of one episode from the memory as it stands, then ADD/UPDATE."""
        c = self.config
        memory = self.memory
        defined = memory.return_range > 0.0  # scores are undefined before two distinct returns
        looked = memory.observe(keys, g, window_values, add=add)
        t_len = r.shape[0]
        # the window used at each step: the longest order in memory (back-off), else order m's
        score = np.zeros(t_len)
        found = np.zeros(t_len, bool)
        base = np.zeros(t_len)  # c_bar of the order used
        for sc, fd, c_bar in looked:
            n = fd.shape[0]
            score[:n] = np.where(fd, sc, score[:n])
            base[:n] = np.where(fd, c_bar, base[:n])
            found[:n] |= fd
        deltas = np.zeros(t_len)
        if defined and found.any():
            if c.baseline == "all":
                b = base
            elif c.baseline == "episode":
                b = score[found].mean()
            else:
                b = memory.baseline
            if b is not None:
                phi = np.where(found, score - b, 0.0)
                if c.form == "additive":
                    deltas = c.epsilon * phi
                else:  # potential-based: epsilon * (gamma * Phi_{t+1} - Phi_t), Phi_T = 0
                    deltas = c.epsilon * (c.gamma * np.append(phi[1:], 0.0) - phi)
        rev = Revision(
            revised=r + deltas,
            deltas=deltas,
            keys=keys[-1],
            found=found if c.backoff else looked[-1][1],
            episode_return=g,
            orders=tuple(keys),
            window_score=float(score[found].mean()) if defined and found.any() else None,
        )
        if add:
            self._move_baseline(rev)
        return rev

    def _move_baseline(self, rev: Revision) -> None:
        """The ``behaviour`` baseline after an episode (SPEC 10.3): its first mean score, then an EMA."""
        if self.config.baseline != "behaviour" or rev.window_score is None:
            return
        b, beta = self.memory.baseline, self.config.baseline_rate
        self.memory.baseline = rev.window_score if b is None else (1.0 - beta) * b + beta * rev.window_score

    @_one_thread
    def revise(self, x, rewards) -> Revision:
        """Revise one finished episode with the current memory, without adding it to the memory.

        While an ``auto`` abstraction calibrates, the memory is empty and every delta is 0; use
        :meth:`process` then (it keeps the episode for the calibration).
        """
        _, r, keys, g, _ = self._episode(x, rewards)
        return self._revise(r, keys, g, None, add=False)

    @_one_thread
    def add(self, revision: Revision) -> None:
        """Add an episode, as returned by :meth:`revise`, to the memory (and move the behaviour baseline)."""
        if self.calibrating:
            raise ValueError(
                "the auto abstraction is calibrating: its episodes must be kept whole, so use process(x, rewards)"
            )
        orders = revision.orders or (revision.keys,)
        self.memory.observe(list(orders), revision.episode_return)
        self._move_baseline(revision)

    @property
    def calibrating(self) -> bool:
        """Whether an ``auto`` abstraction is still collecting its calibration steps (deltas are 0)."""
        return self._calibration_data is not None

    def _calibrate_with(self, x, r, keys, g, values) -> Revision:
        """Keep one episode for the calibration; at the end of the one that reaches the steps, calibrate.

        Every delta is 0. The keys are those of the provisional grid (the given bounds), or, on the
        episode that ends the calibration, those of the chosen abstraction.
        """
        data = self._calibration_data
        data.append((x.copy(), r.copy(), None if values is None else np.array(values, dtype=np.float64)))
        calibrated = None
        if sum(d[0].shape[0] for d in data) >= self.config.calibration_steps:
            calibrated = self._finish_calibration()
        top = keys[-1] if calibrated is None else calibrated[-1]
        t_len = r.shape[0]
        found = np.zeros(t_len if self.config.backoff else top.shape[0], bool)
        return Revision(r.copy(), np.zeros(t_len), top, found, g, orders=(top,), calibrated=calibrated)

    def _finish_calibration(self) -> tuple[np.ndarray, ...]:
        """SPEC 12.2-3: choose the abstraction, then build the memory by replaying the calibration episodes."""
        c = self.config
        data, self._calibration_data = self._calibration_data, None
        low, high = np.asarray(c.low), np.asarray(c.high)
        cal = calibrate([d[0] for d in data], low, high, c.grid, c.order, c.seed, c.target_hit_rate)
        choice = cal.choice
        self.abstraction = abstraction_for(low, high, c.grid, c.seed, choice.dim, (choice.low, choice.high))
        self.calibration = cal
        replayed = []
        for x, r, v in data:  # their revisions are past: only the memory (and baseline) is built
            _, rr, keys, g, wv = self._episode(x, r, v)
            self._revise(rr, keys, g, wv, add=True)
            replayed.append(keys[-1])
        return tuple(replayed)

    @_one_thread
    def process(self, x, rewards, values=None) -> Revision:
        """Revise one finished episode with the memory as it stood before it, then add it.

        Same result as ``rev = revise(x, rewards); add(rev)``, in one pass over the memory.

        :param values: optional, shape ``(T,)``: a measure of each step (the critic's Q(s_t, a_t) in
            the paper's Q-value ablation). A pattern is then scored by the average value of its
            concrete steps (each window adds the mean of ``values[t:t+m]``) instead of by the
            episode's return, normalised by the range of those window values.
        """
        x, r, keys, g, window_values = self._episode(x, rewards, values)
        if self.calibrating:
            return self._calibrate_with(x, r, keys, g, values)
        return self._revise(r, keys, g, window_values, add=True)

    def process_episode(self, x, rewards) -> np.ndarray:
        """Revised rewards ``(T,)`` of one finished episode; the episode is then added to the memory.

        :param x: abstracted vectors, shape ``(T, D)``.
        :param rewards: raw rewards, shape ``(T,)``.
        """
        return self.process(x, rewards).revised

    def stream(self, n_envs: int) -> EpisodeStream:
        """A :class:`~necsa.core.stream.EpisodeStream` feeding this core from ``n_envs`` environments."""
        return EpisodeStream(self, n_envs)

    # ------------------------------------------------------------------ saving
    @_one_thread
    def save(self, path: str | os.PathLike) -> Path:
        """Write config and memory to one ``.npz`` file, atomically (temporary file, then rename)."""
        return atomic_savez(Path(path), self._saved_arrays())

    def __reduce__(self):
        """Pickling (``copy.deepcopy``, multiprocessing, Ray, and Stable-Baselines3's ``model.save``,
        which pickles ``replay_buffer_kwargs``) goes through the saved format: the pickle holds the
        bytes :meth:`save` would write, and unpickling reads them as :meth:`load` does, checks
        included (numpy without pickle)."""
        with self._guard:
            buffer = io.BytesIO()
            np.savez(buffer, **self._saved_arrays())
        return _unpickle, (buffer.getvalue(),)

    def _saved_arrays(self) -> dict[str, np.ndarray]:
        """What :meth:`save` writes: the arrays of the memory and projection, and ``meta`` (JSON)."""
        st = self.memory.state()
        meta = {
            "format": _FORMAT_NAME,
            "version": FORMAT_VERSION,
            "config": self.config.to_dict(),
            "g_min": st.g_min if math.isfinite(st.g_min) else None,
            "g_max": st.g_max if math.isfinite(st.g_max) else None,
            "n_episodes": st.n_episodes,
            "return_sum": st.return_sum,
            "baseline": st.baseline,
            # one entry per table (order 1 first with back-off); arrays keys/sums/counts for the last
            # table, keys_K/sums_K/counts_K for table K of the others
            "tables": [
                {"main_size": t.main_size, "sum_of_averages": t.sum_of_averages, "sum_of_weights": t.sum_of_weights}
                for t in st.tables
            ],
        }
        arrays: dict[str, np.ndarray] = {}
        for i, t in enumerate(st.tables):
            suffix = "" if i == len(st.tables) - 1 else f"_{i}"
            arrays.update({f"keys{suffix}": t.keys, f"sums{suffix}": t.sums, f"counts{suffix}": t.counts})
            if t.last is not None:
                arrays[f"last{suffix}"] = t.last
        if self.abstraction.projection is not None:
            arrays["projection"] = self.abstraction.projection
        meta["calibration"] = None if self.calibration is None else self.calibration.to_dict()
        meta["fingerprint"] = self._fingerprint()
        if self._calibration_data is not None:  # an auto abstraction still calibrating: its episodes so far
            data = self._calibration_data
            d = self.dim
            arrays["calib_x"] = np.concatenate([e[0] for e in data]) if data else np.zeros((0, d))
            arrays["calib_r"] = np.concatenate([e[1] for e in data]) if data else np.zeros(0)
            arrays["calib_lengths"] = np.array([e[1].shape[0] for e in data], dtype=np.int64)
            arrays["calib_has_values"] = np.array([e[2] is not None for e in data], dtype=bool)
            arrays["calib_values"] = np.concatenate(
                [e[2] if e[2] is not None else np.zeros(e[1].shape[0]) for e in data]
            ) if data else np.zeros(0)  # fmt: skip
        arrays["meta"] = np.array(json.dumps(meta))
        return arrays

    @classmethod
    def load(cls, path: str | os.PathLike) -> Necsa:
        """Load a core saved by :meth:`save` (config and memory, exact round trip).

        Raises ``ValueError`` for a file of another format version, a truncated or corrupt file.
        """
        return cls._load(Path(path))

    @classmethod
    def _load(cls, path: Path, source: io.BytesIO | None = None) -> Necsa:
        """:meth:`load` of ``path``, or of ``source`` (the bytes of a saved core) named ``path``."""
        meta, arrays = _read(path, source)
        auto = meta["config"].get("projection_dim") == "auto"
        try:
            core = cls.from_config_dict(meta["config"], projection=None if auto else arrays.get("projection"))
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        if auto:
            core._restore_calibration(meta, arrays, path)
        if meta.get("fingerprint") is not None and meta["fingerprint"] != core._fingerprint():
            raise ValueError(
                f"{path}: its settings that decide the cells (bounds, grid, order, projection) do not make the keys "
                "it was saved with: the file was edited or is damaged (files saved before fingerprints load unchecked)"
            )
        core.memory = _memory_from(meta, arrays, path, core.config)
        return core

    def _fingerprint(self) -> str:
        """A digest of what decides the cells and pattern keys (bounds, grid, order, projection and its
        rule and seed, the projection matrix, an auto abstraction's choice): saved with the memory, it ties
        the stored keys to the settings that made them."""
        c = self.config.to_dict()
        cells = {k: c[k] for k in ("low", "high", "grid", "order", "projection_dim", "projection_rule", "seed")}
        h = hashlib.sha256(json.dumps(cells, sort_keys=True).encode())
        if self.abstraction.projection is not None:
            h.update(np.ascontiguousarray(self.abstraction.projection, dtype="<f8").tobytes())
        if self.calibration is not None:
            h.update(json.dumps(self.calibration.choice.to_dict(), sort_keys=True).encode())
        return h.hexdigest()[:32]

    def _restore_calibration(self, meta: dict, arrays: dict, path) -> None:
        """The ``auto`` abstraction's state from a saved file: its choice, or the episodes kept so far."""
        c = self.config
        try:
            if meta.get("calibration") is not None:
                cal = Calibration.from_dict(meta["calibration"])
                choice = cal.choice
                proj = arrays.get("projection")
                if (choice.dim is None) != (proj is None) or (proj is not None and proj.shape != (c.dim, choice.dim)):
                    raise ValueError("the projection matrix does not fit the calibration's choice")
                if choice.dim is not None:  # the chosen projection's grid bounds, as the constructor checks its own
                    lo = np.asarray(choice.low, dtype=np.float64)
                    hi = np.asarray(choice.high, dtype=np.float64)
                    if lo.shape != (choice.dim,) or hi.shape != lo.shape:
                        raise ValueError(f"the chosen grid bounds do not have {choice.dim} dimensions")
                    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo < hi).all()):
                        raise ValueError("the chosen grid bounds are not finite with low < high in every dimension")
                low, high = np.asarray(c.low), np.asarray(c.high)
                if choice.dim is None:
                    abstraction = GridAbstraction(low, high, c.grid)
                else:
                    abstraction = GridAbstraction(low, high, c.grid, choice.dim, c.seed, projection=proj,
                                                  grid_bounds=(choice.low, choice.high))  # fmt: skip
                self.abstraction, self.calibration, self._calibration_data = abstraction, cal, None
                return
            lengths = arrays["calib_lengths"]
            x, r = arrays["calib_x"], arrays["calib_r"]
            has_v, v = arrays["calib_has_values"], arrays["calib_values"]
            if lengths.ndim != 1 or (lengths < 1).any():
                raise ValueError("calib_lengths holds an episode of length < 1 (every kept episode has a step)")
            if (x.ndim != 2 or x.shape != (int(lengths.sum()), c.dim)
                    or r.shape != (x.shape[0],) or v.shape != r.shape or has_v.shape != lengths.shape):  # fmt: skip
                raise ValueError("the calibration arrays do not fit together")
            if not (np.isfinite(x).all() and np.isfinite(r).all() and np.isfinite(v).all()):
                raise ValueError("the calibration arrays hold non-finite values")
            edges = np.concatenate([[0], np.cumsum(lengths)])
            self._calibration_data = [
                (x[a:b].copy(), r[a:b].copy(), v[a:b].copy() if hv else None)
                for a, b, hv in zip(edges[:-1], edges[1:], has_v, strict=True)
            ]
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: corrupt auto-abstraction state ({e})") from None

    @classmethod
    def from_config_dict(cls, config: dict, projection: np.ndarray | None = None) -> Necsa:
        try:
            return cls(**config, _projection=projection)
        except TypeError as e:
            raise ValueError(f"saved config is not a NECSA config: {e}") from None

    @_one_thread
    def load_memory(self, path: str | os.PathLike) -> None:
        """Replace this core's memory by a saved one, after checking the file fits this core.

        The file must have the same dimensions, bounds, grid, order and projection (the memory's
        keys mean nothing otherwise); ``epsilon`` may differ. On any error nothing changes.
        """
        meta, arrays = _read(Path(path))
        try:
            saved = NecsaConfig(**meta["config"]).to_dict()  # a version-1 file: the settings' defaults
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: saved config is not a NECSA config: {e}") from None
        mine = self.config.to_dict()
        for k in _REVISION_ONLY:  # these change the revision, not what the memory holds
            saved.pop(k, None)
            mine.pop(k)
        if saved != mine:
            diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
            raise ValueError(f"{path}: saved memory was made with other settings ({', '.join(diff)} differ)")
        if self.config.projection_dim == "auto":  # the abstraction is part of what was saved: take it too
            other = Necsa.from_config_dict(self.config.to_dict())
            other._restore_calibration(meta, arrays, path)
            memory = _memory_from(meta, arrays, path, self.config)
            self.abstraction, self.calibration = other.abstraction, other.calibration
            self._calibration_data, self.memory = other._calibration_data, memory
            return
        proj = arrays.get("projection")
        mine_p = self.abstraction.projection
        if (proj is None) != (mine_p is None) or (proj is not None and not np.array_equal(proj, mine_p)):
            raise ValueError(f"{path}: saved memory was made with another projection matrix")
        self.memory = _memory_from(meta, arrays, path, self.config)

    def __repr__(self) -> str:
        c = self.config
        return (
            f"Necsa(dim={c.dim}, grid={c.grid}, order={c.order}, epsilon={c.epsilon}, "
            f"projection_dim={c.projection_dim}, patterns={len(self.memory)})"
        )


def _unpickle(data: bytes) -> Necsa:
    """A core from the bytes of its saved file (:meth:`Necsa.__reduce__`)."""
    return Necsa._load(Path("<pickled Necsa core>"), io.BytesIO(data))


def _read(path: Path, source: io.BytesIO | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """A saved core's metadata and arrays, from ``path`` or from ``source`` (then ``path`` only names it)."""
    try:
        with open_regular(path, "rb") if source is None else source as fh, np.load(fh, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise
    except IsADirectoryError:
        raise ValueError(f"{path} is a directory, not a NECSA file") from None
    except Exception as e:  # zipfile, zlib, struct and numpy's format errors all mean a damaged file
        raise ValueError(
            f"{path}: not a readable NECSA file (truncated or corrupt?): {type(e).__name__}: {e}"
        ) from None
    if "meta" not in arrays:
        raise ValueError(f"{path}: not a NECSA file (no metadata)")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt metadata: {e}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        raise ValueError(f"{path}: corrupt metadata (no settings)")
    if meta.get("format") != _FORMAT_NAME:
        raise ValueError(f"{path}: not a NECSA core file (format {meta.get('format')!r})")
    if meta.get("version") not in _READABLE_VERSIONS:
        raise ValueError(
            f"{path}: file format version {meta.get('version')!r}, this necsa reads versions "
            f"{', '.join(map(str, _READABLE_VERSIONS))}; "
            "load it with the necsa release that wrote it"
        )
    for k in ("keys", "sums", "counts"):
        if k not in arrays:
            raise ValueError(f"{path}: corrupt NECSA file (no {k!r} array)")
    return meta, arrays


def _int_field(name: str, v) -> int:
    """A saved integer field as an int, or a ValueError naming it (1.5, "3", true are no counts)."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{name} is {v!r}, not an integer: the file is corrupt")
    return v


def _memory_from(meta: dict, arrays: dict, path, config: NecsaConfig) -> EpisodicMemory:
    g_min = meta.get("g_min")
    g_max = meta.get("g_max")
    # version 1 kept one table's running sum at the top level
    tables_meta = meta.get("tables") or [{"main_size": meta.get("main_size", 0),
                                          "sum_of_averages": meta.get("sum_of_averages", float("nan"))}]  # fmt: skip
    try:
        tables = []
        for i, t in enumerate(tables_meta):
            suffix = "" if i == len(tables_meta) - 1 else f"_{i}"
            tables.append(
                TableState(
                    keys=arrays[f"keys{suffix}"],
                    sums=arrays[f"sums{suffix}"],
                    counts=arrays[f"counts{suffix}"],
                    main_size=_int_field(f"table {i} main_size", t["main_size"]),
                    sum_of_averages=float(t["sum_of_averages"]),
                    sum_of_weights=float(t.get("sum_of_weights", 0.0)),
                    last=arrays.get(f"last{suffix}"),
                )
            )
        baseline = meta.get("baseline")
        state = MemoryState(
            tables=tuple(tables),
            g_min=math.inf if g_min is None else float(g_min),
            g_max=-math.inf if g_max is None else float(g_max),
            n_episodes=_int_field("n_episodes", meta.get("n_episodes", 0)),
            return_sum=float(meta.get("return_sum", 0.0)),
            baseline=None if baseline is None else float(baseline),
        )
        want = config.order if config.backoff else 1
        if len(tables) != want:
            raise ValueError(
                f"the file holds {len(tables)} pattern tables, its settings need {want}: the file is corrupt"
            )
        # the arrays were just read: adopt them
        return EpisodicMemory.from_state(state, prior=config.prior, copy=False, capacity=config.capacity)
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: corrupt NECSA file (missing or malformed {e})") from None
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
