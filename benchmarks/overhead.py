"""Wall-clock cost of NECSA on top of its backbone: NECSA-X / X, side by side.

    python benchmarks/overhead.py [--env Hopper-v5] [--algo td3] [--steps 20000] [--repeats 3]
        [--revisions episode sample] [--out benchmarks/results/overhead.json]
    python benchmarks/overhead.py --algo dqn --out benchmarks/results/overhead_dqn.json      # ALE/Breakout-v5
    python benchmarks/overhead.py --algo rainbow --out benchmarks/results/overhead_rainbow.json
    python benchmarks/overhead.py --algo drqv2 --out benchmarks/results/overhead_drqv2.json  # cartpole-balance
    python benchmarks/overhead.py --algo dqn --method eva --out benchmarks/results/overhead_eva.json  # EVA-DQN / DQN

``--repeats`` pairs of runs per revision mode (default 3), each pair in two processes at once (one
torch thread each, same seed, same steps, the backbone's default random start steps; ``--sequential``:
one after the other, each alone on the machine): X beside
NECSA-X, the process started first alternating from pair to pair. Each pair's ratio of wall times
(training plus one final evaluation episode) is kept; the median ratio and its range over the
pairs are reported, with the env steps (DrQ-v2: frames) per second and the episodes of both (the
policies differ, so do their episode lengths: a shorter-lived policy resets more often and pays
NECSA's per-episode work more often). One pair is not enough to tell 1.02 from 1.00 on a shared
machine: the same pair rerun on another day differed by 7%. The pixel backbones (dqn, rainbow,
drqv2) support episode revision only; drqv2 runs on ``--device cpu`` and its steps are frames
(default 6000: the 4000 seed frames, then 500 updates of batch 256).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from necsa.experiments.registry import BACKBONES, display_name
from necsa.io import atomic_write

DEFAULT_ENV = {"td3": "Hopper-v5", "ddpg": "Hopper-v5", "dqn": "ALE/Breakout-v5", "rainbow": "ALE/Breakout-v5",
               "drqv2": "dm_control/cartpole-balance-v0"}  # fmt: skip


def run_pair(env, algo, steps, seed, revision, tmp, necsa_first=False, sequential=False, method="necsa"):
    cmd = [sys.executable, "-m", "necsa.cli", "train", "--env", env, "--algo", algo, "--seed", str(seed),
           "--steps", str(steps), "--eval-every", str(steps), "--eval-episodes", "1", "--quiet",
           "--checkpoint-every", "0"]  # fmt: skip
    if algo == "drqv2":
        cmd += ["--device", "cpu"]
    runs = {
        "baseline": cmd + ["--no-necsa", "--out", str(tmp / f"base-{revision}" / "x")],
        "necsa": cmd
        + ["--method", method]
        + (["--revision", revision] if method == "necsa" else [])
        + ["--out", str(tmp / f"necsa-{revision}" / "x")],
    }
    order = ["necsa", "baseline"] if necsa_first else ["baseline", "necsa"]
    t0 = time.perf_counter()
    if sequential:  # one after the other, each alone on the machine
        for k in order:
            if subprocess.run(runs[k]).returncode != 0:
                raise SystemExit(f"{k} run failed")
    else:
        procs = {k: subprocess.Popen(runs[k]) for k in order}
        for k, p in procs.items():
            if p.wait() != 0:
                raise SystemExit(f"{k} run failed")
    out = {}
    for k in runs:
        prefix = "base" if k == "baseline" else "necsa"
        s = json.loads((tmp / f"{prefix}-{revision}" / "x" / "summary.json").read_text())
        out[k] = s["wall_seconds"]
        out[f"{k}_steps_per_second"] = steps / s["wall_seconds"]
        # episodes run: the two policies differ, so do their episode lengths (and the per-episode costs)
        with open(tmp / f"{prefix}-{revision}" / "x" / "episodes.csv") as f:
            out[f"{k}_episodes"] = sum(1 for _ in f) - 1
    out["ratio"] = out["necsa"] / out["baseline"]
    out["pair_wall_seconds"] = time.perf_counter() - t0
    out["necsa_started_first"] = necsa_first
    out["sequential"] = sequential
    for k in runs:  # the next pair writes new run directories at the same paths
        shutil.rmtree(tmp / f"{'base' if k == 'baseline' else 'necsa'}-{revision}", ignore_errors=True)
    return out


def repeated(env, algo, steps, seed, revision, tmp, repeats: int, sequential: bool = False, method="necsa") -> dict:
    """``repeats`` pairs, the first-started process alternating; the median ratio and its range."""
    pairs = [run_pair(env, algo, steps, seed, revision, tmp, necsa_first=i % 2 == 1, sequential=sequential,
                      method=method) for i in range(repeats)]  # fmt: skip
    ratios = sorted(p["ratio"] for p in pairs)
    return {
        "pairs": pairs,
        "ratio_median": statistics.median(ratios),
        "ratio_min": ratios[0],
        "ratio_max": ratios[-1],
        "necsa": statistics.median(p["necsa"] for p in pairs),
        "baseline": statistics.median(p["baseline"] for p in pairs),
        "necsa_steps_per_second": statistics.median(p["necsa_steps_per_second"] for p in pairs),
        "baseline_steps_per_second": statistics.median(p["baseline_steps_per_second"] for p in pairs),
        "necsa_episodes": statistics.median(p["necsa_episodes"] for p in pairs),
        "baseline_episodes": statistics.median(p["baseline_episodes"] for p in pairs),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", help="default: Hopper-v5 (td3, ddpg), ALE/Breakout-v5 (dqn, rainbow), cartpole-balance")
    ap.add_argument("--algo", default="td3", choices=sorted(DEFAULT_ENV))
    ap.add_argument("--steps", type=int, help="env steps (DrQ-v2: frames); default 20000, drqv2 6000")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="pairs per revision mode (the median ratio is reported)")
    ap.add_argument("--revisions", nargs="+", choices=["episode", "sample"], help="default: both (td3, ddpg), episode")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/overhead.json"))
    ap.add_argument("--method", default="necsa", help="the method timed against the plain backbone (default necsa; "
                    "eva on dqn); the result's 'necsa' fields are this method's")  # fmt: skip
    ap.add_argument("--sequential", action="store_true",
                    help="run each pair's two runs one after the other (each alone), not side by side")  # fmt: skip
    args = ap.parse_args()
    args.env = args.env or DEFAULT_ENV[args.algo]
    args.steps = args.steps or (6000 if args.algo == "drqv2" else 20_000)
    args.revisions = args.revisions or (["episode", "sample"] if args.algo in ("td3", "ddpg") else ["episode"])
    if args.algo not in ("td3", "ddpg") and "sample" in args.revisions:
        ap.error(f"--algo {args.algo} supports --revisions episode only")
    tmp = Path(tempfile.mkdtemp(prefix="necsa-overhead-"))
    try:
        result = {
            "date": time.strftime("%Y-%m-%d"),
            "machine": f"{platform.machine()}, python {platform.python_version()}",
            "env": args.env,
            "algo": args.algo,
            "steps": args.steps,
            "repeats": args.repeats,
            "sequential": args.sequential,
            "method": args.method,
            "unit": "frames" if args.algo == "drqv2" else "steps",
        }
        for mode in args.revisions:
            result[mode] = repeated(args.env, args.algo, args.steps, args.seed, mode, tmp, args.repeats,
                                    args.sequential, args.method)  # fmt: skip
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out, json.dumps(result, indent=2))
    name, unit = BACKBONES[args.algo].display, result["unit"]
    label = display_name(args.method, args.algo)
    for mode in args.revisions:
        r = result[mode]
        print(
            f"revision {mode}: {label} {r['necsa']:.1f} s ({r['necsa_steps_per_second']:.1f} {unit}/s), "
            f"{name} {r['baseline']:.1f} s ({r['baseline_steps_per_second']:.1f} {unit}/s) (medians); ratio median "
            f"{r['ratio_median']:.3f}, range {r['ratio_min']:.3f}-{r['ratio_max']:.3f} over {args.repeats} pairs; "
            f"episodes {r['necsa_episodes']:g} / {r['baseline_episodes']:g}"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
