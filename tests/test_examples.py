"""The examples a user copies from (examples/): they run, and NECSA does in them what they say."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from necsa import Necsa

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_own_dqn_revises_its_buffer_at_each_episode_end(capsys):
    own_dqn = example("own_dqn")
    out = own_dqn.run(steps=3000, seed=1, quiet=True)
    core, stored, raw = out["core"], out["stored_rewards"], out["raw_rewards"]
    assert core.memory.n_episodes == len(out["returns"]) > 20  # every finished episode, once
    assert np.all(raw == 1.0)  # CartPole's reward
    changed = stored != raw
    assert 0 < changed.mean() < 1  # revised where a pattern was known, from the second episode on
    # the last episode is still open: its steps keep their raw rewards until it ends
    lengths = np.cumsum([int(g) for g in out["returns"]])
    assert not changed[lengths[-1] :].any() and len(stored) == 3000
    plain = own_dqn.run(steps=3000, seed=1, necsa=False, quiet=True)
    assert plain["core"] is None and np.array_equal(plain["stored_rewards"], plain["raw_rewards"])
    assert own_dqn.main(["--steps", "1500", "--seed", "2"]) == 0
    assert "episodes; mean return of the last 20" in capsys.readouterr().out


def test_sb3_td3_example_revises_saves_and_reloads(tmp_path):
    sb3_td3 = example("sb3_td3")
    out = sb3_td3.run(steps=1200, seed=0, out=tmp_path)
    episodes, stored, raw = out["episodes"], out["stored_rewards"], out["raw_rewards"]
    assert len(episodes) == 6 and len(stored) == 1200  # Pendulum's episodes are 200 steps
    for i, rec in enumerate(episodes):  # the buffer holds each episode's revised rewards, as its record says
        s = slice(200 * i, 200 * (i + 1))
        assert stored[s].sum() == pytest.approx(rec.revised_return, rel=1e-4, abs=1e-3)
        assert raw[s].sum() == pytest.approx(rec.raw_return, rel=1e-4, abs=1e-3)
    assert (stored != raw).any() and np.isfinite(out["evaluation"])
    saved = Necsa.load(tmp_path / "necsa_memory.npz")
    assert saved.memory.n_episodes == 6 and (tmp_path / "policy.zip").exists()


def test_tianshou_dqn_example_revises_the_collectors_buffer():
    pytest.importorskip("tianshou")
    tianshou_dqn = example("tianshou_dqn")
    out = tianshou_dqn.run(steps=2000, seed=0, quiet=True)
    records, buffer, core = out["records"], out["buffer"], out["core"]
    assert len(records) == len(out["returns"]) == core.memory.n_episodes > 20
    envs = tianshou_dqn.ENVS
    assert {rec.env for rec in records} == set(range(envs))  # every training env's episodes reach the core
    size = buffer.maxsize // envs
    start = [e * size for e in range(envs)]  # each env's sub-buffer holds its episodes in order (no wrap yet)
    for rec in records:
        a, b = start[rec.env], start[rec.env] + rec.length
        assert buffer.rew[a:b].sum() == pytest.approx(rec.revised_return, abs=1e-6)
        assert buffer.raw_rew[a:b].sum() == pytest.approx(rec.raw_return) == rec.length  # CartPole: 1 a step
        start[rec.env] = b
    assert max(s - e * size for e, s in enumerate(start)) < size
    assert any(rec.revised_return != rec.raw_return for rec in records) and np.isfinite(out["evaluation"])
