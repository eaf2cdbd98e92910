"""The report's aggregates (rliable): reproducible, and a method's figures independent of the others."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rliable")

from necsa.experiments.report.statistics import aggregates  # noqa: E402


def scores(seed: int, shift: float = 0.0) -> np.ndarray:
    """(runs, tasks) normalised scores."""
    return np.random.default_rng(seed).normal(0.5 + shift, 0.2, size=(5, 2))


def test_a_methods_intervals_do_not_depend_on_the_other_methods():
    td3, necsa, other = scores(0), scores(1, 0.1), scores(2, -0.2)
    alone = aggregates({"TD3": td3, "NECSA-TD3": necsa}, reps=300)
    more = aggregates({"DDPG": other, "TD3": td3, "NECSA-TD3": necsa, "NECSA-TD3 prior=1": other}, reps=300)
    for m in ("TD3", "NECSA-TD3"):
        assert more[m] == alone[m]
    pair = "NECSA-TD3 > TD3"
    assert more["probability_of_improvement"][pair] == alone["probability_of_improvement"][pair]
    assert "NECSA-TD3 prior=1 > TD3" in more["probability_of_improvement"]


def test_aggregates_are_reproducible_and_bracket_the_point_estimate():
    s = {"TD3": scores(0), "NECSA-TD3": scores(1, 0.1)}
    a, b = aggregates(s, reps=300), aggregates(s, reps=300)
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
