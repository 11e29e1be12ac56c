"""Batches computed ahead of the training loop: in worker processes, threads or inline.

:class:`Prefetcher` iterates ``(k, batch, skips)`` in order for any :class:`BatchSource`
(``spec()`` and ``fill(k, out)``; batch ``k`` depends only on ``k``), so every mode and
worker count yields the same batches. In process mode the workers write into
shared-memory slots; a slot's batch is copied out before the slot is refilled. That copy
(tens of MB a batch) runs in the prefetcher's own thread, ahead of the caller, so the
training thread only takes a finished batch (numpy copies release the GIL).
"""
from __future__ import annotations

import multiprocessing as mp
import queue
import shutil
import threading
import time
import traceback
from concurrent import futures
from multiprocessing import shared_memory
from typing import Iterator, Mapping, Protocol

import numpy as np


class BatchSource(Protocol):
    def spec(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]: ...
    def fill(self, k: int, out: Mapping[str, np.ndarray]) -> dict[str, int]: ...


def _alloc(spec) -> dict[str, np.ndarray]:
    return {name: np.zeros(shape, dtype) for name, (shape, dtype) in spec.items()}


def _slot_views(buf, spec) -> dict[str, np.ndarray]:
    views, off = {}, 0
    for name, (shape, dtype) in spec.items():
        n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        views[name] = np.ndarray(shape, dtype, buffer=buf, offset=off)
        off += -(-n // 64) * 64                # 64-byte aligned fields
    return views


def _slot_bytes(spec) -> int:
    return sum(-(-int(np.prod(s, dtype=np.int64)) * d.itemsize // 64) * 64 for s, d in spec.values())


def _worker_main(source: BatchSource, spec, shm_names, tasks, results) -> None:
    """Worker process: fill batches into shared-memory slots (or send them pickled)."""
    shms = [shared_memory.SharedMemory(name=n) for n in shm_names]
    views = [_slot_views(s.buf, spec) for s in shms]
    try:
        while True:
            item = tasks.get()
            if item is None:
                return
            k, slot = item
            try:
                out = views[slot] if slot is not None else _alloc(spec)
                skips = source.fill(k, out)
                results.put((k, slot, skips, None, None if slot is not None else out))
            except BaseException:  # noqa: BLE001 -- sent to the parent, which raises it
                results.put((k, slot, None, traceback.format_exc(), None))
    finally:
        del views
        for s in shms:
            s.close()


class Prefetcher:
    """Iterates ``(k, batch, skips)`` for ``k = start, start + 1, ...`` in order, computing
    up to ``depth`` batches ahead.

    Modes: ``workers == 0`` computes in the caller's thread; ``mode="thread"`` uses a
    thread pool (cv2 and numpy release the GIL for the heavy parts); ``mode="process"``
    uses ``workers`` spawned processes (spawn, not fork: the parent runs JAX threads)
    writing into shared-memory slots, or sending pickled batches when ``/dev/shm`` is too
    small for the slots (``transport="auto"``; or force "shared_memory" / "pickle"). Batches are the same in every mode (each depends only on k).
    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, source: BatchSource, start: int = 0, workers: int = 0,
                 mode: str = "process", depth: int | None = None, timeout_s: float = 900.0,
                 transport: str = "auto"):
        if mode not in ("process", "thread"):
            raise ValueError(f"prefetch mode must be 'process' or 'thread', got {mode!r}")
        if transport not in ("auto", "shared_memory", "pickle"):
            raise ValueError(f"prefetch transport must be auto|shared_memory|pickle, got {transport!r}")
        self._want_transport = transport
        self.source, self.spec = source, source.spec()
        self.workers, self.mode = int(workers), mode
        self.depth = int(depth or max(2, 2 * self.workers))
        self.timeout_s = timeout_s
        self._next = int(start)
        self._submitted = int(start)
        self._closed = False
        self.transport = "inline"
        self.copy_s = 0.0     # seconds spent copying batches out of shared-memory slots (process mode)
        self._copier: threading.Thread | None = None
        if self.workers > 0 and mode == "thread":
            self.transport = "thread"
            self._pool = futures.ThreadPoolExecutor(self.workers, thread_name_prefix="data")
            self._futures: dict[int, futures.Future] = {}
            for _ in range(self.depth):
                self._submit_thread()
        elif self.workers > 0:
            self._start_processes()

    # ------------------------------------------------------------------ threads
    def _submit_thread(self) -> None:
        k = self._submitted
        self._futures[k] = self._pool.submit(self._fill_fresh, k)
        self._submitted += 1

    def _fill_fresh(self, k: int):
        out = _alloc(self.spec)
        return out, self.source.fill(k, out)

    # ------------------------------------------------------------------ processes
    def _start_processes(self) -> None:
        need = _slot_bytes(self.spec) * self.depth
        try:
            free = shutil.disk_usage("/dev/shm").free
        except OSError:
            free = 0
        self._shms = []
        fits = free > 1.2 * need + (64 << 20)
        if self._want_transport == "shared_memory" and not fits:
            raise RuntimeError(f"/dev/shm has {free >> 20} MiB free, the prefetch slots need {need >> 20} MiB")
        if self._want_transport != "pickle" and fits:
            self._shms = [shared_memory.SharedMemory(create=True, size=max(1, _slot_bytes(self.spec)))
                          for _ in range(self.depth)]
            self.transport = "shared_memory"
        else:
            self.transport = "pickle"      # e.g. a container with a 64 MB /dev/shm
        self._views = [_slot_views(s.buf, self.spec) for s in self._shms]
        ctx = mp.get_context("spawn")
        self._tasks, self._results = ctx.Queue(), ctx.Queue()
        self._procs = [ctx.Process(target=_worker_main, daemon=True, name=f"data-worker-{i}",
                                   args=(self.source, self.spec, [s.name for s in self._shms],
                                         self._tasks, self._results))
                       for i in range(self.workers)]
        for p in self._procs:
            p.start()
        self._free = list(range(self.depth)) if self._shms else []
        self._done: dict[int, tuple] = {}
        for _ in range(self.depth):
            self._submit_process()
        if self._shms:
            # One finished batch waits ahead of the caller; the copier holds one more in hand.
            self._ready: queue.Queue = queue.Queue()
            self._room = threading.Semaphore(1)
            self._stop = threading.Event()
            self._copier = threading.Thread(target=self._copy_ahead, args=(self._next,),
                                            name="prefetch-copy", daemon=True)
            self._copier.start()

    def _copy_ahead(self, k: int) -> None:
        """Copier thread: batch k out of its slot, the slot back to the workers, k + 1 next.

        A copy, because the slot is refilled at once and a CPU ``jax.device_put`` may alias
        host memory. The only thread that touches the task/result queues and the slots while
        it runs; an error is handed to the caller as the item of the batch it was for."""
        while not self._stop.is_set():
            if not self._room.acquire(timeout=0.1):
                continue
            try:
                slot, skips, payload = self._wait_process(k)
                if slot is not None:
                    t0 = time.perf_counter()
                    batch = {name: v.copy() for name, v in self._views[slot].items()}
                    self.copy_s += time.perf_counter() - t0
                    self._free.append(slot)
                else:
                    batch = payload
                self._submit_process()
            except _Stopped:
                return
            except BaseException as e:  # noqa: BLE001 -- raised in the caller's next()
                self._ready.put((k, None, None, e))
                return
            self._ready.put((k, batch, skips, None))
            k += 1

    @property
    def ready_ahead(self) -> int:
        """Batches already copied out of their slots and waiting for the caller (process mode)."""
        return self._ready.qsize() if self._copier is not None else 0

    def _submit_process(self) -> None:
        slot = self._free.pop() if self._shms else None
        self._tasks.put((self._submitted, slot))
        self._submitted += 1

    def _wait_process(self, k: int) -> tuple:
        # Raises without closing: it runs in the copier thread, and the caller's next() closes.
        waited = 0.0
        while k not in self._done:
            try:
                kk, slot, skips, err, payload = self._results.get(timeout=1.0)
            except queue.Empty:
                if self._copier is not None and self._stop.is_set():
                    raise _Stopped
                waited += 1.0
                dead = [p.name for p in self._procs if not p.is_alive()]
                if dead:
                    raise RuntimeError(f"data worker(s) {dead} died (out of memory?) "
                                       f"while batch {k} was pending")
                if waited > self.timeout_s:
                    raise RuntimeError(f"batch {k} not ready after {self.timeout_s:.0f} s")
                continue
            if err is not None:
                raise RuntimeError(f"data worker failed on batch {kk}:\n{err}")
            self._done[kk] = (slot, skips, payload)
        return self._done.pop(k)

    # ------------------------------------------------------------------ iteration
    def __iter__(self) -> Iterator[tuple[int, dict[str, np.ndarray], dict[str, int]]]:
        return self

    def __next__(self) -> tuple[int, dict[str, np.ndarray], dict[str, int]]:
        if self._closed:
            raise StopIteration
        k = self._next
        if self.transport == "inline":
            batch, skips = self._fill_fresh(k)
        elif self.transport == "thread":
            batch, skips = self._futures.pop(k).result()
            self._submit_thread()
        elif self._copier is not None:
            kk, batch, skips, err = self._take_ready(k)
            if err is not None:
                self.close()
                raise err
            assert kk == k, (kk, k)
            self._room.release()
        else:       # pickled batches: already the caller's own arrays
            try:
                slot, skips, batch = self._wait_process(k)
            except RuntimeError:
                self.close()
                raise
            self._submit_process()
        self._next = k + 1
        return k, batch, skips

    def _take_ready(self, k: int) -> tuple:
        while True:
            try:
                return self._ready.get(timeout=1.0)
            except queue.Empty:
                if not self._copier.is_alive() and self._ready.empty():
                    self.close()
                    raise RuntimeError(f"the prefetch copy thread stopped while batch {k} was pending")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._copier is not None:
            # Stop the copier before the slots go away: it may be reading one.
            self._stop.set()
            if threading.current_thread() is not self._copier:
                self._copier.join(timeout=10)
        if self.transport == "thread":
            for f in self._futures.values():
                f.cancel()
            self._pool.shutdown(wait=True, cancel_futures=True)
        elif self.transport in ("shared_memory", "pickle"):
            for _ in self._procs:
                self._tasks.put(None)
            # Drain results while the workers stop: a process whose queued (pickled) batch
            # was never read cannot exit.
            deadline = time.monotonic() + 10
            while any(p.is_alive() for p in self._procs) and time.monotonic() < deadline:
                try:
                    self._results.get(timeout=0.05)
                except queue.Empty:
                    pass
            for p in self._procs:
                if p.is_alive():
                    p.terminate()
                p.join(timeout=5)
            self._views = []
            for s in self._shms:
                s.close()
                s.unlink()
            self._tasks.close()
            self._results.close()

    def __enter__(self) -> "Prefetcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 -- interpreter shutdown
            pass


class _Stopped(Exception):
    """The copier thread was told to stop (close()) while it waited for a batch."""


__all__ = ["BatchSource", "Prefetcher"]
