"""NECSA inside your own Stable-Baselines3 script: TD3 on Pendulum-v1 with NECSA's replay buffer.

    python examples/sb3_td3.py [--steps 15000] [--seed 0] [--no-necsa]

The only change to a plain SB3 script is ``replay_buffer_class`` and its kwargs: the buffer hands
each finished episode to the core, which revises its rewards in the buffer (the paper's episode
revision) and remembers the episode. A callback prints what NECSA did, per episode, from the
buffer's records; at the end the policy is evaluated and the core's memory saved.

Pendulum-v1's observations and actions are bounded, so the grid takes the env's own bounds; for a
MuJoCo task give bounds (the presets use +-10 or +-6), or build the core with ``necsa train``'s
presets (``necsa.experiments.train.build_core``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from necsa import Necsa
from necsa.adapters.sb3 import NecsaReplayBuffer


class PrintNecsa(BaseCallback):
    """Prints every ``every``-th finished episode: its raw and revised return, hit rate, patterns."""

    def __init__(self, every: int = 5) -> None:
        super().__init__()
        self.every, self.episodes = every, []

    def _on_step(self) -> bool:
        self.collect()
        return True

    def _on_training_end(self) -> None:
        self.collect()  # SB3 stores a step after the callback has seen it: the last episode ends here

    def collect(self) -> None:
        for rec in self.model.replay_buffer.pop_finished():
            self.episodes.append(rec)
            if len(self.episodes) % self.every == 0:
                print(f"step {self.num_timesteps:6d}  episode {len(self.episodes):3d}  "
                      f"return {rec.raw_return:8.1f}  revised {rec.revised_return:8.1f}  "
                      f"hit rate {rec.hit_rate:.2f}  patterns {rec.patterns}")  # fmt: skip


def run(steps: int = 15_000, seed: int = 0, necsa: bool = True, out: Path | None = None) -> dict:
    """Train, evaluate and (with ``out``) save; returns what happened, for a caller to check."""
    env = gym.make("Pendulum-v1")
    kwargs: dict = dict(learning_starts=1000, seed=seed, verbose=0)
    core = None
    if necsa:
        # x = concat(s, a): the grid covers the observation and action spaces (SPEC sections 1-2)
        low = np.r_[env.observation_space.low, env.action_space.low]
        high = np.r_[env.observation_space.high, env.action_space.high]
        core = Necsa(low, high, grid=5, order=3, epsilon=1.0, seed=seed)
        kwargs.update(replay_buffer_class=NecsaReplayBuffer,
                      replay_buffer_kwargs=dict(necsa=core, mode="state_action", revision="episode"))  # fmt: skip
    model = TD3("MlpPolicy", env, **kwargs)
    printer = PrintNecsa()
    model.learn(steps, callback=printer if necsa else None)
    mean, std = evaluate_policy(model, Monitor(gym.make("Pendulum-v1")), n_eval_episodes=5, deterministic=True)
    print(f"evaluation after {steps} steps: {mean:.1f} +- {std:.1f} (random: about -1200 to -1400)")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        model.save(out / "policy")  # SB3's own format
        if core is not None:
            core.save(out / "necsa_memory.npz")  # npz + JSON, no pickle
    buffer = model.replay_buffer
    stored = buffer.rewards[: buffer.pos, 0].copy()  # what TD3 trains on: revised once an episode ended
    raw = buffer.raw_rewards[: buffer.pos, 0].copy() if necsa else stored
    return dict(evaluation=mean, episodes=printer.episodes, core=core, stored_rewards=stored, raw_rewards=raw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=15_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-necsa", action="store_true", help="plain TD3, for comparison")
    ap.add_argument("--out", type=Path, default=None, help="save the policy and NECSA's memory here")
    args = ap.parse_args(argv)
    run(args.steps, args.seed, not args.no_necsa, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
