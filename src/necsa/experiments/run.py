"""The run layer: what every training run shares, whichever backbone trains it.

A run directory holds ``config.json`` (the resolved :class:`~necsa.experiments.train.TrainConfig`, nested by owner;
the NECSA core's settings, library versions), ``eval.csv`` and ``episodes.csv`` (flushed after each
row), TensorBoard logs under ``tb/``, ``checkpoints/`` while the run is going, and at the end the
policy, the NECSA memory and ``summary.json`` (written last: it marks the run finished).

A backbone (SB3 TD3/DDPG/DQN in ``sb3.py``, Tianshou Rainbow in ``rainbow.py``, DrQ-v2 in
``drqv2.py``) implements :class:`Backbone`: it is built from the config and the method, trains until
the run's last step, calling :meth:`Run.episode` for each finished episode and :meth:`Run.advanced`
after each chunk of env steps is stored (and :meth:`Run.learned` with each update's losses where its
library does not log them), evaluates a number of episodes, and saves and restores its state in a
checkpoint directory. :func:`execute` does everything else:

- the evaluation protocol: ``eval_episodes`` episodes each time the step count crosses a multiple of
  ``eval_every`` (logged at that multiple), and once more at the last step if that is not one;
- the checkpoint-due rule (:meth:`Run.checkpoint_due`): at the first chunk end past each multiple of
  ``checkpoint_every``, never at the last step. A checkpoint is an atomic directory
  (:func:`~necsa.experiments.checkpoint.write_checkpoint_dir`) holding the backbone's files and
  ``run.json``, this layer's bookkeeping (CSV rows written, last evaluation, wall time);
- resuming: the newest checkpoint that passes its check is restored and the CSV logs are cut back to
  the rows written before it, so a finished run's logs are those of a run never stopped.
"""

from __future__ import annotations

import csv
import json
import logging
import platform
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from necsa import __version__
from necsa.experiments.checkpoint import (
    CheckpointUnreadable,
    latest_checkpoint,
    remove_checkpoints,
    write_checkpoint_dir,
)
from necsa.experiments.config import BOOKKEEPING, RESUME_OVERRIDES
from necsa.io import atomic_write, open_regular, read_text, synced_write

if TYPE_CHECKING:
    from necsa.experiments.config import TrainConfig
    from necsa.experiments.methods.base import Method

__all__ = [
    "BOOKKEEPING",
    "Backbone",
    "CsvLog",
    "EPISODE_COLUMNS",
    "EVAL_COLUMNS",
    "RESUME_OVERRIDES",
    "RUN_STATE",
    "Run",
    "check_resumable",
    "count_rows",
    "eval_columns",
    "episode_columns",
    "execute",
    "truncate_csv",
]

log = logging.getLogger(__name__)  # under "necsa": the CLI shows it, a Python caller configures logging

EVAL_COLUMNS = ["step", "mean", "std", "min", "max"]
EPISODE_COLUMNS = [
    "step",
    "raw_return",
    "revised_return",
    "length",
    "patterns",
    "mean_score",
    "hit_rate",
    "mean_abs_delta",
    "mean_delta",
    "positive_fraction",
]
RUN_STATE = "run.json"  # this layer's bookkeeping in a checkpoint directory
LEARNED_EVERY = 1000  # steps (frames for DrQ-v2) between two writes of the updates' diagnostics (Run.learned)


