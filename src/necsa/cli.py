"""The ``necsa`` command line. Parsing and display only: the work is done by the library."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from necsa import __version__
from necsa.core import Necsa
from necsa.experiments.config import ALGOS, DEVICES, METHOD_NAMES
from necsa.io import open_regular
from necsa.logs import show_messages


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
    for name, lo, hi in (("episodes", 1, 10**7), ("length", 1, 10**6)):
        v = getattr(args, name)
        if not lo <= v <= hi:
            raise ValueError(f"--{name} must be in [{lo}, {hi}], got {v}")
    if not 0 <= args.seed < 2**63:
        raise ValueError(f"--seed must be in [0, 2^63), got {args.seed}")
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


def _int_or_auto(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither an integer nor auto") from None


def cmd_train(args: argparse.Namespace) -> int:
    """Train a method (NECSA, EMAC, GEM, or none: the plain baseline) on a backbone: TD3/DDPG on MuJoCo, DQN/Rainbow on
    Atari, DrQ-v2 on DMC."""
    import tomllib

    from necsa.experiments.config import config_from_record
    from necsa.experiments.train import resume, train

    fields = set(config_flags())
    if args.no_necsa:
        if args.method not in (None, "none"):
            raise ValueError(f"--no-necsa is --method none: it contradicts --method {args.method} (give one of them)")
        args.method = "none"
    if args.resume:
        given = {name: getattr(args, name) for name in fields if getattr(args, name, None) is not None}
        if args.config:
            raise ValueError("--resume takes the settings recorded in the run directory: drop --config")
        run_dir = resume(args.resume, **given)
        print(f"run written to {run_dir}")
        return 0
    values: dict = {}
    if args.config:
        with open_regular(args.config, "rb") as f:
            values.update(tomllib.load(f))
        unknown = sorted(set(values) - fields - {"necsa"})  # necsa = true/false: the older spelling of method
        if unknown:
            raise ValueError(
                f"{args.config}: unknown settings {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
            )
        if "necsa" in values and args.method is not None:
            values.pop("necsa")  # the flag overrides the file's necsa = true/false
    for name in fields:
        v = getattr(args, name, None)
        if v is not None:
            values[name] = v
    if "env" not in values:
        raise ValueError("give --env (for example --env Hopper-v5) or env = ... in the config file")
    run_dir = train(config_from_record(values))
    print(f"run written to {run_dir}")
    return 0


def _on_off(v) -> bool:
    if isinstance(v, bool):
        return v
    if str(v).lower() in ("on", "true", "1"):
        return True
    if str(v).lower() in ("off", "false", "0"):
        return False
    raise ValueError(f"--necsa takes on and/or off, got {v!r}")


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run a grid of training runs (tasks x methods x seeds x settings) locally or on Ray."""
    from necsa.experiments.sweep import SWEEP_FIXED, expand, load_sweep_file, parse_seeds, parse_setting, run_sweep

    spec: dict = load_sweep_file(args.file) if args.file else {}
    envs = args.env or spec.get("env")
    out = args.out or spec.get("out")
    if not envs or not out:
        raise ValueError("give --env (one or more tasks) and --out (the sweep's directory), or a --file with them")
    grid = dict(spec.get("set", {}))
    given: set[str] = set()
    for item in args.set or []:
        name, values = parse_setting(item)
        if name in given:
            raise ValueError(f"--set {name} is given twice: give its values once, comma-separated (--set {name}=A,B)")
        given.add(name)
        grid[name] = values
    fixed = dict(spec.get("fixed", {}))
    fixed.update({k: getattr(args, k) for k in SWEEP_FIXED if getattr(args, k) is not None})
    algos = args.algo or spec.get("algo")
    if (args.method or spec.get("method")) and (args.necsa or spec.get("necsa")):
        raise ValueError("give the methods once: --method (necsa, emac, none...) or --necsa on/off, not both")
    if args.method or spec.get("method"):
        methods = list(args.method or spec.get("method"))
    else:
        methods = ["necsa" if _on_off(v) else "none" for v in (args.necsa or spec.get("necsa", ["on", "off"]))]
    configs = expand(
        out,
        envs,
        algos=algos,
        methods=methods,
        seeds=parse_seeds(args.seeds) if args.seeds else spec.get("seeds", [0]),
        grid=grid,
        **fixed,
    )
    if args.dry_run:
        for c in configs:
            print(c.out)
        print(f"{len(configs)} runs")
        return 0
    workers = args.workers if args.workers is not None else spec.get("workers")
    result = run_sweep(configs, workers=workers, ray_address=args.ray or spec.get("ray"), progress=not args.quiet)
    print(f"sweep {out}: {result}")
    for name in result.failed:
        if result.status[name] == "busy":
            print(f"  busy: {name} (another process holds its lock and is training it; run the sweep again later)")
        else:
            print(f"  failed: {name} (see {name}/error.txt and log.txt)")
    return 1 if result.failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    """Tables, learning curves, aggregate statistics and ablation plots from run directories."""
    from necsa.experiments.report import parse_budgets, write_report

    if not 1 <= args.reps <= 10**6:
        raise ValueError(f"--reps must be in [1, 1000000] (bootstrap resamples), got {args.reps}")
    skipped: list[tuple[object, str]] = []  # (run directory, why)
    report = write_report(
        args.runs[0] if len(args.runs) == 1 else args.runs,
        args.out,
        at=parse_budgets(args.at),
        normalize=args.normalize,
        reps=args.reps,
        include_unfinished=args.include_unfinished,
        against=args.against,
        on_skip=lambda d, why: skipped.append((d, why)),
    )
    print(f"{report['runs']} runs -> {args.out}/report.md, report.json and {len(report['figures'])} figures")
    for d, why in skipped:
        print(f"  not read: {d}: {why}", file=sys.stderr)
    return 0


