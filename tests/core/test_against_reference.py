"""The fast core against the plain reference of SPEC sections 2-6."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import necsa.core.memory as memory_module
from necsa import Necsa
from tests.reference import ReferenceNecsa


@pytest.fixture(autouse=True)
def tiny_recent_run(monkeypatch):
    """Merge the memory's recent run into the main run often, and index small main runs, so that
    every lookup path is exercised."""
    monkeypatch.setattr(memory_module, "_MIN_RECENT", 8)
    monkeypatch.setattr(memory_module, "_MIN_INDEXED", 8)


def check_memory_matches(core: Necsa, ref: ReferenceNecsa, episodes) -> None:
    assert len(core.memory) == len(ref.memory)
    assert core.memory.mean_score == pytest.approx(ref.mean_score(), abs=1e-9)
    if ref.memory:
        assert core.memory.g_min == ref.g_min and core.memory.g_max == ref.g_max
    # every stored pattern's average agrees
    for x, _ in episodes:
        keys = core.keys(x)
        avg, found = core.memory.lookup(keys)
        assert found.all()
        for k, p in enumerate(ref.windows(x)):
            s, n = ref.memory[p]
            assert avg[k] == pytest.approx(s / n, rel=1e-12, abs=1e-9)


def run_both(episodes, low, high, grid, order, epsilon, projection_dim=None, seed=0):
    core = Necsa(low, high, grid=grid, order=order, epsilon=epsilon, projection_dim=projection_dim, seed=seed)
    ref = ReferenceNecsa(low, high, grid, order, epsilon, projection=core.abstraction.projection)
    for x, r in episodes:
        got = core.process_episode(x, r)
        want = ref.process_episode(x.tolist(), r.tolist())
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    check_memory_matches(core, ref, episodes)
    return core, ref


@st.composite
def episode_sets(draw):
    dim = draw(st.integers(1, 4))
    grid = draw(st.integers(2, 5))
    order = draw(st.integers(1, 4))
    low = np.array(draw(st.lists(st.integers(-5, 0), min_size=dim, max_size=dim)), dtype=float)
    high = low + np.array(draw(st.lists(st.integers(1, 5), min_size=dim, max_size=dim)), dtype=float)
    epsilon = draw(st.sampled_from([0.0, 0.2, 1.0, 3.5]))
    n_episodes = draw(st.integers(1, 12))
    reward_kind = draw(st.sampled_from(["random", "constant", "negative", "integer"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    episodes = []
    for _ in range(n_episodes):
        t = draw(st.integers(0, 25))  # includes lengths below the order
        # coarse values (on and off the cell edges, inside and outside the bounds) repeat patterns
        span = high - low
        x = low + span * rng.integers(-2, 9, size=(t, dim)) / 6.0
        if reward_kind == "random":
            r = rng.normal(size=t)
        elif reward_kind == "constant":
            r = np.full(t, 1.0)
        elif reward_kind == "negative":
            r = -rng.uniform(1, 10, size=t)
        else:
            r = rng.integers(-3, 4, size=t).astype(float)
        episodes.append((x, r))
    return episodes, low, high, grid, order, epsilon


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(episode_sets())
def test_core_matches_reference(case):
    episodes, low, high, grid, order, epsilon = case
    run_both(episodes, low, high, grid, order, epsilon)


def test_random_long_episodes_with_many_patterns():
    rng = np.random.default_rng(1)
    low, high = -np.ones(6), np.ones(6)
    episodes = []
    for _ in range(40):
        t = int(rng.integers(1, 200))
        episodes.append((rng.normal(0, 0.7, size=(t, 6)), rng.normal(1.0, 2.0, size=t)))
    core, _ = run_both(episodes, low, high, grid=3, order=3, epsilon=1.0)
    assert len(core.memory) > 100


def test_hashed_cell_keys_match_reference():
    """N^d >= 2^63: cell keys are hashed from exact groups of dimensions."""
    rng = np.random.default_rng(2)
    dim = 30
    low, high = -np.ones(dim), np.ones(dim)
    assert not Necsa(low, high, grid=10, order=1).abstraction.exact
    base = rng.uniform(-1, 1, size=(5, dim))
    episodes = []
    for _ in range(20):
        idx = rng.integers(0, 5, size=30)
        episodes.append((base[idx], rng.normal(size=30)))  # exact repeats of 5 vectors
    core, _ = run_both(episodes, low, high, grid=10, order=2, epsilon=0.5)
    assert len(core.memory) <= 25


def test_projection_matches_reference():
    rng = np.random.default_rng(3)
    low = np.concatenate([-10 * np.ones(11), -np.ones(3)])
    high = -low
    episodes = []
    for _ in range(15):
        t = int(rng.integers(1, 120))
        episodes.append((rng.normal(0, 2, size=(t, 14)), rng.normal(size=t)))
    core, _ = run_both(episodes, low, high, grid=3, order=2, epsilon=1.0, projection_dim=4, seed=7)
    assert core.abstraction.projection.shape == (14, 4)


def test_episode_shorter_than_order_counts_toward_return_range():
    core = Necsa([0.0], [1.0], grid=2, order=3)
    x = np.zeros((2, 1))
    out = core.process_episode(x, np.array([5.0, 5.0]))
    np.testing.assert_array_equal(out, [5.0, 5.0])
    assert len(core.memory) == 0
    assert core.memory.g_min == 10.0 and core.memory.g_max == 10.0
    assert core.memory.n_episodes == 1


def test_every_occurrence_counts():
    """A pattern occurring three times in an episode gains three counts (SPEC section 5, ours)."""
    core = Necsa([0.0], [1.0], grid=2, order=1)
    core.process_episode(np.zeros((3, 1)), np.array([1.0, 1.0, 1.0]))
    st_ = core.memory.state()
    assert st_.counts.tolist() == [3]
    assert st_.sums.tolist() == [9.0]


def test_revision_uses_memory_before_episode():
    core = Necsa([0.0], [1.0], grid=2, order=1, epsilon=1.0)
    lo, hi = np.zeros((4, 1)), np.ones((4, 1))
    core.process_episode(lo, np.zeros(4))  # return 0, cell 0
    core.process_episode(hi, np.ones(4))  # return 4, cell 1
    # now cell 0 has score 0, cell 1 score 1, c_bar 0.5
    out = core.process_episode(np.concatenate([lo, hi]), np.zeros(8))
    np.testing.assert_allclose(out, [-0.5] * 4 + [0.5] * 4)
    # a new, unseen cell gets delta 0 — there is none with grid 2, so check unknown keys directly
    assert core.deltas(np.array([12345], dtype=np.uint64)).tolist() == [0.0]


def test_no_revision_with_a_single_distinct_return():
    core = Necsa([0.0], [1.0], grid=2, order=1)
    x = np.zeros((4, 1))
    for _ in range(3):
        np.testing.assert_array_equal(core.process_episode(x, np.ones(4)), np.ones(4))
    assert core.memory.mean_score == 0.0


def test_pattern_order_matters():
    core = Necsa([0.0], [1.0], grid=2, order=2)
    a = core.keys(np.array([[0.0], [1.0]]))
    b = core.keys(np.array([[1.0], [0.0]]))
    assert a[0] != b[0]
