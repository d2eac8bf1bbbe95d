"""Config overrides: ``--set KEY=VALUE`` at any depth, typed, checked before any work.

A key is a dotted path through the frozen config dataclasses
(``policy.network.hidden``); the value is validated against that field's type with
pydantic (``"1e-3"`` and ``0.001`` are floats, ``[64, 64]`` is a ``tuple[int, ...]``, a
JSON object builds a nested config such as ``policy.network``), and the config is
rebuilt, so every ``__post_init__`` check runs. Every refusal is one line that names
the key, the value and what is accepted.
"""

from __future__ import annotations

import typing
from dataclasses import fields, is_dataclass, replace

from pydantic import TypeAdapter, ValidationError

from gear_core.config import RunConfig


def _type_name(hint) -> str:
    if is_dataclass(hint):
        return f"a {hint.__name__} (a JSON object of its fields)"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(
        hint, str(hint).replace("typing.", ""))


def _coerce(path: str, hint, value):
    if hint is int and isinstance(value, bool):
        raise ValueError(f"--set {path}={value!r} is not accepted: {path} takes an integer")
    try:
        return TypeAdapter(hint).validate_python(value)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ()))
        reason = err["msg"].removeprefix("Value error, ")
        raise ValueError(f"--set {path}={value!r} is not accepted: {path} takes {_type_name(hint)}"
                         f" ({(where + ': ') if where else ''}{reason})") from None


def _set(obj, parts: list[str], value, path: str):
    name, rest = parts[0], parts[1:]
    names = [f.name for f in fields(obj)]
    if name not in names:
        parent = path[: len(path) - len(".".join(parts))].rstrip(".")
        raise ValueError(f"unknown config field {path!r}; accepted{' under ' + parent if parent else ''}: "
                         + ", ".join(names))
    hint = typing.get_type_hints(type(obj))[name]
    current = getattr(obj, name)
    if rest:
        if not is_dataclass(current):
            raise ValueError(f"unknown config field {path!r}: {path[: len(path) - len('.'.join(rest)) - 1]} "
                             "has no fields")
        new = _set(current, rest, value, path)
    else:
        new = _coerce(path, hint, value)
    try:
        return replace(obj, **{name: new})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--set {path}={value!r} is not accepted: {exc}") from None


# the run's identity, given by the command's own options: an override would contradict
# them (a sweep's run id says s0 while --set seed=1 trains seed 1)
IDENTITY_FIELDS = {"env": "--env", "method": "--method", "labeler": "--labeler", "steps": "--steps", "seed": "--seed"}


def apply_overrides(config: RunConfig, overrides: dict | None) -> RunConfig:
    """``config`` with each ``{"dotted.key": value}`` set, in order. The run's identity
    (``IDENTITY_FIELDS``) is not an override: it is refused, naming the option to use."""
    for key, value in (overrides or {}).items():
        if not isinstance(key, str) or not key or any(not p for p in key.split(".")):
            raise ValueError(f"config key {key!r} is not accepted: give a dotted field name such as policy.lr")
        if key in IDENTITY_FIELDS:
            raise ValueError(f"--set {key}={value!r} is not accepted: the run's {key} is given by "
                             f"{IDENTITY_FIELDS[key]} (for gear sweep: --envs, --methods, --seeds, --steps)")
        config = _set(config, key.split("."), value, key)
    return config
