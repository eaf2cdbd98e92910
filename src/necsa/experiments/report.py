"""``necsa report``: paper-style tables, learning curves, aggregate statistics and ablations from run directories.

Every directory under the given root that holds ``config.json`` and ``eval.csv`` is a run (a
``necsa train`` or ``necsa sweep`` run, finished or not: unfinished runs are left out unless
``include_unfinished``). Runs are grouped by task and *method*: ``NECSA-TD3``, ``TD3``... with the
settings in which a run differs from the other runs of its kind, e.g. ``NECSA-TD3 (order=1)``.

Per task and method, over seeds (std with ddof=1, 0 for one seed):

- ``max``: the maximum of the seed-averaged curve (the TD3 paper's convention), with the std over
  seeds at that evaluation;
- ``final``: each seed's mean of its last 3 evaluations;
- ``at:B``: each seed's evaluation at step B (the last one at or before B; missing when a run's
  curve does not reach B);
- ``auc``: each seed's mean over all its evaluations (area under the curve per step).

Aggregates use rliable (stratified bootstrap, 95% intervals) on the normalised final returns:
``(score - random) / (reference - random)``; ``random`` is the mean return of the uniformly random
episodes at the start of the runs (the ``learning_starts`` phase, ``episodes.csv``) and
``reference`` is TD3 at 1M steps from ``shared/ANCHORS.md`` (``normalize="anchors"``) or the
backbone's own mean final return in these runs (``normalize="runs"``).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from necsa.experiments.atari import is_atari
from necsa.experiments.train import NECSA_ONLY
from necsa.io import atomic_write

__all__ = ["Run", "load_runs", "method_labels", "summarize", "write_report", "TD3_REFERENCE"]

# TD3 test return at 1M steps (shared/ANCHORS.md): the TD3 authors' curves (sfujim/TD3, 10 seeds),
# Humanoid and Swimmer from Tianshou's TD3 benchmark (10 seeds), which the TD3 authors do not report.
TD3_REFERENCE = {
    "HalfCheetah": 9567.0,
    "Hopper": 3391.0,
    "Walker2d": 4413.0,
    "Ant": 4243.0,
    "InvertedPendulum": 1000.0,
    "InvertedDoublePendulum": 8483.0,
    "Reacher": -4.2,
    "Humanoid": 5043.0,
    "Swimmer": 96.0,
}
# settings that do not make two runs different methods
_NOT_METHOD = {"env", "seed", "out", "quiet", "threads", "checkpoint_every", "eval_episodes"}
_NECSA_ONLY = set(NECSA_ONLY)
ABLATION_KEYS = ("order", "mode", "grid", "epsilon", "revision", "algo", "measure", "projection_dim")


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
        text = path.read_text()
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
    import dataclasses

    from necsa.experiments.train import load_config

    config = dataclasses.asdict(load_config(run_dir))  # checks the file, naming it when it is damaged
    raw = json.loads((run_dir / "config.json").read_text())
    config["hidden_sizes"] = list(config["hidden_sizes"])
    config["necsa_core"], config["versions"] = raw.get("necsa_core"), raw.get("versions")
    return config


def load_runs(root: str | os.PathLike, include_unfinished: bool = False) -> list[Run]:
    """Every run directory under ``root`` (``root`` itself may be one)."""
    root = Path(root)
    if not root.exists():
        raise ValueError(f"{root} does not exist")
    runs = []
    for cfg in sorted(root.rglob("config.json")):
        d = cfg.parent
        if not (d / "eval.csv").exists():
            continue
        finished = (d / "summary.json").exists()
        if not finished and not include_unfinished:
            continue
        rows = read_rows(d / "eval.csv", live=not finished)
        if not rows:
            continue
        config = _recorded_config(d)
        random_return = math.nan
        diagnostics: dict[str, float] = {}
        if (d / "episodes.csv").exists():
            starts = int(config.get("learning_starts", 0))
            episodes = read_rows(d / "episodes.csv", live=not finished)
            g = [float(r["raw_return"]) for r in episodes if int(r["step"]) <= starts]
            random_return = float(np.mean(g)) if g else math.nan
            if config.get("necsa", True):
                diagnostics = episode_diagnostics([r for r in episodes if int(r["step"]) > starts])
        runs.append(
            Run(
                path=d,
                config=config,
                steps=np.array([int(r["step"]) for r in rows]),
                returns=np.array([float(r["mean"]) for r in rows]),
                random_return=random_return,
                finished=finished,
                diagnostics=diagnostics,
            )
        )
    if not runs:
        raise ValueError(f"no finished runs under {root} (a run directory holds config.json, eval.csv, summary.json)")
    method_labels(runs)
    return runs


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, list | tuple):
        return "x".join(map(str, v))
    return f"{v:g}" if isinstance(v, float) else str(v)


def _base(config: dict) -> str:
    algo = str(config["algo"]).upper()
    return f"NECSA-{algo}" if config.get("necsa", True) else algo


def method_labels(runs: list[Run]) -> None:
    """Set each run's ``label``: its kind (``NECSA-TD3``, ``TD3``) plus the settings that set it apart.

    A setting that varies among the runs of a kind is shown where it differs from ``necsa train``'s
    default, or on every run when none of them has the default: ``NECSA-TD3 (order=1)``.
    """
    import dataclasses

    from necsa.experiments.train import TrainConfig

    def defaults(r: Run) -> dict[str, str]:  # what `necsa train` would use for this task and backbone
        d = dataclasses.asdict(TrainConfig(env=r.env, algo=r.config["algo"], steps=r.config["steps"]).resolved())
        d["hidden_sizes"] = list(d["hidden_sizes"])
        return {k: json.dumps(v) for k, v in d.items()}

    kinds: dict[str, list[Run]] = defaultdict(list)
    for r in runs:
        kinds[_base(r.config)].append(r)
    for kind, group in kinds.items():
        necsa = group[0].config.get("necsa", True)
        keys = sorted(
            {k for r in group for k in r.config}
            - _NOT_METHOD
            - {"necsa_core", "versions", "necsa", "algo"}
            - (set() if necsa else _NECSA_ONLY)
        )
        varying = [k for k in keys if len({json.dumps(r.config.get(k)) for r in group}) > 1]
        at_default = {k: any(json.dumps(r.config.get(k)) == defaults(r).get(k) for r in group) for k in varying}
        for r in group:
            d = defaults(r)
            diff = [
                f"{k}={_fmt(r.config.get(k))}"
                for k in varying
                if not at_default[k] or json.dumps(r.config.get(k)) != d.get(k)
            ]
            r.label = f"{kind} ({', '.join(diff)})" if diff else kind


def _stat(values: list[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=np.float64)
    if not v.size:
        return {"mean": math.nan, "std": math.nan, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0, "n": int(v.size)}


def _curves(group: list[Run]) -> tuple[np.ndarray, np.ndarray]:
    """Steps common to every seed's curve and the (seeds, steps) matrix of returns on them."""
    common = group[0].steps
    for r in group[1:]:
        common = np.intersect1d(common, r.steps)
    return common, np.stack([r.returns[np.isin(r.steps, common)] for r in group])


