"""The Tianshou replay buffers against the core (SPEC section 7, ``episode`` revision) and against
Tianshou's own buffers (with a core that changes nothing they must behave exactly as Tianshou's)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pytest.importorskip("tianshou")

from tianshou.data import Batch, PrioritizedVectorReplayBuffer, VectorReplayBuffer  # noqa: E402

from necsa import Necsa  # noqa: E402
from necsa.adapters.tianshou import (  # noqa: E402
    NecsaPrioritizedReplayBuffer,
    NecsaPrioritizedVectorReplayBuffer,
    NecsaVectorReplayBuffer,
)

W = np.array([[1.0, -0.5], [0.3, 0.8], [-0.7, 0.2]])  # a fixed "hidden feature" map of 3-d observations


def core(**kw) -> Necsa:
    return Necsa(-np.full(2, 1.5), np.full(2, 1.5), grid=3, order=2, epsilon=kw.pop("epsilon", 1.0), **kw)


class CountingFeatures:
    def __init__(self) -> None:
        self.calls: list[int] = []

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.calls.append(len(obs))
        return np.asarray(obs, dtype=np.float64) @ W


def collect(buf, lengths, seed=0, rew_dim=None):
    """Add steps as a vector collector does (every env each step, ``buffer_ids`` = all envs);
    ``lengths[e]`` are env e's episode lengths. Returns the finished episodes in the order the buffer
    revises them (end step, then env) as ``(env, x, rewards, slots)``."""
    rng = np.random.default_rng(seed)
    n = len(lengths)
    ends = [set(np.cumsum(ls).tolist()) for ls in lengths]
    steps = min(max(e) for e in ends)
    opened = [([], [], []) for _ in range(n)]
    episodes = []
    for t in range(1, steps + 1):
        obs = rng.uniform(-1, 1, (n, 3))
        rew = rng.normal(size=(n,) if rew_dim is None else (n, rew_dim))
        done = np.array([t in e for e in ends])
        batch = Batch(obs=obs, act=np.zeros(n, int), rew=rew, terminated=done, truncated=np.zeros(n, bool),
                      obs_next=rng.uniform(-1, 1, (n, 3)), info=[{}] * n)  # fmt: skip
        ptrs = buf.add(batch, buffer_ids=np.arange(n))[0]
        for e in range(n):
            opened[e][0].append(obs[e] @ W)
            opened[e][1].append(rew[e])
            opened[e][2].append(int(ptrs[e]))
        for e in np.flatnonzero(done):
            episodes.append((int(e), *map(np.array, opened[e])))
            opened[e] = ([], [], [])
    return episodes


@pytest.mark.parametrize("cls", [NecsaVectorReplayBuffer, NecsaPrioritizedVectorReplayBuffer])
def test_vector_buffer_revises_each_envs_episodes_with_one_core(cls):
    kw = dict(alpha=0.6, beta=0.4) if cls is NecsaPrioritizedVectorReplayBuffer else {}
    features = CountingFeatures()
    buf = cls(3 * 200, 3, necsa=core(), feature_fn=features, **kw)
    lengths = [[12, 30, 5, 41, 9, 60], [7, 7, 7, 50, 3, 40, 43], [100, 20, 25, 12]]  # all three end at step 157
    episodes = collect(buf, lengths)
    ref = core()
    for e, x, r, slots in episodes:
        revised = ref.process_episode(x, r)
        np.testing.assert_allclose(buf.rew[slots], revised)
        np.testing.assert_allclose(buf.raw_rew[slots], r)
        assert all(buf.buffers[e].maxsize * e <= s < buf.buffers[e].maxsize * (e + 1) for s in slots)
    assert len(buf.necsa.memory) == len(ref.memory) > 0 and buf.necsa.memory.n_episodes == len(episodes)
    records = buf.pop_finished()
    assert [r.env for r in records] == [e for e, *_ in episodes]
    assert sum(features.calls) == sum(len(x) for _, x, _, _ in episodes)  # each step featurized once
    assert len(features.calls) < len(episodes)  # episodes ending at the same add share one call
    assert buf.n_adds == 3 * 157


def test_episodes_longer_than_their_sub_buffer_are_revised_whole():
    size = 40
    features = CountingFeatures()
    buf = NecsaVectorReplayBuffer(2 * size, 2, necsa=core(), feature_fn=features)
    episodes = collect(buf, [[25, 130, 7, 61], [97, 3, 44, 79]], seed=3)  # both envs' last episodes end together
    assert max(len(x) for _, x, _, _ in episodes) > 3 * size
    ref = core()
    last = {}
    for e, x, r, slots in episodes:
        last[e] = (ref.process_episode(x, r), slots)  # every step's vector from its own observation
    np.testing.assert_array_equal(buf.necsa.memory.state().keys, ref.memory.state().keys)
    np.testing.assert_allclose(buf.necsa.memory.state().sums, ref.memory.state().sums)
    for revised, slots in last.values():  # the slots still holding the episode have its revised rewards
        keep = min(len(slots), size)
        np.testing.assert_allclose(buf.rew[slots[-keep:]], revised[-keep:])
    assert sum(features.calls) == sum(len(x) for _, x, _, _ in episodes)


def test_vector_rewards_are_revised_per_component():
    n_envs = 2
    lengths = [[10, 14, 6, 20], [8, 22, 20]]
    f = lambda o: o @ W  # noqa: E731
    given = NecsaVectorReplayBuffer(200, n_envs, necsa=[core(), core(epsilon=0.5)], feature_fn=f)
    copied = NecsaVectorReplayBuffer(200, n_envs, necsa=core(), feature_fn=f)
    for buf in (given, copied):
        episodes = collect(buf, lengths, rew_dim=2)
        refs = [core(), core(epsilon=0.5)] if buf is given else [core(), core()]
        for _e, x, r, slots in episodes:
            for j, ref in enumerate(refs):
                np.testing.assert_allclose(buf.rew[slots, j], ref.process_episode(x, r[:, j]))
            np.testing.assert_allclose(buf.raw_rew[slots], r)
        assert len(buf.cores) == 2 and buf.cores[0] is not buf.cores[1]
        assert len(buf.pop_finished()) == 2 * len(episodes)


def test_a_reward_of_another_shape_is_refused_before_the_buffer_changes():
    buf = NecsaVectorReplayBuffer(100, 2, necsa=core(), feature_fn=lambda o: o @ W)
    collect(buf, [[5, 5], [4, 6]])
    before = (len(buf), buf.rew.copy(), buf.n_adds)
    bad = Batch(obs=np.zeros((2, 3)), act=np.zeros(2, int), rew=np.zeros((2, 2)), terminated=np.zeros(2, bool),
                truncated=np.zeros(2, bool), obs_next=np.zeros((2, 3)), info=[{}] * 2)  # fmt: skip
    with pytest.raises(ValueError, match=r"takes scalar rewards .* shape \(2,\)"):
        buf.add(bad, buffer_ids=[0, 1])
    assert len(buf) == before[0] and buf.n_adds == before[2]
    np.testing.assert_array_equal(buf.rew, before[1])
    state = NecsaVectorReplayBuffer(100, 2, necsa=core())  # state mode: flattened 3-d observations
    with pytest.raises(ValueError, match=r"observations of width 3, but the NECSA core takes 2.*feature_fn"):
        state.add(bad, buffer_ids=[0, 1])
    assert len(state) == 0
    with pytest.raises(ValueError, match="different widths"):
        NecsaVectorReplayBuffer(100, 2, necsa=[core(), Necsa(np.zeros(1), np.ones(1), grid=2, order=1)])
    with pytest.raises(TypeError, match="necsa must be"):
        NecsaVectorReplayBuffer(100, 2, necsa="core")


@pytest.mark.parametrize(
    ("ours", "theirs", "kw"),
    [(NecsaVectorReplayBuffer, VectorReplayBuffer, {}),
     (NecsaPrioritizedVectorReplayBuffer, PrioritizedVectorReplayBuffer, dict(alpha=0.6, beta=0.4))],
)  # fmt: skip
def test_a_core_that_revises_nothing_leaves_tianshous_buffer_as_it_is(ours, theirs, kw, tmp_path):
    """epsilon 0: the revised rewards are the raw ones, so every array, every sample and every n-step
    return must equal what Tianshou's own buffer gives (a pickled copy and an HDF5 round trip too)."""
    a = ours(4 * 30, 4, necsa=core(epsilon=0.0), feature_fn=CountingFeatures(), **kw)
    b = theirs(4 * 30, 4, **kw)
    lengths = [[9, 40, 3, 30], [17, 17, 17, 31], [82], [5] * 16]
    collect(a, lengths, seed=4)
    collect(b, lengths, seed=4)
    for key in ("obs", "act", "rew", "terminated", "truncated", "done", "obs_next"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        assert getattr(a, key).dtype == getattr(b, key).dtype
    np.testing.assert_array_equal(a.raw_rew, b.rew)
    for buf in (a, b):
        np.random.seed(7)  # noqa: NPY002 (Tianshou samples with numpy's global RNG)
        buf.sampled = buf.sample_indices(64)
    np.testing.assert_array_equal(a.sampled, b.sampled)
    idx = a.sampled
    for n in (1, 3):  # Tianshou's n-step indices and the rewards along them
        steps_a, steps_b = [idx], [idx]
        for _ in range(n - 1):
            steps_a.append(a.next(steps_a[-1]))
            steps_b.append(b.next(steps_b[-1]))
        np.testing.assert_array_equal(np.stack(steps_a), np.stack(steps_b))
        np.testing.assert_array_equal(a.rew[np.stack(steps_a)], b.rew[np.stack(steps_b)])
    if kw:
        np.testing.assert_allclose(a.get_weight(idx), b.get_weight(idx))
    c = pickle.loads(pickle.dumps(a))
    np.testing.assert_array_equal(c.rew, a.rew)
    assert c.necsa.memory.n_episodes == a.necsa.memory.n_episodes > 0
    a.save_hdf5(str(tmp_path / "buffer.hdf5"))  # Tianshou saves the buffer's __dict__, the core included
    h = ours.load_hdf5(str(tmp_path / "buffer.hdf5"))
    np.testing.assert_array_equal(h.rew, a.rew)
    np.testing.assert_array_equal(h.raw_rew, a.raw_rew)
    assert h.necsa.memory.n_episodes == a.necsa.memory.n_episodes and len(h) == len(a)


def test_single_env_buffer_revises_episodes_and_checkpoints():
    make = lambda: Necsa(np.zeros(1), np.ones(1), grid=3, order=2, epsilon=0.5)  # noqa: E731
    buf, ref = NecsaPrioritizedReplayBuffer(500, alpha=0.5, beta=0.4, necsa=make()), make()
    rng = np.random.default_rng(1)
    episodes = []
    for _ in range(12):
        t = int(rng.integers(2, 15))
        obs, rew = rng.uniform(0, 1, (t, 1)), rng.normal(size=t)
        for i in range(t):
            done = i == t - 1
            buf.add(Batch(obs=obs[i], act=0, rew=rew[i], terminated=done, truncated=False, obs_next=obs[i], info={}))
        episodes.append((obs, rew))
    start = 0
    for obs, rew in episodes:
        np.testing.assert_allclose(buf.rew[start : start + len(rew)], ref.process_episode(obs, rew))
        np.testing.assert_allclose(buf.raw_rew[start : start + len(rew)], rew)
        start += len(rew)
    assert len(buf.necsa.memory) == len(ref.memory) and len(buf.pop_finished()) == 12
    # a checkpoint's extra arrays restore the raw rewards and the add count, and drop the open episode
    buf.add(Batch(obs=obs[0], act=0, rew=1.0, terminated=False, truncated=False, obs_next=obs[0], info={}))
    saved = {k: np.array(v, copy=True) for k, v in buf.checkpoint_extra().items()}
    assert all(k.startswith("extra/") for k in saved)
    fresh = NecsaPrioritizedReplayBuffer(500, alpha=0.5, beta=0.4, necsa=make())
    fresh.restore_extra(saved)
    np.testing.assert_array_equal(fresh.raw_rew, buf.raw_rew)
    assert fresh.n_adds == buf.n_adds == start + 1 and all(not ep.ptrs for ep in fresh._open)
    with pytest.raises(ValueError, match="raw rewards of shape"):
        NecsaPrioritizedReplayBuffer(400, alpha=0.5, beta=0.4, necsa=make()).restore_extra(saved)
