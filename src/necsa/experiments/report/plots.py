"""The figures of ``necsa report`` (matplotlib, Agg): learning curves, aggregates, ablations, visit density."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from necsa.experiments.report.runs import Run, by_method, file_name, fmt_value
from necsa.experiments.report.statistics import bootstrap_band, common_curves, global_seed
from necsa.io import atomic_write

__all__ = ["plot_curves", "plot_iqm_over_steps", "plot_aggregates", "plot_ablations", "plot_density"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    """A figure as PNG through the package's one writer (atomic, refuses non-files)."""
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100))


def _bands(lines: list[tuple[str, Any, Any, Any, Any]], unit: str, ylabel: str, title: str, path: Path) -> Path:
    """One PNG of labelled curves, each ``(label, x, y, lo, hi)`` with its band; beyond four labels the
    figure is wider and the legend sits beside the axes (inside, many labels hide the curves)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4) if len(lines) <= 4 else (10, 4))
    for label, x, y, lo, hi in lines:
        (line,) = ax.plot(x, y, label=label)
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel("environment frames" if unit == "frame" else "environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if len(lines) <= 4:
        ax.legend(fontsize=8)
    else:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def plot_curves(runs: list[Run], out: Path, reps: int = 2000) -> list[Path]:
    """One PNG per task: the seed-mean curve of each method with a 95% bootstrap band over seeds."""
    by_env: dict[str, dict[str, list[Run]]] = defaultdict(dict)
    for (env, method), group in by_method(runs).items():
        by_env[env][method] = group
    paths = []
    for env, methods in by_env.items():
        lines = []
        for method, group in methods.items():
            steps, curves = common_curves(group)
            lines.append((f"{method} (n={len(group)})", steps, curves.mean(axis=0), *bootstrap_band(curves, reps)))
        units = {r.unit for group in methods.values() for r in group}
        title = f"{env}\nmean over seeds, 95% bootstrap CI"
        path = out / f"curves_{file_name(env)}.png"
        paths.append(_bands(lines, "frame" if units == {"frame"} else "step", "evaluation return", title, path))
    return paths


def plot_iqm_over_steps(
    over_steps: dict[str, dict[str, list]], tasks: list[str], out: Path, name: str, unit: str = "step"
) -> list[Path]:
    """rliable's sample-efficiency curve in ``{name}.png``: per method the IQM of the normalised return at
    each evaluation, over runs and ``tasks``, with its 95% stratified-bootstrap band."""
    lines = [(f"{m} (n={c['runs_per_task']})", c["steps"], c["iqm"], c["lo"], c["hi"]) for m, c in over_steps.items()]
    shown = ", ".join(tasks) if len(tasks) <= 3 else f"{len(tasks)} tasks"
    title = f"IQM over runs and tasks ({shown})\n95% stratified-bootstrap CI"
    return [_bands(lines, unit, "IQM of the normalised return", title, out / f"{name}.png")]


def plot_aggregates(
    scores: dict[str, np.ndarray],
    agg: dict,
    out: Path,
    compare: dict[str, str],
    compare_title: str,
    reps: int = 2000,
    what: str = "final return",
    name: str = "aggregates",
    profile: bool = True,
) -> list[Path]:
    """Interval estimates of IQM, mean and the probabilities of improvement in ``{name}.png``; with ``profile`` the
    performance profile with its bands in ``performance_profile.png``.

    ``compare`` is what :func:`~necsa.experiments.report.statistics.aggregates` was given: which method
    each probability compares with which, and ``compare_title`` heads that panel. ``what`` names the
    normalised score in the titles (the final return, the mean over the curve).
    """
    from rliable import library as rly
    from rliable import plot_utils

    plt = _plt()
    methods = sorted(scores)
    pairs = agg.get("probability_of_improvement", {})
    panels = ["iqm", "mean"] + (["p"] if pairs else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 0.6 * len(methods) + 1.8))
    cmap = plt.get_cmap("tab10")
    for ax, panel in zip(axes, panels, strict=True):
        for i, m in enumerate(methods):
            if panel == "p":
                v = pairs.get(f"{m} > {compare.get(m)}")
                if v is None:
                    continue
                (lo, hi), point = v["ci"], v["p"]
            else:
                (lo, hi), point = agg[m][f"{panel}_ci"], agg[m][panel]
            ax.plot([lo, hi], [i, i], linewidth=6, alpha=0.6, color=cmap(i % 10))  # one colour per method
            ax.plot([point], [i], "k|", markersize=14)
        ax.set_yticks(range(len(methods)), methods if panel == "iqm" else [""] * len(methods))
        if panel == "p":
            ax.axvline(0.5, color="grey", linestyle="--", linewidth=1)
            ax.set_xlim(0.0, 1.0)
            ax.set_title(f"{compare_title}\n(95% CI)", fontsize=10)
        else:
            ax.set_title(f"{panel.upper()} of the normalised\n{what} (95% CI)", fontsize=10)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    p1 = out / f"{name}.png"
    _save(fig, p1)
    plt.close(fig)
    if not profile:
        return [p1]

    top = max(1.0, max(float(s.max()) for s in scores.values()))
    taus = np.linspace(min(0.0, min(float(s.min()) for s in scores.values())), top * 1.05, 81)
    with global_seed(0):  # (rliable's bootstrap draws from numpy's global generator)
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
    _save(fig, p2)
    plt.close(fig)
    return [p1, p2]


def plot_ablations(abl: list[dict[str, Any]], runs: list[Run], out: Path) -> list[Path]:
    plt = _plt()
    paths = []
    for a in abl:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        xs = [fmt_value(p["value"]) for p in a["points"]]
        for name, offset in (("final", -0.1), ("auc", 0.1)):
            ys = [p[name]["mean"] for p in a["points"]]
            es = [p[name]["std"] for p in a["points"]]
            ax.errorbar(np.arange(len(xs)) + offset, ys, yerr=es, fmt="o", capsize=4, label=name)
        base = [r.final() for r in runs if r.env == a["env"] and r.config["method"] == "none"]
        if base:
            ax.axhline(float(np.mean(base)), color="grey", linestyle="--", label="baseline final")
        ax.set_xticks(range(len(xs)), xs)
        ax.set_xlabel(a["setting"])
        ax.set_ylabel("evaluation return (mean +- std over seeds)")
        ax.set_title(f"{a['env']}: NECSA against {a['setting']}")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"ablation_{file_name(a['env'])}_{a['setting']}.png"
        _save(fig, path)
        plt.close(fig)
        paths.append(path)
    return paths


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
            ax.bar(x, h, width=width, label=f"{d['method']}, order {d['order']} ({d['patterns']:.0f} patterns)")
        n = len(rows[0]["histogram"])
        ax.set_xticks(range(1, n + 1), [str(i) for i in range(1, n)] + [f">={n}"])
        ax.set_yscale("log")
        ax.set_xlabel("visits of a pattern")
        ax.set_ylabel("patterns (mean over seeds)")
        ax.set_title(f"{env}: pattern visit density")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"density_{file_name(env)}.png"
        _save(fig, path)
        plt.close(fig)
        paths.append(path)
    return paths
