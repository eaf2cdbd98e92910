"""The public entry point: validation, batch lookup, streaming, saving."""

from __future__ import annotations

import io
import json
import os
import zipfile

import numpy as np
import pytest

from necsa import Necsa
from necsa.core.necsa import FORMAT_VERSION


def make_core(**kw) -> Necsa:
    args = dict(low=-np.ones(3), high=np.ones(3), grid=4, order=2, epsilon=1.0)
    args.update(kw)
    return Necsa(**args)


def random_episodes(n, dim=3, seed=0, max_len=80):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        t = int(rng.integers(1, max_len))
        out.append((rng.uniform(-1.2, 1.2, size=(t, dim)), rng.normal(size=t)))
    return out


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(low=[0.0, 1.0, 0.0], high=[1.0, 1.0, 1.0]), r"low\[1\] = 1.0 is not below high\[1\]"),
        (dict(low=[0.0, -np.inf, 0.0]), r"low\[1\] is -inf: every bound must be finite"),
        (dict(high=[1.0, np.nan, 1.0]), r"high\[1\] is nan"),
        (dict(low=[0.0, 0.0], high=[1.0, 1.0, 1.0]), "low has 2 dimensions but high has 3"),
        (dict(grid=1), "grid must be an integer >= 2"),
        (dict(grid=2.5), "grid must be an integer >= 2"),
        (dict(order=0), "order must be an integer >= 1"),
        (dict(epsilon=-0.1), "epsilon must be a finite number >= 0"),
        (dict(epsilon=float("nan")), "epsilon must be a finite number >= 0"),
        (dict(projection_dim=0), "projection_dim must be None or an integer >= 1"),
    ],
)
def test_bad_settings(kw, message):
    with pytest.raises(ValueError, match=message):
        make_core(**kw)


def test_nan_in_x_names_step_and_dimension():
    core = make_core()
    x = np.zeros((5, 3))
    x[3, 2] = np.nan
    with pytest.raises(ValueError, match="x holds a non-finite value \\(nan\\) at step 3, dimension 2"):
        core.process_episode(x, np.zeros(5))
    x[3, 2] = np.inf
    with pytest.raises(ValueError, match="at step 3, dimension 2"):
        core.process_episode(x, np.zeros(5))
    assert core.memory.n_episodes == 0


def test_bad_rewards_and_shapes():
    core = make_core()
    r = np.zeros(5)
    r[4] = np.inf
    with pytest.raises(ValueError, match="rewards holds a non-finite value \\(inf\\) at step 4"):
        core.process_episode(np.zeros((5, 3)), r)
    with pytest.raises(ValueError, match=r"x must have shape \(T, 3\).*got \(5, 4\)"):
        core.process_episode(np.zeros((5, 4)), np.zeros(5))
    with pytest.raises(ValueError, match=r"rewards must have shape \(5,\)"):
        core.process_episode(np.zeros((5, 3)), np.zeros(4))
    assert core.memory.n_episodes == 0


# ------------------------------------------------------------------ lookup and revision
def test_batch_deltas_match_episode_revision():
    core = make_core()
    eps = random_episodes(30)
    for x, r in eps[:-1]:
        core.process_episode(x, r)
    x, r = eps[-1]
    rev = core.revise(x, r)
    np.testing.assert_allclose(core.deltas(rev.keys), rev.deltas[: rev.keys.shape[0]])
    assert 0.0 <= rev.hit_rate <= 1.0
    assert rev.mean_abs_delta == pytest.approx(np.abs(rev.revised - r).mean())


def test_epsilon_scales_deltas_and_can_change():
    core = make_core(epsilon=1.0)
    for x, r in random_episodes(20):
        core.process_episode(x, r)
    keys = core.keys(random_episodes(1, seed=5)[0][0])
    d1 = core.deltas(keys)
    core.epsilon = 2.5
    np.testing.assert_allclose(core.deltas(keys), 2.5 * d1)
    with pytest.raises(ValueError, match="epsilon"):
        core.epsilon = -1


