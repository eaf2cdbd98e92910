"""DMControl tasks from pixels, as DrQ-v2 sees them, behind the Gymnasium API.

``dm_control/<domain>-<task>-v0`` (the names ``shimmy`` registers) becomes a Gymnasium env whose
observation is the last 3 frames, 84x84 RGB from camera 0 (2 for quadruped), stacked channel first
(``(9, 84, 84)`` uint8), with action repeat 2: one ``step`` is two physics control steps with the same
action and the sum of their rewards, and only the frame the agent sees is rendered. Episodes are
DMControl's 1000 control steps (500 agent steps) and end by truncation (``truncated=True``); the
tasks here have no terminal states. On reset the stack is filled with the first frame.

Rendering is offscreen through MuJoCo: ``MUJOCO_GL`` is set to ``egl`` (Mesa's EGL renders in
software where there is no GPU) unless the user set it. On CPU the renderer, not the physics, bounds
the frame rate: ``render="fast"`` (the default) turns shadows and reflections off, which on the
development machine takes an 84x84 cartpole frame from 41 to about 200 frames per second and changes
the mean pixel by 0.5 of 255 (BENCHMARKS.md); ``render="exact"`` keeps MuJoCo's default scene, as
the DrQ-v2 authors rendered it.

:func:`dmc_state` / :func:`set_dmc_state` snapshot an env for checkpoints: the physics through
``mj_getState`` (integration state, warm start included), the task's random state, the step count
and the frame stack.
"""

from __future__ import annotations

import os
from collections import deque
from typing import Any

import numpy as np

__all__ = [
    "ACTION_REPEAT",
    "FRAMES",
    "DMCPixels",
    "check_dmc_id",
    "dmc_state",
    "make_dmc_env",
    "parse_dmc_id",
    "set_dmc_state",
]

FRAMES, ACTION_REPEAT, SIZE = 3, 2, 84
FAST_RENDER = {"shadow": False, "reflection": False}


def parse_dmc_id(env_id: str) -> tuple[str, str]:
    """``dm_control/cartpole-balance-v0`` -> ``("cartpole", "balance")``."""
    name = env_id.removeprefix("dm_control/")
    if name == env_id or not name.endswith("-v0") or name.count("-") < 2:
        raise ValueError(
            f"{env_id!r} is not a DMControl id: use dm_control/<domain>-<task>-v0, e.g. dm_control/cartpole-balance-v0"
        )
    domain, task = name[: -len("-v0")].split("-", 1)
    return domain, task.replace("-", "_")


def check_dmc_id(env_id: str) -> None:
    """Raise a ValueError naming known tasks unless ``env_id`` names a DMControl suite task."""
    domain, task = parse_dmc_id(env_id)
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless (importing the suite picks a renderer)
    try:
        from dm_control import suite
    except ImportError:
        raise ValueError(f"{env_id} needs dm-control: pip install 'necsa[dmc]'") from None
    if (domain, task) not in suite.ALL_TASKS:
        known = ", ".join(f"dm_control/{d}-{t.replace('_', '-')}-v0" for d, t in suite.ALL_TASKS[:8])
        raise ValueError(f"unknown DMControl task {domain}-{task} (known, for example: {known}, ...)")


def _gymnasium():
    import gymnasium

    return gymnasium


class DMCPixels(_gymnasium().Env):
    """A DMControl task from pixels (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, domain: str, task: str, render: str = "fast") -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless: nothing for the user to set
        from dm_control import suite

        gym = _gymnasium()
        check_dmc_id(f"dm_control/{domain}-{task.replace('_', '-')}-v0")
        if render not in ("fast", "exact"):
            raise ValueError(f"render must be fast or exact, got {render!r}")
        self._env = suite.load(domain, task, task_kwargs={"random": 0})
        self._camera = 2 if domain == "quadruped" else 0
        self._flags = FAST_RENDER if render == "fast" else None
        spec = self._env.action_spec()
        self.action_space = gym.spaces.Box(spec.minimum.astype(np.float32), spec.maximum.astype(np.float32))
        self.observation_space = gym.spaces.Box(0, 255, (3 * FRAMES, SIZE, SIZE), np.uint8)
        self._frames: deque[np.ndarray] = deque(maxlen=FRAMES)

    @property
    def physics(self):
        return self._env.physics

    def _frame(self) -> np.ndarray:
        img = self._env.physics.render(SIZE, SIZE, camera_id=self._camera, render_flag_overrides=self._flags)
        return np.ascontiguousarray(img.transpose(2, 0, 1))

    def _obs(self) -> np.ndarray:
        return np.concatenate(list(self._frames), axis=0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:  # the task's own RandomState draws the initial state
            self._env.task._random = np.random.RandomState(seed)
        self._env.reset()
        frame = self._frame()
        self._frames.clear()
        self._frames.extend([frame] * FRAMES)
        return self._obs(), {}

    def step(self, action):
        reward, ts = 0.0, None
        action = np.asarray(action, dtype=np.float64)
        for _ in range(ACTION_REPEAT):
            ts = self._env.step(action)
            reward += ts.reward or 0.0
            if ts.last():
                break
        self._frames.append(self._frame())
        terminated = bool(ts.last() and ts.discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        return self._obs(), reward, terminated, truncated, {}

    def close(self) -> None:
        self._env.close()


def make_dmc_env(env_id: str, render: str = "fast") -> DMCPixels:
    """The env of a ``dm_control/<domain>-<task>-v0`` id."""
    try:
        import dm_control  # noqa: F401
    except ImportError:
        raise ValueError(f"{env_id} needs dm-control: pip install 'necsa[dmc]'") from None
    return DMCPixels(*parse_dmc_id(env_id), render=render)


def dmc_state(env: DMCPixels) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A snapshot of a :class:`DMCPixels` env: JSON-able values and arrays."""
    import mujoco

    ph = env.physics
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    s = np.empty(mujoco.mj_stateSize(ph.model.ptr, spec))
    mujoco.mj_getState(ph.model.ptr, ph.data.ptr, s, spec)
    name, keys, pos, has_gauss, gauss = env._env.task.random.get_state()
    values = {
        "step_count": int(env._env._step_count),
        "reset_next_step": bool(env._env._reset_next_step),
        "task_random": [name, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
    }
    return values, {"mujoco": s, "frames": np.stack(list(env._frames))}


def set_dmc_state(env: DMCPixels, values: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Restore :func:`dmc_state` into an env that has been reset once."""
    import mujoco

    ph = env.physics
    mujoco.mj_setState(ph.model.ptr, ph.data.ptr, arrays["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(ph.model.ptr, ph.data.ptr)
    env._env._step_count = values["step_count"]
    env._env._reset_next_step = values["reset_next_step"]
    name, keys, pos, has_gauss, gauss = values["task_random"]
    env._env.task.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    env._frames.clear()
    env._frames.extend(list(arrays["frames"]))
