"""The statistics of ``necsa report``: per task and method over seeds, and aggregates over tasks.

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
``reference`` is TD3 at 1M steps from the anchors (``normalize="anchors"``) or, per method, its own
backbone's mean final return in these runs (``normalize="runs"``: the plain runs of the same backbone
and settings; a task is left out, saying why, where a method has none, or where a baseline's mean
beats the random return by less than ``NOISE_MARGIN`` standard errors of that mean).
"""

from __future__ import annotations

import json
import math
import warnings
import zlib
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from necsa.experiments.envs import family
from necsa.experiments.envs.atari import ATARI_RANDOM  # (re-exported: the report's Atari zero)
from necsa.experiments.report.runs import NOT_METHOD, Run, by_method, comparisons, task_name

__all__ = [
    "TD3_REFERENCE",
    "ATARI_RANDOM",
    "ABLATION_KEYS",
    "stat",
    "common_curves",
    "Cell",
    "summarize",
    "budget_label",
    "parse_budgets",
    "bootstrap_band",
    "SCORES",
    "normalized_scores",
    "wider_task_sets",
    "normalized_curves",
    "iqm_over_steps",
    "aggregates",
    "ablations",
    "visit_density",
]


# TD3 test return at 1M steps (docs/ANCHORS.md): the TD3 authors' curves (sfujim/TD3, 10 seeds),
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


ABLATION_KEYS = ("order", "mode", "grid", "epsilon", "revision", "algo", "measure", "projection_dim")


