"""The tables of ``necsa report`` (Markdown)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from necsa.experiments.report.runs import DIAGNOSTICS, Run, by_method
from necsa.experiments.report.statistics import Cell, budget_label, stat

__all__ = ["pm", "aggregates_markdown", "diagnostics_table", "markdown_table"]


# ----------------------------------------------------------------------------------------- writing
def pm(s: dict[str, float], digits: int = 1) -> str:
    """``mean +- std`` over seeds; the mean alone for one seed (a std of one value is no spread)."""
    if not s["n"]:
        return "n/a"
    if s["n"] == 1:
        return f"{s['mean']:.{digits}f}"
    return f"{s['mean']:.{digits}f} +- {s['std']:.{digits}f}"


def _interval(lo: float, hi: float, runs_per_task: int, who: str = "") -> str:
    """``[lo, hi]``, or why there is none: a bootstrap over one run per task repeats that run
    (``who``: the method with one run, where a pair's other method has more)."""
    if runs_per_task > 1:
        return f"[{lo:.3f}, {hi:.3f}]"
    return f"({who} has 1 run per task: no interval)" if who else "(1 run per task: no interval)"


def aggregates_markdown(agg: dict, scores: dict[str, np.ndarray], what: str, tasks: list[str]) -> str:
    md = [f"\n## Aggregates over {', '.join(tasks)} ({what})\n"]
    few = min(a["runs_per_task"] for a in agg.values() if isinstance(a, dict) and "runs_per_task" in a)
    if few < 3:
        md.append(f"\n{few} run(s) per task and method: the intervals below say little.\n\n")
    md.append("| method | runs per task | IQM [95% CI] | mean [95% CI] |\n|---|---|---|---|\n")
    for m in sorted(scores):
        a = agg[m]
        n = a["runs_per_task"]
        md.append(
            f"| {m} | {n} | {a['iqm']:.3f} {_interval(*a['iqm_ci'], n)} | "
            f"{a['mean']:.3f} {_interval(*a['mean_ci'], n)} |\n"
        )
    for k, v in agg.get("probability_of_improvement", {}).items():
        n = {m: agg[m]["runs_per_task"] for m in v["methods"]}
        who = [m for m in v["methods"] if n[m] == 1]
        alone = who[0] if len(who) == 1 else ""  # one of the two has more runs: say which has one
        md.append(f"\nP({k}) = {v['p']:.3f} {_interval(*v['ci'], v['runs_per_task'], alone)}\n")
    return "".join(md)


def diagnostics_table(runs: list[Run]) -> list[dict[str, Any]]:
    """Per task and NECSA method, the mean +- std over seeds of each run's :func:`episode_diagnostics`."""
    rows = []
    for (env, method), group in by_method(runs).items():
        if not any(r.diagnostics for r in group):
            continue
        row: dict[str, Any] = {"env": env, "method": method}
        for k in DIAGNOSTICS:
            row[k] = stat([r.diagnostics.get(k, math.nan) for r in group])
        rows.append(row)
    return rows


def markdown_table(cells: list[Cell], at: list[int]) -> str:
    head = ["task", "method", "seeds", "max of mean curve", "final (last 3)"]
    head += [f"at {budget_label(b)}" for b in at] + ["mean over curve"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cells:
        row = [c.env, c.method, str(len(c.seeds)), f"{pm(c.max)} (at {c.max['step']})", pm(c.final)]
        row += [pm(c.at[budget_label(b)]) for b in at] + [pm(c.auc)]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"
