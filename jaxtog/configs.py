"""Run configs as nested dicts: loading a ``get_config()`` file, ``--set`` overrides.

The one override parser of every command (``--set section.key=value``) and the one
config-file loader (``train/configs/<family>_<name>.py`` or a user's file). Library
level so that any layer may use it.

API:

* :func:`parse_override` ``("a.b=1e-3") -> (("a", "b"), 0.001)``: the value is a Python
  literal when it parses as one (``3``, ``0.5``, ``True``, ``None``, ``(1, 2)``,
  ``{'k': 1}``), else the raw string.
* :func:`apply_override` ``(config, item, open_sections=())``: set it in a nested dict.
  The key must exist (an unknown key names the known ones), except below a section in
  ``open_sections`` (whose keys a dataclass checks later). The value must be of the kind
  the key holds now: a number for a number (an integer for an integer), a bool for a
  bool, a string for a string, a list/tuple for a sequence, a dict for a section; a key
  that holds None takes anything. Errors are :class:`ConfigError` (a ValueError) naming
  the key and both values.
* :func:`apply_overrides` ``(config, items, open_sections=())``: each in turn.
* :func:`override_dataclass` ``(obj, items, sections=())``: the same on a (frozen)
  dataclass, ``field=value`` or ``section.field=value`` for a nested dataclass field
  named in ``sections``; returns the new object.
* :func:`load_config_file` ``(name, config_dir, prefix, names) -> dict``: ``name`` one of
  ``names`` (the file ``config_dir/<prefix><name>.py``) or a path to a ``.py`` file that
  defines ``get_config() -> dict``. ConfigError names the file or the known names.
"""
from __future__ import annotations

import ast
import dataclasses
import importlib.util
from pathlib import Path
from typing import Any, Mapping, Sequence


class ConfigError(ValueError):
    """A bad config value, override or config file; the message names the key or file."""


def parse_override(item: str) -> tuple[tuple[str, ...], Any]:
    """``"section.key=value"`` -> ``((section, key), value)`` (module doc)."""
    key, sep, raw = item.partition("=")
    parts = tuple(p.strip() for p in key.strip().split("."))
    if not sep or not all(parts):
        raise ConfigError(f"--set expects section.key=value, got {item!r}")
    try:
        value = ast.literal_eval(raw.strip())
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        value = raw
    return parts, value


def _kind_error(current: Any, value: Any) -> str | None:
    """Why ``value`` cannot replace ``current`` (None when it can)."""
    if current is None:
        return None
    if isinstance(current, bool):
        return None if isinstance(value, bool) else "True or False"
    if isinstance(current, int):
        return None if isinstance(value, int) and not isinstance(value, bool) else "an integer"
    if isinstance(current, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return None if ok else "a number"
    if isinstance(current, str):
        return None if isinstance(value, str) or value is None else "a string"
    if isinstance(current, (list, tuple)):
        return None if isinstance(value, (list, tuple)) or value is None else "a list or tuple"
    if isinstance(current, dict):
        return None if isinstance(value, dict) else "a dict (a section)"
    return None


def apply_override(config: dict[str, Any], item: str, open_sections: Sequence[str] = (),
                   defaults: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    """Set ``"section.key=value"`` in the nested dict ``config`` (module doc).

    ``defaults[section][key]``: the value a key of an open section stands for when the
    config does not list it (e.g. a dataclass field's default), so its kind is checked too."""
    parts, value = parse_override(item)
    key = ".".join(parts)
    node = config
    for i, p in enumerate(parts[:-1]):
        if not isinstance(node.get(p), dict):
            where = ".".join(parts[:i]) or "the config"
            raise ConfigError(f"--set {item!r}: {p!r} is not a section of {where} (have {sorted(node)})")
        node = node[p]
    last = parts[-1]
    if last not in node:
        if parts[0] not in open_sections:
            raise ConfigError(f"--set {item!r}: unknown key {last!r}; known: {sorted(node)}")
        current = (defaults or {}).get(parts[0], {}).get(last) if len(parts) == 2 else None
    else:
        current = node[last]
    want = _kind_error(current, value)
    if want is not None:
        raise ConfigError(f"--set {item!r}: {key} must be {want} (now {current!r}), got {value!r}")
    node[last] = float(value) if isinstance(current, float) else value


def apply_overrides(config: dict[str, Any], items: Sequence[str], open_sections: Sequence[str] = (),
                    defaults: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    for item in items:
        apply_override(config, item, open_sections, defaults)


def override_dataclass(obj: Any, items: Sequence[str], sections: Sequence[str] = ()) -> Any:
    """``obj`` with ``field=value`` / ``section.field=value`` items applied (module doc)."""
    for item in items:
        parts, value = parse_override(item)
        if len(parts) > 2 or (len(parts) == 2 and parts[0] not in sections):
            raise ConfigError(f"--set {item!r}: use FIELD=VALUE" + "".join(f" or {s}.FIELD=VALUE" for s in sections))
        head = parts[0] if len(parts) == 2 else None
        sub = getattr(obj, head) if head else obj
        name = parts[-1]
        fields = {f.name for f in dataclasses.fields(sub)}
        if name not in fields:
            raise ConfigError(f"--set {item!r}: {type(sub).__name__} has no field {name!r}; known: {sorted(fields)}")
        want = _kind_error(getattr(sub, name), value)
        if want is not None:
            raise ConfigError(f"--set {item!r}: {'.'.join(parts)} must be {want} (now {getattr(sub, name)!r}), "
                             f"got {value!r}")
        current = getattr(sub, name)
        if isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)
        elif isinstance(current, float):
            value = float(value)
        sub = dataclasses.replace(sub, **{name: value})
        obj = dataclasses.replace(obj, **{head: sub}) if head else sub
    return obj


def load_config_file(name: str, config_dir: str | Path, prefix: str, names: Sequence[str]) -> dict[str, Any]:
    """The dict of ``get_config()`` in ``config_dir/<prefix><name>.py`` or in file ``name``."""
    path = Path(config_dir) / f"{prefix}{name}.py" if name in names else Path(name)
    if not path.is_file() or path.suffix != ".py":
        raise ConfigError(f"--config {name!r}: neither one of {tuple(names)} nor a .py config file")
    spec = importlib.util.spec_from_file_location(f"_config_{prefix}{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not callable(getattr(module, "get_config", None)):
        raise ConfigError(f"{path}: defines no get_config()")
    config = module.get_config()
    if not isinstance(config, dict):
        raise ConfigError(f"{path}: get_config() returned {type(config).__name__}, not a dict")
    return config