def stat(values: list[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=np.float64)
    if not v.size:
        return {"mean": math.nan, "std": math.nan, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0, "n": int(v.size)}


def common_curves(group: list[Run]) -> tuple[np.ndarray, np.ndarray]:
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


def summarize(runs: list[Run], at: list[int] = ()) -> list[Cell]:
    """The table's cells, one per task and method."""
    cells = []
    for (env, method), group in by_method(runs).items():
        steps, curves = common_curves(group)
        if not steps.size:  # (numpy's message: "attempt to get argmax of an empty sequence")
            raise ValueError(
                f"the runs of {method} on {env} share no evaluation step, so their curves cannot be averaged: "
                + ", ".join(f"{r.path.name} ({r.steps[0] if r.steps.size else '-'}..)" for r in group)
                + " (give them one --eval-every, or leave out the unfinished one)"
            )
        k = int(np.argmax(curves.mean(axis=0)))
        cells.append(
            Cell(
                env=env,
                method=method,
                seeds=[r.seed for r in group],
                max={**stat(curves[:, k].tolist()), "step": int(steps[k])},
                final=stat([r.final() for r in group]),
                at={budget_label(b): stat([r.at(b) for r in group]) for b in at},
                auc=stat([float(r.returns.mean()) for r in group]),
                runs=[str(r.path) for r in group],
            )
        )
    return cells


def budget_label(b: int) -> str:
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


def bootstrap_band(curves: np.ndarray, reps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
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


NOISE_MARGIN = 2.0  # --normalize runs: the baseline must beat random by this many standard errors of its mean
SCORES = {"final": Run.final, "auc": lambda r: float(r.returns.mean())}  # what is normalised and aggregated


def _reference(runs: list[Run], env: str, normalize: str) -> dict[str, Any]:
    """A task's scale: ``{"random", "reference"}``, or ``{"skipped": why}`` where it has none.

    ``normalize="runs"``: each method is scaled by its own backbone's runs (the ``none`` runs whose label
    :func:`~necsa.experiments.report.runs.comparisons` pairs it with: the same backbone and settings), so
    the scale adds ``"baselines"`` (method -> the baseline label used) and ``"references"`` (method ->
    that baseline's mean final return); ``"reference"`` is the first baseline's, for display.
    """
    # Atari runs log lives with clipped rewards, not game scores: their zero is the published random score
    published = family(env).random_score(env)
    rnd = [r.random_return for r in runs if r.env == env and math.isfinite(r.random_return)]
    random = published if published is not None else float(np.mean(rnd)) if rnd else 0.0
    if normalize == "anchors":
        ref = TD3_REFERENCE.get(task_name(env))
        if ref is None:
            return {"skipped": "no TD3 reference return (use --normalize runs)"}
        if ref <= random:  # (score - random) / (ref - random) would flip sign
            return {"skipped": f"the reference return {ref:.4g} is not above the random return {random:.4g}"}
        return {"random": random, "reference": ref}
    here = [r for r in runs if r.env == env]
    labels = sorted({r.label for r in here})
    plain = {r.label for r in here if r.config["method"] == "none"}
    if not plain:
        return {"skipped": "no baseline (--method none) runs"}
    paired = comparisons(here)
    baselines = {m: m if m in plain else paired.get(m) for m in labels}
    lacking = [m for m, b in baselines.items() if b is None]
    if lacking:
        return {"skipped": f"no baseline runs of the backbone of {', '.join(lacking)} (--normalize runs scales each "
                           "method by its own backbone's runs; use --normalize anchors)"}  # fmt: skip
    references = {}
    for b in sorted(set(baselines.values())):
        base = [r.final() for r in here if r.label == b]
        ref = float(np.mean(base))
        if ref <= random:
            return {"skipped": f"the reference return {ref:.4g} ({b}) is not above the random return {random:.4g}"}
        if len(base) > 1:
            se = float(np.std(base, ddof=1) / np.sqrt(len(base)))
            if ref - random < NOISE_MARGIN * se:  # a margin the seeds cannot tell from zero: noise scaled up
                return {"skipped": f"the baseline's ({b}) mean final return {ref:.4g} is within {NOISE_MARGIN} "
                                   f"standard errors ({se:.3g}) of the random return {random:.4g}: no scale to "
                                   "normalise by (use --normalize anchors, or more seeds)"}  # fmt: skip
        references[b] = ref
    first = sorted(references)[0]
    return {"random": random, "reference": references[first], "baselines": baselines,
            "references": {m: references[b] for m, b in baselines.items()}}  # fmt: skip


def normalized_scores(
    runs: list[Run], normalize: str = "anchors", score: str = "final", tasks: Sequence[str] | None = None
) -> tuple[dict[str, np.ndarray], list[str], dict]:
    """Per method a (runs, tasks) matrix of normalised scores, on the tasks every method has; given
    ``tasks`` (see :func:`wider_task_sets`), on those, for the methods that have runs of all of them.

    ``score``: ``final`` (the final return, mean of the last 3 evaluations) or ``auc`` (the mean
    over the learning curve). The reference is always the baseline's (or the anchor's) final return.

    Each method's matrix has the same number of runs on every task (its smallest, seeds in order),
    as rliable needs; methods may differ in it (a 5-seed arm keeps its 5 seeds beside 3-seed arms, and
    its figures do not change when other methods with the same tasks join the report).
    Tasks that cannot be normalised (no reference, a reference not above the random return, which
    would turn the scale upside down, or, with ``normalize="runs"``, a baseline whose margin over the
    random return is under ``NOISE_MARGIN`` standard errors of its mean, which would scale its seeds'
    noise up into large scores) are left out; ``refs[task]["skipped"]`` says why.
    """
    if normalize not in ("anchors", "runs"):
        raise ValueError(f"--normalize must be anchors or runs, got {normalize!r}")
    groups = by_method(runs)
    methods = sorted({m for _, m in groups})
    envs = sorted({e for e, _ in groups}) if tasks is None else list(tasks)
    if tasks is not None:
        methods = [m for m in methods if all((e, m) in groups for e in envs)]
    refs: dict[str, dict[str, Any]] = {}
    for env in envs:
        missing = [m for m in methods if (env, m) not in groups]
        refs[env] = (
            {"skipped": "not every method has runs of this task: none of " + ", ".join(missing)}
            if missing
            else _reference(runs, env, normalize)
        )
    tasks = [e for e in envs if "skipped" not in refs[e]]
    if not tasks:
        return {}, [], refs
    scores = {}
    for m in methods:
        cols = [_normalise(np.array([SCORES[score](r) for r in g]), refs[e], m) for e, g in _chosen(groups, m, tasks)]
        scores[m] = np.stack(cols, axis=1)
    return scores, tasks, refs


def _chosen(groups: dict[tuple[str, str], list[Run]], method: str, tasks: Sequence[str]) -> list[tuple[str, list[Run]]]:
    """A method's runs of each task as the aggregates take them: its smallest count on any task, seeds in order."""
    n = min(len(groups[(e, method)]) for e in tasks)
    return [(e, groups[(e, method)][:n]) for e in tasks]


def _normalise(x: np.ndarray, ref: dict[str, Any], method: str) -> np.ndarray:
    reference = ref.get("references", {}).get(method, ref["reference"])  # runs: the method's own backbone's
    return (x - ref["random"]) / (reference - ref["random"])


def wider_task_sets(runs: list[Run], normalize: str = "anchors") -> list[list[str]]:
    """Sets of tasks wider than the one every method has, for aggregates over them beside it.

    A method with runs of fewer tasks (an arm run on one task) narrows the common set for every
    method; each set here is the normalisable tasks of some method, holds more than the common set
    and is covered by at least two methods (so there is a comparison over it), widest first.
    """
    groups = by_method(runs)
    methods = sorted({m for _, m in groups})
    ok = [e for e in sorted({e for e, _ in groups}) if "skipped" not in _reference(runs, e, normalize)]
    have = {m: frozenset(e for e in ok if (e, m) in groups) for m in methods}
    if not have:
        return []
    common = frozenset.intersection(*have.values())
    wider = {s for s in have.values() if s > common and sum(s <= t for t in have.values()) >= 2}
    return [sorted(s) for s in sorted(wider, key=lambda s: (-len(s), sorted(s)))]


def normalized_curves(runs: list[Run], tasks: Sequence[str], refs: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per method with runs of every one of ``tasks``: the evaluation steps all its chosen runs share and
    the ``(runs, tasks, steps)`` array of their normalised returns there, on the scale of ``refs`` (from
    :func:`normalized_scores`) and with the same runs (each method's smallest count, seeds in order)."""
    groups = by_method(runs)
    out = {}
    for m in sorted({m for _, m in groups}):
        if not tasks or not all((e, m) in groups for e in tasks):
            continue
        chosen = _chosen(groups, m, tasks)
        steps, _ = common_curves([r for _, g in chosen for r in g])
        if not steps.size:
            continue
        cols = [_normalise(np.stack([r.returns[np.isin(r.steps, steps)] for r in g]), refs[e], m) for e, g in chosen]
        out[m] = (steps, np.stack(cols, axis=1))
    return out


def iqm_over_steps(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], reps: int = 2000, seed: int = 0
) -> dict[str, dict[str, list]]:
    """rliable's sample-efficiency curve: per method the IQM over runs and tasks of the normalised return
    at each step, with stratified-bootstrap 95% intervals (``{"steps", "iqm", "lo", "hi", "runs_per_task"}``)."""
    import scipy.stats
    from rliable import library as rly

    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)

    def iqm(x: np.ndarray) -> np.ndarray:  # metrics.aggregate_iqm at every step at once
        return scipy.stats.trim_mean(x.reshape(-1, x.shape[-1]), proportiontocut=0.25, axis=0)

    out = {}
    for m, (steps, x) in curves.items():
        with global_seed(_seed_for(seed, m + " over steps")):
            point, ci = rly.get_interval_estimates({m: x}, iqm, reps=reps)
        out[m] = {"steps": steps.tolist(), "iqm": point[m].astype(float).tolist(),
                  "lo": ci[m][0].astype(float).tolist(), "hi": ci[m][1].astype(float).tolist(),
                  "runs_per_task": int(x.shape[0])}  # fmt: skip
    return out


@contextmanager
def global_seed(seed: int) -> Iterator[None]:
    """Seed numpy's global generator for a block, and give the caller's state back after it.

    rliable's stratified bootstraps draw from it (``np.random.choice``) and ignore their
    ``random_state`` argument, so this is how their intervals are made reproducible.
    """
    saved = np.random.get_state()  # noqa: NPY002
    np.random.seed(seed % 2**32)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def _seed_for(seed: int, name: str) -> int:
    """The bootstrap's seed for one method or pair: from the seed and the name alone, so a method's
    intervals do not change when other methods join the report."""
    return (seed + zlib.crc32(name.encode())) % 2**32


def aggregates(
    scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0, compare: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """IQM and mean with stratified-bootstrap 95% intervals, and probabilities of improvement (rliable).

    ``compare`` maps a method to the method it is compared with (``{"NECSA-TD3": "TD3"}``; a report's
    come from :func:`~necsa.experiments.report.runs.comparisons`): the probability of improvement
    ``NECSA-TD3 > TD3`` is given for each pair whose two methods both have scores. Each method (and
    each pair) is resampled with its own random state (``seed`` and its name), so the figures of a
    method are the same in every report that holds its runs.
    """
    from rliable import library as rly
    from rliable import metrics

    if not scores:
        return {}
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)

    def estimates(groups: dict[str, Any], fn) -> tuple[dict, dict]:
        point, ci = {}, {}
        for name, x in groups.items():
            with global_seed(_seed_for(seed, name)):
                p, c = rly.get_interval_estimates({name: x}, fn, reps=reps)
            point[name], ci[name] = p[name], c[name]
        return point, ci

    point, ci = estimates(scores, lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)]))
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
    compare = compare or {}
    named = {f"{m} > {compare[m]}": (m, compare[m]) for m in scores if compare.get(m) in scores}
    pairs = {k: (scores[a], scores[b]) for k, (a, b) in named.items()}
    if pairs:
        p, pci = estimates(pairs, metrics.probability_of_improvement)
        out["probability_of_improvement"] = {
            k: {"p": float(np.ravel(p[k])[0]), "ci": np.ravel(pci[k]).astype(float).tolist(),
                "runs_per_task": int(min(x.shape[0] for x in pairs[k])), "methods": list(named[k])}
            for k in pairs
        }  # fmt: skip
    return out


