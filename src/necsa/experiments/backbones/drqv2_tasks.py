"""DrQ-v2's settings and its own per-task table, read by ``TrainConfig`` without importing torch.

``backbones/drqv2.py`` is the learner; this module is what it runs each DMControl task with.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from necsa.experiments.settings import ReplaySettings

if TYPE_CHECKING:
    from necsa.experiments.config import TrainConfig

__all__ = ["DRQV2_DIFFICULTY", "DRQV2_SCHEDULES", "DrQv2Settings", "drqv2_settings"]

Schedule = Literal["official", "fork"]

# DrQ-v2's own per-task settings (facebookresearch/drqv2 at c0c650b, cfgs/task/*.yaml; the NECSA fork keeps
# them): each task's difficulty sets its exploration schedule and budget; walker tasks use n-step 1 and
# batch 512, humanoid lr 8e-5. Counted in frames (action repeat 2: their agent steps x 2).
DRQV2_DIFFICULTY = {
    **dict.fromkeys(("cartpole-balance", "cartpole-balance-sparse", "cartpole-swingup", "cartpole-swingup-sparse",
                     "cup-catch", "finger-spin", "hopper-stand", "pendulum-swingup", "walker-stand",
                     "walker-walk"), "easy"),
    **dict.fromkeys(("acrobot-swingup", "cheetah-run", "finger-turn-easy", "finger-turn-hard", "hopper-hop",
                     "quadruped-run", "quadruped-walk", "reacher-easy", "reacher-hard", "walker-run"), "medium"),
    **dict.fromkeys(("humanoid-stand", "humanoid-walk", "humanoid-run"), "hard"),
}  # fmt: skip
# schedule -> difficulty -> (frames over which the exploration std falls linearly 1.0 -> 0.1, the frame budget).
# "official": DrQ-v2's easy linear(1.0,0.1,100000), medium 500000, hard 2000000 agent steps and 1.1M / 3.1M /
# 30.1M frames; "fork": the NECSA fork's linear(1.0,0.1,500000) and 500k frames on every task (its std is
# still 0.55 at the end), which the paper's DrQ-v2 baseline ran with
DRQV2_SCHEDULES = {
    "official": {"easy": (200_000, 1_100_000), "medium": (1_000_000, 3_100_000), "hard": (4_000_000, 30_100_000)},
    "fork": dict.fromkeys(("easy", "medium", "hard"), (1_000_000, 500_000)),
}


def drqv2_settings(env_id: str, schedule: str) -> dict:
    """DrQ-v2's per-task backbone settings for a ``dm_control/<domain>-<task>-v0`` id under a schedule:
    ``exploration_steps`` (frames), the schedule's ``budget`` (frames) and the task's overrides
    (walker: ``n_steps`` 1, ``batch_size`` 512; humanoid: ``learning_rate`` 8e-5). A task outside
    DrQ-v2's suite counts as easy."""
    if schedule not in DRQV2_SCHEDULES:
        raise ValueError(f"--schedule must be one of {', '.join(DRQV2_SCHEDULES)}, got {schedule!r}")
    from necsa.experiments.envs.dmc import parse_dmc_id  # (on use: envs.dmc imports gymnasium)

    domain, name = parse_dmc_id(env_id)
    task = f"{domain}-{name.replace('_', '-')}"
    explore, budget = DRQV2_SCHEDULES[schedule][DRQV2_DIFFICULTY.get(task, "easy")]
    out: dict = {"exploration_steps": explore, "budget": budget}
    if task.startswith("walker-"):
        out.update(n_steps=1, batch_size=512)
    if task.startswith("humanoid-"):
        out.update(learning_rate=8e-5)
    return out


@dataclass
class DrQv2Settings(ReplaySettings):
    """DrQ-v2 (Yarats et al. 2021), counted in frames (action repeat 2): 4000 seed frames, an update
    every 4 frames (their ``update_every_steps: 2`` counts agent steps), n-step 3, lr 1e-4, batch 256,
    tau 0.01; the buffer holds 250k agent steps (500k frames: the paper's budget) as single 84x84
    frames, 5.3 GB when full. Per task (:func:`drqv2_settings`) walker n-step 1 and batch 512, and the
    exploration std 1 -> 0.1 over the frames of the task's difficulty under the schedule."""

    n_steps: int | None = None
    """n-step returns (DQN, Rainbow, DrQ-v2: 3; DrQ-v2 walker tasks 1)"""
    tau: float | None = None
    """target networks' update rate (0.005; DrQ-v2 0.01)"""
    exploration_steps: int | None = None
    """DQN, Rainbow: epsilon 1 -> 0.05 over these steps (min(1M, steps/10)); DrQ-v2: std 1 -> 0.1 (frames)"""
    schedule: Schedule = "official"
    """DrQ-v2's exploration schedule: official (DrQ-v2's per task, default) or fork (the NECSA fork's: std 1 ->
    0.1 over 1M frames on every task, 500k-frame budget)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        task = drqv2_settings(env, self.schedule)
        task.pop("budget")
        return dict(dict(learning_rate=1e-4, batch_size=256, buffer_size=250_000, learning_starts=4_000,
                         train_freq=4, n_steps=3, tau=0.01), **task)  # fmt: skip

    def check(self, config: TrainConfig) -> None:
        """DrQ-v2 counts frames, ``ACTION_REPEAT`` per agent step, and its first update samples
        ``n_steps``-step transitions: the random start steps must hold one."""
        from necsa.experiments.envs.dmc import ACTION_REPEAT

        super().check(config)
        for name in ("train_freq", "learning_starts"):
            v = getattr(self, name)
            if v is not None and v % ACTION_REPEAT:
                raise ValueError(
                    f"DrQ-v2 counts frames in steps of {ACTION_REPEAT}: --{name.replace('_', '-')} must be a "
                    f"multiple of {ACTION_REPEAT}, got {v}"
                )
        n, start = self.n_steps, self.learning_starts
        if n is not None and start is not None and start < ACTION_REPEAT * n:
            raise ValueError(
                f"--learning-starts {start} is too few frames for DrQ-v2's first update, which samples {n}-step "
                f"transitions: give at least {ACTION_REPEAT * n} ({n} agent steps of {ACTION_REPEAT} frames)"
            )
