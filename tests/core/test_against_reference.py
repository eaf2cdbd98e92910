"""The fast core against the plain reference of SPEC sections 2-6."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import necsa.core.memory as memory_module
from necsa import Necsa
from necsa.core import pattern_keys
from tests.reference import ReferenceAutoNecsa, ReferenceNecsa, percentile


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
    assert core.memory.g_mean == pytest.approx(sum(ref.returns) / max(len(ref.returns), 1), rel=1e-12, abs=1e-12)
    if ref.b is None:
        assert core.memory.baseline is None
    else:
        assert core.memory.baseline == pytest.approx(ref.b, rel=1e-9, abs=1e-12)
    # every stored pattern's average agrees, in every table (every order with back-off)
    assert core.memory.table_sizes() == [len(ref.tables[k]) for k in ref.orders]
    assert core.memory.mean_scores() == pytest.approx([ref.mean_score(k) for k in ref.orders], abs=1e-9)
    if ref.capacity is not None:  # a bounded memory holds exactly the reference's patterns, by key
        for i, k in enumerate(ref.orders):
            pats = list(ref.tables[k])
            avg, found = core.memory.lookup(np.array([ref.key(p) for p in pats], dtype=np.uint64), table=i)
            assert found.all()
            np.testing.assert_allclose(avg, [ref.average(p, k) for p in pats], rtol=1e-12, atol=1e-9)
        return
    for x, _ in episodes:
        cells = core.cell_keys(x)
        ref_cells = [ref.cell(row) for row in x.tolist()]
        for i, k in enumerate(ref.orders):
            avg, found = core.memory.lookup(pattern_keys(cells, k), table=i)
            assert found.all()
            for t in range(len(ref_cells) - k + 1):
                want = ref.average(tuple(ref_cells[t : t + k]), k)
                assert avg[t] == pytest.approx(want, rel=1e-12, abs=1e-9)


def run_both(episodes, low, high, grid, order, epsilon, projection_dim=None, seed=0, **variants):
    core = Necsa(
        low, high, grid=grid, order=order, epsilon=epsilon, projection_dim=projection_dim, seed=seed, **variants
    )
    ref = ReferenceNecsa(low, high, grid, order, epsilon, projection=core.abstraction.projection, **variants)
    for x, r in episodes:
        rev = core.process(x, r)
        want = ref.process_episode(x.tolist(), r.tolist())
        np.testing.assert_allclose(rev.revised, want, rtol=1e-9, atol=1e-9)
        found = ref.found if core.config.backoff else ref.found[: max(len(ref.found) - order + 1, 0)]
        assert rev.found.tolist() == found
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
        t = draw(st.integers(1, 25))  # includes lengths below the order (an empty episode is refused)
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


@st.composite
def variants(draw):
    """Every setting of SPEC 8 (score range) and SPEC 10, drawn together."""
    return dict(
        score_range=draw(st.sampled_from([None, (-5.0, 5.0), (0.0, 1000.0)])),
        baseline=draw(st.sampled_from(["all", "behaviour", "episode"])),
        baseline_rate=draw(st.sampled_from([0.05, 0.5, 1.0])),
        form=draw(st.sampled_from(["additive", "potential"])),
        gamma=draw(st.sampled_from([0.0, 0.9, 0.99, 1.0])),
        backoff=draw(st.booleans()),
        prior=draw(st.sampled_from([0.0, 0.5, 1.0, 4.0])),
        capacity=draw(st.sampled_from([None, None, 1, 3, 10, 40])),
    )


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(episode_sets(), variants())
def test_variants_match_reference(case, settings_):
    episodes, low, high, grid, order, epsilon = case
    run_both(episodes, low, high, grid, order, epsilon, **settings_)


@pytest.mark.parametrize("baseline", ["all", "behaviour", "episode"])
@pytest.mark.parametrize("form", ["additive", "potential"])
@pytest.mark.parametrize("backoff", [False, True])
@pytest.mark.parametrize("prior", [0.0, 2.0])
def test_every_combination_on_long_episodes(baseline, form, backoff, prior):
    """Each combination of the SPEC 10 settings on longer episodes with many repeated patterns."""
    rng = np.random.default_rng(11)
    low, high = -np.ones(3), np.ones(3)
    episodes = []
    for _ in range(25):
        t = int(rng.integers(1, 60))
        episodes.append((rng.normal(0, 0.6, size=(t, 3)), rng.normal(1.0, 2.0, size=t)))
    core, _ = run_both(
        episodes, low, high, grid=3, order=3, epsilon=1.5, baseline=baseline, form=form, backoff=backoff, prior=prior,
        score_range=(0.0, 50.0),
    )  # fmt: skip
    assert len(core.memory) > 20


def test_random_long_episodes_with_many_patterns():
    rng = np.random.default_rng(1)
    low, high = -np.ones(6), np.ones(6)
    episodes = []
    for _ in range(40):
        t = int(rng.integers(1, 200))
        episodes.append((rng.normal(0, 0.7, size=(t, 6)), rng.normal(1.0, 2.0, size=t)))
    core, _ = run_both(episodes, low, high, grid=3, order=3, epsilon=1.0)
    assert len(core.memory) > 100


@pytest.mark.parametrize("capacity,prior", [(60, 0.0), (150, 1.0), (400, 0.0)])
def test_bounded_memory_both_eviction_paths(monkeypatch, capacity, prior):
    """SPEC 11 over many episodes: evictions served by the eviction queue (one scan of the main run
    for many episodes) and by the scan of both runs give the reference's memory after every episode."""
    calls = {"_pop_queue": 0, "evict": 0}
    for name in calls:  # count the calls of both
        method = getattr(memory_module._Table, name)

        def counted(self, *args, _method=method, _name=name):
            calls[_name] += 1
            return _method(self, *args)

        monkeypatch.setattr(memory_module._Table, name, counted)
    rng = np.random.default_rng(capacity)
    low, high = -np.ones(3), np.ones(3)
    episodes = []
    for _ in range(50):  # random walks: patterns recur within and across episodes, and new ones appear
        t = int(rng.integers(5, 60))
        episodes.append((np.clip(np.cumsum(rng.normal(0, 0.3, size=(t, 3)), axis=0), -1, 1), rng.normal(1, 2, size=t)))
    core = Necsa(low, high, grid=4, order=2, epsilon=1.0, capacity=capacity, prior=prior)
    ref = ReferenceNecsa(low, high, 4, 2, 1.0, capacity=capacity, prior=prior)
    for i, (x, r) in enumerate(episodes):
        np.testing.assert_allclose(core.process(x, r).revised, ref.process_episode(x.tolist(), r.tolist()), atol=1e-9)
        if i % 10 == 9:
            check_memory_matches(core, ref, episodes[: i + 1])
    assert len(core.memory) == capacity
    assert 0 < calls["_pop_queue"] < calls["evict"]  # both paths were taken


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


