"""Grid abstraction: bounds, the optional random projection, and 64-bit cell keys.

SPEC sections 2 and 3. Everything here is vectorised over the steps of an episode (or a batch):
the only Python loops run over dimensions or column groups, never over steps.
"""

from __future__ import annotations

import math

import numpy as np

from necsa.core.hashing import mix64

__all__ = [
    "PROJECTION_RULES",
    "GridAbstraction",
    "corner_bounds",
    "projected_bounds",
    "truncated_gaussian_projection",
    "uniform_projection",
]

# how a projection matrix is drawn and its gridded range bounded (SPEC 2): "gaussian", the paper's truncated
# Gaussian with interval-arithmetic bounds; "uniform", the authors' DrQ-v2 fork: U(-1, 1) with the bounds
# spanned by the images of the two corners low and high (signed column sums for a box [-1, 1]^D)
PROJECTION_RULES = ("gaussian", "uniform")


def truncated_gaussian_projection(in_dim: int, out_dim: int, seed: int) -> np.ndarray:
    """A fixed random projection matrix of shape ``(in_dim, out_dim)``.

    Entries are standard Gaussian truncated to ``[-1, 1]`` (the paper's description, SPEC section 2),
    drawn by rejection from ``numpy.random.default_rng(seed)``.
    """
    rng = np.random.default_rng(seed)
    p = rng.standard_normal((in_dim, out_dim))
    bad = np.abs(p) > 1.0
    while bad.any():
        p[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(p) > 1.0
    return p


def uniform_projection(in_dim: int, out_dim: int, seed: int) -> np.ndarray:
    """The authors' DrQ-v2 fork's projection: entries U(-1, 1), unnormalised, from ``default_rng(seed)``
    (the fork draws them from numpy's global generator; same distribution, another stream)."""
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (in_dim, out_dim))


