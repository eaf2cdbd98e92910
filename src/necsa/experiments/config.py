"""A run's settings: :class:`TrainConfig`, how it is resolved from the registry and the presets, and read back.

This module is the bottom of ``necsa.experiments``: it imports the registry, the presets and the
env checks, never the run layer or a backbone, so every other module can import it.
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
from typing import Any, Literal

from necsa.core.necsa import BASELINES, FORMS, PROJECTION_RULES
from necsa.experiments import registry
from necsa.experiments.backbones.drqv2_tasks import drqv2_settings
from necsa.experiments.envs import family
from necsa.experiments.methods.presets import get_preset
from necsa.io import check_reachable, read_text

__all__ = [
    "ALGOS",
    "BOOKKEEPING",
    "DEVICES",
    "MEASURES",
    "METHOD_NAMES",
    "MODES",
    "RESUME_OVERRIDES",
    "REVISIONS",
    "TrainConfig",
    "config_from_record",
    "load_config",
    "parse_score_range",
    "settings_diff",
]

Mode = Literal["state_action", "state", "hidden"]
Revision = Literal["episode", "sample"]
Measure = Literal["returns", "q"]
Device = Literal["auto", "cpu", "cuda"]

ALGOS: tuple[str, ...] = tuple(registry.BACKBONES)  # the CLI's choices come from these
METHOD_NAMES: tuple[str, ...] = tuple(registry.METHODS)
MODES: tuple[str, ...] = typing.get_args(Mode)
REVISIONS: tuple[str, ...] = typing.get_args(Revision)
MEASURES: tuple[str, ...] = typing.get_args(Measure)
DEVICES: tuple[str, ...] = typing.get_args(Device)
# settings that never go into a run's identity (how it is shown, not what it computes)
BOOKKEEPING = ("out", "quiet", "threads", "device")
# settings that may change when a run is resumed (they do not change what is computed)
RESUME_OVERRIDES = ("quiet", "threads", "device")
# more torch threads than this exhausts a process's address space (each thread has its stack) long
# before it could help; a run's threads beyond the machine's cores only compete with each other
MAX_THREADS = 256


@dataclass
class TrainConfig:
    """Everything a run needs; ``config.json`` holds it so that the run can be repeated.

    A run is one method (``method``: ``necsa``, ``emac``, ``gem`` or ``none``, the plain backbone) on one
    backbone (``algo``); both are rows of :mod:`~necsa.experiments.registry`. NECSA settings left at
    ``None`` come from the task's preset (``presets.py``); backbone settings left at ``None`` from
    the method's authors' settings where it has them (EMAC's), else from the backbone's defaults
    (SPEC section 8), filled in by :meth:`resolved` (``config.json`` records the resolved values).
    """

    env: str
    algo: str | None = None  # a backbone of the registry; None: the method's (td3 for NECSA, ddpg for EMAC)
    seed: int = 0
    steps: int = 100_000
    out: str | None = None
    method: str = "necsa"  # a method of the registry; "none": the plain backbone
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
    hidden_sizes: tuple[int, ...] | None = None  # MLP backbones only; None: the backbone's (256, 256; GEM 400, 300)
    learning_rate: float | None = None
    train_freq: int | None = None  # env steps between updates
    gradient_steps: int | None = None  # gradient steps per update (1; GEM 200 every 100 env steps)
    n_steps: int | None = None  # n-step returns (DQN)
    target_update: int | None = None  # env steps between target network updates (DQN)
    exploration_steps: int | None = None  # DQN: epsilon 1 -> 0.05 over these steps; DrQ-v2: std 1 -> 0.1
    schedule: str | None = None  # DrQ-v2 exploration: official (DrQ-v2's per task; default) or fork
    gamma: float = 0.99
    tau: float | None = None  # target networks' update rate (0.005; DrQ-v2 0.01)
    exploration_noise: float = 0.1
    # the authors' EMAC buffer marks a time-limit step terminal (no bootstrap there); False: SB3's handling
    timeout_terminal: bool = False
    # EMAC (Kuznetsov & Filchenkov 2021; methods/emac.py); None: the authors' value for the task
    emac_alpha: float | None = None  # weight of the memory term in the critic loss
    emac_k: int | None = None  # nearest neighbours of a lookup
    emac_beta: float | None = None  # prioritised replay's exponent; 0: uniform sampling
    emac_key_dim: int = 4  # dimensions of the random projection of [s; a]
    # NECSA's pattern memory as a critic target (methods/necsa_critic.py); None: EMAC's alpha for the task
    critic_alpha: float | None = None  # weight of the memory term in the critic loss
    # GEM (Hu et al. 2021; methods/gem.py): broadcast (their code: every critic on both targets) or paired
    gem_pairing: str | None = None
    checkpoint_every: int = 10_000
    threads: int = 1
    device: Device = "auto"  # torch device of the networks (SB3, DrQ-v2); auto: CUDA where there is one
    quiet: bool = False

    def resolved(self) -> TrainConfig:
        """A copy with every setting left at ``None`` set: the backbone from the method's, then the
        method's authors' settings (the registry), NECSA's from the task's preset."""
        if self.algo is None:
            self = dataclasses.replace(self, algo=registry.method(self.method).default_algo)  # noqa: PLW0642
        self.validate()
        values = dict(registry.backbone(self.algo).defaults)
        entry = registry.method(self.method)
        if entry.defaults:
            values.update(registry.load(entry.defaults)(self.env, self.algo))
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
            values["score_range"] = "seen" if sr is None else f"{_exact(sr[0])},{_exact(sr[1])}"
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
        if self.out:
            check_reachable(self.out, "--out")  # a loop of links, a link to nowhere: said before the progress bar
        entry, algo = registry.method(self.method), registry.backbone(self.algo or entry_default(self.method))
        if algo.name not in entry.algos:
            raise ValueError(f"--method {self.method} runs on {' or '.join(entry.algos)}, not --algo {algo.name}")
        self._check_method_settings()
        kind = family(self.env).pixels
        pixels = None if algo.inputs == "vector" else algo.inputs
        if kind != pixels:
            by_inputs = {b.name: b.inputs for b in registry.BACKBONES.values() if b.name in entry.algos}
            algos = " or ".join(a for a, k in by_inputs.items() if k == (kind or "vector"))
            if not algos:
                raise ValueError(f"--method {self.method} does not run on {kind or 'state-vector'} tasks ({self.env})")
            what = f"{self.env} is {'an Atari game' if kind == 'Atari' else 'a DMControl task from pixels'}"
            raise ValueError(
                f"{what}: use --algo {algos}"
                if kind
                else f"--algo {algo.name} is for {pixels} (pixels): use {algos} on {self.env}"
            )
        if self.mode is not None and (kind is not None) != (self.mode == "hidden"):
            raise ValueError(
                f"{kind} runs abstract hidden features: use --mode hidden (the default)"
                if kind
                else f"--mode hidden needs pixels (Atari, DMControl); use state_action or state on {self.env}"
            )
        for name in ("learning_starts", "batch_size", "buffer_size", "train_freq", "gradient_steps", "n_steps",
                     "target_update"):  # fmt: skip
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
        if self.algo == "drqv2":
            self._check_drqv2_frames()
        if self.schedule is not None:
            if self.algo != "drqv2":
                raise ValueError(f"--schedule is DrQ-v2's exploration schedule: it does not apply to {self.algo}")
            drqv2_settings(self.env, self.schedule)  # an unknown schedule fails here
        get_preset(self.env, self.preset)  # unknown preset names fail here

    def _check_drqv2_frames(self) -> None:
        """DrQ-v2 counts frames, ``ACTION_REPEAT`` per agent step, and its first update samples
        ``n_steps``-step transitions: the random start steps must hold one."""
        from necsa.experiments.envs.dmc import ACTION_REPEAT

        for name in ("train_freq", "learning_starts"):
            v = getattr(self, name)
            if v is not None and v % ACTION_REPEAT:
                raise ValueError(
                    f"DrQ-v2 counts frames in steps of {ACTION_REPEAT}: --{name.replace('_', '-')} must be a "
                    f"multiple of {ACTION_REPEAT}, got {v}"
                )
        n, start = self.n_steps, self.learning_starts
        if n is not None and start is not None and start < ACTION_REPEAT * n:
            raise ValueError(
                f"--learning-starts {start} is too few frames for DrQ-v2's first update, which samples {n}-step "
                f"transitions: give at least {ACTION_REPEAT * n} ({n} agent steps of {ACTION_REPEAT} frames)"
            )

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
        if not 1 <= self.threads <= MAX_THREADS:
            raise ValueError(
                f"--threads must be in [1, {MAX_THREADS}] (torch threads of one run; this machine has "
                f"{os.cpu_count()} cores), got {self.threads}"
            )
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

    def _check_method_settings(self) -> None:
        """A setting of another method (one with no value by default) given to this run is refused.

        NECSA's own settings are exempt, whichever other method reads them too (``necsa-critic``
        reads its abstraction's): every run records them (the committed baseline records do), and
        they change nothing in a run of a method that does not read them.
        """
        defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
        exempt = set(registry.method("necsa").settings)
        for entry in registry.METHODS.values():
            if entry.name in (self.method, "necsa"):
                continue
            given = [k for k in entry.settings if k not in exempt and getattr(self, k) != defaults[k]]
            if given:
                flags = ", ".join("--" + k.replace("_", "-") for k in given)
                verb = "belongs" if len(given) == 1 else "belong"
                raise ValueError(f"{flags} {verb} to --method {entry.name}, not to this --method {self.method} run")

    @property
    def tag(self) -> str:
        """``METHOD-ALGO`` (``necsa-td3``, ``emac-ddpg``), or ``ALGO`` for the plain backbone."""
        algo = self.algo or entry_default(self.method)
        return algo if self.method == "none" else f"{self.method}-{algo}"

    @property
    def run_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        return Path("runs") / f"{self.env.replace('/', '_')}-{self.tag}-{self.seed}"


def entry_default(method: str) -> str:
    """The backbone a method runs on when ``--algo`` is not given."""
    return registry.method(method).default_algo


def _exact(x: float) -> str:
    """``x`` written so that it reads back as the same float: ``1000`` for 1000.0, ``1234567`` (not
    ``%g``'s ``1.23457e+06``), ``0.1`` (the shortest repr that round-trips)."""
    return str(int(x)) if x.is_integer() and abs(x) < 2**53 else repr(x)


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


def load_config(run_dir: str | os.PathLike) -> TrainConfig:
    """The :class:`TrainConfig` recorded in a run directory's ``config.json``."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"{run_dir} is not a run directory (no config.json)")
    try:
        record = json.loads(read_text(path))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable run config ({e})") from None
    if not isinstance(record, dict) or "env" not in record:
        raise ValueError(f"{path}: not a run config (no env)")
    if record.get("method", "necsa") != "none" and "score_range" not in record and record.get("necsa", True):
        record = dict(
            record, score_range="seen"
        )  # runs recorded before the setting existed normalised by the returns seen
    try:
        return config_from_record(record, strict=False).resolved()
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from None


def config_from_record(record: dict[str, Any], strict: bool = True) -> TrainConfig:
    """A :class:`TrainConfig` from a mapping of its settings (a TOML file, ``config.json``, a sweep's JSON).

    ``necsa = true/false``, the setting ``method`` replaced, is read as ``method = "necsa"/"none"``
    (records written before methods existed have it). ``strict``: unknown keys are an error, naming
    them (``config.json`` holds others, such as ``versions``, and is read with ``strict=False``).
    """
    values = dict(record)
    if "necsa" in values:
        on = values.pop("necsa")
        if not isinstance(on, bool):
            raise ValueError(f"necsa must be true or false, got {on!r}")
        if "method" in values and values["method"] != ("necsa" if on else "none"):
            raise ValueError(f"necsa = {str(on).lower()} contradicts method = {values['method']!r}: give method only")
        values["method"] = "necsa" if on else "none"
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - fields)
    if strict and unknown:
        raise ValueError(f"unknown settings {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    values = {k: v for k, v in values.items() if k in fields}
    if isinstance(values.get("hidden_sizes"), list):  # (any other value is named by TrainConfig's check)
        values["hidden_sizes"] = tuple(values["hidden_sizes"])
    return TrainConfig(**values)


def settings_diff(a: TrainConfig, b: TrainConfig) -> list[str]:
    """The settings in which two runs differ, bookkeeping (``out``, ``quiet``, ``threads``) aside."""
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    return sorted(k for k in da if k not in BOOKKEEPING and da[k] != db[k])