def ablations(runs: list[Run]) -> list[dict[str, Any]]:
    """Groups of NECSA runs on one task that differ in exactly one setting (``ABLATION_KEYS``)."""
    out = []
    necsa_runs = [r for r in runs if r.config["method"] == "necsa"]
    for key in ABLATION_KEYS:
        buckets: dict[tuple, list[Run]] = defaultdict(list)
        for r in necsa_runs:
            rest = {k: v for k, v in r.config.items() if k not in NOT_METHOD | {key, "necsa_core", "versions"}}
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
                        "final": stat([r.final() for r in g]),
                        "auc": stat([float(r.returns.mean()) for r in g]),
                    }
                )
            out.append({"env": env, "setting": key, "points": points})
    return out


def visit_density(runs: list[Run], max_count: int = 10) -> list[dict[str, Any]]:
    """How many patterns of the longest order were seen 1, 2, ..., >= ``max_count`` times, per task and method.

    From each run's ``summary.json`` (``visits``, written since runs record it), else from its saved
    memory; runs with neither are left out (``runs`` says how many of the method's runs were used).
    """
    from necsa import Necsa

    out = []
    for (env, method), group in by_method(runs).items():
        hists = []
        for r in group:
            if r.config["method"] != "necsa":
                continue
            path = r.path / "necsa_memory.npz"
            if r.visits is not None and len(r.visits) == max_count:
                hists.append(np.asarray(r.visits, dtype=float))
            elif path.exists():
                hists.append(Necsa.load(path).memory.visit_histogram(max_count).astype(float))
        if not hists:
            continue
        h = np.mean(hists, axis=0)
        out.append(
            {
                "env": env,
                "method": method,
                "order": int(group[0].config.get("order", 3)),  # one method, one order
                "runs": len(hists),
                "patterns": float(h.sum()),
                "visited_once": float(h[0]),
                "histogram": h.tolist(),  # index i: visited i+1 times (the last: >= max_count)
            }
        )
    return out
