"""Scenes: objects dropped on a table, settled by MuJoCo, saved as a rebuildable spec.

A :class:`SceneSpec` holds everything needed to rebuild a scene for physics or
rendering: the table, every object (category, instance seed, settled body pose, parts
with their geoms in the body frame), lights, cameras and the appearance seed. It is
saved per image as ``<sequence>/scene/<stem>.json``::

    {"format": "jaxtog-sim-scene/1", "scene_index": 7, "seed": 0, "view": "top",
     "physics": {"timestep": 0.002, "gravity": [0, 0, -9.81]},
     "table": {"size": [hx, hy, hz], "pos": [0, 0, -hz], "friction": [...], "condim": 6},
     "objects": [{"instance_id": 1, "category": "hammer", "class_id": 1, "seed": 123,
                  "pos": [x, y, z], "quat": [w, x, y, z],          # settled body pose
                  "parts": [{"name": "handle", "affordances": ["grasp"],
                             "geoms": [{"name": "obj1/handle/0", "type": "capsule",
                                        "size": [r, half_len], "pos": [...], "quat": [...],
                                        "rgba": [...], "material": "wood",
                                        "density": 700.0, "friction": [...], "condim": 3}]}]}],
     "lights": [...], "headlight": {...}, "appearance": {"texture_seed": 42},
     "cameras": {"top": {camera}, "oblique": {camera}}, "camera": {camera of this view}}

Camera: ``fovy`` (degrees, vertical), ``width``, ``height``, ``pos`` (world), ``xmat``
(3x3 as a list of rows, equal to MuJoCo's ``data.cam_xmat.reshape(3, 3)``: its columns
are the camera's x (right), y (up) and z (backward; it looks along -z) axes), ``quat``
(the same rotation, w x y z), ``K`` (3x3 intrinsics: fx = fy = (H/2)/tan(fovy/2),
cx = W/2, cy = H/2, continuous pixel coordinates with pixel (i, j) covering [j, j+1) x
[i, i+1)), ``world_T_cam`` (4x4 pose of the OpenCV camera frame -- x right, y down, z
forward -- in the world) and ``cam_T_world`` (its inverse: the extrinsics, world ->
camera).

:func:`scene_mjcf` turns a spec into MJCF with hooks for a gripper (``extra_*``),
:func:`object_primitives` lists every object's geoms in the world frame.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from jaxtog.data.io import DatasetError
from sim.json_values import BadValue, read_json
from sim.objects import MATERIALS, ObjectModel, class_id, get_category, make_object
from sim.objects.primitives import (GeomArray, aabb, axis_angle_quat, column_extent, geom_array,
                                    quat_mul)
from sim.scene_checks import check_scene_json

FORMAT = "jaxtog-sim-scene/1"
TABLE_HALF = (1.2, 1.2, 0.02)      # top surface at z = 0
TABLE_FRICTION = (0.9, 0.02, 0.002)  # rolling friction stops spheres and cans rolling away
OBJECT_CONDIM = 3
TABLE_CONDIM = 6
TEXTURE_SIZES = {"table": 256, "wood": 128, "speckle": 64, "stripes": 128, "metal": 64, "floor": 64}
TEXTURE_BANKS = 256
TEXREPEAT = {"table": 1.6, "wood": 12.0, "speckle": 20.0, "stripes": 10.0, "metal": 15.0, "floor": 2.0}


class SceneError(DatasetError):
    """A scene file is malformed; the message names the file and field."""


# --------------------------------------------------------------------------- specs
@dataclasses.dataclass
class CameraSpec:
    name: str
    fovy: float
    width: int
    height: int
    pos: np.ndarray            # [3] world position
    xmat: np.ndarray           # [3, 3] like data.cam_xmat: columns = camera x (right),
                               # y (up), z (backward) axes in the world

    @property
    def K(self) -> np.ndarray:
        f = (self.height / 2) / math.tan(math.radians(self.fovy) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])

    @property
    def world_T_cam(self) -> np.ndarray:
        """4x4 pose of the OpenCV camera frame (x right, y down, z forward) in the world."""
        t = np.eye(4)
        t[:3, :3] = self.xmat @ np.diag([1.0, -1.0, -1.0])
        t[:3, 3] = self.pos
        return t

    @property
    def cam_T_world(self) -> np.ndarray:
        """4x4 extrinsics: world points -> OpenCV camera frame."""
        r = self.xmat @ np.diag([1.0, -1.0, -1.0])
        t = np.eye(4)
        t[:3, :3] = r.T
        t[:3, 3] = -r.T @ self.pos
        return t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``[..., 3]`` -> (pixels ``[..., 2]`` continuous (x, y), depth ``[...]`` m)."""
        p = np.asarray(points, np.float64)
        ext = self.cam_T_world
        pc = p @ ext[:3, :3].T + ext[:3, 3]
        k = self.K
        z = pc[..., 2]
        uv = np.stack([k[0, 0] * pc[..., 0] / z + k[0, 2], k[1, 1] * pc[..., 1] / z + k[1, 2]], -1)
        return uv, z

    def to_json(self) -> dict:
        from sim.objects.primitives import mat_to_quat
        return {"name": self.name, "fovy": self.fovy, "width": self.width, "height": self.height,
                "pos": _l(self.pos), "xmat": _l(self.xmat), "quat": _l(mat_to_quat(self.xmat)),
                "K": _l(self.K), "world_T_cam": _l(self.world_T_cam), "cam_T_world": _l(self.cam_T_world)}


