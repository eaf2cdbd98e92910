"""The report's aggregates (rliable): reproducible, a method's figures independent of the others, and
normalised on a scale that means something."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rliable")

from necsa.experiments.report.runs import Run  # noqa: E402
from necsa.experiments.report.statistics import aggregates, normalized_scores  # noqa: E402


def scores(seed: int, shift: float = 0.0) -> np.ndarray:
    """(runs, tasks) normalised scores."""
    return np.random.default_rng(seed).normal(0.5 + shift, 0.2, size=(5, 2))


def test_a_methods_intervals_do_not_depend_on_the_other_methods():
    td3, necsa, other = scores(0), scores(1, 0.1), scores(2, -0.2)
    compare = {"NECSA-TD3": "TD3", "NECSA-TD3 prior=1": "TD3"}
    alone = aggregates({"TD3": td3, "NECSA-TD3": necsa}, reps=300, compare=compare)
    more = {"DDPG": other, "TD3": td3, "NECSA-TD3": necsa, "NECSA-TD3 prior=1": other}
    more = aggregates(more, reps=300, compare=compare)
    for m in ("TD3", "NECSA-TD3"):
        assert more[m] == alone[m]
    pair = "NECSA-TD3 > TD3"
    assert more["probability_of_improvement"][pair] == alone["probability_of_improvement"][pair]
    assert "NECSA-TD3 prior=1 > TD3" in more["probability_of_improvement"]


def test_comparisons_come_from_the_runs_configs_not_their_labels():
    """Each method is compared with its own plain backbone where the report has it (whatever its label
    says), a baseline with settings of its own is no one's reference, and ``against`` compares all with one."""
    from necsa.experiments.report.runs import comparison_title, comparisons

    def run(method: str, algo: str, label: str) -> Run:
        config = {"env": "Hopper-v5", "seed": 0, "method": method, "algo": algo}
        return Run(Path(label), config, np.arange(1, 4) * 1000, np.zeros(3), 0.0, True, label)

    runs = [run("necsa", "td3", "my variant"), run("emac", "td3", "EMAC-TD3 (port)"), run("none", "td3", "TD3"),
            run("emac", "ddpg", "EMAC-DDPG"), run("none", "ddpg", "DDPG (learning_rate=0.001)")]  # fmt: skip
    assert comparisons(runs) == {"my variant": "TD3", "EMAC-TD3 (port)": "TD3"}
    assert comparison_title(runs) == "P(METHOD-X > X)"
    assert comparison_title(runs[:1] + runs[2:3]) == "P(NECSA-X > X)"
    assert comparisons(runs, against="EMAC-DDPG") == {r.label: "EMAC-DDPG" for r in runs if r.label != "EMAC-DDPG"}
    assert comparison_title(runs, "EMAC-DDPG") == "P(X > EMAC-DDPG)"
    with pytest.raises(ValueError, match="--against 'GEM-TD3' is not a method of this report: give one of DDPG"):
        comparisons(runs, against="GEM-TD3")
    s = {r.label: scores(i) for i, r in enumerate(runs)}
    assert list(aggregates(s, reps=50, compare=comparisons(runs))["probability_of_improvement"]) == [
        "my variant > TD3", "EMAC-TD3 (port) > TD3"]  # fmt: skip
    assert "probability_of_improvement" not in aggregates(s, reps=50)  # no comparisons asked: none given


def test_aggregates_are_reproducible_and_bracket_the_point_estimate():
    s, compare = {"TD3": scores(0), "NECSA-TD3": scores(1, 0.1)}, {"NECSA-TD3": "TD3"}
    a, b = aggregates(s, reps=300, compare=compare), aggregates(s, reps=300, compare=compare)
    assert a == b
    assert aggregates(s, reps=300, seed=1)["TD3"]["iqm_ci"] != a["TD3"]["iqm_ci"]  # the seed is used
    for m in s:
        lo, hi = a[m]["iqm_ci"]
        assert lo <= a[m]["iqm"] <= hi and lo < hi
        assert a[m]["mean"] == pytest.approx(float(s[m].mean()))
    p = a["probability_of_improvement"]["NECSA-TD3 > TD3"]
    assert 0.0 <= p["ci"][0] <= p["p"] <= p["ci"][1] <= 1.0


