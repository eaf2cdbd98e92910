"""The online Gymnasium wrapper: the backward window of SPEC section 7."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from necsa import Necsa
from necsa.adapters.gymnasium import NecsaRewardWrapper
from necsa.core import pattern_keys


def make_core():
    low = np.r_[-2 * np.ones(4), -3.0]
    return Necsa(low, -low, grid=3, order=2, epsilon=1.0)


def test_wrapper_rewards_follow_the_backward_window():
    env = NecsaRewardWrapper(gym.make("InvertedPendulum-v5"), make_core())
    ref = make_core()
    rng = np.random.default_rng(0)
    n_revised = 0
    for ep in range(30):
        obs, _ = env.reset(seed=ep)
        xs, raw, got = [], [], []
        done = False
        while not done:
            a = rng.uniform(-3, 3, size=1).astype(np.float32)
            xs.append(np.r_[obs.astype(np.float64), a.astype(np.float64)])
            obs, r, term, trunc, info = env.step(a)
            raw.append(info["necsa_raw_reward"])
            got.append(r)
            done = term or trunc
        xs, raw, got = np.array(xs), np.array(raw), np.array(got)
        cells = ref.cell_keys(xs)
        m = ref.order
        want = raw.copy()
        for t in range(m - 1, len(raw)):  # window of cells t-m+1 .. t, scored with the memory before
            want[t] += ref.deltas(pattern_keys(cells[t - m + 1 : t + 1], m))[0]
        np.testing.assert_allclose(got, want, atol=1e-12)
        n_revised += int((got != raw).sum())
        ref.process_episode(xs, raw)  # the memory is updated with the episode at its end
        assert len(env.necsa.memory) == len(ref.memory)
    assert n_revised > 20


def test_wrapper_width_check():
    with pytest.raises(ValueError, match="takes width 5, but mode 'state' gives 4"):
        NecsaRewardWrapper(gym.make("InvertedPendulum-v5"), make_core(), mode="state")


def test_wrapper_with_the_auto_abstraction():
    """projection_dim auto: no revision while it calibrates, revisions from the chosen grid after it."""
    low = np.r_[-2 * np.ones(4), -3.0]
    core = Necsa(low, -low, grid=3, order=2, projection_dim="auto", calibration_steps=150, seed=1)
    env = NecsaRewardWrapper(gym.make("InvertedPendulum-v5"), core)
    rng = np.random.default_rng(0)
    deltas_during, deltas_after = [], []
    for ep in range(40):
        env.reset(seed=ep)
        done = False
        while not done:
            calibrating = core.calibrating
            _, _, term, trunc, info = env.step(rng.uniform(-3, 3, size=1).astype(np.float32))
            (deltas_during if calibrating else deltas_after).append(info["necsa_delta"])
            done = term or trunc
    assert core.calibration is not None and deltas_during and not any(deltas_during)
    assert any(deltas_after)
