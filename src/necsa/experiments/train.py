"""One training run: NECSA-TD3/DDPG or the plain TD3/DDPG baseline on a Gymnasium MuJoCo task.

Read top to bottom: settings -> the NECSA core -> the SB3 model -> a callback that logs episodes,
evaluates and checkpoints -> the run directory (``config.json``, ``eval.csv``, ``episodes.csv``,
TensorBoard logs, ``checkpoints/``, the final model and NECSA memory, ``summary.json`` once done).

:func:`resume` continues a stopped or killed run from its last checkpoint: the CSV logs are cut
back to the rows written before that checkpoint, so the finished run's logs are the same as those of
a run that was never stopped (the training itself continues bit for bit on the same machine).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from necsa import Necsa, __version__
from necsa.adapters.record import EpisodeRecord
from necsa.core.necsa import BASELINES, FORMS
from necsa.experiments.atari import is_atari, make_atari_env
from necsa.experiments.presets import get_preset
from necsa.io import atomic_write

__all__ = ["NECSA_ONLY", "TrainConfig", "train", "resume", "build_core", "load_config", "parse_score_range"]

# TrainConfig settings that only a NECSA run has: a sweep does not cross them for the baselines, and a
# report does not tell baseline runs apart by them
NECSA_ONLY = (
    "preset", "grid", "order", "epsilon", "mode", "revision", "projection_dim", "bounds", "measure", "score_range",
    "baseline", "baseline_rate", "form", "backoff", "prior", "target_hit_rate", "calibration_steps",
    "memory_capacity",
)  # fmt: skip

# settings that may change when a run is resumed (they do not change what is computed)
RESUME_OVERRIDES = ("quiet", "threads")

# backbone settings per algorithm (SPEC section 8): the authors' TD3 for MuJoCo; for DQN and Rainbow the
# authors' Atari settings (lr 1e-4, n-step 3, target update 500, batch 32, buffer 100k) with one
# update every 4 env steps (Nature DQN) and epsilon 1 -> 0.05 over min(1M, steps / 10) steps, since
# the authors' 1M-step schedule would leave a 100k-step run almost random
BACKBONE_DEFAULTS: dict[str, dict] = {
    "td3": dict(learning_rate=3e-4, batch_size=256, buffer_size=1_000_000, learning_starts=10_000, train_freq=1,
                mode="state_action"),
    "ddpg": dict(learning_rate=3e-4, batch_size=256, buffer_size=1_000_000, learning_starts=10_000, train_freq=1,
                 mode="state_action"),
    "dqn": dict(learning_rate=1e-4, batch_size=32, buffer_size=100_000, learning_starts=5_000, train_freq=4,
                n_steps=3, target_update=500, mode="hidden"),
    # Rainbow: the authors' lr 6.25e-5 and one update per 10 env steps (10 envs, 0.1 update per step)
    "rainbow": dict(learning_rate=6.25e-5, batch_size=32, buffer_size=100_000, learning_starts=5_000, train_freq=10,
                    n_steps=3, target_update=500, mode="hidden"),
}  # fmt: skip
EVAL_EPSILON = 0.005  # Atari evaluation: epsilon-greedy, as the authors' eps_test
HIDDEN_FEATURES = 64  # HiddenFeatures' width (the authors' Linear(3136, 64) + Sigmoid)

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
    "mean_delta",
    "positive_fraction",
]


@dataclass
class TrainConfig:
    """Everything a run needs; ``config.json`` holds it so that the run can be repeated.

    NECSA settings left at ``None`` come from the task's preset (``presets.py``); backbone settings
    left at ``None`` from :data:`BACKBONE_DEFAULTS` for the algorithm (SPEC section 8), filled in by
    :meth:`resolved` (``config.json`` records the resolved values).
    """

    env: str
    algo: str = "td3"
    seed: int = 0
    steps: int = 100_000
    out: str | None = None
    necsa: bool = True
    preset: str = "authors"
    grid: int | None = None
    order: int | None = None
    epsilon: float | None = None
    mode: str | None = None
    revision: str = "episode"
    measure: str = "returns"
    projection_dim: int | str | None = None  # an integer, "auto" (SPEC 12) or None (the preset's)
    target_hit_rate: float = 0.2  # SPEC 12, with projection_dim "auto"
    calibration_steps: int | None = None  # SPEC 12; None: the backbone's random start steps
    bounds: float | None = None
    score_range: str | None = None  # "seen" or "LO,HI"; None: the preset's (SPEC 8)
    baseline: str = "all"  # SPEC 10.3: all, behaviour or episode
    baseline_rate: float = 0.05
    form: str = "additive"  # SPEC 10.5: additive or potential (gamma: the backbone's discount)
    backoff: bool = False  # SPEC 10.1
    prior: float = 0.0  # SPEC 10.2: n0
    memory_capacity: int | None = None  # SPEC 11: the most patterns kept (per order); None: unbounded
    eval_every: int = 5000
    eval_episodes: int = 10
    learning_starts: int | None = None
    batch_size: int | None = None
    buffer_size: int | None = None
    hidden_sizes: tuple[int, ...] = (256, 256)  # MLP backbones only
    learning_rate: float | None = None
    train_freq: int | None = None  # env steps per gradient step
    n_steps: int | None = None  # n-step returns (DQN)
    target_update: int | None = None  # env steps between target network updates (DQN)
    exploration_steps: int | None = None  # DQN: epsilon-greedy 1 -> 0.05 over these steps
    gamma: float = 0.99
    tau: float = 0.005
    exploration_noise: float = 0.1
    checkpoint_every: int = 10_000
    threads: int = 1
    quiet: bool = False

    def resolved(self) -> TrainConfig:
        """A copy with every backbone setting left at ``None`` set from :data:`BACKBONE_DEFAULTS`."""
        self.validate()
        values = dict(BACKBONE_DEFAULTS[self.algo])
        if self.algo in ("dqn", "rainbow"):
            values["exploration_steps"] = min(1_000_000, max(1, self.steps // 10))
        preset = get_preset(self.env, self.preset)
        values["order"] = preset.order if preset else 3
        if self.score_range is not None:  # one spelling per range, so that runs group and name alike
            sr = parse_score_range(self.score_range)
            values["score_range"] = "seen" if sr is None else f"{sr[0]:g},{sr[1]:g}"
        keep = {k: v for k, v in values.items() if getattr(self, k) is None or k == "score_range"}
        out = dataclasses.replace(self, **keep)
        if out.projection_dim == "auto" and out.calibration_steps is None:  # calibrate on the random warm-up
            if not out.learning_starts:
                raise ValueError("--projection-dim auto calibrates on the random start steps: give --calibration-steps")
            out.calibration_steps = out.learning_starts
        out.validate()
        return out

    def validate(self) -> None:
        """Check the settings before anything is trained; messages say what to change."""
        self._check_types()
        if self.algo not in BACKBONE_DEFAULTS:
            raise ValueError(f"--algo must be one of {', '.join(BACKBONE_DEFAULTS)}, got {self.algo!r}")
        atari = is_atari(self.env)
        if atari != (self.algo in ("dqn", "rainbow")):
            raise ValueError(
                f"{self.env} is an Atari game: use --algo dqn or rainbow"
                if atari
                else f"--algo {self.algo} is for Atari games (ALE/Breakout-v5...): use td3 or ddpg on {self.env}"
            )
        if self.mode is not None and atari != (self.mode == "hidden"):
            raise ValueError(
                "Atari runs abstract hidden features: use --mode hidden (the default)"
                if atari
                else f"--mode hidden needs pixels (Atari); use state_action or state on {self.env}"
            )
        for name in ("learning_starts", "batch_size", "buffer_size", "train_freq", "n_steps", "target_update"):
            v = getattr(self, name)
            if v is not None and v < (0 if name == "learning_starts" else 1):
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= {0 if name == 'learning_starts' else 1}, got {v}"
                )
        if self.order is not None and self.order < 1:
            raise ValueError(f"--order must be >= 1, got {self.order}")
        if self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")
        if self.eval_every < 1 or self.eval_episodes < 1:
            raise ValueError("--eval-every and --eval-episodes must be >= 1")
        if self.checkpoint_every < 0:
            raise ValueError(f"--checkpoint-every must be >= 0 (0: no checkpoints), got {self.checkpoint_every}")
        if self.mode not in (None, "state_action", "state", "hidden"):
            raise ValueError(f"--mode must be state_action, state or hidden, got {self.mode!r}")
        if self.revision not in ("episode", "sample"):
            raise ValueError(f"--revision must be episode or sample, got {self.revision!r}")
        if self.measure not in ("returns", "q"):
            raise ValueError(f"--measure must be returns or q, got {self.measure!r}")
        if self.measure == "q" and atari:
            raise ValueError("--measure q needs a critic Q(s, a): it is for td3 and ddpg")
        if self.revision == "sample" and (self.n_steps or 1) > 1:
            raise ValueError("--revision sample works with 1-step returns only: add --n-steps 1 or use episode")
        if self.revision == "sample" and self.algo == "rainbow":
            raise ValueError("--revision sample is not supported with rainbow (Tianshou): use --revision episode")
        if self.epsilon is not None and not (math.isfinite(self.epsilon) and self.epsilon >= 0):
            raise ValueError(f"--epsilon must be a finite number >= 0, got {self.epsilon}")
        if self.bounds is not None and not (math.isfinite(self.bounds) and self.bounds > 0):
            raise ValueError(f"--bounds must be a positive number (observations in [-B, B]), got {self.bounds}")
        if self.score_range is not None:
            parse_score_range(self.score_range)
        pd = self.projection_dim
        if pd is not None and pd != "auto" and (isinstance(pd, bool) or not isinstance(pd, int) or pd < 1):
            raise ValueError(f"--projection-dim must be an integer >= 1 or auto, got {pd!r}")
        if not (isinstance(self.target_hit_rate, int | float) and 0 < self.target_hit_rate <= 1):
            raise ValueError(f"--target-hit-rate must be in (0, 1], got {self.target_hit_rate!r}")
        if self.calibration_steps is not None and (
            isinstance(self.calibration_steps, bool) or not isinstance(self.calibration_steps, int)
            or self.calibration_steps < 1
        ):  # fmt: skip
            raise ValueError(f"--calibration-steps must be an integer >= 1, got {self.calibration_steps!r}")
        if self.baseline not in BASELINES:
            raise ValueError(f"--baseline must be one of {', '.join(BASELINES)}, got {self.baseline!r}")
        if self.form not in FORMS:
            raise ValueError(f"--form must be one of {', '.join(FORMS)}, got {self.form!r}")
        if not (isinstance(self.baseline_rate, int | float) and 0 < self.baseline_rate <= 1):
            raise ValueError(f"--baseline-rate must be in (0, 1], got {self.baseline_rate!r}")
        if not (isinstance(self.prior, int | float) and math.isfinite(self.prior) and self.prior >= 0):
            raise ValueError(f"--prior must be a finite number >= 0, got {self.prior!r}")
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
        get_preset(self.env, self.preset)  # unknown preset names fail here

    def _check_types(self) -> None:
        """Every setting has its declared type (a TOML file or a caller can give anything), and numbers are finite."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kinds = [k.strip() for k in str(f.type).split("|")]
            ok = (v is None and "None" in kinds) or (isinstance(v, bool) and "bool" in kinds)
            ok = ok or (not isinstance(v, bool) and isinstance(v, int) and ("int" in kinds or "float" in kinds))
            ok = ok or (isinstance(v, float) and "float" in kinds) or (isinstance(v, str) and "str" in kinds)
            ok = ok or (
                isinstance(v, tuple) and any(k.startswith("tuple") for k in kinds)
                and all(isinstance(e, int) and not isinstance(e, bool) and e >= 1 for e in v) and len(v) >= 1
            )  # fmt: skip
            flag = "--" + f.name.replace("_", "-")
            if not ok:
                wanted = " or ".join(kinds).replace("tuple[int, ...]", "positive integers")
                raise ValueError(f"{flag} must be {wanted}, got {v!r}")
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{flag} must be a finite number, got {v!r}")
            if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 2**53:
                raise ValueError(f"{flag} is too large: {v}")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"--seed must be in [0, 2^32), got {self.seed}")
        if self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        for name, lo, hi in (("gamma", 0.0, 1.0), ("tau", 0.0, 1.0)):
            v = getattr(self, name)
            if not lo < v <= hi:
                raise ValueError(f"--{name} must be in ({lo:g}, {hi:g}], got {v}")
        if self.learning_rate is not None and not self.learning_rate > 0:
            raise ValueError(f"--learning-rate must be > 0, got {self.learning_rate}")
        if self.exploration_noise < 0:
            raise ValueError(f"--exploration-noise must be >= 0, got {self.exploration_noise}")
        if self.exploration_steps is not None and self.exploration_steps < 1:
            raise ValueError(f"--exploration-steps must be >= 1, got {self.exploration_steps}")
        if self.memory_capacity is not None and self.memory_capacity < 1:
            raise ValueError(f"--memory-capacity must be >= 1 (patterns kept), got {self.memory_capacity}")
        if self.grid is not None and self.grid < 2:
            raise ValueError(f"--grid must be >= 2 (intervals per dimension), got {self.grid}")

    @property
    def run_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        tag = f"necsa-{self.algo}" if self.necsa else self.algo
        return Path("runs") / f"{self.env.replace('/', '_')}-{tag}-{self.seed}"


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