@dataclasses.dataclass
class ObjectInstance:
    instance_id: int
    category: str
    seed: int
    pos: np.ndarray            # [3] body frame origin in the world
    quat: np.ndarray           # [4] (w, x, y, z)
    parts: list[dict]          # [{"name", "affordances", "geoms": [geom dicts, body frame]}]

    @property
    def class_id(self) -> int:
        return class_id(self.category)

    def body_geoms(self) -> GeomArray:
        """The geoms in the body frame (cached per ``parts`` list: parts are not edited in
        place, a changed object gets a new list, as :func:`renumber` does). Read-only."""
        cached = self.__dict__.get("_body_geoms")
        if cached is not None and cached[0] is self.parts:
            return cached[1]
        gs = [g for p in self.parts for g in p["geoms"]]
        ga = geom_array([g["type"] for g in gs], [g["size"] for g in gs], [g["pos"] for g in gs],
                        [g["quat"] for g in gs])
        self.__dict__["_body_geoms"] = (self.parts, ga)
        return ga

    def moved(self, pos, quat) -> "ObjectInstance":
        """The same object at another body pose (sharing parts and their cached geoms)."""
        out = dataclasses.replace(self, pos=np.asarray(pos, np.float64), quat=np.asarray(quat, np.float64))
        if "_body_geoms" in self.__dict__:
            out.__dict__["_body_geoms"] = self.__dict__["_body_geoms"]
        return out

    def world_geoms(self) -> GeomArray:
        return self.body_geoms().transformed(self.pos, self.quat)

    def geom_parts(self) -> list[int]:
        """Part index of every geom, in geom order."""
        return [i for i, p in enumerate(self.parts) for _ in p["geoms"]]

    def to_json(self) -> dict:
        return {"instance_id": self.instance_id, "category": self.category, "class_id": self.class_id,
                "seed": self.seed, "pos": _l(self.pos), "quat": _l(self.quat), "parts": self.parts}


@dataclasses.dataclass
class SceneSpec:
    objects: list[ObjectInstance]
    cameras: dict[str, CameraSpec]
    lights: list[dict]
    headlight: dict
    texture_seed: int
    scene_index: int = 0
    seed: int = 0
    view: str | None = None
    timestep: float = 0.002
    table_half: tuple[float, float, float] = TABLE_HALF
    extra: dict = dataclasses.field(default_factory=dict)

    @property
    def camera(self) -> CameraSpec | None:
        return self.cameras.get(self.view) if self.view else None

    def to_json(self) -> dict:
        hz = self.table_half[2]
        out = {"format": FORMAT, "scene_index": self.scene_index, "seed": self.seed, "view": self.view,
               "physics": {"timestep": self.timestep, "gravity": [0.0, 0.0, -9.81]},
               "table": {"size": list(self.table_half), "pos": [0.0, 0.0, -hz],
                         "friction": list(TABLE_FRICTION), "condim": TABLE_CONDIM},
               "objects": [o.to_json() for o in self.objects],
               "lights": self.lights, "headlight": self.headlight,
               "appearance": {"texture_seed": self.texture_seed},
               "cameras": {k: c.to_json() for k, c in self.cameras.items()}}
        if self.camera is not None:
            out["camera"] = self.camera.to_json()
        out.update(self.extra)
        return out