def test_aggregates_leave_numpys_global_generator_as_they_found_it():
    np.random.seed(123)  # noqa: NPY002
    want = np.random.random()  # noqa: NPY002
    np.random.seed(123)  # noqa: NPY002
    aggregates({"TD3": scores(0), "NECSA-TD3": scores(1)}, reps=50)
    assert np.random.random() == want  # noqa: NPY002


def _run(env: str, seed: int, necsa: bool, returns: list[float], random_return: float) -> Run:
    config = {"env": env, "seed": seed, "method": "necsa" if necsa else "none", "algo": "td3"}
    steps = np.arange(1, len(returns) + 1) * 1000
    label = "NECSA-TD3" if necsa else "TD3"
    return Run(Path(f"{env}-{necsa}-{seed}"), config, steps, np.array(returns, float), random_return, True, label)


def test_runs_normalisation_leaves_out_a_task_whose_baseline_is_not_above_random():
    """With ``normalize="runs"`` a baseline that ends below the random return would turn the scale
    upside down (a worse run scoring higher): that task is left out, saying why, the others stay."""
    runs = []
    for s in range(2):
        runs += [_run("Pendulum-v1", s, False, [-900.0, -200.0, -150.0], -1200.0),
                 _run("Pendulum-v1", s, True, [-900.0, -300.0, -250.0], -1200.0),
                 _run("Hopper-v5", s, False, [5.0, 4.0, 3.0], 20.0),  # below random: no scale
                 _run("Hopper-v5", s, True, [5.0, 30.0, 40.0], 20.0)]  # fmt: skip
    scores, tasks, refs = normalized_scores(runs, "runs")
    assert tasks == ["Pendulum-v1"]
    assert "not above the random return" in refs["Hopper-v5"]["skipped"]
    base = np.mean([-900.0, -200.0, -150.0]) + 1200.0
    np.testing.assert_allclose(scores["TD3"][:, 0], 1.0)
    np.testing.assert_allclose(scores["NECSA-TD3"][:, 0], (np.mean([-900.0, -300.0, -250.0]) + 1200.0) / base)


def test_runs_normalisation_leaves_out_a_baseline_that_barely_beats_random():
    """A baseline above random by less than two standard errors of its mean gives no scale: dividing by
    that margin would scale its seeds' noise up (here a return of 30 would score 100 times the baseline's 20.1)."""
    runs = []
    for s, final in enumerate([21.0, 19.0, 20.3]):  # mean 20.1 against random 20.0, standard error 0.6
        runs += [_run("Hopper-v5", s, False, [final] * 3, 20.0), _run("Hopper-v5", s, True, [30.0] * 3, 20.0)]
    scores, tasks, refs = normalized_scores(runs, "runs")
    assert tasks == [] and "within 2.0 standard errors" in refs["Hopper-v5"]["skipped"]
    runs = [r for r in runs if r.config["method"] == "necsa"] + [  # a clear margin: the task is kept
        _run("Hopper-v5", s, False, [final] * 3, 20.0) for s, final in enumerate([26.0, 24.0, 25.3])
    ]
    scores, tasks, refs = normalized_scores(runs, "runs")
    assert tasks == ["Hopper-v5"] and refs["Hopper-v5"]["reference"] == pytest.approx(25.1)
    assert normalized_scores(runs, "anchors")[1] == ["Hopper-v5"]  # the anchors' scale has no such test


