"""Does NECSA beat TD3? NECSA-TD3 and TD3 on the same seeds, through `necsa sweep`, then `necsa report`.

    python benchmarks/sample_efficiency.py [--envs Hopper-v5 Walker2d-v5] [--steps 100000] [--seeds 0-4]
        [--out runs/sample_efficiency] [--report benchmarks/results/sample_efficiency] [--no-ablations]

The main sweep is NECSA-TD3 and TD3 on every task and seed (evaluation every 5000 steps, 10
episodes). The ablations run on the first task: NECSA-TD3 with ``--revision sample`` and with order
m = 1 (the main runs are ``episode`` revision and m = 3). All runs are ordinary run directories in
``--out``: running the script again skips finished runs and resumes interrupted ones, so it can be
spread over several sessions. On a 2-core machine (``--workers 2``, one torch thread a run) 100k
steps take about 13 minutes a run, so the default (2 tasks x 2 methods x 5 seeds + 10 ablation runs)
is about 4 hours.

The report (``report.md``, ``report.json``, PNGs) goes to ``--report``; the learning curves are
also copied to ``docs/`` for BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["Hopper-v5", "Walker2d-v5"])
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seeds", default="0-4")
    p.add_argument("--eval-every", type=int, default=5000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="runs/sample_efficiency")
    p.add_argument("--report", default="benchmarks/results/sample_efficiency")
    p.add_argument("--docs", default="docs", help="where the learning-curve PNGs are copied")
    p.add_argument("--no-ablations", action="store_true")
    p.add_argument("--report-only", action="store_true", help="report on the runs finished so far")
    args = p.parse_args()

    common = ["--steps", str(args.steps), "--eval-every", str(args.eval_every), "--seeds", args.seeds]
    common += ["--out", args.out, "--workers", str(args.workers)]
    failed = 0
    if not args.report_only:
        failed |= necsa("sweep", "--env", *args.envs, "--algo", "td3", "--necsa", "on", "off", *common)
        if not args.no_ablations:
            for setting in ("revision=sample", "order=1"):
                failed |= necsa("sweep", "--env", args.envs[0], "--necsa", "on", "--set", setting, *common)
    budgets = sorted({args.steps // 2, args.steps})
    at = ",".join(f"{b // 1000}k" if b % 1000 == 0 else str(b) for b in budgets)
    failed |= necsa("report", args.out, "--out", args.report, "--at", at)
    docs = Path(args.docs)
    docs.mkdir(parents=True, exist_ok=True)
    for png in Path(args.report).glob("curves_*.png"):
        shutil.copy(png, docs / f"sample_efficiency_{png.name}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
