"""Wall-clock cost of NECSA on top of its backbone: NECSA-X / X, side by side.

    python benchmarks/overhead.py [--env Hopper-v5] [--algo td3] [--steps 20000]
        [--revisions episode sample] [--out benchmarks/results/overhead.json]
    python benchmarks/overhead.py --env ALE/Breakout-v5 --algo dqn --steps 20000 --revisions episode \\
        --out benchmarks/results/overhead_dqn.json

One pair of runs per revision mode, each pair in two processes at once (one torch thread each, same
seed, same steps, the backbone's default random start steps): X beside NECSA-X. The ratio of each
pair's wall times (training plus one final evaluation episode) is reported, with the env steps
per second of both; the X runs of different pairs show the noise. Atari backbones (dqn, rainbow)
support episode revision only.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_pair(env, algo, steps, seed, revision, tmp):
    cmd = [sys.executable, "-m", "necsa.cli", "train", "--env", env, "--algo", algo, "--seed", str(seed),
           "--steps", str(steps), "--eval-every", str(steps), "--eval-episodes", "1", "--quiet",
           "--checkpoint-every", "0"]  # fmt: skip
    runs = {
        "baseline": cmd + ["--no-necsa", "--out", str(tmp / f"base-{revision}")],
        "necsa": cmd + ["--revision", revision, "--out", str(tmp / f"necsa-{revision}")],
    }
    procs = {k: subprocess.Popen(c) for k, c in runs.items()}
    t0 = time.perf_counter()
    for k, p in procs.items():
        if p.wait() != 0:
            raise SystemExit(f"{k} run failed")
    out = {}
    for k in runs:
        prefix = "base" if k == "baseline" else "necsa"
        s = json.loads((tmp / f"{prefix}-{revision}" / "summary.json").read_text())
        out[k] = s["wall_seconds"]
        out[f"{k}_steps_per_second"] = steps / s["wall_seconds"]
    out["ratio"] = out["necsa"] / out["baseline"]
    out["pair_wall_seconds"] = time.perf_counter() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--algo", default="td3")
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--revisions", nargs="+", default=["episode", "sample"], choices=["episode", "sample"])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/overhead.json"))
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="necsa-overhead-"))
    try:
        result = {
            "date": time.strftime("%Y-%m-%d"),
            "machine": f"{platform.machine()}, python {platform.python_version()}",
            "env": args.env,
            "algo": args.algo,
            "steps": args.steps,
        }
        for mode in args.revisions:
            result[mode] = run_pair(args.env, args.algo, args.steps, args.seed, mode, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    name = args.algo.upper()
    for mode in args.revisions:
        r = result[mode]
        print(
            f"revision {mode}: NECSA-{name} {r['necsa']:.1f} s ({r['necsa_steps_per_second']:.1f} steps/s), "
            f"{name} {r['baseline']:.1f} s ({r['baseline_steps_per_second']:.1f} steps/s), ratio {r['ratio']:.3f}"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