def make_env(env_id: str, training: bool = True):
    """The task's env: a MuJoCo (or any Gymnasium) env as registered, Atari preprocessed (``atari.py``)."""
    import gymnasium as gym

    if is_atari(env_id):
        return make_atari_env(env_id, training)
    try:
        return gym.make(env_id)
    except gym.error.Error as e:
        raise ValueError(f"unknown env {env_id!r} ({e}); MuJoCo tasks are named like Hopper-v5") from None


def build_core(config: TrainConfig, env) -> Necsa:
    """The NECSA core for this run: preset, then the config's overrides (SPEC section 8)."""
    config = config.resolved()
    preset = get_preset(config.env, config.preset)
    grid = config.grid if config.grid is not None else (preset.grid if preset else 5)
    epsilon = config.epsilon if config.epsilon is not None else (preset.epsilon_for(config.order) if preset else 1.0)
    proj = config.projection_dim if config.projection_dim is not None else (preset.projection_dim if preset else None)
    if config.score_range is not None:
        score_range = parse_score_range(config.score_range)
    else:
        score_range = preset.score_range if preset else None
    settings = dict(grid=grid, order=config.order, epsilon=epsilon, projection_dim=proj, seed=config.seed,
                    score_range=score_range, baseline=config.baseline, baseline_rate=config.baseline_rate,
                    form=config.form, gamma=config.gamma, backoff=config.backoff, prior=config.prior,
                    target_hit_rate=config.target_hit_rate, capacity=config.memory_capacity,
                    calibration_steps=config.calibration_steps or 10_000)  # fmt: skip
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