def test_each_method_keeps_its_own_seeds():
    """A 5-seed arm beside a 3-seed arm keeps its 5 seeds (the scores are what they are without the
    other arm); an arm with fewer runs on one task is cut to that number on every task."""
    runs = []
    for s in range(5):
        for env in ("Hopper-v5", "Walker2d-v5"):
            runs.append(_run(env, s, False, [10.0 * s, 20.0 * s, 30.0 * s], 0.0))
    alone, _, _ = normalized_scores(runs)
    necsa = [_run(env, s, True, [5.0, 6.0, 7.0 + s], 0.0) for s in range(3) for env in ("Hopper-v5", "Walker2d-v5")]
    necsa = [r for r in necsa if not (r.env == "Walker2d-v5" and r.seed == 2)]  # 3 Hopper, 2 Walker2d runs
    scores, tasks, _ = normalized_scores(runs + necsa)
    assert tasks == ["Hopper-v5", "Walker2d-v5"]
    assert scores["TD3"].shape == (5, 2)
    np.testing.assert_array_equal(scores["TD3"], alone["TD3"])
    assert scores["NECSA-TD3"].shape == (2, 2)  # seeds 0 and 1, in order
    # final returns 6 and 6 1/3 (seeds 0 and 1) on the scale where TD3 seed 1's final return is 20
    np.testing.assert_allclose(scores["NECSA-TD3"][:, 0] / scores["TD3"][1, 0], [6.0 / 20.0, (6.0 + 1 / 3) / 20.0])


def test_atari_scores_are_normalised_from_the_published_random_score():
    """An Atari run's own random episodes are lives with clipped rewards: the zero is the game's random score."""
    runs = [_run("ALE/Qbert-v5", s, necsa, [400.0, 500.0, 600.0], random_return=0.5)
            for s in range(3) for necsa in (True, False)]  # fmt: skip
    scores, tasks, refs = normalized_scores(runs, normalize="runs")
    assert refs["ALE/Qbert-v5"] == {"random": 163.9, "reference": 500.0,
                                    "baselines": {"NECSA-TD3": "TD3", "TD3": "TD3"},
                                    "references": {"NECSA-TD3": 500.0, "TD3": 500.0}}  # fmt: skip
    assert np.allclose(scores["TD3"], 1.0)  # (the helper labels the runs as TD3)


def test_one_run_per_task_shows_no_spread_and_no_interval():
    """A std over one seed is 0 and a bootstrap over one run per task repeats it: the tables say the
    mean alone and that there is no interval, instead of ``+- 0.0`` and ``[x, x]``."""
    from necsa.experiments.report.tables import aggregates_markdown, pm

    assert pm({"n": 1, "mean": 862.4, "std": 0.0}) == "862.4"
    assert pm({"n": 3, "mean": 862.4, "std": 10.0}) == "862.4 +- 10.0"
    s = {"TD3": scores(0), "GEM-TD3": scores(1)[:1]}
    agg = aggregates(s, reps=100, compare={"GEM-TD3": "TD3"})
    assert agg["probability_of_improvement"]["GEM-TD3 > TD3"]["runs_per_task"] == 1
    md = aggregates_markdown(agg, s, "final return", ["A", "B"])
    gem = next(line for line in md.splitlines() if line.startswith("| GEM-TD3 |"))
    td3 = next(line for line in md.splitlines() if line.startswith("| TD3 |"))
    assert gem.count("(1 run per task: no interval)") == 2 and "[" not in gem
    assert td3.count("[") == 2
    p_line = md.split("P(GEM-TD3 > TD3) = ")[1].splitlines()[0]
    assert p_line.endswith("(GEM-TD3 has 1 run per task: no interval)")  # TD3 has more: the line says which
    one = {"TD3": scores(0)[:1], "GEM-TD3": scores(1)[:1]}
    md = aggregates_markdown(aggregates(one, reps=100, compare={"GEM-TD3": "TD3"}), one, "final return", ["A", "B"])
    assert md.split("P(GEM-TD3 > TD3) = ")[1].splitlines()[0].endswith(" (1 run per task: no interval)")


