"""One training run: settings (:class:`TrainConfig`), the NECSA core, and the dispatch to a backbone.

A run is NECSA (or the plain baseline with ``necsa=False``) on one backbone: TD3 or DDPG on MuJoCo
and DQN on Atari from Stable-Baselines3 (``sb3.py``), Rainbow on Atari from Tianshou
(``rainbow.py``), DrQ-v2 on DMControl pixels (``drqv2.py``). What every run shares (the run
directory, logs, evaluation, checkpoints, resuming) is the run layer, ``run.py``.

:func:`resume` continues a stopped or killed run from its last checkpoint: the CSV logs are cut
back to the rows written before that checkpoint, so the finished run's logs are the same as those of
a run that was never stopped (the training itself continues bit for bit on the same machine).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from necsa import Necsa
from necsa.adapters.features import HIDDEN_FEATURES
from necsa.core.necsa import BASELINES, FORMS, PROJECTION_RULES
from necsa.experiments.envs import check_vector_spaces, is_atari, is_dmc, make_env
from necsa.experiments.lock import run_lock
from necsa.experiments.presets import drqv2_settings, get_preset
from necsa.experiments.run import BOOKKEEPING, RESUME_OVERRIDES

__all__ = [
    "ALGOS",
    "BACKBONES",
    "BACKBONE_DEFAULTS",
    "BOOKKEEPING",
    "DEVICES",
    "MEASURES",
    "MODES",
    "NECSA_ONLY",
    "PIXEL_ALGOS",
    "RESUME_OVERRIDES",
    "REVISIONS",
    "SWEEP_FILES",
    "TrainConfig",
    "build_core",
    "is_finished",
    "load_config",
    "parse_score_range",
    "resume",
    "resume_locked",
    "settings_diff",
    "train",
    "train_locked",
]

Algo = Literal["td3", "ddpg", "dqn", "rainbow", "drqv2"]
Mode = Literal["state_action", "state", "hidden"]
Revision = Literal["episode", "sample"]
Measure = Literal["returns", "q"]
Device = Literal["auto", "cpu", "cuda"]

ALGOS: tuple[str, ...] = typing.get_args(Algo)  # the CLI's choices come from these
MODES: tuple[str, ...] = typing.get_args(Mode)
REVISIONS: tuple[str, ...] = typing.get_args(Revision)
MEASURES: tuple[str, ...] = typing.get_args(Measure)
DEVICES: tuple[str, ...] = typing.get_args(Device)
PIXEL_ALGOS = {"dqn": "Atari", "rainbow": "Atari", "drqv2": "DMControl"}  # the rest are for state vectors

# TrainConfig settings that only a NECSA run has: a sweep does not cross them for the baselines, and a
# report does not tell baseline runs apart by them
NECSA_ONLY = (
    "preset", "grid", "order", "epsilon", "mode", "revision", "projection_dim", "projection_rule", "bounds", "measure",
    "score_range",
    "baseline", "baseline_rate", "form", "backoff", "prior", "target_hit_rate", "calibration_steps",
    "memory_capacity",
)  # fmt: skip


# backbone settings per algorithm (SPEC section 8): the authors' TD3 for MuJoCo; for DQN and Rainbow the
# authors' Atari settings (lr 1e-4, n-step 3, target update 500, batch 32, buffer 100k) with one
# update every 4 env steps (Nature DQN) and epsilon 1 -> 0.05 over min(1M, steps / 10) steps, since
# the authors' 1M-step schedule would leave a 100k-step run almost random
BACKBONE_DEFAULTS: dict[str, dict] = {
    "td3": dict(learning_rate=3e-4, batch_size=256, buffer_size=1_000_000, learning_starts=10_000, train_freq=1,
                mode="state_action", tau=0.005),
    "ddpg": dict(learning_rate=3e-4, batch_size=256, buffer_size=1_000_000, learning_starts=10_000, train_freq=1,
                 mode="state_action", tau=0.005),
    "dqn": dict(learning_rate=1e-4, batch_size=32, buffer_size=100_000, learning_starts=5_000, train_freq=4,
                n_steps=3, target_update=500, mode="hidden", tau=0.005),
    # Rainbow: the authors' lr 6.25e-5 and one update per 10 env steps (10 envs, 0.1 update per step)
    "rainbow": dict(learning_rate=6.25e-5, batch_size=32, buffer_size=100_000, learning_starts=5_000, train_freq=10,
                    n_steps=3, target_update=500, mode="hidden", tau=0.005),
    # DrQ-v2 (Yarats et al. 2021), counted in frames (action repeat 2): 4000 seed frames, an update every
    # 4 frames (their update_every_steps: 2 counts agent steps), n-step 3, lr 1e-4, batch 256, tau 0.01;
    # the buffer holds 250k agent steps (500k frames: the paper's budget) as single 84x84 frames, 5.3 GB
    # when full; per task (presets.drqv2_settings) walker n-step 1 and batch 512, and the exploration std
    # 1 -> 0.1 over the frames of the task's difficulty under the schedule (official: 200k frames on easy tasks)
    "drqv2": dict(learning_rate=1e-4, batch_size=256, buffer_size=250_000, learning_starts=4_000, train_freq=4,
                  n_steps=3, mode="hidden", tau=0.01),
}  # fmt: skip


@dataclass
class TrainConfig:
    """Everything a run needs; ``config.json`` holds it so that the run can be repeated.

    NECSA settings left at ``None`` come from the task's preset (``presets.py``); backbone settings
    left at ``None`` from :data:`BACKBONE_DEFAULTS` for the algorithm (SPEC section 8), filled in by
    :meth:`resolved` (``config.json`` records the resolved values).
    """

    env: str
    algo: Algo = "td3"
    seed: int = 0
    steps: int = 100_000
    out: str | None = None
    necsa: bool = True
    preset: str = "authors"
    grid: int | None = None
    order: int | None = None
    epsilon: float | None = None
    mode: Mode | None = None
    revision: Revision = "episode"
    measure: Measure = "returns"
    projection_dim: int | str | None = None  # an integer, "auto" (SPEC 12) or None (the preset's)
    projection_rule: str | None = None  # SPEC 2: gaussian (the paper) or uniform (the DrQ-v2 fork); None: the preset's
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
    exploration_steps: int | None = None  # DQN: epsilon 1 -> 0.05 over these steps; DrQ-v2: std 1 -> 0.1
    schedule: str | None = None  # DrQ-v2 exploration: official (DrQ-v2's per task; default) or fork
    gamma: float = 0.99
    tau: float | None = None  # target networks' update rate (0.005; DrQ-v2 0.01)
    exploration_noise: float = 0.1
    checkpoint_every: int = 10_000
    threads: int = 1
    device: Device = "auto"  # torch device of the networks (SB3, DrQ-v2); auto: CUDA where there is one
    quiet: bool = False

    def resolved(self) -> TrainConfig:
        """A copy with every backbone setting left at ``None`` set from :data:`BACKBONE_DEFAULTS`."""
        self.validate()
        values = dict(BACKBONE_DEFAULTS[self.algo])
        if self.algo in ("dqn", "rainbow"):
            values["exploration_steps"] = min(1_000_000, max(1, self.steps // 10))
        if self.algo == "drqv2":
            values["schedule"] = self.schedule or "official"
            task = drqv2_settings(self.env, values["schedule"])
            task.pop("budget")
            values.update(task)
        preset = get_preset(self.env, self.preset)
        values["order"] = preset.order if preset else 3
        if self.score_range is not None:  # one spelling per range, so that runs group and name alike
            sr = parse_score_range(self.score_range)
            values["score_range"] = "seen" if sr is None else f"{sr[0]:g},{sr[1]:g}"
        keep = {k: v for k, v in values.items() if getattr(self, k) is None or k in ("score_range", "schedule")}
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
        kind = "Atari" if is_atari(self.env) else "DMControl" if is_dmc(self.env) else None
        pixels = PIXEL_ALGOS.get(self.algo)
        if kind != pixels:
            algos = " or ".join(a for a, k in PIXEL_ALGOS.items() if k == kind) or "td3 or ddpg"
            what = f"{self.env} is {'an Atari game' if kind == 'Atari' else 'a DMControl task from pixels'}"
            raise ValueError(
                f"{what}: use --algo {algos}"
                if kind
                else f"--algo {self.algo} is for {pixels} (pixels): use td3 or ddpg on {self.env}"
            )
        if self.mode is not None and (kind is not None) != (self.mode == "hidden"):
            raise ValueError(
                f"{kind} runs abstract hidden features: use --mode hidden (the default)"
                if kind
                else f"--mode hidden needs pixels (Atari, DMControl); use state_action or state on {self.env}"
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
        if self.measure == "q" and self.algo not in ("td3", "ddpg"):
            raise ValueError("--measure q needs a critic Q(s, a): it is for td3 and ddpg")
        if self.revision == "sample" and (self.n_steps or 1) > 1:
            raise ValueError("--revision sample works with 1-step returns only: add --n-steps 1 or use episode")
        if self.device == "cuda" and self.algo == "rainbow":
            raise ValueError("--device cuda is not supported with rainbow (its runs use the CPU): use --device cpu")
        if self.revision == "sample" and self.algo in ("rainbow", "drqv2"):
            raise ValueError(f"--revision sample is not supported with {self.algo}: use --revision episode")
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
        if self.projection_rule is not None and self.projection_rule not in PROJECTION_RULES:
            raise ValueError(
                f"--projection-rule must be one of {', '.join(PROJECTION_RULES)}, got {self.projection_rule!r}"
            )
        if self.schedule is not None:
            if self.algo != "drqv2":
                raise ValueError(f"--schedule is DrQ-v2's exploration schedule: it does not apply to {self.algo}")
            drqv2_settings(self.env, self.schedule)  # an unknown schedule fails here
        get_preset(self.env, self.preset)  # unknown preset names fail here

    def _check_types(self) -> None:
        """Every setting has its declared type (a TOML file or a caller can give anything), and numbers are finite."""
        hints = typing.get_type_hints(TrainConfig)
        for f in dataclasses.fields(self):
            v, hint = getattr(self, f.name), hints[f.name]
            kinds = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
            flag = "--" + f.name.replace("_", "-")
            choices = [c for k in kinds if typing.get_origin(k) is Literal for c in typing.get_args(k)]
            if choices and not (isinstance(v, str) and v in choices) and not (v is None and type(None) in kinds):
                raise ValueError(f"{flag} must be one of {', '.join(choices)}, got {v!r}")
            ok = bool(choices) or (v is None and type(None) in kinds) or (isinstance(v, bool) and bool in kinds)
            ok = ok or (not isinstance(v, bool) and isinstance(v, int) and (int in kinds or float in kinds))
            ok = ok or (isinstance(v, float) and float in kinds) or (isinstance(v, str) and str in kinds)
            ok = ok or (
                isinstance(v, tuple) and any(typing.get_origin(k) is tuple for k in kinds)
                and all(isinstance(e, int) and not isinstance(e, bool) and e >= 1 for e in v) and len(v) >= 1
            )  # fmt: skip
            if not ok:
                names = {bool: "bool", int: "int", float: "float", str: "str", type(None): "None"}
                wanted = " or ".join(names.get(k, "positive integers") for k in kinds)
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
            if v is not None and not lo < v <= hi:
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
        from necsa.experiments.drqv2 import FEATURE_DIM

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
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from None


def is_finished(run_dir: str | os.PathLike) -> bool:
    """Whether a run directory holds a finished run (``summary.json`` is written last)."""
    return (Path(run_dir) / "summary.json").exists()


# files a sweep puts into a run directory before the run starts (they do not make it a run)
SWEEP_FILES = frozenset({".lock", "error.txt", "log.txt"})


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
    The run directory's lock (:func:`~necsa.experiments.lock.run_lock`) is held throughout: a
    second process writing the same directory is refused, naming this one.
    """
    config = config.resolved()
    _holds_same_run(config)  # a foreign or finished directory is refused before the lock file goes into it
    with run_lock(config.run_dir):
        return train_locked(config)


