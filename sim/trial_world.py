"""The padded template world of the grasp trials: object slots x geom slots + gripper.

MJX's ``vmap`` needs one model structure for the whole batch, so every trial's world has
the same bodies, joints and geoms:

* a table plane (its height per scene),
* ``max_objects`` free bodies ("object slots"); each holds ``boxes`` box geoms,
  ``capsules`` capsule geoms and ``spheres`` sphere geoms ("geom slots"), filled in the
  order the object lists its primitives. Unused geom slots are 0.1 mm, weigh 1e-6 kg and
  sit at the centre of the object's first real geom, so they never touch anything the
  real geom does not touch first. Unused object slots hold a 2 cm cube parked 10 m away
  on the (infinite) table plane.
* the gripper of :mod:`sim.gripper`.

Each distinct world (scene + which objects fill the slots) is written as MJCF and
compiled by MuJoCo itself ("a variant"), so masses, inertias and MuJoCo's derived
constants (``body_invweight0`` ...) are exactly what CPU MuJoCo uses for the same file.
The trial runner batches :data:`BATCHED_FIELDS` of the variants over the vmap axis;
:func:`stack_variants` checks that no other physics field differs between variants.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Sequence

import mujoco
import numpy as np

from sim import gripper as gr

GEOM_TYPES = ("box", "capsule", "sphere")
UNUSED_SIZE = 1e-4
UNUSED_MASS = 1e-6
PARK_XY = (10.0, 10.0)       # where unused object slots wait
# Each object body's frame sits at this fixed, odd offset from the object's own frame, so
# its centre of mass and its geoms never coincide with the body frame. MuJoCo's compiler
# would otherwise mark some bodies "simple" / "sameframe" and change the mass matrix's
# sparsity (M_colind, ...), which MJX treats as static structure.
FRAME_OFFSET = (1.234567e-3, -0.7654321e-3, 0.4321098e-3)

# Model fields that may differ between variants (batched over the trial axis).
BATCHED_FIELDS = (
    "qpos0", "body_pos", "body_quat", "body_ipos", "body_iquat", "body_mass",
    "body_subtreemass", "body_inertia", "body_invweight0", "dof_invweight0",
    "geom_size", "geom_rbound", "geom_aabb", "geom_pos", "geom_quat", "geom_friction",
    "dof_M0", "qpos_spring",
)
# Fields of mjx.Model that may differ but that MJX's JAX physics never reads (checked in
# mujoco-mjx 3.17 sources): colours, light data for rendering, and the compiler's "same
# frame" flags (speed hints of the C engine). Fields mjx.Model lacks are never batched.
_NOT_MJX_PHYSICS = {"geom_rgba", "geom_matid", "body_sameframe", "geom_sameframe",
                    "light_poscom0", "light_pos0", "light_dir0"}


def _mjx_field_names() -> frozenset[str]:
    from sim.mjx_quiet import mjx
    return frozenset(f.name for f in dataclasses.fields(mjx.Model))


@dataclasses.dataclass(frozen=True)
class Primitive:
    """One collision primitive of an object, in the object's body frame.

    ``size`` holds MuJoCo's size parameters (box: half extents; capsule: radius,
    half length; sphere: radius). ``mass`` wins over ``density`` (kg/m^3) when given.
    """

    type: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    part: str = ""
    affordances: tuple[str, ...] = ()
    mass: float | None = None
    density: float | None = None
    friction: tuple[float, float, float] | None = None
    rgba: tuple[float, float, float, float] = (0.8, 0.5, 0.3, 1.0)


@dataclasses.dataclass(frozen=True)
class TrialObject:
    """An object in its settled world pose (body frame origin ``pos``, ``quat`` wxyz)."""

    name: str
    category: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    geoms: tuple[Primitive, ...]


@dataclasses.dataclass(frozen=True)
class SlotLayout:
    """The template's fixed structure. ``max_objects = 1``: the target alone on the table."""

    max_objects: int = 1
    boxes: int = 4
    capsules: int = 2
    spheres: int = 2

    def count(self, geom_type: str) -> int:
        return {"box": self.boxes, "capsule": self.capsules, "sphere": self.spheres}[geom_type]


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Solver options of the trial model (the levers for speed)."""

    timestep: float = 0.008
    integrator: str = "implicitfast"
    solver: str = "Newton"
    iterations: int = 6
    ls_iterations: int = 6
    cone: str = "pyramidal"
    max_contact_points: int = 16     # MJX only: the deepest contacts kept per condim group
    # MJX's pair culling ranks pairs by bounding-sphere distance, which drops the wall a pad
    # touches in favour of near-but-apart long boxes (cups, bowls): off (-1) by default.
    max_geom_pairs: int = -1
    table_friction: float = 0.6
    object_friction: float = 0.8


@dataclasses.dataclass(frozen=True)
class Variant:
    """One compiled world: its MJCF, the MuJoCo model and what each geom slot holds.

    ``slot_parts[k][g]`` is ``(part, affordances)`` of object slot k's geom slot g, or
    None for unused slots; ``objects[k]`` is the object in slot k or None.
    """

    xml: str
    model: mujoco.MjModel
    objects: tuple[TrialObject | None, ...]
    slot_parts: tuple[tuple[tuple[str, tuple[str, ...]] | None, ...], ...]
    table_z: float


def _f(*values: float) -> str:
    return " ".join(f"{float(v):.7g}" for v in values)


def _slot_order(layout: SlotLayout) -> list[str]:
    return ["box"] * layout.boxes + ["capsule"] * layout.capsules + ["sphere"] * layout.spheres


def assign_slots(obj: TrialObject, layout: SlotLayout) -> list[Primitive | None]:
    """The object's primitives in geom-slot order (None = unused); raises if they overflow."""
    by_type = {t: [g for g in obj.geoms if g.type == t] for t in GEOM_TYPES}
    unknown = [g.type for g in obj.geoms if g.type not in GEOM_TYPES]
    if unknown:
        raise ValueError(f"object {obj.name!r}: geom types {sorted(set(unknown))} are not "
                         f"MJX trial primitives {GEOM_TYPES}")
    for t in GEOM_TYPES:
        if len(by_type[t]) > layout.count(t):
            raise ValueError(f"object {obj.name!r} ({obj.category}) has {len(by_type[t])} {t} geoms, "
                             f"the slot layout holds {layout.count(t)}; raise SlotLayout.{t}"
                             f"{'es' if t == 'box' else 's'}")
    out: list[Primitive | None] = []
    for t in GEOM_TYPES:
        out += by_type[t] + [None] * (layout.count(t) - len(by_type[t]))
    return out


