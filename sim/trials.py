"""Batched grasp trials in MJX: the environment, the scripted trial and the runner.

mujoco_playground style: :class:`GraspTrialEnv` has ``reset(rng, trial) -> State`` and
``step(state, action) -> State`` for ONE world; ``vmap`` is applied outside, in
:class:`TrialRunner`, which ``jit``s a whole batch of trials, sharded over all local
devices along the batch axis.

A trial (times are :class:`TrialConfig` fields; defaults: timestep 8 ms, 162 steps):

    0.00-0.30 s approach: from the pre-grasp pose straight down (along the table normal)
    0.30-0.55 s close: the fingers squeeze with their force limit
    0.55-0.90 s lift by ``lift`` (0.20 m)
    0.90-1.30 s shake: one circle of ``shake_amplitude`` (1 cm) in the table plane
    (``hold_s``: a still hold after the shake, 0 by default: see :class:`TrialConfig`)

Success: the world stayed stable, both finger pads touch the target at the end, and the
object's *held point* rose at least ``success_lift`` (0.15 m of the 0.20 m lift). The held
point is the object's material point midway between the pads at the end of closing; it
rises with the gripper unless the object slips down through the pads, however the object
pivots about the pads (a tool held far from its centre of mass hangs, and still counts as
lifted). The rise of the centre of mass is recorded too (``rise``). The parts the pads
touch (at the end of closing and at the end) are recorded as geom slots, which
:class:`sim.trial_world.Variant` maps to part names and affordances.

The controller (:func:`scripted_action`), the contact read-out (:func:`pad_touch`) and the
verdict (:func:`verdict`) take an array module, so :mod:`sim.cpu_trials` runs the very
same code in numpy with CPU MuJoCo.
"""
from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from sim import gripper as gr
from sim import trial_world as tw
from sim.mjx_quiet import mjx

# plan vector layout (one row per trial, float32; float64 under JAX_ENABLE_X64)
PLAN_FIELDS = ("x", "y", "z_grasp", "z_pre", "yaw", "open_half")
PLAN_SIZE = len(PLAN_FIELDS)


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    """Everything that fixes the compiled trial (change it -> one recompile)."""

    physics: tw.PhysicsConfig = tw.PhysicsConfig()
    gripper: gr.GripperConfig = gr.GripperConfig()
    layout: tw.SlotLayout = tw.SlotLayout()
    approach_s: float = 0.30
    close_s: float = 0.25
    lift_s: float = 0.35
    shake_s: float = 0.40
    # No hold after the shake (it was 0.2 s, 25 of 188 steps): the shake ends at rest, and
    # the verdict read there equals the one after a 0.2 s hold on 4,677 of 4,679 labels of
    # seed 3 and 256 of 256 of seed 11 in CPU MuJoCo (2 slow slips). In MJX (JAX CPU, 256
    # of seed 11, run together with a 12-pair cull) 4 verdicts changed: 3 drops in the
    # hold now lift (CPU MuJoCo lifts 2), 1 lift fails, the cull's (it fails with the cull
    # alone); docs/performance.md.
    hold_s: float = 0.0
    lift: float = 0.20             # commanded lift of the gripper (m)
    success_lift: float = 0.15     # required rise of the held point (m), see module doc
    pregrasp_height: float = 0.06  # pre-grasp finger tips above the grasp point / scene top
    grasp_depth: float = 0.045     # finger tips below the grasp point's surface (pads 5.5 cm)
    table_clearance: float = 0.001 # finger tips never go lower than this above the table
    open_margin: float = 0.008     # extra opening per side beyond the grasp's width
    close_target: float = -0.02    # finger command when closing (past closed: saturates)
    shake_amplitude: float = 0.01  # m, in the table plane (one circle: ~2.5 m/s^2 peak)
    touch_tolerance: float = 1e-3  # contact distance (m) that counts as touching
    max_speed: float = 100.0       # |qvel| above this (m/s or rad/s) = unstable world

    @property
    def timestep(self) -> float:
        return self.physics.timestep

    @property
    def phase_ends(self) -> tuple[float, float, float, float, float]:
        t = np.cumsum([self.approach_s, self.close_s, self.lift_s, self.shake_s, self.hold_s])
        return tuple(float(x) for x in t)

    @property
    def grasp_steps(self) -> int:
        """Steps up to the end of closing (where the grasp-time touch is read)."""
        return int(round(self.phase_ends[1] / self.timestep))

    @property
    def num_steps(self) -> int:
        return int(round(self.phase_ends[-1] / self.timestep))


