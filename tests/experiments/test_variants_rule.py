"""The stage-2 rule of benchmarks/variants.py (pre-registered in BENCHMARKS.md) on made-up reports."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def _variants():
    sys.path.insert(0, str(BENCH))  # variants.py imports benchmarks/_runner.py
    try:
        spec = importlib.util.spec_from_file_location("variants_under_test", BENCH / "variants.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))


def _report(arms: dict[str, tuple[float, float]], iqm: dict[str, float] | None = None) -> dict:
    """arms: method label -> (Hopper mean over curve, Walker2d mean over curve); stage 0 std 10 / 20."""
    table = []
    for method, (hopper, walker) in arms.items():
        stage0 = method == "NECSA-TD3"
        for env, mean, std in (("Hopper-v5", hopper, 10.0), ("Walker2d-v5", walker, 20.0)):
            table.append({"env": env, "method": method, "auc": {"mean": mean, "std": std if stage0 else 1.0, "n": 3}})
    return {"table": table, "aggregates_mean_over_curve": {m: {"iqm": v} for m, v in (iqm or {}).items()}}


def test_rule_both_above_one_clear_and_not():
    v = _variants()
    report = _report(
        {
            "NECSA-TD3": (100.0, 200.0),
            "NECSA-TD3 (form=potential)": (100.5, 200.5),  # above on both, by a hair: helped
            "NECSA-TD3 (backoff=on)": (95.0, 221.0),  # Walker2d above by more than 20, Hopper within 10: helped
            "NECSA-TD3 (prior=1.0)": (89.0, 250.0),  # clear on Walker2d but Hopper below by more than 10: not
            "NECSA-TD3 (projection_dim=8)": (105.0, 190.0),  # above on one by less than its std: not
            "TD3": (0.0, 0.0),
        }
    )
    rows, combine = v.stage2_rule(report)
    helped = {r["setting"]: r["helped"] for r in rows}
    assert helped == {
        "baseline=behaviour": None,  # not in the report: not finished
        "baseline=episode": None,
        "form=potential": True,
        "backoff=on": True,
        "prior=1": False,
        "projection_dim=8": False,
    }
    assert combine == ["form=potential", "backoff=on"]
    text = v._rule_markdown(rows, combine)
    assert "--combine form=potential backoff=on" in text and "provisional: baseline=behaviour" in text


def test_rule_takes_one_baseline_by_iqm_and_waits_for_every_seed():
    v = _variants()
    arms = {
        "NECSA-TD3": (100.0, 200.0),
        "NECSA-TD3 (baseline=behaviour)": (101.0, 201.0),
        "NECSA-TD3 (baseline=episode)": (102.0, 202.0),
    }
    iqm = {"NECSA-TD3 (baseline=behaviour)": 0.09, "NECSA-TD3 (baseline=episode)": 0.08}
    rows, combine = v.stage2_rule(_report(arms, iqm), ["baseline=behaviour", "baseline=episode"])
    assert [r["helped"] for r in rows] == [True, True]
    assert combine == ["baseline=behaviour"]  # both helped; the higher IQM of the curve goes in

    report = _report(arms, iqm)
    report["table"][-1]["auc"]["n"] = 2  # Walker2d baseline=episode has two of three seeds
    rows, combine = v.stage2_rule(report, ["baseline=behaviour", "baseline=episode"])
    assert [r["helped"] for r in rows] == [True, None]
    assert combine == ["baseline=behaviour"]
    assert "no setting helped" in v._rule_markdown(*v.stage2_rule(_report({"NECSA-TD3": (1.0, 1.0)}), ["prior=1"]))


def test_rule_compares_on_stage_one_seeds_once_stage_two_adds_seeds():
    """Stage 2 gives the stage-0 arm seeds 3-4; the rule still compares seeds 0-2 with seeds 0-2."""
    from necsa.experiments.report.runs import Run

    v = _variants()

    def run(env: str, seed: int, label: str, auc: float) -> Run:
        config = {"env": env, "seed": seed, "method": "necsa", "algo": "td3"}
        return Run(Path(f"{env}-{label}-{seed}"), config, np.array([1000, 2000]), np.full(2, auc), 0.0, True, label)

    runs = []
    for env in ("Hopper-v5", "Walker2d-v5"):
        runs += [run(env, s, "NECSA-TD3", 100.0 + s) for s in range(3)]  # seeds 0-2: mean 101, std 1
        runs += [run(env, s, "NECSA-TD3", 1000.0) for s in (3, 4)]  # seeds 3-4 of stage 2
        runs += [run(env, s, "NECSA-TD3 (prior=1.0)", 101.5) for s in range(3)]
    table = v.stage1_table(runs)
    stage0 = next(r["auc"] for r in table if r["method"] == "NECSA-TD3")
    assert stage0["n"] == 3 and stage0["mean"] == 101.0
    rows, combine = v.stage2_rule({"table": table}, ["prior=1"])
    assert rows[0]["helped"] is True and combine == ["prior=1"]  # above on both, on seeds 0-2