def _geom_xml(name: str, gtype: str, prim: Primitive | None, anchor: Sequence[float],
              phys: PhysicsConfig) -> str:
    ct, ca = gr.OBJECT_BITS
    if prim is None:
        size = {"box": (UNUSED_SIZE,) * 3, "capsule": (UNUSED_SIZE, UNUSED_SIZE),
                "sphere": (UNUSED_SIZE,)}[gtype]
        return (f'<geom name="{name}" type="{gtype}" size="{_f(*size)}" pos="{_f(*anchor)}" '
                f'mass="{UNUSED_MASS}" contype="{ct}" conaffinity="{ca}" rgba="0 0 0 0"/>')
    mass = f'mass="{prim.mass:.7g}"' if prim.mass is not None else \
        f'density="{(prim.density if prim.density is not None else 500.0):.7g}"'
    fr = prim.friction if prim.friction is not None else (phys.object_friction, 0.005, 0.0001)
    return (f'<geom name="{name}" type="{gtype}" size="{_f(*prim.size)}" pos="{_f(*prim.pos)}" '
            f'quat="{_f(*prim.quat)}" {mass} friction="{_f(*fr)}" condim="3" '
            f'contype="{ct}" conaffinity="{ca}" rgba="{_f(*prim.rgba)}"/>')


