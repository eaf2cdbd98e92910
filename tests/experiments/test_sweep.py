"""`necsa sweep` and `necsa report`: a small sweep locally and on Ray, a killed sweep, the report's numbers."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from necsa.cli import main
from necsa.experiments.report import load_runs, parse_budgets, summarize, write_report
from necsa.experiments.sweep import expand, parse_seeds, parse_setting, run_sweep

FIXED = dict(
    steps=600,
    learning_starts=200,
    eval_every=200,
    eval_episodes=2,
    hidden_sizes=(32, 32),
    batch_size=64,
    checkpoint_every=200,
)


def test_parsing():
    assert parse_seeds("0-2,7") == [0, 1, 2, 7]
    assert parse_setting("order=1,3") == ("order", [1, 3])
    assert parse_setting("hidden-sizes=64x64") == ("hidden_sizes", [(64, 64)])
    assert parse_setting("epsilon=0.1,none") == ("epsilon", [0.1, None])
    assert parse_budgets("50k,1m,2000") == [50_000, 1_000_000, 2000]
    for bad, message in [
        ("order", "write --set NAME=V1,V2"),
        ("grdi=3", "unknown setting 'grdi'"),
        ("order=a", "not a valid"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_setting(bad)
    with pytest.raises(ValueError, match="give each seed once"):
        parse_seeds("1,1")


def test_expand_names_and_shares_baselines(tmp_path):
    configs = expand(tmp_path, ["Hopper-v5"], methods=["necsa", "none"], seeds=[0, 1], grid={"order": [1, 3]}, steps=10)
    names = [os.path.basename(c.out) for c in configs]
    assert names == [
        "Hopper-v5-necsa-td3-order=1-0",
        "Hopper-v5-td3-0",
        "Hopper-v5-necsa-td3-order=1-1",
        "Hopper-v5-td3-1",
        "Hopper-v5-necsa-td3-order=3-0",
        "Hopper-v5-necsa-td3-order=3-1",
    ]  # the baseline does not depend on the order: run once per seed
    assert all(c.steps == 10 for c in configs)
    with pytest.raises(ValueError, match="--epsilon must be"):
        expand(tmp_path, ["Hopper-v5"], grid={"epsilon": [-1.0]})


def _eval_means(run):
    with open(run / "eval.csv") as f:
        return [float(r["mean"]) for r in csv.DictReader(f)]


def test_local_sweep_then_report(tmp_path):
    out = tmp_path / "sweep"
    configs = expand(out, ["InvertedPendulum-v5"], methods=["necsa", "none"], seeds=[0, 1], **FIXED)
    result = run_sweep(configs, workers=2, progress=False)
    assert result.count("finished") == 4 and not result.failed
    again = run_sweep(configs, workers=2, progress=False)
    assert again.count("skipped") == 4  # finished runs are not run again

    report = write_report(out, tmp_path / "report", at=[400], reps=200)
    cells = {c["method"]: c for c in report["table"]}
    assert set(cells) == {"NECSA-TD3", "TD3"} and all(len(c["seeds"]) == 2 for c in cells.values())
    # one cell by hand: TD3's final return = mean over seeds of the mean of the last 3 evaluations
    finals = [np.mean(_eval_means(out / f"InvertedPendulum-v5-td3-{s}")[-3:]) for s in (0, 1)]
    assert cells["TD3"]["final"]["mean"] == pytest.approx(np.mean(finals))
    assert cells["TD3"]["final"]["std"] == pytest.approx(np.std(finals, ddof=1))
    at400 = [_eval_means(out / f"InvertedPendulum-v5-necsa-td3-{s}")[1] for s in (0, 1)]
    assert cells["NECSA-TD3"]["at"]["400"]["mean"] == pytest.approx(np.mean(at400))
    curves = np.array([_eval_means(out / f"InvertedPendulum-v5-necsa-td3-{s}") for s in (0, 1)])
    assert cells["NECSA-TD3"]["max"]["mean"] == pytest.approx(curves.mean(axis=0).max())
    assert report["aggregates"]["NECSA-TD3"]["runs_per_task"] == 2
    assert "NECSA-TD3 > TD3" in report["aggregates"]["probability_of_improvement"]
    (density,) = report["visit_density"]
    assert density["method"] == "NECSA-TD3" and density["order"] == 3 and density["runs"] == 2
    from necsa import Necsa

    runs = [out / f"InvertedPendulum-v5-necsa-td3-{s}" for s in (0, 1)]
    memories = [Necsa.load(r / "necsa_memory.npz").memory for r in runs]
    hists = [m.visit_histogram() for m in memories]
    for r, h in zip(runs, hists, strict=True):  # the summary records the memory's visit density
        assert json.loads((r / "summary.json").read_text())["visits"] == h.tolist()
    assert density["histogram"] == np.mean(hists, axis=0).tolist()
    assert density["patterns"] == pytest.approx(np.mean([len(m) for m in memories]))
    for r in runs:  # committed records keep no memory: the report rebuilds the density from the summaries
        (r / "necsa_memory.npz").unlink()
    again = write_report(out, tmp_path / "report2", at=[400], reps=200)
    assert again["visit_density"] == report["visit_density"]
    for name in report["figures"]:
        assert (tmp_path / "report" / name).stat().st_size > 1000
    want = {"curves_InvertedPendulum-v5.png", "aggregates.png", "aggregates_mean_over_curve.png", "iqm_over_steps.png"}
    assert want | {"performance_profile.png"} <= set(report["figures"])
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| InvertedPendulum-v5 | TD3 | 2 |" in md

    # several roots (run directories, counted per parent in the header) and another method as the reference
    dirs = sorted(out.glob("InvertedPendulum-v5-*"))
    picked = write_report(dirs, tmp_path / "report3", at=[400], reps=200, against="NECSA-TD3")
    assert picked["runs"] == 4 and picked["table"] == report["table"]
    assert list(picked["aggregates"]["probability_of_improvement"]) == ["TD3 > NECSA-TD3"]
    assert (tmp_path / "report3" / "report.md").read_text().startswith(f"# NECSA report: 4 run directories in {out}\n")
    with pytest.raises(ValueError, match="NECSA-DQN"):
        write_report(dirs, tmp_path / "report4", reps=200, against="NECSA-DQN")


def test_sweep_ablation_report_and_failed_run(tmp_path, capsys):
    out = tmp_path / "abl"
    argv = ["sweep", "--env", "InvertedPendulum-v5", "--necsa", "on", "--seeds", "0", "--set", "order=1,2"]
    argv += ["--steps", "400", "--learning-starts", "200", "--eval-every", "200", "--out", str(out), "--quiet"]
    # a run directory that already holds another run fails alone; the other runs go on
    clash = out / "InvertedPendulum-v5-necsa-td3-order=2-0"
    clash.mkdir(parents=True)
    (clash / "config.json").write_text(json.dumps({"env": "InvertedPendulum-v5", "steps": 5}))
    assert main(argv + ["--workers", "2"]) == 1
    err = (clash / "error.txt").read_text()
    assert "holds a run with other settings" in err
    assert (out / "InvertedPendulum-v5-necsa-td3-order=1-0" / "summary.json").exists()
    assert "failed: " in capsys.readouterr().out
    (clash / "config.json").unlink()
    assert main(argv) == 0
    report = write_report(out, tmp_path / "rep", reps=100)
    assert [a["setting"] for a in report["ablations"]] == ["order"]
    assert [p["value"] for p in report["ablations"][0]["points"]] == [1, 2]
    density = {d["method"]: d["order"] for d in report["visit_density"]}  # one row per method, not pooled
    assert density == {"NECSA-TD3 (order=1)": 1, "NECSA-TD3 (order=2)": 2}
    assert sorted(c["method"] for c in report["table"]) == ["NECSA-TD3 (order=1)", "NECSA-TD3 (order=2)"]


def test_killed_sweep_resumes(tmp_path):
    out = tmp_path / "killed"
    argv = [
        sys.executable,
        "-m",
        "necsa.cli",
        "sweep",
        "--env",
        "InvertedPendulum-v5",
        "--seeds",
        "0",
        "--out",
        str(out),
    ]
    argv += [
        "--steps",
        "1500",
        "--learning-starts",
        "200",
        "--eval-every",
        "300",
        "--checkpoint-every",
        "300",
        "--quiet",
    ]
    proc = subprocess.Popen(argv, start_new_session=True)
    deadline = time.monotonic() + 120
    while not list(out.glob("*/checkpoints/step-*/state.json")) and time.monotonic() < deadline:
        assert proc.poll() is None, "the sweep ended before any checkpoint"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its runs, as when a machine goes down
    proc.wait()
    assert not all((d / "summary.json").exists() for d in out.iterdir())
    configs = expand(
        out, ["InvertedPendulum-v5"], seeds=[0], steps=1500, learning_starts=200, eval_every=300, checkpoint_every=300
    )
    result = run_sweep(configs, workers=2, progress=False)
    assert not result.failed
    for c in configs:
        steps = [int(r["step"]) for r in csv.DictReader(open(os.path.join(c.out, "eval.csv")))]
        assert steps == [300, 600, 900, 1200, 1500]  # no duplicated or missing evaluation rows

    resumed = [(c, json.loads((c.run_dir / "summary.json").read_text())["resumed_at"]) for c in configs]
    assert any(at for _, at in resumed)
    for c, at in resumed:  # the library's message, shown by the run's worker process in its log
        if at:
            log = (c.run_dir / "log.txt").read_text()
            assert f"necsa: {c.run_dir}: resuming from its checkpoint at step {at[0]}\n" in log, log


def test_ray_sweep(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "ray"
        configs = expand(
            out, ["InvertedPendulum-v5"], methods=["necsa", "none"], seeds=[0, 1], **dict(FIXED, steps=400)
        )
        result = run_sweep(configs, ray_address="auto", progress=False)
        assert result.count("finished") == 4, result.status
        assert run_sweep(configs, ray_address="auto", progress=False).count("skipped") == 4
    finally:
        ray.shutdown()
    runs = load_runs(out)
    assert sorted(r.label for r in runs) == ["NECSA-TD3", "NECSA-TD3", "TD3", "TD3"]
    assert all(len(r.steps) == 2 for r in runs)
    assert [len(c.seeds) for c in summarize(runs)] == [2, 2]


def test_sweep_file(tmp_path, capsys):
    spec = tmp_path / "sweep.toml"
    spec.write_text(
        'env = ["Hopper-v5", "Walker2d-v5"]\nseeds = "0-1"\nnecsa = ["on"]\nsteps = 1000\n'
        f'out = "{tmp_path / "s"}"\n[set]\ngrid = [4, 6]\n[fixed]\neval_every = 500\n'
    )
    assert main(["sweep", "--file", str(spec), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == "8 runs" and lines[0].endswith("Hopper-v5-necsa-td3-grid=4-0")
    spec.write_text('env = "Hopper-v5"\nout = "x"\nseed = 3\n')
    assert main(["sweep", "--file", str(spec), "--dry-run"]) == 2
    assert "unknown keys seed" in capsys.readouterr().err
