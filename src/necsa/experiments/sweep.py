"""Sweeps: a grid of ordinary ``necsa train`` runs, on local worker processes or as Ray tasks.

A sweep is a list of :class:`~necsa.experiments.train.TrainConfig`, one per run directory
``OUT/ENV-[METHOD-]ALGO[-key=value ...]-SEED`` (the ``--set`` settings are in the name; the plain
backbone, method ``none``, has no method part). Running a
sweep again skips finished runs (``summary.json``), resumes interrupted ones from their checkpoints
and starts the rest, so a killed sweep is continued by running the same command. A run that fails
keeps its traceback in ``RUN/error.txt`` and does not stop the others. Each run holds an exclusive
lock on ``RUN/.lock`` while it trains, so two sweeps never write into one run.

Local runs are separate processes (``python -m necsa.experiments.sweep RUN_JSON``), each with one
torch thread, their output in ``RUN/log.txt``. On Ray each run is a task with ``num_cpus=1``; run
directories must then be on a filesystem that every node sees.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from necsa.experiments import registry
from necsa.experiments.config import OWN, config_from_record, setting_fields
from necsa.experiments.lock import RunBusy, run_lock
from necsa.experiments.train import (
    BOOKKEEPING,
    RESUME_OVERRIDES,
    TrainConfig,
    is_finished,
    load_config,
    resume_locked,
    settings_diff,
    train_locked,
)
from necsa.io import atomic_write, check_reachable, open_regular

log = logging.getLogger(__name__)

__all__ = [
    "SWEEP_FIXED",
    "SWEEP_KEYS",
    "SweepResult",
    "check_buildable",
    "check_setting_name",
    "expand",
    "load_sweep_file",
    "parse_seeds",
    "parse_setting",
    "run_name",
    "run_one",
    "run_sweep",
]


def parse_seeds(text: str | Iterable[int]) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,2,7-8"`` -> [0, 2, 7, 8]; a list of ints is returned as is."""
    if not isinstance(text, str):
        try:
            seeds = list(text)
        except TypeError:
            raise ValueError(f"seeds {text!r}: give a list of integers or a text like 0-4") from None
        bad = [s for s in seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
        if bad or not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds {text!r}: give each seed once, as integers >= 0")
        return seeds
    seeds = []
    for part in text.split(","):
        a, _, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if b else int(a)
        except ValueError:
            raise ValueError(f"--seeds {text!r}: write seeds like 0-4 or 0,2,5 (integers >= 0)") from None
        if hi < lo:
            raise ValueError(f"--seeds {text!r}: the range {part.strip()!r} is empty (write low-high)")
        seeds.extend(range(lo, hi + 1))
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r}: give each seed once")
    return seeds


def _field_types() -> dict[str, str]:
    """Every flat setting's annotation, as text (its first owner's: :func:`setting_fields`)."""
    return {name: str(f.type) for name, (_cls, f) in setting_fields().items()}


def _reads(method: str, algo: str | None) -> set[str]:
    """The settings a run of ``method`` on ``algo`` (None: the method's own) takes: its own, its
    method's and its backbone's."""
    entry = registry.method(method)
    backbone = registry.backbone(algo or entry.default_algo)
    return set(OWN) | set(registry.setting_names(entry)) | set(registry.setting_names(backbone))


def parse_setting(item: str) -> tuple[str, list[Any]]:
    """``"order=1,2,3"`` -> ("order", [1, 2, 3]), values typed as in :class:`TrainConfig`.

    ``hidden_sizes`` values are written like ``64x64``; booleans as on/off or true/false.
    """
    name, sep, values = item.partition("=")
    name = name.strip().replace("-", "_")
    types = _field_types()
    if not sep or not values:
        raise ValueError(f"--set {item!r}: write --set NAME=V1,V2 (for example --set order=1,3)")
    check_setting_name(name, f"--set {item!r}")
    return name, [_typed(name, types[name], v.strip()) for v in _split_values(name, values)]


