"""``necsa report``: paper-style tables, learning curves, aggregate statistics and ablations from run directories.

The package: ``runs`` (which directories are runs, and how runs are grouped into methods),
``statistics`` (what is computed per task and method, and the rliable aggregates), ``plots`` and
``tables``; :func:`write_report` puts them together.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from necsa.experiments.report.plots import (
    plot_ablations,
    plot_aggregates,
    plot_curves,
    plot_density,
    plot_iqm_over_steps,
)
from necsa.experiments.report.runs import (
    DIAGNOSTICS,
    Run,
    comparison_title,
    comparisons,
    episode_diagnostics,
    file_name,
    load_runs,
    method_labels,
    read_rows,
)
from necsa.experiments.report.statistics import (
    SCORES,
    TD3_REFERENCE,
    ablations,
    aggregates,
    iqm_over_steps,
    normalized_curves,
    normalized_scores,
    parse_budgets,
    summarize,
    visit_density,
    wider_task_sets,
)
from necsa.experiments.report.tables import aggregates_markdown, diagnostics_table, markdown_table, pm
from necsa.io import atomic_write, check_reachable, read_text

__all__ = [
    "DIAGNOSTICS",
    "SCORES",
    "TD3_REFERENCE",
    "Run",
    "episode_diagnostics",
    "load_runs",
    "method_labels",
    "normalized_scores",
    "parse_budgets",
    "read_rows",
    "summarize",
    "write_report",
]


def _describe_roots(roots: Sequence[str | os.PathLike]) -> str:
    """The report's sources in a line: directories as given, run directories counted per parent
    (``runs/episodic, 20 run directories in runs/variants``)."""
    parts: list[str] = []
    grouped: dict[str, int] = {}
    for r in map(Path, roots):
        if (r / "config.json").is_file():
            grouped[str(r.parent)] = grouped.get(str(r.parent), 0) + 1
        else:
            parts.append(str(r))
    for parent, n in grouped.items():
        parts.append(f"{n} run director{'y' if n == 1 else 'ies'} in {parent}")
    return ", ".join(parts)


def _aggregate_block(
    runs: list[Run],
    normalize: str,
    reps: int,
    compare: dict[str, str],
    compare_title: str,
    out: Path,
    tasks: list[str] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """The aggregates of the final return and of the mean over the curve, on the tasks every method has
    (or on ``tasks``, for the methods that have all of them), and their figures. A pair of ``compare``
    whose reference lacks these tasks gets no probability (rather than another reference)."""
    block: dict[str, Any] = {}
    figures: list[Path] = []
    suffix = "" if tasks is None else "_" + "_".join(map(file_name, tasks))
    for key, score, what in (("final", "final", "final return"), ("mean_over_curve", "auc", "mean over the curve")):
        sc, block["tasks"], block["refs"] = normalized_scores(runs, normalize, score=score, tasks=tasks)
        agg = aggregates(sc, reps=reps, compare=compare) if sc else {}
        block[key], block[f"{key}_scores"] = agg, sc
        if sc:
            name = ("aggregates" if key == "final" else "aggregates_mean_over_curve") + suffix
            what += "" if tasks is None else f", {len(tasks)} tasks"
            profile = key == "final" and tasks is None
            figures += plot_aggregates(
                sc, agg, out, compare, compare_title, reps=reps, what=what, name=name, profile=profile
            )
    curves = normalized_curves(runs, block["tasks"], block["refs"])
    block["iqm_over_steps"] = iqm_over_steps(curves, reps=reps) if curves else {}
    if block["iqm_over_steps"]:
        unit = "frame" if {r.unit for r in runs} == {"frame"} else "step"
        figures += plot_iqm_over_steps(block["iqm_over_steps"], block["tasks"], out, "iqm_over_steps" + suffix, unit)
    return block, figures


def _aggregates_markdown(block: dict[str, Any], normalize: str) -> str:
    return "".join(
        aggregates_markdown(block[key], block[f"{key}_scores"], f"normalised {name}, {normalize}", block["tasks"])
        for name, key in (("final return", "final"), ("mean over the curve", "mean_over_curve"))
        if block[key]
    )


def write_report(
    root: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    at: list[int] = (),
    normalize: str = "anchors",
    reps: int = 2000,
    include_unfinished: bool = False,
    against: str | None = None,
    on_skip: Callable[[Path, str], None] | None = None,
) -> dict[str, Any]:
    """Read the runs under ``root`` (a directory, or several: run directories or directories of them)
    and write ``report.md``, ``report.json`` and the PNGs into ``out``. ``against``: a method's label
    (``TD3``): the probabilities of improvement are of every other method against it (default: of
    each method on a backbone against the plain backbone). ``on_skip(directory, why)`` hears of each
    run directory the report does not read (see :func:`load_runs`)."""
    check_reachable(out, "--out")  # before the runs are read
    runs = load_runs(root, include_unfinished=include_unfinished, on_skip=on_skip)
    compare = comparisons(runs, against)  # a bad --against fails before anything is written
    if not isinstance(root, str | os.PathLike):
        root = _describe_roots(root)
    final = Path(out)
    final.mkdir(parents=True, exist_ok=True)
    out = Path(tempfile.mkdtemp(prefix=".report-", dir=final))  # the whole report first, then moved in
    try:
        report = _write_report(runs, root, compare, out, list(at), normalize, reps, include_unfinished, against)
        _publish(out, final)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return report


def budget_note(runs) -> str:
    """A warning, in the report, where the runs of one task were trained for different budgets (their
    final returns and curves are then compared side by side at different numbers of steps); "" if not."""
    per_task: dict[str, dict[str, set[int]]] = {}
    for r in runs:
        per_task.setdefault(r.env, {}).setdefault(r.label, set()).add(int(r.config["steps"]))
    differ = {e: m for e, m in per_task.items() if len({b for bs in m.values() for b in bs}) > 1}
    if not differ:
        return ""
    parts = [
        f"{e}: " + ", ".join(f"{label} {'/'.join(str(b) for b in sorted(bs))}" for label, bs in sorted(m.items()))
        for e, m in sorted(differ.items())
    ]
    unit = runs[0].unit
    return (f"**Budgets differ within a task** ({unit}s per run: {'; '.join(parts)}): each run's final return is "
            f"at its own budget, so compare the curves at a common {unit} (`--at`).\n\n")  # fmt: skip


def _publish(stage: Path, out: Path) -> None:
    """Move a report written whole into ``stage`` into ``out``: each file by a rename (no space needed,
    so a full disk stops the report before any file of ``out`` changes); the previous report's figures
    that this one does not make are removed, so ``out`` never holds two reports' figures."""
    new = {p.name for p in stage.iterdir()}
    for name in new:
        target = out / name
        if target.is_dir() and not target.is_symlink():
            raise ValueError(f"{target} is a directory: remove it or give --out another directory (nothing written)")
    old: list[str] = []
    if (out / "report.json").is_file():
        with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
            old = [f for f in json.loads(read_text(out / "report.json"))["figures"] if isinstance(f, str)]
    for name in sorted(new - {"report.md", "report.json"}) + ["report.json", "report.md"]:
        os.replace(stage / name, out / name)
    for name in set(old) - new:  # only the plain file names the previous report.json listed, its figures
        if "/" not in name and name.endswith(".png") and (out / name).is_file():
            (out / name).unlink()


