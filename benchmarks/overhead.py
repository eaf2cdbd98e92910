"""Wall-clock cost of NECSA on top of TD3: NECSA-TD3 / TD3 on Hopper-v5, side by side.

    python benchmarks/overhead.py [--steps 20000] [--out benchmarks/results/overhead.json]

Two pairs of runs, each pair in two processes at once (one torch thread each, same seed, same
steps, 10k random start steps as the authors): TD3 beside NECSA-TD3 with ``--revision episode``,
then TD3 beside NECSA-TD3 with ``--revision sample``. The ratio of each pair's wall times
(training plus one final evaluation episode) is reported; the two TD3 runs show the noise.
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


def run_pair(env, steps, seed, revision, tmp):
    cmd = [sys.executable, "-m", "necsa.cli", "train", "--env", env, "--algo", "td3", "--seed", str(seed),
           "--steps", str(steps), "--eval-every", str(steps), "--eval-episodes", "1", "--quiet"]  # fmt: skip
    runs = {
        "td3": cmd + ["--no-necsa", "--out", str(tmp / f"td3-{revision}")],
        "necsa": cmd + ["--revision", revision, "--out", str(tmp / f"necsa-{revision}")],
    }
    procs = {k: subprocess.Popen(c) for k, c in runs.items()}
    t0 = time.perf_counter()
    for k, p in procs.items():
        if p.wait() != 0:
            raise SystemExit(f"{k} run failed")
    out = {}
    for k in runs:
        s = json.loads((tmp / f"{k}-{revision}" / "summary.json").read_text())
        out[k] = s["wall_seconds"]
    out["ratio"] = out["necsa"] / out["td3"]
    out["pair_wall_seconds"] = time.perf_counter() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/overhead.json"))
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="necsa-overhead-"))
    try:
        result = {
            "date": time.strftime("%Y-%m-%d"),
            "machine": f"{platform.machine()}, python {platform.python_version()}",
            "env": args.env,
            "steps": args.steps,
            "episode": run_pair(args.env, args.steps, args.seed, "episode", tmp),
            "sample": run_pair(args.env, args.steps, args.seed, "sample", tmp),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    for mode in ("episode", "sample"):
        r = result[mode]
        print(f"revision {mode}: NECSA-TD3 {r['necsa']:.1f} s, TD3 {r['td3']:.1f} s, ratio {r['ratio']:.3f}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
