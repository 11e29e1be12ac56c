"""MJX grasp trials on CPU: one small template (one box slot), one batch, one compile.

Every behaviour test reads the same module-scoped batch of 8 trials:
0 centred grasp on a box, 1 the same 10 cm off, 2 a long thin bar grasped across its
width, 3 the bar with the jaws along its length (at 90 deg: too long for the jaws),
4 NaN injected into the box's velocity, 5 an absurd velocity, 6-7 padding copies.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from sim import cpu_trials as ct
from sim import trial_world as tw
from sim import trials as tr

LAYOUT = tw.SlotLayout(max_objects=1, boxes=1, capsules=0, spheres=0)
CFG = dataclasses.replace(tr.default_config(), layout=LAYOUT)


def _box(name, half, pos, mass):
    prim = tw.Primitive("box", half, part="body", affordances=("grasp",), mass=mass)
    return tw.TrialObject(name, "box", pos, (1.0, 0.0, 0.0, 0.0), (prim,))


def _batch(cfg: tr.TrialConfig = CFG):
    """The 6 trials of the module docstring: (variants, batch, env); ``cfg`` may hold
    another slot layout or physics (tests/test_sim_trial_speed.py)."""
    box = _box("box", (0.025, 0.03, 0.03), (0.05, -0.02, 0.03), 0.15)
    bar = _box("bar", (0.12, 0.01, 0.01), (0.0, 0.1, 0.01), 0.07)
    variants = [tw.compile_variant([o], 0.0, cfg.layout, cfg.gripper, cfg.physics) for o in (box, bar)]
    top_box, top_bar = tw.object_top_z(box), tw.object_top_z(bar)

    def plan(v, x, y, z, angle, opening, top):
        return (v, tr.make_plan(tr.GraspCommand((x, y, z), angle, opening), 0.0, top, cfg))

    specs = [plan(0, 0.05, -0.02, top_box, math.pi / 2, 0.06, top_box),        # across y (6 cm)
             plan(0, 0.15, -0.02, top_box, math.pi / 2, 0.06, top_box),        # 10 cm off in x
             plan(1, 0.0, 0.1, top_bar, math.pi / 2, 0.02, top_bar),           # across the bar
             plan(1, 0.0, 0.1, top_bar, 0.0, 0.24, top_bar),                   # along it: 90 deg
             plan(0, 0.05, -0.02, top_box, math.pi / 2, 0.06, top_box),
             plan(0, 0.05, -0.02, top_box, math.pi / 2, 0.06, top_box)]
    env = tr.GraspTrialEnv(variants[0].model, cfg)
    batch = tr.build_batch(variants, specs, env.index)
    dof = env.index.object_dof[0]
    batch.qvel[4, dof + 2] = np.nan                      # a NaN in the world
    batch.qvel[5, dof:dof + 3] = 1e4                     # an exploding one
    return variants, batch, env


@pytest.fixture(scope="module")
def trials():
    variants, batch, env = _batch()
    # unoptimised XLA: half the CPU compile time, and 8 trials still run in a second
    runner = tr.TrialRunner(env, chunk=8, compiler_options={"xla_backend_optimization_level": 0})
    gpu = runner.run(batch)
    cpu, _ = ct.run_cpu_trials(variants, batch, CFG, processes=0)
    return {"variants": variants, "batch": batch, "mjx": gpu, "cpu": cpu, "env": env}


def test_centred_grasp_lifts_the_box(trials):
    out = trials["mjx"]
    assert out["success"][0] and not out["unstable"][0]
    assert out["lift"][0] > CFG.success_lift and out["rise"][0] > CFG.success_lift
    # both pads touch the box's only part, at the grasp and at the end
    assert out["touch_grasp"][0].tolist() == [0, 0] and out["touch_end"][0].tolist() == [0, 0]
    assert trials["variants"][0].slot_parts[0][0] == ("body", ("grasp",))


def test_grasp_10cm_off_fails(trials):
    out = trials["mjx"]
    assert not out["success"][1] and not out["unstable"][1]
    assert abs(out["rise"][1]) < 0.01
    assert out["touch_end"][1].tolist() == [-1, -1]


def test_thin_bar_across_lifts_but_along_its_length_fails(trials):
    out = trials["mjx"]
    assert out["success"][2], "the bar grasped across its 2 cm width must lift"
    assert not out["success"][3] and not out["unstable"][3]
    assert abs(out["rise"][3]) < 0.01


def test_unstable_worlds_are_reported_not_failed(trials):
    out = trials["mjx"]
    assert out["unstable"][4] and out["unstable"][5]
    assert not out["success"][4] and not out["success"][5]
    assert np.isnan(out["lift"][4]) and np.isnan(out["lift"][5])
    assert not out["unstable"][:4].any()
    assert trials["cpu"]["unstable"][4] and trials["cpu"]["unstable"][5]


def test_cpu_mujoco_agrees(trials):
    agree = ct.agreement({k: v[:6] for k, v in trials["mjx"].items()}, trials["cpu"])
    assert agree["agreement"] == 1.0, agree["disagreements"]
    np.testing.assert_allclose(trials["cpu"]["lift"][:4], trials["mjx"]["lift"][:4], atol=0.02)


def test_controller_numpy_equals_jax(trials):
    import jax.numpy as jnp
    plan = trials["batch"].plan[0]
    t = np.arange(CFG.num_steps) * CFG.timestep
    a_np = tr.control_sequence(plan, CFG)
    a_jx = np.asarray(tr.scripted_action(jnp.asarray(plan)[None], jnp.asarray(t), CFG, jnp))
    np.testing.assert_allclose(a_np, a_jx, atol=1e-5)
    # pre-grasp above the point, tips at the grasp height after the approach, lifted at the end
    assert a_np[0, 2] == pytest.approx(plan[3], abs=1e-6)
    k = int(CFG.approach_s / CFG.timestep)
    assert a_np[k, 2] == pytest.approx(plan[2], abs=1e-4)
    assert a_np[-1, 2] == pytest.approx(plan[2] + CFG.lift, abs=1e-4)


def test_batched_fields_cover_every_difference(trials):
    stacked = tw.stack_variants(trials["variants"])
    assert stacked["geom_size"].shape[0] == 2
    assert not np.array_equal(stacked["body_mass"][0], stacked["body_mass"][1])
    # a field outside BATCHED_FIELDS that differs must be refused
    a, b = trials["variants"]
    b.model.geom_condim[0] += 1
    try:
        with pytest.raises(ValueError, match="geom_condim"):
            tw.stack_variants([a, b])
        with pytest.raises(ValueError, match="geom_condim"):     # found past the second variant too
            tw.stack_variants([a, a, b, a])
    finally:
        b.model.geom_condim[0] -= 1


def test_slot_overflow_names_the_object():
    many = tuple(tw.Primitive("box", (0.01, 0.01, 0.01), pos=(0.02 * k, 0, 0)) for k in range(3))
    obj = tw.TrialObject("crate", "box", (0, 0, 0.01), (1, 0, 0, 0), many)
    with pytest.raises(ValueError, match="crate.*3 box geoms.*holds 1"):
        tw.assign_slots(obj, LAYOUT)


def test_batch_reals_follow_jax_x64(trials):
    """Under JAX_ENABLE_X64 every real array of a batch is float64, so MJX runs in float64
    (a scan with float32 inputs and float64 physics would not even trace)."""
    import jax
    variants, env = trials["variants"], trials["env"]
    specs = [(0, trials["batch"].plan[0])]
    reals = lambda b: {np.asarray(a).dtype for a in (b.qpos, b.qvel, b.plan, *b.fields.values())
                       if np.asarray(a).dtype.kind == "f"}
    assert reals(tr.build_batch(variants, specs, env.index)) == {np.dtype(np.float32)}
    jax.config.update("jax_enable_x64", True)
    try:
        assert reals(tr.build_batch(variants, specs, env.index)) == {np.dtype(np.float64)}
    finally:
        jax.config.update("jax_enable_x64", False)


_SHARDED = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {tests!r})
    import jax
    import numpy as np
    assert jax.device_count() == 2, jax.devices()
    import test_sim_trials as t
    from sim import trials as tr
    variants, batch, env = t._batch()
    runner = tr.TrialRunner(env, chunk=6, compiler_options={{"xla_backend_optimization_level": 0}})
    out = runner.run_device(runner.put(batch))
    res = {{k: np.asarray(v)[:len(batch)] for k, v in jax.device_get(out).items()}}
    print("RESULT", json.dumps({{"devices": len(out["success"].sharding.device_set), "chunk": runner.chunk,
          "success": res["success"].tolist(), "unstable": res["unstable"].tolist(),
          "lift": [None if x != x else float(x) for x in res["lift"]]}}))
""")


def test_trials_shard_over_two_devices_with_the_same_outcomes(trials):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    code = _SHARDED.format(tests=str(Path(__file__).parent))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         cwd=Path(__file__).parents[1], timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.split("RESULT", 1)[1])
    assert got["devices"] == 2 and got["chunk"] == 6          # 6 worlds, 3 per device
    one = trials["mjx"]
    assert got["success"] == one["success"][:6].tolist() and got["unstable"] == one["unstable"][:6].tolist()
    lift = np.array([np.nan if x is None else x for x in got["lift"]])
    # float32 sums vectorised over 3 worlds instead of 8 round differently: 0.1 mm
    np.testing.assert_allclose(lift, one["lift"][:6], atol=1e-4, equal_nan=True)
