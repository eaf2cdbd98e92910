"""The task's env for a run, by its Gymnasium id: MuJoCo (or any registered Gymnasium env) as it is,
Atari preprocessed (``atari.py``), DMControl from pixels (``dmc.py``)."""

from __future__ import annotations

from necsa.experiments.envs.atari import is_atari, make_atari_env

__all__ = ["check_env_id", "check_vector_spaces", "is_atari", "is_dmc", "make_env"]


def is_dmc(env_id: str) -> bool:
    """Whether an env id names a DMControl task (``dm_control/<domain>-<task>-v0``)."""
    return env_id.startswith("dm_control/")


def make_env(env_id: str, training: bool = True):
    """The task's env; ``training`` selects Atari's episodic lives and reward clipping."""
    import gymnasium as gym

    if is_atari(env_id):
        return make_atari_env(env_id, training)
    if is_dmc(env_id):
        from necsa.experiments.envs.dmc import make_dmc_env

        return make_dmc_env(env_id)
    try:
        return gym.make(env_id)
    except gym.error.Error as e:
        raise ValueError(f"unknown env {env_id!r} ({e}); MuJoCo tasks are named like Hopper-v5") from None


def check_vector_spaces(env, env_id: str, algo: str) -> None:
    """Raise a ValueError naming the problem unless ``env`` has vector observations and continuous
    actions (``Box`` spaces), which the state-vector backbones (TD3, DDPG) and NECSA's grid need."""
    from gymnasium import spaces

    obs, act = env.observation_space, env.action_space
    if not isinstance(obs, spaces.Box) or not obs.shape:
        raise ValueError(
            f"{env_id} has {type(obs).__name__} observations ({obs}); --algo {algo} needs a vector of numbers "
            "(a Box observation space): use a MuJoCo task, or wrap the env to give one"
        )
    if not isinstance(act, spaces.Box):
        raise ValueError(
            f"{env_id} has {type(act).__name__} actions ({act}); --algo {algo} needs continuous actions "
            "(a Box action space), such as the MuJoCo tasks' (Atari games: --algo dqn or rainbow)"
        )


def check_env_id(env_id: str) -> None:
    """Raise a ValueError naming the fix if an Atari or DMControl id names no task (without making the
    env: a sweep's ``--dry-run`` checks every id this way before any run starts). Other ids are checked
    by making their env."""
    if is_atari(env_id):
        import ale_py
        import gymnasium as gym

        from necsa.experiments.envs.atari import ATARI_GAMES

        gym.register_envs(ale_py)
        try:
            gym.spec(env_id)
        except gym.error.Error as e:
            games = ", ".join(f"ALE/{g}-v5" for g in ATARI_GAMES)
            raise ValueError(f"unknown Atari game {env_id!r} ({e}); the paper's games: {games}") from None
    elif is_dmc(env_id):
        from necsa.experiments.envs.dmc import check_dmc_id

        check_dmc_id(env_id)