# ------------------------------------------------------------------ streaming
def test_stream_matches_process_episode_in_order_of_completion():
    n_envs, steps = 3, 400
    rng = np.random.default_rng(0)
    xs = rng.uniform(-1.2, 1.2, size=(steps, n_envs, 3))
    rs = rng.normal(size=(steps, n_envs))
    dones = rng.random((steps, n_envs)) < 0.05
    streamed = make_core()
    s = streamed.stream(n_envs)
    got = [fe for t in range(steps) for fe in s.step(xs[t], rs[t], dones[t])]
    assert len(got) == dones.sum()

    plain = make_core()
    start = np.zeros(n_envs, int)
    want = []
    for t in range(steps):
        for i in np.flatnonzero(dones[t]):
            want.append((i, plain.process_episode(xs[start[i] : t + 1, i], rs[start[i] : t + 1, i])))
            start[i] = t + 1
    for fe, (i, rev) in zip(got, want, strict=True):
        assert fe.env == i
        np.testing.assert_array_equal(fe.revised, rev)
    assert len(streamed.memory) == len(plain.memory)
    np.testing.assert_array_equal(s.lengths(), steps - start)


def test_stream_bad_input():
    s = make_core().stream(2)
    with pytest.raises(ValueError, match=r"x must have shape \(2, 3\)"):
        s.step(np.zeros((3, 3)), np.zeros(2), np.zeros(2, bool))
    with pytest.raises(ValueError, match="no steps"):
        s.close(0)
    x = np.zeros((2, 3))
    x[1, 0] = np.nan
    with pytest.raises(ValueError, match="env 1: x holds a non-finite value"):  # refused at once (atomic step)
        s.step(x, np.zeros(2), np.zeros(2, bool))
    assert s.lengths().tolist() == [0, 0]
    with pytest.raises(ValueError, match="n_envs"):
        make_core().stream(0)


# ------------------------------------------------------------------ saving
def filled_core(**kw) -> Necsa:
    core = make_core(**kw)
    for x, r in random_episodes(25, dim=core.dim):
        core.process_episode(x, r)
    return core


@pytest.mark.parametrize("kw", [{}, {"projection_dim": 2, "seed": 3}])
def test_save_load_round_trip(tmp_path, kw):
    core = filled_core(**kw)
    path = core.save(tmp_path / "core.npz")
    loaded = Necsa.load(path)
    assert loaded.config == core.config
    a, b = core.memory.state(), loaded.memory.state()
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_array_equal(a.sums, b.sums)
    np.testing.assert_array_equal(a.counts, b.counts)
    assert (a.g_min, a.g_max, a.n_episodes) == (b.g_min, b.g_max, b.n_episodes)
    assert loaded.memory.mean_score == pytest.approx(core.memory.mean_score, abs=1e-12)
    # both continue identically
    x, r = random_episodes(1, seed=9)[0]
    np.testing.assert_array_equal(core.process_episode(x, r), loaded.process_episode(x, r))
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


@pytest.mark.parametrize("kw", [{}, {"projection_dim": 2, "seed": 3}, {"backoff": True, "capacity": 40},
                                {"projection_dim": "auto", "calibration_steps": 10_000}])  # fmt: skip