def test_a_method_on_fewer_tasks_gets_the_common_aggregate_and_the_others_keep_their_wider_one():
    """An arm run on one task narrows the tasks every method has to that one; the methods with both
    tasks keep an aggregate over both beside it (the figures they had before the arm came in), and
    the report says which methods each aggregate leaves out."""
    from necsa.experiments.report.statistics import wider_task_sets

    runs = [_run(env, s, necsa, [100.0 * s + 50.0 * necsa + 10.0 * (env == "Walker2d-v5")] * 3, 0.0)
            for s in range(3) for env in ("Hopper-v5", "Walker2d-v5") for necsa in (True, False)]  # fmt: skip
    before, tasks, _ = normalized_scores(runs)
    assert tasks == ["Hopper-v5", "Walker2d-v5"] and wider_task_sets(runs) == []
    arm = []
    for s in range(3):
        r = _run("Hopper-v5", s, True, [500.0] * 3, 0.0)
        r.label = "NECSA-TD3 (order=1)"
        arm.append(r)
    common, tasks, refs = normalized_scores(runs + arm)
    assert tasks == ["Hopper-v5"] and set(common) == {"TD3", "NECSA-TD3", "NECSA-TD3 (order=1)"}
    assert "none of NECSA-TD3 (order=1)" in refs["Walker2d-v5"]["skipped"]
    assert wider_task_sets(runs + arm) == [["Hopper-v5", "Walker2d-v5"]]
    wide, tasks, _ = normalized_scores(runs + arm, tasks=["Hopper-v5", "Walker2d-v5"])
    assert tasks == ["Hopper-v5", "Walker2d-v5"] and set(wide) == {"TD3", "NECSA-TD3"}
    for m in wide:
        np.testing.assert_array_equal(wide[m], before[m])
    # a wider set only one method covers is no comparison: no aggregate over it
    lone = [_run(env, s, True, [7.0] * 3, 0.0) for s in range(2) for env in ("Hopper-v5", "Walker2d-v5")]
    for r in lone:
        r.label = "NECSA-TD3 (grid=9)"
    assert wider_task_sets(arm + lone + [r for r in runs if r.env == "Hopper-v5"]) == []


def test_report_writes_the_wider_aggregates_and_says_what_each_leaves_out(tmp_path):
    from necsa.experiments.report import _aggregate_block, _aggregates_markdown
    from necsa.experiments.report.runs import comparisons
    from necsa.experiments.report.statistics import wider_task_sets

    runs = [_run(env, s, necsa, [100.0 * s + 50.0 * necsa] * 3, 0.0)
            for s in range(3) for env in ("Hopper-v5", "Walker2d-v5") for necsa in (True, False)]  # fmt: skip
    arm = [_run("Hopper-v5", s, True, [500.0] * 3, 0.0) for s in range(3)]
    for r in arm:
        r.label = "NECSA-TD3 (order=1)"
    (tasks,) = wider_task_sets(runs + arm)
    block, figures = _aggregate_block(runs + arm, "anchors", 100, comparisons(runs + arm, "TD3"), "", tmp_path, tasks)
    assert [p.name for p in figures] == ["aggregates_Hopper-v5_Walker2d-v5.png",
                                         "aggregates_mean_over_curve_Hopper-v5_Walker2d-v5.png",
                                         "iqm_over_steps_Hopper-v5_Walker2d-v5.png"]  # fmt: skip
    assert set(block["iqm_over_steps"]) == {"TD3", "NECSA-TD3"}
    assert all(p.is_file() for p in figures)
    assert list(block["final"]["probability_of_improvement"]) == ["NECSA-TD3 > TD3"]
    md = _aggregates_markdown(block, "anchors")
    assert "## Aggregates over Hopper-v5, Walker2d-v5 (normalised final return, anchors)" in md
    assert "NECSA-TD3 (order=1)" not in md
    # against a method that lacks one of the tasks: no probabilities there, rather than other pairs
    against = comparisons(runs + arm, "NECSA-TD3 (order=1)")
    block, _ = _aggregate_block(runs + arm, "anchors", 100, against, "", tmp_path, tasks)
    assert "probability_of_improvement" not in block["final"] and "TD3" in block["final"]


