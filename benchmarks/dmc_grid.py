"""What NECSA's grid sees on DMControl pixels under both projection rules (issue 22; SPEC 2).

    python benchmarks/dmc_grid.py                         # cartpole-balance, 10 random-policy episodes, 5 draws
    python benchmarks/dmc_grid.py --policy RUN/policy.pt  # the episodes of a trained DrQ-v2 policy (mean action
                                                          # plus the final exploration noise 0.1)

The episodes' observations go through DrQ-v2's encoder and actor trunk (50 features in [-1, 1],
untrained from ``--seed``, or those of ``--policy``), computed per step as the agent acts. Each
episode is then fed, in order, to a NECSA core with the DMControl preset (projection to 24
dimensions, grid 5, m = 3, epsilon 1.0, score range starting at [0, 1]) under both rules:

- ``gaussian``: the paper's truncated-Gaussian matrix with interval-arithmetic bounds (+-sum_j |P_jk|);
- ``uniform``: the authors' DrQ-v2 fork, U(-1, 1) with the signed-column-sum bounds (+-|sum_j P_jk|).

Per rule and projection draw (``--draws`` seeds of the matrix) it reports, per episode: distinct
cells, distinct 3-step patterns, the hit rate against the memory of the episodes before it, and the
revision's share of the reward (mean |delta| / mean |reward| per step) with its sign (mean delta).
Writes ``--out`` (JSON, default ``benchmarks/results/dmc_grid.json``) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

RULES = ("gaussian", "uniform")


def collect(task: str, episodes: int, seed: int, policy: str | None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per episode: the trunk features of each step's observation (as the agent acts) and the rewards."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from necsa.experiments.backbones.drqv2 import Actor, Encoder
    from necsa.experiments.envs.dmc import make_dmc_env

    torch.manual_seed(seed)
    env = make_dmc_env(f"dm_control/{task}-v0")
    action_dim = int(np.prod(env.action_space.shape))
    encoder = Encoder(env.observation_space.shape[0])
    actor = Actor(encoder.repr_dim, action_dim)
    if policy:
        flat = torch.load(policy, weights_only=True)
        for name, module in (("encoder", encoder), ("actor", actor)):
            module.load_state_dict({k.split(".", 1)[1]: v for k, v in flat.items() if k.startswith(name + ".")})
    rng = np.random.default_rng(seed)
    feats, rewards = [], []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        f, r, done = [], [], False
        while not done:
            with torch.no_grad():
                h = actor.trunk(encoder(torch.as_tensor(obs[None]).float()))
                mean = torch.tanh(actor.policy(h))[0].numpy()
            f.append(h[0].numpy().astype(np.float64))
            action = np.clip(mean + rng.normal(0, 0.1, action_dim), -1, 1) if policy else rng.uniform(-1, 1, action_dim)
            obs, reward, terminated, truncated, _ = env.step(action.astype(np.float32))
            r.append(float(reward))
            done = terminated or truncated
        feats.append(np.stack(f))
        rewards.append(np.asarray(r))
        obs, _ = env.reset()
    env.close()
    return feats, rewards


def measure(feats: list[np.ndarray], rewards: list[np.ndarray], rule: str, draw: int) -> list[dict]:
    from necsa import Necsa

    d = feats[0].shape[1]
    core = Necsa(-np.ones(d), np.ones(d), grid=5, order=3, epsilon=1.0, projection_dim=24, seed=draw,
                 score_range=(0.0, 1.0), projection_rule=rule)  # fmt: skip
    rows = []
    for x, r in zip(feats, rewards, strict=True):
        cells = core.cell_keys(x)
        rev = core.process(x, r)
        rows.append(dict(
            cells=int(np.unique(cells).shape[0]), patterns=int(np.unique(rev.keys).shape[0]),
            hit_rate=rev.hit_rate, mean_delta=rev.mean_delta,
            delta_share=rev.mean_abs_delta / max(float(np.abs(r).mean()), 1e-12),
        ))  # fmt: skip
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="cartpole-balance")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--draws", type=int, default=5, help="projection matrices (seeds 0..draws-1)")
    p.add_argument("--seed", type=int, default=0, help="the networks' and the random policy's seed")
    p.add_argument("--policy", help="a DrQ-v2 run's policy.pt: act with its mean action (+ N(0, 0.1))")
    p.add_argument("--out", default="benchmarks/results/dmc_grid.json")
    args = p.parse_args()
    t0 = time.perf_counter()
    feats, rewards = collect(args.task, args.episodes, args.seed, args.policy)
    spread = float(np.concatenate(feats).std(axis=0).mean())
    source = f"policy {args.policy}" if args.policy else "random policy"
    steps, took = sum(len(r) for r in rewards), time.perf_counter() - t0
    print(f"{args.episodes} episodes of {args.task} ({source}), {steps} steps, feature std {spread:.3f}, {took:.0f} s")
    result = {"task": args.task, "policy": args.policy or "random", "episodes": args.episodes, "seed": args.seed,
              "feature_std": spread, "mean_reward": float(np.concatenate(rewards).mean()), "rules": {}}  # fmt: skip
    print(f"{'rule':<9} {'cells / ep':>14} {'patterns / ep':>15} {'hit rate (ep 2+)':>17} {'|delta|/|r|':>12} "
          f"{'mean delta':>11}")  # fmt: skip
    for rule in RULES:
        draws = [measure(feats, rewards, rule, draw) for draw in range(args.draws)]
        result["rules"][rule] = draws
        flat = [row for rows in draws for row in rows]
        later = [row for rows in draws for row in rows[1:]]

        def span(key: str, rows: list[dict]) -> str:
            v = np.array([row[key] for row in rows])
            return f"{v.min():.3g}-{v.max():.3g}"

        share, sign = np.mean([r["delta_share"] for r in later]), np.mean([r["mean_delta"] for r in later])
        print(f"{rule:<9} {span('cells', flat):>14} {span('patterns', flat):>15} {span('hit_rate', later):>17} "
              f"{share:>12.3f} {sign:>+11.4f}")  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