def _split_values(name: str, text: str) -> list[str]:
    """The comma-separated values of ``--set``; a ``score_range`` pair ``LO,HI`` (or ``LO:HI``) is one value."""
    parts = text.split(",")
    if name != "score_range":
        return parts
    out: list[str] = []
    pending: str | None = None
    for p in (p.strip() for p in parts):
        if p.lower() in ("seen", "none") or ":" in p:
            if pending is not None:
                raise ValueError(f"--set score_range={text}: {pending!r} has no upper bound (write LO,HI or seen)")
            out.append(p)
        elif pending is None:
            pending = p
        else:
            out.append(f"{pending},{p}")
            pending = None
    if pending is not None:
        raise ValueError(f"--set score_range={text}: {pending!r} has no upper bound (write LO,HI or seen)")
    return out


def _typed(name: str, type_: str, text: str) -> Any:
    try:
        if type_.startswith("bool"):
            if text.lower() not in ("on", "off", "true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("on", "true", "1")
        if type_.startswith("tuple"):
            return tuple(int(v) for v in text.lower().split("x"))
        if text.lower() == "none" and "None" in type_:
            return None
        if type_.startswith("int") and "str" in type_:  # an integer or a word (projection_dim=auto)
            return int(text) if text.lstrip("-").isdigit() else text
        if type_.startswith("int"):
            return int(text)
        if type_.startswith("float"):
            return float(text)
        return text
    except ValueError:
        raise ValueError(f"--set {name}={text}: {text!r} is not a valid {type_}") from None


# the keys of a sweep file besides [set] and [fixed] (``necsa sweep --file``), with what each holds
SWEEP_KEYS = {
    "env": "a task or a list of tasks", "algo": "a backbone or a list of them",
    "method": "a method or a list of them (necsa, emac, none...)", "necsa": "on, off or a list of both (method)",
    "seeds": "a text like 0-4 or a list of integers", "out": "a directory", "workers": "an integer",
    "ray": "a Ray address", "set": "a table of settings to cross", "fixed": "a table of settings for every run",
}  # fmt: skip
SWEEP_FIXED = ("steps", "eval_every", "eval_episodes", "learning_starts", "checkpoint_every", "device")


def load_sweep_file(path: str | os.PathLike) -> dict[str, Any]:
    """A sweep TOML file, checked: ``env``/``algo``/``method``/``necsa`` as lists, ``seeds`` as a list of integers,
    ``set`` as a dict of value lists, ``fixed`` (with the top-level :data:`SWEEP_FIXED` keys) as a dict;
    a ValueError names the file, the key and what it should hold."""
    import tomllib

    try:
        with open_regular(path, "rb") as f:
            spec = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not a valid TOML file ({e})") from None
    unknown = sorted(set(spec) - set(SWEEP_KEYS) - set(SWEEP_FIXED))
    if unknown:
        known = ", ".join(sorted({*SWEEP_KEYS, *SWEEP_FIXED}))
        raise ValueError(f"{path}: unknown keys {', '.join(unknown)}; known: {known}")

    def fail(key: str, what: str | None = None) -> ValueError:
        return ValueError(f"{path}: {key} = {spec[key]!r}: give {what or SWEEP_KEYS[key]}")

    out: dict[str, Any] = {}
    for key in ("env", "algo", "method", "necsa"):
        if key in spec:
            v = [spec[key]] if isinstance(spec[key], str | bool) else spec[key]
            if not isinstance(v, list) or not v or not all(isinstance(e, str | bool) for e in v):
                raise fail(key)
            out[key] = v
    if "seeds" in spec:
        try:
            out["seeds"] = parse_seeds(spec["seeds"])
        except ValueError:
            raise fail("seeds") from None
    for key, kind in (("out", str), ("ray", str), ("workers", int)):
        if key in spec:
            if isinstance(spec[key], bool) or not isinstance(spec[key], kind):
                raise fail(key)
            out[key] = spec[key]
    for key in ("set", "fixed"):
        if key in spec and not isinstance(spec[key], dict):
            raise fail(key, f"a table ([{key}] with NAME = VALUE lines)")
    grid = {}
    types = _field_types()
    for name, values in spec.get("set", {}).items():
        check_setting_name(name, f"{path}: [set] {name}")
        values = values if isinstance(values, list) else [values]
        sizes = types[name].startswith("tuple")  # hidden_sizes: a list of layer-size lists
        if not values or any(isinstance(v, dict) or (isinstance(v, list) and not sizes) for v in values):
            raise ValueError(f"{path}: [set] {name} = {spec['set'][name]!r}: give a value or a list of values")
        grid[name] = [tuple(v) if isinstance(v, list) else v for v in values]
    out["set"] = grid
    fixed = dict(spec.get("fixed", {}))
    fixed.update({k: spec[k] for k in SWEEP_FIXED if k in spec})
    for name in fixed:
        check_setting_name(name, f"{path}: [fixed] {name}", fixed=True)
    out["fixed"] = fixed
    return out


def check_setting_name(name: str, where: str, fixed: bool = False) -> None:
    """A ValueError naming ``where`` unless ``name`` is a setting a sweep may cross (``--set``), or with
    ``fixed``, give every run (``[fixed]``: also ``device``, ``threads``, ``quiet``); never env, algo,
    method, necsa, seed or out, which the sweep sets."""
    types = _field_types()
    if name in ("algo", "method", "necsa", "seed"):
        key = "seeds" if name == "seed" else name
        raise ValueError(f"{where}: use --{key} (or {key} in a sweep file) for that")
    barred = {"env", "algo", "method", "necsa", "seed", "out"} | (set() if fixed else set(BOOKKEEPING))
    if name not in types or name in barred:
        known = ", ".join(sorted(set(types) - barred))
        raise ValueError(f"{where}: unknown setting {name!r}; known: {known}")


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, tuple):
        return "x".join(map(str, v))
    return str(v)


