"""One training run: NECSA-TD3/DDPG or the plain TD3/DDPG baseline on a Gymnasium MuJoCo task.

Read top to bottom: settings -> the NECSA core -> the SB3 model -> a callback that logs episodes
and evaluates -> the run directory (``config.json``, ``eval.csv``, ``episodes.csv``, TensorBoard
logs, the final model and NECSA memory).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from necsa import Necsa, __version__
from necsa.experiments.presets import get_preset

__all__ = ["TrainConfig", "train", "build_core"]

EVAL_COLUMNS = ["step", "mean", "std", "min", "max"]
EPISODE_COLUMNS = [
    "step",
    "raw_return",
    "revised_return",
    "length",
    "patterns",
    "mean_score",
    "hit_rate",
    "mean_abs_delta",
]


@dataclass
class TrainConfig:
    """Everything a run needs; ``config.json`` holds it so that the run can be repeated.

    NECSA settings left at ``None`` come from the task's preset (``presets.py``).
    Backbone hyperparameters follow SPEC section 8 (the authors' TD3 settings).
    """

    env: str
    algo: str = "td3"
    seed: int = 0
    steps: int = 100_000
    out: str | None = None
    necsa: bool = True
    preset: str = "authors"
    grid: int | None = None
    order: int = 3
    epsilon: float | None = None
    mode: str = "state_action"
    revision: str = "episode"
    projection_dim: int | None = None
    bounds: float | None = None
    eval_every: int = 5000
    eval_episodes: int = 10
    learning_starts: int = 10_000
    batch_size: int = 256
    buffer_size: int = 1_000_000
    hidden_sizes: tuple[int, ...] = (256, 256)
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    exploration_noise: float = 0.1
    threads: int = 1
    quiet: bool = False

    def validate(self) -> None:
        """Check the settings before anything is trained; messages say what to change."""
        if self.algo not in ("td3", "ddpg"):
            raise ValueError(f"--algo must be td3 or ddpg, got {self.algo!r}")
        if self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")
        if self.eval_every < 1 or self.eval_episodes < 1:
            raise ValueError("--eval-every and --eval-episodes must be >= 1")
        if self.mode not in ("state_action", "state"):
            raise ValueError(f"--mode must be state_action or state, got {self.mode!r}")
        if self.revision not in ("episode", "sample"):
            raise ValueError(f"--revision must be episode or sample, got {self.revision!r}")
        if self.epsilon is not None and not (math.isfinite(self.epsilon) and self.epsilon >= 0):
            raise ValueError(f"--epsilon must be a finite number >= 0, got {self.epsilon}")
        if self.bounds is not None and not (math.isfinite(self.bounds) and self.bounds > 0):
            raise ValueError(f"--bounds must be a positive number (observations in [-B, B]), got {self.bounds}")
        get_preset(self.env, self.preset)  # unknown preset names fail here

    @property
    def run_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        tag = f"necsa-{self.algo}" if self.necsa else self.algo
        return Path("runs") / f"{self.env}-{tag}-{self.seed}"


def make_env(env_id: str):
    import gymnasium as gym

    try:
        return gym.make(env_id)
    except gym.error.Error as e:
        raise ValueError(f"unknown env {env_id!r} ({e}); MuJoCo tasks are named like Hopper-v5") from None


def build_core(config: TrainConfig, env) -> Necsa:
    """The NECSA core for this run: preset, then the config's overrides (SPEC section 8)."""
    preset = get_preset(config.env, config.preset)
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
    grid = config.grid if config.grid is not None else (preset.grid if preset else 5)
    epsilon = config.epsilon if config.epsilon is not None else (preset.epsilon_for(config.order) if preset else 1.0)
    proj = config.projection_dim if config.projection_dim is not None else (preset.projection_dim if preset else None)
    return Necsa(low, high, grid=grid, order=config.order, epsilon=epsilon, projection_dim=proj, seed=config.seed)


class _CsvLog:
    """Append rows to a CSV file, flushed after each row."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        new = not path.exists()
        self._f = path.open("a", newline="")
        self._w = csv.writer(self._f)
        self.columns = columns
        if new:
            self._w.writerow(columns)
            self._f.flush()

    def write(self, row: dict) -> None:
        self._w.writerow([row[c] for c in self.columns])
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _versions() -> dict:
    import gymnasium
    import stable_baselines3
    import torch

    return {
        "necsa": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
    }


def train(config: TrainConfig) -> Path:
    """Train one run and return its directory."""
    import torch
    from stable_baselines3 import DDPG, TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import NormalActionNoise
    from tqdm import tqdm

    from necsa.adapters.sb3 import NecsaReplayBuffer

    config.validate()
    torch.set_num_threads(config.threads)
    env = Monitor(make_env(config.env))
    eval_env = Monitor(make_env(config.env))
    core = build_core(config, env) if config.necsa else None
    run_dir = config.run_dir
    if (run_dir / "eval.csv").exists():
        raise ValueError(f"{run_dir} already holds a run: choose another --out or remove it")
    run_dir.mkdir(parents=True, exist_ok=True)
    record = dataclasses.asdict(config)
    record["necsa_core"] = core.config.to_dict() if core else None
    record["versions"] = _versions()
    (run_dir / "config.json").write_text(json.dumps(record, indent=2))

    n_act = int(np.prod(env.action_space.shape))
    kwargs = dict(
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=config.tau,
        gamma=config.gamma,
        train_freq=1,
        gradient_steps=1,
        action_noise=NormalActionNoise(np.zeros(n_act), config.exploration_noise * np.ones(n_act)),
        policy_kwargs=dict(net_arch=list(config.hidden_sizes)),
        tensorboard_log=str(run_dir / "tb"),
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    if core is not None:
        kwargs["replay_buffer_class"] = NecsaReplayBuffer
        kwargs["replay_buffer_kwargs"] = dict(necsa=core, mode=config.mode, revision=config.revision)
    if config.algo == "td3":
        model = TD3("MlpPolicy", env, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5, **kwargs)
    else:
        model = DDPG("MlpPolicy", env, **kwargs)
    eval_env.reset(seed=config.seed + 10_000)
    eval_log = _CsvLog(run_dir / "eval.csv", EVAL_COLUMNS)
    episode_log = _CsvLog(run_dir / "episodes.csv", EPISODE_COLUMNS)
    bar = tqdm(total=config.steps, disable=config.quiet, unit="step", dynamic_ncols=True, desc=run_dir.name)
    state = {"last_eval": float("nan"), "last_eval_step": -1}

    def evaluate(step: int) -> None:
        returns, _ = evaluate_policy(
            model, eval_env, n_eval_episodes=config.eval_episodes, deterministic=True, return_episode_rewards=True
        )
        r = np.asarray(returns, dtype=np.float64)
        eval_log.write({"step": step, "mean": r.mean(), "std": r.std(), "min": r.min(), "max": r.max()})
        model.logger.record("eval/mean_return", float(r.mean()))
        state["last_eval"], state["last_eval_step"] = float(r.mean()), step

    class Logger(BaseCallback):
        def _on_rollout_end(self) -> None:
            # SB3 stores a step's transition after on_step, so NECSA's finished episodes are
            # collected here, once the rollout (one step with train_freq=1) is in the buffer
            if core is None:
                return
            for rec in self.model.replay_buffer.pop_finished():
                row = dataclasses.asdict(rec)
                row["step"] = self.num_timesteps
                episode_log.write(row)
                self.logger.record("necsa/patterns", rec.patterns)
                self.logger.record("necsa/hit_rate", rec.hit_rate)
                self.logger.record("necsa/mean_abs_delta", rec.mean_abs_delta)

        def _on_step(self) -> bool:
            step = self.num_timesteps
            if core is None:
                for info in self.locals.get("infos", []):
                    ep = info.get("episode")
                    if ep is not None:
                        g = float(ep["r"])
                        episode_log.write(
                            {
                                "step": step,
                                "raw_return": g,
                                "revised_return": g,
                                "length": int(ep["l"]),
                                "patterns": 0,
                                "mean_score": 0.0,
                                "hit_rate": 0.0,
                                "mean_abs_delta": 0.0,
                            }
                        )
            if step % config.eval_every == 0:
                evaluate(step)
            bar.update(1)
            if step % 100 == 0 or step == config.steps:
                post = {"eval": f"{state['last_eval']:.1f}"}
                if core is not None:
                    post["patterns"] = len(core.memory)
                bar.set_postfix(post, refresh=False)
            return True

    t0 = time.perf_counter()
    try:
        model.learn(total_timesteps=config.steps, callback=Logger(), tb_log_name="run", progress_bar=False)
        if state["last_eval_step"] != config.steps:
            evaluate(config.steps)
    finally:
        bar.close()
        eval_log.close()
        episode_log.close()
    model.policy.set_training_mode(False)
    torch.save(model.policy.state_dict(), run_dir / "policy.pt")
    if core is not None:
        core.save(run_dir / "necsa_memory.npz")
    summary = {
        "steps": config.steps,
        "wall_seconds": time.perf_counter() - t0,
        "final_eval_mean": state["last_eval"],
        "patterns": len(core.memory) if core else 0,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return run_dir
