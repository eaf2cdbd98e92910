"""One training run: the dispatch of its settings (:class:`~necsa.experiments.config.TrainConfig`)
to a method and a backbone of the registry, and resuming.

A run is a method (NECSA, EMAC, or ``none``: the plain baseline) on one backbone: TD3 or DDPG on
MuJoCo and DQN on Atari from Stable-Baselines3 (``sb3.py``), Rainbow on Atari from Tianshou
(``rainbow.py``), DrQ-v2 on DMControl pixels (``drqv2.py``); the rows are in ``registry.py``. What
every run shares (the run directory, logs, evaluation, checkpoints, resuming) is the run layer,
``run.py``.

:func:`resume` continues a stopped or killed run from its last checkpoint: the CSV logs are cut
back to the rows written before that checkpoint, so the finished run's logs are the same as those of
a run that was never stopped (the training itself continues bit for bit on the same machine).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

from necsa.experiments import registry
from necsa.experiments.checkpoint import CheckpointUnreadable, checkpoint_dirs
from necsa.experiments.config import (
    BOOKKEEPING,
    RESUME_OVERRIDES,
    TrainConfig,
    load_config,
    settings_diff,
)
from necsa.experiments.envs import check_vector_spaces, make_env
from necsa.experiments.lock import run_lock
from necsa.experiments.methods.necsa import build_core
from necsa.io import is_leftover, open_regular, remove_leftovers

__all__ = [
    "BOOKKEEPING",
    "RESUME_OVERRIDES",
    "SWEEP_FILES",
    "TrainConfig",
    "build_core",
    "is_finished",
    "load_config",
    "resume",
    "resume_locked",
    "settings_diff",
    "train",
    "train_locked",
]

log = logging.getLogger(__name__)  # under "necsa": the CLI shows it, a Python caller configures logging


def is_finished(run_dir: str | os.PathLike) -> bool:
    """Whether a run directory holds a finished run (``summary.json`` is written last)."""
    return (Path(run_dir) / "summary.json").exists()


# files a sweep puts into a run directory before the run starts (they do not make it a run)
SWEEP_FILES = frozenset({".lock", "error.txt", "log.txt"})


def _holds_same_run(config: TrainConfig, warn: bool = True) -> bool:
    """Whether ``--out`` holds an unfinished run of these settings (to resume); a new or empty directory
    gives False; anything else is refused before a file is touched."""
    d = config.run_dir
    if d.exists() and not d.is_dir():
        raise ValueError(f"--out {d} is a file: give a new or an empty directory")
    # what a writer killed inside atomic_write leaves (``.config.json.k2j3h4.tmp``) makes no run either
    names = sorted({p.name for p in d.iterdir() if not is_leftover(p.name)} - SWEEP_FILES) if d.exists() else []
    if not names:
        return False
    if "config.json" not in names:
        shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
        raise ValueError(
            f"--out {d} is not empty and holds no run ({shown}): give a new or an empty directory (nothing was touched)"
        )
    if is_finished(d):
        raise ValueError(f"--out {d} holds a finished run: choose another --out (nothing was touched)")
    diff = settings_diff(load_config(d), config)
    if diff and _never_started(d):
        # it stopped before its first checkpoint and its first logged row (say at its first update): nothing
        # of it can be resumed or read, so the new settings start afresh in its place
        if warn:
            log.warning("%s holds a run with other settings (%s differ) that never reached a checkpoint or "
                        "logged a row: replacing it", d, ", ".join(diff))  # fmt: skip
        return False
    if diff:
        raise ValueError(
            f"--out {d} holds a run with other settings ({', '.join(diff)} differ): choose another --out, "
            f"or continue that run with --resume {d}"
        )
    return True


def _never_started(run_dir: Path) -> bool:
    """Whether a run directory holds no checkpoint and no logged row (its CSVs hold their header at most)."""
    if checkpoint_dirs(run_dir):
        return False
    for name in ("eval.csv", "episodes.csv"):
        if (run_dir / name).exists():
            with open_regular(run_dir / name) as f:
                f.readline()
                if f.readline():
                    return False
    return True


def train(config: TrainConfig) -> Path:
    """Train one run into a new (or empty) run directory and return it.

    If ``config.out`` holds an unfinished run of the same settings, that run is continued (as
    :func:`resume` would); any other non-empty directory is refused before anything is written.
    The run directory's lock (:func:`~necsa.experiments.lock.run_lock`) is held throughout: a
    second process writing the same directory is refused, naming this one.
    """
    _holds_same_run(config, warn=False)  # a foreign or finished directory is refused before the lock file goes in
    with run_lock(config.run_dir):
        return train_locked(config)


def train_locked(config: TrainConfig) -> Path:
    """:func:`train` for a caller that holds the run directory's lock (a sweep's run)."""
    if _holds_same_run(config):
        log.warning("%s holds this run, unfinished: continuing it", config.run_dir)
        return resume_locked(config.run_dir, **{k: getattr(config, k) for k in RESUME_OVERRIDES})
    remove_leftovers(config.run_dir)  # the lock is held: no writer of this directory is running
    return _run(config, resume=False)


def resume(run_dir: str | os.PathLike, **overrides) -> Path:
    """Continue a stopped or killed run from its last checkpoint (from the start if it has none).

    ``overrides`` may set only :data:`RESUME_OVERRIDES` (``quiet``, ``threads``, ``device``). The
    settings in ``config.json`` must be those the checkpoint was trained with (an edited
    ``config.json`` is refused, naming the settings that differ). The run directory's lock is held
    throughout, as in :func:`train`.
    """
    _check_overrides(overrides)
    load_config(run_dir)  # not a run directory: refused before the lock creates anything
    with run_lock(run_dir):
        return resume_locked(run_dir, **overrides)


def _check_overrides(overrides: dict) -> None:
    bad = sorted(set(overrides) - set(RESUME_OVERRIDES))
    if bad:
        raise ValueError(
            f"--resume continues a run with its recorded settings; {', '.join(bad)} cannot change "
            f"(only {', '.join(RESUME_OVERRIDES)} can): start a new run instead"
        )


def resume_locked(run_dir: str | os.PathLike, **overrides) -> Path:
    """:func:`resume` for a caller that holds the run directory's lock."""
    _check_overrides(overrides)
    # the overrides are checked as a new run's settings are (--threads 0 ...)
    config = dataclasses.replace(load_config(run_dir), out=str(run_dir), **overrides)
    if is_finished(run_dir):
        raise ValueError(f"{run_dir} is finished (summary.json exists): nothing to resume")
    remove_leftovers(run_dir)  # the lock is held: no writer of this directory is running
    return _run(config, resume=True)


def _run(config: TrainConfig, resume: bool) -> Path:
    import torch

    from necsa.experiments.run import execute

    if config.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: torch sees no CUDA device here; use --device cpu or auto (nothing was run)")
    torch.set_num_threads(config.threads)
    entry = registry.backbone(config.algo)
    unreadable: dict[str, str] = {}  # checkpoints that passed their check but could not be loaded
    while True:
        probe = make_env(config.env) if entry.inputs == "vector" else None  # the spaces a method sizes itself by
        try:
            if probe is not None:
                check_vector_spaces(probe, config.env, config.algo)
            method = registry.load(registry.method(config.method).target)(config, probe)
        finally:
            if probe is not None:
                probe.close()
        try:
            return execute(config, registry.load(entry.target), method, resume, unreadable)
        except CheckpointUnreadable as e:  # nothing changed yet: a fresh backbone and method take the one before
            unreadable[e.checkpoint.name] = e.why
