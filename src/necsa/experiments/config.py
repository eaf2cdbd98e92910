"""A run's settings: :class:`TrainConfig`, composed of the run's identity and protocol, its
backbone's settings and its method's (each owner's :class:`~necsa.experiments.settings.Settings`),
resolved once when it is made, and read back from ``config.json``.

This module is the bottom of the run layer: it imports the registry, the settings and the env
families, never the run layer or a learner, so every other module can import it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from necsa.experiments import registry
from necsa.experiments.envs import family
from necsa.experiments.settings import Settings, check_types, flag
from necsa.io import check_reachable, read_text

__all__ = [
    "ALGOS",
    "BOOKKEEPING",
    "DEVICES",
    "METHOD_NAMES",
    "OWN",
    "RESUME_OVERRIDES",
    "TrainConfig",
    "config_from_record",
    "load_config",
    "settings_diff",
]

Device = Literal["auto", "cpu", "cuda"]

ALGOS: tuple[str, ...] = tuple(registry.BACKBONES)  # the CLI's choices come from these
METHOD_NAMES: tuple[str, ...] = tuple(registry.METHODS)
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

    A run is one method (``method``: ``necsa``, ``emac``, ``gem``, ``necsa-critic`` or ``none``, the
    plain backbone) on one backbone (``algo``); both are rows of :mod:`~necsa.experiments.registry`,
    and each declares its settings (:attr:`backbone_settings`, :attr:`method_settings`). Make one
    from flat settings, as flags and TOML files give them, with :meth:`make`
    (``TrainConfig.make(env="Hopper-v5", method="emac", emac_alpha=0.1)``); a setting that neither
    the method nor the backbone reads is refused by name. A config is resolved when it is made:
    settings left at ``None`` get the method's authors' values where it has them (EMAC's), else the
    backbone's, NECSA's from the task's preset (SPEC section 8); ``config.json`` records the
    resolved values, nested by owner.
    """

    env: str
    """Gymnasium task, e.g. Hopper-v5"""
    algo: str | None = None
    """backbone, a row of the registry (the choices): on MuJoCo default the method's (td3; EMAC ddpg); dqn or
    rainbow on Atari, drqv2 on DMControl pixels"""
    method: str = "necsa"
    """a method of the registry (the choices): necsa (default), emac (EMAC, Kuznetsov & Filchenkov 2021), gem
    (GEM, Hu et al. 2021), eva (EVA, Hansen et al. 2018, on dqn), necsa-critic (NECSA's pattern memory as a
    critic target, EMAC's way) or none (the plain backbone)"""
    seed: int = 0
    """the run's seed (envs, networks, NECSA's projection)"""
    steps: int = 100_000
    """env steps (default 100000); DrQ-v2: env frames"""
    out: str | None = None
    """run directory (default runs/ENV-[METHOD-]ALGO-SEED)"""
    eval_every: int = 5000
    """env steps between evaluations (default 5000)"""
    eval_episodes: int = 10
    """episodes per evaluation (default 10)"""
    checkpoint_every: int = 10_000
    """env steps between checkpoints (default 10000, 0: none)"""
    threads: int = 1
    """torch threads (default 1)"""
    device: Device = "auto"
    """torch device: auto (default: CUDA where there is one), cpu, cuda"""
    quiet: bool = False
    """no progress bar"""
    backbone_settings: Settings | None = None
    """the backbone's settings (its registry row's class); None: all at their defaults"""
    method_settings: Settings | None = None
    """the method's settings (its registry row's class); None: all at their defaults"""

    def __post_init__(self) -> None:
        """Resolve (fill what is left at ``None``) and check, once; messages say what to change."""
        entry = registry.method(self.method)  # an unknown method fails here, naming the known ones
        if self.algo is None:
            self.algo = entry.default_algo
        algo = registry.backbone(self.algo)
        check_types(self, skip=("backbone_settings", "method_settings"))
        self._check_protocol()
        if algo.name not in entry.algos:
            raise ValueError(f"--method {self.method} runs on {' or '.join(entry.algos)}, not --algo {algo.name}")
        self._check_inputs(entry, algo)
        b = self._own(self.backbone_settings, registry.settings_class(algo), f"--algo {algo.name}")
        m = self._own(self.method_settings, registry.settings_class(entry), f"--method {entry.name}")
        values = b.defaults(self.env, algo.name, self.steps)
        values.update(m.defaults(self.env, algo.name, self.steps))  # the method's authors' values win
        b, m = _fill(b, values), _fill(m, values)
        stray = sorted(set(values) - set(b.names()) - set(m.names()))
        if stray:  # a defaults() that names a setting nobody here reads: a bug of that owner
            raise RuntimeError(f"defaults for {', '.join(stray)} have no reader on {self.tag}")
        self.backbone_settings, self.method_settings = b, m
        self.backbone_settings = b.resolve(self)
        self.method_settings = m.resolve(self)
        for s in (self.backbone_settings, self.method_settings):
            check_types(s)
            s.check(self)

    # ------------------------------------------------------------------ making and reading
    @classmethod
    def make(cls, **settings: Any) -> TrainConfig:
        """A config from flat settings (``grid=7``, ``learning_rate=1e-3``), each routed to its owner;
        one that neither this run's method nor its backbone reads is refused, naming who reads it."""
        return _from_flat(dict(settings), strict=True)

    def flat(self) -> dict[str, Any]:
        """Every setting by its flat name: the identity and protocol, the backbone's, the method's."""
        own = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name in OWN}
        return {**own, **self.backbone_settings.values(), **self.method_settings.values()}

    def to_record(self) -> dict[str, Any]:
        """``config.json``'s settings: the identity and protocol, then ``settings`` nested by owner
        (``{"td3": {...}, "necsa": {...}}``; the plain backbone has no method settings)."""
        record: dict[str, Any] = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name in OWN}
        record["settings"] = {self.algo: self.backbone_settings.values()}
        if self.method != "none":
            record["settings"][self.method] = self.method_settings.values()
        return json.loads(json.dumps(record))  # as JSON holds it (tuples are lists)

    @staticmethod
    def _own(given: Settings | None, cls: type, owner: str) -> Settings:
        if given is None:
            return cls()
        if type(given) is not cls:
            raise ValueError(f"{owner} reads {cls.__name__}, not {type(given).__name__}")
        return given

    # ------------------------------------------------------------------ checks
    def _check_protocol(self) -> None:
        if self.out:
            check_reachable(self.out, "--out")  # a loop of links, a link to nowhere: said before the progress bar
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"--seed must be in [0, 2^32), got {self.seed}")
        if not 1 <= self.threads <= MAX_THREADS:
            raise ValueError(
                f"--threads must be in [1, {MAX_THREADS}] (torch threads of one run; this machine has "
                f"{os.cpu_count()} cores), got {self.threads}"
            )
        if self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")
        if self.eval_every < 1 or self.eval_episodes < 1:
            raise ValueError("--eval-every and --eval-episodes must be >= 1")
        if self.checkpoint_every < 0:
            raise ValueError(f"--checkpoint-every must be >= 0 (0: no checkpoints), got {self.checkpoint_every}")

    def _check_inputs(self, entry: registry.MethodEntry, algo: registry.BackboneEntry) -> None:
        """The task's family (state vectors or pixels) is what the backbone learns from."""
        kind = family(self.env).pixels
        pixels = None if algo.inputs == "vector" else algo.inputs
        if kind == pixels:
            return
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

    @property
    def tag(self) -> str:
        """``METHOD-ALGO`` (``necsa-td3``, ``emac-ddpg``), or ``ALGO`` for the plain backbone."""
        algo = self.algo or registry.method(self.method).default_algo
        return algo if self.method == "none" else f"{self.method}-{algo}"

    @property
    def run_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        return Path("runs") / f"{self.env.replace('/', '_')}-{self.tag}-{self.seed}"