def _parked_object(k: int) -> TrialObject:
    cube = Primitive("box", (0.01, 0.01, 0.01), mass=0.05, rgba=(0.5, 0.5, 0.5, 1.0))
    return TrialObject(f"parked{k}", "parked", (PARK_XY[0] + 0.5 * k, PARK_XY[1], 0.01),
                       (1.0, 0.0, 0.0, 0.0), (cube,))


def _object_body_xml(k: int, obj: TrialObject, layout: SlotLayout, table_z: float,
                     phys: PhysicsConfig) -> str:
    slots = [None if p is None else dataclasses.replace(p, pos=tuple(np.asarray(p.pos) - FRAME_OFFSET))
             for p in assign_slots(obj, layout)]
    first = next(g for g in slots if g is not None)
    pos = obj.pos
    if obj.category == "parked":
        pos = (pos[0], pos[1], table_z + 0.01)
    pos = tuple(np.asarray(pos) + quat_to_mat(obj.quat) @ np.asarray(FRAME_OFFSET))
    geoms = []
    counters = {t: 0 for t in GEOM_TYPES}
    for gtype, prim in zip(_slot_order(layout), slots):
        name = f"obj{k}_{gtype[0]}{counters[gtype]}"
        counters[gtype] += 1
        geoms.append(_geom_xml(name, gtype, prim, first.pos, phys))
    body = "\n      ".join(geoms)
    return (f'<body name="obj{k}" pos="{_f(*pos)}" quat="{_f(*obj.quat)}">\n'
            f'      <freejoint name="obj{k}"/>\n      {body}\n    </body>')


def world_xml(objects: Sequence[TrialObject], table_z: float, layout: SlotLayout,
              gripper: gr.GripperConfig, phys: PhysicsConfig) -> str:
    """MJCF of one variant: ``objects`` fill the first object slots (the target first)."""
    if not objects:
        raise ValueError("a trial world needs at least the target object")
    if len(objects) > layout.max_objects:
        raise ValueError(f"{len(objects)} objects for {layout.max_objects} object slots "
                         "(SlotLayout.max_objects)")
    filled = list(objects) + [_parked_object(k) for k in range(len(objects), layout.max_objects)]
    bodies = "\n    ".join(_object_body_xml(k, o, layout, table_z, phys) for k, o in enumerate(filled))
    tct, tca = gr.TABLE_BITS
    return f"""<mujoco model="jaxtog_grasp_trial">
  <compiler angle="radian" inertiafromgeom="true" autolimits="true"/>
  <option timestep="{phys.timestep:.6g}" integrator="{phys.integrator}" solver="{phys.solver}"
          iterations="{phys.iterations}" ls_iterations="{phys.ls_iterations}" cone="{phys.cone}"
          jacobian="dense"/>
  <custom>
    <numeric name="max_contact_points" data="{phys.max_contact_points}"/>
    <numeric name="max_geom_pairs" data="{phys.max_geom_pairs}"/>
  </custom>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="2048"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".82 .80 .76" rgb2=".74 .72 .68" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0 0 {table_z + 2.0:.6g}" dir="0 0 -1" directional="true" diffuse=".8 .8 .8"/>
    <geom name="table" type="plane" pos="0 0 {table_z:.7g}" size="1 1 0.01" material="table"
          contype="{tct}" conaffinity="{tca}" condim="3" friction="{phys.table_friction:.6g} 0.005 0.0001"/>
    {bodies}
    {gr.gripper_worldbody(gripper)}
  </worldbody>
  <equality>
    {gr.gripper_equality()}
  </equality>
  <actuator>
    {gr.gripper_actuators(gripper)}
  </actuator>
</mujoco>
"""