class _CsvLog:
    """Append rows to a CSV file, flushed after each row.

    A file that exists already keeps its own header: a run resumed by a newer version that logs
    more columns goes on writing the columns the file has, so that every row fits its header.
    """

    def __init__(self, path: Path, columns: list[str]) -> None:
        header = None
        if path.exists() and path.stat().st_size:
            with path.open(newline="") as f:
                header = f.readline().rstrip("\n").split(",")
            missing = sorted(set(header) - set(columns))
            if missing:
                raise ValueError(f"{path}: its columns {', '.join(missing)} are not ones this necsa logs")
        self._f = path.open("a", newline="")
        self._w = csv.writer(self._f, lineterminator="\n")
        self.columns = header or columns
        if header is None:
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


def load_config(run_dir: str | os.PathLike) -> TrainConfig:
    """The :class:`TrainConfig` recorded in a run directory's ``config.json``."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"{run_dir} is not a run directory (no config.json)")
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable run config ({e})") from None
    if not isinstance(record, dict) or "env" not in record:
        raise ValueError(f"{path}: not a run config (no env)")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    values = {k: v for k, v in record.items() if k in fields}
    hidden = values.get("hidden_sizes", (256, 256))
    values["hidden_sizes"] = tuple(hidden) if isinstance(hidden, list | tuple) else hidden
    if record.get("necsa", True) and "score_range" not in record:
        values["score_range"] = "seen"  # runs recorded before the setting existed normalised by the returns seen
    try:
        return TrainConfig(**values).resolved()
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def is_finished(run_dir: str | os.PathLike) -> bool:
    """Whether a run directory holds a finished run (``summary.json`` is written last)."""
    return (Path(run_dir) / "summary.json").exists()


# files a sweep puts into a run directory before the run starts (they do not make it a run)
SWEEP_FILES = frozenset({".lock", "error.txt", "log.txt"})
# settings that never go into a run's identity (how it is shown, not what it computes)
BOOKKEEPING = ("out", "quiet", "threads")


def settings_diff(a: TrainConfig, b: TrainConfig) -> list[str]:
    """The settings in which two runs differ, bookkeeping (``out``, ``quiet``, ``threads``) aside."""
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    return sorted(k for k in da if k not in BOOKKEEPING and da[k] != db[k])


def _holds_same_run(config: TrainConfig) -> bool:
    """Whether ``--out`` holds an unfinished run of these settings (to resume); a new or empty directory
    gives False; anything else is refused before a file is touched."""
    d = config.run_dir
    if d.exists() and not d.is_dir():
        raise ValueError(f"--out {d} is a file: give a new or an empty directory")
    names = sorted({p.name for p in d.iterdir()} - SWEEP_FILES) if d.exists() else []
    if not names:
        return False
    if "config.json" not in names:
        shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
        raise ValueError(
            f"--out {d} is not empty and holds no run ({shown}): give a new or an empty directory (nothing was touched)"
        )
    if is_finished(d):
        raise ValueError(f"--out {d} holds a finished run: choose another --out (nothing was touched)")
    diff = settings_diff(load_config(d), config)
    if diff:
        raise ValueError(
            f"--out {d} holds a run with other settings ({', '.join(diff)} differ): choose another --out, "
            f"or continue that run with --resume {d}"
        )
    return True


def train(config: TrainConfig) -> Path:
    """Train one run into a new (or empty) run directory and return it.

    If ``config.out`` holds an unfinished run of the same settings, that run is continued (as
    :func:`resume` would); any other non-empty directory is refused before anything is written.
    """
    config = config.resolved()
    if _holds_same_run(config):
        print(f"{config.run_dir} holds this run, unfinished: continuing it", flush=True)
        return resume(config.run_dir, **{k: getattr(config, k) for k in RESUME_OVERRIDES})
    return _run(config, resume=False)


def resume(run_dir: str | os.PathLike, **overrides) -> Path:
    """Continue a stopped or killed run from its last checkpoint (from the start if it has none).

    ``overrides`` may set only :data:`RESUME_OVERRIDES` (``quiet``, ``threads``).
    """
    bad = sorted(set(overrides) - set(RESUME_OVERRIDES))
    if bad:
        raise ValueError(
            f"--resume continues a run with its recorded settings; {', '.join(bad)} cannot change "
            f"(only {', '.join(RESUME_OVERRIDES)} can): start a new run instead"
        )
    config = load_config(run_dir)
    config.out = str(run_dir)
    config = dataclasses.replace(config, **overrides)
    if is_finished(run_dir):
        raise ValueError(f"{run_dir} is finished (summary.json exists): nothing to resume")
    return _run(config, resume=True)


def _truncate_csv(path: Path, rows: int) -> None:
    """Keep the header and the first ``rows`` rows (atomically)."""
    lines = []
    if path.exists():
        with path.open(newline="") as f:
            lines = f.readlines()
    atomic_write(path, "".join(lines[: rows + 1]))


def _count_rows(path: Path) -> int:
    with path.open() as f:
        return sum(1 for _ in f) - 1


def _build_model(config: TrainConfig, env, core: Necsa | None, run_dir: Path):
    """The SB3 algorithm of the run, with the NECSA replay buffer when NECSA is on."""
    import torch
    from stable_baselines3 import DDPG, DQN, TD3
    from stable_baselines3.common.noise import NormalActionNoise

    from necsa.adapters.sb3 import NecsaNStepReplayBuffer, NecsaReplayBuffer

    kwargs = dict(
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        gamma=config.gamma,
        train_freq=config.train_freq,
        gradient_steps=1,
        tensorboard_log=str(run_dir / "tb"),
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    buffer_kwargs = {}
    if core is not None:
        buffer_kwargs = dict(necsa=core, mode=config.mode, revision=config.revision, measure=config.measure)
    if config.algo == "dqn":
        n_steps = config.n_steps
        if core is not None:
            kwargs["replay_buffer_class"] = NecsaNStepReplayBuffer if n_steps > 1 else NecsaReplayBuffer
            kwargs["replay_buffer_kwargs"] = dict(
                buffer_kwargs, **({"n_steps": n_steps, "gamma": config.gamma} if n_steps > 1 else {})
            )
        else:
            kwargs["n_steps"] = n_steps
        model = DQN(
            "CnnPolicy",
            env,
            target_update_interval=config.target_update,
            exploration_fraction=config.exploration_steps / config.steps,
            exploration_initial_eps=1.0,
            exploration_final_eps=0.05,
            **kwargs,
        )
        if core is not None:
            from necsa.adapters.features import HiddenFeatures

            trunk = model.q_net.features_extractor.cnn
            with torch.no_grad():
                in_dim = int(trunk(torch.zeros(1, *env.observation_space.shape)).shape[1])
            model.replay_buffer.feature_fn = HiddenFeatures(trunk, in_dim, HIDDEN_FEATURES, seed=config.seed)
        return model
    n_act = int(np.prod(env.action_space.shape))
    kwargs.update(
        tau=config.tau,
        action_noise=NormalActionNoise(np.zeros(n_act), config.exploration_noise * np.ones(n_act)),
        policy_kwargs=dict(net_arch=list(config.hidden_sizes)),
    )
    if core is not None:
        kwargs["replay_buffer_class"] = NecsaReplayBuffer
        kwargs["replay_buffer_kwargs"] = buffer_kwargs
    if config.algo == "td3":
        model = TD3("MlpPolicy", env, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5, **kwargs)
    else:
        model = DDPG("MlpPolicy", env, **kwargs)
    if core is not None and config.measure == "q":

        def q_values(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                obs = torch.as_tensor(observations, dtype=torch.float32)
                act = torch.as_tensor(actions, dtype=torch.float32)
                return model.critic.q1_forward(obs, act).numpy().reshape(-1)

        model.replay_buffer.value_fn = q_values
    return model


def _start_run(config: TrainConfig, core: Necsa | None, resume: bool) -> tuple[Path, Path | None]:
    """The run directory and the checkpoint to resume from (None: start at step 0, config.json written)."""
    from necsa.experiments.checkpoint import latest_checkpoint

    run_dir = config.run_dir
    checkpoint = latest_checkpoint(run_dir) if resume else None
    if resume and checkpoint is None:
        print(f"{run_dir} has no checkpoint yet: starting it again from step 0", flush=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    if checkpoint is None:
        record = dataclasses.asdict(config)
        record["necsa_core"] = core.config.to_dict() if core else None
        record["versions"] = _versions()
        atomic_write(run_dir / "config.json", json.dumps(record, indent=2))
        for name in ("eval.csv", "episodes.csv"):
            (run_dir / name).unlink(missing_ok=True)
    return run_dir, checkpoint


def record_calibration(run_dir: Path, core: Necsa | None, state: dict) -> None:
    """Once an ``auto`` abstraction has chosen (SPEC 12): ``config.json`` gains ``calibration``, the log a line."""
    if core is None or core.calibration is None or state.get("calibration_recorded"):
        return
    path = run_dir / "config.json"
    record = json.loads(path.read_text())
    record["calibration"] = core.calibration.to_dict()
    atomic_write(path, json.dumps(record, indent=2))
    print(f"{run_dir.name}: auto abstraction: {core.calibration.reason}", flush=True)
    state["calibration_recorded"] = True


def new_run_state() -> dict:
    """The run's own bookkeeping, saved in its checkpoints."""
    return {
        "last_eval": float("nan"),
        "last_eval_step": -1,
        "wall_seconds": 0.0,
        "resumed_at": [],
        "checkpoint_step": 0,
        "open_return": [0.0],  # the baseline's open episode (NECSA runs keep it in the buffer)
        "open_length": [0],
        "calibration_recorded": False,
    }


