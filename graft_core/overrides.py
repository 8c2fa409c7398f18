"""Run settings changed by name at any depth of the frozen config: {"model": {"critic": {"hidden": 512}}}.

Every override is checked against the config's own type hints before anything is built: an unknown
setting, a value of the wrong type or outside a setting's choices is a ValueError that names the setting
by its dotted path (`learner.lambda_q`), so a typo never runs a different experiment silently.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any


def apply_overrides(cfg: Any, overrides: dict, path: str = "") -> Any:
    """`cfg` (a frozen dataclass) with `overrides` applied; see `checked_overrides` for the rules."""
    overrides = checked_overrides(cfg, overrides, path)
    changes = {}
    for key, value in overrides.items():
        current = getattr(cfg, key)
        changes[key] = apply_overrides(current, value, f"{path}{key}.") if _is_section(current) else value
    return dataclasses.replace(cfg, **changes)


def checked_overrides(cfg: Any, overrides: dict, path: str = "") -> dict:
    """`overrides` as `cfg` takes them (ints widened to floats where a float is wanted, lists to tuples),
    or a ValueError naming the first setting that does not exist or does not fit."""
    if not isinstance(overrides, dict):
        raise ValueError(f"settings of {path.rstrip('.') or 'the run'} are {{name: value}}, got {overrides!r}")
    fields = {f.name for f in dataclasses.fields(cfg)}
    hints = typing.get_type_hints(type(cfg))
    out = {}
    for key, value in overrides.items():
        name = f"{path}{key}"
        if key not in fields:
            raise ValueError(f"unknown setting {name!r}; {path.rstrip('.') or 'the run'} has {sorted(fields)}")
        current = getattr(cfg, key)
        if _is_section(current):
            if not isinstance(value, dict):
                raise ValueError(f"{name} is a section of settings; set {name}.NAME=VALUE, got {value!r}")
            out[key] = checked_overrides(current, value, f"{name}.")
        else:
            out[key] = _checked_value(name, hints[key], value)
    return out


def nested(dotted: dict[str, Any]) -> dict:
    """{"model.critic.hidden": 512} -> {"model": {"critic": {"hidden": 512}}}."""
    out: dict = {}
    for name, value in dotted.items():
        *sections, key = name.split(".")
        if not key or not all(sections):
            raise ValueError(f"a setting's name is NAME or SECTION.NAME (any depth), got {name!r}")
        node = out
        for section in sections:
            node = node.setdefault(section, {})
            if not isinstance(node, dict):
                raise ValueError(f"{name!r} sets inside a setting that is also given a value")
        node[key] = value
    return out


def dotted(overrides: dict, path: str = "") -> dict[str, Any]:
    """The inverse of `nested`: {"model": {"critic": {"hidden": 512}}} -> {"model.critic.hidden": 512}."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        if isinstance(value, dict):
            out.update(dotted(value, f"{path}{key}."))
        else:
            out[f"{path}{key}"] = value
    return out


def merged(base: dict, more: dict) -> dict:
    """Nested overrides `base` with `more`'s settings on top (a deep merge; neither is changed)."""
    out = dict(base)
    for key, value in more.items():
        out[key] = merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _is_section(value: Any) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def _checked_value(name: str, hint: Any, value: Any) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        if value not in args:
            raise ValueError(f"setting {name} is one of {list(args)}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _checked_value(name, option, value)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError(errors[0] if len(errors) == 1 else f"setting {name}: {value!r} fits none of {args}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"setting {name} wants a list, got {value!r}")
        item = args[0] if args else Any
        return tuple(value if item is Any else (_checked_value(f"{name}[]", item, v) for v in value))
    if hint is float and type(value) is int:
        return float(value)
    if hint in (bool, int, float, str) and type(value) is not hint:
        raise ValueError(f"setting {name} wants a {hint.__name__}, got {value!r}")
    return value
