"""Does NECSA's published gain appear at a longer budget? Walker2d-v5 at 400k steps (issue 39, part 1).

    python benchmarks/long_budget.py --runs-only --seeds 0      # one seed of TD3 and NECSA-TD3, side by side
    python benchmarks/long_budget.py --runs-only --arms emac --seeds 0-2
    python benchmarks/long_budget.py --report-only              # the report from the committed records

Arms, each an ordinary ``necsa sweep`` into ``--out`` (default ``benchmarks/results/runs/walker400k``,
whose records are committed), Walker2d-v5, 400k steps, an evaluation of 10 deterministic episodes
every 10k steps, the benchmark's other protocol unchanged (``benchmarks/episodic.py``):

- ``pair``: TD3 and NECSA-TD3 (the authors' preset), one seed at a time, one run per core
  (``--method none necsa``; seeds 0-4);
- ``emac``: EMAC as its authors' code runs it (``--method emac``; seeds 0-2).

A run is 75-85 min here with both cores busy; a run that cannot finish in the session that starts it
is lost (its checkpoints do not outlive the machine), so start each pair early enough.

The verdict, fixed before the runs: P(NECSA-TD3 > TD3) with its CI, over the final return (the mean
of the last three evaluations) and over the curve (the mean over every evaluation); no other seeds
or steps are added to change it.

The report (``--report``, default ``benchmarks/results/walker400k``) is ``necsa report`` over the runs
(``--at 100k,200k,300k,400k --against TD3``: means at each budget, the max of the seed-averaged
curve, the mean over the curve, rliable IQM with CIs of the normalised scores, P(X > TD3), learning
curves with bands) plus ``long_budget.md``/``.json``: the verdict's two probabilities, each method's
mean +- std at the four budgets, and what NECSA's memory did per fifth of the learning steps (hit
rate, mean delta per step, mean |delta| / mean |reward|, the episodes' raw return): does its signal
change as the policy gets good?
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)

ENV = "Walker2d-v5"
ARMS = {"pair": ["--method", "none", "necsa"], "emac": ["--method", "emac"]}
BUDGETS = (100_000, 200_000, 300_000, 400_000)
FIFTHS = 5


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    p.add_argument("--seeds", default="0-4", help="e.g. 0, 0-4, 0,2 (emac: 0-2 in the issue)")
    p.add_argument("--steps", type=int, default=400_000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="benchmarks/results/runs/walker400k")
    p.add_argument("--report", default="benchmarks/results/walker400k")
    p.add_argument("--runs-only", action="store_true")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args()
    failed = 0
    if not args.report_only:
        from necsa.experiments.sweep import parse_seeds

        protocol = ["--steps", str(args.steps), "--eval-every", "10000", "--eval-episodes", "10",
                    "--workers", str(args.workers), "--quiet"]  # fmt: skip
        for seed in parse_seeds(args.seeds):
            for arm in args.arms:
                failed |= necsa("sweep", "--env", ENV, *ARMS[arm], "--seeds", str(seed), *protocol, "--out", args.out)
    if not args.runs_only:
        budgets = ",".join(f"{b // 1000}k" for b in BUDGETS)
        if necsa("report", args.out, "--out", args.report, "--at", budgets, "--against", "TD3"):
            return 1
        write_summary(Path(args.out), Path(args.report))
    return 1 if failed else 0


def per_fifth(run: Path) -> list[dict]:
    """What NECSA did in each fifth of a run's learning steps (after its random start steps)."""
    from necsa.experiments.report.runs import episode_diagnostics

    cfg = json.loads((run / "config.json").read_text())
    with open(run / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    starts, steps = int(cfg["learning_starts"]), int(cfg["steps"])
    edges = [starts + (steps - starts) * k // FIFTHS for k in range(FIFTHS + 1)]
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        part = [r for r in rows if lo < int(r["step"]) <= hi]
        d = episode_diagnostics(part)
        n = sum(int(r["length"]) for r in part)
        raw = sum(float(r["raw_return"]) for r in part) / len(part) if part else float("nan")
        keys = ("hit_rate", "mean_delta", "abs_delta_to_reward")
        out.append({"steps": [lo, hi], "episodes": len(part), "env_steps": n, "raw_return": raw,
                    **{k: d.get(k, float("nan")) for k in keys}})  # fmt: skip
    return out


def write_summary(out: Path, report: Path) -> None:
    import numpy as np

    from necsa.experiments.report.runs import by_method, load_runs

    rep = json.loads((report / "report.json").read_text())
    runs = load_runs([out])
    groups = {m: sorted(g, key=lambda r: r.seed) for (e, m), g in by_method(runs).items() if e == ENV}
    summary: dict = {"env": ENV, "methods": {}, "verdict": {}, "necsa_per_fifth": {}}
    for method, g in groups.items():
        row = {"seeds": [r.seed for r in g]}
        for b in BUDGETS:
            v = np.array([r.at(b) for r in g])
            ok = v[np.isfinite(v)]  # a run that stopped short of b has no value there
            row[f"{b // 1000}k"] = {"mean": float(ok.mean()) if len(ok) else None,
                                    "std": float(ok.std(ddof=1)) if len(ok) > 1 else None,
                                    "per_seed": [None if not np.isfinite(x) else float(x) for x in v]}  # fmt: skip
        t = next((t for t in rep["table"] if t["env"] == ENV and t["method"] == method), None)
        if t is not None:  # necsa report's max of the seed-averaged curve (the paper's rule), mean over it
            row["max_of_mean_curve"] = {"mean": t["max"]["mean"], "step": t["max"]["step"]}
            row["mean_over_curve"] = {"mean": t["auc"]["mean"], "std": t["auc"]["std"] if t["auc"]["n"] > 1 else None}
        summary["methods"][method] = row
    poi = {"final": rep["aggregates"].get("probability_of_improvement", {}),
           "mean_over_curve": rep["aggregates_mean_over_curve"].get("probability_of_improvement", {})}  # fmt: skip
    summary["verdict"] = poi
    for method, g in groups.items():
        if method.startswith("NECSA"):
            fifths = [per_fifth(r.path) for r in g]
            summary["necsa_per_fifth"][method] = [
                {"steps": fifths[0][k]["steps"], "seeds": len(fifths),
                 **{key: float(np.mean([f[k][key] for f in fifths]))
                    for key in ("episodes", "raw_return", "hit_rate", "mean_delta", "abs_delta_to_reward")}}
                for k in range(FIFTHS)
            ]  # fmt: skip
    report.mkdir(parents=True, exist_ok=True)
    (report / "long_budget.json").write_text(json.dumps(summary, indent=1) + "\n")
    md = [f"{ENV}, evaluation return (10 episodes) at each budget, mean +- std over seeds (ddof 1):", "",
          "| method | seeds | " + " | ".join(f"{b // 1000}k" for b in BUDGETS) + " | max of the mean curve (step) "
          "| mean over the curve |",
          "|---|---|" + "---|" * len(BUDGETS) + "---|---|"]  # fmt: skip
    for method, row in summary["methods"].items():
        cells = [_pm(row[f"{b // 1000}k"]) for b in BUDGETS]
        if "max_of_mean_curve" in row:
            m, c = row["max_of_mean_curve"], row["mean_over_curve"]
            cells += [f"{m['mean']:.0f} ({m['step'] // 1000}k)", _pm(c)]
        else:
            cells += ["", ""]
        md.append(f"| {method} | {len(row['seeds'])} | " + " | ".join(cells) + " |")
    md += ["", "The verdict (fixed before the runs): P(X > TD3) with its 95% CI,"]
    for kind, title in (("final", "final return (last 3 evaluations)"), ("mean_over_curve", "mean over the curve")):
        for pair, v in poi[kind].items():
            ci = v.get("ci") if v.get("runs_per_task", 2) > 1 else None  # one run per task: no interval
            none = f" ({v.get('runs_per_task')} run per task: no interval; the verdict waits for seeds 0-4)"
            md.append(f"- {title}: {pair}: {_fmt(v['p'])}" + (f" [{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci else none))
    for method, rows in summary["necsa_per_fifth"].items():
        md += ["", f"{method}: what the memory did per fifth of the learning steps (mean over {rows[0]['seeds']} "
               "seeds; episodes weighted by length)", "",
               "| steps | episodes | raw return | hit rate | mean delta / step | mean abs(delta) / mean abs(reward) |",
               "|---|---|---|---|---|---|"]  # fmt: skip
        for r in rows:
            md.append(f"| {r['steps'][0] // 1000}k-{r['steps'][1] // 1000}k | {r['episodes']:.0f} "
                      f"| {r['raw_return']:.0f} | {r['hit_rate']:.3f} | {r['mean_delta']:.4f} "
                      f"| {r['abs_delta_to_reward']:.4f} |")  # fmt: skip
    (report / "long_budget.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def _pm(c: dict) -> str:
    if c["mean"] is None:
        return "-"
    return f"{c['mean']:.0f}" + (f" +- {c['std']:.0f}" if c["std"] is not None else "")


def _fmt(x) -> str:
    return f"{x:.3f}" if isinstance(x, int | float) else str(x)


if __name__ == "__main__":
    sys.exit(main())