def _l(a) -> Any:
    return np.asarray(a, np.float64).tolist()


def object_instance(model: ObjectModel, instance_id: int, pos, quat) -> ObjectInstance:
    """An :class:`ObjectModel` placed in a scene (geoms become JSON-ready dicts)."""
    parts = []
    k = 0
    for p in model.parts:
        geoms = []
        for g in p.geoms:
            geoms.append({"name": f"obj{instance_id}/{p.name}/{k}", "type": g.type, "size": list(g.size),
                          "pos": list(g.pos), "quat": list(g.quat), "rgba": list(g.rgba),
                          "material": g.material, "density": g.density, "friction": list(g.friction),
                          "condim": OBJECT_CONDIM})
            k += 1
        parts.append({"name": p.name, "affordances": list(p.affordances), "geoms": geoms})
    return ObjectInstance(instance_id, model.category, model.seed, np.asarray(pos, np.float64),
                          np.asarray(quat, np.float64), parts)


# --------------------------------------------------------------------------- loading
def save_scene(spec: SceneSpec, path: str | Path) -> None:
    Path(path).write_text(json.dumps(spec.to_json(), indent=1))


def load_scene(path: str | Path) -> SceneSpec:
    """Read a scene JSON written by :mod:`sim.make_dataset`. A file that cannot be read is
    a :class:`jaxtog.data.io.DatasetError` naming it, a wrong value a :class:`SceneError`
    (one too) naming the file and the field."""
    return scene_from_json(read_json(path, "scene JSON"), str(path))


def scene_from_json(d: Any, where: str = "scene") -> SceneSpec:
    """A :class:`SceneSpec` from parsed scene JSON, once :func:`sim.scene_checks.check_scene_json`
    found every value usable (else :class:`SceneError` naming ``where`` and the field)."""
    try:
        check_scene_json(d, FORMAT)
    except BadValue as e:
        raise SceneError(f"{where}: {e}") from None
    objects = [ObjectInstance(o["instance_id"], o["category"], o["seed"], np.asarray(o["pos"], np.float64),
                              np.asarray(o["quat"], np.float64), o["parts"]) for o in d["objects"]]
    cams = {name: CameraSpec(name, float(c["fovy"]), c["width"], c["height"], np.asarray(c["pos"], np.float64),
                             np.asarray(c["xmat"], np.float64))
            for name, c in d.get("cameras", {}).items()}
    table = d.get("table", {})
    return SceneSpec(objects=objects, cameras=cams, lights=d.get("lights", []),
                     headlight=d.get("headlight", {}),
                     texture_seed=int(d.get("appearance", {}).get("texture_seed", 0)),
                     scene_index=int(d.get("scene_index", 0)), seed=int(d.get("seed", 0)),
                     view=d.get("view"), timestep=float(d.get("physics", {}).get("timestep", 0.002)),
                     table_half=tuple(float(v) for v in table.get("size", TABLE_HALF)))


def object_primitives(spec: SceneSpec) -> list[dict]:
    """Every object's geoms in the world frame.

    Returns one dict per object: ``instance_id``, ``category``, ``class_id``, ``pos``,
    ``quat`` and ``geoms``: a list of ``{name, part, affordances, type, size, pos [3],
    quat [4], xmat [3, 3]}`` (world frame, MuJoCo size conventions).
    """
    from sim.objects.primitives import mat_to_quat
    out = []
    for o in spec.objects:
        ga = o.world_geoms()
        flat = [(p, g) for p in o.parts for g in p["geoms"]]
        geoms = [{"name": g["name"], "part": p["name"], "affordances": list(p["affordances"]),
                  "type": g["type"], "size": list(g["size"]), "pos": ga.pos[i].copy(),
                  "quat": mat_to_quat(ga.rot[i]), "xmat": ga.rot[i].copy()}
                 for i, (p, g) in enumerate(flat)]
        out.append({"instance_id": o.instance_id, "category": o.category, "class_id": o.class_id,
                    "pos": o.pos.copy(), "quat": o.quat.copy(), "geoms": geoms})
    return out