def compile_variant(objects: Sequence[TrialObject], table_z: float, layout: SlotLayout,
                    gripper: gr.GripperConfig, phys: PhysicsConfig) -> Variant:
    """Write and compile one variant; errors name the object that broke the compile."""
    xml = world_xml(objects, table_z, layout, gripper, phys)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        names = ", ".join(o.name for o in objects)
        raise ValueError(f"MuJoCo could not compile the trial world of [{names}]: {e}") from None
    slot_parts = []
    for k in range(layout.max_objects):
        if k < len(objects):
            slots = assign_slots(objects[k], layout)
            slot_parts.append(tuple(None if p is None else (p.part, tuple(p.affordances)) for p in slots))
        else:
            slot_parts.append((None,) * len(_slot_order(layout)))
    padded = tuple(objects) + (None,) * (layout.max_objects - len(objects))
    return Variant(xml, model, padded, tuple(slot_parts), float(table_z))


@dataclasses.dataclass(frozen=True)
class WorldIndex:
    """Static ids of the template (the same in every variant)."""

    ngeom: int
    nq: int
    nv: int
    table_geom: int
    pad_geoms: tuple[int, int]
    object_qpos: tuple[int, ...]       # qpos address of each object slot's free joint
    object_dof: tuple[int, ...]
    object_body: tuple[int, ...]
    geom_object: np.ndarray            # [ngeom] object slot of each geom, -1 if none
    geom_slot: np.ndarray              # [ngeom] geom slot within its object, -1 if none
    gripper_qpos: tuple[int, ...]      # qpos addresses of JOINTS
    gripper_dof: tuple[int, ...]


def world_index(model: mujoco.MjModel, layout: SlotLayout) -> WorldIndex:
    """Ids of the bodies, joints and geoms the controller and the outcome need."""
    def jid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def gid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    obj_j = [jid(f"obj{k}") for k in range(layout.max_objects)]
    geom_object = np.full(model.ngeom, -1, np.int32)
    geom_slot = np.full(model.ngeom, -1, np.int32)
    per_type = {t: 0 for t in GEOM_TYPES}
    order = _slot_order(layout)
    for k in range(layout.max_objects):
        per_type = {t: 0 for t in GEOM_TYPES}
        for s, t in enumerate(order):
            g = gid(f"obj{k}_{t[0]}{per_type[t]}")
            per_type[t] += 1
            geom_object[g], geom_slot[g] = k, s
    grip_j = [jid(n) for n in gr.JOINTS]
    return WorldIndex(
        ngeom=model.ngeom, nq=model.nq, nv=model.nv, table_geom=gid("table"),
        pad_geoms=(gid("pad_l"), gid("pad_r")),
        object_qpos=tuple(int(model.jnt_qposadr[j]) for j in obj_j),
        object_dof=tuple(int(model.jnt_dofadr[j]) for j in obj_j),
        object_body=tuple(int(model.jnt_bodyid[j]) for j in obj_j),
        geom_object=geom_object, geom_slot=geom_slot,
        gripper_qpos=tuple(int(model.jnt_qposadr[j]) for j in grip_j),
        gripper_dof=tuple(int(model.jnt_dofadr[j]) for j in grip_j))


@functools.lru_cache(maxsize=None)
def _physics_field_names() -> tuple[str, ...]:
    """Names of the MuJoCo model attributes that MJX's physics reads (computed once: the
    same for every model of this mujoco version; which are numeric arrays is checked per model)."""
    mjx_names = _mjx_field_names()
    return tuple(n for n in dir(mujoco.MjModel)
                 if not n.startswith("_") and n not in _NOT_MJX_PHYSICS and n in mjx_names)