def _write_report(runs, root, compare, out: Path, at: list[int], normalize: str, reps: int,
                  include_unfinished: bool, against: str | None) -> dict[str, Any]:  # fmt: skip
    """:func:`write_report`'s work, every file into ``out`` (a staging directory)."""
    cells = summarize(runs, at)
    figures = plot_curves(runs, out, reps=reps)
    title = comparison_title(runs, against)
    main, more = _aggregate_block(runs, normalize, reps, compare, title, out)
    figures += more
    wider = []  # a method with fewer tasks narrows the common set for every method: wider sets get their own
    for tasks in wider_task_sets(runs, normalize):
        block, more = _aggregate_block(runs, normalize, reps, compare, title, out, tasks)
        wider.append(block)
        figures += more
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
        "normalization": {"method": normalize, "tasks": main["tasks"], "per_task": main["refs"]},
        "aggregates": main["final"],
        "aggregates_mean_over_curve": main["mean_over_curve"],
        "iqm_over_steps": main["iqm_over_steps"],
        "aggregates_over_wider_task_sets": [
            {k: b[k] for k in ("tasks", "final", "mean_over_curve", "iqm_over_steps")} for b in wider
        ],
        "diagnostics": diag,
        "ablations": abl,
        "visit_density": density,
        "figures": [p.name for p in figures],
        "budget_note": budget_note(runs) or None,
    }
    atomic_write(out / "report.json", json.dumps(report, indent=2))
    md = [f"# NECSA report: {root}\n\n", f"{len(runs)} runs. Returns are evaluation returns (mean over episodes).\n\n"]
    if report["budget_note"]:
        md.append(report["budget_note"])
    md.append(markdown_table(cells, at))
    md.append(_aggregates_markdown(main, normalize))
    left_out = {e: r["skipped"] for e, r in main["refs"].items() if "skipped" in r}
    if left_out:
        md.append(
            f"\nLeft out of the aggregates over {', '.join(main['tasks']) or 'the common tasks'}: "
            + "; ".join(f"{e} ({why})" for e, why in left_out.items())
            + (": see the aggregates over more tasks below" if wider else "")
            + ".\n"
        )
    for block in wider:
        md.append(_aggregates_markdown(block, normalize))
        left = sorted({r.label for r in runs} - set(block["final_scores"]))
        if left:
            over = ", ".join(block["tasks"])
            md.append(f"\nLeft out of the aggregates over {over}: {', '.join(left)} (not every one of these tasks).\n")
    if diag:
        md.append(
            "\n## What NECSA did (episodes after learning starts, length-weighted, mean +- std over seeds)\n\n"
            "| task | method | " + " | ".join(DIAGNOSTICS.values()) + " |\n|---|---|" + "---|" * len(DIAGNOSTICS) + "\n"
        )
        for d in diag:
            md.append(f"| {d['env']} | {d['method']} | " + " | ".join(pm(d[k], 3) for k in DIAGNOSTICS) + " |\n")
    if density:
        md.append(
            "\n## Pattern visit density (patterns of the longest order at the end, mean over runs)\n\n"
            "| task | method | order | runs | patterns | visited once |\n|---|---|---|---|---|---|\n"
        )
        for d in density:
            md.append(
                f"| {d['env']} | {d['method']} | {d['order']} | {d['runs']} | {d['patterns']:.0f} "
                f"| {d['visited_once']:.0f} |\n"
            )
    md.append("\n" + "\n".join(f"![{p.stem}]({p.name})" for p in figures) + "\n")
    atomic_write(out / "report.md", "".join(md))
    return report
