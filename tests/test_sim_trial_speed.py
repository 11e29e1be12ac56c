"""The speed levers of the MJX trials keep their verdicts; the compile cache is on by default.

* pair culling (``physics.max_geom_pairs``) with :func:`sim.trial_world.culling_rbound`:
  unused geom slots and parked objects lose every cull, so a cull that keeps exactly the
  real pad-object pairs gives the same verdicts as no cull (box lift, 10 cm off, thin
  bar across / along, unstable worlds);
* :func:`sim.trial_bench.collision_pairs` counts what MJX checks per step, by hand;
* :func:`sim.trials.use_compile_cache`: ``$JAXTOG_CACHE/jax_cache`` unless the user chose
  a folder, also after an earlier compile in the same process;
* importing the trials prints none of mujoco-mjx's Warp notices;
* sim.bench's target rows (scenes/s at the most workers, one process's CPU by stage).
"""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from sim import trial_world as tw
from sim import trials as tr

ROOT = Path(__file__).parents[1]


def _python(code: str, **env) -> subprocess.CompletedProcess:
    full = {**os.environ, "JAX_PLATFORMS": "cpu", **env}
    for k, v in env.items():
        if v is None:
            full.pop(k, None)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=full, capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


def _box(name, half, pos, mass=0.1):
    prim = tw.Primitive("box", half, part="body", affordances=("grasp",), mass=mass)
    return tw.TrialObject(name, "box", pos, (1.0, 0.0, 0.0, 0.0), (prim,))


def test_importing_the_trials_prints_no_warp_notice():
    out = _python("import sim.trials, sim.cpu_trials; print('imported')")
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "imported"
    assert "warp" not in out.stderr.lower()