def check_resumable(settings: dict, recorded: dict | None, checkpoint_step: int, where: Path) -> None:
    """Refuse to continue a checkpoint under settings it was not trained with.

    ``settings``: the run's resolved settings now (``config.json`` with the resume's overrides, as a
    dict); ``recorded``: those saved in the checkpoint (None in checkpoints written before they were,
    where only the step count can be checked). :data:`BOOKKEEPING` may differ; a setting that only
    one of the two has (one added by a newer necsa) is not compared.
    """
    now = json.loads(json.dumps(settings))  # as JSON holds them (tuples are lists)
    if recorded is not None:
        diff = sorted(k for k in now.keys() & recorded.keys() if k not in BOOKKEEPING and now[k] != recorded[k])
        if diff:
            shown = ", ".join(f"{k}: {recorded[k]!r} in the checkpoint, {now[k]!r} now" for k in diff)
            raise ValueError(
                f"{where.parent.parent}/config.json no longer matches its checkpoint {where.name} ({shown}): "
                "restore the recorded settings, or start a new run in another --out (nothing was touched)"
            )
    if now["steps"] < checkpoint_step:
        raise ValueError(
            f"{where.parent.parent}: steps {now['steps']} is below the checkpoint's step {checkpoint_step}: "
            "restore the recorded steps (nothing was touched)"
        )


def eval_columns(unit: str = "step") -> list[str]:
    """eval.csv's columns; the first names what the run counts (``step``, or ``frame`` for DrQ-v2)."""
    return [unit, *EVAL_COLUMNS[1:]]


def episode_columns(unit: str = "step") -> list[str]:
    """episodes.csv's columns, first the unit the run counts (the step or frame the episode ended)."""
    return [unit, *EPISODE_COLUMNS[1:]]


class Backbone(Protocol):
    """What a training algorithm gives the run layer.

    ``__init__(config, method, run_dir)`` builds the learner with what the method
    (:class:`~necsa.experiments.methods.base.Method`) changes in it; :attr:`step` counts the env
    steps (or frames, see :attr:`unit`) taken so far.
    """

    unit: ClassVar[str]  # what ``step`` counts and eval.csv's first column is named: "step" or "frame"
    step: int

    def train(self, run: Run) -> None:
        """Train until ``run.config.steps``, calling ``run.episode`` and ``run.advanced`` as it goes."""

    def evaluate(self, episodes: int) -> np.ndarray:
        """The returns of ``episodes`` evaluation episodes (on the evaluation env)."""

    def save(self, directory: Path) -> None:
        """Write everything the rest of the run depends on into ``directory`` (safe formats)."""

    def restore(self, directory: Path) -> None:
        """Load what :meth:`save` wrote into this freshly built backbone (sets :attr:`step`)."""

    def save_policy(self, path: Path) -> None:
        """Write the final policy (a torch state dict)."""


class CsvLog:
    """Append rows to a CSV file, flushed after each row.

    A file that exists already keeps its own header: a run resumed by a newer version that logs
    more columns goes on writing the columns the file has, so that every row fits its header.
    """

    def __init__(self, path: Path, columns: list[str]) -> None:
        header = None
        if path.exists() and path.stat().st_size:
            with open_regular(path, newline="") as f:
                header = f.readline().rstrip("\n").split(",")
            missing = sorted(set(header) - set(columns))
            if missing:
                raise ValueError(f"{path}: its columns {', '.join(missing)} are not ones this necsa logs")
        self._f = open_regular(path, "a", newline="")
        self._w = csv.writer(self._f, lineterminator="\n")
        self.columns = header or columns
        if header is None:
            self._w.writerow(columns)
            self._f.flush()

    def write(self, row: dict) -> None:
        self._w.writerow([row[c] for c in self.columns])
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _csv_lines(path: Path) -> list[str]:
    if not path.exists():
        return []
    with open_regular(path, newline="") as f:
        return f.readlines()


def check_rows(path: Path, rows: int, lines: list[str] | None = None) -> None:
    """Refuse a log holding fewer than the ``rows`` rows a checkpoint recorded (deleted or cut since):
    resuming would lose those rows without a word. ``lines``: the file's, where already read."""
    have = max(len(_csv_lines(path) if lines is None else lines) - 1, 0)
    if have < rows:
        raise ValueError(
            f"{path} holds {have} rows, but the checkpoint was written after {rows}: the file was deleted or cut "
            "since; put it back, or remove the run's checkpoints to train it again from step 0"
        )


