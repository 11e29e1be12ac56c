"""Reading the JSON files of a synthetic dataset, and checking the values they hold.

:func:`read_json` (re-exported from :func:`jaxtog.data.io.read_json`, the library's one
JSON file reader) is the way ``sim`` (and the tools on top of it) opens a JSON file: a
file that is missing, unreadable, not UTF-8, not JSON (``NaN`` / ``Infinity`` literals
included), nested too deeply or holding an absurdly long integer raises a
:class:`jaxtog.data.io.DatasetError` naming it. The checkers below (:func:`number`,
:func:`numbers`, :func:`integer`, :func:`text`, :func:`field`) raise :class:`BadValue`
(a DatasetError too) naming the field; callers add the file (a whole file that is
wrong) or skip and count the record (one record that is wrong).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

from jaxtog.data.io import DatasetError, read_json  # noqa: F401 -- re-exported (sim's JSON reader)

# No coordinate or size of the synthetic world (a 2.4 m table) comes near this: a value
# beyond it is corrupt, not a scene.
MAX_WORLD_M = 10.0


class BadValue(DatasetError):
    """A JSON value of the wrong type or range; the message names the field."""


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def field(obj: Any, key: str, where: str, kind: type | tuple[type, ...] | None = None) -> Any:
    """``obj[key]`` of a JSON object, optionally of type ``kind``; BadValue naming ``where.key``."""
    if not isinstance(obj, dict):
        raise BadValue(f"{where} must be a JSON object, got {_show(obj)}")
    if key not in obj:
        raise BadValue(f"{where} lacks field {key!r}")
    v = obj[key]
    if kind is not None and not isinstance(v, kind):
        names = "/".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
        raise BadValue(f"{where}.{key} must be a {names}, got {_show(v)}")
    return v


def _name(where: str, key: str | None) -> str:
    return (f"{where}.{key}" if where else key) if key else where


def _real_in(x: Any, lo: float, hi: float, positive: bool) -> bool:
    # type() excludes bool; NaN and inf fail the comparisons; ints compare exactly
    return type(x) in (int, float) and lo <= x <= hi and (x > 0 or not positive)


def number(v: Any, where: str, lo: float = -MAX_WORLD_M, hi: float = MAX_WORLD_M, *,
           positive: bool = False, key: str | None = None) -> float:
    """A finite real in ``[lo, hi]`` (``> 0`` if ``positive``); bools and strings are not
    numbers. The field is ``where.key`` (or ``where``), named only when it is wrong."""
    if _real_in(v, lo, hi, positive):
        return float(v)
    rng = f"(0, {hi:g}]" if positive else f"[{lo:g}, {hi:g}]"
    raise BadValue(f"{_name(where, key)} must be a finite number in {rng}, got {_show(v)}")


def numbers(v: Any, n: int | Sequence[int], where: str, lo: float = -MAX_WORLD_M, hi: float = MAX_WORLD_M, *,
            positive: bool = False, key: str | None = None) -> list[float]:
    """A list of ``n`` (or one of the counts ``n``) numbers, each as :func:`number`."""
    counts = (n,) if isinstance(n, int) else tuple(n)
    if not isinstance(v, list) or len(v) not in counts:
        raise BadValue(f"{_name(where, key)} must be a list of {' or '.join(map(str, counts))} numbers, "
                       f"got {_show(v)}")
    if all(_real_in(x, lo, hi, positive) for x in v):
        return [float(x) for x in v]
    return [number(x, f"{_name(where, key)}[{i}]", lo, hi, positive=positive) for i, x in enumerate(v)]


def integer(v: Any, where: str, lo: int, hi: int, *, key: str | None = None) -> int:
    """An integer in ``[lo, hi]`` (not a bool, not a float)."""
    if type(v) is int and lo <= v <= hi:
        return v
    raise BadValue(f"{_name(where, key)} must be an integer in [{lo}, {hi}], got {_show(v)}")


def text(v: Any, where: str, choices: Sequence[str] | None = None, *, key: str | None = None) -> str:
    """A string (one of ``choices`` if given)."""
    if isinstance(v, str) and (choices is None or v in choices):
        return v
    want = f"one of {sorted(choices)}" if choices is not None else "a string"
    raise BadValue(f"{_name(where, key)} must be {want}, got {_show(v)}")


def unit_quat(v: Any, where: str, tol: float = 1e-3, *, key: str | None = None) -> list[float]:
    """A ``(w, x, y, z)`` quaternion of norm 1 (files keep full double precision)."""
    q = numbers(v, 4, where, -1.0 - tol, 1.0 + tol, key=key)
    if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > tol:
        raise BadValue(f"{_name(where, key)} must be a unit quaternion, got {_show(v)}")
    return q
