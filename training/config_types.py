"""Loading a typed config from JSON-like values (training/sac_config.py's helpers): a value as
its dataclass field's declared type, the usual range checks, and tuples back to JSON lists."""

from __future__ import annotations

import math
import typing


def typed(name: str, hint, value):
    """``value`` as the field's declared type (JSON ints for floats are fine; bools are not numbers)."""
    def bad(what: str):
        return ValueError(f"config field {name!r} must be {what}, got {value!r}")

    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad("a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if hint is dict:
        if not isinstance(value, dict):
            raise bad("an object of name: value")
        return dict(value)
    if origin is tuple and args[0] is float:
        if not isinstance(value, list | tuple) or any(isinstance(v, bool) or not isinstance(v, int | float)
                                                      for v in value):
            raise bad("a list of numbers")
        return tuple(float(v) for v in value)
    if origin is tuple:
        if not isinstance(value, list | tuple) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise bad("a list of integers")
        return tuple(value)
    if type(None) in args:  # float | None
        return None if value is None else typed(name, next(a for a in args if a is not type(None)), value)
    raise bad(str(hint))


def check_fields(obj, prefix: str, choices: dict, counts=(), positive=(), non_negative=()) -> None:
    """ValueError naming the first field (``prefix`` + name) not among its choices, not a count
    > 0, not a finite number > 0, or not a finite number >= 0."""
    for name, valid in choices.items():
        if getattr(obj, name) not in valid:
            raise ValueError(f"{prefix}{name} must be one of {list(valid)}, got {getattr(obj, name)!r}")
    for name in counts:
        if getattr(obj, name) <= 0:
            raise ValueError(f"{prefix}{name} must be > 0, got {getattr(obj, name)}")
    for names, ok, what in ((positive, lambda v: v > 0, "> 0"), (non_negative, lambda v: v >= 0, ">= 0")):
        for name in names:
            v = getattr(obj, name)
            if not (math.isfinite(v) and ok(v)):
                raise ValueError(f"{prefix}{name} must be a finite number {what}, got {v}")


def jsonable(value):
    """Tuples as lists, all the way down (dicts kept)."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    return [jsonable(v) for v in value] if isinstance(value, list | tuple) else value