# the settings TrainConfig holds itself (identity and protocol); the rest belong to an owner
OWN = frozenset(f.name for f in dataclasses.fields(TrainConfig)) - {"backbone_settings", "method_settings"}


def _fill(settings: Settings, values: dict[str, Any]) -> Settings:
    """``settings`` with its fields left at ``None`` taken from ``values``."""
    fill = {k: v for k, v in values.items() if k in settings.names() and getattr(settings, k) is None}
    return dataclasses.replace(settings, **fill) if fill else settings


def setting_fields() -> dict[str, tuple[type, dataclasses.Field]]:
    """Every flat setting by name, with the class that declares it and its field: the run's own
    first, then each backbone's and each method's in registry order (a setting several owners
    declare, such as ``learning_rate``, is its first owner's)."""
    out = {f.name: (TrainConfig, f) for f in dataclasses.fields(TrainConfig) if f.name in OWN}
    for entry in (*registry.BACKBONES.values(), *registry.METHODS.values()):
        cls = registry.settings_class(entry)
        for f in dataclasses.fields(cls):
            out.setdefault(f.name, (cls, f))
    return out


def known_settings() -> set[str]:
    """Every flat setting name: the run's own and every owner's."""
    return set(setting_fields())


def _from_flat(values: dict[str, Any], strict: bool) -> TrainConfig:
    """Route flat settings to the run's owners and make the config (see :meth:`TrainConfig.make`).

    ``strict``: a name nobody knows, or one this run's method and backbone do not read, is an
    error; otherwise (a record written by an older necsa, which recorded every method's settings
    in every run) it is dropped.
    """
    method = values.get("method", "necsa")
    entry = registry.method(method)
    algo = values.get("algo") or entry.default_algo
    bcls, mcls = registry.settings_class(registry.backbone(algo)), registry.settings_class(entry)
    own = {k: values[k] for k in values if k in OWN}
    rest = {k: v for k, v in values.items() if k not in OWN}
    if strict:
        unknown = sorted(set(rest) - known_settings())
        if unknown:
            raise ValueError(f"unknown settings {', '.join(unknown)}; known: {', '.join(sorted(known_settings()))}")
        unread = sorted(k for k in rest if k not in bcls.names() and k not in mcls.names())
        if unread:
            said = "; ".join(f"{flag(k)} is read by {', '.join(registry.readers(k))}" for k in unread)
            raise ValueError(f"{said}, not by this run (--method {method} --algo {algo}): drop it, or run a "
                             "method or backbone that reads it")  # fmt: skip
    # layer sizes from JSON or TOML are lists (any other value is named by the type check)
    rest = {k: tuple(v) if isinstance(v, list) else v for k, v in rest.items()}
    try:
        b = bcls(**{k: v for k, v in rest.items() if k in bcls.names()})
        m = mcls(**{k: v for k, v in rest.items() if k in mcls.names()})
    except TypeError as e:
        raise ValueError(str(e)) from None
    return TrainConfig(**own, backbone_settings=b, method_settings=m)


