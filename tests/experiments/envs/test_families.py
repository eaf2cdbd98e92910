"""Env families (issue 37, item 4): each family is one class, and nothing outside ``envs/`` tests an id."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from necsa.experiments.envs import AtariGames, DMControlTasks, GymnasiumTasks, family

SRC = Path(__file__).resolve().parents[3] / "src" / "necsa"


@pytest.mark.parametrize(("env_id", "kind", "pixels"), [
    ("Hopper-v5", GymnasiumTasks, None),
    ("Pendulum-v1", GymnasiumTasks, None),
    ("ALE/MsPacman-v5", AtariGames, "Atari"),
    ("dm_control/cartpole-balance-v0", DMControlTasks, "DMControl"),
])  # fmt: skip
def test_each_id_belongs_to_one_family(env_id, kind, pixels):
    f = family(env_id)
    assert type(f) is kind and f.pixels == pixels
    assert (f.default_mode == "hidden") == (pixels is not None)


def test_a_family_gives_its_evaluation_and_its_zero():
    assert family("ALE/MsPacman-v5").random_score("ALE/MsPacman-v5") == 307.3  # the published random score
    assert family("ALE/MsPacman-v5").eval_epsilon == 0.005
    assert family("Hopper-v5").random_score("Hopper-v5") is None  # the runs' own random episodes
    assert family("Hopper-v5").eval_epsilon is None
    with pytest.raises(ValueError, match="unknown Atari game"):
        family("ALE/NoSuchGame-v5").check_id("ALE/NoSuchGame-v5")
    with pytest.raises(ValueError, match="unknown env 'NoSuchTask-v5'"):
        family("NoSuchTask-v5").make("NoSuchTask-v5")


def test_nothing_outside_envs_tests_an_env_id_for_its_family():
    """A new family is one class in ``envs/``: code elsewhere asks :func:`family`, never the id."""
    pattern = re.compile(r"\bis_atari\b|\bis_dmc\b|startswith\(\"(ALE|dm_control)")
    found = [f"{p.relative_to(SRC)}:{i}" for p in SRC.rglob("*.py") if "envs" not in p.relative_to(SRC).parts[:2]
             for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]  # fmt: skip
    assert found == []
