"""The DMControl authors' settings (issue 22): the fork's projection rule, DrQ-v2's per-task settings and
schedules, act-time features, CUDA generator states in checkpoints, pixel-task ids checked by --dry-run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from necsa import Necsa
from necsa.cli import main
from necsa.experiments.train import TrainConfig, build_core


def fork_cells(x: np.ndarray, p: np.ndarray, grid: int) -> np.ndarray:
    """The authors' DrQ-v2 fork's cells, written as their abstracter.py/interfaces.py compute them for x in
    [-1, 1]^D: min = (-1,...,-1) @ P, max = (1,...,1) @ P, unit = (max - min) / N (negative where a
    column sums below 0), index = int((z - min) / unit) (towards 0), clipped to [0, N - 1]."""
    z = x @ p
    lo, hi = -np.ones(p.shape[0]) @ p, np.ones(p.shape[0]) @ p
    idx = ((z - lo) / ((hi - lo) / grid)).astype(np.int64)
    return np.clip(idx, 0, grid - 1)


@pytest.mark.parametrize("seed", range(5))
def test_uniform_rule_is_the_forks_grid(seed):
    """The same partition as the fork's (its cell order is mirrored on columns that sum below 0)."""
    rng = np.random.default_rng(100 + seed)
    d, k, grid = 50, 24, 5
    core = Necsa(-np.ones(d), np.ones(d), grid=grid, order=3, projection_dim=k, seed=seed, projection_rule="uniform")
    p = core.abstraction.projection
    assert np.array_equal(p, np.random.default_rng(seed).uniform(-1, 1, (d, k)))
    # features like a trunk's: tanh of a spread around a mean, some beyond the (narrow) bounds
    x = np.tanh(rng.normal(0, 0.4, (2000, d)) + rng.normal(0, 0.3, d))
    ours = core.abstraction.cell_indices(x)
    theirs = fork_cells(x, p, grid)
    negative = p.sum(axis=0) < 0
    theirs[:, negative] = grid - 1 - theirs[:, negative]
    assert np.array_equal(ours, theirs)
    half = (core.abstraction.cell_high - core.abstraction.cell_low) / 2
    assert np.allclose(half, np.abs(p.sum(axis=0)))  # +-|sum_j P_jk|
    gaussian = Necsa(-np.ones(d), np.ones(d), grid=grid, order=3, projection_dim=k, seed=seed).abstraction
    assert np.allclose((gaussian.cell_high - gaussian.cell_low) / 2, np.abs(gaussian.projection).sum(axis=0))
    assert half.mean() * 4 < ((gaussian.cell_high - gaussian.cell_low) / 2).mean()  # the fork's cells are narrower


def test_the_rule_is_saved_with_the_memory_and_checked(tmp_path):
    rng = np.random.default_rng(0)
    core = Necsa(-np.ones(8), np.ones(8), grid=5, order=2, projection_dim=4, seed=3, projection_rule="uniform")
    for _ in range(5):
        core.process(rng.uniform(-1, 1, (40, 8)), rng.normal(size=40))
    core.save(tmp_path / "m.npz")
    back = Necsa.load(tmp_path / "m.npz")
    assert back.config.projection_rule == "uniform"
    assert np.array_equal(back.abstraction.cell_low, core.abstraction.cell_low)
    x = rng.uniform(-1, 1, (40, 8))
    assert np.array_equal(back.keys(x), core.keys(x))
    other = Necsa(-np.ones(8), np.ones(8), grid=5, order=2, projection_dim=4, seed=3)
    with pytest.raises(ValueError, match="projection_rule"):
        other.load_memory(tmp_path / "m.npz")
    with pytest.raises(ValueError, match="fixed projection"):
        Necsa(-np.ones(8), np.ones(8), projection_rule="uniform")  # no projection to draw
    with pytest.raises(ValueError, match="projection_rule"):
        Necsa(-np.ones(8), np.ones(8), projection_dim=4, projection_rule="sparse")


