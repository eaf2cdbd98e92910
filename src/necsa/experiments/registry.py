"""Backbones and methods, one row each: what the rest of ``necsa`` knows about them comes from here.

A **backbone** is a learner (SB3's TD3, DDPG, DQN; Tianshou's Rainbow; our DrQ-v2): its module
implements :class:`~necsa.experiments.run.Backbone`. A **method** is what changes a backbone's
learning (NECSA's reward revision, EMAC's memory term); its module implements
:class:`~necsa.experiments.methods.base.Method`, and ``none`` is the plain backbone. A run is one
method on one backbone: ``necsa train --method emac --algo ddpg``.

Adding either is one file and one row here. Targets are ``"module:attribute"`` strings, imported
only when a run needs them, so that reading the registry (the CLI's choices, a report's labels)
imports no learner and this module imports nothing of ``necsa``'s.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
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
]


@dataclass(frozen=True)
class BackboneEntry:
    """One learner.

    :ivar name: the ``--algo`` value.
    :ivar display: how papers write it (``TD3``, ``DrQ-v2``), for labels.
    :ivar target: ``module:class`` of its :class:`~necsa.experiments.run.Backbone`.
    :ivar inputs: what it learns from: ``vector`` (state vectors: MuJoCo), ``Atari`` or ``DMControl`` (pixels).
    :ivar defaults: its settings when a run leaves them at ``None`` (SPEC section 8). Pixel backbones
        record ``hidden_sizes`` (256, 256) too, unused, as their runs always have.
    """

    name: str
    display: str
    target: str
    inputs: str
    defaults: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class MethodEntry:
    """One method.

    :ivar name: the ``--method`` value.
    :ivar display: the label's prefix (``NECSA`` -> ``NECSA-TD3``); empty for the plain backbone.
    :ivar target: ``module:class`` of its :class:`~necsa.experiments.methods.base.Method`.
    :ivar algos: the backbones it runs on.
    :ivar settings: the :class:`~necsa.experiments.config.TrainConfig` fields only it reads: a sweep
        does not cross them for other methods, and a report does not tell other methods' runs apart
        by them.
    :ivar default_algo: the backbone it runs on when ``--algo`` is not given.
    :ivar defaults: ``module:function`` of ``f(env, algo) -> dict``: settings its authors used
        (backbone settings included) for a run that leaves them at ``None``; empty: none.
    :ivar ported: backbones it runs on that its authors did not use; their labels say ``port``.
    """

    name: str
    display: str
    target: str
    algos: tuple[str, ...]
    settings: tuple[str, ...] = ()
    default_algo: str = "td3"
    defaults: str = ""
    ported: tuple[str, ...] = ()


_VECTOR = dict(learning_rate=3e-4, batch_size=256, buffer_size=1_000_000, learning_starts=10_000, train_freq=1,
               gradient_steps=1, hidden_sizes=(256, 256), mode="state_action", tau=0.005)  # fmt: skip

BACKBONES: dict[str, BackboneEntry] = {
    e.name: e
    for e in (
        # the authors' TD3 for MuJoCo (SPEC section 8); DDPG with the same settings
        BackboneEntry("td3", "TD3", "necsa.experiments.backbones.sb3:SB3Backbone", "vector", _VECTOR),
        BackboneEntry("ddpg", "DDPG", "necsa.experiments.backbones.sb3:SB3Backbone", "vector", _VECTOR),
        # the authors' Atari settings (lr 1e-4, n-step 3, target update 500, batch 32, buffer 100k) with one
        # update every 4 env steps (Nature DQN); epsilon 1 -> 0.05 over min(1M, steps / 10) steps (config.py)
        BackboneEntry("dqn", "DQN", "necsa.experiments.backbones.sb3:SB3Backbone", "Atari",
                      dict(learning_rate=1e-4, batch_size=32, buffer_size=100_000, learning_starts=5_000, train_freq=4,
                           gradient_steps=1, n_steps=3, target_update=500, mode="hidden", tau=0.005,
                           hidden_sizes=(256, 256))),
        # Rainbow: the authors' lr 6.25e-5 and one update per 10 env steps (10 envs, 0.1 update per step)
        BackboneEntry("rainbow", "Rainbow", "necsa.experiments.backbones.rainbow:RainbowBackbone", "Atari",
                      dict(learning_rate=6.25e-5, batch_size=32, buffer_size=100_000, learning_starts=5_000,
                           train_freq=10, n_steps=3, target_update=500, mode="hidden", tau=0.005,
                           hidden_sizes=(256, 256))),
        # DrQ-v2 (Yarats et al. 2021), counted in frames (action repeat 2): 4000 seed frames, an update every
        # 4 frames (their update_every_steps: 2 counts agent steps), n-step 3, lr 1e-4, batch 256, tau 0.01;
        # the buffer holds 250k agent steps (500k frames: the paper's budget) as single 84x84 frames, 5.3 GB
        # when full; per task (backbones/drqv2_tasks.py) walker n-step 1 and batch 512, and the exploration std
        # 1 -> 0.1 over the frames of the task's difficulty under the schedule (official: 200k frames on easy tasks)
        BackboneEntry("drqv2", "DrQ-v2", "necsa.experiments.backbones.drqv2:DrQv2Backbone", "DMControl",
                      dict(learning_rate=1e-4, batch_size=256, buffer_size=250_000, learning_starts=4_000,
                           train_freq=4, n_steps=3, mode="hidden", tau=0.01, hidden_sizes=(256, 256))),
    )
}  # fmt: skip

METHODS: dict[str, MethodEntry] = {
    e.name: e
    for e in (
        MethodEntry("none", "", "necsa.experiments.methods.base:Method", tuple(BACKBONES)),
        MethodEntry(
            "necsa", "NECSA", "necsa.experiments.methods.necsa:NecsaMethod", tuple(BACKBONES),
            settings=("preset", "grid", "order", "epsilon", "mode", "revision", "projection_dim", "projection_rule",
                      "bounds", "measure", "score_range", "baseline", "baseline_rate", "form", "backoff", "prior",
                      "target_hit_rate", "calibration_steps", "memory_capacity"),
        ),
        MethodEntry(
            "emac", "EMAC", "necsa.experiments.methods.emac:EmacMethod", ("ddpg", "td3"),
            settings=("emac_alpha", "emac_k", "emac_beta", "emac_key_dim"),
            default_algo="ddpg", defaults="necsa.experiments.methods.emac:emac_defaults", ported=("td3",),
        ),
        MethodEntry(
            "gem", "GEM", "necsa.experiments.methods.gem:GemMethod", ("td3",), settings=("gem_pairing",),
            defaults="necsa.experiments.methods.gem:gem_defaults",
        ),
        MethodEntry(
            "necsa-critic", "NECSA-critic", "necsa.experiments.methods.necsa_critic:NecsaCriticMethod",
            ("ddpg", "td3"), default_algo="ddpg",
            defaults="necsa.experiments.methods.necsa_critic:necsa_critic_defaults",
            settings=("critic_alpha", "preset", "grid", "order", "mode", "projection_dim", "projection_rule", "bounds"),
        ),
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
