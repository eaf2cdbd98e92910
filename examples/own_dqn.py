"""NECSA in an agent of your own: a CleanRL-style DQN on CartPole-v1, in one file, no RL library.

    python examples/own_dqn.py [--steps 30000] [--seed 0] [--no-necsa]

What NECSA needs from a training loop is two moments (README, "Use the core in your own agent"):

1. every env step, store the transition as you would anyway and remember which replay slot it went
   to, with the vector the core abstracts (here the state: ``mode="state"``);
2. when the episode ends, give the core the episode's vectors and raw rewards in one call
   (``core.process_episode``) and write the revised rewards it returns into those slots. The core
   revises with its memory as it stood, then remembers the episode.

Everything else is an ordinary DQN (CleanRL's ``dqn.py`` settings for CartPole, with a shorter
warm-up and exploration for a short run): the learner never sees NECSA, only revised rewards.
"""

from __future__ import annotations

import argparse
import copy

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from necsa import Necsa

# CartPole's velocities are unbounded in its observation space; these bounds hold its states
# (positions end the episode at 2.4 and 0.21 rad), and values beyond them fall in the edge cells.
BOUND = np.array([2.4, 3.0, 0.21, 3.5])


def run(steps: int = 30_000, seed: int = 0, necsa: bool = True, quiet: bool = False) -> dict:
    """Train; returns the episodes' returns, the core, and the buffer's raw and stored rewards."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    env = gym.make("CartPole-v1")
    core = Necsa(-BOUND, BOUND, grid=10, order=3, epsilon=0.5, seed=seed) if necsa else None

    q = nn.Sequential(nn.Linear(4, 120), nn.ReLU(), nn.Linear(120, 84), nn.ReLU(), nn.Linear(84, 2))
    target = copy.deepcopy(q)
    opt = torch.optim.Adam(q.parameters(), lr=2.5e-4)
    size, batch, gamma, starts = 10_000, 128, 0.99, 1_000
    obs_buf, next_buf = np.zeros((size, 4), np.float32), np.zeros((size, 4), np.float32)
    act_buf, term_buf = np.zeros(size, np.int64), np.zeros(size, np.float32)
    rew_buf, raw_buf = np.zeros(size, np.float32), np.zeros(size, np.float32)

    episode_slots: list[int] = []  # moment 1: where this episode's steps went
    returns: list[float] = []
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        eps = max(0.05, 1.0 - 0.95 * t / (0.5 * steps))
        if rng.random() < eps:
            action = int(rng.integers(2))
        else:
            with torch.no_grad():
                action = int(q(torch.as_tensor(obs)).argmax())
        next_obs, reward, terminated, truncated, _ = env.step(action)
        slot = t % size
        obs_buf[slot], next_buf[slot], act_buf[slot] = obs, next_obs, action
        rew_buf[slot] = raw_buf[slot] = reward
        term_buf[slot] = float(terminated)  # a time-limit cut is not terminal: bootstrap through it
        episode_slots.append(slot)
        obs = next_obs
        if terminated or truncated:  # moment 2: the whole episode, once
            slots = np.array(episode_slots)
            if core is not None:
                rew_buf[slots] = core.process_episode(obs_buf[slots], raw_buf[slots])
            returns.append(float(raw_buf[slots].sum()))
            if not quiet and len(returns) % 20 == 0:
                extra = f"  patterns {len(core.memory)}" if core is not None else ""
                print(f"step {t + 1:6d}  episode {len(returns):4d}  mean return of the last 20 "
                      f"{np.mean(returns[-20:]):6.1f}{extra}")  # fmt: skip
            episode_slots = []
            obs, _ = env.reset()
        if t >= starts and t % 10 == 0:
            i = rng.integers(min(t + 1, size), size=batch)
            o, o2 = torch.as_tensor(obs_buf[i]), torch.as_tensor(next_buf[i])
            with torch.no_grad():
                y = torch.as_tensor(rew_buf[i]) + gamma * target(o2).max(1).values * (1 - torch.as_tensor(term_buf[i]))
            loss = nn.functional.mse_loss(q(o).gather(1, torch.as_tensor(act_buf[i])[:, None]).squeeze(1), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
        if t % 500 == 0:
            target.load_state_dict(q.state_dict())
    n = min(steps, size)
    return dict(returns=returns, core=core, stored_rewards=rew_buf[:n].copy(), raw_rewards=raw_buf[:n].copy())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-necsa", action="store_true", help="the same DQN on raw rewards, for comparison")
    args = ap.parse_args(argv)
    out = run(args.steps, args.seed, not args.no_necsa)
    print(f"{len(out['returns'])} episodes; mean return of the last 20: {np.mean(out['returns'][-20:]):.1f} "
          "(random: about 22; the most is 500)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