def run_name(config: TrainConfig, named: Sequence[str]) -> str:
    """``ENV-[METHOD-]ALGO[-key=value ...]-SEED``, with the ``--set`` settings that apply to the run."""
    parts, values = [config.env.replace("/", "_"), config.tag], config.flat()
    for k in named:
        if k in values:
            parts.append(f"{k}={_fmt(values[k])}")
    parts.append(str(config.seed))
    return "-".join(parts)


def expand(
    out: str | os.PathLike,
    envs: Sequence[str],
    algos: Sequence[str] | None = None,
    methods: Sequence[str] = ("necsa", "none"),
    seeds: Sequence[int] = (0,),
    grid: dict[str, list[Any]] | None = None,
    **fixed: Any,
) -> list[TrainConfig]:
    """All runs of a sweep, in an order that puts the methods of one seed side by side.

    ``algos``: the backbones (None: each method's own, ``registry``'s ``default_algo``);
    ``methods``: ``necsa``, ``emac``, ``none`` (the plain backbone)... ``grid`` maps settings to the
    values to cross (``--set``); ``fixed`` are settings for every run (``steps``, ``eval_every``...).
    A setting goes to the runs whose method or backbone reads it (a baseline is shared by NECSA's settings).
    Every config is validated here, so a bad value fails before any run starts.
    """
    check_reachable(out, "--out")
    for m in methods:
        registry.method(m)  # an unknown method fails here, naming the known ones
    for what, given in (("--env", envs), ("--algo", algos or ()), ("--method", methods)):
        twice = sorted({v for v in given if list(given).count(v) > 1})
        if twice:  # (as --seeds 0,0 is): a repeat would collapse into one run, silently
            raise ValueError(f"{what} {' '.join(map(str, twice))} given twice: give each once")
    grid = dict(grid or {})
    both = sorted(set(grid) & set(fixed))
    if both:
        raise ValueError(f"{', '.join(both)}: both crossed (--set / [set]) and fixed (a flag / [fixed]): give one")
    for k in list(grid):
        check_setting_name(k, f"--set {k}")
    for k in fixed:
        check_setting_name(k, f"setting {k}", fixed=True)
    pairs = _method_backbones(methods, algos)
    read = set().union(*(_reads(m, a) for m, a in pairs))
    backbones = ", ".join(algos) if algos else "the methods' own"
    for how, given in (("--set", grid), ("setting", fixed)):
        unread = sorted(k for k in given if k not in read)
        if unread:  # it would be used by no run, silently
            raise ValueError(
                "; ".join(f"{how} {k}: no run of this sweep reads it ({' or '.join(registry.readers(k))} does)"
                          for k in unread) + ": add a method or backbone that reads it, or drop the setting "
                f"(methods: {', '.join(methods)}; backbones: {backbones})"
            )  # fmt: skip
    names = sorted(grid)
    configs: dict[str, TrainConfig] = {}
    for env in envs:
        for values in itertools.product(*(grid[k] for k in names)):
            for seed, (m, algo) in itertools.product(seeds, pairs):
                reads = _reads(m, algo)  # a setting goes to the runs that read it (crossed or fixed)
                settings = {k: v for k, v in fixed.items() if k in reads}
                settings.update(env=env, algo=algo, seed=seed, method=m)
                settings.update({k: v for k, v in zip(names, values, strict=True) if k in reads})
                config = TrainConfig.make(**settings)
                name = run_name(config, names)
                config.out = str(Path(out) / name)
                configs.setdefault(name, config)  # a baseline is shared by the methods' settings
    check_buildable(configs.values())
    return list(configs.values())


