"""NECSA-TD3 against TD3 on InvertedPendulum-v5, two processes side by side (a few minutes on 2 cores).

    python examples/quickstart.py [--steps 20000] [--seed 0] [--out runs/quickstart]

Each run is an ordinary `necsa train` run directory; this script starts both, waits, prints a
comparison of their evaluation returns and writes a learning-curve PNG. One seed says little
about which method is better: use it to see the pipeline work, not as a result.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path


def read_eval(run: Path) -> tuple[list[int], list[float], list[float]]:
    with open(run / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    return [int(r["step"]) for r in rows], [float(r["mean"]) for r in rows], [float(r["std"]) for r in rows]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="InvertedPendulum-v5")
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--learning-starts", type=int, default=5_000)
    ap.add_argument("--eval-every", type=int, default=2_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    args = ap.parse_args()
    runs = {"NECSA-TD3": args.out / "necsa-td3", "TD3": args.out / "td3"}
    procs = []
    for name, run in runs.items():
        if (run / "summary.json").exists():
            print(f"{name}: {run} is finished already, reusing it")
            continue
        if run.exists():
            raise SystemExit(f"{run} holds an unfinished run: remove it (rm -r {run}) and start again")
        cmd = [
            sys.executable, "-m", "necsa.cli", "train", "--env", args.env, "--algo", "td3",
            "--seed", str(args.seed), "--steps", str(args.steps), "--learning-starts", str(args.learning_starts),
            "--eval-every", str(args.eval_every), "--out", str(run), "--threads", "1",
        ]  # fmt: skip
        if name == "TD3":
            cmd.append("--no-necsa")
        else:
            cmd.append("--quiet")  # one progress bar on the terminal is enough
        print(f"starting {name}: {' '.join(cmd[1:])}")
        procs.append((name, subprocess.Popen(cmd)))
    failed = [name for name, p in procs if p.wait() != 0]
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1

    print(f"\n{args.env}, seed {args.seed}, {args.steps} steps: deterministic evaluation return (10 episodes)")
    print(f"{'step':>8} " + " ".join(f"{n:>16}" for n in runs))
    curves = {n: read_eval(r) for n, r in runs.items()}
    steps = curves["TD3"][0]
    for i, s in enumerate(steps):
        print(f"{s:>8} " + " ".join(f"{curves[n][1][i]:>9.1f} +- {curves[n][2][i]:<4.0f}" for n in runs))
    for n, (_, m, _) in curves.items():
        print(f"{n:>10}: final {m[-1]:.1f}, max {max(m):.1f}, mean over the curve {sum(m) / len(m):.1f}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    for n, (x, m, sd) in curves.items():
        ax.plot(x, m, marker="o", ms=3, label=n)
        pairs = list(zip(m, sd, strict=True))
        ax.fill_between(x, [a - b for a, b in pairs], [a + b for a, b in pairs], alpha=0.2)
    ax.set(xlabel="environment steps", ylabel="evaluation return", title=f"{args.env}, seed {args.seed}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png = args.out / "learning_curves.png"
    fig.savefig(png)
    print(f"\nlearning curves: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