def default_config() -> TrialConfig:
    return TrialConfig()


# --------------------------------------------------------------------------- controller
def _smooth(u, xp):
    """0 -> 1 cosine ramp over u in [0, 1] (zero velocity at both ends)."""
    return 0.5 - 0.5 * xp.cos(math.pi * xp.clip(u, 0.0, 1.0))


def scripted_action(plan, t, cfg: TrialConfig, xp=jnp):
    """Actuator targets ``[..., 6]`` (:data:`sim.gripper.JOINTS` order) at time ``t``.

    ``plan [..., PLAN_SIZE]``; ``t`` seconds (scalar or broadcastable). Open-loop in
    time, so CPU MuJoCo can precompute the whole control sequence.
    """
    x, y, zg, zp, yaw, oh = (plan[..., i] for i in range(PLAN_SIZE))
    e_app, e_close, e_lift, e_shake, _ = cfg.phase_ends
    z = zp + (zg - zp) * _smooth(t / cfg.approach_s, xp) \
        + cfg.lift * _smooth((t - e_close) / cfg.lift_s, xp)
    finger = oh + (cfg.close_target - oh) * _smooth((t - e_app) / cfg.close_s, xp)
    tau = xp.clip((t - e_lift) / cfg.shake_s, 0.0, 1.0)
    # one circle, amplitude faded in and out so the shake starts and ends at rest
    amp = cfg.shake_amplitude * xp.sin(math.pi * tau) ** 2
    dx = amp * xp.sin(2 * math.pi * tau)
    dy = amp * (1.0 - xp.cos(2 * math.pi * tau)) * 0.5
    parts = xp.broadcast_arrays(x + dx, y + dy, z, yaw, finger, finger)
    return xp.stack(parts, axis=-1)


def control_sequence(plan: np.ndarray, cfg: TrialConfig) -> np.ndarray:
    """``[T, 6]`` numpy controls of one trial (ctrl applied during step i is row i)."""
    t = np.arange(cfg.num_steps, dtype=np.float64) * cfg.timestep
    return scripted_action(np.asarray(plan, np.float64)[None, :], t, cfg, np)


# --------------------------------------------------------------------------- read-outs
def pad_touch(geom1, geom2, dist, pad_geoms, geom_object, geom_slot, target, tol, xp=jnp):
    """Geom slot of the target object each pad touches most deeply: ``[2]`` int, -1 = none.

    ``geom1, geom2, dist [C]`` are the contacts (padding rows must have dist > tol).
    """
    if dist.shape[0] == 0:
        return xp.full((2,), -1, xp.int32)
    out = []
    for pad in pad_geoms:
        other = xp.where(geom1 == pad, geom2, geom1)
        hit = ((geom1 == pad) | (geom2 == pad)) & (geom_object[other] == target) & (dist < tol)
        k = xp.argmin(xp.where(hit, dist, xp.inf))
        out.append(xp.where(xp.any(hit), geom_slot[other[k]], -1))
    return xp.stack(out).astype(xp.int32)


def verdict(lift, touch_end, unstable, cfg: TrialConfig, xp=jnp):
    """Success of trials: held point lifted, object between both pads, world stable."""
    held = (touch_end[..., 0] >= 0) & (touch_end[..., 1] >= 0)
    return (lift >= cfg.success_lift) & held & ~unstable


def held_point(xpos, xmat, grip_q, cfg: TrialConfig, xp=jnp):
    """The point midway between the pads (mid pad height) in the object's body frame ``[3]``,
    and its world height; ``grip_q`` = (x, y, z, ...) of the gripper joints."""
    p = xp.stack([grip_q[0], grip_q[1], grip_q[2] + cfg.gripper.pad_length / 2])
    return xmat.reshape(3, 3).T @ (p - xpos), p[2]


def point_height(xpos, xmat, local, xp=jnp):
    """World height of a body-frame point."""
    return (xpos + xmat.reshape(3, 3) @ local)[2]


def is_unstable(qpos, qvel, max_speed: float, xp=jnp):
    """Non-finite state or speeds no grasp produces."""
    finite = xp.all(xp.isfinite(qpos)) & xp.all(xp.isfinite(qvel))
    return ~finite | (xp.max(xp.abs(xp.where(xp.isfinite(qvel), qvel, 0.0))) > max_speed)