_METAVARS = {"projection_dim": "D|auto", "score_range": "LO,HI|seen"}


def config_flags() -> dict[str, tuple[type, tuple, str]]:
    """Every setting a run takes, by flat name (:func:`~necsa.experiments.config.setting_fields`):
    the class that declares it, its annotation's types and its help (a setting several owners
    declare is one flag, with its first owner's help)."""
    from necsa.experiments.config import setting_fields
    from necsa.experiments.settings import field_help, field_kinds

    return {name: (cls, field_kinds(cls)[name], field_help(cls).get(name, ""))
            for name, (cls, _f) in setting_fields().items()}  # fmt: skip


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per setting of :func:`config_flags` (``--learning-rate`` for ``learning_rate``), typed
    from its field, its help the field's docstring, its choices a ``Literal``'s, grouped by who reads
    it (``--help`` says); every flag defaults to None (the setting's own default)."""
    from necsa.experiments import registry
    from necsa.experiments.config import ALGOS, METHOD_NAMES
    from necsa.experiments.settings import choices

    every = [f"--algo {b}" for b in registry.BACKBONES]
    groups: dict[str, argparse._ArgumentGroup] = {}
    for name, (_cls, kinds, help_) in config_flags().items():
        readers = registry.readers(name)
        title = "read by " + ("every backbone" if readers == every else ", ".join(readers)) if readers else "the run"
        if title not in groups:
            groups[title] = parser.add_argument_group(title)
        kinds = tuple(k for k in kinds if k is not type(None))
        kw: dict = {"dest": name, "help": help_ or None}
        allowed = choices(kinds) or {"algo": ALGOS, "method": METHOD_NAMES}.get(name, ())
        if kinds == (bool,):
            kw.update(action="store_const", const=True)
        elif any(getattr(k, "__origin__", None) is tuple for k in kinds):
            kw.update(type=int, nargs="+")
        elif set(kinds) == {int, str}:
            kw.update(type=_int_or_auto, metavar=_METAVARS.get(name))
        elif allowed:
            kw.update(type=str, choices=allowed)
        else:
            (kind,) = kinds
            kw["type"] = kind if kind in (int, float) else str
            if name in _METAVARS:
                kw["metavar"] = _METAVARS[name]
        groups[title].add_argument("--" + name.replace("_", "-"), **kw)


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage is one --help away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="necsa", description="NECSA: Neural Episodic Control with State Abstraction")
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
    t.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped or killed run from its last checkpoint")
    t.add_argument("--no-necsa", action="store_true", help="the plain baseline (--method none)")
    add_config_flags(t)
    t.set_defaults(func=cmd_train)

    w = sub.add_parser("sweep", help=cmd_sweep.__doc__, description=cmd_sweep.__doc__)
    w.add_argument("--file", help="a TOML sweep file with the same keys ([set] and [fixed] tables); flags override it")
    w.add_argument("--env", nargs="+", help="tasks, e.g. Hopper-v5 Walker2d-v5")
    w.add_argument("--algo", nargs="+", choices=ALGOS, help="backbones (default: each method's: td3; EMAC ddpg)")
    w.add_argument("--method", nargs="+", choices=METHOD_NAMES, help="methods to cross, e.g. necsa emac none")
    w.add_argument("--necsa", nargs="+", help="on, off or both (default: on off): --method necsa none")
    w.add_argument("--seeds", help="e.g. 0-4 or 0,2,5 (default 0)")
    w.add_argument("--set", action="append", metavar="NAME=V1,V2", help="cross a setting, e.g. --set order=1,2,3")
    w.add_argument("--steps", type=int)
    w.add_argument("--eval-every", dest="eval_every", type=int)
    w.add_argument("--eval-episodes", dest="eval_episodes", type=int)
    w.add_argument("--learning-starts", dest="learning_starts", type=int)
    w.add_argument("--checkpoint-every", dest="checkpoint_every", type=int)
    w.add_argument("--device", choices=DEVICES, help="torch device of every run (default auto)")
    w.add_argument("--out", help="the sweep's directory: one run directory per run inside it")
    w.add_argument("--workers", type=int, help="runs at a time (default: the number of cores)")
    w.add_argument("--ray", metavar="ADDRESS", help="run as Ray tasks: auto, HOST:PORT, or local (a new instance)")
    w.add_argument("--dry-run", action="store_true", help="list the runs and stop")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.set_defaults(func=cmd_sweep)

    r = sub.add_parser("report", help=cmd_report.__doc__, description=cmd_report.__doc__)
    r.add_argument("runs", metavar="RUNS_DIR", nargs="+",
                   help="directories of run directories (searched recursively), or run directories")  # fmt: skip
    r.add_argument("--out", required=True, help="where report.md, report.json and the PNGs go")
    r.add_argument("--at", help="budgets for extra columns, e.g. 50k,100k")
    r.add_argument(
        "--normalize",
        choices=["anchors", "runs"],
        default="anchors",
        help="reference for normalised scores: TD3 at 1M steps (ANCHORS) or the backbone in these runs",
    )
    r.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default 2000)")
    r.add_argument("--include-unfinished", action="store_true", help="also read runs without summary.json")
    r.add_argument("--against", metavar="LABEL", help="P(X > LABEL) for every method X, e.g. --against TD3")
    r.set_defaults(func=cmd_report)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    show_messages()
    try:
        return args.func(args)
    except (ValueError, OSError) as e:  # bad input, a missing or unreadable file: one line, no traceback
        print(f"necsa: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except OverflowError as e:  # a number beyond float range that no check caught: still bad input
        print(f"necsa: error: a number is beyond float range ({e}): scale it down", file=sys.stderr)
        return 2
    except MemoryError:
        print("necsa: error: not enough memory for these settings (lower --buffer-size?)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        what = {"train": "the run can be continued with necsa train --resume RUN_DIR",
                "sweep": "running the same sweep again continues it"}.get(args.command, "")  # fmt: skip
        print(f"necsa: interrupted{'; ' + what if what else ''}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