def test_pickle_and_deepcopy_go_through_the_saved_format(tmp_path, kw):
    """A core pickles (SB3's model.save pickles replay_buffer_kwargs; Ray and multiprocessing pickle
    arguments) as the bytes of its saved file: the copy is what Necsa.load would give, and continues
    identically; a damaged pickle fails as a damaged file does."""
    import copy
    import pickle

    core = filled_core(**kw)
    data = pickle.dumps(core)
    loaded = Necsa.load(core.save(tmp_path / "core.npz"))
    assert zipfile.is_zipfile(io.BytesIO(pickle.loads(data).__reduce__()[1][0]))  # a plain npz, as save writes
    x, r = random_episodes(1, seed=9)[0]
    expected = loaded.process_episode(x, r)
    for other in (pickle.loads(data), copy.deepcopy(core)):
        assert other is not core and other.config == core.config and other.calibrating == core.calibrating
        np.testing.assert_array_equal(other.process_episode(x, r), expected)
    np.testing.assert_array_equal(core.process_episode(x, r), expected)  # the original was not changed by copying
    rebuild, (blob,) = core.__reduce__()
    with pytest.raises(ValueError, match="pickled Necsa core.*not a readable NECSA file"):
        rebuild(blob[: len(blob) // 2])  # cut bytes are refused as a cut file is


def test_empty_core_round_trip(tmp_path):
    loaded = Necsa.load(make_core().save(tmp_path / "c.npz"))
    assert len(loaded.memory) == 0 and loaded.memory.n_episodes == 0


def test_saved_file_is_plain_arrays(tmp_path):
    path = filled_core().save(tmp_path / "c.npz")
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
        assert meta["version"] == FORMAT_VERSION
        assert set(f.files) == {"meta", "keys", "sums", "counts"}


def test_truncated_file_fails_clearly(tmp_path):
    path = filled_core().save(tmp_path / "c.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        Necsa.load(path)


def rewrite_meta(path, **changes):
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    meta.update(changes)
    arrays["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def test_other_version_fails_clearly(tmp_path):
    path = filled_core().save(tmp_path / "c.npz")
    rewrite_meta(path, version=FORMAT_VERSION + 1)
    with pytest.raises(ValueError, match=f"file format version {FORMAT_VERSION + 1}"):
        Necsa.load(path)


def test_load_memory_for_other_dimensions_fails_and_changes_nothing(tmp_path):
    path = filled_core().save(tmp_path / "c.npz")
    other = Necsa(-np.ones(4), np.ones(4), grid=4, order=2)
    x, r = random_episodes(3, dim=4)[0]
    other.process_episode(x, r)
    before = other.memory.state()
    with pytest.raises(ValueError, match="other settings \\(high, low differ\\)"):
        other.load_memory(path)
    after = other.memory.state()
    np.testing.assert_array_equal(before.keys, after.keys)
    # same settings but another epsilon: fine
    same = make_core(epsilon=0.3)
    same.load_memory(path)
    assert len(same.memory) > 0 and same.epsilon == 0.3


def test_corrupt_memory_arrays_fail(tmp_path):
    path = filled_core().save(tmp_path / "c.npz")
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["keys"] = arrays["keys"][::-1].copy()
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ValueError, match="not strictly increasing"):
        Necsa.load(path)


def test_not_a_zip(tmp_path):
    p = tmp_path / "x.npz"
    p.write_text("hello")
    with pytest.raises(ValueError, match="not a readable NECSA file"):
        Necsa.load(p)


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    core = filled_core()
    path = core.save(tmp_path / "c.npz")
    old = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        core.save(path)
    assert path.read_bytes() == old
    assert os.listdir(tmp_path) == ["c.npz"]
    assert zipfile.is_zipfile(path)


def test_q_measure_scores_patterns_by_their_window_values():
    """values= (the Q-value ablation): each window adds the mean of its m step values."""
    rng = np.random.default_rng(3)
    core = Necsa(np.zeros(2), np.ones(2), grid=3, order=2, epsilon=0.5)
    sums: dict[int, float] = {}
    counts: dict[int, int] = {}
    lo, hi = np.inf, -np.inf
    for _ in range(30):
        t = int(rng.integers(1, 12))
        x, r, v = rng.uniform(0, 1, (t, 2)), rng.normal(size=t), rng.normal(size=t)
        keys = core.keys(x)
        w = (v[:-1] + v[1:]) / 2
        expected = np.zeros(t)
        if keys.size:
            span = hi - lo if hi > lo else 0.0
            mean_c = np.mean([(sums[k] / counts[k] - lo) / span for k in sums]) if sums and span else 0.0
            for i, k in enumerate(keys.tolist()):
                if k in sums and span:
                    c = np.clip((sums[k] / counts[k] - lo) / span, 0, 1)
                    expected[i] = 0.5 * (c - mean_c)
        rev = core.process(x, r, values=v)
        np.testing.assert_allclose(rev.deltas, expected, atol=1e-9)
        for k, wv in zip(keys.tolist(), w, strict=True):
            sums[k] = sums.get(k, 0.0) + wv
            counts[k] = counts.get(k, 0) + 1
        if keys.size:
            lo, hi = min(lo, w.min()), max(hi, w.max())
    assert core.memory.g_min == pytest.approx(lo) and core.memory.g_max == pytest.approx(hi)
    st = core.memory.state()
    got = dict(zip(st.keys.tolist(), (st.sums / st.counts).tolist(), strict=True))
    assert got == pytest.approx({k: sums[k] / counts[k] for k in sums})
    with pytest.raises(ValueError, match="values must have shape"):
        core.process(np.zeros((3, 2)), np.zeros(3), values=np.zeros(2))


# ------------------------------------------------------------------ SPEC 8 and 10 settings
VARIANTS = [
    {"score_range": (0.0, 1000.0)},
    {"baseline": "behaviour", "baseline_rate": 0.3},
    {"baseline": "episode"},
    {"form": "potential", "gamma": 0.9},
    {"backoff": True},
    {"prior": 2.0},
    {"backoff": True, "prior": 1.0, "baseline": "behaviour", "form": "potential", "score_range": (-1.0, 1.0)},
    {"capacity": 30},
    {"capacity": 7, "backoff": True, "prior": 2.0},
]


@pytest.mark.parametrize("kw", VARIANTS)
def test_variant_save_load_continues_bit_for_bit(tmp_path, kw):
    core = filled_core(**kw)
    loaded = Necsa.load(core.save(tmp_path / "core.npz"))
    assert loaded.config == core.config
    a, b = core.memory.state(), loaded.memory.state()
    assert len(a.tables) == len(b.tables) == (core.order if core.config.backoff else 1)
    for ta, tb in zip(a.tables, b.tables, strict=True):
        for name in ("keys", "sums", "counts"):
            np.testing.assert_array_equal(getattr(ta, name), getattr(tb, name))
        assert (ta.main_size, ta.sum_of_averages, ta.sum_of_weights) == (
            tb.main_size,
            tb.sum_of_averages,
            tb.sum_of_weights,
        )
    assert (a.g_min, a.g_max, a.n_episodes, a.return_sum, a.baseline) == (
        b.g_min, b.g_max, b.n_episodes, b.return_sum, b.baseline)  # fmt: skip
    for x, r in random_episodes(5, seed=9):
        np.testing.assert_array_equal(core.process_episode(x, r), loaded.process_episode(x, r))
    assert core.memory.baseline == loaded.memory.baseline


def test_version_1_file_loads_with_the_defaults(tmp_path):
    """A file written before the SPEC 8/10 settings existed (format version 1) still loads."""
    core = filled_core()
    path = core.save(tmp_path / "c.npz")
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    table = meta.pop("tables")[0]
    for k in ("return_sum", "baseline"):
        meta.pop(k)
    for k in ("score_range", "baseline", "baseline_rate", "form", "gamma", "backoff", "prior"):
        meta["config"].pop(k)
    meta.update(version=1, main_size=table["main_size"], sum_of_averages=table["sum_of_averages"])
    arrays["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    loaded = Necsa.load(path)
    assert loaded.config == core.config
    np.testing.assert_array_equal(loaded.memory.state().keys, core.memory.state().keys)
    x, r = random_episodes(1, seed=4)[0]
    np.testing.assert_array_equal(core.process_episode(x, r), loaded.process_episode(x, r))
    make_core().load_memory(path)  # and fits a core of the same settings


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"baseline": "recent"}, "baseline must be one of all, behaviour, episode"),
        ({"form": "multiplicative"}, "form must be one of additive, potential"),
        ({"baseline_rate": 0.0}, "baseline_rate must be in"),
        ({"baseline_rate": "0.1"}, "baseline_rate must be a finite number"),
        ({"gamma": 1.5}, "gamma must be in"),
        ({"prior": -1.0}, "prior must be a finite number >= 0"),
        ({"prior": float("nan")}, "prior must be a finite number"),
        ({"backoff": "yes"}, "backoff must be True or False"),
        ({"score_range": (5.0, 1.0)}, "score_range must be a pair"),
        ({"score_range": 3.0}, "score_range must be None or a pair"),
        ({"capacity": 0}, "capacity must be None"),
        ({"capacity": 2.5}, "capacity must be None"),
        ({"capacity": "10"}, "capacity must be None"),
    ],
)
def test_bad_variant_settings_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        make_core(**kw)


