"""What the configuration dataclasses of every layer share: their choices, checked.

A field typed `Literal[...]` lists its allowed values once, in its annotation (also
`Literal[...] | None`, and `tuple[Literal[...], ...]` for one choice per entry).
`check_choices(self)` in a config's `__post_init__` turns any other value (a typo in
code, a bad value in a checkpoint's JSON config) into a one-line ValueError naming the
class and the field:

    @dataclass(frozen=True)
    class BackboneConfig:
        norm: Literal["batch", "group"] = "group"

        def __post_init__(self) -> None:
            check_choices(self)

Values must match an allowed one in type too (6.0 is not `Literal[6]`, True is not
`Literal[1]`). This module imports nothing of eprecon, so every layer may use it.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Any, Literal, NamedTuple

__all__ = ["Choice", "check_choices", "choices_of"]


class Choice(NamedTuple):
    """One `Literal` field of a config: its allowed values, whether None is allowed
    too, and whether the field is a tuple of such values (one per entry)."""

    name: str
    allowed: tuple[Any, ...]
    optional: bool
    per_entry: bool


def _literal(tp: Any) -> tuple[tuple[Any, ...], bool, bool] | None:
    """(allowed, optional, per_entry) of a `Literal` annotation, or None for another."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return typing.get_args(tp), False, False
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        rest = [a for a in args if a is not type(None)]
        inner = _literal(rest[0]) if len(rest) == 1 and len(rest) < len(args) else None
        return None if inner is None else (inner[0], True, inner[2])
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis and typing.get_origin(args[0]) is Literal:
            return typing.get_args(args[0]), False, True
    return None


@functools.cache
def choices_of(cls: type) -> tuple[Choice, ...]:
    """The `Literal` fields of dataclass `cls`, in declaration order (read once a class:
    the annotations are evaluated in the class's module)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        spec = _literal(hints[f.name])
        if spec is not None:
            out.append(Choice(f.name, *spec))
    return tuple(out)


def _allowed(value: Any, allowed: tuple[Any, ...]) -> bool:
    return any(type(value) is type(a) and value == a for a in allowed)


def _spelled(allowed: tuple[Any, ...]) -> str:
    names = [repr(a) for a in allowed]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def check_choices(config: Any) -> None:
    """Raise ValueError (one line: class, field, allowed values, value) for the first
    `Literal` field of dataclass instance `config` whose value is not allowed."""
    cls = type(config)
    for c in choices_of(cls):
        value = getattr(config, c.name)
        if c.optional and value is None:
            continue
        if c.per_entry:
            ok = isinstance(value, (tuple, list)) and all(_allowed(v, c.allowed)
                                                          for v in value)
            what = f"a tuple of {_spelled(c.allowed)}"
        else:
            ok = _allowed(value, c.allowed)
            what = _spelled(c.allowed)
        if not ok:
            none = " (or None)" if c.optional else ""
            raise ValueError(f"{cls.__name__}.{c.name} must be {what}{none}, got {value!r}")
