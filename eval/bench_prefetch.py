"""Host A/B of the prefetcher's slot copy: how long the training thread spends in ``next()``.

    PYTHONPATH=<code tree> python eval/bench_prefetch.py [--mb 40] [--step-ms 50] [--steps 30]

Run as a file, so ``PYTHONPATH`` picks the code version (e.g. a ``git archive`` of another
commit against this tree, alternated). A synthetic source of ``--mb`` MB batches (about a
``quick`` GSMR-CNN batch with bit-packed masks) is filled by one worker process into
shared-memory slots. The caller then stands in for a training loop: it takes a batch and
sleeps ``--step-ms`` (the training thread's dispatch, while the GPU works). It prints the
wall time per step, the part of it spent in ``next()`` and the copy per batch. When the
copy runs in the caller's ``next()``, it adds to every step; when it runs in the
prefetcher's own thread, it overlaps the step.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from jaxtog.data.pipeline import Prefetcher


class BigBatches:
    """Batch k: ``mb`` MB of float32, filled cheaply (only a corner is written)."""

    def __init__(self, mb: float):
        self.n = max(1, int(mb * (1 << 20) / 4))

    def spec(self):
        return {"x": ((self.n,), np.dtype(np.float32))}

    def fill(self, k: int, out) -> dict:
        out["x"][:8] = k
        return {}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mb", type=float, default=40.0)
    ap.add_argument("--step-ms", type=float, default=50.0)
    ap.add_argument("--steps", type=int, default=30)
    a = ap.parse_args(argv)
    with Prefetcher(BigBatches(a.mb), workers=1, mode="process", depth=3, transport="shared_memory") as pf:
        for _ in range(3):              # warm: the workers start, the slots fill
            next(pf)
        copy0, in_next, t0 = pf.copy_s, 0.0, time.perf_counter()
        for _ in range(a.steps):
            t = time.perf_counter()
            _, batch, _ = next(pf)
            in_next += time.perf_counter() - t
            assert batch["x"][0] >= 0
            time.sleep(a.step_ms / 1000)
        wall = time.perf_counter() - t0
        copy = pf.copy_s - copy0
    out = {"ms_per_step": 1000 * wall / a.steps, "ms_in_next": 1000 * in_next / a.steps,
           "copy_ms_per_batch": 1000 * copy / a.steps, "mb": a.mb, "step_ms": a.step_ms}
    print(f"{a.mb:.0f} MB batches, {a.step_ms:.0f} ms steps: {out['ms_per_step']:.1f} ms per step, "
          f"{out['ms_in_next']:.1f} ms of it in next(); the copy {out['copy_ms_per_batch']:.1f} ms per batch")
    return out


if __name__ == "__main__":
    main()