# --------------------------------------------------------------------------- environment
@struct.dataclass
class State:
    """One world's state (a pytree; vmap adds the batch axis)."""

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


class GraspTrialEnv:
    """The trial world of one variant structure; per-trial model fields ride in the state.

    ``trial`` (a dict pytree, one world) holds ``fields`` (:data:`sim.trial_world.
    BATCHED_FIELDS` of its variant), ``qpos``/``qvel`` (initial state), ``plan``
    ``[PLAN_SIZE]`` and ``target`` (object slot, int32).
    """

    def __init__(self, template: mujoco.MjModel, config: TrialConfig):
        self.config = config
        self.mj_model = template
        self.mjx_model = mjx.put_model(template)
        self.index = tw.world_index(template, config.layout)
        self._geom_object = jnp.asarray(self.index.geom_object)
        self._geom_slot = jnp.asarray(self.index.geom_slot)
        self._obj_body = jnp.asarray(self.index.object_body)

    @property
    def action_size(self) -> int:
        return len(gr.JOINTS)

    def model(self, fields: dict[str, jax.Array]) -> mjx.Model:
        """The template with one trial's batched fields swapped in."""
        return self.mjx_model.replace(**fields)

    def _obs(self, data: mjx.Data, target) -> jax.Array:
        grip = data.qpos[jnp.asarray(self.index.gripper_qpos)]
        com = data.xipos[self._obj_body[target]]
        return jnp.concatenate([grip, com, data.time[None]])

    def reset(self, rng: jax.Array, trial: dict[str, jax.Array]) -> State:
        del rng  # the trial is deterministic given its plan; kept for the env interface
        m = self.model(trial["fields"])
        d = mjx.make_data(m).replace(qpos=trial["qpos"], qvel=trial["qvel"])
        d = mjx.kinematics(m, d)   # positions only: a full forward here would compile twice
        target = trial["target"]
        com0 = d.xipos[self._obj_body[target]]
        info = {"trial": trial, "com0": com0}
        metrics = {"unstable": is_unstable(d.qpos, d.qvel, self.config.max_speed),
                   "rise": jnp.zeros(()), "max_speed": jnp.max(jnp.abs(d.qvel))}
        return State(d, self._obs(d, target), jnp.zeros(()), jnp.zeros((), bool), metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        trial = state.info["trial"]
        m = self.model(trial["fields"])
        d = mjx.step(m, state.data.replace(ctrl=action))
        target = trial["target"]
        rise = d.xipos[self._obj_body[target], 2] - state.info["com0"][2]
        bad = is_unstable(d.qpos, d.qvel, self.config.max_speed)
        speed = jnp.max(jnp.abs(jnp.where(jnp.isfinite(d.qvel), d.qvel, 0.0)))
        metrics = {"unstable": state.metrics["unstable"] | bad, "rise": rise,
                   "max_speed": jnp.maximum(state.metrics["max_speed"], speed)}
        return state.replace(data=d, obs=self._obs(d, target), reward=rise,
                             done=metrics["unstable"], metrics=metrics)

    def touch(self, state: State) -> jax.Array:
        c = state.data._impl.contact
        return pad_touch(c.geom1, c.geom2, c.dist, self.index.pad_geoms, self._geom_object,
                         self._geom_slot, state.info["trial"]["target"],
                         self.config.touch_tolerance, jnp)

    def rollout(self, trial: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """One whole trial -> its outcome (scalars and ``[2]`` touches)."""
        cfg = self.config
        state = self.reset(jax.random.PRNGKey(0), trial)

        body_id = self._obj_body[trial["target"]]
        grip_adr = jnp.asarray(self.index.gripper_qpos)

        def body(carry, i):
            s, touch_grasp, local, z0 = carry
            a = scripted_action(trial["plan"], i * cfg.timestep, cfg, jnp)
            s = self.step(s, a)
            # read the touch and the held point once, at the end of closing (one scan: one
            # compiled body; ``xpos`` after a step is the pre-step state, like qpos here)
            at = i == cfg.grasp_steps - 1
            touch_grasp = jnp.where(at, self.touch(s), touch_grasp)
            l_new, z_new = held_point(s.data.xpos[body_id], s.data.xmat[body_id],
                                      s.data.qpos[grip_adr], cfg, jnp)
            return (s, touch_grasp, jnp.where(at, l_new, local), jnp.where(at, z_new, z0)), None

        init = (state, jnp.full((2,), -1, jnp.int32), jnp.zeros(3), jnp.zeros(()))
        (state, touch_grasp, local, z0), _ = jax.lax.scan(body, init, jnp.arange(cfg.num_steps))
        touch_end = self.touch(state)
        unstable = state.metrics["unstable"]
        lift = point_height(state.data.xpos[body_id], state.data.xmat[body_id], local, jnp) - z0
        lift = jnp.where(unstable, jnp.nan, lift)
        rise = jnp.where(unstable, jnp.nan, state.metrics["rise"])
        return {"success": verdict(lift, touch_end, unstable, cfg, jnp), "lift": lift, "rise": rise,
                "unstable": unstable, "max_speed": state.metrics["max_speed"],
                "touch_grasp": touch_grasp, "touch_end": touch_end}


# --------------------------------------------------------------------------- host side
@dataclasses.dataclass
class TrialBatch:
    """Host arrays of N trials (numpy): what :meth:`TrialRunner.run` consumes."""

    fields: dict[str, np.ndarray]      # [N, ...] per BATCHED_FIELDS
    qpos: np.ndarray                   # [N, nq] float32
    qvel: np.ndarray                   # [N, nv] float32
    plan: np.ndarray                   # [N, PLAN_SIZE] float32
    target: np.ndarray                 # [N] int32
    variant: np.ndarray                # [N] int32 index into the variants list

    def __len__(self) -> int:
        return int(self.plan.shape[0])

    def take(self, idx) -> "TrialBatch":
        idx = np.asarray(idx)
        return TrialBatch({k: v[idx] for k, v in self.fields.items()}, self.qpos[idx],
                          self.qvel[idx], self.plan[idx], self.target[idx], self.variant[idx])

    def as_tree(self) -> dict[str, Any]:
        return {"fields": self.fields, "qpos": self.qpos, "qvel": self.qvel,
                "plan": self.plan, "target": self.target}


@dataclasses.dataclass(frozen=True)
class GraspCommand:
    """A top-down grasp in the world: surface point, opening direction and width.

    ``pos`` (3,) metres, the surface point at the grasp centre; ``angle`` the opening
    direction in the table plane (radians from world x); ``opening`` metres.
    """

    pos: tuple[float, float, float]
    angle: float
    opening: float


def make_plan(cmd: GraspCommand, table_z: float, scene_top: float, cfg: TrialConfig) -> np.ndarray:
    """``[PLAN_SIZE]`` plan of one grasp: pre-grasp above the point and above the scene."""
    g = cfg.gripper
    x, y, z = (float(v) for v in cmd.pos)
    z_grasp = max(z - cfg.grasp_depth, table_z + cfg.table_clearance)
    z_pre = max(z + cfg.pregrasp_height, scene_top + 0.01)
    open_half = float(np.clip(cmd.opening / 2 + cfg.open_margin, 0.005, g.max_finger))
    yaw = float(gr.yaw_for_opening(cmd.angle))
    return np.asarray([x, y, z_grasp, z_pre, yaw, open_half], tw.float_dtype())


def initial_state(variant: tw.Variant, plan: np.ndarray, index: tw.WorldIndex
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Objects in their settled poses, gripper at the pre-grasp pose, all at rest."""
    qpos = np.asarray(variant.model.qpos0, np.float64).copy()
    x, y, _, z_pre, yaw, open_half = plan
    for adr, v in zip(index.gripper_qpos, (x, y, z_pre, yaw, open_half, open_half)):
        qpos[adr] = v
    return qpos.astype(tw.float_dtype()), np.zeros(variant.model.nv, tw.float_dtype())


def build_batch(variants: Sequence[tw.Variant], trials: Sequence[tuple[int, np.ndarray]],
                index: tw.WorldIndex) -> TrialBatch:
    """Trials given as ``(variant index, plan)`` -> a :class:`TrialBatch` (target = slot 0)."""
    stacked = tw.stack_variants(variants)
    stacked["geom_rbound"] = np.stack([tw.culling_rbound(v, index) for v in variants]).astype(
        stacked["geom_rbound"].dtype)
    vidx = np.asarray([v for v, _ in trials], np.int32)
    real = tw.float_dtype()
    plans = np.stack([np.asarray(p, real) for _, p in trials]) if trials else np.zeros((0, PLAN_SIZE), real)
    states = [initial_state(variants[v], p, index) for v, p in trials]
    qpos = np.stack([s[0] for s in states]) if states else np.zeros((0, index.nq), real)
    qvel = np.stack([s[1] for s in states]) if states else np.zeros((0, index.nv), real)
    return TrialBatch({k: v[vidx] for k, v in stacked.items()}, qpos, qvel, plans,
                      np.zeros(len(trials), np.int32), vidx)


COMPILE_CACHE_SUBDIR = "jax_cache"


def use_compile_cache(path: str | os.PathLike | None = None) -> str:
    """Turn on JAX's persistent compile cache for the trial jit; returns its folder.

    One trial rollout compiles for tens of seconds (25 s on an H100, minutes on a
    2-core CPU), so every :class:`TrialRunner` uses the cache by default. ``path`` wins;
    else a folder the user chose (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is
    kept; else ``$JAXTOG_CACHE/jax_cache`` (``~/.cache/jaxtog/jax_cache``).
    """
    from jax.experimental.compilation_cache import compilation_cache

    from sim.default_data import cache_root
    current = jax.config.jax_compilation_cache_dir
    if path is None and current:
        return str(current)
    target = str(path if path is not None else cache_root() / COMPILE_CACHE_SUBDIR)
    if target != current:
        jax.config.update("jax_compilation_cache_dir", target)
        # JAX decides once per process whether the cache is on, at the first compile:
        # forget a decision taken before this call (it would keep the cache off).
        reset = getattr(compilation_cache, "reset_cache", None)
        if reset is not None:
            reset()
    return target


def batch_mesh() -> Mesh:
    """1-D mesh over all local devices, axis ``batch``."""
    return Mesh(np.asarray(jax.local_devices()), ("batch",))


class TrialRunner:
    """Jitted, sharded, chunked trials: one compile per (template, config, chunk size)."""

    def __init__(self, env: GraspTrialEnv, chunk: int = 1024, mesh: Mesh | None = None,
                 compiler_options: dict[str, Any] | None = None):
        """``compiler_options``: XLA options for the one jit, e.g. CPU tests pass
        ``{"xla_backend_optimization_level": 0}`` (half the compile time, slower steps).
        The compiled rollout goes to the persistent compile cache (:func:`use_compile_cache`)."""
        use_compile_cache()
        self.env = env
        self.mesh = mesh or batch_mesh()
        ndev = self.mesh.devices.size
        self.chunk = int(math.ceil(chunk / ndev) * ndev)
        sharding = NamedSharding(self.mesh, PartitionSpec("batch"))
        self._sharding = sharding
        self._fn = jax.jit(jax.vmap(env.rollout), in_shardings=(sharding,), out_shardings=sharding,
                           compiler_options=compiler_options)

    def _pad(self, tree: dict[str, Any]) -> dict[str, Any]:
        """Every leaf to ``chunk`` rows (repeating row 0; callers drop the extra results)."""
        def pad(a):
            a = np.asarray(a)
            if a.shape[0] == self.chunk:
                return a
            reps = np.concatenate([np.arange(a.shape[0]), np.zeros(self.chunk - a.shape[0], int)])
            return a[reps]
        return jax.tree_util.tree_map(pad, tree)

    def run(self, batch: TrialBatch) -> dict[str, np.ndarray]:
        """Outcomes of all trials: ``success, unstable [N] bool, lift, rise, max_speed [N]``,
        ``touch_grasp, touch_end [N, 2] int32`` (geom slots, -1 = no touch)."""
        outs = []
        for start in range(0, len(batch), self.chunk):
            part = batch.take(np.arange(start, min(start + self.chunk, len(batch))))
            tree = self._pad(part.as_tree())
            tree = jax.device_put(tree, self._sharding)
            res = jax.device_get(self._fn(tree))
            outs.append({k: np.asarray(v)[:len(part)] for k, v in res.items()})
        if not outs:
            return {}
        return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}

    def run_device(self, tree: dict[str, Any]):
        """Run one full chunk already on the devices (for timing); returns device arrays."""
        return self._fn(tree)

    def put(self, batch: TrialBatch):
        """One chunk of ``batch`` padded and placed on the devices."""
        return jax.device_put(self._pad(batch.as_tree()), self._sharding)

