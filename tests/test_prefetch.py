"""The prefetcher's process mode: batches copied out of their shared-memory slots in its own
thread, ahead of the caller; errors, dead workers and close() while it waits."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

from jaxtog.data.prefetch import Prefetcher


class _Counting:
    """Batch k is k everywhere; 1 MB a batch, so the copy is a real one."""

    def spec(self):
        return {"x": ((256, 1024), np.dtype(np.float32)), "k": ((), np.dtype(np.int64))}

    def fill(self, k, out):
        out["x"][:] = k
        out["k"][...] = k
        return {"odd": k % 2}


class _Dies(_Counting):
    def fill(self, k, out):
        if k == 2:
            time.sleep(1)           # lets the queue's feeder thread send batch 1 first
            os._exit(3)             # as the OOM killer would
        return super().fill(k, out)


class _Slow(_Counting):
    def fill(self, k, out):
        time.sleep(3)
        return super().fill(k, out)


def _wait_for(cond, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    return cond()


def test_the_next_batch_leaves_its_slot_while_the_caller_works():
    with Prefetcher(_Counting(), start=2, workers=2, mode="process", depth=3, transport="shared_memory") as pf:
        first = next(pf)
        # no next() called: the copier has already taken batch 3 out of its slot
        assert _wait_for(lambda: pf.ready_ahead == 1, 20)
        copied = pf.copy_s
        assert copied > 0
        got = [first] + [next(pf) for _ in range(5)]
    assert [k for k, _, _ in got] == [2, 3, 4, 5, 6, 7]
    for k, b, skips in got:
        assert int(b["k"]) == k and np.all(b["x"] == k) and skips == {"odd": k % 2}
        assert all(v.flags.owndata for v in b.values())     # the caller's own arrays, not a slot
    assert got[0][1]["x"][0, 0] == 2                        # not overwritten by later batches


def test_a_dead_worker_is_a_clear_error_in_next():
    with Prefetcher(_Dies(), workers=1, mode="process", depth=2, transport="shared_memory") as pf:
        assert [int(next(pf)[1]["k"]) for _ in range(2)] == [0, 1]
        with pytest.raises(RuntimeError, match=r"died \(out of memory\?\) while batch 2 was pending"):
            next(pf)
        with pytest.raises(StopIteration):     # closed by the error
            next(pf)


def test_close_while_the_copier_waits_is_prompt():
    pf = Prefetcher(_Slow(), workers=1, mode="process", depth=2, transport="shared_memory")
    t0 = time.monotonic()
    pf.close()
    assert time.monotonic() - t0 < 10
    assert not pf._copier.is_alive()
    with pytest.raises(StopIteration):
        next(pf)


def test_prefetch_bench_reports_the_step_and_the_copy():
    """eval/bench_prefetch.py (the A/B behind docs/performance.md's copy-thread row) runs."""
    from eval import bench_prefetch
    out = bench_prefetch.main(["--mb", "8", "--steps", "5", "--step-ms", "20"])
    assert out["copy_ms_per_batch"] > 0 and out["ms_per_step"] >= 20 and 0 <= out["ms_in_next"] < out["ms_per_step"]
