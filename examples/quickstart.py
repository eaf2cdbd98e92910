"""NECSA-TD3 against TD3 on Pendulum-v1, two processes side by side (a few minutes on 2 cores).

    python examples/quickstart.py [--steps 15000] [--seed 0] [--out runs/quickstart]

Pendulum-v1 is a task where TD3 visibly learns in this budget (its return rises from about -1200
for random swinging to about -150 once it holds the pendulum up), and its observations are
bounded, so NECSA needs no preset: the grid takes the env's own bounds.

The two runs are a `necsa sweep` (NECSA on and off, one seed, two workers); `necsa report` then
writes the comparison table and the learning curves into OUT/report. Running the script again
reuses finished runs and resumes interrupted ones. One seed says little about which method is
better: use it to see the pipeline work, not as a result.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path


def necsa(*args: str) -> None:
    print("+ necsa " + " ".join(args), flush=True)
    if subprocess.call([sys.executable, "-m", "necsa.cli", *args]) != 0:
        raise SystemExit(f"necsa {args[0]} failed")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Pendulum-v1")
    ap.add_argument("--steps", type=int, default=15_000)
    ap.add_argument("--learning-starts", type=int, default=1_000)
    ap.add_argument("--eval-every", type=int, default=1_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    args = ap.parse_args()
    necsa(
        "sweep", "--env", args.env, "--algo", "td3", "--necsa", "on", "off", "--seeds", str(args.seed),
        "--steps", str(args.steps), "--learning-starts", str(args.learning_starts),
        "--eval-every", str(args.eval_every), "--workers", "2", "--out", str(args.out),
    )  # fmt: skip
    report = args.out / "report"
    necsa("report", str(args.out), "--out", str(report), "--reps", "1000")
    md = (report / "report.md").read_text()
    print("\n" + md[: md.index("\n![")] if "\n![" in md else md)
    print(f"learning curves (open this picture): {(report / f'curves_{args.env}.png').resolve()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