@pytest.mark.parametrize("kw", [{"baseline": "episode"}, {"form": "potential"}, {"backoff": True}])
def test_single_window_lookups_refuse_whole_episode_settings(kw):
    core = filled_core(**kw)
    with pytest.raises(ValueError, match="needs the whole episode"):
        core.deltas(core.memory.state().keys[:3])


def test_behaviour_baseline_in_batch_lookups():
    core = filled_core(baseline="behaviour")
    keys = core.memory.state().keys[:50]
    scores, _ = core.memory.scores(keys)
    assert core.memory.baseline is not None
    np.testing.assert_allclose(core.deltas(keys), core.epsilon * (scores - core.memory.baseline))


def test_score_range_defines_scores_from_the_first_episode():
    core = Necsa([0.0], [1.0], grid=2, order=1, epsilon=1.0, score_range=(0.0, 10.0))
    core.process_episode(np.zeros((4, 1)), np.ones(4))  # return 4: the range stays [0, 10]
    assert (core.memory.g_min, core.memory.g_max) == (0.0, 10.0)
    # cell 0: A = 4, score 0.4, c_bar 0.4 (one pattern): delta 0; a second pattern moves c_bar
    core.process_episode(np.ones((2, 1)), np.full(2, 10.0))  # return 20: range [0, 20], cell 1 A = 20
    out = core.process_episode(np.zeros((1, 1)), np.zeros(1))
    np.testing.assert_allclose(out, [4 / 20 - (4 / 20 + 20 / 20) / 2])


