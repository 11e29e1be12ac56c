"""Decode a dataset once, then serve its samples from a memory-mapped file.

Why: a GSMR-CNN training example costs ~25 ms of CPU on the host, and ~83 % of it is the
reader (PNG decode, rectangle parsing, label search) -- work that gives the same result
every epoch. A recipe run reads each image ~30 times (5,500 steps x 32 over 6,000 images),
so the GPU waited on input 19-29 % of the time (docs/performance.md). :class:`DecodedSamples`
reads every sample once, in parallel, into part files of compact records (instance masks
bit-packed), and then each ``__getitem__`` is an unpickle and an unpack from the page cache,
which all data-worker processes share.

The samples are the reader's, bit for bit (tests/test_sample_cache.py), so what a model
learns does not change. An unreadable sample is recorded as its error and raised again as
the same :class:`jaxtog.data.io.DatasetError` on every read, so the batch pipeline still
counts it as a skip; the reader's own skip and note counters are filled by the build (each
item once, as :class:`jaxtog.data.io.ItemReader` counts them), so ``report()`` is the
reader's report.

The cache is a run's scratch: :func:`decoded_samples` builds it in a folder the caller owns
(``train/loop.py`` uses ``<workdir>/decoded-p<process index>``) and the caller deletes it when training ends;
a resumed run builds it again (one parallel pass over the data, seconds on 16 cores).
"""
from __future__ import annotations

import concurrent.futures as futures
import dataclasses
import multiprocessing
import pickle
import shutil
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from jaxtog.data.io import DatasetError
from jaxtog.data.schema import Sample, SkipCounter

FORMAT_VERSION = 1
IMAGES_PER_PROCESS = 200
_ERROR, _SAMPLE = 0, 1
_MASK_FIELDS = ("masks", "affordance_masks")


def pack_sample(sample: Sample) -> bytes:
    """One record: every field of the sample, its boolean mask stacks bit-packed."""
    fields = {f.name: getattr(sample, f.name) for f in dataclasses.fields(Sample)}
    for f in _MASK_FIELDS:
        m = fields[f]
        if m is not None:
            flat = m.reshape(m.shape[0], int(np.prod(m.shape[1:], dtype=np.int64)))   # N may be 0
            fields[f] = (m.shape, np.packbits(flat, axis=1))
    return pickle.dumps((_SAMPLE, fields), protocol=5)


def unpack_record(record: bytes | memoryview, where: str) -> Sample:
    """The :class:`Sample` of one record; a recorded read error is raised again."""
    kind, payload = pickle.loads(record)
    if kind == _ERROR:
        raise payload if isinstance(payload, DatasetError) else DatasetError(f"{where}: {payload}")
    fields = dict(payload)
    for f in _MASK_FIELDS:
        if fields[f] is not None:
            shape, bits = fields[f]
            n = int(np.prod(shape[1:], dtype=np.int64))
            fields[f] = np.unpackbits(bits, axis=1, count=n).view(bool).reshape(shape)
    return Sample(**fields)


def _error_record(e: DatasetError) -> bytes:
    try:
        return pickle.dumps((_ERROR, e), protocol=5)
    except Exception:                                   # an exception that does not pickle: its text
        return pickle.dumps((_ERROR, str(e)), protocol=5)


def _has_counters(reader: Any) -> bool:
    """Whether ``reader`` keeps :class:`jaxtog.data.io.ItemReader`'s skip/note counters."""
    return hasattr(reader, "skips") and hasattr(reader, "notes") and hasattr(reader, "_counted")


def _counters(reader: Any) -> dict | None:
    """The reader's skip/note counters as plain dicts (None for a reader without them)."""
    if not _has_counters(reader):
        return None
    return {"skips": (dict(reader.skips.counts), dict(reader.skips.examples)),
            "notes": (dict(reader.notes.counts), dict(reader.notes.examples)),
            "counted": set(reader._counted)}


def _merge_counters(reader: Any, got: dict | None) -> None:
    if got is None or not _has_counters(reader):
        return
    for name in ("skips", "notes"):
        mine = getattr(reader, name)
        counts, examples = got[name]
        for reason, n in counts.items():
            mine.counts[reason] = mine.counts.get(reason, 0) + n
            mine.examples.setdefault(reason, examples[reason])
    reader._counted |= got["counted"]


def _write_part(reader: Any, indices: Sequence[int], path: str) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """Read ``reader[i]`` for ``indices`` into the part file ``path``; returns (offsets,
    lengths, the reader's counters for these reads)."""
    offsets, lengths = np.zeros(len(indices), np.int64), np.zeros(len(indices), np.int64)
    if _has_counters(reader):
        # Count only these reads; items the caller's reader already counted stay uncounted
        # (_counted is kept), as ItemReader itself counts each item once.
        reader.skips, reader.notes = SkipCounter(), SkipCounter()
    pos = 0
    with open(path, "wb") as f:
        for j, i in enumerate(indices):
            try:
                rec = pack_sample(reader[int(i)])
            except DatasetError as e:
                rec = _error_record(e)
            f.write(rec)
            offsets[j], lengths[j] = pos, len(rec)
            pos += len(rec)
    return offsets, lengths, _counters(reader)