def _method_backbones(methods: Sequence[str], algos: Sequence[str] | None) -> list[tuple[str, str | None]]:
    """The (method, backbone) pairs of a sweep.

    With ``algos``, every method on every backbone it runs on; a pair it cannot run (GEM on DDPG) is
    left out with a warning, and a method left with no backbone is refused. Without, each method on its
    own backbone (the registry's ``default_algo``), and the plain backbone (``none``) on each backbone
    the sweep's other methods use, so that every method has its baseline (EMAC-DDPG beside DDPG).
    """
    if not algos:
        others = sorted({registry.method(m).default_algo for m in methods if m != "none"})
        return [(m, a) for m in methods for a in (others if m == "none" and others else [None])]
    pairs, left_out = [], []
    for m in methods:
        runs_on = registry.method(m).algos
        ok = [a for a in algos if registry.backbone(a).name in runs_on]
        if not ok:
            raise ValueError(f"--method {m} runs on {' or '.join(runs_on)}, and this sweep's --algo is "
                             f"{' '.join(algos)}: add one of them, or drop the method")  # fmt: skip
        pairs += [(m, a) for a in ok]
        left_out += [f"{m} on {a}" for a in algos if a not in ok]
    if left_out:
        log.warning("not run (the method does not run on that backbone): %s", ", ".join(left_out))
    return pairs


def check_buildable(configs: Iterable[TrainConfig]) -> None:
    """Make each task's env once and each run's method (NECSA's core), so that a task that does not
    exist or a setting only the method can judge (bounds, epsilon's range...) fails before any run starts."""
    from necsa.experiments.envs import check_env_id, check_vector_spaces, family, make_env

    envs: dict[str, Any] = {}
    try:
        for c in configs:
            if c.env not in envs:
                check_env_id(c.env)  # pixel tasks: without building their envs
                envs[c.env] = None if family(c.env).pixels else make_env(c.env)
                if envs[c.env] is not None:
                    check_vector_spaces(envs[c.env], c.env, c.algo)
            try:
                registry.load(registry.method(c.method).target)(c, envs[c.env])
            except ValueError as e:
                raise ValueError(f"{Path(c.out).name}: {e}") from None
    finally:
        for env in envs.values():
            if env is not None:
                env.close()


# ----------------------------------------------------------------------------------------- one run
def finished_as_asked(config: TrainConfig) -> bool:
    """Whether ``config``'s run directory holds a finished run of these settings; one finished with
    other settings (a sweep rerun with other ``--steps``...) is refused, naming them, since skipping it
    would hand back the old run as the new one."""
    if not is_finished(config.run_dir):
        return False
    _refuse_other_settings(config, "is a finished run", "remove it, or give the sweep another --out (nothing was run)")
    return True


def _refuse_other_settings(config: TrainConfig, held: str, fix: str) -> None:
    """Raise, naming the settings that differ, if ``config``'s run directory holds a run of other settings."""
    diff = settings_diff(load_config(config.run_dir), config)
    if diff:
        raise ValueError(f"{config.run_dir} {held} with other settings ({', '.join(diff)} differ): {fix}")