@dataclass
class Cell:
    """One row of the table: a task and a method, over seeds."""

    env: str
    method: str
    seeds: list[int]
    max: dict[str, float]
    final: dict[str, float]
    at: dict[str, dict[str, float]]
    auc: dict[str, float]
    runs: list[str] = field(default_factory=list)


def _groups(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        groups[(r.env, r.label)].append(r)
    return {k: sorted(v, key=lambda r: r.seed) for k, v in sorted(groups.items())}


def summarize(runs: list[Run], at: list[int] = ()) -> list[Cell]:
    """The table's cells, one per task and method."""
    cells = []
    for (env, method), group in _groups(runs).items():
        steps, curves = _curves(group)
        k = int(np.argmax(curves.mean(axis=0)))
        cells.append(
            Cell(
                env=env,
                method=method,
                seeds=[r.seed for r in group],
                max={**_stat(curves[:, k].tolist()), "step": int(steps[k])},
                final=_stat([r.final() for r in group]),
                at={_budget(b): _stat([r.at(b) for r in group]) for b in at},
                auc=_stat([float(r.returns.mean()) for r in group]),
                runs=[str(r.path) for r in group],
            )
        )
    return cells


def _budget(b: int) -> str:
    return f"{b // 1000}k" if b % 1000 == 0 else str(b)


def parse_budgets(text: str | None) -> list[int]:
    """``"50k,100k"`` -> [50000, 100000]."""
    if not text:
        return []
    out = []
    for part in text.split(","):
        p = part.strip().lower()
        try:
            out.append(
                int(float(p[:-1]) * 1000)
                if p.endswith("k")
                else int(float(p[:-1]) * 1e6)
                if p.endswith("m")
                else int(p)
            )
        except ValueError:
            raise ValueError(f"--at {text!r}: write budgets like 50k,100k or 50000") from None
    return out


# ----------------------------------------------------------------------------------------- writing
def _pm(s: dict[str, float], digits: int = 1) -> str:
    if not s["n"]:
        return "n/a"
    return f"{s['mean']:.{digits}f} +- {s['std']:.{digits}f}"


def _aggregates_markdown(agg: dict, scores: dict[str, np.ndarray], what: str, tasks: list[str]) -> str:
    md = [f"\n## Aggregates over {', '.join(tasks)} ({what})\n"]
    few = min(a["runs_per_task"] for a in agg.values() if isinstance(a, dict) and "runs_per_task" in a)
    if few < 3:
        md.append(f"\n{few} run(s) per task and method: the intervals below say little.\n\n")
    md.append("| method | runs per task | IQM [95% CI] | mean [95% CI] |\n|---|---|---|---|\n")
    for m in sorted(scores):
        a = agg[m]
        md.append(
            f"| {m} | {a['runs_per_task']} | {a['iqm']:.3f} [{a['iqm_ci'][0]:.3f}, {a['iqm_ci'][1]:.3f}] | "
            f"{a['mean']:.3f} [{a['mean_ci'][0]:.3f}, {a['mean_ci'][1]:.3f}] |\n"
        )
    for k, v in agg.get("probability_of_improvement", {}).items():
        md.append(f"\nP({k}) = {v['p']:.3f} [{v['ci'][0]:.3f}, {v['ci'][1]:.3f}]\n")
    return "".join(md)


def diagnostics_table(runs: list[Run]) -> list[dict[str, Any]]:
    """Per task and NECSA method, the mean +- std over seeds of each run's :func:`episode_diagnostics`."""
    rows = []
    for (env, method), group in _groups(runs).items():
        if not any(r.diagnostics for r in group):
            continue
        row: dict[str, Any] = {"env": env, "method": method}
        for k in DIAGNOSTICS:
            row[k] = _stat([r.diagnostics.get(k, math.nan) for r in group])
        rows.append(row)
    return rows


def markdown_table(cells: list[Cell], at: list[int]) -> str:
    head = ["task", "method", "seeds", "max of mean curve", "final (last 3)"]
    head += [f"at {_budget(b)}" for b in at] + ["mean over curve"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cells:
        row = [c.env, c.method, str(len(c.seeds)), f"{_pm(c.max)} (at {c.max['step']})", _pm(c.final)]
        row += [_pm(c.at[_budget(b)]) for b in at] + [_pm(c.auc)]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _bootstrap_band(curves: np.ndarray, reps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """95% percentile-bootstrap interval of the mean over seeds at each step (scipy)."""
    from scipy.stats import bootstrap

    if curves.shape[0] < 2 or np.all(curves == curves[0]):
        m = curves.mean(axis=0)
        return m, m
    res = bootstrap(
        (curves,), np.mean, axis=0, n_resamples=reps, method="percentile", confidence_level=0.95, random_state=seed
    )
    lo, hi = res.confidence_interval
    return np.nan_to_num(lo, nan=curves.mean(axis=0)), np.nan_to_num(hi, nan=curves.mean(axis=0))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(runs: list[Run], out: Path, reps: int = 2000) -> list[Path]:
    """One PNG per task: the seed-mean curve of each method with a 95% bootstrap band over seeds."""
    plt = _plt()
    paths = []
    by_env: dict[str, dict[str, list[Run]]] = defaultdict(dict)
    for (env, method), group in _groups(runs).items():
        by_env[env][method] = group
    for env, methods in by_env.items():
        fig, ax = plt.subplots(figsize=(6, 4))
        for method, group in methods.items():
            steps, curves = _curves(group)
            lo, hi = _bootstrap_band(curves, reps)
            (line,) = ax.plot(steps, curves.mean(axis=0), label=f"{method} (n={len(group)})")
            ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.set_title(f"{env} (mean over seeds, 95% bootstrap CI)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = out / f"curves_{_file(env)}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def _file(env: str) -> str:
    """An env id as part of a file name (``ALE/Breakout-v5`` -> ``ALE_Breakout-v5``)."""
    return env.replace("/", "_")


def _task(env: str) -> str:
    return env.split("/")[-1].split("-")[0]


SCORES = {"final": Run.final, "auc": lambda r: float(r.returns.mean())}  # what is normalised and aggregated


def normalized_scores(
    runs: list[Run], normalize: str = "anchors", score: str = "final"
) -> tuple[dict[str, np.ndarray], list[str], dict]:
    """Per method a (runs, tasks) matrix of normalised scores, on the tasks every method has.

    ``score``: ``final`` (the final return, mean of the last 3 evaluations) or ``auc`` (the mean
    over the learning curve). The reference is always the baseline's (or the anchor's) final return.

    Each method gets the same number of runs per task (the smallest, seeds in order), as rliable needs.
    Tasks that cannot be normalised (no reference) are left out; ``refs[task]["skipped"]`` says why.
    """
    if normalize not in ("anchors", "runs"):
        raise ValueError(f"--normalize must be anchors or runs, got {normalize!r}")
    groups = _groups(runs)
    methods = sorted({m for _, m in groups})
    refs: dict[str, dict[str, Any]] = {}
    tasks = []
    for env in sorted({e for e, _ in groups}):
        if not all((env, m) in groups for m in methods):
            refs[env] = {"skipped": "not every method has runs of this task"}
            continue
        # Atari runs log lives with clipped rewards, not game scores: their random score is taken as 0
        rnd = [r.random_return for r in runs if r.env == env and math.isfinite(r.random_return) and not is_atari(env)]
        random = float(np.mean(rnd)) if rnd else 0.0
        if normalize == "anchors":
            ref = TD3_REFERENCE.get(_task(env))
            why = "no TD3 reference return (use --normalize runs)"
        else:
            base = [r.final() for r in runs if r.env == env and not r.config.get("necsa", True)]
            ref = float(np.mean(base)) if base else None
            why = "no baseline (--necsa off) runs"
        if ref is None or ref == random:
            refs[env] = {"skipped": why if ref is None else "the reference return equals the random return"}
            continue
        refs[env] = {"random": random, "reference": ref}
        tasks.append(env)
    if not tasks:
        return {}, [], refs
    n = min(len(groups[(e, m)]) for e in tasks for m in methods)
    scores = {}
    for m in methods:
        cols = []
        for e in tasks:
            g = np.array([SCORES[score](r) for r in groups[(e, m)][:n]])
            cols.append((g - refs[e]["random"]) / (refs[e]["reference"] - refs[e]["random"]))
        scores[m] = np.stack(cols, axis=1)
    return scores, tasks, refs


def aggregates(scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """IQM and mean with stratified-bootstrap 95% intervals, and P(NECSA-X > X) (rliable)."""
    from rliable import library as rly
    from rliable import metrics

    if not scores:
        return {}
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
    rs = np.random.RandomState(seed)  # noqa: NPY002 (rliable takes a RandomState)
    point, ci = rly.get_interval_estimates(
        scores,
        lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)]),
        reps=reps,
        random_state=rs,
    )
    out: dict[str, Any] = {
        m: {
            "iqm": float(point[m][0]),
            "iqm_ci": [float(ci[m][0, 0]), float(ci[m][1, 0])],
            "mean": float(point[m][1]),
            "mean_ci": [float(ci[m][0, 1]), float(ci[m][1, 1])],
            "runs_per_task": int(scores[m].shape[0]),
        }
        for m in scores
    }
    pairs = {}
    for m in scores:
        if m.startswith("NECSA-"):
            backbone = m.split(" ")[0].removeprefix("NECSA-")
            if backbone in scores:
                pairs[f"{m} > {backbone}"] = (scores[m], scores[backbone])
    if pairs:
        p, pci = rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps, random_state=rs)
        out["probability_of_improvement"] = {
            k: {"p": float(np.ravel(p[k])[0]), "ci": np.ravel(pci[k]).astype(float).tolist()} for k in pairs
        }
    return out


def plot_aggregates(scores: dict[str, np.ndarray], agg: dict, out: Path, reps: int = 2000) -> list[Path]:
    """Interval estimates of IQM and mean, and the performance profile with its bands."""
    from rliable import library as rly
    from rliable import plot_utils

    plt = _plt()
    methods = sorted(scores)
    fig, axes = plt.subplots(1, 2, figsize=(9, 0.6 * len(methods) + 1.5))
    for ax, name in zip(axes, ("iqm", "mean"), strict=True):
        for i, m in enumerate(methods):
            lo, hi = agg[m][f"{name}_ci"]
            ax.plot([lo, hi], [i, i], linewidth=6, alpha=0.6)
            ax.plot([agg[m][name]], [i], "k|", markersize=14)
        ax.set_yticks(range(len(methods)), methods if name == "iqm" else [""] * len(methods))
        ax.set_title(f"{name.upper()} of normalised final return (95% CI)")
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    p1 = out / "aggregates.png"
    fig.savefig(p1, dpi=100)
    plt.close(fig)

    top = max(1.0, max(float(s.max()) for s in scores.values()))
    taus = np.linspace(min(0.0, min(float(s.min()) for s in scores.values())), top * 1.05, 81)
    profiles, cis = rly.create_performance_profile(scores, taus, reps=reps)
    from matplotlib.lines import Line2D

    colors = {m: plt.get_cmap("tab10")(i % 10) for i, m in enumerate(methods)}
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(
        profiles, taus, performance_profile_cis=cis, colors=colors, xlabel="normalised score (tau)", ax=ax
    )
    ax.legend([Line2D([0], [0], color=colors[m], linewidth=2) for m in methods], methods, fontsize=8)
    fig.tight_layout()
    p2 = out / "performance_profile.png"
    fig.savefig(p2, dpi=100)
    plt.close(fig)
    return [p1, p2]


def ablations(runs: list[Run]) -> list[dict[str, Any]]:
    """Groups of NECSA runs on one task that differ in exactly one setting (``ABLATION_KEYS``)."""
    out = []
    necsa_runs = [r for r in runs if r.config.get("necsa", True)]
    for key in ABLATION_KEYS:
        buckets: dict[tuple, list[Run]] = defaultdict(list)
        for r in necsa_runs:
            rest = {k: v for k, v in r.config.items() if k not in _NOT_METHOD | {key, "necsa_core", "versions"}}
            buckets[(r.env, json.dumps(rest, sort_keys=True))].append(r)
        for (env, _), group in buckets.items():
            values = sorted({json.dumps(r.config.get(key)) for r in group})
            if len(values) < 2:
                continue
            points = []
            for v in values:
                g = [r for r in group if json.dumps(r.config.get(key)) == v]
                points.append(
                    {
                        "value": json.loads(v),
                        "final": _stat([r.final() for r in g]),
                        "auc": _stat([float(r.returns.mean()) for r in g]),
                    }
                )
            out.append({"env": env, "setting": key, "points": points})
    return out


def plot_ablations(abl: list[dict[str, Any]], runs: list[Run], out: Path) -> list[Path]:
    plt = _plt()
    paths = []
    for a in abl:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        xs = [_fmt(p["value"]) for p in a["points"]]
        for name, offset in (("final", -0.1), ("auc", 0.1)):
            ys = [p[name]["mean"] for p in a["points"]]
            es = [p[name]["std"] for p in a["points"]]
            ax.errorbar(np.arange(len(xs)) + offset, ys, yerr=es, fmt="o", capsize=4, label=name)
        base = [r.final() for r in runs if r.env == a["env"] and not r.config.get("necsa", True)]
        if base:
            ax.axhline(float(np.mean(base)), color="grey", linestyle="--", label="baseline final")
        ax.set_xticks(range(len(xs)), xs)
        ax.set_xlabel(a["setting"])
        ax.set_ylabel("evaluation return (mean +- std over seeds)")
        ax.set_title(f"{a['env']}: NECSA against {a['setting']}")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"ablation_{_file(a['env'])}_{a['setting']}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def visit_density(runs: list[Run], max_count: int = 10) -> list[dict[str, Any]]:
    """From the saved memories: how many patterns were visited 1, 2, ..., >= max_count times, per task and order."""
    from necsa import Necsa

    acc: dict[tuple[str, int], list[np.ndarray]] = defaultdict(list)
    for r in runs:
        path = r.path / "necsa_memory.npz"
        if r.config.get("necsa", True) and path.exists():
            counts = Necsa.load(path).memory.counts()
            hist = np.bincount(np.minimum(counts, max_count), minlength=max_count + 1)[1:]
            acc[(r.env, int(r.config.get("order", 3)))].append(hist)
    out = []
    for (env, order), hists in sorted(acc.items()):
        h = np.mean(hists, axis=0)
        out.append(
            {
                "env": env,
                "order": order,
                "runs": len(hists),
                "patterns": float(h.sum()),
                "visited_once": float(h[0]),
                "histogram": h.tolist(),  # index i: visited i+1 times (the last: >= max_count)
            }
        )
    return out


def plot_density(density: list[dict[str, Any]], out: Path) -> list[Path]:
    plt = _plt()
    paths = []
    for env in sorted({d["env"] for d in density}):
        rows = [d for d in density if d["env"] == env]
        fig, ax = plt.subplots(figsize=(6, 3.5))
        width = 0.8 / len(rows)
        for i, d in enumerate(rows):
            h = np.asarray(d["histogram"])
            x = np.arange(1, h.size + 1) + (i - (len(rows) - 1) / 2) * width
            ax.bar(x, h, width=width, label=f"order {d['order']} ({d['patterns']:.0f} patterns)")
        n = len(rows[0]["histogram"])
        ax.set_xticks(range(1, n + 1), [str(i) for i in range(1, n)] + [f">={n}"])
        ax.set_yscale("log")
        ax.set_xlabel("visits of a pattern")
        ax.set_ylabel("patterns (mean over seeds)")
        ax.set_title(f"{env}: pattern visit density")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"density_{_file(env)}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def write_report(
    root: str | os.PathLike,
    out: str | os.PathLike,
    at: list[int] = (),
    normalize: str = "anchors",
    reps: int = 2000,
    include_unfinished: bool = False,
) -> dict[str, Any]:
    """Read the runs under ``root`` and write ``report.md``, ``report.json`` and the PNGs into ``out``."""
    runs = load_runs(root, include_unfinished=include_unfinished)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    at = list(at)
    cells = summarize(runs, at)
    figures = plot_curves(runs, out, reps=reps)
    scores, tasks, refs = normalized_scores(runs, normalize)
    agg = aggregates(scores, reps=reps) if scores else {}
    if scores:
        figures += plot_aggregates(scores, agg, out, reps=reps)
    auc_scores, _, _ = normalized_scores(runs, normalize, score="auc")
    agg_auc = aggregates(auc_scores, reps=reps) if auc_scores else {}
    diag = diagnostics_table(runs)
    abl = ablations(runs)
    figures += plot_ablations(abl, runs, out)
    density = visit_density(runs)
    if density:
        figures += plot_density(density, out)
    report = {
        "root": str(root),
        "runs": len(runs),
        "unfinished_included": include_unfinished,
        "table": [c.__dict__ for c in cells],
        "normalization": {"method": normalize, "tasks": tasks, "per_task": refs},
        "aggregates": agg,
        "aggregates_mean_over_curve": agg_auc,
        "diagnostics": diag,
        "ablations": abl,
        "visit_density": density,
        "figures": [p.name for p in figures],
    }
    atomic_write(out / "report.json", json.dumps(report, indent=2))
    md = [f"# NECSA report: {root}\n\n", f"{len(runs)} runs. Returns are evaluation returns (mean over episodes).\n\n"]
    md.append(markdown_table(cells, at))
    for name, a, sc in (("final return", agg, scores), ("mean over the curve", agg_auc, auc_scores)):
        if a:
            md.append(_aggregates_markdown(a, sc, f"normalised {name}, {normalize}", tasks))
    if diag:
        md.append(
            "\n## What NECSA did (episodes after learning starts, length-weighted, mean +- std over seeds)\n\n"
            "| task | method | " + " | ".join(DIAGNOSTICS.values()) + " |\n|---|---|" + "---|" * len(DIAGNOSTICS) + "\n"
        )
        for d in diag:
            md.append(f"| {d['env']} | {d['method']} | " + " | ".join(_pm(d[k], 3) for k in DIAGNOSTICS) + " |\n")
    if density:
        md.append(
            "\n## Pattern visit density\n\n| task | order | runs | patterns | visited once |\n|---|---|---|---|---|\n"
        )
        for d in density:
            md.append(f"| {d['env']} | {d['order']} | {d['runs']} | {d['patterns']:.0f} | {d['visited_once']:.0f} |\n")
    md.append("\n" + "\n".join(f"![{p.stem}]({p.name})" for p in figures) + "\n")
    atomic_write(out / "report.md", "".join(md))
    return report
