"""Bad input at every core entry point is refused with a ValueError and changes nothing; damaged
saved files either fail with a named error or load as an identical object (issue 12)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from necsa import Necsa
from necsa.core.necsa import LIMIT

DIM = 3


def make(**kw) -> Necsa:
    return Necsa(-np.ones(DIM), np.ones(DIM), **{"grid": 4, "order": 2, "epsilon": 1.0, **kw})


def filled(**kw) -> Necsa:
    core = make(**kw)
    rng = np.random.default_rng(0)
    for _ in range(12):
        t = int(rng.integers(2, 40))
        core.process(rng.uniform(-1.2, 1.2, (t, DIM)), rng.normal(size=t))
    return core


def snapshot(core: Necsa):
    """Everything a refused call must leave as it was."""
    st_ = core.memory.state()
    tables = [(t.keys.copy(), t.sums.copy(), t.counts.copy(), t.main_size, t.sum_of_averages, t.sum_of_weights)
              for t in st_.tables]  # fmt: skip
    cal = None if core._calibration_data is None else [(x.copy(), r.copy()) for x, r, _ in core._calibration_data]
    return tables, st_.g_min, st_.g_max, st_.n_episodes, st_.return_sum, st_.baseline, cal, core.config


def assert_same(a, b) -> None:
    ta, tb = a[0], b[0]
    assert len(ta) == len(tb)
    for x, y in zip(ta, tb, strict=True):
        for u, v in zip(x, y, strict=True):
            assert np.array_equal(u, v) if isinstance(u, np.ndarray) else u == v
    assert a[1:6] == b[1:6] and a[7] == b[7]
    if a[6] is None:
        assert b[6] is None
    else:
        assert len(a[6]) == len(b[6]) and all(np.array_equal(p[0], q[0]) for p, q in zip(a[6], b[6], strict=True))


BAD_NUMBERS = [np.nan, np.inf, -np.inf, 1e300, -2 * LIMIT]


@st.composite
def bad_episode(draw):
    """An episode with one thing wrong: a value, a shape, a type, or no steps at all."""
    t = draw(st.integers(1, 20))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    x = rng.uniform(-1, 1, (t, DIM))
    r = rng.normal(size=t)
    kind = draw(st.sampled_from(["x value", "r value", "x shape", "r shape", "x type", "r type", "empty", "sum"]))
    if kind == "x value":
        x[draw(st.integers(0, t - 1)), draw(st.integers(0, DIM - 1))] = draw(st.sampled_from(BAD_NUMBERS))
    elif kind == "r value":
        r[draw(st.integers(0, t - 1))] = draw(st.sampled_from(BAD_NUMBERS))
    elif kind == "x shape":
        x = draw(st.sampled_from([x[:, :2], x[None], x[:, 0], np.zeros((t, DIM + 1))]))
    elif kind == "r shape":
        r = draw(st.sampled_from([r[:-1] if t > 1 else np.zeros(2), r[None], np.zeros((t, 2))]))
    elif kind == "x type":
        x = draw(st.sampled_from([[["a"] * DIM] * t, None, [[1.0, 2.0]] + [[1.0]], {"x": 1}]))
    elif kind == "r type":
        r = draw(st.sampled_from([["x"] * t, None, object()]))
    elif kind == "empty":
        x, r = np.zeros((0, DIM)), np.zeros(0)
    else:  # every reward in range, their sum beyond it
        r = np.full(max(t, 2), 0.9 * LIMIT)
        x = rng.uniform(-1, 1, (r.shape[0], DIM))
    return x, r, kind


VARIANTS = [{}, {"backoff": True, "baseline": "behaviour", "prior": 1.0, "capacity": 20},
            {"projection_dim": "auto", "calibration_steps": 1000}]  # fmt: skip


@pytest.mark.parametrize("kw", VARIANTS)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(episode=bad_episode(), method=st.sampled_from(["process", "process_episode", "revise", "keys"]))
def test_bad_episodes_are_refused_and_change_nothing(kw, episode, method):
    core = filled(**kw)
    before = snapshot(core)
    x, r, kind = episode
    if method == "keys":
        assume(kind.startswith("x"))  # only x goes into keys
    with pytest.raises(ValueError):
        if method == "keys":
            core.keys(x)
        else:
            getattr(core, method)(x, r)
    assert_same(before, snapshot(core))


@pytest.mark.parametrize("kw", VARIANTS)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(bad=st.sampled_from(BAD_NUMBERS + ["sum"]), where=st.sampled_from(["x", "r"]), steps=st.integers(0, 5))
def test_a_stream_step_is_atomic(kw, bad, where, steps):
    """Env 0 ends its episode with good data while env 1's data is bad: nothing changes at all."""
    core = filled(**kw)
    s = core.stream(2)
    rng = np.random.default_rng(steps)
    steps = max(steps, 1) if bad == "sum" else steps  # two rewards of 0.9 LIMIT sum beyond it
    for _ in range(steps):
        s.step(rng.uniform(-1, 1, (2, DIM)), np.array([0.5, 0.9 * LIMIT if bad == "sum" else 0.5]), np.zeros(2, bool))
    before, lengths = snapshot(core), s.lengths().tolist()
    x, r = rng.uniform(-1, 1, (2, DIM)), np.array([1.0, 0.9 * LIMIT if bad == "sum" else 1.0])
    if bad != "sum":
        if where == "x":
            x[1, 1] = bad
        else:
            r[1] = bad
    with pytest.raises(ValueError, match="env 1"):
        s.step(x, r, np.array([True, True]))
    assert_same(before, snapshot(core))
    assert s.lengths().tolist() == lengths