def run_one(config: TrainConfig) -> str:
    """Run, resume or skip one run of a sweep; return ``finished``, ``skipped``, ``busy`` or ``failed``."""
    run_dir = config.run_dir
    if finished_as_asked(config):
        return "skipped"
    try:
        with run_lock(run_dir):
            (run_dir / "error.txt").unlink(missing_ok=True)
            try:
                if (run_dir / "config.json").exists():
                    _refuse_other_settings(config, "holds a run", "remove it or give the sweep another --out")
                    resume_locked(run_dir, **{k: getattr(config, k) for k in RESUME_OVERRIDES})
                else:
                    train_locked(config)
                return "finished"
            except BaseException as e:
                atomic_write(run_dir / "error.txt", "".join(traceback.format_exception(e)))
                if not isinstance(e, Exception):
                    raise
                return "failed"
    except RunBusy:
        return "busy"


def steps_done(config: TrainConfig) -> int:
    """How far a run has got: the step (DrQ-v2: frame) of the last episode in its ``episodes.csv``, read
    from the file's end; 0 before its first episode (or where the file cannot be read)."""
    path = config.run_dir / "episodes.csv"
    try:
        with open_regular(path, "rb") as f:
            start = max(0, f.seek(0, os.SEEK_END) - 4096)
            f.seek(start)
            lines = f.read().split(b"\n")
    except (OSError, ValueError):
        return 0
    # the last piece is a row still being written (or empty); the first, read from mid-file, may be cut
    for line in reversed(lines[1:-1]):
        head = line.split(b",", 1)[0]
        if head.isdigit():
            return int(head)
    return 0


def _config_json(config: TrainConfig) -> str:
    d = config.flat()
    d["out"] = str(Path(config.out).resolve())
    return json.dumps(d)


def _config_from_json(text: str) -> TrainConfig:
    return config_from_record(json.loads(text))


