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

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

from necsa import Necsa
from necsa.adapters.features import HIDDEN_FEATURES
from necsa.experiments.methods.base import Method
from necsa.experiments.methods.presets import get_preset
from necsa.experiments.settings import Settings
from necsa.io import atomic_write, read_text

if TYPE_CHECKING:
    from necsa.adapters.record import EpisodeRecord
    from necsa.experiments.config import TrainConfig

__all__ = ["AbstractionSettings", "NecsaMethod", "NecsaSettings", "build_core", "parse_score_range"]


def parse_score_range(text: str) -> tuple[float, float] | None:
    """``"seen"`` -> None (the returns seen, SPEC 8); ``"0,1000"`` or ``"0:1000"`` -> (0.0, 1000.0)."""
    if str(text).strip().lower() == "seen":
        return None
    parts = str(text).replace(":", ",").split(",")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        lo = hi = math.nan
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(
            f"--score-range {text!r}: give LO,HI with LO < HI (the initial return range, e.g. 0,1000) "
            "or 'seen' (the returns seen)"
        )
    return lo, hi


def _exact(x: float) -> str:
    """``x`` written so that it reads back as the same float: ``1000`` for 1000.0, ``1234567`` (not
    ``%g``'s ``1.23457e+06``), ``0.1`` (the shortest repr that round-trips)."""
    return str(int(x)) if x.is_integer() and abs(x) < 2**53 else repr(x)


