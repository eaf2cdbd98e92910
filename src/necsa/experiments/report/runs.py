"""Reading run directories for ``necsa report``: runs, their settings, and the method each belongs to.

Every directory under the given root that holds ``config.json`` and ``eval.csv`` is a run (a
``necsa train`` or ``necsa sweep`` run, finished or not: unfinished runs are left out unless
``include_unfinished``). Runs are grouped by task and *method*: ``NECSA-TD3``, ``TD3``... with the
settings in which a run differs from the other runs of its kind, e.g. ``NECSA-TD3 (order=1)``.
An eval.csv whose first column is ``frame`` (DrQ-v2) counts frames rather than steps.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from necsa.experiments import registry
from necsa.io import read_text

__all__ = [
    "NOT_METHOD",
    "Run",
    "DIAGNOSTICS",
    "episode_diagnostics",
    "read_rows",
    "load_runs",
    "fmt_value",
    "kind_of",
    "method_labels",
    "by_method",
    "comparison_title",
    "comparisons",
    "check_distinct",
    "run_identity",
    "file_name",
    "task_name",
]


# settings that do not change what is learned (the evaluation cadence and size, where and how a run
# runs): runs that differ only in these are the same method
NOT_METHOD = {"env", "seed", "out", "quiet", "threads", "device", "checkpoint_every", "eval_episodes", "eval_every"}


@dataclass
class Run:
    """One run directory, read."""

    path: Path
    config: dict[str, Any]
    steps: np.ndarray  # evaluation steps
    returns: np.ndarray  # mean evaluation return at each step
    random_return: float  # mean return of the episodes before learning starts (nan if none)
    finished: bool
    label: str = ""
    diagnostics: dict[str, float] = field(default_factory=dict)  # what NECSA did once learning started
    unit: str = "step"  # what the curve counts: env steps, or frames (DrQ-v2)
    visits: list[float] | None = None  # patterns seen 1, 2, ..., >= 10 times at the end (summary.json)

    @property
    def env(self) -> str:
        return self.config["env"]

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    def final(self, last: int = 3) -> float:
        return float(self.returns[-last:].mean())

    def at(self, budget: int) -> float:
        if not self.steps.size or self.steps[-1] < budget:
            return math.nan
        return float(self.returns[np.searchsorted(self.steps, budget, side="right") - 1])


DIAGNOSTICS = {  # name -> what it is, for the report's table
    "hit_rate": "hit rate (windows found in memory, per step)",
    "mean_delta": "mean delta per step",
    "positive_fraction": "positive deltas (of the changed rewards)",
    "abs_delta_to_reward": "mean abs(delta) / mean abs(reward)",
}


def episode_diagnostics(rows: list[dict[str, str]]) -> dict[str, float]:
    """What NECSA did over a run's logged episodes (``episodes.csv`` rows), weighting episodes by length.

    ``mean_delta`` is the mean signed reward change per step, ``abs_delta_to_reward`` the mean
    |delta| per step over the mean |raw reward| per step (how much of the reward the revision is).
    Runs logged before ``positive_fraction`` existed give ``nan`` for it.
    """
    if not rows:
        return {}
    length = np.array([float(r["length"]) for r in rows])
    raw = np.array([float(r["raw_return"]) for r in rows])
    revised = np.array([float(r["revised_return"]) for r in rows])
    steps = length.sum()
    if steps == 0:
        return {}
    mad = np.array([float(r["mean_abs_delta"]) for r in rows])
    out = {
        "hit_rate": float((np.array([float(r["hit_rate"]) for r in rows]) * length).sum() / steps),
        "mean_delta": float((revised - raw).sum() / steps),
        "abs_delta_to_reward": float((mad * length).sum() / max(np.abs(raw).sum(), 1e-12)),
        "positive_fraction": math.nan,
    }
    if "positive_fraction" in rows[0]:
        out["positive_fraction"] = float(
            (np.array([float(r["positive_fraction"]) for r in rows]) * length).sum() / steps
        )
    return out


def read_rows(path: Path, live: bool = False) -> list[dict[str, float]]:
    """The rows of a run's CSV log as numbers, every row checked.

    A row that is partial (no line end: a write in progress) or malformed (wrong number of fields,
    a value that is not a finite number) is skipped with a warning that names the file and line
    when it is the last line of a ``live`` (unfinished) run; anywhere else it is an error.
    """
    try:
        text = read_text(path)
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: unreadable ({e})") from None
    lines = text.split("\n")
    complete = lines[:-1]  # a file written row by row ends with a line end
    partial = lines[-1]
    if not complete:
        raise ValueError(f"{path}: no header line")
    header = complete[0].split(",")
    rows = []
    for i, line in enumerate(complete[1:], start=2):
        row = _parse_row(line, header)
        if row is None:
            if live and i == len(complete) and not partial:
                warnings.warn(f"{path}, line {i}: malformed last row of a live run, skipped: {line!r}", stacklevel=2)
                continue
            raise ValueError(f"{path}, line {i}: malformed row {line!r} (expected {len(header)} numbers)")
        rows.append(row)
    if partial:
        if not live:
            raise ValueError(f"{path}, line {len(lines)}: partial last row {partial!r} in a finished run")
        warnings.warn(f"{path}, line {len(lines)}: partial last row of a live run, skipped: {partial!r}", stacklevel=2)
    return rows


def _parse_row(line: str, header: list[str]) -> dict[str, float] | None:
    fields = line.split(",")
    if len(fields) != len(header):
        return None
    try:
        values = [float(v) for v in fields]
    except ValueError:
        return None
    if not all(math.isfinite(v) for v in values):
        return None
    return dict(zip(header, values, strict=True))


def _recorded_config(run_dir: Path) -> dict[str, Any]:
    """A run's settings as this version resolves them: runs recorded before a setting existed get its default."""
    from necsa.experiments.config import load_config

    config = json.loads(json.dumps(load_config(run_dir).flat()))  # checks the file, naming it when it is damaged
    raw = json.loads(read_text(run_dir / "config.json"))
    config["necsa_core"], config["versions"] = raw.get("necsa_core"), raw.get("versions")
    return config


