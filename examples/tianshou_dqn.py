"""NECSA inside your own Tianshou 2.x script: DQN on CartPole-v1 with NECSA's replay buffer.

    python examples/tianshou_dqn.py [--steps 30000] [--seed 0] [--no-necsa]

The only change to a plain Tianshou script is the buffer: ``NecsaVectorReplayBuffer`` in place of
``VectorReplayBuffer`` (``NecsaPrioritizedVectorReplayBuffer`` for a prioritized one) sees every
step the collector adds to each of its 4 training envs' sub-buffers, and when an env's episode
ends it hands the episode to the core (one core, one memory, for all envs) and writes the revised
rewards into the episode's slots, so the algorithm's (n-step) targets are computed from revised
rewards. The observations are the abstracted vectors here (``state`` mode); for pixels give
``feature_fn`` (for example ``necsa.adapters.features.HiddenFeatures`` on the Q-network's trunk, as
``necsa train --algo rainbow`` does).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch
from tianshou.algorithm import DQN
from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
from tianshou.algorithm.optim import AdamOptimizerFactory
from tianshou.data import Collector, VectorReplayBuffer
from tianshou.env import DummyVectorEnv
from tianshou.utils.net.common import Net
from tianshou.utils.torch_utils import policy_within_training_step

from necsa import Necsa
from necsa.adapters.tianshou import NecsaVectorReplayBuffer

BOUND = np.array([2.4, 3.0, 0.21, 3.5])  # CartPole's states (its space is unbounded in two dims)
ENVS = 4  # training envs, one sub-buffer each


def run(steps: int = 30_000, seed: int = 0, necsa: bool = True, quiet: bool = False) -> dict:
    """Train, then evaluate 10 greedy episodes; returns what happened, for a caller to check."""
    torch.manual_seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (Tianshou's buffers sample with numpy's global generator)
    train_envs = DummyVectorEnv([lambda: gym.make("CartPole-v1")] * ENVS)
    test_envs = DummyVectorEnv([lambda: gym.make("CartPole-v1")])
    train_envs.seed(seed)
    test_envs.seed(seed + 10_000)
    space = train_envs.get_env_attr("action_space")[0]
    net = Net(state_shape=4, action_shape=int(space.n), hidden_sizes=[120, 84])
    policy = DiscreteQLearningPolicy(model=net, action_space=space, eps_training=1.0, eps_inference=0.0)
    algorithm = DQN(policy=policy, optim=AdamOptimizerFactory(lr=2.5e-4), gamma=0.99, target_update_freq=500)
    core = Necsa(-BOUND, BOUND, grid=10, order=3, epsilon=0.5, seed=seed) if necsa else None
    buffer = NecsaVectorReplayBuffer(10_000, ENVS, necsa=core) if necsa else VectorReplayBuffer(10_000, ENVS)
    collector = Collector(algorithm, train_envs, buffer, exploration_noise=True)
    collector.reset()
    returns, records = [], []
    step, every, starts = 0, 2 * ENVS, 1_000  # 8 steps (2 per env), then one update
    while step < steps:
        policy.set_eps_training(max(0.05, 1.0 - 0.95 * step / (0.5 * steps)))
        with policy_within_training_step(policy):
            stats = collector.collect(n_step=every, random=step < starts)
            if step + every > starts:
                algorithm.update(buffer=buffer, sample_size=128)
        step += stats.n_collected_steps
        returns += [float(g) for g in stats.returns]
        for rec in buffer.pop_finished() if necsa else ():  # what NECSA did with each finished episode
            records.append(rec)
            if not quiet and len(records) % 20 == 0:
                print(f"step {step:6d}  episode {len(records):4d}  return {rec.raw_return:6.1f}  "
                      f"revised {rec.revised_return:7.2f}  hit rate {rec.hit_rate:.2f}  "
                      f"patterns {rec.patterns}")  # fmt: skip
    evaluation = Collector(algorithm, test_envs).collect(n_episode=10, reset_before_collect=True)
    mean = float(np.mean(evaluation.returns))
    print(f"evaluation after {steps} steps: {mean:.1f} over 10 episodes (random: about 22; the most is 500)")
    return dict(returns=returns, records=records, evaluation=mean, core=core, buffer=buffer)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-necsa", action="store_true", help="the same DQN on raw rewards, for comparison")
    args = ap.parse_args(argv)
    run(args.steps, args.seed, not args.no_necsa)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
