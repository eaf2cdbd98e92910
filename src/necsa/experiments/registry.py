"""Backbones and methods, one row each: what the rest of ``necsa`` knows about them comes from here.

A **backbone** is a learner (SB3's TD3, DDPG, DQN; Tianshou's Rainbow; our DrQ-v2): its module
implements :class:`~necsa.experiments.run.Backbone`. A **method** is what changes a backbone's
learning (NECSA's reward revision, EMAC's memory term); its module implements
:class:`~necsa.experiments.methods.base.Method`, and ``none`` is the plain backbone. A run is one
method on one backbone: ``necsa train --method emac --algo ddpg``.

Adding either is one file and one row here: the file holds its class and its settings (a
:class:`~necsa.experiments.settings.Settings` dataclass: the flags, their help, defaults and checks).
Targets are ``"module:attribute"`` strings, imported only when a run needs them, so that reading the
registry (the CLI's choices, a report's labels) imports no learner and this module imports nothing
of ``necsa``'s; a settings class lives in a module that imports no learner either.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

__all__ = [
    "BACKBONES",
    "METHODS",
    "BackboneEntry",
    "MethodEntry",
    "backbone",
    "display_name",
    "load",
    "method",
    "readers",
    "setting_names",
    "settings_class",
]


@dataclass(frozen=True)
class BackboneEntry:
    """One learner.

    :ivar name: the ``--algo`` value.
    :ivar display: how papers write it (``TD3``, ``DrQ-v2``), for labels.
    :ivar target: ``module:class`` of its :class:`~necsa.experiments.run.Backbone`.
    :ivar inputs: what it learns from: ``vector`` (state vectors: MuJoCo), ``Atari`` or ``DMControl`` (pixels).
    :ivar settings: ``module:class`` of its :class:`~necsa.experiments.settings.Settings` (the settings it
        reads, their defaults and checks), in a module that imports no learner.
    """

    name: str
    display: str
    target: str
    inputs: str
    settings: str


@dataclass(frozen=True)
class MethodEntry:
    """One method.

    :ivar name: the ``--method`` value.
    :ivar display: the label's prefix (``NECSA`` -> ``NECSA-TD3``); empty for the plain backbone.
    :ivar target: ``module:class`` of its :class:`~necsa.experiments.methods.base.Method`.
    :ivar algos: the backbones it runs on.
    :ivar settings: ``module:class`` of its :class:`~necsa.experiments.settings.Settings`: the settings
        only it reads, their defaults (its authors', backbone settings included) and checks.
    :ivar default_algo: the backbone it runs on when ``--algo`` is not given.
    :ivar ported: backbones it runs on that its authors did not use; their labels say ``port``.
    """

    name: str
    display: str
    target: str
    algos: tuple[str, ...]
    settings: str = "necsa.experiments.settings:Settings"
    default_algo: str = "td3"
    ported: tuple[str, ...] = ()


_SB3 = _BACKBONES = "necsa.experiments.backbones."
BACKBONES: dict[str, BackboneEntry] = {
    e.name: e
    for e in (
        BackboneEntry("td3", "TD3", _SB3 + "sb3:SB3Backbone", "vector", _SB3 + "sb3:ActorCriticSettings"),
        BackboneEntry("ddpg", "DDPG", _SB3 + "sb3:SB3Backbone", "vector", _SB3 + "sb3:ActorCriticSettings"),
        BackboneEntry("dqn", "DQN", _SB3 + "sb3:SB3Backbone", "Atari", _SB3 + "sb3:DQNSettings"),
        BackboneEntry("rainbow", "Rainbow", _BACKBONES + "rainbow:RainbowBackbone", "Atari",
                      _BACKBONES + "rainbow:RainbowSettings"),
        BackboneEntry("drqv2", "DrQ-v2", _BACKBONES + "drqv2:DrQv2Backbone", "DMControl",
                      _BACKBONES + "drqv2_tasks:DrQv2Settings"),
        BackboneEntry("crossq", "CrossQ", _SB3 + "sb3:SB3Backbone", "vector", _SB3 + "sb3:CrossQSettings"),
    )
}  # fmt: skip

_METHODS = "necsa.experiments.methods."
METHODS: dict[str, MethodEntry] = {
    e.name: e
    for e in (
        MethodEntry("none", "", _METHODS + "base:Method", tuple(BACKBONES)),
        MethodEntry("necsa", "NECSA", _METHODS + "necsa:NecsaMethod", tuple(BACKBONES),
                    settings=_METHODS + "necsa:NecsaSettings"),
        MethodEntry("emac", "EMAC", _METHODS + "emac:EmacMethod", ("ddpg", "td3"),
                    settings=_METHODS + "emac:EmacSettings", default_algo="ddpg", ported=("td3",)),
        MethodEntry("gem", "GEM", _METHODS + "gem:GemMethod", ("td3",), settings=_METHODS + "gem:GemSettings"),
        MethodEntry("eva", "EVA", _METHODS + "eva:EvaMethod", ("dqn",), settings=_METHODS + "eva:EvaSettings",
                    default_algo="dqn"),
        MethodEntry("necsa-critic", "NECSA-critic", _METHODS + "necsa_critic:NecsaCriticMethod", ("ddpg", "td3"),
                    settings=_METHODS + "necsa_critic:NecsaCriticSettings", default_algo="ddpg"),
    )
}  # fmt: skip


def backbone(name: str) -> BackboneEntry:
    """The row of ``--algo name``, or a ValueError listing the known ones."""
    try:
        return BACKBONES[name]
    except (KeyError, TypeError):
        raise ValueError(f"--algo must be one of {', '.join(BACKBONES)}, got {name!r}") from None


def method(name: str) -> MethodEntry:
    """The row of ``--method name``, or a ValueError listing the known ones."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise ValueError(f"--method must be one of {', '.join(METHODS)}, got {name!r}") from None


def display_name(method_name: str, algo: str) -> str:
    """A run's kind as a label: ``NECSA-TD3``, ``EMAC-DDPG``, ``EMAC-TD3 (port)``, ``TD3``."""
    m, b = method(method_name), BACKBONES.get(algo)
    base = b.display if b else str(algo).upper()
    if not m.display:
        return base
    return f"{m.display}-{base}" + (" (port)" if algo in m.ported else "")


def load(target: str) -> Any:
    """The attribute a ``module:attribute`` target names (imported now)."""
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def settings_class(entry: BackboneEntry | MethodEntry) -> type:
    """The :class:`~necsa.experiments.settings.Settings` class of a backbone's or a method's row."""
    return load(entry.settings)


def setting_names(entry: BackboneEntry | MethodEntry) -> tuple[str, ...]:
    """The settings a backbone or a method reads (its settings class's fields)."""
    return settings_class(entry).names()


def readers(name: str) -> list[str]:
    """Who reads the setting ``name``: ``["--method necsa", "--algo dqn", ...]`` (empty: nobody)."""
    out = [f"--method {m.name}" for m in METHODS.values() if name in setting_names(m)]
    return out + [f"--algo {b.name}" for b in BACKBONES.values() if name in setting_names(b)]