def load_runs(
    root: str | os.PathLike | Sequence[str | os.PathLike],
    include_unfinished: bool = False,
    on_skip: Callable[[Path, str], None] | None = None,
) -> list[Run]:
    """Every run directory under ``root`` (``root`` itself may be one), or under each of several roots.

    A directory with a ``config.json`` that is not read (unfinished, nothing evaluated yet, or a
    damaged ``summary.json``) is passed to ``on_skip`` with the reason, so a caller can say what its
    report leaves out.
    """
    roots = [Path(root)] if isinstance(root, str | os.PathLike) else [Path(r) for r in root]
    for r in roots:
        if not r.exists():
            raise ValueError(f"{r} does not exist")
    not_read: dict[str, int] = defaultdict(int)

    def skip(d: Path, why: str) -> None:
        not_read[why] += 1
        if on_skip is not None:
            on_skip(d, why)

    runs = []
    found = sorted({c.resolve(): c for r in roots for c in r.rglob("config.json")}.values())
    for cfg in found:
        d = cfg.parent
        finished = (d / "summary.json").exists()
        if not finished and not include_unfinished:
            skip(d, "unfinished (no summary.json; --include-unfinished reads it)")
            continue
        summary = _read_summary(d / "summary.json") if finished else {}
        if summary is None:
            skip(d, "summary.json is damaged (not a JSON object): restore it, or delete it and read the run "
                    "with --include-unfinished")  # fmt: skip
            continue
        try:  # a damaged file leaves its run out, said so, as a damaged summary.json does (not the whole report)
            rows = read_rows(d / "eval.csv", live=not finished) if (d / "eval.csv").exists() else []
            if not rows:
                skip(d, "no evaluation yet (eval.csv missing or empty)")
                continue
            config = _recorded_config(d)
            visits = _recorded_visits(summary)
            unit = "frame" if "frame" in rows[0] else "step"
            random_return = math.nan
            diagnostics: dict[str, float] = {}
            if (d / "episodes.csv").exists():
                starts = int(config.get("learning_starts", 0))
                episodes = read_rows(d / "episodes.csv", live=not finished)
                g = [float(r["raw_return"]) for r in episodes if int(r[unit]) <= starts]
                random_return = float(np.mean(g)) if g else math.nan
                if config["method"] == "necsa":
                    diagnostics = episode_diagnostics([r for r in episodes if int(r[unit]) > starts])
        except (ValueError, KeyError) as e:
            why = str(e).replace(str(d) + "/", "").replace(str(d), "the run")
            skip(d, f"a damaged file ({why}): restore it or remove the run")
            continue
        runs.append(
            Run(
                path=d,
                config=config,
                steps=np.array([int(r[unit]) for r in rows]),
                returns=np.array([float(r["mean"]) for r in rows]),
                random_return=random_return,
                finished=finished,
                diagnostics=diagnostics,
                unit=unit,
                visits=visits,
            )
        )
    if not runs:
        seen = "; ".join(f"{n} {why}" for why, n in not_read.items())
        raise ValueError(
            f"no finished runs under {', '.join(map(str, roots))} "
            f"(a run directory holds config.json, eval.csv, summary.json){': ' + seen if seen else ''}"
        )
    check_distinct(runs)
    method_labels(runs)
    return runs


def run_identity(config: dict[str, Any]) -> str:
    """What makes a run itself: its task, seed, method and every setting that changes what is
    learned (the settings its method and backbone read), as canonical JSON. Where it ran, how often it was
    evaluated or checkpointed and its library versions are not part of it."""
    ignored = (NOT_METHOD - {"env", "seed"}) | {"necsa_core", "versions"}
    return json.dumps({k: v for k, v in config.items() if k not in ignored}, sort_keys=True)


