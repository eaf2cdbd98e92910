"""The episodic memory's storage (SPEC section 5): sorted runs, merges, the O(1) mean score."""

from __future__ import annotations

import numpy as np
import pytest

import necsa.core.memory as memory_module
from necsa.core import EpisodicMemory, mix64


def brute_mean_score(m: EpisodicMemory) -> float:
    st = m.state()
    a = st.sums / st.counts
    return float(np.clip((a - m.g_min) / (m.g_max - m.g_min), 0, 1).mean())


@pytest.mark.parametrize("min_recent", [1, 64, 4096])
@pytest.mark.parametrize("spread", ["small integers", "hashed"])
def test_many_episodes_with_merges_keep_exact_statistics(monkeypatch, min_recent, spread):
    """Small integer keys all share one directory bucket (the binary-search fallback); hashed keys
    use the directory windows."""
    monkeypatch.setattr(memory_module, "_MIN_RECENT", min_recent)
    monkeypatch.setattr(memory_module, "_MIN_INDEXED", 16)
    rng = np.random.default_rng(0)
    if spread == "hashed":
        universe = mix64(np.arange(3000, dtype=np.uint64))
    else:
        universe = np.arange(3000, dtype=np.uint64)
    m = EpisodicMemory()
    sums: dict[int, float] = {}
    counts: dict[int, int] = {}
    for _ in range(300):
        keys = universe[rng.integers(0, 3000, size=int(rng.integers(0, 60)))]
        g = float(rng.normal(0, 100))
        m.add_episode(keys, g)
        for k in keys.tolist():
            sums[k] = sums.get(k, 0.0) + g
            counts[k] = counts.get(k, 0) + 1
    assert len(m) == len(sums)
    st = m.state()
    order = np.argsort(st.keys)
    assert st.keys[order].tolist() == sorted(sums)
    np.testing.assert_allclose(st.sums[order], [sums[k] for k in sorted(sums)], rtol=1e-12, atol=1e-9)
    assert st.counts[order].tolist() == [counts[k] for k in sorted(sums)]
    assert m.mean_score == pytest.approx(brute_mean_score(m), abs=1e-10)
    avg, found = m.lookup(np.array([*sorted(sums)[:10], 2**63 + 12345], dtype=np.uint64))
    assert found.tolist() == [True] * 10 + [False]
    assert avg[-1] == 0.0


def test_scores_are_fresh_after_the_range_widens():
    m = EpisodicMemory()
    m.add_episode(np.array([1], dtype=np.uint64), 0.0)
    m.add_episode(np.array([2], dtype=np.uint64), 10.0)
    assert m.scores(np.array([1, 2], dtype=np.uint64))[0].tolist() == [0.0, 1.0]
    m.add_episode(np.array([], dtype=np.uint64), 20.0)  # only widens the range
    assert m.scores(np.array([1, 2], dtype=np.uint64))[0].tolist() == [0.0, 0.5]
    assert m.mean_score == pytest.approx(0.25)


def test_non_finite_return_is_refused_and_changes_nothing():
    m = EpisodicMemory()
    m.add_episode(np.array([1], dtype=np.uint64), 1.0)
    with pytest.raises(ValueError, match="finite"):
        m.add_episode(np.array([2], dtype=np.uint64), float("nan"))
    assert len(m) == 1 and m.n_episodes == 1


def test_nbytes_per_pattern():
    m = EpisodicMemory()
    m.add_episode(mix64(np.arange(100000, dtype=np.uint64)), 1.0)
    m._merge()
    # 24 bytes of data; the directory adds 2 to 4 bytes (int32, 1 to 2 keys per bucket)
    assert 26 <= m.nbytes / len(m) <= 28.1
    assert np.shares_memory(
        m._tables[-1].main.keys, m._tables[-1].main._padded
    )  # the padded lookup copy is the key array


