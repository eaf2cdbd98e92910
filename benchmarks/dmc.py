"""NECSA-DrQ-v2 against DrQ-v2 on DMControl from pixels (issue 11), through `necsa sweep` and `necsa report`.

    python benchmarks/dmc.py --device cuda                       # the paper's 3 tasks, 500k frames, 5 seeds,
                                                                 # both exploration schedules
    python benchmarks/dmc.py --learning-check --frames 7000      # cartpole-balance, 1 seed each, side by side
    python benchmarks/dmc.py --learning-check --frames 14000 --batch-size 64   # more updates in the hour
    python benchmarks/dmc.py --learning-check --frames 14000 --eval-every 2000 --batch-size 64
        --out benchmarks/results/runs/dmc_check_fork --report benchmarks/results/dmc_check_fork
                                                                 # (one line) the same under the authors' grid
    python benchmarks/dmc.py --render-fps                        # 84x84 frames per second, exact and fast

The paper's tasks are cartpole-balance, hopper-stand and walker-walk; every run is DrQ-v2 with the
authors' settings (``necsa train --algo drqv2``: 4000 seed frames, an update every 4 frames, DrQ-v2's
per-task n-step and batch), NECSA on and off with the same seeds, under both exploration schedules
(``--schedules``: ``official``, DrQ-v2's own, and ``fork``, the NECSA fork's that the paper's
baseline ran), evaluated every 10k frames over 10 episodes. NECSA uses the DMControl ``authors``
preset (the fork's U(-1, 1) projection with signed-column-sum bounds). Runs
are ordinary run directories under ``--out`` (default ``benchmarks/results/runs/dmc``; the learning
check uses ``benchmarks/results/runs/dmc_check``): running again skips finished runs and resumes the
rest. On this project's 2-core CPU machine an update of batch 256 takes 2.5-5 s, so DrQ-v2 runs at
about 1 frame per second once learning starts: the full benchmark needs a GPU (``--device cuda``,
``--workers`` as many runs as fit on it). The published DrQ-v2 curve reaches about 987 on
cartpole-balance at 100k frames (docs/ANCHORS.md).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)

PAPER_TASKS = ["cartpole-balance", "hopper-stand", "walker-walk"]


def render_fps(frames: int = 200) -> dict:
    """84x84 frames per second of cartpole's camera 0, MuJoCo's default scene and the fast one (dmc.py)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from necsa.experiments.envs.dmc import make_dmc_env

    out = {}
    for render in ("exact", "fast"):
        env = make_dmc_env("dm_control/cartpole-balance-v0", render=render)
        env.reset(seed=0)
        env._frame()  # the first frame builds the rendering context
        t0 = time.perf_counter()
        for _ in range(frames):
            env._frame()
        out[render] = frames / (time.perf_counter() - t0)
        env.close()
    out["speedup"] = out["fast"] / out["exact"]
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=PAPER_TASKS, metavar="DOMAIN-TASK")
    p.add_argument("--frames", type=int, default=500_000)
    p.add_argument("--seeds", default="0-4")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--schedules", nargs="+", default=["official", "fork"], choices=["official", "fork"],
                   help="DrQ-v2 exploration schedules to cross (the learning check uses official only)")  # fmt: skip
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", help="runs directory (default benchmarks/results/runs/dmc or .../dmc_check)")
    p.add_argument("--report", help="report directory (default benchmarks/results/dmc or .../dmc_check)")
    p.add_argument("--learning-check", action="store_true", help="cartpole-balance, seed 0, NECSA on and off")
    p.add_argument("--batch-size", type=int, help="DrQ-v2's batch (default the authors' 256; on a CPU, 64 makes an "
                   "update about 5 times cheaper, so more of them fit in an hour)")  # fmt: skip
    p.add_argument("--render-fps", action="store_true", help="measure rendering speed and stop")
    args = p.parse_args()
    if args.render_fps:
        print(json.dumps(render_fps(), indent=2))
        return 0
    name = "dmc_check" if args.learning_check else "dmc"
    out = args.out or f"benchmarks/results/runs/{name}"
    report = args.report or f"benchmarks/results/{name}"
    tasks, seeds = (["cartpole-balance"], "0") if args.learning_check else (args.tasks, args.seeds)
    envs = [f"dm_control/{t}-v0" for t in tasks]
    failed = necsa("sweep", "--env", *envs, "--algo", "drqv2", "--necsa", "on", "off", "--seeds", seeds,
                   "--steps", str(args.frames), "--eval-every", str(args.eval_every), "--device", args.device,
                   "--out", out, "--workers", str(args.workers),
                   *(["--set", f"batch_size={args.batch_size}"] if args.batch_size else []),
                   *([] if args.learning_check else ["--set", "schedule=" + ",".join(args.schedules)]))  # fmt: skip
    failed |= necsa("report", out, "--out", report, "--normalize", "runs")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
