"""Per-task NECSA settings for the paper's MuJoCo tasks and Atari games, with their sources (SPEC section 8).

``authors`` (the default) are the effective values of the authors' code (lizhuo-1994/NECSA,
``scripts/*``), with their hidden factor 10 folded into epsilon (SPEC section 6). ``paper`` are the
values stated in the paper's text. Tasks are the Gymnasium v5 versions of the authors' v2/v3 tasks
and ``ALE/<Game>-v5`` for the authors' ``<Game>NoFrameskip-v4``. Atari runs abstract hidden
features in [0, 1] (``obs_bound`` does not apply), projected from 64 to 24 dimensions; DMControl
runs (``dm_control/<domain>-<task>-v0``, DrQ-v2) the actor trunk's 50 features in [-1, 1], projected to 24.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "DMC_TASKS",
    "PRESETS",
    "TaskPreset",
    "get_preset",
]


@dataclass(frozen=True)
class TaskPreset:
    grid: int
    obs_bound: float  # observations bounded by +-obs_bound on every dimension
    projection_dim: int | None
    epsilon: tuple[float, float, float]  # effective epsilon for order m = 1, 2, 3
    source: str
    order: int = 3  # the default order m
    # initial return range of the scores (SPEC 8): the authors' code starts at [0, 1000] for MuJoCo and
    # [0, 1] for Atari and only widens it; None (the paper's text) normalises by the returns seen
    score_range: tuple[float, float] | None = None
    # how the projection is drawn and bounded (SPEC 2): the paper's "gaussian", or the DrQ-v2 fork's "uniform"
    projection_rule: str = "gaussian"

    def epsilon_for(self, order: int) -> float:
        return self.epsilon[min(order, 3) - 1]


_MUJOCO_RANGE = (0.0, 1000.0)  # the authors' MuJoCo code: return range starts at [0, 1000]
_ATARI_RANGE = (0.0, 1.0)  # the authors' Atari code: [0, 1] (clipped rewards per life)

# task -> {"authors": preset, "paper": preset}
PRESETS: dict[str, dict[str, TaskPreset]] = {
    "Hopper-v5": {
        "authors": TaskPreset(
            5, 10.0, None, (1.0, 1.0, 1.0), "authors' scripts, Hopper-v3 (SPEC 8)", score_range=_MUJOCO_RANGE
        ),
        "paper": TaskPreset(10, 10.0, None, (0.2, 0.2, 0.2), "paper text: N=10, eps 0.2 (SPEC 8)"),
    },
    "Walker2d-v5": {
        "authors": TaskPreset(
            5, 10.0, None, (2.0, 2.0, 2.0), "authors' scripts, Walker2d-v3 (SPEC 8)", score_range=_MUJOCO_RANGE
        ),
        "paper": TaskPreset(5, 10.0, None, (0.2, 0.2, 0.2), "paper text: N=5, eps 0.2 (SPEC 8)"),
    },
    "HalfCheetah-v5": {
        "authors": TaskPreset(
            6, 6.0, None, (2.0, 2.0, 4.0), "authors' scripts, HalfCheetah-v3 (SPEC 8)", score_range=_MUJOCO_RANGE
        ),
        "paper": TaskPreset(5, 6.0, None, (0.2, 0.2, 0.2), "paper text: N=5, eps 0.2 (SPEC 8)"),
    },
    "Ant-v5": {
        "authors": TaskPreset(
            6, 6.0, 24, (0.5, 1.0, 1.0), "authors' scripts, Ant-v3, projection 24 (SPEC 8)", score_range=_MUJOCO_RANGE
        ),
        "paper": TaskPreset(5, 6.0, 24, (0.2, 0.2, 0.2), "paper text: N=5, eps 0.2 (SPEC 8)"),
    },
    "Humanoid-v5": {
        "authors": TaskPreset(
            6,
            6.0,
            24,
            (2.0, 2.0, 3.0),
            "authors' scripts, Humanoid-v3, projection 24 (SPEC 8)",
            score_range=_MUJOCO_RANGE,
        ),
        "paper": TaskPreset(5, 6.0, 24, (0.2, 0.2, 0.2), "paper text: N=5, eps 0.2 (SPEC 8)"),
    },
    "Swimmer-v5": {
        "authors": TaskPreset(
            10, 6.0, None, (1.0, 1.0, 1.0), "authors' scripts, Swimmer-v3 (SPEC 8)", score_range=_MUJOCO_RANGE
        ),
        "paper": TaskPreset(10, 6.0, None, (0.15, 0.15, 0.15), "paper text: N=10, eps 0.15 (SPEC 8)"),
    },
    "Reacher-v5": {
        "authors": TaskPreset(
            10, 6.0, None, (1.0, 1.0, 1.0), "authors' scripts, Reacher-v2 (SPEC 8)", score_range=_MUJOCO_RANGE
        ),
        "paper": TaskPreset(5, 6.0, None, (0.2, 0.2, 0.2), "paper text: N=5, eps 0.2 (SPEC 8)"),
    },
    "InvertedPendulum-v5": {
        "authors": TaskPreset(
            10, 10.0, None, (1.0, 1.0, 1.0), "authors' scripts, InvertedPendulum-v2 (SPEC 8)", score_range=_MUJOCO_RANGE
        ),
        "paper": TaskPreset(5, 10.0, None, (0.2, 0.2, 0.2), "paper text: N=5, eps 0.2 (SPEC 8)"),
    },
    "InvertedDoublePendulum-v5": {
        "authors": TaskPreset(
            10,
            10.0,
            None,
            (1.0, 1.0, 1.0),
            "authors' scripts, InvertedDoublePendulum-v2 (SPEC 8)",
            score_range=_MUJOCO_RANGE,
        ),
        "paper": TaskPreset(5, 10.0, None, (0.2, 0.2, 0.2), "paper text: N=5, eps 0.2 (SPEC 8)"),
    },
}


_ATARI_AUTHORS = "authors' Rainbow scripts: grid 6, 64 -> 24, m = 1/2/3 with epsilon 0.1/0.5/1.0 (SPEC 8)"
_ATARI_PAPER = "paper text: grid 5, epsilon 0.1 for all Atari games (SPEC 8)"
for _game in ("Alien", "Breakout", "Enduro", "MsPacman", "Qbert", "SpaceInvaders"):
    PRESETS[f"ALE/{_game}-v5"] = {
        "authors": TaskPreset(
            6,
            1.0,
            24,
            (0.1, 0.5, 1.0),
            _ATARI_AUTHORS + (", Alien m = 1" if _game == "Alien" else ""),
            order=1 if _game == "Alien" else 3,
            score_range=_ATARI_RANGE,
        ),
        "paper": TaskPreset(5, 1.0, 24, (0.1, 0.1, 0.1), _ATARI_PAPER, order=1 if _game == "Alien" else 3),
    }


# DMControl from pixels with DrQ-v2 (SPEC 8): the paper's three tasks and four more of DrQ-v2's suite. The
# actor trunk's 50 features in [-1, 1] are projected to 24 dimensions; the authors' DrQ-v2 fork
# (lizhuo-1994/drqv2_necsa, abstracter.py) draws the projection from U(-1, 1) and bounds it by the signed
# column sums (projection_rule "uniform", SPEC 2), starts the score range at [0, 1] and widens it; the
# paper's text gives no values for these tasks, so the `paper` preset keeps the paper's Gaussian projection
# with interval bounds and the range seen
DMC_TASKS = ("cartpole-balance", "hopper-stand", "walker-walk",  # the paper's
             "cartpole-swingup", "cheetah-run", "finger-spin", "reacher-easy")  # fmt: skip
_DMC = "authors' DrQ-v2 fork: m = 3, grid 5, 50 -> 24 by U(-1, 1), signed-column-sum bounds, epsilon 1.0 (SPEC 8)"
_DMC_PAPER = "m = 3, grid 5, 50 -> 24 (the paper's Gaussian, interval bounds), epsilon 1.0, the range seen (SPEC 8)"
for _task in DMC_TASKS:
    PRESETS[f"dm_control/{_task}-v0"] = {
        "authors": TaskPreset(5, 1.0, 24, (1.0, 1.0, 1.0), _DMC, score_range=(0.0, 1.0), projection_rule="uniform"),
        "paper": TaskPreset(5, 1.0, 24, (1.0, 1.0, 1.0), _DMC_PAPER),
    }


def get_preset(env_id: str, preset: str = "authors") -> TaskPreset | None:
    """The preset of a task, or ``None`` for a task without one. Unknown preset names are an error."""
    if preset not in ("authors", "paper"):
        raise ValueError(f"unknown preset {preset!r}: use 'authors' (default) or 'paper'")
    table = PRESETS.get(env_id)
    return None if table is None else table[preset]