def test_bounded_memory_refuses_episode_indices_beyond_int32():
    """A bounded memory keeps each pattern's last-update episode as int32: past it, a named error, and
    a file whose indices do not fit is corrupt (not wrapped around)."""
    m = EpisodicMemory(capacity=5)
    m.add_episode(np.array([1, 2, 3], dtype=np.uint64), 1.0)
    m.n_episodes = memory_module._MAX_EPISODES
    before = m.state()
    with pytest.raises(ValueError, match="at most 2147483647 episodes"):
        m.add_episode(np.array([4], dtype=np.uint64), 2.0)
    assert len(m) == 3 and m.g_max == 1.0 and m.state().n_episodes == before.n_episodes
    state = EpisodicMemory(capacity=5)
    state.add_episode(np.array([1, 2], dtype=np.uint64), 1.0)
    s = state.state()
    table = s.tables[0]
    bad = type(table)(**{**table.__dict__, "last": np.array([0, 2**31], dtype=np.int64)})
    with pytest.raises(ValueError, match="last-update array"):
        EpisodicMemory.from_state(type(s)(**{**s.__dict__, "tables": (bad,)}), capacity=5)


@pytest.mark.parametrize("max_count", [3, 5000, 2**40])  # the 16-bit radix, the 64-bit and the lexsort paths
def test_eviction_queue_is_in_eviction_order(max_count):
    """SPEC 11's order (last update, then count, then key) for every way the queue sorts."""
    rng = np.random.default_rng(max_count % 1000)
    n = 3000
    keys = np.unique(rng.integers(0, 2**63, n, dtype=np.uint64))
    n = keys.shape[0]
    counts = rng.integers(1, max_count + 1, n, dtype=np.int64)
    counts[rng.integers(0, n, 5)] = max_count
    last = rng.integers(-1, 40, n, dtype=np.int64)  # -1: tombstones, never queued
    state = memory_module.TableState(keys=keys, sums=np.ones(n), counts=counts, main_size=n,
                                     sum_of_averages=0.0, sum_of_weights=0.0, last=last)  # fmt: skip
    t = memory_module._Table.from_state(state)
    t._build_queue(cut=int(last.max()), target=n, episode=int(last.max()))
    live = np.flatnonzero(last >= 0)
    expected = live[np.lexsort((keys[live], counts[live], last[live]))]
    np.testing.assert_array_equal(t.queue, expected)


def test_visit_histogram_counts_patterns_by_visits():
    m = EpisodicMemory()
    m.add_episode(np.array([1, 1, 1, 2, 3, 3], dtype=np.uint64), 5.0)  # key 1: 3 visits, 2: 1, 3: 2
    m.add_episode(np.array([4] * 12 + [2], dtype=np.uint64), 1.0)  # key 4: 12 visits, 2: now 2
    assert m.visit_histogram(max_count=4).tolist() == [0, 2, 1, 1]  # the last bin: 4 or more
    assert m.visit_histogram().sum() == len(m) == 4
    with pytest.raises(ValueError, match="max_count"):
        m.visit_histogram(max_count=0)


@pytest.mark.parametrize("epsilon", [0.1, 2.0])
def test_revise_and_add_equals_deltas_then_add_episode(epsilon):
    """The one-pass form gives the deltas and found mask the memory gives before the episode is added,
    and leaves the memory as ``add_episode`` does (repeated keys, new keys, widening returns)."""
    rng = np.random.default_rng(0)
    one, two = EpisodicMemory(), EpisodicMemory()
    for _ in range(30):
        keys = rng.integers(0, 40, size=int(rng.integers(0, 25))).astype(np.uint64)
        g = float(rng.normal(0.0, 100.0))
        want = two.deltas(keys, epsilon)
        two.add_episode(keys, g)
        got = one.revise_and_add(keys, g, epsilon)
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_allclose(got[0], want[0], rtol=1e-12, atol=1e-12)
        a, b = one.state(), two.state()
        np.testing.assert_array_equal(a.keys, b.keys)
        np.testing.assert_array_equal(a.sums, b.sums)
        assert (one.g_min, one.g_max, one.mean_score) == (two.g_min, two.g_max, two.mean_score)
