"""The SB3 replay buffer against the core (SPEC section 7: episode and sample modes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from necsa import Necsa
from necsa.adapters.sb3 import NecsaReplayBuffer

OBS, ACT = 3, 2
obs_space = spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
act_space = spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))


def make_core(**variants):
    low = np.r_[-np.ones(OBS), act_space.low]
    high = np.r_[np.ones(OBS), act_space.high]
    return Necsa(low, high, grid=2, order=2, epsilon=1.0, **variants)


# each SPEC 8 / SPEC 10 setting on its own, and all of them together
VARIANTS = [
    {},
    {"score_range": (0.0, 10.0)},
    {"baseline": "behaviour", "baseline_rate": 0.2},
    {"baseline": "episode"},
    {"form": "potential", "gamma": 0.99},
    {"backoff": True},
    {"prior": 1.0},
    {"score_range": (-5.0, 5.0), "baseline": "behaviour", "form": "potential", "backoff": True, "prior": 2.0},
]


def feed(buf, steps, n_envs, seed=0, p_done=0.08):
    """Feed random transitions; return per env the list of finished episodes
    (x, raw rewards, buffer positions)."""
    rng = np.random.default_rng(seed)
    open_eps = [([], [], []) for _ in range(n_envs)]
    done_eps = []
    for _ in range(steps):
        obs = rng.uniform(-1.2, 1.2, (n_envs, OBS)).astype(np.float32)
        a = rng.uniform(-1, 1, (n_envs, ACT)).astype(np.float32)  # SB3's rescaled action
        r = rng.normal(size=n_envs).astype(np.float32)
        done = rng.random(n_envs) < p_done
        pos = buf.pos
        buf.add(obs, obs, a, r, done, [{} for _ in range(n_envs)])
        for i in range(n_envs):
            env_a = buf.env_action(a[i]) if hasattr(buf, "env_action") else a[i]  # SB3's own buffer: unused
            open_eps[i][0].append(np.r_[obs[i].astype(np.float64), env_a])
            open_eps[i][1].append(float(r[i]))
            open_eps[i][2].append(pos)
            if done[i]:
                done_eps.append((i, *map(np.array, open_eps[i])))
                open_eps[i] = ([], [], [])
    return done_eps


@pytest.mark.parametrize("variants", VARIANTS)
@pytest.mark.parametrize("n_envs", [1, 3])
def test_episode_mode_writes_revised_rewards_with_wraparound(n_envs, variants):
    core = make_core(**variants)
    buf = NecsaReplayBuffer(60, obs_space, act_space, "cpu", n_envs=n_envs, necsa=core, revision="episode")
    size = buf.buffer_size  # SB3 splits the capacity between the envs
    episodes = feed(buf, 400, n_envs)
    assert buf.full  # the buffer wrapped around several times
    # what each slot must hold: the revised reward if the last transition written there belongs to a
    # finished episode, its raw reward otherwise (a still open episode)
    ref = make_core(**variants)
    expected = buf.raw_rewards.astype(np.float64).copy()
    write_order = {}  # (slot, env) -> (global step index, value)
    step_of = {}
    for env, x, r, pos in episodes:
        revised = ref.process_episode(x, r.astype(np.float32).astype(np.float64))
        for p, v in zip(pos, revised, strict=True):
            step_of.setdefault((p, env), []).append(v)
    for (p, env), values in step_of.items():
        write_order[(p, env)] = values[-1]
    n_open = [0] * n_envs  # steps of each env's open episode overwrite the newest slots
    for env in range(n_envs):
        n_open[env] = int(buf._ep_len[env])
    last_pos = (buf.pos - 1) % size
    for (p, env), v in write_order.items():
        age = (last_pos - p) % size  # 0 for the newest slot
        if age >= n_open[env]:
            expected[p, env] = v
    np.testing.assert_allclose(buf.rewards, expected.astype(np.float32), atol=1e-6)
    assert len(buf.necsa.memory) == len(ref.memory) > 0
    assert (buf.rewards != buf.raw_rewards).sum() >= 5 * n_envs
    assert len(buf.pop_finished()) == len(episodes) and buf.finished == []


def test_episode_mode_exact_slots_of_the_last_episode():
    buf = NecsaReplayBuffer(50, obs_space, act_space, "cpu", n_envs=1, necsa=make_core(), revision="episode")
    episodes = feed(buf, 300, 1, seed=3, p_done=0.1)
    ref = make_core()
    for _, x, r, _ in episodes:
        revised = ref.process_episode(x, r.astype(np.float32).astype(np.float64))
    env, x, r, pos = episodes[-1]
    # slots written after the last finished episode belong to the open one: compare the others
    np.testing.assert_allclose(buf.rewards[pos[-50:], 0], revised[-50:].astype(np.float32), atol=1e-6)
    np.testing.assert_array_equal(buf.raw_rewards[pos[-50:], 0], r[-50:].astype(np.float32))


@pytest.mark.parametrize("variants", [{}, {"baseline": "behaviour", "prior": 1.0, "score_range": (0.0, 5.0)}])
def test_sample_mode_sampled_rewards_match_core_lookup(variants):
    buf = NecsaReplayBuffer(160, obs_space, act_space, "cpu", n_envs=2, necsa=make_core(**variants), revision="sample")
    episodes = feed(buf, 500, 2, seed=1)
    assert (buf.rewards == buf.raw_rewards).all()  # the buffer keeps raw rewards
    core = make_core(**variants)
    keys = {}
    for env, x, r, pos in episodes:
        k = core.keys(x)
        core.process_episode(x, r.astype(np.float32).astype(np.float64))
        for t, p in enumerate(pos):
            keys[(p, env)] = k[t] if t < len(k) else None
    np.random.seed(0)  # noqa: NPY002 (the buffer draws env indices as SB3 does)
    inds = np.arange(80)
    s = buf._get_samples(inds)
    np.random.seed(0)  # noqa: NPY002 (the buffer draws env indices as SB3 does)
    envs = np.random.randint(0, 2, size=80)  # noqa: NPY002
    got = s.rewards.numpy().reshape(-1)
    n_revised = 0
    for j, (p, e) in enumerate(zip(inds, envs, strict=True)):
        raw = buf.raw_rewards[p, e]
        if buf.has_key[p, e]:
            assert buf.pattern_keys[p, e] == keys[(p, e)]
            want = raw + core.deltas(np.array([keys[(p, e)]], dtype=np.uint64))[0]
            n_revised += want != raw
        else:
            want = raw
        assert got[j] == pytest.approx(want, abs=1e-5)
    assert n_revised > 10
    assert isinstance(s.rewards, torch.Tensor)


def test_width_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="takes vectors of width 5, but mode 'state' gives 3"):
        NecsaReplayBuffer(10, obs_space, act_space, "cpu", necsa=make_core(), mode="state")
    with pytest.raises(ValueError, match="revision must be"):
        NecsaReplayBuffer(10, obs_space, act_space, "cpu", necsa=make_core(), revision="later")


@pytest.mark.parametrize(
    ("variants", "name"),
    [({"baseline": "episode"}, "baseline='episode'"), ({"form": "potential"}, "form='potential'"),
     ({"backoff": True}, "backoff=True")],
)  # fmt: skip
def test_sample_mode_refuses_whole_episode_settings(variants, name):
    with pytest.raises(ValueError, match=name):
        NecsaReplayBuffer(10, obs_space, act_space, "cpu", necsa=make_core(**variants), revision="sample")


def test_sample_mode_rekeys_the_calibration_episodes():
    """With an auto abstraction, the keys stored while it calibrated are replaced by the chosen grid's."""

    def auto():
        low = np.r_[-np.ones(OBS), act_space.low]
        high = np.r_[np.ones(OBS), act_space.high]
        return Necsa(low, high, grid=3, order=2, projection_dim="auto", calibration_steps=60, seed=2)

    buf = NecsaReplayBuffer(400, obs_space, act_space, "cpu", n_envs=2, necsa=auto(), revision="sample")
    episodes = feed(buf, 150, 2, seed=5)
    assert not buf.necsa.calibrating
    ref = auto()
    want = {}
    for _env, x, r, _pos in episodes:  # the same core, fed the same episodes: its final keys per slot
        ref.process(x, r.astype(np.float32).astype(np.float64))
    for env, x, _, pos in episodes:
        for t, k in enumerate(ref.keys(x)):
            want[(pos[t], env)] = k
    assert ref.calibration == buf.necsa.calibration
    checked = 0
    for (p, env), k in want.items():
        assert buf.has_key[p, env]
        assert buf.pattern_keys[p, env] == k
        checked += 1
    assert checked > 100


