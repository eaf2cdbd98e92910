"""DrQ-v2's own per-task settings (its task table), read by ``TrainConfig`` without importing torch.

``backbones/drqv2.py`` is the learner; this module is the table it runs each DMControl task with.
"""

from __future__ import annotations

__all__ = ["DRQV2_DIFFICULTY", "DRQV2_SCHEDULES", "drqv2_settings"]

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
