"""Does the auto abstraction (SPEC section 12) make patterns recur where the presets' grids do not?

    python benchmarks/abstraction.py [--steps 10000] [--tasks Hopper-v5 ...] [--out benchmarks/results/abstraction.json]

For each MuJoCo task with a preset: ``--steps`` steps of uniformly random actions (no training;
seconds per task) calibrate ``projection_dim="auto"`` (target hit rate 0.2, the preset's grid,
bounds, order and epsilon otherwise), which gives every candidate's cross-episode hit rate and the
choice. Then another ``--steps`` random steps (other seeds) are looked up, without being added,
in the memory built from the first ones, once with the chosen abstraction and once with the
preset's: the fraction of their order-3 windows found is the hit rate each would give early in
training. Episodes end at termination or truncation; the last one is cut at ``--steps``.

    python benchmarks/abstraction.py --learning [--learning-env Humanoid-v5] [--learning-steps 50000]

The learning check (through ``necsa sweep`` and ``necsa report``, runs under
``benchmarks/results/runs/abstraction``): NECSA-TD3 with ``--projection-dim auto`` against the
preset's abstraction and TD3, seed 0, side by side; evaluation every 5000 steps. It shows whether
the mechanism does anything (hit rate, |delta| against the reward, returns), not which is better.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from necsa import Necsa
from necsa.experiments.envs import make_env
from necsa.experiments.methods.presets import PRESETS
from necsa.experiments.train import TrainConfig, build_core

MUJOCO = [t for t in PRESETS if not t.startswith("ALE/")]


def random_episodes(env, steps: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``steps`` steps of random actions as episodes of state-action vectors and rewards."""
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    episodes, xs, rs = [], [], []
    for t in range(steps):
        a = env.action_space.sample()
        xs.append(np.r_[np.asarray(obs, dtype=np.float64).reshape(-1), np.asarray(a, dtype=np.float64).reshape(-1)])
        obs, r, term, trunc, _ = env.step(a)
        rs.append(float(r))
        if term or trunc or t == steps - 1:
            episodes.append((np.array(xs), np.array(rs)))
            xs, rs = [], []
            obs, _ = env.reset()
    return episodes


def frozen_hit_rate(core: Necsa, episodes) -> float:
    """Of the windows of ``episodes``, the fraction whose pattern is in ``core``'s memory (nothing added)."""
    found = windows = 0
    for x, _ in episodes:
        keys = core.keys(x)
        found += int(core.memory.lookup(keys)[1].sum())
        windows += keys.shape[0]
    return found / windows if windows else 0.0


def measure(task: str, steps: int, seed: int = 0) -> dict:
    env = make_env(task)
    preset_core = build_core(TrainConfig.make(env=task, seed=seed), env)
    c = preset_core.config
    auto = Necsa(c.low, c.high, grid=c.grid, order=c.order, epsilon=c.epsilon, projection_dim="auto", seed=seed,
                 score_range=c.score_range, calibration_steps=steps)  # fmt: skip
    first = random_episodes(env, steps, seed)
    second = random_episodes(env, steps, seed + 1000)
    t0 = time.perf_counter()
    for x, r in first:
        auto.process(x, r)
    calib_seconds = time.perf_counter() - t0
    for x, r in first:
        preset_core.process(x, r)
    cal = auto.calibration
    assert cal is not None, "the calibration did not finish"
    return {
        "task": task,
        "dims": c.dim,
        "preset": {"grid": c.grid, "projection_dim": c.projection_dim, "order": c.order},
        "calibration_episodes": cal.episodes,
        "candidates": [{"dim": k.dim, "hit_rate": k.hit_rate} for k in cal.candidates],
        "chosen_dim": cal.choice.dim,
        "chosen_calibration_hit_rate": cal.choice.hit_rate,
        "reason": cal.reason,
        "held_out_hit_rate_auto": frozen_hit_rate(auto, second),
        "held_out_hit_rate_preset": frozen_hit_rate(preset_core, second),
        "calibration_and_replay_seconds": calib_seconds,
    }


