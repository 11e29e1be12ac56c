"""Labelled scenes per second of the synthetic world: one process vs K processes.

    python -m sim.bench --scenes 200 --workers 16[,24,...] [--views top,oblique] [--width 640 --height 480]

Every timed scene goes through the code path of ``sim.make_dataset`` (``run_scenes`` on
runs of consecutive scenes): built, settled, rendered (every view: segmentation+depth
pass and RGB pass), labelled, then encoded and written as PNG/JSON files into a
temporary folder by the worker's writer thread while the next scene is drawn. Worker
start-up (process spawn, GL context) is excluded: each pool first draws one untimed
scene per worker. Stage times are means per scene: wall and CPU of the thread that ran
the stage (settle, render, labels: the worker's main thread; encode, write: its writer
thread); GL driver threads are not counted in CPU.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sim import make_dataset as md


def _warm(args):
    cfg, index, out = args
    return md.run_scenes(cfg, [index], out, md._RENDERER)


def run(cfg: md.DatasetConfig, workers: int, scenes: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="jaxtog-bench-") as tmp:
        (Path(tmp) / "scenes").mkdir()
        warm = [(cfg, 10_000_000 + i, tmp) for i in range(max(1, workers))]
        tasks = [(cfg, chunk, tmp) for chunk in md.scene_chunks(list(range(scenes)), workers)]
        stats = []
        if workers <= 1:
            md._init_worker(cfg.width, cfg.height)
            [_warm(w) for w in warm]
            t0 = time.perf_counter()
            for t in tasks:
                stats += md._work(t)
            dt = time.perf_counter() - t0
        else:
            with md.worker_pool(workers, cfg) as pool:
                list(pool.imap_unordered(_warm, warm, chunksize=1))
                t0 = time.perf_counter()
                for st in pool.imap_unordered(md._work, tasks, chunksize=1):
                    stats += st
                dt = time.perf_counter() - t0
    mean = lambda key: {k: 1000 * float(np.mean([s[key][k] for s in stats])) for k in stats[0][key]}
    return {"workers": workers, "scenes": scenes, "seconds": dt, "scenes_per_s": scenes / dt,
            "images_per_s": scenes * len(cfg.views) / dt, "stage_ms": mean("times"),
            "stage_cpu_ms": mean("cpu_times"),
            "objects": float(np.mean([s["objects"] for s in stats])),
            "grasps_per_image": float(np.mean([s["grasps"] for s in stats])) / len(cfg.views)}


def benchmark(cfg: md.DatasetConfig, workers) -> list[dict]:
    """Run with 1 worker (the baseline) and each count in ``workers`` (int or ints)."""
    import os
    counts = sorted({1, *([workers] if isinstance(workers, int) else workers)})
    print(f"sim bench: {cfg.scenes} scenes per run, views {','.join(cfg.views)}, {cfg.width}x{cfg.height}, "
          f"MUJOCO_GL={os.environ.get('MUJOCO_GL', 'egl')}, {os.cpu_count()} CPUs")
    results = []
    for k in counts:
        r = run(cfg, k, cfg.scenes)
        results.append(r)
        st = ", ".join(f"{n} {v:.0f}" for n, v in r["stage_ms"].items())
        cp = ", ".join(f"{n} {v:.0f}" for n, v in r["stage_cpu_ms"].items())
        print(f"  {k:3d} worker(s): {r['scenes_per_s']:7.2f} labelled scenes/s = {r['images_per_s']:7.2f} "
              f"images/s ({r['scenes']} scenes in {r['seconds']:.1f} s; {r['objects']:.1f} objects, "
              f"{r['grasps_per_image']:.0f} grasps per image)\n"
              f"      per-scene ms, wall: {st}\n      per-scene ms, CPU:  {cp} "
              f"(total {sum(r['stage_cpu_ms'].values()):.0f})", flush=True)
    print(target_table(results))
    return results


def target_table(results: list[dict]) -> str:
    """Issue 16's rows: labelled scenes/s and images/s at the most workers, and the
    per-scene CPU cost of one process by stage (the part that bounds the rate)."""
    one = next(r for r in results if r["workers"] == 1)
    best = max(results, key=lambda r: r["scenes_per_s"])
    cpu = one["stage_cpu_ms"]
    return "\n".join([
        "| | measured | target |", "|---|---|---|",
        f"| labelled scenes/s, `python -m sim.bench` ({best['workers']} worker(s)) | {best['scenes_per_s']:.1f} | >= 150 |",
        f"| images/s | {best['images_per_s']:.1f} | |",
        f"| per-scene CPU, one process | {sum(cpu.values()):.0f} ms (" + ", ".join(f"{k} {v:.0f}" for k, v in cpu.items())
        + ") | < ~100 ms |"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--workers", default="16", help="worker count(s), comma separated; 1 always runs too")
    ap.add_argument("--views", default="top,oblique")
    ap.add_argument("--max-objects", type=int, default=8)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    a = ap.parse_args(argv)
    cfg = md.DatasetConfig(scenes=a.scenes, views=tuple(a.views.split(",")), max_objects=a.max_objects,
                           width=a.width, height=a.height)
    try:
        workers = [int(w) for w in a.workers.split(",") if w.strip()]
        if not workers or min(workers) < 1:
            raise ValueError
    except ValueError:
        print(f"python -m sim.bench: --workers must be positive integers, got {a.workers!r}", file=sys.stderr)
        return 2
    benchmark(cfg, workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