# --------------------------------------------------------------------------- MJCF
_FMT9 = "{:.9g}".format


def _f(v) -> str:
    """Space-separated ``%.9g`` numbers of a scalar, list or array (MJCF attribute)."""
    if isinstance(v, np.ndarray):
        v = v.astype(np.float64).ravel().tolist()
    elif not isinstance(v, (list, tuple)):
        v = np.ravel(v).astype(np.float64).tolist()
    try:
        return " ".join(map(_FMT9, map(float, v)))
    except TypeError:                   # nested lists
        return _f(np.asarray(v, np.float64))


def scene_mjcf(spec: SceneSpec, *, extra_worldbody: str = "", extra_actuator: str = "",
               extra_contact: str = "", extra_asset: str = "", cameras: bool = True,
               render_assets: bool = True) -> str:
    """MJCF of the scene: table, lights, cameras, one free body per object.

    Bodies are named ``obj<instance_id>`` with a free joint of the same name; geoms
    ``obj<id>/<part>/<k>``. The ``extra_*`` strings are pasted inside ``<worldbody>``,
    ``<actuator>``, ``<contact>`` and ``<asset>`` (e.g. a gripper for grasp trials).
    ``render_assets`` adds the texture/material bank :mod:`sim.render` fills in.
    """
    w = max([c.width for c in spec.cameras.values()] + [640])
    h = max([c.height for c in spec.cameras.values()] + [480])
    hl = spec.headlight or {}
    lines = [f'<mujoco model="jaxtog_scene_{spec.scene_index}">',
             '  <compiler angle="radian" autolimits="true"/>',
             f'  <option timestep="{spec.timestep:.9g}"/>',
             '  <statistic extent="1" center="0 0 0.1"/>',
             '  <visual>',
             f'    <global offwidth="{w}" offheight="{h}"/>',
             '    <quality shadowsize="2048" offsamples="4"/>',
             '    <map znear="0.02" zfar="10"/>',
             f'    <headlight ambient="{_f(hl.get("ambient", [0.25] * 3))}" '
             f'diffuse="{_f(hl.get("diffuse", [0.3] * 3))}" specular="0.05 0.05 0.05"/>',
             '  </visual>']
    asset = []
    if render_assets:
        for name in MATERIALS:
            if name in TEXTURE_SIZES:
                n = TEXTURE_SIZES[name]
                asset.append(f'    <texture name="tex_{name}" type="2d" builtin="flat" rgb1="1 1 1" '
                             f'width="{n}" height="{n}"/>')
        for name in MATERIALS:
            spec_ = ' specular="0.6" shininess="0.6" reflectance="0.05"' if name == "metal" else ' specular="0.2" shininess="0.3"'
            if name in TEXTURE_SIZES:
                r = TEXREPEAT[name]
                asset.append(f'    <material name="{name}" texture="tex_{name}" texrepeat="{r} {r}" '
                             f'texuniform="true"{spec_}/>')
            else:
                asset.append(f'    <material name="{name}"{spec_}/>')
    if extra_asset:
        asset.append(extra_asset)
    if asset:
        lines += ["  <asset>", *asset, "  </asset>"]
    lines.append("  <worldbody>")
    for i, li in enumerate(spec.lights):
        lines.append(f'    <light name="light{i}" pos="{_f(li["pos"])}" dir="{_f(li["dir"])}" '
                     f'diffuse="{_f(li["diffuse"])}" specular="{_f(li.get("specular", [0.2] * 3))}" '
                     f'castshadow="{"true" if li.get("castshadow") else "false"}" '
                     f'directional="{"true" if li.get("directional") else "false"}"/>')
    tx, ty, tz = spec.table_half
    mat = ' material="table"' if render_assets else ""
    lines.append(f'    <geom name="table" type="box" size="{_f(spec.table_half)}" pos="0 0 {-tz:.9g}" '
                 f'rgba="1 1 1 1"{mat} friction="{_f(TABLE_FRICTION)}" condim="{TABLE_CONDIM}"/>')
    if render_assets:
        lines.append('    <geom name="floor" type="box" size="4 4 0.01" pos="0 0 -0.76" rgba="1 1 1 1" '
                     'material="floor" contype="0" conaffinity="0"/>')
    if cameras:
        for name, c in spec.cameras.items():
            xy = np.concatenate([c.xmat[:, 0], c.xmat[:, 1]])
            lines.append(f'    <camera name="{name}" pos="{_f(c.pos)}" xyaxes="{_f(xy)}" fovy="{c.fovy:.9g}"/>')
    for o in spec.objects:
        lines.append(f'    <body name="obj{o.instance_id}" pos="{_f(o.pos)}" quat="{_f(o.quat)}">')
        lines.append(f'      <freejoint name="obj{o.instance_id}"/>')
        for p in o.parts:
            for g in p["geoms"]:
                m = f' material="{g["material"]}"' if render_assets else ""
                lines.append(f'      <geom name="{g["name"]}" type="{g["type"]}" size="{_f(g["size"])}" '
                             f'pos="{_f(g["pos"])}" quat="{_f(g["quat"])}" rgba="{_f(g["rgba"])}"{m} '
                             f'density="{g["density"]:.9g}" friction="{_f(g["friction"])}" '
                             f'condim="{int(g.get("condim", OBJECT_CONDIM))}"/>')
        lines.append("    </body>")
    if extra_worldbody:
        lines.append(extra_worldbody)
    lines.append("  </worldbody>")
    if extra_contact:
        lines += ["  <contact>", extra_contact, "  </contact>"]
    if extra_actuator:
        lines += ["  <actuator>", extra_actuator, "  </actuator>"]
    lines.append("</mujoco>")
    return "\n".join(lines)