def learning_check(env: str, steps: int, out: str, report: str, workers: int) -> int:
    """NECSA-TD3 (auto), NECSA-TD3 (preset) and TD3 side by side, then the report."""
    from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)

    common = ["--env", env, "--algo", "td3", "--steps", str(steps), "--eval-every", "5000", "--seeds", "0"]
    common += ["--out", out, "--workers", str(workers)]
    failed = necsa("sweep", *common, "--necsa", "on", "off", "--set", "projection_dim=auto")
    failed |= necsa("sweep", *common, "--necsa", "on")
    failed |= necsa("report", out, "--out", report, "--at", f"{steps // 2000}k,{steps // 1000}k", "--normalize", "runs")
    return 1 if failed else 0


def learning_table(out: str, every: int = 5000) -> list[dict]:
    """Per ``every`` steps of each run under ``out``: its evaluation return and, for NECSA runs, the
    hit rate and mean |delta| / mean |reward| of the episodes that ended in that stretch."""
    from necsa.experiments.report import load_runs, read_rows

    rows: dict[int, dict] = {}
    for run in load_runs(out, include_unfinished=True):
        name = run.label
        for step, ret in zip(run.steps.tolist(), run.returns.tolist(), strict=True):
            rows.setdefault(int(step), {"step": int(step)})[f"{name}: return"] = ret
        if not run.config.get("necsa", True):
            continue
        eps = read_rows(run.path / "episodes.csv", live=not run.finished)
        for lo in range(0, int(run.steps.max()), every):
            sel = [e for e in eps if lo < e["step"] <= lo + every]
            if not sel:
                continue
            steps = sum(e["length"] for e in sel)
            row = rows.setdefault(lo + every, {"step": lo + every})
            row[f"{name}: hit rate"] = sum(e["hit_rate"] * e["length"] for e in sel) / steps
            row[f"{name}: |delta|/|reward|"] = sum(e["mean_abs_delta"] * e["length"] for e in sel) / max(
                sum(abs(e["raw_return"]) for e in sel), 1e-12
            )
    return [rows[k] for k in sorted(rows)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--learning", action="store_true", help="run the learning check instead")
    ap.add_argument("--learning-env", default="Humanoid-v5")
    ap.add_argument("--learning-steps", type=int, default=50_000)
    ap.add_argument("--learning-out", default="benchmarks/results/runs/abstraction")
    ap.add_argument("--learning-report", default="benchmarks/results/abstraction")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--learning-table", action="store_true", help="print and save the learning check's table only")
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--tasks", nargs="+", default=MUJOCO)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/abstraction/random_steps.json"))
    args = ap.parse_args()
    if args.learning:
        code = learning_check(
            args.learning_env, args.learning_steps, args.learning_out, args.learning_report, args.workers
        )
        if code:
            raise SystemExit(code)
    if args.learning or args.learning_table:
        table = learning_table(args.learning_out)
        path = Path(args.learning_report) / "learning.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(table, indent=2))
        cols = sorted({k for r in table for k in r} - {"step"})
        print("step    " + " | ".join(cols))
        for r in table:
            print(f"{r['step']:>6d}  " + " | ".join(f"{r[c]:.3f}" if c in r else "-" for c in cols))
        print(f"wrote {path}")
        return
    rows = []
    head = f"{'task':28s} {'dims':>5s} {'chosen':>7s} {'calib':>6s} {'auto':>6s} {'preset':>6s}"
    print(head + "  candidates (dim: hit rate)")
    for task in args.tasks:
        row = measure(task, args.steps, args.seed)
        rows.append(row)
        cands = " ".join(f"{'none' if k['dim'] is None else k['dim']}:{k['hit_rate']:.2f}" for k in row["candidates"])
        chosen = "none" if row["chosen_dim"] is None else str(row["chosen_dim"])
        print(
            f"{task:28s} {row['dims']:>5d} {chosen:>7s} {row['chosen_calibration_hit_rate']:>6.3f} "
            f"{row['held_out_hit_rate_auto']:>6.3f} {row['held_out_hit_rate_preset']:>6.3f}  {cands}",
            flush=True,
        )
    out = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "steps": args.steps,
        "seed": args.seed,
        "target_hit_rate": 0.2,
        "tasks": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