def test_compile_cache_defaults_under_jaxtog_cache_and_keeps_the_users_folder(tmp_path):
    code = """
        import jax, jax.numpy as jnp
        jax.jit(lambda x: x + 1)(jnp.ones(3)).block_until_ready()    # a compile before: cache decided off
        from sim import trials as tr
        print("DIR", tr.use_compile_cache())
        jax.jit(lambda x: jnp.sin(x) * 3)(jnp.ones(5)).block_until_ready()
    """
    out = _python(code, JAXTOG_CACHE=str(tmp_path / "c"), JAX_COMPILATION_CACHE_DIR=None,
                  JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert out.returncode == 0, out.stderr[-2000:]
    folder = tmp_path / "c" / tr.COMPILE_CACHE_SUBDIR
    assert out.stdout.split("DIR", 1)[1].strip() == str(folder)
    assert any(f.is_file() for f in folder.rglob("*")), "the compile after the call was not cached"
    mine = tmp_path / "mine"
    out = _python(code, JAXTOG_CACHE=str(tmp_path / "c2"), JAX_COMPILATION_CACHE_DIR=str(mine),
                  JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split("DIR", 1)[1].strip() == str(mine)
    assert any(f.is_file() for f in mine.rglob("*")) and not (tmp_path / "c2").exists()


def test_culling_radius_marks_unused_geom_slots_and_parked_objects():
    layout = tw.SlotLayout(max_objects=2, boxes=3, capsules=1, spheres=0)
    cfg = dataclasses.replace(tr.default_config(), layout=layout)
    box = _box("box", (0.02, 0.02, 0.02), (0.0, 0.0, 0.02))
    v = tw.compile_variant([box], 0.0, layout, cfg.gripper, cfg.physics)
    index = tw.world_index(v.model, layout)
    r = tw.culling_rbound(v, index)
    real = np.nonzero((index.geom_object == 0) & (index.geom_slot == 0))[0]
    others = np.nonzero(index.geom_object >= 0)[0]
    others = others[~np.isin(others, real)]
    assert len(real) == 1 and len(others) == 2 * 4 - 1        # 2 objects x 4 slots, one real
    assert r[real[0]] == pytest.approx(np.sqrt(3) * 0.02, rel=1e-6)   # MuJoCo's box rbound
    assert np.all(r[others] == tw.CULL_LAST_RBOUND)
    assert r[index.pad_geoms[0]] == v.model.geom_rbound[index.pad_geoms[0]]
    batch = tr.build_batch([v], [(0, np.zeros(tr.PLAN_SIZE, np.float32))], index)
    np.testing.assert_allclose(batch.fields["geom_rbound"][0], r.astype(np.float32))


def test_collision_pairs_counted_by_hand():
    from sim import trial_bench as tb
    layout = tw.SlotLayout(max_objects=1, boxes=3, capsules=1, spheres=0)
    cfg = dataclasses.replace(tr.default_config(), layout=layout)
    v = tw.compile_variant([_box("box", (0.02, 0.02, 0.02), (0.0, 0.0, 0.02))], 0.0, layout,
                           cfg.gripper, cfg.physics)
    got = tb.collision_pairs(v.model)
    # 4 slots x (table + 2 pads); the palm and wrist never collide; pads have condim 4
    assert got["by_function"] == {"plane-box/condim 3": 3, "plane-capsule/condim 3": 1,
                                  "box-box/condim 4": 6, "capsule-box/condim 4": 2}
    assert got["pairs"] == 12
    # contact rows: min(cap 16, 3 x 4 + 1 x 2) table rows, min(16, 6 x 8 + 2 x 2) pad rows
    assert got["contacts"] == {3: 14, 4: 16}


@pytest.mark.slow
def test_a_cull_to_the_real_pad_pairs_keeps_every_verdict():
    """Three box slots, one used: a cull to 2 box-box pairs keeps only the real box's pad
    pairs (the unused slots lose), and the six trials of tests/test_sim_trials.py keep
    their verdicts."""
    sys.path.insert(0, str(Path(__file__).parent))
    import test_sim_trials as base
    layout = tw.SlotLayout(max_objects=1, boxes=3, capsules=0, spheres=0)
    cfg = dataclasses.replace(base.CFG, layout=layout,
                              physics=dataclasses.replace(base.CFG.physics, max_geom_pairs=2))
    variants, batch, env = base._batch(cfg)
    from sim import trial_bench as tb
    assert tb.collision_pairs(variants[0].model)["by_function"]["box-box/condim 4"] == 6
    runner = tr.TrialRunner(env, chunk=8, compiler_options={"xla_backend_optimization_level": 0})
    out = runner.run(batch)
    assert out["success"].tolist() == [True, False, True, False, False, False]
    assert out["unstable"].tolist() == [False, False, False, False, True, True]
    assert out["touch_end"][0].tolist() == [0, 0] and out["touch_end"][1].tolist() == [-1, -1]
    assert out["lift"][0] > cfg.success_lift and out["lift"][2] > cfg.success_lift


def test_benchmark_table_prints_the_issue_rows():
    from eval import sim_trials as st
    row = {"trial": "t", "set": [], "mjx_trials_per_s": 12345.0, "best_batch": 32768, "best_layouts": 1,
           "mjx_compile_and_first_call_s": 3.5, "mjx_by_run": [], "cpu_trials_per_s": 800.0,
           "cpu_processes": 16, "cpu_trials": 768, "ratio": 12345.0 / 800.0, "agreement": 0.96,
           "success_rate_mjx": 0.955, "unstable_mjx": 3, "trials_mjx": 32768,
           "collision_pairs": {"pairs": 60, "contacts": {3: 16, 4: 16}}}
    text = st.benchmark_table({"device": "1 x test", "compile_cache": "/c", "compile_cache_files_before": 0,
                               "runs": {"new": row, "baseline": {**row, "mjx_trials_per_s": 4533.0,
                                                                 "ratio": 5.9}},
                               "step_profile_ms": {"batch": 8, "ms": {"step": 2.0, "collision": 1.0}}})
    assert "| MJX trials/s (ground-truth trials of the data) | 12,345 (batch 32,768, 1 layout(s)) | 4,533" in text
    assert "| ratio MJX / CPU MuJoCo | 15.4x | 5.9x | >= 10x |" in text
    assert "95.5 % (3 of 32,768 unstable)" in text and "96.0 %" in text and "3.5 s" in text
    assert "collision 1.00 ms (50 %)" in text


def test_sim_bench_target_rows_sum_the_single_process_stages():
    from sim.bench import target_table
    results = [{"workers": 1, "scenes_per_s": 5.0, "images_per_s": 10.0,
                "stage_cpu_ms": {"settle": 20.0, "render": 30.0, "labels": 60.0, "encode": 36.0}},
               {"workers": 16, "scenes_per_s": 80.0, "images_per_s": 160.0, "stage_cpu_ms": {"settle": 40.0}}]
    text = target_table(results)
    assert "(16 worker(s)) | 80.0 | >= 150 |" in text and "| images/s | 160.0 |" in text
    assert "| 146 ms (settle 20, render 30, labels 60, encode 36) | < ~100 ms |" in text