def test_iqm_over_steps_is_the_iqm_of_the_normalised_returns_at_each_step(tmp_path):
    """rliable's sample-efficiency curve: at each evaluation step, the IQM over runs and tasks of the
    returns normalised as the aggregates are, on the same runs (a method's smallest count per task)."""
    from rliable import metrics

    from necsa.experiments.report.plots import plot_iqm_over_steps
    from necsa.experiments.report.statistics import iqm_over_steps, normalized_curves

    rng = np.random.default_rng(0)
    runs = [_run(env, s, necsa, list(rng.normal(100.0 * (1 + necsa), 30.0, size=4).cumsum()), 10.0)
            for s in range(4) for env in ("Hopper-v5", "Walker2d-v5") for necsa in (True, False)]  # fmt: skip
    runs = [r for r in runs if not (r.label == "NECSA-TD3" and r.env == "Walker2d-v5" and r.seed == 3)]
    scores, tasks, refs = normalized_scores(runs)
    curves = normalized_curves(runs, tasks, refs)
    steps, x = curves["NECSA-TD3"]
    assert steps.tolist() == [1000, 2000, 3000, 4000] and x.shape == (3, 2, 4)  # seeds 0-2 on both tasks
    assert curves["TD3"][1].shape == (4, 2, 4)
    got = iqm_over_steps(curves, reps=200)
    for m in ("TD3", "NECSA-TD3"):
        c = got[m]
        want = [metrics.aggregate_iqm(curves[m][1][..., i]) for i in range(4)]
        np.testing.assert_allclose(c["iqm"], want, rtol=1e-12)
        assert all(lo <= p <= hi for lo, p, hi in zip(c["lo"], c["iqm"], c["hi"], strict=True))
    # on the aggregates' scale: each task's returns as (return - random) / (reference - random)
    for j, e in enumerate(tasks):
        raw = np.array([r.returns[-1] for r in sorted(runs, key=lambda r: r.seed) if r.env == e and r.label == "TD3"])
        scale = refs[e]["reference"] - refs[e]["random"]
        np.testing.assert_allclose(curves["TD3"][1][:, j, -1], (raw - refs[e]["random"]) / scale)
    assert iqm_over_steps(curves, reps=200) == got  # reproducible
    (path,) = plot_iqm_over_steps(got, tasks, tmp_path, "iqm_over_steps")
    assert path.is_file() and path.stat().st_size > 0


def test_runs_normalisation_scales_each_method_by_its_own_backbone():
    """Red-team D49: the reference was the mean of every plain run of a task, of any backbone (TD3 shown at
    0.763 and DDPG at 1.237 of "their baseline"), and a gap between backbones could drop the task as noise."""

    def run(method: str, algo: str, seed: int, final: float) -> Run:
        label = {("none", "td3"): "TD3", ("none", "ddpg"): "DDPG", ("necsa", "td3"): "NECSA-TD3",
                 ("emac", "ddpg"): "EMAC-DDPG"}[(method, algo)]  # fmt: skip
        config = {"env": "Hopper-v5", "seed": seed, "method": method, "algo": algo}
        return Run(Path(f"{label}-{seed}"), config, np.array([1000, 2000, 3000]), np.full(3, final), 0.0, True, label)

    runs = []
    for s, noise in enumerate([-1.0, 0.0, 1.0]):
        runs += [run("none", "td3", s, 10.0 + noise), run("none", "ddpg", s, 200.0 + noise),
                 run("necsa", "td3", s, 20.0 + noise), run("emac", "ddpg", s, 400.0 + noise)]  # fmt: skip
    scores, tasks, refs = normalized_scores(runs, "runs")
    assert tasks == ["Hopper-v5"]
    assert refs["Hopper-v5"]["baselines"] == {"DDPG": "DDPG", "EMAC-DDPG": "DDPG", "NECSA-TD3": "TD3", "TD3": "TD3"}
    assert refs["Hopper-v5"]["references"]["EMAC-DDPG"] == pytest.approx(200.0)
    np.testing.assert_allclose(scores["TD3"].mean(), 1.0)
    np.testing.assert_allclose(scores["DDPG"].mean(), 1.0)
    np.testing.assert_allclose(scores["NECSA-TD3"].mean(), 2.0)
    np.testing.assert_allclose(scores["EMAC-DDPG"].mean(), 2.0)
    alone = [r for r in runs if r.label != "DDPG"]  # EMAC-DDPG's backbone has no runs: no scale for it
    _, tasks, refs = normalized_scores(alone, "runs")
    assert tasks == [] and "no baseline runs of the backbone of EMAC-DDPG" in refs["Hopper-v5"]["skipped"]
