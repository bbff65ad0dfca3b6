"""The one config loader of every process, and its one error.

Every process config is a frozen dataclass loaded from a JSON object (the launcher's
``<run_dir>/config/<process>.json``, a deploy directory's files): :func:`config_from_dict` builds it with
msgspec (types checked on the way in, ``__post_init__`` run), refuses unknown keys at any depth (msgspec
ignores them for dataclasses, and a typo must not fall back to a default), and raises :class:`ConfigError`
with one line naming the field, which ``ballplate service`` prints as it is.
"""
from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from typing import Any, TypeVar

import msgspec

C = TypeVar("C")

# Shared facts of every process's config, defined once.
# lockstep: the robot process's clock drives every participant (deterministic); realtime: wall time paces it
ClockKind = typing.Literal["lockstep", "realtime"]
CLOCK_KINDS: tuple[str, ...] = typing.get_args(ClockKind)


class ConfigError(ValueError):
    """A config (file, section or value) that does not describe a valid configuration: one line, names the field."""


def _check_unknown(cls: Any, data: Any, where: str) -> None:
    """msgspec ignores unknown dataclass fields; a typo in a config must not fall back to a default."""
    if not (dataclasses.is_dataclass(cls) and isinstance(data, dict)):
        return
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown key(s) {', '.join(unknown)} "
                          f"(known: {', '.join(sorted(names))})")
    for k, v in data.items():
        tp = hints[k]
        for cand in (tp, *typing.get_args(tp)):
            if dataclasses.is_dataclass(cand) and isinstance(cand, type):
                _check_unknown(cand, v, f"{where}.{k}" if where else k)


def config_from_dict(cls: type[C], data: dict[str, Any] | None, where: str = "") -> C:
    """Build the (frozen) dataclass ``cls`` from a JSON object; unknown keys or bad values raise
    :class:`ConfigError` naming the field (``where``: the section's name in messages, default the class's)."""
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected an object, got {type(data).__name__}")
    data = dict(data or {})
    _check_unknown(cls, data, where)
    try:
        return msgspec.convert(data, cls)
    except msgspec.ValidationError as exc:
        raise ConfigError(_message(cls, str(exc), where)) from None


_KINDS = {"object": "an object", "array": "a list", "float": "a number", "int": "an integer",
          "bool": "true or false", "str": "a string", "null": "null"}
_EXPECTED = re.compile(r"Expected `([^`]+)`, got `([^`]+)`")


def config_to_dict(config: Any) -> dict[str, Any]:
    """The JSON object of a config dataclass, every field included: what :func:`config_from_dict` builds the
    same config from again (the launcher writes each child's effective config this way)."""
    return msgspec.to_builtins(dataclasses.asdict(config))   # (msgspec alone would leave out the defaults)


def _message(cls: Any, text: str, where: str) -> str:
    """msgspec's ``Expected `float`, got `str` - at `$.station.rate```, in the words of a config file:
    ``station.rate: expected a number, got a string`` (a literal's error lists its choices)."""
    msg, sep, path = text.rpartition(" - at `$")
    if not sep:
        return f"{where or cls.__name__}: {text}"
    path = path.rstrip("`").lstrip(".")
    name = ".".join(p for p in (where, path) if p) or cls.__name__
    if m := _EXPECTED.fullmatch(msg):
        want = " or ".join(_KINDS.get(k, k) for k in m.group(1).split(" | "))
        return f"{name}: expected {want}, got {_KINDS.get(m.group(2), m.group(2))}"
    choices = _literal_choices(cls, path)
    if msg.startswith("Invalid enum value") and choices:
        return f"{name}: {msg[len('Invalid enum value '):]} is not one of {', '.join(map(repr, choices))}"
    return f"{name}: {msg[:1].lower()}{msg[1:]}"


def _literal_choices(cls: Any, path: str) -> tuple[Any, ...]:
    """The choices of the ``Literal`` field at ``path`` (``a.b``) of dataclass ``cls``; () if it is not one."""
    tp: Any = cls
    for part in path.split("."):
        if not (dataclasses.is_dataclass(tp) and isinstance(tp, type)):
            return ()
        tp = typing.get_type_hints(tp).get(part)
        while typing.get_origin(tp) in (typing.Union, types.UnionType):   # Optional[...]: the non-None part
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            tp = args[0] if len(args) == 1 else None
    return typing.get_args(tp) if typing.get_origin(tp) is typing.Literal else ()


def positive(name: str, value: float) -> None:
    """ConfigError unless ``value`` is a finite number > 0."""
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive number (got {value})")
