"""Compiled lookups of the episodic memory (numba), with the numpy code of ``memory.py`` as reference.

A lookup of a batch of 256 keys at a million stored patterns is a dozen numpy array operations
in the reference path, each 1-10 us on cold memory; a compiled loop touches each key's bucket
window, sum and count once (about 10x less time, BENCHMARKS "Lookups"). The kernels compute the
same thing as the numpy path, in the same floating-point order, so their results are identical
(``tests/core/test_kernels.py`` checks it on random memories, bounded ones with tombstones included).

numba is optional (``pip install necsa[fast]``; the training extras bring it): without it, or with
the environment variable ``NECSA_NUMBA=0``, the memory uses the numpy path. :func:`kernels`
compiles on first use (cached on disk by numba), so ``import necsa`` does not load numba.
"""

from __future__ import annotations

import os
from types import ModuleType

__all__ = ["kernels"]

_KERNELS: ModuleType | None | bool = False  # False: not tried yet; None: numba unavailable or disabled


def kernels() -> ModuleType | None:
    """The compiled kernels (``run_find``, ``table_gather``, ``table_deltas`` of ``_numba_kernels``), or
    None where numba is not installed or ``NECSA_NUMBA=0``."""
    global _KERNELS
    if _KERNELS is False:
        _KERNELS = None if os.environ.get("NECSA_NUMBA", "1") == "0" else _load()
    return _KERNELS


def _load() -> ModuleType | None:
    try:
        from necsa.core import _numba_kernels
    except ImportError:  # numba is not installed
        return None
    return _numba_kernels
