"""Atari environments for NECSA-DQN: the usual preprocessing, raw scores for evaluation.

Training env: ``ALE/<Game>-v5`` (sticky actions 0.25, as v5 defines) with the frame skip done by
the wrapper, then Stable-Baselines3's ``AtariWrapper`` (30 no-op reset, max over the last 2 of 4
skipped frames, fire on reset, episodic life, 84x84 grey, rewards clipped to their sign) and 4
stacked frames, channel first: observations are ``(4, 84, 84)`` uint8. A NECSA episode is therefore
one life, with clipped rewards, as in the authors' code.

Evaluation env: the same without episodic life and reward clipping, so episodes are full games and
returns are raw scores. A ``Monitor`` under the wrappers records the raw score of each full game in
both envs.
"""

from __future__ import annotations

__all__ = ["ATARI_GAMES", "ATARI_RANDOM", "ale_state", "is_atari", "make_atari_env", "set_ale_state"]

# the paper's six games (SPEC section 9)
ATARI_GAMES = ("Alien", "Breakout", "Enduro", "MsPacman", "Qbert", "SpaceInvaders")


# Random-policy game scores (Mnih et al. 2015; the data-efficient Rainbow paper's table, docs/ANCHORS.md):
# the zero of Atari's normalised scores, since a run's own random episodes are lives with clipped rewards
ATARI_RANDOM = {"Alien": 227.8, "Breakout": 1.7, "Enduro": 0.0, "MsPacman": 307.3, "Qbert": 163.9,
                "SpaceInvaders": 148.0}  # fmt: skip


def is_atari(env_id: str) -> bool:
    return env_id.startswith("ALE/")


def make_atari_env(env_id: str, training: bool):
    """A preprocessed Atari env (see the module docstring); ``training`` selects lives and clipping."""
    import ale_py
    import gymnasium as gym
    from stable_baselines3.common.atari_wrappers import AtariWrapper
    from stable_baselines3.common.monitor import Monitor

    gym.register_envs(ale_py)
    try:
        env = gym.make(env_id, frameskip=1)
    except gym.error.Error as e:
        games = ", ".join(f"ALE/{g}-v5" for g in ATARI_GAMES)
        raise ValueError(f"unknown Atari game {env_id!r} ({e}); the paper's games: {games}") from None
    env = Monitor(env)
    env = AtariWrapper(
        env, noop_max=30, frame_skip=4, screen_size=84, terminal_on_life_loss=training, clip_reward=training
    )
    env = gym.wrappers.ReshapeObservation(env, (84, 84))
    return gym.wrappers.FrameStackObservation(env, 4)


def ale_state(base):
    """The emulator's state and RNG of an unwrapped ALE env (``cloneState``), as bytes in an array."""
    import numpy as np

    return np.frombuffer(base.ale.cloneState(include_rng=True).serialize(), dtype=np.uint8)


def set_ale_state(base, array) -> None:
    """Restore :func:`ale_state`."""
    import ale_py

    base.ale.restoreState(ale_py.ALEState(array.tobytes()))
