"""NECSA-Rainbow against Rainbow on Atari (issue 23), through `necsa sweep`, `necsa report` and a diagnostics plot.

    python benchmarks/atari.py                          # Qbert and MsPacman, seeds 0-2, 200k steps, NECSA on and off
    python benchmarks/atari.py --runs-only              # the runs without the report (a sweep across sessions)
    python benchmarks/atari.py --report-only            # rebuild the report from the run records
    python benchmarks/atari.py --device cuda --steps 10000000 --games Alien Breakout Enduro MsPacman Qbert SpaceInvaders
    python benchmarks/atari.py --games Qbert --seeds 0-2 --set projection_dim=auto --necsa-only   # the auto abstraction

Every run is Tianshou's Rainbow with the authors' settings (``necsa train --algo rainbow``: the
``authors`` preset, grid 6, m = 3, epsilon 1.0, hidden features of the Q-network's trunk projected
to 24 dimensions, lr 6.25e-5, one update per 10 env steps, n-step 3, prioritized replay; 5000
random start steps and epsilon-greedy 1 -> 0.05 over the first 10% of the run), NECSA on and off
with the same seeds, evaluated every ``--eval-every`` steps over 10 full games with epsilon 0.005
(raw game scores). Seeds are the outer loop, so each seed's NECSA-Rainbow / Rainbow pairs for every
game finish before the next seed starts. Runs are ordinary run directories under ``--out``
(default ``benchmarks/results/runs/atari``, whose records are committed: config.json, eval.csv,
episodes.csv, summary.json); running again skips finished runs and resumes the rest from their
checkpoints (a resumed Rainbow run starts a new game: README, Atari). On this project's 2-core CPU
a 200k-step run takes about an hour (60 env steps/s, BENCHMARKS.md); two run side by side.

The report (``--report``, default ``benchmarks/results/atari``) is ``necsa report``'s (tables, curves
with bands, IQM and P(NECSA-Rainbow > Rainbow) of the final return and of the mean over the curve,
normalised from the published random score to the Rainbow runs' final return) plus, per game:

- ``curves_reference_GAME.png``: the seed-averaged learning curves with 95% bootstrap bands, the
  random score and data-efficient Rainbow's published 100k-step score (van Hasselt et al. 2019)
  as horizontal lines;
- ``necsa_over_training_GAME.png``: NECSA's diagnostics per life (``episodes.csv``) against the env
  step, smoothed over a window of lives, one line per seed: hit rate, patterns in memory, mean
  signed delta, fraction of changed rewards raised, mean |delta| / mean |reward|;
- ``necsa_over_training.json``: the same per fifth of training, for the text of BENCHMARKS.md, with
  ``delta_return_rho``: Spearman's rank correlation, over the fifth's lives that had a revision,
  between a life's mean signed delta and its raw return (the revision uses the memory as it stood
  before the life, SPEC 6, so the life's own return is not in it): near 0 with a one-signed mean is
  an offset; clearly positive, a revision that follows the outcome.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)

GAMES = ["Qbert", "MsPacman"]
# Data-efficient Rainbow at 100k agent steps, van Hasselt et al. 2019, Table 1 (docs/ANCHORS.md); the random
# scores are the report's (necsa.experiments.report.statistics.ATARI_RANDOM)
DE_RAINBOW_100K = {"Qbert": 1152.9, "MsPacman": 1203.8, "Alien": 739.9, "Breakout": 1.9}
DIAGNOSTICS = [
    ("hit_rate", "hit rate"),
    ("patterns", "patterns in memory"),
    ("mean_delta", "mean signed delta"),
    ("positive_fraction", "fraction of changed rewards raised"),
    ("delta_share", "mean |delta| / mean |reward|"),
]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--games", nargs="+", default=GAMES, metavar="GAME", help="ALE game names (ALE/<GAME>-v5)")
    p.add_argument("--steps", type=int, default=200_000, help="env steps (agent steps, 4 frames each) per run")
    p.add_argument("--seeds", default="0-2")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=25_000,
                   help="a Rainbow checkpoint holds the 100k-frame buffer (2.8 GB): not too often")  # fmt: skip
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--set", action="append", default=[], metavar="NAME=V1,V2", help="passed to necsa sweep")
    p.add_argument("--necsa-only", action="store_true", help="NECSA runs only (the baselines are shared)")
    p.add_argument("--out", default="benchmarks/results/runs/atari")
    p.add_argument("--report", default="benchmarks/results/atari")
    p.add_argument("--runs-only", action="store_true")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args()
    failed = 0
    if not args.report_only:
        from necsa.experiments.sweep import parse_seeds

        envs = [f"ALE/{g}-v5" for g in args.games]
        sets = [x for s in args.set for x in ("--set", s)]
        for seed in parse_seeds(args.seeds):
            failed |= necsa("sweep", "--env", *envs, "--algo", "rainbow", "--necsa", "on",
                            *([] if args.necsa_only else ["off"]), "--seeds", str(seed), "--steps", str(args.steps),
                            "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
                            "--checkpoint-every", str(args.checkpoint_every), "--device", args.device,
                            "--out", args.out, "--workers", str(args.workers), *sets)  # fmt: skip
    if not args.runs_only:
        failed |= necsa("report", args.out, "--out", args.report, "--normalize", "runs")
        write_atari_figures(Path(args.out), Path(args.report))
    return 1 if failed else 0


def _game(env: str) -> str:
    return env.removeprefix("ALE/").removesuffix("-v5")


def diagnostics_over_training(episodes, window: int = 50):
    """Per life of one run's ``episodes.csv`` (a pandas frame): the diagnostics of :data:`DIAGNOSTICS`,
    rolling means over ``window`` lives (``delta_share`` is the rolling mean |delta| over the rolling
    mean |reward|, both per step)."""
    import numpy as np

    d = episodes
    out = {"step": d["step"].to_numpy()}
    roll = {c: d[c].rolling(window, min_periods=1).mean() for c in d.columns}
    out["hit_rate"] = roll["hit_rate"].to_numpy()
    out["patterns"] = d["patterns"].to_numpy()
    out["mean_delta"] = roll["mean_delta"].to_numpy()
    out["positive_fraction"] = roll["positive_fraction"].to_numpy()
    mean_abs_reward = (d["raw_return"].abs() / d["length"].clip(lower=1)).rolling(window, min_periods=1).mean()
    with np.errstate(divide="ignore", invalid="ignore"):
        out["delta_share"] = (roll["mean_abs_delta"] / mean_abs_reward).to_numpy()
    return out


def write_atari_figures(runs_dir: Path, report_dir: Path, fifths: int = 5) -> None:
    """The per-game figures of the module docstring and ``necsa_over_training.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import pandas as pd
    from scipy.stats import spearmanr

    from necsa.experiments.report.runs import by_method, load_runs
    from necsa.experiments.report.statistics import ATARI_RANDOM, bootstrap_band, common_curves

    runs = load_runs(runs_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    groups = by_method(runs)
    summary: dict = {}
    for env in sorted({e for e, _ in groups}):
        game = _game(env)
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for (e, method), group in sorted(groups.items()):
            if e != env:
                continue
            steps, curves = common_curves(group)
            lo, hi = bootstrap_band(curves, reps=2000)
            line = ax.plot(steps, curves.mean(0), label=f"{method} ({len(curves)} seeds)")[0]
            ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2)
        refs = {"random": ATARI_RANDOM.get(game), "DE-Rainbow 100k": DE_RAINBOW_100K.get(game)}
        for (name, score), style in zip(refs.items(), (":", "--"), strict=True):
            if score is not None:
                ax.axhline(score, color="grey", linestyle=style, label=f"{name} ({score:g})")
        ax.set(xlabel="env step", ylabel="game score (10 games, epsilon 0.005)", title=game)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(report_dir / f"curves_reference_{game}.png", dpi=110)
        plt.close(fig)

        necsa_runs = [r for r in runs if r.env == env and r.config["method"] == "necsa"]  # by config
        if not necsa_runs:
            continue
        fig, axes = plt.subplots(len(DIAGNOSTICS), 1, figsize=(7, 2.0 * len(DIAGNOSTICS)), sharex=True)
        per_run = {}
        for run in sorted(necsa_runs, key=lambda r: (r.label, r.seed)):
            ep = pd.read_csv(run.path / "episodes.csv")
            diag = diagnostics_over_training(ep)
            label = f"{run.label} seed {run.seed}"
            for ax, (key, title) in zip(axes, DIAGNOSTICS, strict=True):
                ax.plot(diag["step"], diag[key], lw=0.9, label=label)
                ax.set_ylabel(title, fontsize=8)
            # per fifth of training: means of the per-life values (patterns: at the fifth's end)
            edges = np.linspace(0, run.config["steps"], fifths + 1)
            rows = []
            for a, b in zip(edges[:-1], edges[1:], strict=True):
                sel = ep[(ep["step"] > a) & (ep["step"] <= b)]
                if not len(sel):
                    continue
                reward = (sel["raw_return"].abs() / sel["length"].clip(lower=1)).mean()
                revised = sel[sel["mean_abs_delta"] > 0]
                rho = spearmanr(revised["mean_delta"], revised["raw_return"])[0] if len(revised) > 2 else np.nan
                rows.append(dict(
                    steps=f"{a / 1000:g}k-{b / 1000:g}k", lives=len(sel), hit_rate=float(sel["hit_rate"].mean()),
                    patterns=int(sel["patterns"].iloc[-1]), mean_delta=float(sel["mean_delta"].mean()),
                    positive_fraction=float(sel["positive_fraction"].mean()),
                    delta_share=float(sel["mean_abs_delta"].mean() / reward) if reward else float("nan"),
                    revised_lives=len(revised), delta_return_rho=float(rho),
                ))  # fmt: skip
            per_run[label] = rows
        axes[0].set_title(f"{game}: NECSA per life (rolling mean of 50 lives)")
        axes[-1].set_xlabel("env step")
        axes[0].legend(fontsize=7)
        axes[2].axhline(0, color="grey", lw=0.6)
        fig.tight_layout()
        fig.savefig(report_dir / f"necsa_over_training_{game}.png", dpi=110)
        plt.close(fig)
        summary[game] = per_run
    text = json.dumps(summary, indent=1, allow_nan=True)
    (report_dir / "necsa_over_training.json").write_text(text + "\n")


if __name__ == "__main__":
    sys.exit(main())