def test_sb3_model_with_a_necsa_buffer_saves_and_loads(tmp_path):
    """SB3's ``model.save`` pickles ``replay_buffer_kwargs``, the core included (it used to fail:
    "cannot pickle '_thread.lock'"); the loaded model's buffer revises with the memory as saved."""
    import gymnasium as gym
    from stable_baselines3 import TD3

    env = gym.make("Pendulum-v1")
    low = np.r_[env.observation_space.low, env.action_space.low]
    high = np.r_[env.observation_space.high, env.action_space.high]
    core = Necsa(low, high, grid=5, order=3, epsilon=1.0)
    kw = dict(replay_buffer_class=NecsaReplayBuffer, replay_buffer_kwargs=dict(necsa=core), learning_starts=200,
              batch_size=32, policy_kwargs=dict(net_arch=[16, 16]), seed=0)  # fmt: skip
    model = TD3("MlpPolicy", env, **kw)
    model.learn(400)
    assert core.memory.n_episodes == 2 and len(core.memory) > 0
    model.save(tmp_path / "model")
    loaded = TD3.load(tmp_path / "model", env=gym.make("Pendulum-v1"))
    copy = loaded.replay_buffer.necsa
    assert copy is not core and copy.config == core.config
    np.testing.assert_array_equal(copy.memory.state().keys, core.memory.state().keys)
    loaded.learn(200, reset_num_timesteps=False)  # trains on, revising with the saved memory
    assert copy.memory.n_episodes == 3 and core.memory.n_episodes == 2


