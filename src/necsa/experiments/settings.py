"""Settings owned by a method or a backbone: one dataclass in its owner's file.

Each owner declares a :class:`Settings` subclass beside its code (``NecsaSettings`` in
``methods/necsa.py``, ``SB3Settings`` in ``backbones/sb3.py``...). A field is one setting: its flag
(``--emac-alpha``) and TOML key (``emac_alpha``) are its name, the string literal under it is the
flag's help, a ``Literal`` type gives its choices, and its default is the setting's default. A
field that defaults to ``None`` is filled, when a run leaves it so, by the class's
:meth:`Settings.defaults` (the authors' values for the task); after that :meth:`Settings.resolve`
sets what follows from other settings and :meth:`Settings.check` refuses what cannot run, naming
the flag. :class:`~necsa.experiments.config.TrainConfig` composes one backbone's and one method's.

This module imports nothing of ``necsa``'s, so that every owner can import it (a hook's ``config`` is
the run's :class:`~necsa.experiments.config.TrainConfig`).
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import textwrap
import types
import typing
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["ReplaySettings", "Settings", "at_least", "check_types", "choices", "field_help", "field_kinds", "flag"]


@dataclass
class Settings:
    """The settings of one method or backbone (see the module docstring); the base has none."""

    @classmethod
    def defaults(cls, env: str, algo: str, steps: int) -> dict[str, Any]:
        """Values for the fields a run leaves at ``None``: the owner's (or its authors') for this task,
        backbone and budget. A method may give its backbone's settings too (EMAC's learning rate)."""
        return {}

    def resolve(self, config: Any) -> Settings:
        """A copy with what follows from the run's other settings set (after :meth:`defaults`)."""
        return self

    def check(self, config: Any) -> None:
        """Raise a ValueError, naming the flag and the fix, for a value this owner cannot run with."""

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The settings' names, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def values(self) -> dict[str, Any]:
        """``{name: value}`` of every setting (tuples kept as tuples)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def flag(name: str) -> str:
    """``emac_alpha`` -> ``--emac-alpha``."""
    return "--" + name.replace("_", "-")


@functools.cache
def field_help(cls: type) -> dict[str, str]:
    """``{field: help}`` from the string literal under each field of ``cls`` and its bases."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):  # no source (a frozen build): flags without help
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for stmt, nxt in zip(body, body[1:], strict=False):
            if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
                if (
                    isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)
                ):
                    out[stmt.target.id] = " ".join(nxt.value.value.split())
    return out


@functools.cache
def field_kinds(cls: type) -> dict[str, tuple[Any, ...]]:
    """``{field: the types its annotation allows}`` (a union's members; ``int | None`` -> (int, None))."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        union = typing.get_origin(hint) in (typing.Union, types.UnionType)
        out[f.name] = typing.get_args(hint) if union else (hint,)
    return out


def choices(kinds: tuple[Any, ...]) -> tuple[str, ...]:
    """The values a ``Literal`` among ``kinds`` allows (empty: none)."""
    return tuple(c for k in kinds if typing.get_origin(k) is Literal for c in typing.get_args(k))


def check_types(obj: Any, skip: tuple[str, ...] = ()) -> None:
    """Every field of the dataclass ``obj`` has its declared type (a TOML file or a caller can give
    anything), numbers are finite and integers exact in a float; the message names the flag."""
    for name, kinds in field_kinds(type(obj)).items():
        if name in skip:
            continue
        v, where = getattr(obj, name), flag(name)
        allowed = choices(kinds)
        if allowed and not (isinstance(v, str) and v in allowed) and not (v is None and type(None) in kinds):
            raise ValueError(f"{where} must be one of {', '.join(allowed)}, got {v!r}")
        ok = bool(allowed) or (v is None and type(None) in kinds) or (isinstance(v, bool) and bool in kinds)
        ok = ok or (not isinstance(v, bool) and isinstance(v, int) and (int in kinds or float in kinds))
        ok = ok or (isinstance(v, float) and float in kinds) or (isinstance(v, str) and str in kinds)
        ok = ok or (
            isinstance(v, tuple) and any(typing.get_origin(k) is tuple for k in kinds)
            and all(isinstance(e, int) and not isinstance(e, bool) and e >= 1 for e in v) and len(v) >= 1
        )  # fmt: skip
        if not ok:
            names = {bool: "bool", int: "int", float: "float", str: "str", type(None): "None"}
            wanted = " or ".join(names.get(k, "positive integers") for k in kinds)
            raise ValueError(f"{where} must be {wanted}, got {v!r}")
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"{where} must be a finite number, got {v!r}")
        if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 2**53:
            raise ValueError(f"{where} is too large: {v}")


def at_least(settings: Any, names: tuple[str, ...], low: float) -> None:
    """Each of ``names`` that is set is ``>= low``, or a ValueError naming its flag."""
    for name in names:
        v = getattr(settings, name)
        if v is not None and v < low:
            raise ValueError(f"{flag(name)} must be >= {low:g}, got {v}")


@dataclass
class ReplaySettings(Settings):
    """What every off-policy backbone with a replay buffer reads (a mixin of each backbone's settings);
    a field left at ``None`` is the backbone's default for the task, or the method's authors' value."""

    learning_rate: float | None = None
    """learning rate of every optimiser (3e-4; DQN 1e-4; Rainbow 6.25e-5; DrQ-v2 1e-4; EMAC 1e-3)"""
    batch_size: int | None = None
    """transitions per gradient step (256; DQN, Rainbow 32; GEM 128)"""
    buffer_size: int | None = None
    """replay buffer capacity in transitions (1M; Atari 100k; DrQ-v2 250k agent steps; GEM 100k)"""
    learning_starts: int | None = None
    """random steps before learning (10000; DQN 5000; EMAC: the authors' per task)"""
    train_freq: int | None = None
    """env steps per update (1; DQN 4; Rainbow 10; DrQ-v2 4 frames; GEM 100)"""
    gamma: float = 0.99
    """discount (0.99)"""

    def check(self, config: Any) -> None:
        names = self.names()
        at_least(self, ("learning_starts",), 0)
        at_least(self, tuple(n for n in _COUNTS if n in names), 1)
        for name in ("gamma", "tau"):
            v = getattr(self, name, None)
            if v is not None and not 0.0 < v <= 1.0:
                raise ValueError(f"--{name} must be in (0, 1], got {v}")
        if self.learning_rate is not None and not self.learning_rate > 0:
            raise ValueError(f"--learning-rate must be > 0, got {self.learning_rate}")


# settings counted in steps or items, at least 1 where a backbone has them
_COUNTS = ("batch_size", "buffer_size", "train_freq", "gradient_steps", "n_steps", "target_update", "exploration_steps")
