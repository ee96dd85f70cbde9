"""Configs that check themselves: one validator for the dataclass settings of every stage.

Each config calls :func:`check_config` in ``__post_init__``, so that a typo fails when
the config is made, not after XFeat has run on every image. ``Literal[...]`` fields are
checked against their choices; number ranges are declared by the config.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from typing import Iterable

from ..errors import GsplatlocError

__all__ = ["ConfigError", "check_config"]


class ConfigError(GsplatlocError, ValueError):
    """A setting is out of range or not one of its choices."""


def _literal_choices(hint) -> tuple:
    if typing.get_origin(hint) is typing.Literal:
        return typing.get_args(hint)
    if typing.get_origin(hint) is typing.Union:  # Optional[Literal[...]]
        for arg in typing.get_args(hint):
            if typing.get_origin(arg) is typing.Literal:
                return typing.get_args(arg) + ((None,) if type(None) in typing.get_args(hint) else ())
    return ()


def _number(cfg, name: str):
    v = getattr(cfg, name)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ConfigError(f"{type(cfg).__name__}.{name} must be a finite number, got {v!r}")
    return v


def check_config(cfg, *, positive: Iterable[str] = (), nonnegative: Iterable[str] = (),
                 unit: Iterable[str] = (), integers: Iterable[str] = ()) -> None:
    """Raise :class:`ConfigError` (one line naming the class, field and allowed values)
    unless every ``Literal`` field holds one of its choices, ``positive`` fields are > 0,
    ``nonnegative`` >= 0, ``unit`` in [0, 1] and ``integers`` are ints (None is allowed
    for Optional fields)."""
    cls = type(cfg).__name__
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        choices = _literal_choices(hints.get(f.name))
        if choices and getattr(cfg, f.name) not in choices:
            raise ConfigError(f"{cls}.{f.name} = {getattr(cfg, f.name)!r}: expected one of "
                              f"{', '.join(repr(c) for c in choices)}")
    for name in integers:
        v = getattr(cfg, name)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise ConfigError(f"{cls}.{name} must be an integer, got {v!r}")
    for group, ok, what in ((positive, lambda v: v > 0, "> 0"), (nonnegative, lambda v: v >= 0, ">= 0"),
                            (unit, lambda v: 0 <= v <= 1, "in [0, 1]")):
        for name in group:
            v = _number(cfg, name)
            if v is not None and not ok(v):
                raise ConfigError(f"{cls}.{name} = {v!r}: must be {what}")