def truncate_csv(path: Path, rows: int) -> None:
    """Keep the header and the first ``rows`` rows (atomically): the rows a checkpoint recorded
    (:func:`check_rows` first)."""
    lines = _csv_lines(path)
    check_rows(path, rows, lines)
    atomic_write(path, "".join(lines[: rows + 1]))


def count_rows(path: Path) -> int:
    """Rows of a CSV file below its header."""
    with open_regular(path) as f:
        return sum(1 for _ in f) - 1


def _versions() -> dict[str, str]:
    """The versions a run was made with (``config.json``)."""
    from importlib import metadata

    import gymnasium
    import torch

    out = {"necsa": __version__, "python": platform.python_version(), "numpy": np.__version__}
    out.update(torch=torch.__version__, gymnasium=gymnasium.__version__)
    # from the installed distributions' metadata: importing tianshou or dm_control only to read a version
    # cost every run about 2 s (they import numba, absl...)
    for name, dist in (("stable_baselines3", "stable-baselines3"), ("tianshou", "tianshou"),
                       ("dm_control", "dm-control"), ("mujoco", "mujoco"), ("ale_py", "ale-py")):  # fmt: skip
        try:
            out[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    out["cpu"] = _cpu_model()  # floating point differs between CPUs: a seed reproduces a run on the same kind
    return out


def _cpu_model() -> str:
    """The processor's model name (Linux: /proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


class Run:
    """One run in progress: its directory, logs, progress bar and bookkeeping, as a backbone sees it.

    :attr:`state` is the run's JSON-able bookkeeping, saved in every checkpoint (a backbone may keep
    values of its own there too).
    """

    def __init__(self, config: TrainConfig, method: Method, backbone: Backbone) -> None:
        self.config, self.method, self.backbone = config, method, backbone
        self.run_dir = config.run_dir
        self.unit = getattr(backbone, "unit", "step")
        self.state: dict[str, Any] = {
            "last_eval": float("nan"),
            "last_eval_step": -1,
            "wall_seconds": 0.0,  # elapsed time, pauses (SIGSTOP, a suspended laptop) included
            "cpu_seconds": 0.0,  # the process's CPU time, all its threads; None when an old checkpoint lacked it
            "resumed_at": [],
            "checkpoint_step": 0,
            "open_return": [0.0],  # the baseline's open episode (NECSA runs keep it in the buffer)
            "open_length": [0],
            "calibration_recorded": False,
        }
        self._t0, self._cpu0 = time.perf_counter(), time.process_time()
        self._shown = 0
        self._learned: dict[str, list[float]] = {}  # updates' diagnostics since they were last written
        self._learned_at = 0
        self._logs: tuple[CsvLog, CsvLog] | None = None
        self._writer = None
        self._bar = None

    # ------------------------------------------------------------------ what a backbone calls
    def episode(self, row: dict[str, Any]) -> None:
        """Log one finished episode: an :class:`~necsa.adapters.record.EpisodeRecord`'s fields and
        ``step``, the step (in the run's :attr:`unit`) the episode ended at."""
        row = dict(row)
        step = row[self.unit] = row.pop("step")
        self._logs[1].write(row)
        for name, value in self.method.scalars(row).items():
            self._writer.add_scalar(name, value, step)

    def learned(self, values: dict[str, float], step: int) -> None:
        """One update's learning diagnostics (losses, mean Q) at ``step``, for a backbone whose library
        logs none of its own: averaged and written to TensorBoard as ``train/NAME`` every
        ``LEARNED_EVERY`` steps (SB3 backbones have SB3's logger)."""
        for name, value in values.items():
            self._learned.setdefault(name, []).append(float(value))
        if step // LEARNED_EVERY > self._learned_at // LEARNED_EVERY:
            for name, seen in self._learned.items():
                self._writer.add_scalar(f"train/{name}", float(np.mean(seen)), step)
            self._learned, self._learned_at = {}, step

    def advanced(self, step: int) -> None:
        """The env steps up to ``step`` are stored: evaluate if a multiple of ``eval_every`` was
        crossed, show progress, record an auto abstraction's choice, checkpoint if one is due."""
        every = self.config.eval_every
        if step // every > self._shown // every:
            self.evaluate(step // every * every)
        self._bar.update(step - self._shown)
        self._shown = step
        self._bar.set_postfix({"eval": f"{self.state['last_eval']:.1f}", **self.method.progress()}, refresh=False)
        self.method.advanced(self.run_dir, self.state)
        self.checkpoint(step)

    # ------------------------------------------------------------------ the protocol
    def evaluate(self, at: int) -> None:
        r = np.asarray(self.backbone.evaluate(self.config.eval_episodes), dtype=np.float64)
        self._logs[0].write({self.unit: at, "mean": r.mean(), "std": r.std(), "min": r.min(), "max": r.max()})
        self._writer.add_scalar("eval/mean_return", float(r.mean()), at)
        self.state["last_eval"], self.state["last_eval_step"] = float(r.mean()), at

    def checkpoint_due(self, step: int) -> dict[str, Any] | None:
        """The bookkeeping to save if a checkpoint is due at ``step``, else None.

        Steps come in chunks (``train_freq``): a checkpoint is taken at the first chunk end past
        each multiple of ``checkpoint_every``, never at the last step (the finished run needs none).
        """
        every, state = self.config.checkpoint_every, self.state
        if not every or step // every <= state["checkpoint_step"] // every or step >= self.config.steps:
            return None
        state["checkpoint_step"] = step
        extra = dict(state, **self._elapsed())
        extra["config"] = self.config.flat()  # what --resume checks config.json against
        extra["eval_rows"] = count_rows(self.run_dir / "eval.csv")
        extra["episode_rows"] = count_rows(self.run_dir / "episodes.csv")
        extra["learned"] = {"at": self._learned_at, "values": self._learned}  # so a resumed run averages the same
        return extra

    def checkpoint(self, step: int) -> Path | None:
        extra = self.checkpoint_due(step)
        if extra is None:
            return None

        self._writer.flush()  # the TensorBoard events up to the checkpoint are on disk before it is

        def write(tmp: Path) -> None:
            self.backbone.save(tmp)
            synced_write(tmp / RUN_STATE, json.dumps(extra))

        return write_checkpoint_dir(self.run_dir, step, write)

    # ------------------------------------------------------------------ start and finish
    def _start(self, resume: bool, unreadable: dict[str, str] | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        run_dir, config = self.run_dir, self.config
        checkpoint = latest_checkpoint(run_dir, unreadable) if resume else None
        learned = None
        if resume and checkpoint is None:
            log.warning("%s has no checkpoint yet: starting it again from step 0", run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        if checkpoint is None:
            record = config.to_record()
            record["out"] = run_dir.name  # the directory's own name: no path of the machine that wrote it
            record.update(self.method.record())
            record["versions"] = _versions()
            atomic_write(run_dir / "config.json", json.dumps(record, indent=2))
            for name in ("eval.csv", "episodes.csv"):
                (run_dir / name).unlink(missing_ok=True)
            tb = run_dir / "tb"  # the events of an earlier start from step 0 (never through a link)
            if tb.is_dir() and not tb.is_symlink():
                shutil.rmtree(tb)
        else:
            if (checkpoint / RUN_STATE).exists():
                extra = json.loads(read_text(checkpoint / RUN_STATE))
            else:  # written before run.json existed: the bookkeeping is in the backbone's state.json
                extra = json.loads(read_text(checkpoint / "state.json"))["run"]
            recorded = extra.pop("config", None)
            learned = extra.pop("learned", None)  # None in a checkpoint written before it was kept
            check_resumable(config.flat(), recorded, int(extra["checkpoint_step"]), checkpoint)
            for name, key in (("eval.csv", "eval_rows"), ("episodes.csv", "episode_rows")):
                check_rows(run_dir / name, int(extra[key]))  # before anything is loaded or said
            try:
                self.backbone.restore(checkpoint)
            except CheckpointUnreadable:
                raise
            except (RuntimeError, KeyError, IndexError, TypeError, ValueError) as e:  # torch's load_state_dict...
                why = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
                raise CheckpointUnreadable(checkpoint, f"its saved state does not fit this run ({why})") from None
            if self.backbone.step != int(extra["checkpoint_step"]):
                raise CheckpointUnreadable(checkpoint, f"its model is at {self.unit} {self.backbone.step}, its "
                                           f"run.json at {extra['checkpoint_step']}")  # fmt: skip
            log.info("%s: resuming from its checkpoint at %s %d", run_dir, self.unit, self.backbone.step)
            self.state.update(extra)
            if "cpu_seconds" not in extra:  # a checkpoint written before the CPU time was kept
                self.state["cpu_seconds"] = None
            self.state["resumed_at"] = [*self.state["resumed_at"], self.backbone.step]
            self.state["resumed_on"] = [*self.state.get("resumed_on", []), _cpu_model()]  # the CPU of each resume
            truncate_csv(run_dir / "eval.csv", self.state.pop("eval_rows"))
            truncate_csv(run_dir / "episodes.csv", self.state.pop("episode_rows"))
        self._logs = (
            CsvLog(run_dir / "eval.csv", eval_columns(self.unit)),
            CsvLog(run_dir / "episodes.csv", episode_columns(self.unit)),
        )
        # a resumed run's events replace those the stopped process wrote after its checkpoint
        purge = None if checkpoint is None else self.backbone.step
        self._writer = SummaryWriter(str(run_dir / "tb" / "run_1"), purge_step=purge)
        self._shown = self._learned_at = self.backbone.step
        if learned is not None:
            self._learned, self._learned_at = learned["values"], learned["at"]
        unit = self.unit
        self._bar = tqdm(total=config.steps, initial=self._shown, disable=config.quiet, unit=unit,
                         dynamic_ncols=True, desc=run_dir.name)  # fmt: skip
        self._t0, self._cpu0 = time.perf_counter(), time.process_time()

    def _elapsed(self) -> dict[str, float | None]:
        """``wall_seconds`` and ``cpu_seconds`` of the run so far, its earlier processes' included."""
        cpu = self.state["cpu_seconds"]
        return {"wall_seconds": self.state["wall_seconds"] + time.perf_counter() - self._t0,
                "cpu_seconds": None if cpu is None else cpu + time.process_time() - self._cpu0}  # fmt: skip

    def _close(self) -> None:
        for closer in (self._bar, self._writer, *(self._logs or ())):
            if closer is not None:
                closer.close()

    def _finish(self) -> Path:
        """Write the final policy, memory and ``summary.json`` (last: it marks the run finished)."""
        run_dir, config = self.run_dir, self.config
        self.backbone.save_policy(run_dir / "policy.pt")
        summary = {
            "steps": config.steps,
            **self._elapsed(),
            "final_eval_mean": self.state["last_eval"],
            "resumed_at": self.state["resumed_at"],
            "resumed_on": self.state.get("resumed_on", []),
        }
        summary.update(self.method.finish(run_dir))
        if self.unit != "step":
            summary["unit"] = self.unit
        atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2))
        remove_checkpoints(run_dir)  # the finished run needs none
        return run_dir


def execute(config: TrainConfig, backbone_class: type, method: Method, resume: bool,
            unreadable: dict[str, str] | None = None) -> Path:  # fmt: skip
    """Train (or, with ``resume``, continue from its last checkpoint) one run of a method on a
    backbone; return its directory. ``unreadable``: checkpoints not to resume from (name -> why).

    A checkpoint that cannot be loaded raises :class:`~necsa.experiments.checkpoint.CheckpointUnreadable`
    before anything of the run directory changes (the caller may build a fresh backbone and method and
    resume from the one before)."""
    backbone = backbone_class(config, method, config.run_dir)
    run = Run(config, method, backbone)
    run._start(resume, unreadable)
    try:
        backbone.train(run)
        if run.state["last_eval_step"] != config.steps:
            run.evaluate(config.steps)
    finally:
        run._close()
    return run._finish()