def train_locked(config: TrainConfig) -> Path:
    """:func:`train` for a caller that holds the run directory's lock (a sweep's run)."""
    config = config.resolved()
    if _holds_same_run(config):
        print(f"{config.run_dir} holds this run, unfinished: continuing it", flush=True)
        return resume_locked(config.run_dir, **{k: getattr(config, k) for k in RESUME_OVERRIDES})
    return _run(config, resume=False)


def resume(run_dir: str | os.PathLike, **overrides) -> Path:
    """Continue a stopped or killed run from its last checkpoint (from the start if it has none).

    ``overrides`` may set only :data:`RESUME_OVERRIDES` (``quiet``, ``threads``, ``device``). The
    settings in ``config.json`` must be those the checkpoint was trained with (an edited
    ``config.json`` is refused, naming the settings that differ). The run directory's lock is held
    throughout, as in :func:`train`.
    """
    _check_overrides(overrides)
    load_config(run_dir)  # not a run directory: refused before the lock creates anything
    with run_lock(run_dir):
        return resume_locked(run_dir, **overrides)


def _check_overrides(overrides: dict) -> None:
    bad = sorted(set(overrides) - set(RESUME_OVERRIDES))
    if bad:
        raise ValueError(
            f"--resume continues a run with its recorded settings; {', '.join(bad)} cannot change "
            f"(only {', '.join(RESUME_OVERRIDES)} can): start a new run instead"
        )