# ------------------------------------------------------------------ SPEC 12: auto abstraction
def walk_episodes(n, dim=30, seed=0, length=60):
    rng = np.random.default_rng(seed)
    return [(np.cumsum(rng.normal(0, 0.1, (length, dim)), axis=0), rng.normal(size=length)) for _ in range(n)]


def auto_core(**kw):
    args = dict(low=-np.ones(30), high=np.ones(30), grid=5, order=3, projection_dim="auto", calibration_steps=200,
                seed=1)  # fmt: skip
    args.update(kw)
    return Necsa(**args)


@pytest.mark.parametrize("stop_after", [2, 5, 9])  # during the calibration, on its last episode, after it
def test_auto_save_load_continues_bit_for_bit(tmp_path, stop_after):
    episodes = walk_episodes(14)
    core = auto_core(baseline="behaviour")
    for x, r in episodes[:stop_after]:
        core.process(x, r)
    loaded = Necsa.load(core.save(tmp_path / "auto.npz"))
    assert loaded.calibrating == core.calibrating
    assert (loaded.calibration is None) == (core.calibration is None)
    for x, r in episodes[stop_after:]:
        a, b = core.process(x, r), loaded.process(x, r)
        np.testing.assert_array_equal(a.revised, b.revised)
        assert (a.calibrated is None) == (b.calibrated is None)
    assert core.calibration == loaded.calibration and not core.calibrating
    np.testing.assert_array_equal(core.abstraction.projection, loaded.abstraction.projection)
    np.testing.assert_array_equal(core.memory.state().keys, loaded.memory.state().keys)


def test_auto_calibration_is_deterministic_and_logged():
    a, b = auto_core(), auto_core()
    for x, r in walk_episodes(6):
        a.process(x, r)
        b.process(x, r)
    assert a.calibration == b.calibration
    cal = a.calibration
    assert [c.dim for c in cal.candidates] == [24, 16, 12, 8, 6, 4, 3, 2, None]  # D = 30 > 24: none last
    assert cal.steps == 240 and cal.episodes == 4  # the episode that reached 200 steps ends it
    assert "hit rate" in cal.reason and len(a.memory) > 0  # the calibration episodes were replayed
    assert a.memory.n_episodes == 6


def test_auto_revise_and_add_while_calibrating():
    core = auto_core()
    x, r = walk_episodes(1)[0]
    rev = core.revise(x, r)
    np.testing.assert_array_equal(rev.revised, r)
    with pytest.raises(ValueError, match="use process"):
        core.add(rev)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"projection_dim": "fine"}, "projection_dim must be None or an integer"),
        ({"target_hit_rate": 0.0}, "target_hit_rate must be in"),
        ({"calibration_steps": 0}, "calibration_steps must be an integer >= 1"),
        ({"calibration_steps": 2.5}, "calibration_steps must be an integer >= 1"),
    ],
)
def test_bad_auto_settings_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        auto_core(**kw)


def test_bounded_memory_keeps_the_most_recent_patterns():
    core = make_core(capacity=25)
    for x, r in random_episodes(30, seed=3):
        core.process_episode(x, r)
        assert len(core.memory) <= 25
    assert len(core.memory) == 25
    loaded_counts = core.memory.counts()
    assert loaded_counts.shape == (25,) and loaded_counts.min() >= 1
    unbounded = make_core()
    for x, r in random_episodes(30, seed=3):
        unbounded.process_episode(x, r)
    assert len(unbounded.memory) > 25