def check_distinct(runs: list[Run]) -> None:
    """Refuse two run directories that hold the same run (a copy, a backup folder): the report would
    count it as two seeds. The error names both directories."""
    seen: dict[str, Path] = {}
    for r in runs:
        first = seen.setdefault(run_identity(r.config), r.path)
        if first != r.path:
            raise ValueError(
                f"{first} and {r.path} hold the same run ({r.env}, {kind_of(r.config)}, seed {r.seed}, the same "
                "settings): a report would count it twice; move one of them out of the directory reported on"
            )


def _read_summary(path: Path) -> dict[str, Any] | None:
    """A finished run's summary.json; None when it cannot be read or is not a JSON object."""
    try:
        summary = json.loads(read_text(path))
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) else None


def _recorded_visits(summary: dict[str, Any]) -> list[float] | None:
    """The visit histogram a run recorded in its summary; None when absent or not a list of counts
    (the report then falls back to the saved memory)."""
    v = summary.get("visits")
    ok = isinstance(v, list) and all(isinstance(x, int | float) and not isinstance(x, bool) and x >= 0 for x in v)
    return [float(x) for x in v] if ok and v else None


def fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, list | tuple):
        return "x".join(map(str, v))
    return f"{v:g}" if isinstance(v, float) else str(v)


def kind_of(config: dict) -> str:
    """A run's method and backbone as papers write them: ``NECSA-TD3``, ``EMAC-DDPG``, ``TD3``."""
    return registry.display_name(config["method"], str(config["algo"]))


def method_labels(runs: list[Run]) -> None:
    """Set each run's ``label``: its kind (``NECSA-TD3``, ``EMAC-DDPG``, ``TD3``) plus the settings that
    set it apart (never pooling two methods or backbones: the kind is in every label).

    A setting that varies among the runs of a kind is shown where it differs from ``necsa train``'s
    default, or on every run when none of them has the default: ``NECSA-TD3 (order=1)``.
    """
    from necsa.experiments.config import TrainConfig

    def defaults(r: Run) -> dict[str, str]:  # what `necsa train` would use for this task and backbone
        c = r.config
        d = TrainConfig.make(env=r.env, algo=c["algo"], method=c["method"], steps=c["steps"]).flat()
        return {k: json.dumps(v) for k, v in json.loads(json.dumps(d)).items()}

    kinds: dict[str, list[Run]] = defaultdict(list)
    for r in runs:
        kinds[kind_of(r.config)].append(r)
    for kind, group in kinds.items():
        keys = sorted({k for r in group for k in r.config} - NOT_METHOD - {"necsa_core", "versions", "method", "algo"})
        varying = [k for k in keys if len({json.dumps(r.config.get(k)) for r in group}) > 1]
        at_default = {k: any(json.dumps(r.config.get(k)) == defaults(r).get(k) for r in group) for k in varying}
        for r in group:
            d = defaults(r)
            diff = [
                f"{k}={fmt_value(r.config.get(k))}"
                for k in varying
                if not at_default[k] or json.dumps(r.config.get(k)) != d.get(k)
            ]
            r.label = f"{kind} ({', '.join(diff)})" if diff else kind


def comparisons(runs: list[Run], against: str | None = None) -> dict[str, str]:
    """Which method each method is compared with (its label -> the other's), from the runs' configs.

    By default each method on a backbone is compared with that backbone alone, where the runs hold it
    (``NECSA-TD3 (order=1)`` and ``EMAC-TD3 (port)`` with ``TD3``, ``EMAC-DDPG`` with ``DDPG``; a
    baseline with settings of its own, ``TD3 (learning_rate=0.001)``, is no one's reference). With
    ``against`` (a label, ``TD3``) every other method is compared with it. Labels are set first
    (:func:`method_labels`).
    """
    labels = {r.label: r.config for r in runs}  # the kind is in every label: one config stands for all
    if against is not None:
        if against not in labels:
            names = ", ".join(sorted(labels))
            raise ValueError(f"--against {against!r} is not a method of this report: give one of {names}")
        return {m: against for m in labels if m != against}
    out = {}
    for m, config in labels.items():
        if config["method"] != "none":
            plain = registry.display_name("none", str(config["algo"]))
            if plain in labels:
                out[m] = plain
    return out


def comparison_title(runs: list[Run], against: str | None = None) -> str:
    """How the probabilities of :func:`comparisons` read as a title: ``P(X > TD3)`` against one
    method, else ``P(NECSA-X > X)`` (or ``P(METHOD-X > X)`` where other methods are compared too)."""
    if against is not None:
        return f"P(X > {against})"
    methods = {r.config["method"] for r in runs} - {"none"}
    return "P(NECSA-X > X)" if methods == {"necsa"} else "P(METHOD-X > X)"


def by_method(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        groups[(r.env, r.label)].append(r)
    return {k: sorted(v, key=lambda r: r.seed) for k, v in sorted(groups.items())}


def file_name(env: str) -> str:
    """An env id as part of a file name (``ALE/Breakout-v5`` -> ``ALE_Breakout-v5``)."""
    return env.replace("/", "_")


def task_name(env: str) -> str:
    return env.split("/")[-1].split("-")[0]