@dataclass
class AbstractionSettings(Settings):
    """How states (or state-action pairs) become grid cells and patterns (SPEC 2-4): NECSA's, and
    that of every method that keys a memory by NECSA's patterns (``necsa-critic``). A field left at
    ``None`` is the task's preset's (``presets.py``)."""

    preset: str = "authors"
    """authors (default: the authors' effective values) or paper"""
    grid: int | None = None
    """intervals per dimension of the grid (the preset's; 5 without one)"""
    order: int | None = None
    """pattern length m: the last m cells (the preset's; 3 without one)"""
    mode: Literal["state_action", "state", "hidden"] | None = None
    """what is abstracted: state_action (default on state vectors), state, or hidden (Atari, DMControl: the
    network's hidden features)"""
    projection_dim: int | str | None = None
    """project x to D dimensions first; auto: choose on the random warm-up (SPEC 12)"""
    projection_rule: Literal["gaussian", "uniform"] | None = None
    """how a fixed projection is drawn and bounded (SPEC 2): gaussian (the paper), uniform (the DrQ-v2 fork;
    the DMControl authors preset's)"""
    bounds: float | None = None
    """grid observations in [-B, B] (overrides the preset)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        from necsa.experiments import registry

        preset = get_preset(env, self.preset)  # an unknown preset name fails here
        pixels = registry.backbone(algo).inputs != "vector"
        return {"order": preset.order if preset else 3, "mode": "hidden" if pixels else "state_action"}

    def check(self, config: TrainConfig) -> None:
        from necsa.experiments.envs import family

        kind = family(config.env).pixels
        if self.mode is not None and (kind is not None) != (self.mode == "hidden"):
            raise ValueError(
                f"{kind} runs abstract hidden features: use --mode hidden (the default)"
                if kind
                else f"--mode hidden needs pixels (Atari, DMControl); use state_action or state on {config.env}"
            )
        if self.order is not None and self.order < 1:
            raise ValueError(f"--order must be >= 1, got {self.order}")
        if self.grid is not None and self.grid < 2:
            raise ValueError(f"--grid must be >= 2 (intervals per dimension), got {self.grid}")
        if self.bounds is not None and not (math.isfinite(self.bounds) and self.bounds > 0):
            raise ValueError(f"--bounds must be a positive number (observations in [-B, B]), got {self.bounds}")
        pd = self.projection_dim
        if pd is not None and pd != "auto" and (isinstance(pd, bool) or not isinstance(pd, int) or pd < 1):
            raise ValueError(f"--projection-dim must be an integer >= 1 or auto, got {pd!r}")


@dataclass
class NecsaSettings(AbstractionSettings):
    """NECSA's settings (SPEC): its abstraction, then how patterns are scored and rewards revised."""

    epsilon: float | None = None
    """the revision's weight (the preset's for the order; 1 without one)"""
    revision: Literal["episode", "sample"] = "episode"
    """revise whole episodes as they finish (episode) or each sampled transition (sample)"""
    measure: Literal["returns", "q"] = "returns"
    """score patterns by returns (NECSA) or critic Q"""
    target_hit_rate: float = 0.2
    """auto: the hit rate aimed for (0.2)"""
    calibration_steps: int | None = None
    """auto: steps to calibrate on (default: the random start steps)"""
    score_range: str | None = None
    """initial return range of the scores, LO,HI or seen (authors preset: 0,1000 MuJoCo, 0,1 Atari; paper:
    seen)"""
    baseline: Literal["all", "behaviour", "episode"] = "all"
    """what a window's score is compared with (SPEC 10; all)"""
    baseline_rate: float = 0.05
    """behaviour baseline's EMA rate (0.05)"""
    form: Literal["additive", "potential"] = "additive"
    """additive (the paper) or potential-based shaping (SPEC 10; gamma: the backbone's discount)"""
    backoff: bool = False
    """revise by the longest order 1..m in memory (SPEC 10)"""
    prior: float = 0.0
    """n0 pseudo-occurrences at the mean return (SPEC 10; 0)"""
    memory_capacity: int | None = None
    """keep at most this many patterns, least recently updated evicted (SPEC 11; default unbounded)"""

    def resolve(self, config: TrainConfig) -> NecsaSettings:
        out = self
        if self.score_range is not None:  # one spelling per range, so that runs group and name alike
            sr = parse_score_range(self.score_range)
            out = dataclasses.replace(out, score_range="seen" if sr is None else f"{_exact(sr[0])},{_exact(sr[1])}")
        if out.projection_dim == "auto" and out.calibration_steps is None:  # calibrate on the random warm-up
            starts = config.backbone_settings.learning_starts
            if not starts:
                raise ValueError("--projection-dim auto calibrates on the random start steps: give --calibration-steps")
            out = dataclasses.replace(out, calibration_steps=starts)
        return out

    def check(self, config: TrainConfig) -> None:
        super().check(config)
        algo, backbone = config.algo, config.backbone_settings
        if self.measure == "q" and algo not in ("td3", "ddpg"):
            raise ValueError("--measure q needs a critic Q(s, a): it is for td3 and ddpg")
        if self.revision == "sample" and (getattr(backbone, "n_steps", None) or 1) > 1:
            raise ValueError("--revision sample works with 1-step returns only: add --n-steps 1 or use episode")
        if self.revision == "sample" and algo in ("rainbow", "drqv2"):
            raise ValueError(f"--revision sample is not supported with {algo}: use --revision episode")
        if self.epsilon is not None and not (math.isfinite(self.epsilon) and self.epsilon >= 0):
            raise ValueError(f"--epsilon must be a finite number >= 0, got {self.epsilon}")
        if self.score_range is not None:
            parse_score_range(self.score_range)
        if not 0 < self.target_hit_rate <= 1:
            raise ValueError(f"--target-hit-rate must be in (0, 1], got {self.target_hit_rate!r}")
        if self.calibration_steps is not None and self.calibration_steps < 1:
            raise ValueError(f"--calibration-steps must be an integer >= 1, got {self.calibration_steps!r}")
        if not 0 < self.baseline_rate <= 1:
            raise ValueError(f"--baseline-rate must be in (0, 1], got {self.baseline_rate!r}")
        if self.prior < 0:
            raise ValueError(f"--prior must be a finite number >= 0, got {self.prior!r}")
        if self.memory_capacity is not None and self.memory_capacity < 1:
            raise ValueError(f"--memory-capacity must be >= 1 (patterns kept), got {self.memory_capacity}")
        if self.revision == "sample":
            for bad, flag in ((self.baseline == "episode", "--baseline episode"), (self.form == "potential",
                              "--form potential"), (self.backoff, "--backoff")):  # fmt: skip
                if bad:
                    raise ValueError(
                        f"{flag} needs the whole episode when rewards are revised, which --revision sample "
                        "does not have: use --revision episode"
                    )
        if self.measure == "q" and self.prior:
            raise ValueError("--prior shrinks towards the mean episode return: it cannot be used with --measure q")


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

        c, b = self.config.method_settings, self.config.backbone_settings
        kwargs: dict[str, Any] = dict(necsa=self.core, mode=c.mode, revision=c.revision, measure=c.measure)
        if self.config.algo == "dqn" and b.n_steps > 1:
            return NecsaNStepReplayBuffer, dict(kwargs, n_steps=b.n_steps, gamma=b.gamma)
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
        elif self.config.method_settings.measure == "q":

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
    """The NECSA core for this run: preset, then the run's overrides (SPEC section 8). A method that
    keys its memory by NECSA's patterns (its settings an :class:`AbstractionSettings`) gets NECSA's
    scoring defaults, unused by it."""
    s = config.method_settings
    if not isinstance(s, NecsaSettings):
        s = NecsaSettings(**{k: getattr(s, k) for k in AbstractionSettings.names()})
    gamma = config.backbone_settings.gamma
    env_id, seed, algo = config.env, config.seed, config.algo
    preset = get_preset(env_id, s.preset)
    grid = s.grid if s.grid is not None else (preset.grid if preset else 5)
    epsilon = s.epsilon if s.epsilon is not None else (preset.epsilon_for(s.order) if preset else 1.0)
    proj = s.projection_dim if s.projection_dim is not None else (preset.projection_dim if preset else None)
    rule = s.projection_rule  # the preset's rule goes with a fixed projection (not with none, or auto)
    if rule is None:
        rule = preset.projection_rule if preset is not None and isinstance(proj, int) else "gaussian"
    if s.score_range is not None:
        score_range = parse_score_range(s.score_range)
    else:
        score_range = preset.score_range if preset else None
    settings = dict(grid=grid, order=s.order, epsilon=epsilon, projection_dim=proj, seed=seed,
                    score_range=score_range, baseline=s.baseline, baseline_rate=s.baseline_rate,
                    form=s.form, gamma=gamma, backoff=s.backoff, prior=s.prior,
                    target_hit_rate=s.target_hit_rate, capacity=s.memory_capacity,
                    calibration_steps=s.calibration_steps or 10_000, projection_rule=rule)  # fmt: skip
    if s.mode == "hidden" and algo == "drqv2":  # the actor trunk: 50 values in [-1, 1] (LayerNorm, Tanh)
        from necsa.experiments.backbones.drqv2 import FEATURE_DIM

        return Necsa(-np.ones(FEATURE_DIM), np.ones(FEATURE_DIM), **settings)
    if s.mode == "hidden":  # HiddenFeatures: 64 values in [0, 1]
        return Necsa(np.zeros(HIDDEN_FEATURES), np.ones(HIDDEN_FEATURES), **settings)
    obs_space, act_space = env.observation_space, env.action_space
    obs_dim = int(np.prod(obs_space.shape))
    if s.bounds is not None:
        obs_low = -s.bounds * np.ones(obs_dim)
    elif preset is not None:
        obs_low = -preset.obs_bound * np.ones(obs_dim)
    else:
        low = np.asarray(obs_space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(obs_space.high, dtype=np.float64).reshape(-1)
        bad = np.flatnonzero(~np.isfinite(low) | ~np.isfinite(high))
        if bad.size:
            raise ValueError(
                f"{env_id} has no preset and its observation dimension {bad[0]} is unbounded: "
                "give --bounds B to grid observations in [-B, B]"
            )
        obs_low, obs_high = low, high
    if s.bounds is not None or preset is not None:
        obs_high = -obs_low
    if s.mode == "state_action":
        low = np.r_[obs_low, act_space.low.astype(np.float64).reshape(-1)]
        high = np.r_[obs_high, act_space.high.astype(np.float64).reshape(-1)]
    else:
        low, high = obs_low, obs_high
    return Necsa(low, high, **settings)
