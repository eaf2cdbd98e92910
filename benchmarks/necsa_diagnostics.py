"""Is NECSA doing anything? Memory and revision statistics of NECSA run directories.

    python benchmarks/necsa_diagnostics.py RUNS_DIR [--out benchmarks/results/diagnostics.json]

For every finished NECSA run under RUNS_DIR, from its ``episodes.csv`` and ``necsa_memory.npz``:
patterns stored and the share visited once; per phase of training (random start steps, then
thirds of the learning steps): the hit rate (windows whose pattern was already in memory), the
mean |reward delta| per step against the mean |raw reward| per step, and the mean change of the
episode return made by the revision.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from necsa import Necsa


def diagnose(run: Path) -> dict:
    cfg = json.loads((run / "config.json").read_text())
    with open(run / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    step = np.array([int(r["step"]) for r in rows])
    length = np.array([int(r["length"]) for r in rows], dtype=float)
    raw = np.array([float(r["raw_return"]) for r in rows])
    rev = np.array([float(r["revised_return"]) for r in rows])
    hit = np.array([float(r["hit_rate"]) for r in rows])
    mad = np.array([float(r["mean_abs_delta"]) for r in rows])
    core = Necsa.load(run / "necsa_memory.npz")
    counts = core.memory.counts()
    starts, steps = int(cfg["learning_starts"]), int(cfg["steps"])
    edges = [0, starts] + [starts + (steps - starts) * k // 3 for k in (1, 2, 3)]
    phases = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (step > lo) & (step <= hi)
        if not m.any():
            continue
        w = length[m]
        phases.append(
            {
                "steps": f"{lo}-{hi}",
                "episodes": int(m.sum()),
                "hit_rate": float(np.average(hit[m], weights=w)),
                "mean_abs_delta_per_step": float(np.average(mad[m], weights=w)),
                "mean_raw_reward_per_step": float(raw[m].sum() / w.sum()),
                "revision_per_step": float((rev[m] - raw[m]).sum() / w.sum()),
            }
        )
    return {
        "run": run.name,
        "epsilon": core.epsilon,
        "grid": core.config.grid,
        "order": core.order,
        "patterns": len(core.memory),
        "visited_once": float((counts == 1).mean()),
        "return_range": [core.memory.g_min, core.memory.g_max],
        "mean_score": core.memory.mean_score,
        "phases": phases,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/diagnostics.json"))
    args = ap.parse_args()
    runs = sorted(
        p.parent
        for p in args.runs.rglob("necsa_memory.npz")
        if (p.parent / "summary.json").exists() and (p.parent / "episodes.csv").exists()
    )
    if not runs:
        raise SystemExit(f"no finished NECSA runs under {args.runs}")
    result = [diagnose(r) for r in runs]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    for d in result:
        print(
            f"\n{d['run']}: {d['patterns']} patterns, {100 * d['visited_once']:.0f}% visited once, "
            f"returns in [{d['return_range'][0]:.0f}, {d['return_range'][1]:.0f}], epsilon {d['epsilon']:g}"
        )
        head = ("steps", 14), ("episodes", 8), ("hit rate", 8), ("|delta|/step", 12), ("reward/step", 11)
        print("  " + " ".join(f"{h:>{w}}" for h, w in head) + f" {'revision/step':>13}")
        for p in d["phases"]:
            print(
                f"  {p['steps']:>14} {p['episodes']:>8} {p['hit_rate']:>8.3f} {p['mean_abs_delta_per_step']:>12.4f} "
                f"{p['mean_raw_reward_per_step']:>11.3f} {p['revision_per_step']:>+13.4f}"
            )
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
