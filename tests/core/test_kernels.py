"""The compiled lookups (``necsa.core._kernels``) against the numpy path they replace.

Two memories are fed the same episodes, one with the kernels and one on the numpy path (the
reference); every lookup, score, delta and stored statistic must be identical, bit for bit: the
kernels compute the same floating-point expressions in the same order.
"""

from __future__ import annotations

import numpy as np
import pytest

import necsa.core.memory as memory_module
from necsa import Necsa
from necsa.core import EpisodicMemory, mix64
from necsa.core._kernels import kernels

pytestmark = pytest.mark.skipif(kernels() is None, reason="numba is not installed (pip install necsa[fast])")


@pytest.fixture(autouse=True)
def _compiled_at_every_size(monkeypatch):
    """The kernels serve tables of any size here (by default only from 64k patterns)."""
    monkeypatch.setattr(memory_module, "_COMPILED_PATTERNS", 0)


class _NumpyPath:
    """A context in which the memory takes the numpy path (the reference)."""

    def __init__(self, monkeypatch) -> None:
        self.mp = monkeypatch

    def __enter__(self):
        self.mp.setattr(memory_module, "kernels", lambda: None)

    def __exit__(self, *exc):
        self.mp.setattr(memory_module, "kernels", kernels)


def _feed(monkeypatch, rng, universe, episodes, **kw):
    """The same episodes into a kernel memory and a numpy memory; batches of lookups after each."""
    fast, ref = EpisodicMemory(**kw), EpisodicMemory(**kw)
    numpy_path = _NumpyPath(monkeypatch)
    fast.saw_tombstones = False
    for _ in range(episodes):
        keys = universe[rng.integers(0, universe.shape[0], size=int(rng.integers(1, 400)))]
        g = float(rng.normal(0, 100))
        fast.add_episode(keys, g)
        with numpy_path:
            ref.add_episode(keys, g)
        batch = np.concatenate([universe[rng.integers(0, universe.shape[0], size=200)],
                                rng.integers(0, 2**64, size=56, dtype=np.uint64)])  # fmt: skip
        got = fast.lookup(batch), fast.scores(batch), fast.deltas(batch, 0.7), fast.deltas(batch, 0.7, baseline=0.3)
        with numpy_path:
            want = ref.lookup(batch), ref.scores(batch), ref.deltas(batch, 0.7), ref.deltas(batch, 0.7, baseline=0.3)
        for (a, fa), (b, fb) in zip(got, want, strict=True):
            np.testing.assert_array_equal(fa, fb)
            np.testing.assert_array_equal(a, b)  # bit for bit
        fast.saw_tombstones |= fast._tables[-1].n_dead > 0
    return fast, ref


@pytest.mark.parametrize("spread", ["hashed", "small integers"])
@pytest.mark.parametrize("kw", [{}, {"prior": 2.0}, {"capacity": 1500}, {"score_range": (-50.0, 50.0)}])
def test_kernels_equal_the_numpy_path(monkeypatch, spread, kw):
    """Hashed keys use the directory windows, small integers the binary search (one bucket holds
    them all); a bounded memory has tombstones (count 0) in its runs between merges."""
    monkeypatch.setattr(memory_module, "_MIN_RECENT", 256)
    monkeypatch.setattr(memory_module, "_MIN_INDEXED", 64)
    rng = np.random.default_rng(1)
    universe = np.arange(6000, dtype=np.uint64)
    if spread == "hashed":
        universe = mix64(universe)
    fast, ref = _feed(monkeypatch, rng, universe, 120, **kw)
    a, b = fast.state(), ref.state()
    for name in ("keys", "sums", "counts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert fast.mean_score == ref.mean_score
    main = fast._tables[-1].main
    assert (main._dir is not None) == (spread == "hashed")  # both lookup layouts were exercised
    assert fast.saw_tombstones == ("capacity" in kw)  # lookups ran while evicted patterns were in the runs


@pytest.mark.parametrize("n", [0, 1, 63, 64, 300])
def test_run_find_equals_numpy_on_every_batch_size(n):
    """``_Run.find`` (positions clipped to the run, presence) through the kernel and through numpy,
    below and above the batch size from which the kernel is used."""
    rng = np.random.default_rng(n)
    keys = np.unique(mix64(rng.integers(0, 10**6, size=5000).astype(np.uint64)))
    run = memory_module._Run(keys, np.ones(keys.shape[0]), np.ones(keys.shape[0], np.int64), indexed=True)
    assert run._dir is not None
    q = np.concatenate([keys[rng.integers(0, keys.shape[0], size=n // 2)],
                        rng.integers(0, 2**64, size=n - n // 2, dtype=np.uint64), ])  # fmt: skip
    pos, hit = run.find(q)
    want_pos, want_hit = run.find_numpy(q)
    np.testing.assert_array_equal(hit, want_hit)
    np.testing.assert_array_equal(pos[hit], want_pos[hit])
    assert ((pos >= 0) & (pos < keys.shape[0])).all()
    np.testing.assert_array_equal(keys[pos[hit]], q[hit])


def test_last_key_of_a_padded_run_is_found_at_its_own_position():
    """The main run is padded with copies of its last key: a lookup of that key must return the real
    position (n - 1), and a key above it must be absent."""
    keys = np.unique(mix64(np.arange(5000, dtype=np.uint64)))
    run = memory_module._Run(
        keys, np.arange(keys.shape[0], dtype=float), np.ones(keys.shape[0], np.int64), indexed=True
    )
    q = np.array([keys[-1]] * 64 + [np.uint64(2**64 - 1)] * 64, np.uint64)
    pos, hit = run.find(q)
    assert hit[:64].all() and not hit[64:].any()
    assert (pos[:64] == keys.shape[0] - 1).all()


def test_core_deltas_equal_with_and_without_kernels(monkeypatch):
    """The replay buffers' path (``Necsa.deltas``) on a real core, behaviour baseline included."""
    rng = np.random.default_rng(3)
    cores = [Necsa(-np.ones(3), np.ones(3), grid=4, order=2, epsilon=0.5, baseline=b) for b in ("all", "behaviour")]
    twins = [Necsa(-np.ones(3), np.ones(3), grid=4, order=2, epsilon=0.5, baseline=b) for b in ("all", "behaviour")]
    numpy_path = _NumpyPath(monkeypatch)
    for _ in range(40):
        x, r = np.tanh(rng.normal(size=(200, 3))), rng.normal(size=200)
        for core, twin in zip(cores, twins, strict=True):
            core.process_episode(x, r)
            with numpy_path:
                twin.process_episode(x, r)
            keys = core.keys(np.tanh(rng.normal(size=(257, 3))))
            got = core.deltas(keys)
            with numpy_path:
                want = twin.deltas(keys)
            np.testing.assert_array_equal(got, want)
    assert all(np.abs(c.deltas(keys)).max() > 0 for c in cores)  # the lookups hit stored patterns
