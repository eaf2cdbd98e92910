"""How coarse is the grid? Cell occupancy of a trained NECSA-TD3/DDPG policy's own trajectories.

    python benchmarks/cell_occupancy.py RUN_DIR [--episodes 5] [--out benchmarks/results/occupancy.json]

Rolls out the run's final policy (with its exploration noise, as in training) for a few episodes
and abstracts each step with the run's own core (its saved ``necsa_memory.npz``): per dimension of
x = concat(s, a), the share of values outside the bounds, the number of grid cells used and the
share of steps in the most used cell; then how many distinct cells and distinct m-step patterns the
steps make. Few cells per dimension and mostly distinct patterns mean that patterns rarely recur.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/occupancy.json"))
    args = ap.parse_args()

    import gymnasium as gym
    import torch
    from stable_baselines3 import DDPG, TD3

    from necsa import Necsa
    from necsa.experiments.train import load_config

    torch.set_num_threads(1)
    cfg = load_config(args.run)
    if cfg.mode != "state_action" or cfg.method != "necsa":
        raise SystemExit("this measures NECSA runs in state_action mode (MuJoCo)")
    env = gym.make(cfg.env)
    algo = TD3 if cfg.algo == "td3" else DDPG
    model = algo("MlpPolicy", env, policy_kwargs=dict(net_arch=list(cfg.hidden_sizes)), device="cpu", seed=0)
    model.policy.load_state_dict(torch.load(args.run / "policy.pt", weights_only=True))
    core = Necsa.load(args.run / "necsa_memory.npz")
    low, high = np.asarray(core.config.low), np.asarray(core.config.high)
    rng = np.random.default_rng(0)
    xs, episode_keys = [], []
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=10_000 + ep)
        done, rows = False, []
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            scale = (env.action_space.high - env.action_space.low) / 2
            action = np.clip(action + rng.normal(0, cfg.exploration_noise, action.shape) * scale,
                             env.action_space.low, env.action_space.high)  # fmt: skip
            rows.append(np.r_[obs, action])
            obs, _, term, trunc, _ = env.step(action)
            done = term or trunc
        x = np.array(rows)
        xs.append(x)
        episode_keys.append(core.keys(x))
    x = np.concatenate(xs)
    cells = np.clip(np.floor((x - low) / ((high - low) / core.config.grid)), 0, core.config.grid - 1).astype(int)
    keys = np.concatenate(episode_keys)
    result = {
        "run": str(args.run),
        "steps": int(x.shape[0]),
        "grid": core.config.grid,
        "outside_bounds": np.mean((x < low) | (x > high), axis=0).round(4).tolist(),
        "cells_used": [int(np.unique(cells[:, d]).size) for d in range(x.shape[1])],
        "modal_cell_share": [round(float(np.bincount(cells[:, d]).max() / len(x)), 3) for d in range(x.shape[1])],
        "distinct_cells": int(np.unique(core.cell_keys(x)).size),
        "windows": int(keys.size),
        "distinct_patterns": int(np.unique(keys).size),
        "windows_found_in_final_memory": float(core.memory.lookup(keys)[1].mean()) if keys.size else 0.0,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    for k, v in result.items():
        print(f"{k}: {v}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
