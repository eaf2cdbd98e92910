"""The ``necsa`` command line. Parsing and display only: the work is done by the library."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from necsa import __version__
from necsa.core import Necsa


def _demo_episode(rng: np.random.Generator, length: int, skill: float) -> tuple[np.ndarray, np.ndarray]:
    """A 2-D point pushed by a noisy policy toward a goal at (1, 1); reward = -distance.

    ``skill`` in [0, 1] mixes a goal-directed action with noise, so episodes differ in return and
    the good ones visit the cells near the goal.
    """
    pos = np.zeros(2)
    xs, rs = np.empty((length, 4)), np.empty(length)
    for t in range(length):
        action = np.clip(skill * (np.array([1.0, 1.0]) - pos) + (1 - skill) * rng.normal(0, 0.5, 2), -0.2, 0.2)
        xs[t] = np.concatenate([pos, action])
        pos = np.clip(pos + action, -1.5, 1.5)
        rs[t] = -float(np.linalg.norm(np.array([1.0, 1.0]) - pos))
    return xs, rs


def cmd_demo(args: argparse.Namespace) -> int:
    """NECSA's core on a toy point-mass task: how memory, hits and reward deltas evolve."""
    rng = np.random.default_rng(args.seed)
    core = Necsa(
        low=[-1.5, -1.5, -0.2, -0.2],
        high=[1.5, 1.5, 0.2, 0.2],
        grid=args.grid,
        order=args.order,
        epsilon=args.epsilon,
        seed=args.seed,
    )
    print(f"{core!r}\n")
    print(f"{'episode':>8} {'return':>9} {'patterns':>9} {'hit rate':>9} {'mean |delta|':>13} {'mean score':>11}")
    t_core = 0.0
    n_steps = 0
    corr_x, corr_y = [], []
    for ep in range(1, args.episodes + 1):
        xs, rs = _demo_episode(rng, args.length, skill=float(rng.uniform(0, 1)))
        t0 = time.perf_counter()
        rev = core.process(xs, rs)
        t_core += time.perf_counter() - t0
        n_steps += len(rs)
        if rev.found.any():
            corr_x.append(rev.episode_return)
            corr_y.append(float(rev.deltas.mean()))
        if ep % max(1, args.episodes // 10) == 0 or ep == 1:
            print(
                f"{ep:>8} {rev.episode_return:>9.2f} {len(core.memory):>9} {rev.hit_rate:>9.2f} "
                f"{rev.mean_abs_delta:>13.4f} {core.memory.mean_score:>11.3f}"
            )
    if len(corr_x) > 2:
        r = float(np.corrcoef(corr_x, corr_y)[0, 1])
        print(f"\ncorrelation of an episode's return with its mean reward delta: {r:+.2f}")
        print("(positive: NECSA raises the rewards of trajectories through cells that led to high returns)")
    print(f"core time: {t_core / n_steps * 1e6:.2f} us per env step over {n_steps} steps")
    if args.save:
        core.save(args.save)
        print(f"saved the core to {args.save}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="necsa", description="NECSA: Neural Episodic Control with State Abstraction")
    p.add_argument("--version", action="version", version=f"necsa {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help=cmd_demo.__doc__, description=cmd_demo.__doc__)
    d.add_argument("--episodes", type=int, default=300)
    d.add_argument("--length", type=int, default=200, help="steps per episode")
    d.add_argument("--grid", type=int, default=6)
    d.add_argument("--order", type=int, default=3)
    d.add_argument("--epsilon", type=float, default=1.0)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--save", default=None, help="write the core (config and memory) to this .npz file")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as e:
        print(f"necsa: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