def _physics_fields(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Numeric model arrays that MJX's physics reads."""
    out = {}
    for name in _physics_field_names():
        try:
            v = getattr(model, name)
        except Exception:  # noqa: BLE001 -- some attributes are not readable arrays
            continue
        if isinstance(v, np.ndarray) and v.dtype.kind in "fiub":
            out[name] = v
    return out


def stack_variants(variants: Sequence[Variant]) -> dict[str, np.ndarray]:
    """``{field: [V, ...]}`` of :data:`BATCHED_FIELDS`; raises if another field differs.

    The check guards the batching itself: a physics field that differs between
    variants but is not batched would silently take the template's value in MJX.
    """
    if not variants:
        raise ValueError("no variants to stack")
    ref = _physics_fields(variants[0].model)
    names = [n for n in ref if n not in BATCHED_FIELDS]
    # Each variant's unbatched fields of one dtype as one row, compared with the first
    # variant's in one call: a check per field and variant was most of a large benchmark's
    # build time (1,700 variants x 240 fields). Elementwise ==, as before: NaN differs.
    groups = {}
    for n in names:
        groups.setdefault(ref[n].dtype, []).append(n)
    ref_rows = {dt: _row(ref, group) for dt, group in groups.items()}
    for v in variants[1:]:
        for dt, group in groups.items():
            vals = {n: getattr(v.model, n, None) for n in group}
            bad = next((n for n in group if not isinstance(vals[n], np.ndarray)
                        or vals[n].shape != ref[n].shape or vals[n].dtype != dt), None)
            if bad is None and not np.array_equal(_row(vals, group), ref_rows[dt]):
                bad = next(n for n in group if not np.array_equal(vals[n], ref[n]))
            if bad is not None:
                raise ValueError(f"model field {bad!r} differs between trial variants but is not "
                                 "batched; add it to sim.trial_world.BATCHED_FIELDS")
    real = float_dtype()
    return {f: np.stack([np.asarray(getattr(v.model, f)) for v in variants]).astype(
        real if getattr(variants[0].model, f).dtype.kind == "f" else getattr(variants[0].model, f).dtype)
        for f in BATCHED_FIELDS}


def _row(fields: dict[str, np.ndarray], names: list[str]) -> np.ndarray:
    return np.concatenate([fields[n].reshape(-1) for n in names])


# MJX reads ``geom_rbound`` of primitive geoms only to cull candidate pairs (the
# ``max_geom_pairs`` pairs per collision function whose bounding spheres come closest are
# kept; mujoco-mjx 3.17 collision_driver). Unused geom slots and parked objects get this
# radius in the batched fields, so the cull drops their pairs first and the pairs it keeps
# are the real geoms'. CPU MuJoCo compiles the variant's own file and never sees it.
CULL_LAST_RBOUND = -1.0e3


def culling_rbound(variant: Variant, index: "WorldIndex") -> np.ndarray:
    """``[ngeom]`` the variant's ``geom_rbound`` with :data:`CULL_LAST_RBOUND` on every geom
    of an unused geom slot or a parked object slot."""
    rbound = np.asarray(variant.model.geom_rbound, np.float64).copy()
    for g in np.nonzero(index.geom_object >= 0)[0]:
        k, s = int(index.geom_object[g]), int(index.geom_slot[g])
        if variant.objects[k] is None or variant.slot_parts[k][s] is None:
            rbound[g] = CULL_LAST_RBOUND
    return rbound


def float_dtype() -> type:
    """The real dtype of batched trial arrays: JAX's (float64 under ``JAX_ENABLE_X64=1``,
    which MJX then runs in -- the way to tell float32 effects from MJX's own physics)."""
    import jax
    return np.float64 if jax.config.jax_enable_x64 else np.float32


def quat_to_mat(q: Any) -> np.ndarray:
    """wxyz quaternion -> 3x3 rotation matrix (numpy)."""
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64) / np.linalg.norm(q))
    return m.reshape(3, 3)


def object_z_range(obj: TrialObject) -> tuple[float, float]:
    """Lowest and highest world z of an object's primitives (exact, no bounding spheres)."""
    r_body = quat_to_mat(obj.quat)
    low, top = math.inf, -math.inf
    for g in obj.geoms:
        r = r_body @ quat_to_mat(g.quat)
        c = np.asarray(obj.pos) + r_body @ np.asarray(g.pos)
        if g.type == "box":
            ext = np.abs(r[2]) @ np.asarray(g.size[:3])
        elif g.type == "capsule":
            ext = abs(r[2, 2]) * g.size[1] + g.size[0]
        else:
            ext = g.size[0]
        low, top = min(low, float(c[2] - ext)), max(top, float(c[2] + ext))
    return low, top


def object_top_z(obj: TrialObject) -> float:
    """Highest point of an object's primitives in world z."""
    return object_z_range(obj)[1]