def resume_locked(run_dir: str | os.PathLike, **overrides) -> Path:
    """:func:`resume` for a caller that holds the run directory's lock."""
    _check_overrides(overrides)
    config = load_config(run_dir)
    config.out = str(run_dir)
    config = dataclasses.replace(config, **overrides)
    if is_finished(run_dir):
        raise ValueError(f"{run_dir} is finished (summary.json exists): nothing to resume")
    return _run(config, resume=True)


BACKBONES = {  # algo -> (module, class): each backbone in its own file, imported when a run needs it
    "td3": ("necsa.experiments.sb3", "SB3Backbone"),
    "ddpg": ("necsa.experiments.sb3", "SB3Backbone"),
    "dqn": ("necsa.experiments.sb3", "SB3Backbone"),
    "rainbow": ("necsa.experiments.rainbow", "RainbowBackbone"),
    "drqv2": ("necsa.experiments.drqv2", "DrQv2Backbone"),
}


def _run(config: TrainConfig, resume: bool) -> Path:
    import importlib

    import torch

    from necsa.experiments.run import execute

    if config.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: torch sees no CUDA device here; use --device cpu or auto (nothing was run)")
    torch.set_num_threads(config.threads)
    core = None
    probe = None if PIXEL_ALGOS.get(config.algo) else make_env(config.env)  # the spaces the core grids
    try:
        if probe is not None:
            check_vector_spaces(probe, config.env, config.algo)
        if config.necsa:
            core = build_core(config, probe)
    finally:
        if probe is not None:
            probe.close()
    module, name = BACKBONES[config.algo]
    return execute(config, getattr(importlib.import_module(module), name), core, resume)
