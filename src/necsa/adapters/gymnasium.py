"""A Gymnasium wrapper that revises rewards online, for any RL library (SPEC section 7, ``online``).

The window *ending* at step t (cells t-m+1 .. t) is known at step t, so ``r_t`` is revised at once
with the memory as it stands; the memory is updated with the whole episode when it ends
(termination or truncation). This backward window differs from the paper's forward window
(cells t .. t+m-1, known only m-1 steps later): the same patterns are scored, but each delta lands
m-1 steps later than in ``episode`` mode. The first m-1 steps of an episode get no revision.
The raw reward is kept in ``info["necsa_raw_reward"]``; evaluate on an unwrapped env.
"""

from __future__ import annotations

from typing import Literal

import gymnasium as gym
import numpy as np

from necsa.core import Necsa, pattern_keys

__all__ = ["NecsaRewardWrapper"]


class NecsaRewardWrapper(gym.Wrapper):
    """Revise each reward by the score of the pattern that ends at this step.

    :param env: a Gymnasium env with a Box observation space (and a Box action space for
        ``state_action``).
    :param necsa: the core; width ``obs_dim + act_dim`` (``state_action``) or ``obs_dim``.
    :param mode: ``state_action`` (x = concat(s_t, a_t), a_t as passed to ``step``) or ``state``.
    """

    def __init__(self, env: gym.Env, necsa: Necsa, mode: Literal["state_action", "state"] = "state_action"):
        super().__init__(env)
        if mode not in ("state_action", "state"):
            raise ValueError(f"mode must be 'state_action' or 'state', got {mode!r}")
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = int(np.prod(env.action_space.shape)) if mode == "state_action" else 0
        if necsa.dim != obs_dim + act_dim:
            raise ValueError(f"the NECSA core takes width {necsa.dim}, but mode {mode!r} gives {obs_dim + act_dim}")
        necsa.check_lookup()  # the online window is looked up at each step, with no whole episode
        self.necsa = necsa
        self.mode = mode
        self._obs = None
        self._xs: list[np.ndarray] = []
        self._rs: list[float] = []
        self._cells: list[int] = []
        self.last_revision = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        self._xs, self._rs, self._cells = [], [], []
        return obs, info

    def step(self, action):
        s = self._obs
        x = s if self.mode == "state" else np.concatenate([s, np.asarray(action, dtype=np.float64).reshape(-1)])
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._cells.append(int(self.necsa.cell_keys(x[None])[0]))
        self._xs.append(x)
        self._rs.append(float(reward))
        m = self.necsa.order
        delta = 0.0
        if len(self._cells) >= m:
            key = pattern_keys(np.array(self._cells[-m:], dtype=np.uint64), m)
            delta = float(self.necsa.deltas(key)[0])
        info = dict(info)
        info["necsa_raw_reward"] = float(reward)
        info["necsa_delta"] = delta
        if terminated or truncated:
            self.last_revision = self.necsa.process(np.array(self._xs), np.array(self._rs))
            self._xs, self._rs, self._cells = [], [], []
        self._obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        return obs, float(reward) + delta, terminated, truncated, info
