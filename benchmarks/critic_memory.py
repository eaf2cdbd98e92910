"""Is NECSA's abstraction a worse memory than EMAC's, or is it used worse? (issue 39, part 2)

    python benchmarks/critic_memory.py --runs-only --seeds 0        # the screening's runs of one seed
    python benchmarks/critic_memory.py --report-only                # the screening's report
    python benchmarks/critic_memory.py --runs-only --td3 --order 3  # the TD3 stage, for the setting that passed

``--method necsa-critic`` (``src/necsa/experiments/methods/necsa_critic.py``) puts NECSA's pattern
memory into the critic's loss as EMAC puts its own. The screening, fixed before its runs:

- Hopper-v5 and Walker2d-v5, 100k steps, seeds 0-4, an evaluation of 10 episodes every 5000 steps
  (``benchmarks/episodic.py``'s protocol), order m = 1 and m = 3 on the DDPG base with EMAC's
  settings (``--set order=1,3``), into ``--out`` (default ``benchmarks/results/runs/critic_memory``);
- against the committed EMAC and DDPG-with-EMAC's-settings records (``runs/episodic``);
- a setting passes when P(X > DDPG with EMAC's settings) over the final return (the mean of the last
  three evaluations, both tasks) has its 95% CI above 0.5. A setting that passes also runs on TD3
  (``--td3 --order M``) against the committed TD3 records (``runs/variants``).

The report (``--report``, default ``benchmarks/results/critic_memory``) is ``necsa report --against
DDPG`` over these runs and the EMAC and DDPG records, plus ``screening.md``/``.json``: each setting's
P(X > DDPG) with its CI and whether it passes, and, per setting, the hit rate of the sampled
transitions and the mean ``|Q - Q_mem|`` over training (from each run's ``summary.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)

TASKS = ["Hopper-v5", "Walker2d-v5"]
EPISODIC = Path("benchmarks/results/runs/episodic")  # the committed EMAC and DDPG (EMAC's settings) records
VARIANTS = Path("benchmarks/results/runs/variants")  # the committed TD3 records (screening stage 2)
PROTOCOL = ["--steps", "100000", "--eval-every", "5000", "--eval-episodes", "10"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0-4")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="benchmarks/results/runs/critic_memory")
    p.add_argument("--report", default="benchmarks/results/critic_memory")
    p.add_argument("--td3", action="store_true", help="the TD3 stage (for the setting that passed the screening)")
    p.add_argument("--order", type=int, help="with --td3: the order m that passed")
    p.add_argument("--runs-only", action="store_true")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args()
    if args.td3 and args.order is None:
        p.error("--td3 runs the setting that passed the screening: give its --order")
    failed = 0
    if not args.report_only:
        from necsa.experiments.sweep import parse_seeds

        for seed in parse_seeds(args.seeds):  # seeds outer: every setting's seed 0 before any seed 1
            stage = ["--algo", "td3", "--order", str(args.order)] if args.td3 else ["--set", "order=1,3"]
            failed |= necsa("sweep", "--env", *TASKS, "--method", "necsa-critic", *stage, "--seeds", str(seed),
                            *PROTOCOL, "--workers", str(args.workers), "--quiet", "--out", args.out)  # fmt: skip
    if not args.runs_only:
        report = Path(args.report)
        baselines = [d for t in TASKS for d in sorted(EPISODIC.glob(f"{t}-*")) if _is_baseline(d)]
        if necsa("report", args.out, *map(str, baselines), "--out", str(report), "--against", "DDPG"):
            return 1
        write_screening(report)
        if args.td3 or any(Path(args.out).glob("*-necsa-critic-td3-*")):
            td3 = [d for t in TASKS for d in sorted(VARIANTS.glob(f"{t}-td3-[0-9]"))]
            runs = [str(d) for d in Path(args.out).glob("*-necsa-critic-td3-*")]
            failed |= necsa("report", *runs, *map(str, td3), "--out", str(report / "td3"), "--against", "TD3")
    return 1 if failed else 0


def _is_baseline(run: Path) -> bool:
    """EMAC with its authors' settings, and DDPG with EMAC's (no other arm of runs/episodic)."""
    cfg = json.loads((run / "config.json").read_text())
    if cfg["method"] == "emac":
        return cfg.get("learning_starts") == 3000 and not cfg.get("timeout_terminal")
    return cfg["method"] == "none" and cfg["algo"] == "ddpg"


def write_screening(report: Path) -> None:
    import numpy as np

    from necsa.experiments.report.runs import by_method, load_runs

    rep = json.loads((report / "report.json").read_text())
    poi = rep.get("aggregates_over_wider_task_sets", [])
    both = next((a for a in poi if sorted(a["tasks"]) == TASKS), None)
    final = (both or {}).get("final", rep["aggregates"]).get("probability_of_improvement", {})
    curve = (both or {}).get("mean_over_curve", rep["aggregates_mean_over_curve"]).get("probability_of_improvement", {})
    runs = load_runs([str(Path(r)) for r in rep_runs(rep)])
    out: dict = {"rule": "P(X > DDPG) over the final return, both tasks: CI above 0.5", "settings": {}}
    for (env, label), group in sorted(by_method(runs).items()):
        if not label.startswith("NECSA-critic"):
            continue
        hit, gap = [], []
        for r in group:
            s = json.loads((r.path / "summary.json").read_text()).get("critic_memory", {})
            hit += s.get("hit_rate", [])
            gap += [g for g in s.get("abs_q_gap", []) if g is not None]
        row = out["settings"].setdefault(label, {"tasks": {}})
        row["tasks"][env] = {"seeds": len(group), "hit_rate": float(np.mean(hit)) if hit else None,
                             "abs_q_gap": float(np.mean(gap)) if gap else None}  # fmt: skip
    for label, row in out["settings"].items():
        key = f"{label} > DDPG"
        row["final"], row["mean_over_curve"] = final.get(key), curve.get(key)
        ci = (row["final"] or {}).get("ci")
        row["passes"] = bool(ci and ci[0] > 0.5)
    (report / "screening.json").write_text(json.dumps(out, indent=1) + "\n")
    md = [f"Screening rule: {out['rule']}.", "",
          "| setting | P(X > DDPG), final [CI] | over the curve [CI] | passes "
          "| task: seeds, hit rate, mean abs(Q - Q_mem) |",
          "|---|---|---|---|---|"]  # fmt: skip
    for label, row in out["settings"].items():
        cells = [_p(row["final"]), _p(row["mean_over_curve"]), "yes" if row["passes"] else "no"]
        tasks = "; ".join(f"{env}: {t['seeds']}, {_f(t['hit_rate'])}, {_f(t['abs_q_gap'], 1)}"
                          for env, t in row["tasks"].items())  # fmt: skip
        md.append(f"| {label} | " + " | ".join(cells) + f" | {tasks} |")
    (report / "screening.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def rep_runs(rep: dict) -> list[str]:
    """Every run directory ``necsa report`` read (its table's rows)."""
    return sorted({d for row in rep["table"] for d in row["runs"]})


def _p(v: dict | None) -> str:
    if not v:
        return "-"
    ci = v.get("ci")
    return f"{v['p']:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def _f(x, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


if __name__ == "__main__":
    sys.exit(main())
