"""64-bit mixing and multi-step pattern keys (SPEC sections 3 and 4)."""

from __future__ import annotations

import numpy as np

__all__ = ["mix64", "pattern_keys"]

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)


def mix64(z: np.ndarray) -> np.ndarray:
    """The SplitMix64 finaliser, element-wise on a uint64 array (a bijection of 64-bit integers)."""
    z = np.asarray(z, dtype=np.uint64)
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def pattern_keys(cell_keys: np.ndarray, order: int) -> np.ndarray:
    """Keys of every full window of ``order`` consecutive cells, shape ``(T - order + 1,)``.

    Window ``t`` covers cells ``t .. t + order - 1`` (SPEC section 4, "ours": every full window,
    ``t = 0 .. T - m``). The key is a chain of 64-bit mixes, so the order of the cells matters. An
    episode shorter than ``order`` has no window and gives an empty array.

    Two distinct patterns share a key with probability about ``n^2 / 2^65`` for ``n`` patterns
    (about 3e-8 for a million patterns).
    """
    cell_keys = np.asarray(cell_keys, dtype=np.uint64)
    n = cell_keys.shape[0] - order + 1
    if n <= 0:
        return np.empty(0, dtype=np.uint64)
    h = np.full(n, _GOLDEN, dtype=np.uint64)
    for j in range(order):
        h = mix64((h ^ cell_keys[j : j + n]) + _GOLDEN)
    return h
