"""The paper's MuJoCo comparison in one harness (issue 21): EMAC, DDPG, TD3, NECSA-TD3 at 100k steps.

    python benchmarks/episodic.py --runs-only             # the runs (seeds 0-4; a sweep across sessions)
    python benchmarks/episodic.py --runs-only --seeds 0-2 # the first three seeds of every arm
    python benchmarks/episodic.py --report-only           # the report from the committed records
    python benchmarks/episodic.py --cost                  # cost per env step against TD3, side by side
    python benchmarks/episodic.py --cost NECSA-critic-DDPG EMAC-DDPG   # of those methods (and TD3) only
    python benchmarks/episodic.py --cost CrossQ CrossQ-256             # the CrossQ backbone against TD3

Arms, each an ordinary ``necsa sweep`` into ``--out`` (default ``benchmarks/results/runs/episodic``,
whose records are committed), on Hopper-v5 and Walker2d-v5, 100k steps, evaluated every 5000 steps
over 10 deterministic episodes (as the screening's stage 2):

- ``emac``: EMAC as its authors' code runs it (``--method emac``: DDPG base, lr 1e-3, their alpha, k,
  beta and random start steps per task: 3000 on both tasks), SB3's truncation handling;
- ``ddpg``: DDPG with EMAC's settings and no memory (lr 1e-3, 3000 start steps): the paper's DDPG
  column and the ablation that shows what EMAC's memory adds;
- ``emac10k``: EMAC with TD3's 10k random start steps, on Hopper (the start steps differ between arms);
- TD3 and NECSA-TD3 are the committed stage-2 records of the screening (``runs/variants``, 10k
  start steps, seeds 0-4), read, not rerun.

- ``gem``: GEM as its authors' code runs it (``--method gem``: four LayerNorm 400-300 critics, 25k
  random start steps, a refresh of every stored episode's targets and 200 updates every 100 steps;
  1.5-2 h a run here): run ``--arms gem --seeds 0-2`` first, 3-4 when the cores allow.

``--check`` is the check of EMAC's Walker2d against its published curves (issue 21: our two-seed
mean at 100k fell above their spread), run into ``benchmarks/results/runs/emac_check`` and tabled in
``emac_check.md``/``.json`` of the report: EMAC as above (v5, SB3's truncation; the ``emac`` arm's
records) against the authors' conditions: ``--timeout-terminal`` (their buffer stores the time-limit
step as terminal) on v5, and with it Walker2d-v4 (v3's dynamics: the right foot's friction 0.9,
where v5 gives both feet 1.9).

Seeds are the outer loop, so every arm's seed 0 finishes before any seed 1 starts; running again skips finished runs and
resumes the rest from their checkpoints.

The report (``--report``, default ``benchmarks/results/episodic``) is ``necsa report`` over these
runs and the stage-2 records (normalised by TD3 at 1M steps, ANCHORS; IQM and P(X > TD3) of the
final return and of the mean over the curve) plus ``paper_table.md``/``.json``: one row per task,
one column per method (DDPG, TD3, EMAC, GEM, NECSA), ours at 100k beside the NECSA paper's own
numbers (its budget) and EMAC's published 100k mean (its 10 seeds; whether ours falls in its spread).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from _runner import necsa  # benchmarks/_runner.py (the script's folder is on sys.path)

TASKS = ["Hopper-v5", "Walker2d-v5"]
STAGE2 = Path("benchmarks/results/runs/variants")  # the screening's TD3 and NECSA-TD3 records
ARMS = {
    "emac": dict(tasks=TASKS, args=["--method", "emac"]),
    "ddpg": dict(
        tasks=TASKS,
        args=["--method", "none", "--algo", "ddpg", "--set", "learning_rate=0.001", "--learning-starts", "3000"],
    ),  # fmt: skip
    "emac10k": dict(tasks=["Hopper-v5"], args=["--method", "emac", "--set", "learning_starts=10000"]),
    "gem": dict(tasks=TASKS, args=["--method", "gem"]),
}
# the NECSA paper's MuJoCo table (its budget, 5 seeds; docs/ANCHORS.md): DDPG, TD3, EMAC, GEM, NECSA
PAPER = {
    "Hopper": {"DDPG": 1181, "TD3": 2411, "EMAC": 2348, "GEM": 1150, "NECSA": 3027},
    "Walker2d": {"DDPG": 388, "TD3": 1756, "EMAC": 2338, "GEM": 1225, "NECSA": 3768},
}
# EMAC's published curves (schatty/EMAC, 10 seeds, one evaluation at the step): mean, population std
EMAC_PUBLISHED = {"Hopper": {50_000: (685, 380), 100_000: (1377, 649)},
                  "Walker2d": {50_000: (752, 334), 100_000: (1192, 397)}}  # fmt: skip
# the check's conditions (--check): name -> (task, time limit terminal); "v5" is the emac arm's own records
THEIRS = "v4 + time limit terminal (theirs)"  # the authors' own conditions
CHECK = {
    THEIRS: ("Walker2d-v4", True),
    "v5 + time limit terminal": ("Walker2d-v5", True),
}  # v5 against v5 + terminal is the truncation's effect, v5 + terminal against v4 + terminal the feet's
CONDITIONS = {"v5 (ours: SB3's truncation)": ("Walker2d-v5", False), **CHECK}  # the check's table: the emac arm too
CHECK_OUT = "benchmarks/results/runs/emac_check"
COLUMNS = {"DDPG": "DDPG", "TD3": "TD3", "EMAC": "EMAC-DDPG", "GEM": "GEM-TD3", "NECSA": "NECSA-TD3"}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    p.add_argument("--seeds", default="0-4")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="benchmarks/results/runs/episodic")
    p.add_argument("--report", default="benchmarks/results/episodic")
    p.add_argument("--check-out", default=CHECK_OUT, help="the check's runs (--check)")
    p.add_argument("--runs-only", action="store_true")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--cost", nargs="*", metavar="METHOD", choices=COST_METHODS,
                   help="only the cost per env step against TD3 (cost.json): of all, or of those named")  # fmt: skip
    p.add_argument("--check", nargs="*", metavar="CONDITION", choices=list(CHECK),
                   help="only the EMAC Walker2d check (module docstring): its conditions' runs (all, or those "
                   "named) and emac_check.md; with --report-only only the table")  # fmt: skip
    args = p.parse_args()
    if args.cost is not None:
        return write_cost(Path(args.report), names=tuple(args.cost) or COST_METHODS)
    # every arm's and the check's protocol: 100k steps, an evaluation of 10 episodes every 5000
    protocol = ["--steps", str(args.steps), "--eval-every", "5000", "--eval-episodes", "10",
                "--workers", str(args.workers)]  # fmt: skip
    if args.check is not None:
        failed = 0
        if not args.report_only:
            for name in args.check or list(CHECK):  # a condition's seeds side by side
                env, terminal = CHECK[name]
                flags = ["--set", "timeout_terminal=true"] if terminal else []
                failed |= necsa("sweep", "--env", env, "--method", "emac", *flags, "--seeds", args.seeds, *protocol,
                                "--out", args.check_out)  # fmt: skip
        write_check(args.out, args.check_out, Path(args.report))
        return 1 if failed else 0
    failed = 0
    if not args.report_only:
        from necsa.experiments.sweep import parse_seeds

        for seed in parse_seeds(args.seeds):
            for arm in args.arms:
                a = ARMS[arm]
                failed |= necsa("sweep", "--env", *a["tasks"], *a["args"], "--seeds", str(seed), *protocol,
                                "--out", args.out)  # fmt: skip
    if not args.runs_only:
        stage2 = [d for t in TASKS for kind in ("td3", "necsa-td3") for d in sorted(STAGE2.glob(f"{t}-{kind}-[0-9]"))]
        failed |= necsa("report", args.out, *map(str, stage2), "--out", args.report, "--against", "TD3")
        write_paper_table(args.out, stage2, Path(args.report), args.check_out)
    return 1 if failed else 0


def write_paper_table(out: str, stage2: list[Path], report: Path, check_out: str | None = None) -> None:
    """``paper_table.md``/``.json``: the paper-shaped table (module docstring); with the check's records
    (``check_out``), EMAC under the authors' conditions beside the task's EMAC column."""
    import numpy as np

    from necsa.experiments.report.runs import by_method, load_runs, task_name

    runs = load_runs([out, *stage2])
    groups = by_method(runs)
    env_theirs, _ = CHECK[THEIRS]
    theirs = check_groups(out, check_out)[THEIRS] if check_out else []
    table: dict = {}
    for env in sorted({e for e, _ in groups}):
        task = task_name(env)
        row = {}
        for column, label in COLUMNS.items():
            g = groups.get((env, label), [])
            if g:
                final = np.array([r.at(100_000) for r in g])
                curve = np.array([float(r.returns.mean()) for r in g])
                row[column] = {"seeds": len(g), "final_mean": float(final.mean()), "final_std": float(final.std()),
                               "curve_mean": float(curve.mean()), "paper": PAPER.get(task, {}).get(column)}  # fmt: skip
            else:
                row[column] = {"seeds": 0, "paper": PAPER.get(task, {}).get(column)}
        for label in sorted({m for e, m in groups if e == env} - set(COLUMNS.values())):
            g = groups[(env, label)]
            final = np.array([r.at(100_000) for r in g])
            row[label] = {"seeds": len(g), "final_mean": float(final.mean()), "final_std": float(final.std()),
                          "curve_mean": float(np.mean([r.returns.mean() for r in g]))}  # fmt: skip
        emac = groups.get((env, COLUMNS["EMAC"]), [])
        if task in EMAC_PUBLISHED and emac:
            for step, (mean, std) in EMAC_PUBLISHED[task].items():
                ours = float(np.mean([r.at(step) for r in emac]))
                row[f"EMAC published {step // 1000}k"] = {"published_mean": mean, "published_std": std, "ours": ours,
                                                          "inside_spread": abs(ours - mean) <= std}  # fmt: skip
        if theirs and task_name(env_theirs) == task:
            final = np.array([r.at(100_000) for r in theirs])
            mean, std = EMAC_PUBLISHED[task][100_000]
            row[f"EMAC, their conditions ({env_theirs}, time limit terminal)"] = {
                "seeds": len(theirs), "final_mean": float(final.mean()), "final_std": float(final.std()),
                "inside_spread": bool(abs(final.mean() - mean) <= std)}  # fmt: skip
        table[env] = row
    report.mkdir(parents=True, exist_ok=True)
    (report / "paper_table.json").write_text(json.dumps(table, indent=1) + "\n")
    md = ["| task | " + " | ".join(COLUMNS) + " |", "|---|" + "---|" * len(COLUMNS)]
    for env, row in table.items():
        cells = []
        for column in COLUMNS:
            c = row[column]
            here = f"{_pm(c)} ({c['seeds']})" if c["seeds"] else "not run"
            cells.append(f"{here} / paper {c['paper']}" if c.get("paper") is not None else here)
        md.append(f"| {env} | " + " | ".join(cells) + " |")
    md.append(
        "\nOurs: return at 100k steps, mean +- std over seeds (seeds; the population std, as EMAC's published "
        "curves give it, where report.md's tables use ddof=1); paper: the NECSA paper's table, its budget."
    )
    for env, row in table.items():
        for key, c in row.items():
            if key.startswith("EMAC published"):
                md.append(f"\n{env}, {key}: {c['published_mean']} +- {c['published_std']} (10 seeds, population std); "
                          f"ours {c['ours']:.0f} ({'inside' if c['inside_spread'] else 'outside'} "
                          "that spread)")  # fmt: skip
        extra = [k for k in row if k not in COLUMNS and not k.startswith("EMAC published")]
        for k in extra:
            c = row[k]
            md.append(f"\n{env}, {k}: {_pm(c)} ({c['seeds']} seed{'s' if c['seeds'] > 1 else ''})")
            if "inside_spread" in c:
                md[-1] += (f", {'inside' if c['inside_spread'] else 'outside'} the published spread: the EMAC "
                           f"column is EMAC on {env}, the task of this table")  # fmt: skip
    (report / "paper_table.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def _pm(c: dict) -> str:
    """A paper-table cell's ``mean +- std`` over seeds (population std) in ``necsa report``'s format."""
    from necsa.experiments.report.tables import pm

    return pm({"n": c["seeds"], "mean": c["final_mean"], "std": c["final_std"]}, digits=0)


def check_groups(out: str, check_out: str) -> dict[str, list]:
    """The check's finished EMAC runs (authors' 3000 start steps) per condition of ``CONDITIONS``, by seed."""
    from necsa.experiments.report.runs import load_runs

    roots = [r for r in (out, check_out) if Path(r).exists()]
    runs = [r for r in load_runs(roots) if r.config.get("method") == "emac" and r.env.startswith("Walker2d")]
    return {name: sorted((r for r in runs if r.env == env and bool(r.config.get("timeout_terminal")) == terminal
                          and r.config.get("learning_starts") == 3000), key=lambda r: r.seed)
            for name, (env, terminal) in CONDITIONS.items()}  # fmt: skip


def write_check(out: str, check_out: str, report: Path) -> None:
    """``emac_check.md``/``.json``: EMAC on Walker2d at 50k and 100k steps per condition and seed, beside
    its published mean +- population std (10 seeds)."""
    import numpy as np

    groups = check_groups(out, check_out)
    table: dict = {}
    for name, (env, terminal) in CONDITIONS.items():
        group = groups[name]
        row: dict = {"env": env, "timeout_terminal": terminal, "seeds": [r.seed for r in group]}
        for step in EMAC_PUBLISHED["Walker2d"]:
            vals = [r.at(step) for r in group]
            row[f"{step // 1000}k"] = vals
            row[f"{step // 1000}k_mean"] = float(np.mean(vals)) if vals else None
        row["final_last3"] = [r.final() for r in group]
        table[name] = row
    ours, theirs = table["v5 (ours: SB3's truncation)"]["100k"], table[THEIRS]["100k"]
    comparison = compare(ours, theirs) if len(ours) > 1 and len(theirs) > 1 else None
    report.mkdir(parents=True, exist_ok=True)
    (report / "emac_check.json").write_text(json.dumps({"published": EMAC_PUBLISHED["Walker2d"], "conditions": table,
                                                        "v5 against theirs at 100k": comparison},
                                                       indent=1) + "\n")  # fmt: skip
    pub = EMAC_PUBLISHED["Walker2d"]
    md = ["| condition | seeds | 50k per seed | 50k mean | 100k per seed | 100k mean | final (last 3) per seed |",
          "|---|---|---|---|---|---|---|",
          f"| published (Walker2d-v3, 10 seeds, mean +- population std) | 10 | | {pub[50_000][0]} +- {pub[50_000][1]} "
          f"| | {pub[100_000][0]} +- {pub[100_000][1]} | |"]  # fmt: skip
    for name, row in table.items():
        if not row["seeds"]:
            md.append(f"| {name} | not run | | | | | |")
            continue
        cells = [", ".join(f"{v:.0f}" for v in row["50k"]), f"{row['50k_mean']:.0f}",
                 ", ".join(f"{v:.0f}" for v in row["100k"]), f"{row['100k_mean']:.0f}",
                 ", ".join(f"{v:.0f}" for v in row["final_last3"])]  # fmt: skip
        md.append(f"| {name} | {', '.join(map(str, row['seeds']))} | " + " | ".join(cells) + " |")
    if comparison:
        c = comparison
        md.append(f"\nv5 against {THEIRS} at 100k: {c['pairs_favouring_first']} of {c['pairs']} seed pairs favour v5; "
                  f"one-sided exact Mann-Whitney p = {c['mann_whitney_p']:.3f}, Welch p = {c['welch_p']:.3f} "
                  f"(one-sided); means {c['mean_first']:.0f} and {c['mean_second']:.0f}")  # fmt: skip
    (report / "emac_check.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    plot_check(groups, report / "emac_check.png")


def compare(first: list[float], second: list[float]) -> dict:
    """Whether ``first`` lies above ``second``: the seed pairs that say so, and one-sided p-values of the
    exact Mann-Whitney U test and Welch's t-test (scipy)."""
    from scipy import stats

    pairs = sum(a > b for a in first for b in second)
    mw = stats.mannwhitneyu(first, second, alternative="greater", method="exact")
    welch = stats.ttest_ind(first, second, equal_var=False, alternative="greater")
    return {"pairs_favouring_first": int(pairs), "pairs": len(first) * len(second),
            "mann_whitney_p": float(mw.pvalue), "welch_p": float(welch.pvalue),
            "mean_first": float(sum(first) / len(first)), "mean_second": float(sum(second) / len(second))}  # fmt: skip


