"""NECSA (this project; SPEC) as a method: its core, its replay buffers and its diagnostics.

The core (:func:`build_core`) is built from the task's preset and the run's overrides (SPEC
section 8). On SB3 backbones the method supplies ``NecsaReplayBuffer`` (or its n-step version for
DQN), which revises rewards as episodes finish and reports each one (hit rate, deltas, patterns); on
Rainbow, Tianshou's version of it on the Q-network trunk's hidden features; on DrQ-v2, whose buffer
is its own, the method revises each finished episode from the actor trunk's features that the
backbone kept as the agent acted (:meth:`NecsaMethod.revise_episode`). The core's memory is
checkpointed beside the backbone's files (``necsa_memory.npz``) and saved into the run directory at
the end, with the visit histogram in ``summary.json``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from necsa import Necsa
from necsa.adapters.features import HIDDEN_FEATURES
from necsa.experiments.config import TrainConfig, parse_score_range
from necsa.experiments.methods.base import Method
from necsa.experiments.methods.presets import get_preset
from necsa.io import atomic_write, read_text

if TYPE_CHECKING:
    from necsa.adapters.record import EpisodeRecord

__all__ = ["NecsaMethod", "build_core"]

log = logging.getLogger(__name__)  # under "necsa": the CLI shows it, a Python caller configures logging


class NecsaMethod(Method):
    """NECSA's reward revision through its replay buffer (see the module docstring)."""

    name: ClassVar[str] = "necsa"
    logs_episodes: ClassVar[bool] = True
    step_features: ClassVar[bool] = True

    def __init__(self, config: TrainConfig, env: Any = None) -> None:
        super().__init__(config, env)
        self.core = build_core(config, env)

    def record(self) -> dict[str, Any]:
        return {"necsa_core": self.core.config.to_dict()}

    def sb3_buffer(self) -> tuple[type | None, dict[str, Any]]:
        from necsa.adapters.sb3 import NecsaNStepReplayBuffer, NecsaReplayBuffer

        c = self.config
        kwargs: dict[str, Any] = dict(necsa=self.core, mode=c.mode, revision=c.revision, measure=c.measure)
        if c.algo == "dqn" and c.n_steps > 1:
            return NecsaNStepReplayBuffer, dict(kwargs, n_steps=c.n_steps, gamma=c.gamma)
        return NecsaReplayBuffer, kwargs

    def tianshou_buffer(self, size: int, trunk: Any, obs_shape: tuple[int, ...], **kwargs: Any) -> Any:
        """Tianshou's prioritized buffer with NECSA's episode revision on ``trunk``'s hidden features."""
        from necsa.adapters.tianshou import NecsaPrioritizedReplayBuffer

        features = self._hidden_features(trunk, obs_shape, preprocess=lambda t: t.float())
        return NecsaPrioritizedReplayBuffer(size, necsa=self.core, feature_fn=features, **kwargs)

    def _hidden_features(self, trunk: Any, obs_shape: tuple[int, ...], **kwargs: Any) -> Any:
        """The authors' 64 hidden features of a pixel trunk (its width probed with a zero observation)."""
        import torch

        from necsa.adapters.features import HiddenFeatures

        with torch.no_grad():
            in_dim = int(trunk(torch.zeros(1, *obs_shape)).shape[1])
        return HiddenFeatures(trunk, in_dim, HIDDEN_FEATURES, seed=self.config.seed, **kwargs)

    def revise_episode(self, features: np.ndarray | None, rewards: np.ndarray) -> tuple[np.ndarray, EpisodeRecord]:
        from necsa.adapters.record import EpisodeRecord

        rev = self.core.process(features, rewards)
        return rev.revised, EpisodeRecord.of(rev, self.core, env=0, added=0)

    def attach(self, model: Any) -> None:
        """DQN: the buffer abstracts the hidden features of the Q-network's trunk; ``--measure q``:
        patterns are scored by the first critic."""
        import torch

        buffer = model.replay_buffer
        if self.config.algo == "dqn":
            buffer.feature_fn = self._hidden_features(model.q_net.features_extractor.cnn, model.observation_space.shape)
        elif self.config.measure == "q":

            def q_values(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
                with torch.no_grad():
                    obs = torch.as_tensor(observations, dtype=torch.float32)
                    act = torch.as_tensor(actions, dtype=torch.float32)
                    return model.critic.q1_forward(obs, act).numpy().reshape(-1)

            buffer.value_fn = q_values

    def pop_episodes(self, buffer: Any) -> list[EpisodeRecord]:
        return buffer.pop_finished()

    def progress(self) -> dict[str, Any]:
        return {"patterns": len(self.core.memory)}

    def scalars(self, row: dict[str, Any]) -> dict[str, float]:
        return {f"necsa/{name}": row[name] for name in ("patterns", "hit_rate", "mean_abs_delta")}

    def advanced(self, run_dir: Path, state: dict[str, Any]) -> None:
        """Once an ``auto`` abstraction has chosen (SPEC 12): ``config.json`` gains ``calibration``, the log a line."""
        core = self.core
        if core.calibration is None or state.get("calibration_recorded"):
            return
        path = run_dir / "config.json"
        record = json.loads(read_text(path))
        record["calibration"] = core.calibration.to_dict()
        atomic_write(path, json.dumps(record, indent=2))
        log.info("%s: auto abstraction: %s", run_dir.name, core.calibration.reason)
        state["calibration_recorded"] = True

    def save(self, directory: Path) -> None:
        self.core.save(directory / "necsa_memory.npz")

    def restore(self, directory: Path) -> None:
        self.core.load_memory(directory / "necsa_memory.npz")

    def finish(self, run_dir: Path) -> dict[str, Any]:
        """The memory (``necsa_memory.npz``); the pattern count and the visit density of the longest
        patterns for ``summary.json`` (so that reports need no memory file)."""
        self.core.save(run_dir / "necsa_memory.npz")
        return {"patterns": len(self.core.memory), "visits": self.core.memory.visit_histogram().tolist()}


def build_core(config: TrainConfig, env) -> Necsa:
    """The NECSA core for this run: preset, then the config's overrides (SPEC section 8)."""
    config = config.resolved()
    preset = get_preset(config.env, config.preset)
    grid = config.grid if config.grid is not None else (preset.grid if preset else 5)
    epsilon = config.epsilon if config.epsilon is not None else (preset.epsilon_for(config.order) if preset else 1.0)
    proj = config.projection_dim if config.projection_dim is not None else (preset.projection_dim if preset else None)
    rule = config.projection_rule  # the preset's rule goes with a fixed projection (not with none, or auto)
    if rule is None:
        rule = preset.projection_rule if preset is not None and isinstance(proj, int) else "gaussian"
    if config.score_range is not None:
        score_range = parse_score_range(config.score_range)
    else:
        score_range = preset.score_range if preset else None
    settings = dict(grid=grid, order=config.order, epsilon=epsilon, projection_dim=proj, seed=config.seed,
                    score_range=score_range, baseline=config.baseline, baseline_rate=config.baseline_rate,
                    form=config.form, gamma=config.gamma, backoff=config.backoff, prior=config.prior,
                    target_hit_rate=config.target_hit_rate, capacity=config.memory_capacity,
                    calibration_steps=config.calibration_steps or 10_000, projection_rule=rule)  # fmt: skip
    if config.mode == "hidden" and config.algo == "drqv2":  # the actor trunk: 50 values in [-1, 1] (LayerNorm, Tanh)
        from necsa.experiments.backbones.drqv2 import FEATURE_DIM

        return Necsa(-np.ones(FEATURE_DIM), np.ones(FEATURE_DIM), **settings)
    if config.mode == "hidden":  # HiddenFeatures: 64 values in [0, 1]
        return Necsa(np.zeros(HIDDEN_FEATURES), np.ones(HIDDEN_FEATURES), **settings)
    obs_space, act_space = env.observation_space, env.action_space
    obs_dim = int(np.prod(obs_space.shape))
    if config.bounds is not None:
        obs_low = -config.bounds * np.ones(obs_dim)
    elif preset is not None:
        obs_low = -preset.obs_bound * np.ones(obs_dim)
    else:
        low = np.asarray(obs_space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(obs_space.high, dtype=np.float64).reshape(-1)
        bad = np.flatnonzero(~np.isfinite(low) | ~np.isfinite(high))
        if bad.size:
            raise ValueError(
                f"{config.env} has no preset and its observation dimension {bad[0]} is unbounded: "
                "give --bounds B to grid observations in [-B, B]"
            )
        obs_low, obs_high = low, high
    if config.bounds is not None or preset is not None:
        obs_high = -obs_low
    if config.mode == "state_action":
        low = np.r_[obs_low, act_space.low.astype(np.float64).reshape(-1)]
        high = np.r_[obs_high, act_space.high.astype(np.float64).reshape(-1)]
    else:
        low, high = obs_low, obs_high
    return Necsa(low, high, **settings)