@pytest.mark.parametrize("values", [np.array([np.nan, 0.0]), np.zeros(3), np.array([1e300, 0.0]), ["a", "b"]])
def test_bad_values_are_refused(values):
    core = filled()
    before = snapshot(core)
    with pytest.raises(ValueError):
        core.process(np.zeros((2, DIM)), np.zeros(2), values=values)
    assert_same(before, snapshot(core))


@settings(max_examples=200, deadline=None)
@given(
    name=st.sampled_from(
        [
            "grid",
            "order",
            "epsilon",
            "projection_dim",
            "seed",
            "score_range",
            "baseline",
            "baseline_rate",
            "form",
            "gamma",
            "backoff",
            "prior",
            "target_hit_rate",
            "calibration_steps",
        ]
    ),  # fmt: skip
    value=st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**70), 2**70),
        st.floats(allow_nan=True),
        st.text(max_size=5),
        st.lists(st.floats(), max_size=3),
    ),  # fmt: skip
)
def test_any_setting_value_is_accepted_or_refused_with_a_value_error(name, value):
    """No value of any setting gives another exception than ValueError (or a working core)."""
    try:
        core = make(**{name: value})
    except ValueError as e:
        assert name in str(e) or "epsilon" in str(e)
        return
    core.process(np.zeros((3, DIM)), np.ones(3))  # an accepted value gives a working core


def test_deltas_refuse_bad_keys():
    core = filled()
    with pytest.raises(ValueError):
        core.deltas(["not a key"])
    with pytest.raises(ValueError):
        core.deltas(np.array([-1.5]))


# ------------------------------------------------------------------ damaged files
def core_state(core: Necsa):
    return snapshot(core)


@pytest.mark.parametrize("kw", VARIANTS + [{"projection_dim": 2, "seed": 4}])
def test_byte_flips_and_cuts_of_a_saved_memory(tmp_path, kw):
    """Every flipped byte and every cut of a saved memory either fails with a named ValueError or
    loads as an identical core (a flip in a byte the reader ignores)."""
    core = filled(**kw)
    path = core.save(tmp_path / "m.npz")
    data = path.read_bytes()
    want = core_state(core)
    rng = np.random.default_rng(1)
    positions = sorted(
        set(rng.integers(0, len(data), 300).tolist()) | set(range(0, 64)) | set(range(len(data) - 120, len(data)))
    )
    damaged = tmp_path / "d.npz"
    identical = failed = 0
    for pos in positions:
        flipped = bytearray(data)
        flipped[pos] ^= 1 << int(rng.integers(0, 8))
        damaged.write_bytes(bytes(flipped))
        try:
            loaded = Necsa.load(damaged)
        except ValueError as e:
            assert str(damaged) in str(e)
            failed += 1
            continue
        assert_same(want, core_state(loaded))
        identical += 1
    for cut in list(range(0, len(data), max(1, len(data) // 60))) + [len(data) - 1]:
        damaged.write_bytes(data[:cut])
        with pytest.raises(ValueError, match="d.npz"):
            Necsa.load(damaged)
    assert failed > len(positions) // 2  # most flips are caught, by the zip's CRCs or the checks


def test_load_memory_of_a_damaged_file_changes_nothing(tmp_path):
    core = filled()
    path = core.save(tmp_path / "m.npz")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    other = filled()
    before = snapshot(other)
    with pytest.raises(ValueError):
        other.load_memory(path)
    assert_same(before, snapshot(other))
