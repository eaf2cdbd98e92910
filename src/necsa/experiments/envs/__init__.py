"""The task's env for a run, by its Gymnasium id: one class per env family (:class:`EnvFamily`).

- :class:`GymnasiumTasks`: MuJoCo (or any registered Gymnasium env) as it is, state vectors;
- :class:`AtariGames`: ALE games preprocessed (``atari.py``), pixels;
- :class:`DMControlTasks`: DMControl from pixels (``dmc.py``).

:func:`family` gives the family of an env id; nothing outside this package tests an id's prefix. A
family also snapshots its envs for checkpoints (:meth:`EnvFamily.state`: the wrappers' state, and
the base env's own: MuJoCo physics, the ALE's emulator, a classic-control ``state``).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from necsa.experiments.envs.atari import ale_state, is_atari, make_atari_env, set_ale_state

__all__ = ["FAMILIES", "AtariGames", "DMControlTasks", "EnvFamily", "GymnasiumTasks", "check_env_id",
           "check_vector_spaces", "family", "is_atari", "is_dmc", "make_env"]  # fmt: skip


def is_dmc(env_id: str) -> bool:
    """Whether an env id names a DMControl task (``dm_control/<domain>-<task>-v0``)."""
    return env_id.startswith("dm_control/")


class EnvFamily:
    """A family of tasks: which ids it owns, how their envs are made and checked, how a policy is
    evaluated on them, and the zero of their normalised scores."""

    #: the family's name in messages; None for the state-vector tasks (a backbone's ``inputs`` ``vector``)
    pixels: ClassVar[str | None] = None
    #: what the family's runs abstract by default: ``state_action`` vectors, or a network's ``hidden`` features
    default_mode: ClassVar[str] = "state_action"
    #: evaluation acts epsilon-greedy with this epsilon (None: deterministic)
    eval_epsilon: ClassVar[float | None] = None

    def owns(self, env_id: str) -> bool:
        raise NotImplementedError

    def make(self, env_id: str, training: bool = True) -> Any:
        """The task's env; ``training`` selects what differs between training and evaluation envs."""
        raise NotImplementedError

    def monitored(self, env_id: str, training: bool = True) -> Any:
        """The env with SB3's ``Monitor`` outermost (episode returns as the env gives them), unless the
        family logs its own raw scores."""
        from stable_baselines3.common.monitor import Monitor

        return Monitor(self.make(env_id, training))

    def check_id(self, env_id: str) -> None:
        """Raise a ValueError naming the fix if the id names no task of the family (without making the
        env where that can be avoided)."""

    def random_score(self, env_id: str) -> float | None:
        """A published random policy's score (the zero of normalised scores); None: the runs' own
        random-action episodes give it."""
        return None

    # ------------------------------------------------------------------ env state, for checkpoints
    def state(self, env: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """A snapshot of one of the family's Gymnasium envs, as JSON-able values and arrays (no pickle):
        the base env's RNG and its state (:meth:`base_state`), and the wrappers that keep state between
        steps: time limit, Monitor, episodic life, frame stack."""
        from necsa.experiments.checkpoint import bitgen_state

        layers = _layers(env)
        base = layers[-1]
        out: dict[str, Any] = {"np_random": bitgen_state(base.np_random)}
        arrays = self.base_state(base)
        for layer in layers[:-1]:
            name = type(layer).__name__
            if hasattr(layer, "_elapsed_steps"):
                out["elapsed_steps"] = layer._elapsed_steps
            if name == "Monitor":
                out["monitor"] = {"rewards": list(map(float, layer.rewards)), "total_steps": layer.total_steps}
            if name == "EpisodicLifeEnv":
                out["episodic_life"] = {"lives": int(layer.lives), "was_real_done": bool(layer.was_real_done)}
            if name == "FrameStackObservation":
                arrays["frame_stack"] = np.stack(list(layer.obs_queue))
        return out, arrays

    def set_state(self, env: Any, state: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state` into an env of the task that has been reset once (so its wrappers allow steps)."""
        from collections import deque

        layers = _layers(env)
        base = layers[-1]
        base.np_random.bit_generator.state = state["np_random"]
        self.set_base_state(base, arrays)
        for layer in layers[:-1]:
            name = type(layer).__name__
            if hasattr(layer, "_elapsed_steps") and "elapsed_steps" in state:
                layer._elapsed_steps = state["elapsed_steps"]
            if name == "Monitor" and "monitor" in state:
                layer.rewards = list(state["monitor"]["rewards"])
                layer.total_steps = state["monitor"]["total_steps"]
                layer.needs_reset = False
            if name == "EpisodicLifeEnv" and "episodic_life" in state:
                layer.lives = state["episodic_life"]["lives"]
                layer.was_real_done = state["episodic_life"]["was_real_done"]
            if name == "FrameStackObservation" and "frame_stack" in arrays:
                layer.obs_queue = deque(list(arrays["frame_stack"]), maxlen=layer.stack_size)

    def check_savable(self, env: Any) -> None:
        """Raise a ValueError naming the fix when this env's state cannot go into a checkpoint."""

    def base_state(self, base: Any) -> dict[str, np.ndarray]:
        """The unwrapped env's own state, as arrays."""
        raise NotImplementedError

    def set_base_state(self, base: Any, arrays: dict[str, np.ndarray]) -> None:
        """Restore :meth:`base_state`."""
        raise NotImplementedError


def _layers(env: Any) -> list:
    """The wrapper chain of a Gymnasium env, outermost first, the base env last."""
    out = [env]
    while hasattr(out[-1], "env"):
        out.append(out[-1].env)
    return out


def _is_mujoco(base: Any) -> bool:
    return hasattr(base, "model") and hasattr(base, "data") and type(base.data).__module__.startswith("mujoco")


class GymnasiumTasks(EnvFamily):
    """MuJoCo and any other registered Gymnasium env, as it is."""

    def owns(self, env_id: str) -> bool:
        return True

    def make(self, env_id: str, training: bool = True) -> Any:
        import gymnasium as gym

        try:
            return gym.make(env_id)
        except gym.error.Error as e:
            raise ValueError(f"unknown env {env_id!r} ({e}); MuJoCo tasks are named like Hopper-v5") from None

    def check_savable(self, env: Any) -> None:
        base = _layers(env)[-1]
        classic = type(base).__module__.startswith("gymnasium.envs.classic_control")  # its state is set at reset
        if not (_is_mujoco(base) or classic or isinstance(getattr(base, "state", None), np.ndarray)):
            raise ValueError(
                f"checkpoints need an env whose state can be saved (MuJoCo, Atari or classic control), "
                f"not {type(base).__name__}: pass --checkpoint-every 0"
            )

    def base_state(self, base: Any) -> dict[str, np.ndarray]:
        """MuJoCo physics through ``mj_getState``; a classic-control env's ``state``."""
        if not _is_mujoco(base):
            return {"state": np.asarray(base.state, dtype=np.float64)}
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        s = np.empty(mujoco.mj_stateSize(base.model, spec))
        mujoco.mj_getState(base.model, base.data, s, spec)
        return {"mujoco": s}

    def set_base_state(self, base: Any, arrays: dict[str, np.ndarray]) -> None:
        if "mujoco" in arrays:
            import mujoco

            mujoco.mj_setState(base.model, base.data, arrays["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION)
        else:
            base.state = arrays["state"].astype(base.state.dtype)


class AtariGames(EnvFamily):
    """ALE games (``ALE/<Game>-v5``) with the usual preprocessing; raw game scores for evaluation."""

    pixels = "Atari"
    default_mode = "hidden"
    eval_epsilon = 0.005  # as the authors' eps_test: a greedy policy can stall a game (no FIRE)

    def owns(self, env_id: str) -> bool:
        return is_atari(env_id)

    def make(self, env_id: str, training: bool = True) -> Any:
        return make_atari_env(env_id, training)

    def monitored(self, env_id: str, training: bool = True) -> Any:
        return self.make(env_id, training)  # its own Monitor sits under the preprocessing: raw full-game scores

    def check_id(self, env_id: str) -> None:
        import ale_py
        import gymnasium as gym

        from necsa.experiments.envs.atari import ATARI_GAMES

        gym.register_envs(ale_py)
        try:
            gym.spec(env_id)
        except gym.error.Error as e:
            games = ", ".join(f"ALE/{g}-v5" for g in ATARI_GAMES)
            raise ValueError(f"unknown Atari game {env_id!r} ({e}); the paper's games: {games}") from None

    def random_score(self, env_id: str) -> float | None:
        from necsa.experiments.envs.atari import ATARI_RANDOM

        return ATARI_RANDOM.get(env_id.split("/")[-1].split("-")[0], 0.0)

    def base_state(self, base: Any) -> dict[str, np.ndarray]:
        return {"ale": ale_state(base)}

    def set_base_state(self, base: Any, arrays: dict[str, np.ndarray]) -> None:
        set_ale_state(base, arrays["ale"])


class DMControlTasks(EnvFamily):
    """DMControl tasks from pixels (``dm_control/<domain>-<task>-v0``), as DrQ-v2 sees them."""

    pixels = "DMControl"
    default_mode = "hidden"

    def owns(self, env_id: str) -> bool:
        return is_dmc(env_id)

    def make(self, env_id: str, training: bool = True) -> Any:
        from necsa.experiments.envs.dmc import make_dmc_env

        return make_dmc_env(env_id)

    def check_id(self, env_id: str) -> None:
        from necsa.experiments.envs.dmc import check_dmc_id

        check_dmc_id(env_id)


FAMILIES: tuple[EnvFamily, ...] = (AtariGames(), DMControlTasks(), GymnasiumTasks())  # the last owns the rest


def family(env_id: str) -> EnvFamily:
    """The family of an env id."""
    return next(f for f in FAMILIES if f.owns(env_id))


def make_env(env_id: str, training: bool = True):
    """The task's env; ``training`` selects Atari's episodic lives and reward clipping."""
    return family(env_id).make(env_id, training)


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
    family(env_id).check_id(env_id)