def _die_with_parent() -> None:
    """Linux: a local run gets SIGTERM when its sweep dies, so a killed sweep leaves no orphans."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


# ----------------------------------------------------------------------------------------- a sweep
@dataclass
class SweepResult:
    """What happened to each run of a sweep (run directory -> status)."""

    status: dict[str, str]

    def count(self, status: str) -> int:
        return sum(1 for s in self.status.values() if s == status)

    @property
    def failed(self) -> list[str]:
        """Runs that did not finish here: those that failed and those another process was training."""
        return [name for name, s in self.status.items() if s in ("failed", "busy")]

    def __str__(self) -> str:
        counts = {s: self.count(s) for s in ("finished", "skipped", "failed", "busy") if self.count(s)}
        return ", ".join(f"{n} {s}" for s, n in counts.items()) or "no runs"


def run_sweep(
    configs: Sequence[TrainConfig],
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
) -> SweepResult:
    """Run every config (skipping finished ones) on ``workers`` local processes, or on Ray.

    ``ray_address``: None for local processes; ``auto`` or ``HOST:PORT`` for an existing Ray
    cluster; ``local`` to start a Ray instance on this machine with ``workers`` CPUs. If Ray is
    already initialised in this process, that instance is used.
    """
    from tqdm import tqdm

    workers = (os.cpu_count() or 1) if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    configs = [dataclasses.replace(c, quiet=True, threads=c.threads or 1) for c in configs]
    status: dict[str, str] = {}
    todo = []
    for c in configs:  # every run's path and every finished run is checked before any run starts
        if c.run_dir.exists() and not c.run_dir.is_dir():
            raise ValueError(f"{c.run_dir} is a file, not a run directory: remove it or give the sweep another "
                             "--out (nothing was run)")  # fmt: skip
        if finished_as_asked(c):
            status[c.out] = "skipped"
        else:
            todo.append(c)
    # the bar counts env steps (DrQ-v2: frames) over every run, from each running run's own log, so that it
    # moves while the first runs train; the postfix counts runs
    total = sum(c.steps for c in configs)
    bar = tqdm(total=total, disable=not progress, unit="step", unit_scale=True, desc=f"sweep of {len(configs)}",
               dynamic_ncols=True)  # fmt: skip
    shown: list = [None, 0.0]

    def show(running: int) -> None:
        """Update the bar: its steps every 2 s at most, its counts of runs when they change (a log file
        gets a line per change, not per poll)."""
        done = sum(s in ("finished", "skipped") for s in status.values())
        busy = sum(s == "busy" for s in status.values())  # locked by another process: not a failure
        failed = sum(s == "failed" for s in status.values())
        counts = (running, done, busy, failed)
        now = time.monotonic()
        if counts == shown[0] and now - shown[1] < 2.0:
            return
        shown[1] = now
        steps = sum(c.steps if status.get(c.out) in ("finished", "skipped") else steps_done(c) for c in configs)
        bar.n = min(steps, total)
        if counts != shown[0]:
            shown[0] = counts
            bar.set_postfix(running=running, done=done, **({"busy": busy} if busy else {}), failed=failed)
        else:
            bar.refresh()

    show(0)
    try:
        if ray_address is None:
            _run_local(todo, workers, status, bar, show)
        else:
            _run_ray(todo, workers, ray_address, status, bar, show)
        for c in todo:  # a run another process was training may have finished since, as asked: not a failure
            if status.get(c.out) == "busy" and finished_as_asked(c):
                status[c.out] = "skipped"
    finally:
        shown[0] = None  # the last counts and steps, whatever changed last
        show(0)
        bar.close()
    return SweepResult({c.out: status.get(c.out, "not run") for c in configs})


# a local run's exit code -> its status (1 and others: failed)
_EXIT_STATUS = {0: "finished", 3: "busy", 4: "skipped"}


def _run_local(todo, workers, status, bar, show) -> None:
    pending = list(todo)
    running: dict[subprocess.Popen, tuple[TrainConfig, Any]] = {}
    try:
        while pending or running:
            while pending and len(running) < workers:
                c = pending.pop(0)
                c.run_dir.mkdir(parents=True, exist_ok=True)
                log = open_regular(c.run_dir / "log.txt", "a")  # closed when the run ends; never a FIFO
                proc = subprocess.Popen(
                    [sys.executable, "-m", "necsa.experiments.sweep", _config_json(c)],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    preexec_fn=_die_with_parent if sys.platform == "linux" else None,  # noqa: PLW1509
                )
                running[proc] = (c, log)
            show(len(running))
            time.sleep(0.2)
            for proc in [p for p in running if p.poll() is not None]:
                c, log = running.pop(proc)
                log.close()
                status[c.out] = _EXIT_STATUS.get(proc.returncode, "failed")
                if proc.returncode not in _EXIT_STATUS and not (c.run_dir / "error.txt").exists():
                    why = f"the run's process exited with code {proc.returncode}; see log.txt\n"
                    atomic_write(c.run_dir / "error.txt", why)
    finally:
        for proc in running:  # interrupted: stop the runs; they resume from their checkpoints
            proc.terminate()
        for proc, (_, log) in running.items():
            proc.wait()
            log.close()


def _ray_task(config_json: str) -> str:
    from necsa.logs import show_messages

    show_messages()  # into the Ray worker's log
    config = _config_from_json(config_json)
    import torch

    torch.set_num_threads(config.threads)
    return run_one(config)


def _run_ray(todo, workers, address, status, bar, show) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError("--ray needs Ray: pip install 'necsa[ray]'") from None
    if not ray.is_initialized():
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
    refs = {task.remote(_config_json(c)): c for c in todo}
    while refs:
        show(min(len(refs), workers))
        done, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
        for ref in done:
            c = refs.pop(ref)
            try:
                status[c.out] = ray.get(ref)
            except Exception as e:  # the worker died (out of memory, node lost)
                status[c.out] = "failed"
                atomic_write(c.run_dir / "error.txt", f"Ray task failed: {e}\n")


def _worker_main(argv: list[str]) -> int:
    """``python -m necsa.experiments.sweep RUN_JSON``: one run of a local sweep."""
    from necsa.logs import show_messages

    show_messages()  # into the run's log.txt, as under necsa train
    status = run_one(_config_from_json(argv[0]))
    return {v: k for k, v in _EXIT_STATUS.items()}.get(status, 1)


if __name__ == "__main__":
    sys.exit(_worker_main(sys.argv[1:]))
