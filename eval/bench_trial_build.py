"""Host-side trial building, timed: the benchmark's draw of ground-truth trials -> TrialBatch.

    python eval/bench_trial_build.py --data DIR [--trials 8192] [--layouts 1] [--dump OUT.npz]
                                     [--cpu-check N --cpu-procs P]

Draws ``--trials`` requests as ``python -m eval.sim_trials --benchmark`` does (seed 0, the
``validation_0`` split), builds them with :meth:`sim.trial_data.TrialBuilder.build_groups`
and prints the wall time and the number of distinct worlds. ``--dump`` writes every array
of the batch, a hash of the variants' MJCF and of the records' world grasps, so two code
versions can be compared bit for bit. Run it as a file, so ``PYTHONPATH`` decides which
code it times: ``PYTHONPATH=/tmp/old python eval/bench_trial_build.py ...`` times the code in
``/tmp/old`` (a ``git archive`` of another commit). On 2026-12-24 (2-core CPU, the 1,000-scene
data) it measured 493f91a against c6ca401 (docs/performance.md, "Trial building").
``--cpu-check N`` then times the benchmark's CPU MuJoCo cross-check of N of those trials,
start-up included (docs/performance.md, "the cross-check's start-up").
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

import numpy as np


def build(data: str, trials: int, layouts: int, seed: int = 0, split: str = "validation_0"):
    """``(groups, seconds)`` of the benchmark's first ``trials`` requests (``split`` "all":
    every image)."""
    from eval import sim_trials as st
    from eval.sim_sources import GroundTruthSource
    from sim import trial_data as td
    from sim import trials as tr
    args = st.parse_args(["--data", data, "--benchmark"])
    images = td.discover_images(Path(data), None if split == "all" else split)
    rng = np.random.default_rng(seed)
    pool = GroundTruthSource(args).requests(images, 0, rng)
    if not pool:
        raise SystemExit(f"{data}: no ground-truth grasps in {split}")
    order = rng.choice(len(pool), trials, replace=len(pool) < trials)   # the benchmark's draw
    builder = td.TrialBuilder(tr.default_config())
    t0 = time.perf_counter()
    groups = builder.build_groups([pool[i] for i in order], layouts)
    return groups, time.perf_counter() - t0


def arrays(groups) -> dict[str, np.ndarray]:
    """Every array of the built batches, plus hashes of the MJCF and the world grasps."""
    out = {}
    for gi, g in enumerate(groups):
        if g.batch is None:
            continue
        for k, v in g.batch.as_tree().items():
            for f, a in (v.items() if isinstance(v, dict) else [(None, v)]):
                out[f"{gi}/{k}" + (f"/{f}" if f else "")] = a
        out[f"{gi}/variant"] = g.batch.variant
        out[f"{gi}/xml"] = np.frombuffer(hashlib.sha256("".join(v.xml for v in g.variants).encode()).digest(), np.uint8)
        worlds = [(r.skipped, None if r.world is None else (tuple(np.asarray(r.world.pos).tolist()), r.world.angle,
                                                             r.world.opening, r.world.jaw, r.world.valid, r.world.reason))
                  for r in g.records]
        out[f"{gi}/records"] = np.frombuffer(hashlib.sha256(repr(worlds).encode()).digest(), np.uint8)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="eval/bench_trial_build.py", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a sim.make_dataset folder")
    ap.add_argument("--trials", type=int, default=8192)
    ap.add_argument("--layouts", type=int, default=1, help="slot layouts (build_groups' max_groups)")
    ap.add_argument("--split", default="validation_0", help="data_split/<name>.txt ('all': every image)")
    ap.add_argument("--dump", default=None, help="write the batch's arrays here (.npz)")
    ap.add_argument("--cpu-check", type=int, default=0, metavar="N",
                    help="then run N of the trials in CPU MuJoCo as the benchmark's cross-check does "
                         "(only the worlds they use) and print its wall time with start-up")
    ap.add_argument("--cpu-procs", type=int, default=2)
    args = ap.parse_args(argv)
    groups, seconds = build(args.data, args.trials, args.layouts, split=args.split)
    print(f"built {args.trials} trials in {args.layouts} layout(s): {seconds:.2f} s; "
          f"{sum(len(g.variants) for g in groups)} distinct worlds")
    if args.dump:
        np.savez(args.dump, **arrays(groups))
        print(f"wrote {args.dump}")
    if args.cpu_check:
        wall, rate, worlds = cpu_check(groups[0], args.cpu_check, args.cpu_procs)
        print(f"CPU MuJoCo, {args.cpu_procs} processes, {args.cpu_check} trials of {worlds} worlds: "
              f"{wall:.1f} s wall with start-up, {rate:.0f} trials/s once started")
    return 0


def cpu_check(group, n: int, processes: int) -> tuple[float, float, int]:
    """The benchmark's cross-check on ``n`` trials of ``group`` (its first n): wall seconds with
    process start-up, the trials/s it reports, and the number of worlds those trials use."""
    from eval.sim_trials import group_config
    from sim import cpu_trials as ct
    from sim import trials as tr
    part = group.batch.take(np.arange(min(n, len(group.batch))))
    used, part.variant = np.unique(part.variant, return_inverse=True)
    t0 = time.perf_counter()
    _, rate = ct.run_cpu_trials([group.variants[v] for v in used], part,
                                group_config(tr.default_config(), group), processes=processes)
    return time.perf_counter() - t0, rate, len(used)


if __name__ == "__main__":
    sys.exit(main())