def checkpoint_due(config: TrainConfig, state: dict, step: int, t0: float) -> dict | None:
    """The bookkeeping to save if a checkpoint is due at ``step``, else None.

    Steps come in chunks of ``train_freq``: a checkpoint is taken at the first chunk end past each
    multiple of ``checkpoint_every`` (never at the last step: the finished run needs none).
    """
    every = config.checkpoint_every
    if not every or step // every <= state["checkpoint_step"] // every or step >= config.steps:
        return None
    state["checkpoint_step"] = step
    extra = dict(state, wall_seconds=state["wall_seconds"] + time.perf_counter() - t0)
    extra["eval_rows"] = _count_rows(config.run_dir / "eval.csv")
    extra["episode_rows"] = _count_rows(config.run_dir / "episodes.csv")
    return extra


def _finish_run(run_dir: Path, config: TrainConfig, state: dict, t0: float, core: Necsa | None, save_policy) -> Path:
    """Write the final policy, memory and ``summary.json`` (last: it marks the run finished)."""
    save_policy(run_dir / "policy.pt")
    if core is not None:
        core.save(run_dir / "necsa_memory.npz")
    summary = {
        "steps": config.steps,
        "wall_seconds": state["wall_seconds"] + time.perf_counter() - t0,
        "final_eval_mean": state["last_eval"],
        "patterns": len(core.memory) if core else 0,
        "resumed_at": state["resumed_at"],
    }
    atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2))
    shutil.rmtree(run_dir / "checkpoints", ignore_errors=True)  # the finished run needs none
    return run_dir


