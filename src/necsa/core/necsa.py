"""The NECSA core: abstraction, patterns, episodic memory and reward revision in one object."""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from necsa.core.abstraction import GridAbstraction
from necsa.core.hashing import pattern_keys
from necsa.core.memory import EpisodicMemory, MemoryState

__all__ = ["Necsa", "NecsaConfig", "Revision", "FORMAT_VERSION"]

FORMAT_VERSION = 2  # 2: settings of SPEC 8-10 in the config; version 1 files load with their defaults
_READABLE_VERSIONS = (1, 2)
_FORMAT_NAME = "necsa-core"


def _check_finite(name: str, a: np.ndarray) -> None:
    """Raise a ValueError naming the first step (and dimension) holding NaN or inf."""
    bad = ~np.isfinite(a)
    if bad.any():
        where = np.argwhere(bad)[0]
        value = a[tuple(where)]
        if a.ndim == 1:
            raise ValueError(f"{name} holds a non-finite value ({value}) at step {where[0]}")
        raise ValueError(f"{name} holds a non-finite value ({value}) at step {where[0]}, dimension {where[1]}")


@dataclass(frozen=True)
class NecsaConfig:
    """Settings of a NECSA core, validated at construction.

    :param low: per-dimension lower bounds of the abstracted vector ``x`` (before projection).
    :param high: per-dimension upper bounds; must exceed ``low`` everywhere.
    :param grid: intervals per dimension ``N`` (``>= 2``).
    :param order: pattern length ``m`` in steps (``>= 1``).
    :param epsilon: revision multiplier (``>= 0``); ``r_hat = r + epsilon * (c_p - c_bar)``.
    :param projection_dim: project ``x`` to this many dimensions first (``None``: no projection).
    :param seed: seed of the projection matrix.
    :param score_range: ``None`` (the paper: ``G_min``/``G_max`` are the smallest and largest
        returns seen) or ``(lo, hi)`` with ``lo < hi`` (the authors' code: the range starts at
        ``[lo, hi]`` and only widens), SPEC section 8.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    grid: int = 5
    order: int = 3
    epsilon: float = 1.0
    projection_dim: int | None = None
    seed: int = 0
    score_range: tuple[float, float] | None = None
    dim: int = field(init=False)

    def __post_init__(self) -> None:
        low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        if low.shape != high.shape:
            raise ValueError(f"low has {low.shape[0]} dimensions but high has {high.shape[0]}: give one bound each")
        if low.shape[0] == 0:
            raise ValueError("low and high are empty: give one bound per dimension of x")
        for name, b in (("low", low), ("high", high)):
            bad = np.flatnonzero(~np.isfinite(b))
            if bad.size:
                raise ValueError(
                    f"{name}[{bad[0]}] is {b[bad[0]]}: every bound must be finite "
                    "(give explicit bounds for unbounded dimensions)"
                )
        bad = np.flatnonzero(low >= high)
        if bad.size:
            k = bad[0]
            raise ValueError(f"low[{k}] = {low[k]} is not below high[{k}] = {high[k]}: each low must be < its high")
        if isinstance(self.grid, bool) or int(self.grid) != self.grid or self.grid < 2:
            raise ValueError(f"grid must be an integer >= 2 (intervals per dimension), got {self.grid!r}")
        if isinstance(self.order, bool) or int(self.order) != self.order or self.order < 1:
            raise ValueError(f"order must be an integer >= 1 (steps per pattern), got {self.order!r}")
        if not math.isfinite(self.epsilon) or self.epsilon < 0:
            raise ValueError(f"epsilon must be a finite number >= 0, got {self.epsilon!r}")
        if self.projection_dim is not None and (
            int(self.projection_dim) != self.projection_dim or self.projection_dim < 1
        ):
            raise ValueError(f"projection_dim must be None or an integer >= 1, got {self.projection_dim!r}")
        if self.score_range is not None:
            try:
                lo, hi = (float(v) for v in self.score_range)
            except (TypeError, ValueError):
                raise ValueError(
                    f"score_range must be None or a pair (lo, hi) of numbers, got {self.score_range!r}"
                ) from None
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"score_range must be a pair (lo, hi) of finite numbers with lo < hi, got {lo}, {hi}")
            object.__setattr__(self, "score_range", (lo, hi))
        object.__setattr__(self, "low", tuple(float(v) for v in low))
        object.__setattr__(self, "high", tuple(float(v) for v in high))
        object.__setattr__(self, "grid", int(self.grid))
        object.__setattr__(self, "order", int(self.order))
        object.__setattr__(self, "epsilon", float(self.epsilon))
        object.__setattr__(self, "seed", int(self.seed))
        if self.projection_dim is not None:
            object.__setattr__(self, "projection_dim", int(self.projection_dim))
        object.__setattr__(self, "dim", int(low.shape[0]))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["low"], d["high"] = list(self.low), list(self.high)
        if self.score_range is not None:
            d["score_range"] = list(self.score_range)
        del d["dim"]
        return d


@dataclass(frozen=True)
class Revision:
    """What processing one episode did.

    :ivar revised: revised rewards, shape ``(T,)``.
    :ivar deltas: ``revised - rewards``, shape ``(T,)`` (0 for steps without a full window).
    :ivar keys: pattern key of the window starting at each step, shape ``(max(T - m + 1, 0),)``.
    :ivar found: whether each window's pattern was in memory before this episode.
    :ivar episode_return: undiscounted sum of the raw rewards (correctly rounded, ``math.fsum``).
    """

    revised: np.ndarray
    deltas: np.ndarray
    keys: np.ndarray
    found: np.ndarray
    episode_return: float

    @property
    def hit_rate(self) -> float:
        """Fraction of the episode's windows whose pattern was already in memory (0 if none)."""
        return float(self.found.mean()) if self.found.shape[0] else 0.0

    @property
    def mean_abs_delta(self) -> float:
        """Mean absolute reward change over the episode's steps."""
        return float(np.abs(self.deltas).mean()) if self.deltas.shape[0] else 0.0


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
    :param projection_dim: project ``x`` to this many dimensions first (``None``: no projection).
    :param seed: seed of the projection matrix.
    :param score_range: ``None`` (returns seen) or ``(lo, hi)``, the initial return range (SPEC 8).
    """

    def __init__(
        self,
        low,
        high,
        grid: int = 5,
        order: int = 3,
        epsilon: float = 1.0,
        projection_dim: int | None = None,
        seed: int = 0,
        score_range: tuple[float, float] | None = None,
        *,
        _projection: np.ndarray | None = None,
    ) -> None:
        self.config = NecsaConfig(
            low=tuple(np.asarray(low, dtype=np.float64).reshape(-1)),
            high=tuple(np.asarray(high, dtype=np.float64).reshape(-1)),
            grid=grid,
            order=order,
            epsilon=epsilon,
            projection_dim=projection_dim,
            seed=seed,
            score_range=score_range,
        )
        c = self.config
        self.abstraction = GridAbstraction(
            np.asarray(c.low), np.asarray(c.high), c.grid, c.projection_dim, c.seed, projection=_projection
        )
        self.memory = EpisodicMemory(c.score_range)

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
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(
                f"x must have shape (T, {self.dim}) (one row per step, {self.dim} values each), got {x.shape}"
            )
        _check_finite("x", x)
        return x

    def keys(self, x) -> np.ndarray:
        """Pattern keys of every full window of ``x`` (shape ``(max(T - m + 1, 0),)``, uint64)."""
        x = self._check_x(x)
        return pattern_keys(self.abstraction.cell_keys(x), self.order)

    def cell_keys(self, x) -> np.ndarray:
        """Grid-cell key of each step of ``x`` (shape ``(T,)``, uint64)."""
        return self.abstraction.cell_keys(self._check_x(x))

    def deltas(self, keys) -> np.ndarray:
        """Batch lookup for replay buffers: ``epsilon * (c_p - c_bar)`` per key, 0 for unknown keys."""
        return self.memory.deltas(np.asarray(keys, dtype=np.uint64), self.epsilon)[0]

    def _episode(self, x, rewards) -> tuple[np.ndarray, np.ndarray, float]:
        x = self._check_x(x)
        r = np.asarray(rewards, dtype=np.float64)
        if r.ndim != 1 or r.shape[0] != x.shape[0]:
            raise ValueError(f"rewards must have shape ({x.shape[0]},) to match x, got {r.shape}")
        _check_finite("rewards", r)
        return r, pattern_keys(self.abstraction.cell_keys(x), self.order), math.fsum(r.tolist())

    @staticmethod
    def _revision(r: np.ndarray, keys: np.ndarray, d: np.ndarray, found: np.ndarray, g: float) -> Revision:
        deltas = np.zeros(r.shape[0])
        deltas[: d.shape[0]] = d
        return Revision(r + deltas, deltas, keys, found, g)

    def revise(self, x, rewards) -> Revision:
        """Revise one finished episode with the current memory, without adding it to the memory."""
        r, keys, g = self._episode(x, rewards)
        d, found = self.memory.deltas(keys, self.epsilon)
        return self._revision(r, keys, d, found, g)

    def add(self, revision: Revision) -> None:
        """Add an episode, as returned by :meth:`revise`, to the memory."""
        self.memory.add_episode(revision.keys, revision.episode_return)

    def process(self, x, rewards, values=None) -> Revision:
        """Revise one finished episode with the memory as it stood before it, then add it.

        Same result as ``rev = revise(x, rewards); add(rev)``, in one pass over the memory.

        :param values: optional, shape ``(T,)``: a measure of each step (the critic's Q(s_t, a_t) in
            the paper's Q-value ablation). A pattern is then scored by the average value of its
            concrete steps (each window adds the mean of ``values[t:t+m]``) instead of by the
            episode's return, normalised by the range of those window values.
        """
        r, keys, g = self._episode(x, rewards)
        window_values = None
        if values is not None:
            v = np.asarray(values, dtype=np.float64)
            if v.shape != r.shape:
                raise ValueError(f"values must have shape {r.shape} (one per step), got {v.shape}")
            _check_finite("values", v)
            m = self.order
            c = np.concatenate([[0.0], np.cumsum(v)])
            window_values = (c[m:] - c[:-m]) / m if v.shape[0] >= m else np.zeros(0)
        d, found = self.memory.revise_and_add(keys, g, self.epsilon, values=window_values)
        return self._revision(r, keys, d, found, g)

    def process_episode(self, x, rewards) -> np.ndarray:
        """Revised rewards ``(T,)`` of one finished episode; the episode is then added to the memory.

        :param x: abstracted vectors, shape ``(T, D)``.
        :param rewards: raw rewards, shape ``(T,)``.
        """
        return self.process(x, rewards).revised

    def stream(self, n_envs: int):
        """A :class:`~necsa.core.stream.EpisodeStream` feeding this core from ``n_envs`` environments."""
        from necsa.core.stream import EpisodeStream

        return EpisodeStream(self, n_envs)

    # ------------------------------------------------------------------ saving
    def save(self, path: str | os.PathLike) -> Path:
        """Write config and memory to one ``.npz`` file, atomically (temporary file, then rename)."""
        path = Path(path)
        st = self.memory.state()
        meta = {
            "format": _FORMAT_NAME,
            "version": FORMAT_VERSION,
            "config": self.config.to_dict(),
            "g_min": st.g_min if math.isfinite(st.g_min) else None,
            "g_max": st.g_max if math.isfinite(st.g_max) else None,
            "n_episodes": st.n_episodes,
            "main_size": st.main_size,
            "sum_of_averages": st.sum_of_averages,
        }
        arrays = {"meta": np.array(json.dumps(meta)), "keys": st.keys, "sums": st.sums, "counts": st.counts}
        if self.abstraction.projection is not None:
            arrays["projection"] = self.abstraction.projection
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Necsa:
        """Load a core saved by :meth:`save` (config and memory, exact round trip).

        Raises ``ValueError`` for a file of another format version, a truncated or corrupt file.
        """
        meta, arrays = _read(Path(path))
        core = cls.from_config_dict(meta["config"], projection=arrays.get("projection"))
        core.memory = _memory_from(meta, arrays, path)
        return core

    @classmethod
    def from_config_dict(cls, config: dict, projection: np.ndarray | None = None) -> Necsa:
        try:
            return cls(**config, _projection=projection)
        except TypeError as e:
            raise ValueError(f"saved config is not a NECSA config: {e}") from None

    def load_memory(self, path: str | os.PathLike) -> None:
        """Replace this core's memory by a saved one, after checking the file fits this core.

        The file must have the same dimensions, bounds, grid, order and projection (the memory's
        keys mean nothing otherwise); ``epsilon`` may differ. On any error nothing changes.
        """
        meta, arrays = _read(Path(path))
        saved = dict(meta["config"])
        mine = self.config.to_dict()
        saved.pop("epsilon", None)
        mine.pop("epsilon")
        if saved != mine:
            diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
            raise ValueError(f"{path}: saved memory was made with other settings ({', '.join(diff)} differ)")
        proj = arrays.get("projection")
        mine_p = self.abstraction.projection
        if (proj is None) != (mine_p is None) or (proj is not None and not np.array_equal(proj, mine_p)):
            raise ValueError(f"{path}: saved memory was made with another projection matrix")
        self.memory = _memory_from(meta, arrays, path)

    def __repr__(self) -> str:
        c = self.config
        return (
            f"Necsa(dim={c.dim}, grid={c.grid}, order={c.order}, epsilon={c.epsilon}, "
            f"projection_dim={c.projection_dim}, patterns={len(self.memory)})"
        )


def _read(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise ValueError(f"{path}: not a readable NECSA file (truncated or corrupt?): {e}") from None
    if "meta" not in arrays:
        raise ValueError(f"{path}: not a NECSA file (no metadata)")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt metadata: {e}") from None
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


def _memory_from(meta: dict, arrays: dict, path) -> EpisodicMemory:
    g_min = meta.get("g_min")
    g_max = meta.get("g_max")
    state = MemoryState(
        keys=arrays["keys"],
        sums=arrays["sums"],
        counts=arrays["counts"],
        main_size=int(meta.get("main_size", 0)),
        sum_of_averages=float(meta.get("sum_of_averages", float("nan"))),
        g_min=math.inf if g_min is None else g_min,
        g_max=-math.inf if g_max is None else g_max,
        n_episodes=int(meta.get("n_episodes", 0)),
    )
    try:
        return EpisodicMemory.from_state(state)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