class DecodedSamples:
    """A read-only ``SampleSource`` over ``folder``'s records (built by :func:`decoded_samples`).

    Picklable: a data-worker process receives the index table and opens the part files
    (memory-mapped) on its first read.
    """

    def __init__(self, folder: str | Path, reader: Any = None):
        self.folder = Path(folder)
        table = np.load(self.folder / "index.npz")
        if int(table["version"]) != FORMAT_VERSION:
            raise ValueError(f"{self.folder}: decoded-sample cache format {int(table['version'])}, "
                             f"this code reads {FORMAT_VERSION}; delete the folder to rebuild it")
        self.part, self.offset, self.length = table["part"], table["offset"], table["length"]
        self.num_parts = int(table["num_parts"])
        self.reader = reader
        self._maps: list[np.memmap] | None = None

    def __len__(self) -> int:
        return int(self.part.shape[0])

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_maps"] = None                           # re-opened in the receiving process
        return state

    def _open(self) -> list[np.memmap]:
        if self._maps is None:
            self._maps = [np.memmap(self.folder / f"part-{k:03d}.bin", np.uint8, "r")
                          if (self.folder / f"part-{k:03d}.bin").stat().st_size else np.zeros(0, np.uint8)
                          for k in range(self.num_parts)]
        return self._maps

    def __getitem__(self, index: int) -> Sample:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"index {index} outside a decoded cache of {n} samples ({self.folder})")
        index %= n
        m = self._open()[int(self.part[index])]
        o, ln = int(self.offset[index]), int(self.length[index])
        return unpack_record(memoryview(m)[o:o + ln], f"{self.folder} sample {index}")

    def report(self) -> str:
        """The reader's report (its counters were filled by the build)."""
        if self.reader is not None and hasattr(self.reader, "report"):
            return self.reader.report()
        return f"decoded cache {self.folder}: {len(self)} samples"


def decoded_samples(reader: Any, folder: str | Path, workers: int = 0,
                    log=print) -> DecodedSamples:
    """Read every ``reader[i]`` once into ``folder`` (replacing what is there) and return
    the :class:`DecodedSamples` over it. ``workers`` > 0 reads in up to that many spawned
    processes, one per :data:`IMAGES_PER_PROCESS` images at most (``reader`` must pickle);
    the reader's skip counters are filled either way.

    Args:
      reader: a ``SampleSource`` (``len`` and ``[i] -> Sample``; a
        :class:`jaxtog.data.io.ItemReader` also gets its counters filled).
      folder: scratch folder, created; removed first if it exists.
      workers: processes for the build (0: this process).
    """
    folder = Path(folder)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    n = len(reader)
    t0 = time.perf_counter()
    # A spawned process costs seconds to start (imports), ~100 images' reading: give each
    # at least IMAGES_PER_PROCESS images, and read small sets in this process.
    num_parts = max(1, min(int(workers), -(-n // IMAGES_PER_PROCESS)))
    chunks = np.array_split(np.arange(n), num_parts)
    paths = [str(folder / f"part-{k:03d}.bin") for k in range(num_parts)]
    if num_parts > 1:
        ctx = multiprocessing.get_context("spawn")      # the parent may run JAX threads
        with futures.ProcessPoolExecutor(num_parts, mp_context=ctx) as pool:
            results = list(pool.map(_write_part, [reader] * num_parts, chunks, paths))
    else:
        kept = (reader.skips, reader.notes) if _has_counters(reader) else None
        results = [_write_part(reader, chunks[0], paths[0])]
        if kept is not None:                            # _write_part counted afresh: put back the totals
            reader.skips, reader.notes = kept
    part = np.zeros(n, np.int32)
    offset, length = np.zeros(n, np.int64), np.zeros(n, np.int64)
    for k, (chunk, (off, ln, counters)) in enumerate(zip(chunks, results)):
        part[chunk], offset[chunk], length[chunk] = k, off, ln
        _merge_counters(reader, counters)
    np.savez(folder / "index.npz", version=FORMAT_VERSION, num_parts=num_parts, part=part,
             offset=offset, length=length)
    size = int(length.sum())
    if log is not None:
        log(f"decoded {n} samples once into {folder} ({size / 2**30:.2f} GiB, "
            f"{time.perf_counter() - t0:.1f} s, {num_parts} process(es))")
    return DecodedSamples(folder, reader)
