"""Screening NECSA's settings against TD3 (issue 10; SPEC sections 8 and 10), through `necsa sweep` and `necsa report`.

    python benchmarks/variants.py --stage 0                  # fidelity: the authors' score range against TD3
    python benchmarks/variants.py --stage 0 --rerun-seen     # ... and the range seen again, in this harness
    python benchmarks/variants.py --stage 1 --base authors   # one SPEC 10 setting at a time on the better stage-0 arm
    python benchmarks/variants.py --stage 2 --base authors --combine baseline=behaviour form=potential
    python benchmarks/variants.py --stage 2 --base authors   # no setting helped: seeds 3-4 for TD3, stage-0 NECSA
    python benchmarks/variants.py --report-only              # report on what has finished

Every stage runs Hopper-v5 and Walker2d-v5 for 100k steps (evaluation every 5000 steps over 10
episodes), TD3 with the authors' presets and episode revision, seeds 0-2 (stage 2 adds seeds 3 and
4 for TD3, the stage-0 NECSA and the combination). TD3 and every NECSA setting share seeds and the
10k-step random warm-up. All runs are ordinary run directories under ``--out`` (default
``benchmarks/results/runs/variants``, where their records are committed: config.json, eval.csv,
episodes.csv, summary.json); running a stage again skips finished runs and resumes the rest from
their checkpoints, so the screening can span several sessions. 100k steps take 12-17 minutes a run
on one core; two run side by side on a 2-core machine (``--workers 2``).

Stage 0: NECSA-TD3 with the ``authors`` presets (score range starting at [0, 1000]) against TD3.
Its ``score_range=seen`` arm is the project's earlier sample-efficiency runs (BENCHMARKS.md); with
``--rerun-seen`` it is run again here (``--set score_range=seen``) so that its records are committed too.
Stage 1: each of ``baseline=behaviour``, ``baseline=episode``, ``form=potential``, ``backoff=on``,
``prior=1`` and ``projection_dim=8`` alone on top of the ``--base`` arm (``prior=1``: one pseudo-visit
at the mean return, so a pattern seen once, as most are, scores halfway between its episode's
return and the mean; BENCHMARKS.md says why this value).
Stage 2: the settings of ``--combine`` together on top of ``--base``, then seeds 3-4 for TD3, the
stage-0 NECSA and the combination (without ``--combine``, when no stage-1 setting helped: seeds
3-4 for TD3 and the stage-0 NECSA only).
The report (``report.md``, ``report.json``, PNGs) goes to ``--report``.
"""

from __future__ import annotations

import argparse
import sys

from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)

TASKS = ["Hopper-v5", "Walker2d-v5"]
STAGE1 = ["baseline=behaviour", "baseline=episode", "form=potential", "backoff=on", "prior=1", "projection_dim=8"]
BASES = {"authors": [], "seen": ["--set", "score_range=seen"]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stage", type=int, choices=[0, 1, 2])
    p.add_argument("--base", choices=sorted(BASES), default="authors", help="the stage-0 arm stages 1-2 build on")
    p.add_argument(
        "--combine",
        nargs="+",
        default=[],
        metavar="NAME=VALUE",
        help="stage 2: the stage-1 settings that helped, combined (none: leave it out)",
    )
    p.add_argument("--settings", nargs="+", default=STAGE1, metavar="NAME=VALUE", help="stage 1: the settings")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seeds", default="0-2")
    p.add_argument("--eval-every", type=int, default=5000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="benchmarks/results/runs/variants")
    p.add_argument("--report", default="benchmarks/results/variants")
    p.add_argument("--rerun-seen", action="store_true", help="stage 0: also run --set score_range=seen")
    p.add_argument("--report-only", action="store_true", help="report on the runs finished so far")
    args = p.parse_args()
    if args.stage is None and not args.report_only:
        p.error("give --stage 0, 1 or 2, or --report-only")

    common = ["--env", *TASKS, "--algo", "td3", "--steps", str(args.steps), "--eval-every", str(args.eval_every)]
    common += ["--out", args.out, "--workers", str(args.workers)]
    base = BASES[args.base]
    failed = 0
    if args.stage == 0:
        failed |= necsa("sweep", *common, "--necsa", "on", "off", "--seeds", args.seeds)
        if args.rerun_seen:
            failed |= necsa("sweep", *common, "--necsa", "on", "--seeds", args.seeds, *BASES["seen"])
    elif args.stage == 1:
        for setting in args.settings:
            failed |= necsa("sweep", *common, "--necsa", "on", "--seeds", args.seeds, *base, "--set", setting)
    elif args.stage == 2:
        more = "3-4"  # five seeds for TD3, the stage-0 NECSA and the combination
        combined = [a for s in args.combine for a in ("--set", s)]
        if combined:
            failed |= necsa("sweep", *common, "--necsa", "on", "--seeds", args.seeds, *base, *combined)
        else:
            print("stage 2 without --combine: no setting helped, so only TD3 and the stage-0 NECSA get seeds 3-4")
        failed |= necsa("sweep", *common, "--necsa", "on", "off", "--seeds", more, *base)
        if combined:
            failed |= necsa("sweep", *common, "--necsa", "on", "--seeds", more, *base, *combined)
    budgets = sorted({args.steps // 2, args.steps})
    at = ",".join(f"{b // 1000}k" if b % 1000 == 0 else str(b) for b in budgets)
    failed |= necsa("report", args.out, "--out", args.report, "--at", at)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