# ------------------------------------------------------------------ SPEC 12: the auto abstraction
@st.composite
def calibration_cases(draw):
    dim = draw(st.sampled_from([2, 3, 5, 9, 26]))
    grid = draw(st.integers(2, 6))
    order = draw(st.integers(1, 3))
    k = draw(st.integers(1, 120))
    target = draw(st.sampled_from([0.05, 0.2, 0.5, 1.0]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(["walk", "coarse"]))
    episodes = []
    for _ in range(draw(st.integers(1, 10))):
        t = draw(st.integers(1, 30))
        if kind == "walk":  # smooth trajectories: low projections recur
            x = np.cumsum(rng.normal(0, 0.3, (t, dim)), axis=0)
        else:  # few distinct values: ties between candidates
            x = rng.integers(-1, 2, (t, dim)).astype(float)
        episodes.append((x, rng.normal(size=t)))
    variants_ = draw(st.sampled_from([{}, {"backoff": True, "baseline": "behaviour"}, {"prior": 1.0}]))
    return episodes, dim, grid, order, k, target, variants_


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(calibration_cases())
def test_auto_abstraction_matches_reference(case):
    """Calibration ending mid-episode (K inside an episode), with one episode only, or never; ties."""
    episodes, dim, grid, order, k, target, variants_ = case
    low, high = -2 * np.ones(dim), 2 * np.ones(dim)
    core = Necsa(low, high, grid=grid, order=order, epsilon=1.0, projection_dim="auto", seed=5,
                 target_hit_rate=target, calibration_steps=k, **variants_)  # fmt: skip
    ref = ReferenceAutoNecsa(low, high, grid, order, 1.0, 5, target, k, **variants_)
    for x, r in episodes:
        was_calibrating = core.calibrating
        got = core.process(x, r)
        want = ref.process_episode(x.tolist(), r.tolist())
        np.testing.assert_allclose(got.revised, want, rtol=1e-9, atol=1e-9)
        # only the episode that ends the calibration carries every calibration episode's new keys
        assert (got.calibrated is not None) == (was_calibrating and not core.calibrating)
        if got.calibrated is not None:
            assert len(got.calibrated) == len(ref.kept)
            np.testing.assert_array_equal(got.calibrated[-1], got.keys)
    if ref.choice is None:
        assert core.calibrating and core.calibration is None and len(core.memory) == 0
        return
    d, bounds, rates = ref.choice
    cal = core.calibration
    assert [c.dim for c in cal.candidates] == [r[0] for r in rates]
    np.testing.assert_allclose([c.hit_rate for c in cal.candidates], [r[1] for r in rates], atol=1e-12)
    assert cal.choice.dim == d
    np.testing.assert_allclose(cal.choice.low, bounds[0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cal.choice.high, bounds[1], rtol=1e-9, atol=1e-9)
    assert len(core.memory) == len(ref.inner.memory)
    assert core.memory.n_episodes == len(ref.inner.returns)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.integers(-3, 3), min_size=1, max_size=120),
    st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3),
    st.sampled_from([1, 99, 50, 25.5]),
)
def test_reference_percentile_is_numpys_to_the_bit(cells, weights, q):
    """The calibration's grid edges come from percentiles; the reference's must equal numpy's bit for
    bit, or a projected value that lies exactly on an edge (common with discrete data, e.g. 0 between
    symmetric bounds) falls into another cell in the reference than in the core."""
    v = [c * w for c in cells for w in weights]  # many ties and symmetric values
    assert percentile(v, q) == float(np.percentile(np.array(v), q))