class CountingFeatures:
    """A fixed linear map of the observations, counting its calls (what ``HiddenFeatures`` would do)."""

    W = np.array([[1.0, -0.5], [0.3, 0.8], [-0.7, 0.2]])

    def __init__(self) -> None:
        self.calls: list[int] = []

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.calls.append(len(obs))
        return np.asarray(obs, dtype=np.float64) @ self.W


def hidden_core():
    return Necsa(-np.full(2, 1.5), np.full(2, 1.5), grid=3, order=2, epsilon=1.0)


@pytest.mark.parametrize("optimize", [False, True])
def test_hidden_mode_revises_episodes_longer_than_the_buffer_whole(optimize):
    """An episode longer than the buffer is revised whole, each step's vector computed from its own
    observation (taken just before SB3 overwrites it; with ``optimize_memory_usage`` SB3 writes the
    next observation one slot ahead, so a step's observation lives one add less)."""
    n_envs, size = 2, 40
    features = CountingFeatures()
    buf = NecsaReplayBuffer(size * n_envs, obs_space, spaces.Discrete(3), "cpu", n_envs=n_envs,
                            optimize_memory_usage=optimize, handle_timeout_termination=False,
                            necsa=hidden_core(), mode="hidden", feature_fn=features)  # fmt: skip
    rng = np.random.default_rng(0)
    ref, episodes, open_eps = hidden_core(), [], [([], [], []) for _ in range(n_envs)]
    lengths = [[25, 130, 7, 61], [97, 3, 44, 79]]  # per env, three longer than the buffer; both end together
    ends = [np.cumsum(ls) for ls in lengths]
    for t in range(int(min(e[-1] for e in ends))):
        obs = rng.uniform(-1, 1, (n_envs, OBS)).astype(np.float32)
        r = rng.normal(size=n_envs).astype(np.float32)
        done = np.array([t + 1 in e for e in ends])
        pos = buf.pos
        buf.add(obs, rng.uniform(-1, 1, (n_envs, OBS)).astype(np.float32), np.zeros((n_envs, 1)), r, done,
                [{} for _ in range(n_envs)])  # fmt: skip
        for i in range(n_envs):
            open_eps[i][0].append(obs[i].astype(np.float64) @ CountingFeatures.W)
            open_eps[i][1].append(float(r[i]))
            open_eps[i][2].append(pos)
        for i in np.flatnonzero(done):  # episodes end in env order within one add, as the buffer does them
            episodes.append((i, *map(np.array, open_eps[i])))
            open_eps[i] = ([], [], [])
    assert max(len(x) for _, x, _, _ in episodes) > 3 * size
    last = {}
    for env, x, r, pos in episodes:
        revised = ref.process(x, r.astype(np.float64))
        last[env] = (revised.revised, pos)
    assert len(buf.necsa.memory) == len(ref.memory) > 0
    np.testing.assert_array_equal(buf.necsa.memory.state().keys, ref.memory.state().keys)
    np.testing.assert_allclose(buf.necsa.memory.state().sums, ref.memory.state().sums)
    assert (buf._ep_len == 0).all()  # both envs' last episodes ended at the last add
    for env, (revised, pos) in last.items():  # the slots that still hold it have its revised rewards
        keep = min(len(pos), size)
        np.testing.assert_allclose(buf.rewards[pos[len(pos) - keep :], env], revised[-keep:].astype(np.float32),
                                   atol=1e-6)  # fmt: skip
    assert sum(features.calls) == sum(len(x) for _, x, _, _ in episodes)  # each step featurized once


