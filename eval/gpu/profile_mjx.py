"""Where an MJX trial batch spends its device time (issue 16's profile), one GPU call.

    python eval/gpu/profile_mjx.py --data DIR --batch 8192 --out OUT

Builds the benchmark's ground-truth trials exactly as ``eval.sim_trials --benchmark`` does
(one padded layout), compiles the rollout, times two calls, then traces one call with the
JAX profiler and prints :func:`eval.profile_summary.summarize` of it, and the number of
candidate collision pairs in the compiled template (what MJX evaluates every step).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    import jax
    from eval import profile_summary
    from eval import sim_trials as st
    from sim import trial_data as td
    from sim import trials as tr

    args = st.parse_args(argv)
    st.enable_compile_cache(args.compile_cache)
    rng = np.random.default_rng(args.seed)
    root = Path(args.data)
    images = td.discover_images(root, None if args.split == "all" else args.split)
    requests = st.GroundTruthSource(args).requests(images, 0, rng)
    requests = [requests[i] for i in rng.choice(len(requests), args.batch, replace=len(requests) < args.batch)]
    cfg = st.apply_overrides(tr.default_config(), args.set)
    groups = td.TrialBuilder(cfg).build_groups(requests, 1)
    g = next(g for g in groups if g.batch is not None)
    env = tr.GraspTrialEnv(g.variants[0].model, st.group_config(cfg, g))
    m = g.variants[0].model
    print(f"template: ngeom {m.ngeom}, nbody {m.nbody}, nv {m.nv}, steps/trial {cfg.num_steps}", file=sys.stderr)
    try:
        from mujoco.mjx._src import collision_driver   # private, but the pairs MJX checks each step
        pairs = list(collision_driver.geom_pairs(m))
        print(f"candidate geom pairs checked every step: {len(pairs)}", file=sys.stderr)
    except Exception as e:  # noqa: BLE001 -- diagnostics only
        print(f"collision candidates: n/a ({type(e).__name__}: {e})", file=sys.stderr)
    runner = tr.TrialRunner(env, chunk=len(g.batch))
    tree = runner.put(g.batch)
    t0 = time.perf_counter()
    jax.block_until_ready(runner.run_device(tree))
    first = time.perf_counter() - t0
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(runner.run_device(tree))
        times.append(time.perf_counter() - t0)
    n = len(g.batch)
    print(f"MJX {n} trials: compile+first {first:.1f} s, best call {min(times):.3f} s -> "
          f"{n / min(times):,.0f} trials/s; per physics step {1e3 * min(times) / cfg.num_steps:.2f} ms",
          file=sys.stderr)
    profile_summary.profile_calls(runner._fn, (tree,), args.out, "mjx_rollout", 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