def test_dmc_presets_use_the_forks_rule_and_drqv2s_per_task_settings():
    for task in ("cartpole-balance", "hopper-stand", "walker-walk"):
        env = f"dm_control/{task}-v0"
        config = TrainConfig.make(env=env, algo="drqv2")
        assert build_core(config, None).config.projection_rule == "uniform"
        assert (
            build_core(TrainConfig.make(env=env, algo="drqv2", preset="paper"), None).config.projection_rule
            == "gaussian"
        )
        b = config.backbone_settings
        assert b.schedule == "official" and b.exploration_steps == 200_000
        assert (b.n_steps, b.batch_size) == ((1, 512) if task == "walker-walk" else (3, 256))
        fork = TrainConfig.make(env=env, algo="drqv2", schedule="fork").backbone_settings
        assert fork.exploration_steps == 1_000_000 and fork.n_steps == b.n_steps
    for task in ("reacher-easy", "cheetah-run"):
        config = TrainConfig.make(env=f"dm_control/{task}-v0", algo="drqv2")
        assert config.backbone_settings.exploration_steps == 1_000_000
    given = TrainConfig.make(env="dm_control/walker-walk-v0", algo="drqv2", n_steps=3, batch_size=64).flat()
    assert (given["n_steps"], given["batch_size"]) == (3, 64)  # the user's values win
    auto = TrainConfig.make(env="dm_control/walker-walk-v0", algo="drqv2", projection_dim="auto", learning_starts=4000)
    assert build_core(auto, None).config.projection_rule == "gaussian"  # auto draws its own
    with pytest.raises(ValueError, match="--schedule"):
        TrainConfig.make(env="Hopper-v5", schedule="fork")  # read by --algo drqv2 only
    with pytest.raises(ValueError, match="--schedule"):
        TrainConfig.make(env="dm_control/walker-walk-v0", algo="drqv2", schedule="slow")


def test_sweep_dry_run_catches_misspelled_pixel_task_ids(capsys):
    for env, algo, said in (("ALE/Qbret-v5", "rainbow", "Qbert"), ("ALE/Nothing-v5", "dqn", "unknown Atari game"),
                            ("dm_control/cartpole-balanse-v0", "drqv2", "unknown DMControl task"),
                            ("dm_control/cartpole", "drqv2", "not a DMControl id")):  # fmt: skip
        assert main(["sweep", "--env", env, "--algo", algo, "--out", "/nonexistent/sweep", "--dry-run"]) == 2
        assert said in capsys.readouterr().err
    assert main(["sweep", "--env", "dm_control/walker-walk-v0", "--algo", "drqv2", "--set", "schedule=official,fork",
                 "--out", "/nonexistent/sweep", "--dry-run"]) == 0  # fmt: skip
    assert capsys.readouterr().out.splitlines()[-1] == "4 runs"


def test_cuda_generator_states_go_into_checkpoints(monkeypatch):
    import torch

    from necsa.experiments.checkpoint import set_torch_rng_state, torch_rng_state

    states = [torch.tensor([1, 2, 3], dtype=torch.uint8)]
    restored = []
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: states)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", restored.append)
    blob = torch_rng_state(torch.device("cuda"))
    assert blob["cuda_rng"] is states and "torch_rng" in blob
    set_torch_rng_state(blob, torch.device("cuda"))
    assert restored == [states]
    cpu = torch_rng_state(torch.device("cpu"))
    assert "cuda_rng" not in cpu
    set_torch_rng_state(blob, torch.device("cpu"))  # resumed on a CPU: the CUDA states are not applied
    assert restored == [states]


def test_drqv2_abstracts_act_time_features(tmp_path, monkeypatch):
    """NECSA gets each step's features as computed when the agent acted (not recomputed at the end)."""
    pytest.importorskip("dm_control")
    from necsa.experiments.backbones import drqv2
    from necsa.experiments.train import train

    acted, processed = [], []
    act = drqv2.DrQv2Backbone.act

    def record(self, obs, explore):
        out = act(self, obs, explore)
        if explore:
            acted.append(self.episode_features[-1].copy())
        return out

    monkeypatch.setattr(drqv2.DrQv2Backbone, "act", record)
    original = Necsa.process
    monkeypatch.setattr(Necsa, "process", lambda self, x, r, values=None: processed.append(np.array(x)) or
                        original(self, x, r, values))  # fmt: skip
    config = TrainConfig.make(env="dm_control/cartpole-balance-v0", algo="drqv2", steps=2000, learning_starts=1000,
                         batch_size=4, eval_every=2000, eval_episodes=1, quiet=True, device="cpu",
                         out=str(tmp_path / "run"))  # fmt: skip
    run = train(config)
    assert len(processed) == 2 and all(len(x) == 500 for x in processed)
    assert np.array_equal(np.concatenate(processed), np.stack(acted))
    assert json.loads((run / "config.json").read_text())["settings"]["drqv2"]["schedule"] == "official"