# --------------------------------------------------------------------------- sampling
@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Knobs of scene sampling (defaults: OCID-like tabletop clutter)."""

    width: int = 640
    height: int = 480
    min_objects: int = 1
    max_objects: int = 8
    views: tuple[str, ...] = ("top", "oblique")
    settle_steps: int = 600
    grid: float = 0.005           # placement occupancy grid (m)
    region: float = 0.28          # half-size of the placement square (m)


@functools.lru_cache(maxsize=1024)
def _object_model(category: str, seed: int) -> ObjectModel:
    """:func:`make_object`, cached: scenes draw instances from a small seeded pool."""
    return make_object(category, seed)


@functools.lru_cache(maxsize=1024)
def _model_geoms(model: ObjectModel) -> GeomArray:
    return model.geom_array()


def random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def spawn_orientation(rng: np.random.Generator, name: str) -> np.ndarray:
    """A drop orientation: a resting pose of the category, random yaw, small tilt."""
    cat = get_category(name)
    if cat.random_rotation:
        return random_quat(rng)
    weights = np.array([w for _, w in cat.rest])
    base = np.asarray(cat.rest[int(rng.choice(len(weights), p=weights / weights.sum()))][0])
    tilt = axis_angle_quat([rng.normal(), rng.normal(), 0.0], float(rng.uniform(0, 0.08)))
    q = quat_mul(axis_angle_quat([0, 0, 1], float(rng.uniform(-np.pi, np.pi))), quat_mul(tilt, base))
    return q / np.linalg.norm(q)


def footprint(ga: GeomArray, lo_xy, shape, cell: float) -> np.ndarray:
    """``[ny, nx]`` bool: grid cells (origin ``lo_xy``, size ``cell``) under the geoms."""
    ny, nx = shape
    xs = lo_xy[0] + (np.arange(nx) + 0.5) * cell
    ys = lo_xy[1] + (np.arange(ny) + 0.5) * cell
    gx, gy = np.meshgrid(xs, ys)
    zlo, _ = column_extent(ga, np.stack([gx.ravel(), gy.ravel()], -1))
    return np.any(np.isfinite(zlo), axis=1).reshape(ny, nx)


def place_objects(rng: np.random.Generator, models: Sequence[ObjectModel], cfg: SceneConfig,
                  tries: int = 40) -> list[ObjectInstance]:
    """Drop poses for ``models`` without initial overlap (objects that do not fit are left out).

    Each footprint is rasterised on a grid; a pose is accepted when its (one-cell
    dilated) footprint hits no earlier one. Objects start 3-20 mm above the table.
    """
    n = int(round(2 * cfg.region / cfg.grid))
    occupied = np.zeros((n, n), bool)
    placed: list[ObjectInstance] = []
    spread = min(cfg.region, 0.08 + 0.035 * len(models))
    for model in models:
        q = spawn_orientation(rng, model.category)
        body = _model_geoms(model)
        ga = body.transformed(np.zeros(3), q)
        lo, hi = aabb(ga)
        cells = np.ceil((hi[:2] - lo[:2]) / cfg.grid).astype(int) + 2
        fp = footprint(ga, lo[:2] - cfg.grid, (cells[1], cells[0]), cfg.grid)
        fp = _dilate(fp)
        for _ in range(tries):
            cx, cy = rng.uniform(-spread, spread, 2)
            ix = int(np.floor((cx + lo[0] - cfg.grid + cfg.region) / cfg.grid))
            iy = int(np.floor((cy + lo[1] - cfg.grid + cfg.region) / cfg.grid))
            if ix < 0 or iy < 0 or ix + fp.shape[1] > n or iy + fp.shape[0] > n:
                continue
            win = occupied[iy:iy + fp.shape[0], ix:ix + fp.shape[1]]
            if np.any(win & fp):
                continue
            win |= fp
            z = -lo[2] + rng.uniform(0.003, 0.02)
            obj = object_instance(model, len(placed) + 1, (cx, cy, z), q)
            obj.__dict__["_body_geoms"] = (obj.parts, body)
            placed.append(obj)
            break
    return placed


def _dilate(m: np.ndarray) -> np.ndarray:
    out = m.copy()
    out[1:] |= m[:-1]
    out[:-1] |= m[1:]
    out[:, 1:] |= out[:, :-1].copy()
    out[:, :-1] |= out[:, 1:].copy()
    return out


def sample_camera(rng: np.random.Generator, view: str, target, cfg: SceneConfig) -> CameraSpec:
    """OCID-like cameras: "top" 0-20 deg from vertical, "oblique" 35-50 deg; 0.65-0.95 m."""
    if view == "top":
        polar, dist = rng.uniform(0.0, 20.0), rng.uniform(0.65, 0.85)
    elif view == "oblique":
        polar, dist = rng.uniform(35.0, 50.0), rng.uniform(0.7, 0.9)
    else:
        raise ValueError(f"unknown view {view!r}; use 'top' or 'oblique'")
    phi, az = math.radians(polar), rng.uniform(-math.pi, math.pi)
    back = np.array([math.sin(phi) * math.cos(az), math.sin(phi) * math.sin(az), math.cos(phi)])
    up = np.array([-math.cos(phi) * math.cos(az), -math.cos(phi) * math.sin(az), math.sin(phi)])
    right = np.cross(up, back)
    pos = np.asarray(target, np.float64) + dist * back
    return CameraSpec(view, float(rng.uniform(43.0, 47.0)), cfg.width, cfg.height, pos,
                      np.stack([right, up, back], axis=1))


def sample_lights(rng: np.random.Generator) -> tuple[list[dict], dict]:
    lights = []
    polar, az = rng.uniform(0.0, 0.8), rng.uniform(-math.pi, math.pi)
    d = -np.array([math.sin(polar) * math.cos(az), math.sin(polar) * math.sin(az), math.cos(polar)])
    v = rng.uniform(0.35, 0.6)
    warm = rng.uniform(-0.08, 0.08)
    lights.append({"pos": _l(-2 * d), "dir": _l(d), "diffuse": [v * (1 + warm), v, v * (1 - warm)],
                   "specular": [0.3] * 3, "castshadow": True, "directional": True})
    if rng.random() < 0.6:
        # Directional too: a spot light's cone edge would draw a line across the table.
        fill = rng.uniform(0.05, 0.2)
        p = np.array([*rng.uniform(-1, 1, 2), rng.uniform(1.0, 2.0)])
        lights.append({"pos": _l(p), "dir": _l(-p / np.linalg.norm(p)), "diffuse": [fill] * 3,
                       "specular": [0.1] * 3, "castshadow": False, "directional": True})
    head = {"ambient": [float(rng.uniform(0.12, 0.28))] * 3, "diffuse": [float(rng.uniform(0.05, 0.2))] * 3}
    return lights, head


# --------------------------------------------------------------------------- physics
def settle(spec: SceneSpec, max_steps: int = 600, check_every: int = 25, min_steps: int = 100,
           vel_tol: float = 0.03) -> tuple[SceneSpec, int]:
    """Step CPU MuJoCo until every object is (nearly) still; poses written back.

    Stops after ``max_steps`` or once all joint speeds are below ``vel_tol`` (m/s or
    rad/s) at a check. Returns ``(settled spec, steps taken)``.
    """
    import mujoco
    model = mujoco.MjModel.from_xml_string(scene_mjcf(spec, cameras=False, render_assets=False))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    steps = 0
    while steps < max_steps:
        mujoco.mj_step(model, data, nstep=check_every)
        steps += check_every
        if steps >= min_steps and (model.nv == 0 or np.max(np.abs(data.qvel)) < vel_tol):
            break
    objects = []
    for o in spec.objects:
        b = model.body(f"obj{o.instance_id}").id
        objects.append(o.moved(data.xpos[b].copy(), data.xquat[b].copy()))
    return dataclasses.replace(spec, objects=objects), steps


def on_table(o: ObjectInstance, table_half=TABLE_HALF, region: float = 0.45) -> bool:
    """The settled object rests on the table top, inside the camera-covered region."""
    lo, hi = aabb(o.world_geoms())
    return lo[2] > -0.01 and hi[2] < 0.3 and np.all(np.abs(o.pos[:2]) < min(region, table_half[0]))


def renumber(objects: Sequence[ObjectInstance]) -> list[ObjectInstance]:
    """Instance ids 1..N in order (geom names follow)."""
    out = []
    for i, o in enumerate(objects, start=1):
        parts = [{**p, "geoms": [{**g, "name": f"obj{i}/{p['name']}/{g['name'].rsplit('/', 1)[-1]}"}
                                 for g in p["geoms"]]} for p in o.parts]
        out.append(dataclasses.replace(o, instance_id=i, parts=parts))
    return out


def build_scene(rng: np.random.Generator, categories: Sequence[str], cfg: SceneConfig,
                instance_seeds=None, scene_index: int = 0, seed: int = 0,
                n_objects: int | None = None) -> tuple[SceneSpec, dict]:
    """Sample, drop and settle one scene; cameras aimed at the settled objects.

    ``instance_seeds(category, rng) -> int`` picks an instance (default: a fresh seed).
    Objects that leave the table are removed and the rest re-settled. Returns
    ``(spec, stats)``; the spec may hold no object if none stayed (callers retry).
    """
    n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1)) if n_objects is None else n_objects
    cats = [str(c) for c in rng.choice(list(categories), size=n)]
    pick = instance_seeds or (lambda c, r: int(r.integers(0, 2 ** 31 - 1)))
    models = [_object_model(c, pick(c, rng)) for c in cats]
    objects = place_objects(rng, models, cfg)
    lights, head = sample_lights(rng)
    # 256 appearance banks (table and object textures): enough variety, and each worker
    # keeps the ones it has made (sim.render.make_textures is cached).
    spec = SceneSpec(objects=objects, cameras={}, lights=lights, headlight=head,
                     texture_seed=int(rng.integers(0, TEXTURE_BANKS)), scene_index=scene_index, seed=seed)
    total = 0
    for attempt in range(3):
        if not spec.objects:
            break
        spec, steps = settle(spec, max_steps=cfg.settle_steps if attempt == 0 else cfg.settle_steps // 2)
        total += steps
        keep = [o for o in spec.objects if on_table(o, spec.table_half)]
        if len(keep) == len(spec.objects):
            break
        spec = dataclasses.replace(spec, objects=renumber(keep))
    if spec.objects:
        centre = np.mean([o.pos for o in spec.objects], axis=0)
        centre[2] = 0.0
    else:
        centre = np.zeros(3)
    cams = {v: sample_camera(rng, v, centre + np.array([*rng.normal(0, 0.02, 2), 0.0]), cfg)
            for v in cfg.views}
    spec = dataclasses.replace(spec, cameras=cams)
    return spec, {"settle_steps": total, "requested": n, "placed": len(objects), "kept": len(spec.objects)}