def load_config(run_dir: str | os.PathLike) -> TrainConfig:
    """The :class:`TrainConfig` recorded in a run directory's ``config.json`` (any shape a version of
    necsa wrote: nested by owner, or flat with every method's settings)."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"{run_dir} is not a run directory (no config.json)")
    try:
        record = json.loads(read_text(path))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable run config ({e})") from None
    if not isinstance(record, dict) or "env" not in record:
        raise ValueError(f"{path}: not a run config (no env)")
    flat_necsa = "settings" not in record and record.get("method", "necsa") != "none" and record.get("necsa", True)
    if flat_necsa and "score_range" not in record:
        record = dict(
            record, score_range="seen"
        )  # runs recorded before the setting existed normalised by the returns seen
    try:
        return config_from_record(record, strict=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from None


def config_from_record(record: dict[str, Any], strict: bool = True) -> TrainConfig:
    """A :class:`TrainConfig` from a mapping of its settings: flat (a TOML file, a sweep's JSON, a
    ``config.json`` of an older necsa) or nested by owner (``config.json``: ``settings`` maps the
    backbone and the method to theirs).

    ``necsa = true/false``, the setting ``method`` replaced, is read as ``method = "necsa"/"none"``
    (records written before methods existed have it). ``strict``: unknown keys, and settings this
    run does not read, are an error naming them (``config.json`` holds others, such as ``versions``,
    and is read with ``strict=False``, which drops them).
    """
    values = dict(record)
    if "necsa" in values and not isinstance(values["necsa"], dict):
        on = values.pop("necsa")
        if not isinstance(on, bool):
            raise ValueError(f"necsa must be true or false, got {on!r}")
        if "method" in values and values["method"] != ("necsa" if on else "none"):
            raise ValueError(f"necsa = {str(on).lower()} contradicts method = {values['method']!r}: give method only")
        values["method"] = "necsa" if on else "none"
    nested = values.pop("settings", None)
    if nested is not None:
        if not isinstance(nested, dict) or not all(isinstance(v, dict) for v in nested.values()):
            raise ValueError(f"settings must map the backbone and the method to their settings, got {nested!r}")
        owners = {values.get("algo") or registry.method(values.get("method", "necsa")).default_algo,
                  values.get("method", "necsa")}  # fmt: skip
        other = sorted(set(nested) - owners)
        if other:
            raise ValueError(f"settings of {', '.join(other)}: this run is {' and '.join(sorted(owners))}")
        for part in nested.values():
            twice = sorted(set(part) & set(values))
            if twice:  # an edited record: which value is meant cannot be told
                raise ValueError(f"{', '.join(twice)}: given both under settings and beside it: give each once")
            values.update(part)
    if not strict:
        keep = OWN | _readers_of(values)
        values = {k: v for k, v in values.items() if k in keep}
    return _from_flat(values, strict=strict)


def _readers_of(values: dict[str, Any]) -> set[str]:
    """The settings the method and backbone named in ``values`` read."""
    entry = registry.method(values.get("method", "necsa"))
    algo = registry.backbone(values.get("algo") or entry.default_algo)
    return set(registry.setting_names(entry)) | set(registry.setting_names(algo))


def settings_diff(a: TrainConfig, b: TrainConfig) -> list[str]:
    """The settings in which two runs differ, bookkeeping (``out``, ``quiet``, ``threads``) aside."""
    da, db = a.flat(), b.flat()
    return sorted(k for k in da.keys() | db.keys() if k not in BOOKKEEPING and da.get(k, _NONE) != db.get(k, _NONE))


_NONE = object()