def plot_check(groups: dict, path: Path) -> None:
    """Each condition's seeds (thin) and their mean (thick) against the published mean +- std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (name, group) in enumerate(groups.items()):
        if not group:
            continue
        color = f"C{i}"
        for r in group:
            ax.plot(r.steps, r.returns, color=color, lw=0.6, alpha=0.5)
        n = min(len(r.steps) for r in group)
        mean = np.mean([r.returns[:n] for r in group], axis=0)
        ax.plot(group[0].steps[:n], mean, color=color, lw=2, label=f"{name} ({len(group)} seeds)")
    pub = EMAC_PUBLISHED["Walker2d"]
    steps = list(pub)
    ax.errorbar(steps, [pub[s][0] for s in steps], yerr=[pub[s][1] for s in steps], fmt="ks", capsize=5,
                label="published (Walker2d-v3, 10 seeds, mean +- std)")  # fmt: skip
    ax.set(xlabel="env steps", ylabel="evaluation return (10 episodes)", title="EMAC on Walker2d: the check")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


COST_METHODS = ("TD3", "DDPG", "EMAC-DDPG", "GEM-TD3", "NECSA-critic-DDPG", "CrossQ", "CrossQ-256")
# CrossQ's critic widths: sb3-contrib's default, and TD3's
CROSSQ_CRITICS = {"CrossQ": [1024, 1024], "CrossQ-256": [256, 256]}


def _gem_flops_per_state(obs_dim: int, act_dim: int, h0: int = 400, h1: int = 300) -> int:
    """Multiply-adds x 2 of GEM's refresh per stored state: the target actor, then four target critics
    (``[s; a] -> h0``, ``[h; a] -> h1``, ``h1 -> 1``); LayerNorms and activations are not counted."""
    actor = obs_dim * h0 + h0 * h1 + h1 * act_dim
    critic = (obs_dim + act_dim) * h0 + (h0 + act_dim) * h1 + h1
    return 2 * (actor + 4 * critic)


def _sgemm_rate(m: int = 1024, k: int = 403, n: int = 300, reps: int = 200) -> float:
    """GFLOP/s of one thread's float32 matrix product at the shape of a critic's second layer."""
    import torch

    a, w = torch.randn(m, k), torch.randn(n, k)
    for _ in range(10):
        torch.nn.functional.linear(a, w)
    t0 = time.perf_counter()
    for _ in range(reps):
        torch.nn.functional.linear(a, w)
    return reps * 2 * m * k * n / (time.perf_counter() - t0) / 1e9


def write_cost(report: Path, sizes=(10_000, 50_000, 100_000), steps: int = 300, names=COST_METHODS) -> int:
    """Seconds per env step of TD3, DDPG, EMAC-DDPG, GEM-TD3, NECSA-critic-DDPG and CrossQ (critics of
    1024 and of 256 units; ``names``; TD3 always) on Hopper, with the buffer (the methods' memories)
    holding ``sizes`` transitions, measured in one process, the learners interleaved (so a ratio is
    side by side): one gradient step per env step for TD3, DDPG, EMAC, NECSA-critic and CrossQ; for
    GEM one refresh of every stored episode and 200 gradient steps per 100 env steps. Also the cost of
    writing a 1000-step episode into EMAC's memory (keys, tree, priorities) and NECSA-critic's
    (pattern keys, the memory's merge), and GEM's refresh.
    Written to ``cost.json``, or ``cost_<names>.json`` for a subset.
    """
    import gymnasium as gym
    import numpy as np
    import torch

    from necsa.experiments.backbones.learners import HookedDDPG, HookedTD3
    from necsa.experiments.config import TrainConfig
    from necsa.experiments.methods import gem as gem_module
    from necsa.experiments.methods.emac import EmacMethod
    from necsa.experiments.methods.gem import GemMethod
    from necsa.experiments.methods.necsa_critic import NecsaCriticMethod

    names = ("TD3", *(n for n in names if n != "TD3"))

    torch.set_num_threads(1)
    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    out: dict = {"gradient_steps_timed": steps, "sizes": {}}
    for n in sizes:
        models = {}
        for name in names:
            kw = dict(learning_starts=0, buffer_size=max(sizes), seed=0, verbose=0)
            arch = dict(net_arch=[256, 256])
            if name in ("EMAC-DDPG", "NECSA-critic-DDPG"):  # a memory in the critic's loss, on EMAC's DDPG
                kind = EmacMethod if name == "EMAC-DDPG" else NecsaCriticMethod
                method = kind(TrainConfig.make(env="Hopper-v5", method=kind.name), env)
                cls, bkw = method.sb3_buffer()
                model = HookedDDPG("MlpPolicy", env, replay_buffer_class=cls, replay_buffer_kwargs=bkw,
                                   hooks=method.learner_hooks(), learning_rate=1e-3, batch_size=256,
                                   policy_kwargs=arch, **kw)  # fmt: skip
                method.attach(model)
            elif name == "GEM-TD3":
                method = GemMethod(TrainConfig.make(env="Hopper-v5", method="gem"), env)
                cls, bkw = method.sb3_buffer()
                learner, extra = method.sb3_learner()
                model = learner(extra["policy"], env, replay_buffer_class=cls, replay_buffer_kwargs=bkw,
                                policy_kwargs=extra["policy_kwargs"], batch_size=128, **kw)  # fmt: skip
                method.attach(model)
            elif name in CROSSQ_CRITICS:  # sb3-contrib's CrossQ (--algo crossq): actor 256 256
                from sb3_contrib import CrossQ

                arch = dict(net_arch=dict(pi=[256, 256], qf=CROSSQ_CRITICS[name]))
                model = CrossQ("MlpPolicy", env, batch_size=256, learning_rate=1e-3, policy_kwargs=arch, **kw)
            else:
                model = (HookedTD3 if name == "TD3" else HookedDDPG)("MlpPolicy", env, batch_size=256,
                                                                     policy_kwargs=arch, **kw)  # fmt: skip
            model._setup_learn(1, None)
            buf = model.replay_buffer
            commit = []
            for start in range(0, n, 1000):  # 1000-step episodes of random data
                for t in range(min(1000, n - start)):
                    done = t == min(1000, n - start) - 1
                    t0 = time.perf_counter()
                    buf.add(rng.normal(size=(1, obs_dim)), rng.normal(size=(1, obs_dim)),
                            rng.uniform(-1, 1, (1, act_dim)), np.array([rng.normal()]), np.array([done]),
                            [{}])  # fmt: skip
                    if done:
                        commit.append(time.perf_counter() - t0)
            models[name] = (model, commit)
        times: dict = {k: [] for k in models}
        refresh, refresh_one_pass = [], []
        for _ in range(3):  # interleaved rounds
            for name, (model, _) in models.items():
                t0 = time.perf_counter()
                if name == "GEM-TD3":  # per 100 env steps: a refresh and 200 gradient steps
                    model.train(gradient_steps=200, batch_size=128)
                    times[name].append((time.perf_counter() - t0) / 100)
                    t1 = time.perf_counter()
                    model.replay_buffer.refresh(model._state_values)
                    refresh.append(time.perf_counter() - t1)
                    blocks, gem_module.FORWARD_BLOCK = gem_module.FORWARD_BLOCK, gem_module.REFRESH_CHUNK
                    t1 = time.perf_counter()  # the same refresh in passes of 16k states (before 2026-12-22)
                    model.replay_buffer.refresh(model._state_values)
                    refresh_one_pass.append(time.perf_counter() - t1)
                    gem_module.FORWARD_BLOCK = blocks
                else:
                    model.train(gradient_steps=steps // 3, batch_size=model.batch_size)
                    times[name].append((time.perf_counter() - t0) / (steps // 3))
        per_step = {k: float(np.mean(v)) for k, v in times.items()}
        out["sizes"][n] = {
            "seconds_per_env_step": per_step,
            "ratio_to_td3": {k: v / per_step["TD3"] for k, v in per_step.items()},
        }
        for key, name in (("emac_episode_write_seconds", "EMAC-DDPG"),
                          ("necsa_critic_episode_write_seconds", "NECSA-critic-DDPG")):  # fmt: skip
            if name in models:
                out["sizes"][n][key] = float(np.median(models[name][1]))
        if refresh:
            out["sizes"][n]["gem_refresh_seconds"] = float(np.median(refresh))
            out["sizes"][n]["gem_refresh_seconds_16k_passes"] = float(np.median(refresh_one_pass))
            flops = n * _gem_flops_per_state(obs_dim, act_dim)  # the target actor and four critics, per state
            rate = _sgemm_rate()
            out["sizes"][n]["gem_refresh_gflop"] = flops / 1e9
            out["sizes"][n]["sgemm_gflops_one_thread"] = rate
            out["sizes"][n]["gem_refresh_over_flop_floor"] = float(np.median(refresh)) / (flops / 1e9 / rate)
        print(n, json.dumps(out["sizes"][n]), flush=True)
    report.mkdir(parents=True, exist_ok=True)
    suffix = "" if set(names) == set(COST_METHODS) else "_" + "_".join(names)
    (report / f"cost{suffix}.json").write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