def test_hidden_mode_featurizes_episodes_ending_together_in_one_call():
    features = CountingFeatures()
    buf = NecsaReplayBuffer(300, obs_space, spaces.Discrete(3), "cpu", n_envs=3, handle_timeout_termination=False,
                            necsa=hidden_core(), mode="hidden", feature_fn=features)  # fmt: skip
    for t in range(10):
        o = np.full((3, OBS), 0.1 * t, np.float32)
        buf.add(o, o, np.zeros((3, 1)), np.ones(3, np.float32), np.array([t == 9] * 3), [{}] * 3)
    assert features.calls == [30]
    assert buf.necsa.memory.n_episodes == 3


def test_hidden_mode_without_feature_fn_is_a_clear_error():
    buf = NecsaReplayBuffer(30, obs_space, spaces.Discrete(3), "cpu", handle_timeout_termination=False,
                            necsa=hidden_core(), mode="hidden")  # fmt: skip
    o = np.zeros((1, OBS), np.float32)
    with pytest.raises(ValueError, match="needs feature_fn"):
        buf.add(o, o, np.zeros((1, 1)), np.ones(1, np.float32), np.array([True]), [{}])


@pytest.mark.parametrize(("revision", "n_steps"), [("episode", 1), ("sample", 1), ("episode", 3)])
def test_a_core_that_revises_nothing_samples_as_sb3s_buffer(revision, n_steps):
    """epsilon 0: every stored array, every sampled batch (values, dtypes, device) and the n-step
    returns must be SB3's own, with and without a VecNormalize env normalising the batch."""
    from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from necsa.adapters.sb3 import NecsaNStepReplayBuffer

    kw = dict(n_steps=n_steps, gamma=0.9) if n_steps > 1 else {}
    theirs_cls = NStepReplayBuffer if n_steps > 1 else ReplayBuffer
    ours_cls = NecsaNStepReplayBuffer if n_steps > 1 else NecsaReplayBuffer
    core = Necsa(np.r_[-np.ones(OBS), act_space.low], np.r_[np.ones(OBS), act_space.high], grid=2, order=2,
                 epsilon=0.0)  # fmt: skip
    ours = ours_cls(60, obs_space, act_space, "cpu", n_envs=2, necsa=core, revision=revision, **kw)
    theirs = theirs_cls(60, obs_space, act_space, "cpu", n_envs=2, **kw)
    for buf in (ours, theirs):
        feed(buf, 170, 2, seed=6, p_done=0.1)
    assert core.memory.n_episodes > 10
    for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(ours, key), getattr(theirs, key))
        assert getattr(ours, key).dtype == getattr(theirs, key).dtype
    norm = VecNormalize(DummyVecEnv([lambda: __import__("gymnasium").make("Pendulum-v1")]), gamma=0.9)
    norm.obs_rms.mean, norm.obs_rms.var = np.full(OBS, 0.3), np.full(OBS, 2.0)
    norm.ret_rms.var = np.array(4.0)
    for env in (None, norm):
        batches = []
        for buf in (ours, theirs):
            np.random.seed(3)  # noqa: NPY002 (SB3 samples with numpy's global RNG)
            batches.append(buf.sample(32, env=env))
        for a, b in zip(*batches, strict=True):
            if a is None or b is None:  # SB3's discounts: n-step buffers only
                assert a is b
                continue
            assert a.dtype == b.dtype and a.device == b.device
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_vector_reward_is_refused_by_name_before_the_buffer_changes():
    buf = NecsaReplayBuffer(30, obs_space, act_space, "cpu", n_envs=2, necsa=make_core())
    o, a = np.zeros((2, OBS), np.float32), np.zeros((2, ACT), np.float32)
    with pytest.raises(ValueError, match="one scalar reward per env"):
        buf.add(o, o, a, np.zeros((2, 3), np.float32), np.array([False, False]), [{}, {}])
    assert buf.pos == 0 and buf.n_adds == 0
