"""Checks of a parsed scene JSON (:mod:`sim.scene`'s format) before a spec is built from it.

:func:`check_scene_json` raises :class:`sim.json_values.BadValue` naming the first field
that the physics, the renderer or the trials could not use: a missing field, a value of
the wrong type, a non-finite or out-of-range number, a size that is not positive, a
quaternion that is not a unit one, a camera matrix that is not a rotation, an unknown
category, affordance or material, or a repeated instance id.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from jaxtog.affordances import AFFORDANCES
from sim import json_values as jv
from sim.objects import CATEGORIES, MATERIALS

GEOM_SIZES = {"box": 3, "capsule": 2, "sphere": 1}          # MuJoCo size parameters per type
_BIG = 2 ** 63


def _geom(g: Any, ctx: str) -> None:
    t = jv.text(jv.field(g, "type", ctx), ctx, tuple(GEOM_SIZES), key="type")
    jv.text(jv.field(g, "name", ctx), ctx, key="name")
    jv.numbers(jv.field(g, "size", ctx), GEOM_SIZES[t], ctx, positive=True, key="size")
    jv.numbers(jv.field(g, "pos", ctx), 3, ctx, key="pos")
    jv.unit_quat(jv.field(g, "quat", ctx), ctx, key="quat")
    if "rgba" in g:
        jv.numbers(g["rgba"], 4, ctx, 0.0, 1.0, key="rgba")
    if "density" in g:
        jv.number(g["density"], ctx, hi=1e5, positive=True, key="density")
    if "friction" in g:
        jv.numbers(g["friction"], 3, ctx, 0.0, 100.0, key="friction")
    if "condim" in g:
        jv.integer(g["condim"], ctx, 1, 6, key="condim")
    if "material" in g:
        jv.text(g["material"], ctx, MATERIALS, key="material")


def _object(o: Any, ctx: str) -> int:
    iid = jv.integer(jv.field(o, "instance_id", ctx), ctx, 1, 255, key="instance_id")
    jv.text(jv.field(o, "category", ctx), ctx, CATEGORIES, key="category")
    jv.integer(jv.field(o, "seed", ctx), ctx, -_BIG, _BIG - 1, key="seed")
    jv.numbers(jv.field(o, "pos", ctx), 3, ctx, key="pos")
    jv.unit_quat(jv.field(o, "quat", ctx), ctx, key="quat")
    parts = jv.field(o, "parts", ctx, list)
    if not parts:
        raise jv.BadValue(f"{ctx}.parts is empty")
    for j, p in enumerate(parts):
        pc = f"{ctx}.parts[{j}]"
        jv.text(jv.field(p, "name", pc), pc, key="name")
        for k, a in enumerate(jv.field(p, "affordances", pc, list)):
            jv.text(a, f"{pc}.affordances[{k}]", AFFORDANCES)
        geoms = jv.field(p, "geoms", pc, list)
        if not geoms:
            raise jv.BadValue(f"{pc}.geoms is empty")
        for k, g in enumerate(geoms):
            _geom(g, f"{pc}.geoms[{k}]")
    return iid


def _camera(c: Any, ctx: str) -> None:
    jv.number(jv.field(c, "fovy", ctx), ctx, 1.0, 179.0, key="fovy")
    jv.integer(jv.field(c, "width", ctx), ctx, 1, 65535, key="width")
    jv.integer(jv.field(c, "height", ctx), ctx, 1, 65535, key="height")
    jv.numbers(jv.field(c, "pos", ctx), 3, ctx, key="pos")
    rows = jv.field(c, "xmat", ctx, list)
    if len(rows) != 3:
        raise jv.BadValue(f"{ctx}.xmat must be 3 rows of 3 numbers")
    xmat = np.asarray([jv.numbers(r, 3, f"{ctx}.xmat[{i}]", -1.001, 1.001) for i, r in enumerate(rows)])
    if np.abs(xmat.T @ xmat - np.eye(3)).max() > 1e-4 or np.linalg.det(xmat) < 0:
        raise jv.BadValue(f"{ctx}.xmat is not a rotation")


def _section(d: dict, key: str, kind: type | tuple[type, ...], default: Any) -> Any:
    return jv.field(d, key, "scene", kind) if key in d else default


def check_scene_json(d: Any, fmt: str) -> None:
    """Raise BadValue unless ``d`` is a scene of format ``fmt`` whose values can be used."""
    got = jv.field(d, "format", "scene")
    if got != fmt:
        raise jv.BadValue(f"format {got!r:.40}, expected {fmt!r}")
    ids = [_object(o, f"objects[{i}]") for i, o in enumerate(jv.field(d, "objects", "scene", list))]
    if len(set(ids)) != len(ids):
        raise jv.BadValue(f"objects: instance ids {ids} repeat")
    cams = _section(d, "cameras", dict, {})
    for name, c in cams.items():
        _camera(c, f"cameras[{name!r}]")
    view = _section(d, "view", (str, type(None)), None)
    if view is not None and view not in cams:
        raise jv.BadValue(f"view {view!r:.40} is not one of the cameras {sorted(cams)}")
    table = _section(d, "table", dict, {})
    if "size" in table:
        jv.numbers(table["size"], 3, "table.size", positive=True)
    physics = _section(d, "physics", dict, {})
    if "timestep" in physics:
        jv.number(physics["timestep"], "physics.timestep", hi=0.1, positive=True)
    jv.integer(_section(d, "appearance", dict, {}).get("texture_seed", 0), "appearance.texture_seed", -_BIG, _BIG - 1)
    for key in ("scene_index", "seed"):
        jv.integer(d.get(key, 0), key, -_BIG, _BIG - 1)
    if not all(isinstance(x, dict) for x in _section(d, "lights", list, [])):
        raise jv.BadValue("lights must be a list of objects")
    _section(d, "headlight", dict, {})
