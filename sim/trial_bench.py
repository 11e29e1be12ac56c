"""Timing of MJX trial batches and a profile of one trial step (``--benchmark``'s parts).

* :func:`time_groups`: trials/s of whole rollouts, one full on-device chunk per slot
  layout, compile and first call timed apart from the steady calls;
* :func:`collision_pairs`: the candidate geom pairs MJX checks every step, by collision
  function, and the contact rows they fill;
* :func:`step_profile`: one batched step split into MJX's stages (kinematics and mass
  matrix, collision, constraint rows, the rest of ``forward``, the solver), each its own
  jit timed on the same mid-trial state.
"""
from __future__ import annotations

import collections
import dataclasses
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sim import trial_data as td
from sim import trials as tr
from sim.mjx_quiet import mjx


def group_config(cfg: tr.TrialConfig, group: td.TrialGroup) -> tr.TrialConfig:
    """``cfg`` with the group's compiled slot layout."""
    return dataclasses.replace(cfg, layout=group.layout)


def time_groups(groups: Sequence[td.TrialGroup], cfg: tr.TrialConfig, repeats: int = 2,
                max_chunk: int | None = None) -> dict[str, Any]:
    """Run every group as one full chunk: ``{"trials_per_s", "first_call_s", "seconds",
    "outs"}``. The rate is all trials over the summed best-of-``repeats`` call times
    after a first call that compiles (or loads from the compile cache); ``outs`` are the
    outcomes per group (None for a group without trials)."""
    best, first, outs, total = 0.0, 0.0, [], 0
    for g in groups:
        if g.batch is None:
            outs.append(None)
            continue
        if max_chunk is not None and len(g.batch) > max_chunk:
            raise ValueError(f"a group of {len(g.batch)} trials is over {max_chunk} per call on this backend")
        env = tr.GraspTrialEnv(g.variants[0].model, group_config(cfg, g))
        runner = tr.TrialRunner(env, chunk=len(g.batch))
        tree = runner.put(g.batch)
        t0 = time.perf_counter()
        jax.block_until_ready(runner.run_device(tree))
        first += time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = jax.block_until_ready(runner.run_device(tree))
            times.append(time.perf_counter() - t0)
        best += min(times)
        total += len(g.batch)
        outs.append({k: np.asarray(v)[:len(g.batch)] for k, v in jax.device_get(res).items()})
    return {"trials_per_s": total / best if best else float("nan"), "first_call_s": first,
            "seconds": best, "outs": outs}


def collision_pairs(model) -> dict[str, Any]:
    """Candidate geom pairs of a compiled trial model, as MJX groups them
    (``{"pairs": n, "by_function": {"box-box/condim 4": n, ...}, "contacts": {condim: n}}``;
    contacts = rows MJX allocates per condim after its ``max_contact_points`` cap)."""
    from mujoco.mjx._src import collision_driver as cd   # MJX's own grouping, not a copy
    names = {0: "plane", 2: "sphere", 3: "capsule", 5: "cylinder", 6: "box"}
    by_fn = {}
    for key, pairs in cd._geom_groups(model).items():
        a, b = (names.get(int(t), str(int(t))) for t in key.types)
        by_fn[f"{a}-{b}/condim {key.condim}"] = len(pairs)
    contacts = collections.Counter(int(c) for c in cd.make_condim(model))
    return {"pairs": sum(by_fn.values()), "by_function": by_fn, "contacts": dict(sorted(contacts.items()))}


def step_profile(group: td.TrialGroup, cfg: tr.TrialConfig, at_step: int | None = None,
                 repeats: int = 3) -> dict[str, float]:
    """Milliseconds per batched call of one trial step and of its stages, for every
    world of ``group`` at step ``at_step`` (default: mid-close, pads on the object).

    Stages (each jitted alone on the same state, so they sum to about the step):
    ``position`` (kinematics, centre of mass, mass matrix and its factor), ``collision``,
    ``constraint`` (contact and limit rows), ``velocity+actuation`` (the rest of
    ``forward`` before the solver), ``solve`` (the constraint solver); ``step`` is the
    whole ``mjx.step`` (forward + implicitfast integration).
    """
    from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver
    gcfg = group_config(cfg, group)
    env = tr.GraspTrialEnv(group.variants[0].model, gcfg)
    tree = jax.tree_util.tree_map(jnp.asarray, group.batch.as_tree())
    at = (int(round(gcfg.approach_s / gcfg.timestep)) + gcfg.grasp_steps) // 2 if at_step is None else at_step

    def advance(tree):
        state = jax.vmap(env.reset, in_axes=(None, 0))(jax.random.PRNGKey(0), tree)

        def body(s, i):
            a = jax.vmap(lambda p: tr.scripted_action(p, i * gcfg.timestep, gcfg))(tree["plan"])
            return jax.vmap(env.step)(s, a), None
        state, _ = jax.lax.scan(body, state, jnp.arange(at))
        return state.data

    data = jax.block_until_ready(jax.jit(advance)(tree))
    fields = tree["fields"]

    def batched(fn):
        return jax.jit(lambda f, d: jax.vmap(lambda fl, dd: fn(env.model(fl), dd))(f, d))

    def position(m, d):
        for f in (smooth.kinematics, smooth.com_pos, smooth.crb, smooth.factor_m):
            d = f(m, d)
        return d

    def velocity_actuation(m, d):
        d = smooth.transmission(m, d)
        for f in (forward.fwd_velocity, forward.fwd_actuation, forward.fwd_acceleration):
            d = f(m, d)
        return d

    before_solve = jax.block_until_ready(batched(lambda m, d: velocity_actuation(m, constraint.make_constraint(
        m, collision_driver.collision(m, position(m, d)))))(fields, data))
    stages = {"step": (mjx.step, data), "position": (position, data),
              "collision": (collision_driver.collision, data), "constraint": (constraint.make_constraint, data),
              "velocity+actuation": (velocity_actuation, data), "solve": (solver.solve, before_solve)}
    out = {}
    for name, (fn, d) in stages.items():
        f = batched(fn)
        jax.block_until_ready(f(fields, d))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(fields, d))
            times.append(time.perf_counter() - t0)
        out[name] = 1000 * min(times)
    return out