def corner_bounds(low: np.ndarray, high: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fork's bounds of ``x @ p``: per projected dimension, the range spanned by the images of the two
    corners ``low @ p`` and ``high @ p``. For ``x`` in ``[-1, 1]^D`` that is ``+-|sum_j p_jk|``, far
    narrower than the true range (interval arithmetic, :func:`projected_bounds`); projected values
    outside it fall in the edge cells."""
    a, b = low @ p, high @ p
    return np.minimum(a, b), np.maximum(a, b)


def projected_bounds(low: np.ndarray, high: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact bounds of ``x @ p`` for ``low <= x <= high``, by interval arithmetic (correct for any sign)."""
    a = low[:, None] * p
    b = high[:, None] * p
    return np.minimum(a, b).sum(axis=0), np.maximum(a, b).sum(axis=0)


class GridAbstraction:
    """Maps vectors ``x`` of width ``D`` to 64-bit grid-cell keys.

    :param low: per-dimension lower bounds of ``x`` (before any projection), shape ``(D,)``.
    :param high: per-dimension upper bounds of ``x``, shape ``(D,)``; ``high > low`` everywhere.
    :param grid: number of equal intervals ``N`` per dimension (``>= 2``).
    :param projection_dim: if given, ``x`` is first projected to this many dimensions by a fixed
        random matrix drawn from ``seed`` and bounded by ``projection_rule``.
    :param seed: seed of the projection matrix.
    :param projection_rule: ``"gaussian"`` (truncated-Gaussian entries, bounds by interval arithmetic:
        the paper) or ``"uniform"`` (U(-1, 1) entries, bounds spanned by the corners' images: the
        authors' DrQ-v2 fork), see :data:`PROJECTION_RULES` and SPEC 2.
    :param projection: an explicit projection matrix ``(D, projection_dim)`` (used when loading a
        saved core, so that the round trip does not depend on the random generator's stream).
    :param grid_bounds: explicit bounds ``(low, high)`` of the gridded vectors (after any projection),
        instead of those derived from ``low``/``high`` (the adaptive abstraction of SPEC section 12
        sets them from data).

    Cell index per dimension: ``clip(floor((z - l) / w), 0, N - 1)`` with ``w = (u - l) / N`` (a zero
    width counts as 1), so values outside the bounds fall in the edge cells. The cell key is the exact
    mixed-radix integer ``sum_k i_k N^k`` while ``N^d < 2^63``; otherwise the dimensions are cut into
    groups that are each exact, and the group keys are hashed together (64-bit, see ``mix64``).
    """

    def __init__(
        self,
        low: np.ndarray,
        high: np.ndarray,
        grid: int,
        projection_dim: int | None = None,
        seed: int = 0,
        projection: np.ndarray | None = None,
        grid_bounds: tuple[np.ndarray, np.ndarray] | None = None,
        projection_rule: str = "gaussian",
    ) -> None:
        if projection_rule not in PROJECTION_RULES:
            raise ValueError(f"projection_rule must be one of {', '.join(PROJECTION_RULES)}, got {projection_rule!r}")
        self.projection_rule = projection_rule
        self.low = np.asarray(low, dtype=np.float64).copy()
        self.high = np.asarray(high, dtype=np.float64).copy()
        self.in_dim = int(self.low.shape[0])
        self.grid = int(grid)
        self.projection_dim = projection_dim
        if projection_dim is None:
            self.projection = None
            z_low, z_high = self.low, self.high
        else:
            if projection is None:
                draw = uniform_projection if projection_rule == "uniform" else truncated_gaussian_projection
                projection = draw(self.in_dim, projection_dim, seed)
            self.projection = np.ascontiguousarray(projection, dtype=np.float64)
            if self.projection.shape != (self.in_dim, projection_dim):
                shape = (self.in_dim, projection_dim)
                raise ValueError(f"the projection matrix has shape {self.projection.shape}, expected {shape}")
            if not np.isfinite(self.projection).all():
                raise ValueError("the projection matrix holds non-finite values")
            bounds = corner_bounds if projection_rule == "uniform" else projected_bounds
            z_low, z_high = bounds(self.low, self.high, self.projection)
        if grid_bounds is not None:
            z_low, z_high = (np.asarray(b, dtype=np.float64).reshape(-1) for b in grid_bounds)
            if z_low.shape != z_high.shape or z_low.shape[0] != (projection_dim or self.in_dim):
                raise ValueError(f"grid_bounds must have {projection_dim or self.in_dim} values each")
        self.cell_low = np.ascontiguousarray(z_low, dtype=np.float64)
        width = (z_high - z_low) / self.grid
        width[width == 0] = 1.0
        self.cell_width = width
        self.cell_high = np.ascontiguousarray(z_high, dtype=np.float64)
        self.dim = int(self.cell_low.shape[0])
        # Largest group of dimensions whose mixed-radix key is exact in a signed 64-bit integer.
        group = max(1, int(math.floor(63 * math.log(2) / math.log(self.grid))))
        while self.grid**group >= 2**63:
            group -= 1
        while self.grid ** (group + 1) < 2**63:
            group += 1
        self.group = group
        self.exact = self.dim <= group
        self._powers = self.grid ** np.arange(min(group, self.dim), dtype=np.int64)

    def project(self, x: np.ndarray) -> np.ndarray:
        """The vectors that are gridded: ``x`` itself, or ``x @ P`` with a projection."""
        return x if self.projection is None else x @ self.projection

    def cell_indices(self, x: np.ndarray) -> np.ndarray:
        """Per-dimension cell indices, shape ``(T, d)``, int64 in ``[0, N - 1]``."""
        z = self.project(x)
        idx = np.floor((z - self.cell_low) / self.cell_width)
        np.clip(idx, 0, self.grid - 1, out=idx)
        return idx.astype(np.int64)

    def cell_keys(self, x: np.ndarray) -> np.ndarray:
        """64-bit cell keys, shape ``(T,)``, dtype uint64."""
        idx = self.cell_indices(x)
        if self.exact:
            return (idx @ self._powers).view(np.uint64)
        g = self.group
        h = np.zeros(idx.shape[0], dtype=np.uint64)
        for start in range(0, self.dim, g):
            block = idx[:, start : start + g]
            part = (block @ self._powers[: block.shape[1]]).view(np.uint64)
            h = mix64(h ^ part)
        return h

    @property
    def n_cells(self) -> int:
        """Number of grid cells ``N^d`` (a Python int: it can exceed 64 bits)."""
        return self.grid**self.dim
