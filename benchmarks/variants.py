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
The report (``report.md``, ``report.json``, PNGs) goes to ``--report``, with ``stage2_rule.md``:
the pre-registered rule (BENCHMARKS.md) applied to the finished stage-1 settings, and the
``--combine`` it gives.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)

TASKS = ["Hopper-v5", "Walker2d-v5"]
STAGE1 = ["baseline=behaviour", "baseline=episode", "form=potential", "backoff=on", "prior=1", "projection_dim=8"]
BASES = {"authors": [], "seen": ["--set", "score_range=seen"]}
STAGE0 = "NECSA-TD3"  # the report's label of the stage-0 NECSA (no --set)
STAGE1_SEEDS = (0, 1, 2)  # the rule compares on these, also once stage 2 gives some arms seeds 3-4
EXCLUSIVE = ("baseline",)  # settings whose values cannot be crossed: the better one goes in


def _key(setting: str) -> tuple[str, str]:
    """``"prior=1"`` and the report's ``"prior=1.0"`` name the same setting."""
    name, _, value = setting.partition("=")
    try:
        value = repr(float(value))
    except ValueError:
        pass
    return name.strip(), value.strip()


def stage1_table(runs: list, seeds: tuple[int, ...] = STAGE1_SEEDS) -> list[dict]:
    """Per task and method (the report's labels) the mean over the curve of the runs of ``seeds``,
    as in ``necsa report``'s table (``report.json``), which holds every seed."""
    from necsa.experiments.report.runs import by_method
    from necsa.experiments.report.statistics import stat

    return [
        {"env": env, "method": method, "auc": stat([float(r.returns.mean()) for r in group if r.seed in seeds])}
        for (env, method), group in by_method(runs).items()
    ]


def stage2_rule(report: dict, settings: list[str] = STAGE1) -> tuple[list[dict], list[str]]:
    """Apply the rule fixed in BENCHMARKS.md before stage 1 finished.

    ``report``: ``table`` as :func:`stage1_table` gives it (seeds 0-2) and
    ``aggregates_mean_over_curve`` from ``necsa report``'s json.

    A setting *helped* when its mean over the curve is above the stage-0 NECSA's on both tasks, or
    above it on one task by more than the stage-0 arm's std over seeds while within that std on the
    other. Of settings that cannot be crossed (the values of ``baseline``), the one with the higher
    aggregate IQM of the mean over the curve goes in. Returns one row per setting (``helped`` is
    None while the setting has not finished on every task) and the settings to ``--combine``.
    """
    auc = {(r["env"], r["method"]): r["auc"] for r in report["table"]}
    stage0 = {env: a for (env, method), a in auc.items() if method == STAGE0}
    labels = {}
    for _, method in auc:
        if method.startswith(STAGE0 + " (") and method.endswith(")"):
            labels[_key(method[len(STAGE0) + 2 : -1])] = method
    iqm = report.get("aggregates_mean_over_curve", {})
    rows = []
    for setting in settings:
        label = labels.get(_key(setting))
        per_task = {}
        for env, a0 in sorted(stage0.items()):
            a = auc.get((env, label)) if label else None
            if a is None or a["n"] < a0["n"]:  # the setting lacks seeds the stage-0 arm has
                per_task = None
                break
            diff = a["mean"] - a0["mean"]
            per_task[env] = {"mean": a["mean"], "stage0": a0["mean"], "std0": a0["std"], "diff": diff}
        helped = None
        if per_task:
            diffs = list(per_task.values())
            above = all(d["diff"] > 0 for d in diffs)
            clear = [d["diff"] > d["std0"] for d in diffs]
            within = [abs(d["diff"]) <= d["std0"] for d in diffs]
            one_clear = any(c and all(w for j, w in enumerate(within) if j != i) for i, c in enumerate(clear))
            helped = above or one_clear
        agg = iqm.get(label, {}).get("iqm") if label else None
        rows.append({"setting": setting, "label": label, "per_task": per_task, "helped": helped, "iqm_curve": agg})
    combine = []
    for row in rows:
        if not row["helped"]:
            continue
        name = _key(row["setting"])[0]
        if name in EXCLUSIVE:
            rivals = [r for r in rows if r["helped"] and _key(r["setting"])[0] == name]
            best = max(rivals, key=lambda r: r["iqm_curve"] if r["iqm_curve"] is not None else float("-inf"))
            if best is not row:
                continue
        combine.append(row["setting"])
    return rows, combine


def _rule_markdown(rows: list[dict], combine: list[str]) -> str:
    lines = [
        "# Stage 2: which stage-1 settings helped (the rule fixed in BENCHMARKS.md)",
        "",
        "Mean over the curve, the setting against the stage-0 NECSA (mean +- std over seeds).",
        "",
        "| setting | per task: setting / stage 0 +- std | helped |",
        "|---|---|---|",
    ]
    for r in rows:
        if r["per_task"] is None:
            lines.append(f"| `{r['setting']}` | not finished on every task | |")
            continue
        cells = "; ".join(
            f"{env} {d['mean']:.1f} / {d['stage0']:.1f} +- {d['std0']:.1f}" for env, d in r["per_task"].items()
        )
        lines.append(f"| `{r['setting']}` | {cells} | {'yes' if r['helped'] else 'no'} |")
    waiting = [r["setting"] for r in rows if r["helped"] is None]
    lines += ["", "Stage 2: `python benchmarks/variants.py --stage 2 --base authors"]
    lines[-1] += (" --combine " + " ".join(combine) + "`") if combine else "` (no setting helped)"
    if waiting:
        lines.append(f"(provisional: {', '.join(waiting)} not finished)")
    return "\n".join(lines) + "\n"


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
    report = Path(args.report) / "report.json"
    if report.is_file():
        from necsa.experiments.report.runs import load_runs

        iqm = json.loads(report.read_text()).get("aggregates_mean_over_curve", {})
        table = stage1_table(load_runs(args.out))
        text = _rule_markdown(*stage2_rule({"table": table, "aggregates_mean_over_curve": iqm}))
        (Path(args.report) / "stage2_rule.md").write_text(text)
        print(text, end="")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
