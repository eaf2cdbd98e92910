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


def cmd_train(args: argparse.Namespace) -> int:
    """Train NECSA-TD3/DDPG (or the plain baseline with --no-necsa) on a MuJoCo task."""
    import dataclasses
    import tomllib

    from necsa.experiments.train import TrainConfig, resume, train

    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    if args.resume:
        given = {name: getattr(args, name) for name in fields if getattr(args, name, None) is not None}
        if args.config:
            raise ValueError("--resume takes the settings recorded in the run directory: drop --config")
        run_dir = resume(args.resume, **given)
        print(f"run written to {run_dir}")
        return 0
    values: dict = {}
    if args.config:
        with open(args.config, "rb") as f:
            values.update(tomllib.load(f))
        unknown = sorted(set(values) - fields)
        if unknown:
            raise ValueError(
                f"{args.config}: unknown settings {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
            )
    for name in fields:
        v = getattr(args, name, None)
        if v is not None:
            values[name] = v
    if "env" not in values:
        raise ValueError("give --env (for example --env Hopper-v5) or env = ... in the config file")
    if "hidden_sizes" in values:
        values["hidden_sizes"] = tuple(values["hidden_sizes"])
    run_dir = train(TrainConfig(**values))
    print(f"run written to {run_dir}")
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

    t = sub.add_parser("train", help=cmd_train.__doc__, description=cmd_train.__doc__)
    t.add_argument("--config", help="a TOML file with the same settings (flags override it)")
    t.add_argument("--env", help="Gymnasium task, e.g. Hopper-v5")
    t.add_argument("--algo", choices=["td3", "ddpg"])
    t.add_argument("--seed", type=int)
    t.add_argument("--steps", type=int, help="env steps (default 100000)")
    t.add_argument("--out", help="run directory (default runs/ENV-ALGO-SEED)")
    t.add_argument("--no-necsa", dest="necsa", action="store_const", const=False, help="the plain baseline")
    t.add_argument("--preset", help="authors (default: the authors' effective values) or paper")
    t.add_argument("--grid", type=int)
    t.add_argument("--order", type=int)
    t.add_argument("--epsilon", type=float)
    t.add_argument("--mode", choices=["state_action", "state"])
    t.add_argument("--revision", choices=["episode", "sample"])
    t.add_argument("--projection-dim", dest="projection_dim", type=int)
    t.add_argument("--bounds", type=float, help="grid observations in [-B, B] (overrides the preset)")
    t.add_argument("--eval-every", dest="eval_every", type=int, help="default 5000")
    t.add_argument("--eval-episodes", dest="eval_episodes", type=int, help="default 10")
    t.add_argument("--learning-starts", dest="learning_starts", type=int, help="random steps first (default 10000)")
    t.add_argument("--batch-size", dest="batch_size", type=int)
    t.add_argument("--buffer-size", dest="buffer_size", type=int)
    t.add_argument("--hidden-sizes", dest="hidden_sizes", type=int, nargs="+", help="default 256 256")
    t.add_argument("--checkpoint-every", dest="checkpoint_every", type=int, help="default 10000, 0: none")
    t.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped or killed run from its last checkpoint")
    t.add_argument("--threads", type=int, help="torch threads (default 1)")
    t.add_argument("--quiet", action="store_const", const=True, help="no progress bar")
    t.set_defaults(func=cmd_train)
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