def _run(config: TrainConfig, resume: bool) -> Path:
    if config.algo == "rainbow":
        from necsa.experiments.rainbow import run_rainbow

        return run_rainbow(config, resume)
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from tqdm import tqdm

    from necsa.experiments.checkpoint import check_env_savable, load_checkpoint, save_checkpoint

    torch.set_num_threads(config.threads)
    atari = is_atari(config.env)
    # Atari envs carry their own Monitor under the preprocessing (raw full-game scores)
    env = make_env(config.env, training=True) if atari else Monitor(make_env(config.env))
    eval_env = make_env(config.env, training=False) if atari else Monitor(make_env(config.env))
    if config.checkpoint_every:
        check_env_savable(env)
    core = build_core(config, env) if config.necsa else None
    run_dir, checkpoint = _start_run(config, core, resume)
    model = _build_model(config, env, core, run_dir)
    eval_env.reset(seed=config.seed + 10_000)
    state = new_run_state()
    if checkpoint is not None:
        state.update(load_checkpoint(checkpoint, model, env, eval_env, core))
        state["resumed_at"] = [*state["resumed_at"], model.num_timesteps]
        _truncate_csv(run_dir / "eval.csv", state.pop("eval_rows"))
        _truncate_csv(run_dir / "episodes.csv", state.pop("episode_rows"))
    eval_log = _CsvLog(run_dir / "eval.csv", EVAL_COLUMNS)
    episode_log = _CsvLog(run_dir / "episodes.csv", EPISODE_COLUMNS)
    start_step = model.num_timesteps
    bar = tqdm(
        total=config.steps,
        initial=start_step,
        disable=config.quiet,
        unit="step",
        dynamic_ncols=True,
        desc=run_dir.name,
    )
    t0 = time.perf_counter()

    def evaluate(step: int) -> None:
        if atari:  # epsilon-greedy 0.005 as the authors: a greedy policy can stall a game (no FIRE)
            rate, model.exploration_rate = model.exploration_rate, EVAL_EPSILON
        returns, _ = evaluate_policy(
            model, eval_env, n_eval_episodes=config.eval_episodes, deterministic=not atari, return_episode_rewards=True
        )
        if atari:
            model.exploration_rate = rate
        r = np.asarray(returns, dtype=np.float64)
        eval_log.write({"step": step, "mean": r.mean(), "std": r.std(), "min": r.min(), "max": r.max()})
        model.logger.record("eval/mean_return", float(r.mean()))
        state["last_eval"], state["last_eval_step"] = float(r.mean()), step

    class Logger(BaseCallback):
        def _on_training_start(self) -> None:
            # a checkpoint is taken before its step's gradient update: do that update first
            if checkpoint is not None and self.model.num_timesteps > self.model.learning_starts:
                self.model.train(batch_size=self.model.batch_size, gradient_steps=1)

        def _on_rollout_end(self) -> None:
            # SB3 stores a step's transition after on_step, so NECSA's finished episodes are
            # collected here, once the rollout (train_freq steps) is in the buffer
            step = self.num_timesteps
            if core is not None:
                buf = self.model.replay_buffer
                for rec in buf.pop_finished():
                    row = dataclasses.asdict(rec)
                    row["step"] = step - (buf.n_adds - rec.added) * buf.n_envs  # the step the episode ended
                    episode_log.write(row)
                    self.logger.record("necsa/patterns", rec.patterns)
                    self.logger.record("necsa/hit_rate", rec.hit_rate)
                    self.logger.record("necsa/mean_abs_delta", rec.mean_abs_delta)
            record_calibration(run_dir, core, state)
            extra = checkpoint_due(config, state, step, t0)
            if extra is not None:
                save_checkpoint(run_dir, self.model, env, eval_env, core, extra)

        def _on_step(self) -> bool:
            step = self.num_timesteps
            if core is None:  # the learner's episodes, as a NECSA buffer would see them (Atari: lives)
                rewards, dones = self.locals["rewards"], self.locals["dones"]
                for i, (r, done) in enumerate(zip(rewards, dones, strict=True)):
                    state["open_return"][i] += float(r)
                    state["open_length"][i] += 1
                    if done:
                        rec = EpisodeRecord.plain(state["open_return"][i], state["open_length"][i], env=i)
                        episode_log.write(dict(dataclasses.asdict(rec), step=step))
                        state["open_return"][i], state["open_length"][i] = 0.0, 0
            if step % config.eval_every == 0:
                evaluate(step)
            bar.update(1)
            if step % 100 == 0 or step == config.steps:
                post = {"eval": f"{state['last_eval']:.1f}"}
                if core is not None:
                    post["patterns"] = len(core.memory)
                bar.set_postfix(post, refresh=False)
            return True

    try:
        model.learn(
            total_timesteps=config.steps - start_step,
            callback=Logger(),
            tb_log_name="run",
            reset_num_timesteps=checkpoint is None,
            progress_bar=False,
        )
        if state["last_eval_step"] != config.steps:
            evaluate(config.steps)
    finally:
        bar.close()
        eval_log.close()
        episode_log.close()
    model.policy.set_training_mode(False)
    return _finish_run(run_dir, config, state, t0, core, lambda path: torch.save(model.policy.state_dict(), path))
