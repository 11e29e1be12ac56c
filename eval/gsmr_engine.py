"""The evaluation engine shared by :mod:`eval.gsmr` (Tables I/II, ``python -m eval.gsmr``)
and :mod:`eval.gsmr_composite` (``--detection-only``): queries, the prediction loop,
score thresholds, timing, the predictor of a workdir and the output files.

* :func:`make_queries`: one :class:`Query` per (test image, evaluated category present):
  the category's largest instance cut from the same scene as the target
  (:func:`jaxtog.data.targets.cut_target`, deterministic), every instance of it as ground truth;
* :func:`predict_queries` / :func:`run_evaluation`: every query through
  :meth:`jaxtog.predict.GSMRPredictor.dispatch` in fixed-size batches (the device works on
  batch k while the host reads images and encodes batch k - 1); masks travel bit-packed and
  are kept as RLE (:class:`CompactEntry`), so memory stays small; an :class:`EvalRun`;
* :func:`above_threshold` / :func:`check_thresholds`: the tables at several score cuts from
  one prediction made at the lowest;
* :func:`load_predictor` / :func:`write_outputs`: a workdir's predictor and
  ``OUT/<stem>.json`` + ``OUT/<stem>_predictions.png``.

The command lines and their tables live in the two modules above; nothing here prints.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import sys
import time
from concurrent import futures
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np
from pycocotools import mask as mask_utils

from jaxtog.configs import ConfigError
from jaxtog.data.io import DatasetError
from jaxtog.data.schema import Sample, SkipCounter
from jaxtog.data.targets import cut_target

PROTOCOL_SCORE_THRESHOLD = {"image": 0.9, "object": 0.7}
COCO_SCORE_THRESHOLD = 0.05            # the floor COCO AP is usually reported at
SKIP_MISSING_GRASPS = "category has an instance without grasps (GSMR-CNN skips it)"
SKIP_NO_CATEGORY = "image has no evaluated category"


# ----------------------------------------------------------------------- compact entries
def encode_masks(masks: np.ndarray) -> list[dict]:
    """``[N, H, W] bool`` -> N COCO RLEs."""
    if masks.shape[0] == 0:
        return []
    return mask_utils.encode(np.asfortranarray(masks.transpose(1, 2, 0).astype(np.uint8)))


class CompactEntry(Mapping):
    """A ground-truth or detection entry for ``coco_evaluate`` whose ``masks`` are held
    as RLE and decoded only when read, so thousands of queries fit in memory."""

    def __init__(self, fields: Mapping[str, np.ndarray], masks: np.ndarray):
        self._fields = dict(fields)
        self._rles = encode_masks(np.asarray(masks, bool))
        self.height, self.width = int(masks.shape[1]), int(masks.shape[2])

    def select(self, rows: np.ndarray) -> "CompactEntry":
        """The entry restricted to ``rows`` (indices or a bool mask over its N rows);
        the masks stay encoded."""
        idx = np.flatnonzero(rows) if np.asarray(rows).dtype == bool else np.asarray(rows, np.int64)
        out = object.__new__(CompactEntry)
        out._fields = {k: np.asarray(v)[idx] for k, v in self._fields.items()}
        out._rles = [self._rles[i] for i in idx]
        out.height, out.width = self.height, self.width
        return out

    def _masks(self) -> np.ndarray:
        if not self._rles:
            return np.zeros((0, self.height, self.width), bool)
        return mask_utils.decode(self._rles).transpose(2, 0, 1).astype(bool)

    def __getitem__(self, key: str):
        if key == "masks":
            return self._masks()
        if key == "height":
            return self.height
        if key == "width":
            return self.width
        return self._fields[key]

    def __iter__(self) -> Iterator[str]:
        return iter([*self._fields, "masks", "height", "width"])

    def __len__(self) -> int:
        return len(self._fields) + 3


# ----------------------------------------------------------------------- queries
@dataclasses.dataclass
class Query:
    """One evaluation query: a scene, the target image of one category, its ground truth."""

    sample_index: int
    category: int
    name: str
    scene: np.ndarray              # [H, W, 3] uint8
    target: np.ndarray             # [T, T, 3] uint8
    gt_boxes: np.ndarray           # [G, 4]
    gt_masks: np.ndarray           # [G, H, W] bool
    gt_grasps: np.ndarray          # [G, K, 5]
    gt_grasp_valid: np.ndarray     # [G, K]

    def ground_truth(self) -> CompactEntry:
        g = len(self.gt_boxes)
        return CompactEntry({"boxes": self.gt_boxes, "category_ids": np.full(g, self.category, np.int64),
                             "grasps": self.gt_grasps, "grasp_valid": self.gt_grasp_valid}, self.gt_masks)


def make_queries(sample: Sample, index: int, categories: Iterable[int], target_size: int,
                 background: str, skips: SkipCounter, require_grasps: bool = True) -> list[Query]:
    """The queries of one test image (one per evaluated category present in it).

    ``require_grasps``: skip (and count) a category with an instance that has no grasp,
    as GSMR-CNN does; off for detection-only datasets (no grasp labels at all)."""
    where = str(sample.meta.get("path", f"sample {index}"))
    if sample.masks is None:
        raise ValueError(f"{where}: evaluation needs instance masks")
    wanted = set(int(c) for c in categories)
    present = sorted(set(int(c) for c in sample.category_ids) & wanted)
    if not present:
        skips.skip(SKIP_NO_CATEGORY, where)
        return []
    out = []
    for c in present:
        idx = np.flatnonzero(sample.category_ids == c)
        if require_grasps and not all(sample.grasp_valid[i].any() for i in idx):
            skips.skip(SKIP_MISSING_GRASPS, f"{where} category {c}")
            continue
        areas = sample.masks[idx].reshape(len(idx), -1).sum(1)
        t = int(idx[int(np.argmax(areas))])            # largest instance: deterministic target
        target = cut_target(sample.image, sample.masks[t], sample.boxes[t], target_size, background)
        out.append(Query(sample_index=index, category=c, name=sample.category_names[t],
                         scene=sample.image, target=target, gt_boxes=sample.boxes[idx].astype(np.float32),
                         gt_masks=sample.masks[idx], gt_grasps=sample.grasps[idx].astype(np.float32),
                         gt_grasp_valid=sample.grasp_valid[idx]))
    return out


def read_ahead(reader: Any, indices: Sequence[int], workers: int) -> Iterator[tuple[int, Sample]]:
    """``(index, reader[index])`` in order, reading up to ``2 * workers`` images ahead."""
    if workers <= 0:
        for i in indices:
            yield i, reader[i]
        return
    with futures.ThreadPoolExecutor(workers, thread_name_prefix="eval-read") as pool:
        window: collections.deque = collections.deque()
        it = iter(indices)
        for i in it:
            window.append((i, pool.submit(reader.__getitem__, i)))
            if len(window) >= 2 * workers:
                break
        while window:
            i, fut = window.popleft()
            nxt = next(it, None)
            if nxt is not None:
                window.append((nxt, pool.submit(reader.__getitem__, nxt)))
            yield i, fut.result()


# ----------------------------------------------------------------------- the run
@dataclasses.dataclass
class EvalRun:
    ground_truth: list[CompactEntry]
    detections: list[CompactEntry]
    examples: list[tuple[Query, dict[str, np.ndarray]]]
    skips: SkipCounter
    num_images: int
    predict_seconds: float          # wall time from the first batch's result to the end
    first_batch_seconds: float      # first dispatch to its result (compile included)


def _detection_entry(out: Mapping[str, np.ndarray], j: int, category: int, width: int
                     ) -> tuple[CompactEntry, dict[str, np.ndarray]]:
    from jaxtog.predict import unpack_masks
    n = int(out["num_valid"][j])
    masks = unpack_masks(out["masks_packed"][j, :n], width)
    det = {"boxes": out["boxes"][j, :n], "scores": out["scores"][j, :n],
           "grasps": out["grasps"][j, :n], "category_ids": np.full(n, category, np.int64)}
    return CompactEntry(det, masks), {**det, "masks": masks}


def run_evaluation(predictor: Any, reader: Any, indices: Sequence[int], categories: Sequence[int],
                   batch_size: int = 16, workers: int = 4, num_examples: int = 6,
                   background: str = "mean", progress: bool = True, require_grasps: bool = True) -> EvalRun:
    """Predict every query of ``reader[indices]``; ground truth and detections in order
    (``require_grasps`` as in :func:`make_queries`).

    Batches have a fixed size (the last one is padded with copies and the copies
    dropped) and one scene size each, so the model compiles once per size."""
    gts: list[CompactEntry] = []
    dets: list[CompactEntry] = []
    examples: list[tuple[Query, dict]] = []
    skips = SkipCounter()
    pick = set(np.asarray(indices)[np.unique(np.linspace(0, len(indices) - 1, num_examples).astype(int))].tolist()) \
        if len(indices) and num_examples > 0 else set()
    shown: set[int] = set()
    pending: dict[tuple[int, int], list[Query]] = {}
    inflight: collections.deque = collections.deque()
    clock: dict[str, float] = {}

    def collect(handle, queries: list[Query], t0: float) -> None:
        out = handle.result()
        if "first_done" not in clock:       # the first batch includes the compile
            clock["first_done"] = time.perf_counter()
            clock["first"] = clock["first_done"] - t0
        for j, q in enumerate(queries):
            entry, full = _detection_entry(out, j, q.category, q.scene.shape[1])
            gts.append(q.ground_truth())
            dets.append(entry)
            if q.sample_index in pick and q.sample_index not in shown:
                shown.add(q.sample_index)
                examples.append((q, full))

    def launch(queries: list[Query]) -> None:
        real = list(queries)
        padded = real + [real[-1]] * (batch_size - len(real))
        t0 = time.perf_counter()
        handle = predictor.dispatch([q.scene for q in padded], [q.target for q in padded], packed_masks=True)
        inflight.append((handle, real, t0))
        while len(inflight) > 1:            # keep one batch on the device while we encode
            collect(*inflight.popleft())

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(indices), unit="img", desc="eval", dynamic_ncols=True,
                   mininterval=0.5 if sys.stderr.isatty() else 30.0)
    try:
        for index, sample in read_ahead(reader, indices, workers):
            for q in make_queries(sample, index, categories, predictor.target_size, background, skips,
                                  require_grasps):
                bucket = pending.setdefault(q.scene.shape[:2], [])
                bucket.append(q)
                if len(bucket) == batch_size:
                    launch(pending.pop(q.scene.shape[:2]))
            if bar is not None:
                bar.update(1)
        for key in list(pending):
            launch(pending.pop(key))
        while inflight:
            collect(*inflight.popleft())
        clock["end"] = time.perf_counter()
    finally:
        if bar is not None:
            bar.close()
    steady = clock["end"] - clock["first_done"] if "first_done" in clock else 0.0
    return EvalRun(gts, dets, examples, skips, len(indices), steady, clock.get("first", 0.0))


def above_threshold(detections: Sequence[CompactEntry], threshold: float) -> list[CompactEntry]:
    """Each entry without its detections scoring below ``threshold``. Equal to having
    predicted at ``threshold``: detections are thresholded, then greedy NMS, then the top
    ``max_detections`` by score, and dropping low scores changes none of the higher ones."""
    return [d.select(np.asarray(d["scores"]) >= threshold) for d in detections]


def check_thresholds(predicted_at: float, thresholds: Iterable[float]) -> None:
    """A threshold below the predictor's own cut cannot be had by filtering."""
    low = [t for t in thresholds if t < predicted_at]
    if low:
        raise ConfigError(f"cannot report score threshold(s) {low}: the predictor keeps only detections "
                          f"scoring >= {predicted_at}; build it with score_threshold <= {min(low)}")


def predict_queries(predictor: Any, reader: Any, categories: Sequence[int], *, max_images: int | None = None,
                    batch_size: int = 16, workers: int = 4, num_examples: int = 6, background: str = "mean",
                    progress: bool = True, require_grasps: bool = True) -> EvalRun:
    """:func:`run_evaluation` over the first ``max_images`` images (default all); no
    image or no query at all is a :class:`DatasetError`."""
    indices = list(range(len(reader)))[:max_images] if max_images else list(range(len(reader)))
    if not indices:
        raise DatasetError(f"{getattr(reader, 'split_file', 'the test split')}: no images to evaluate")
    run = run_evaluation(predictor, reader, indices, categories, batch_size, workers, num_examples,
                         background, progress, require_grasps)
    if not run.ground_truth:
        raise DatasetError(f"no evaluation query: {run.skips.report()}")
    return run


def timing(run: EvalRun, batch_size: int) -> dict[str, Any]:
    """The JSON's ``timing``: first batch (compile included), the rest, queries/s after it."""
    n_q = len(run.ground_truth)
    return {"first_batch_s": run.first_batch_seconds, "predict_s": run.predict_seconds,
            # steady state: reading, model and encoding together
            "queries_per_s_after_first_batch":
                (n_q - min(batch_size, n_q)) / run.predict_seconds if run.predict_seconds > 0 else None,
            "batch_size": batch_size}


# ----------------------------------------------------------------------- text
def percent(v: float) -> str:
    """A metric in [0, 1] as a 5-wide percent; ``'-'`` where COCO leaves it undefined (< 0)."""
    return "    -" if v is None or v < 0 else f"{100 * v:5.1f}"


def threshold_label(threshold: float, protocol: bool, split: str | None = None) -> str:
    """What a table's score threshold is, in words (``protocol``: the protocol's cut,
    GSMR-CNN's own for ``split`` unless ``--score-threshold`` changed it)."""
    if not protocol:
        return f"score >= {threshold:g} (as COCO AP is usually reported)"
    if split and threshold == PROTOCOL_SCORE_THRESHOLD.get(split):
        return f"score >= {threshold:g} (GSMR-CNN's {split}-wise threshold)"
    return f"score >= {threshold:g} (the protocol threshold set by --score-threshold)"


# ----------------------------------------------------------------------- pictures
def draw_query(query: Query, det: Mapping[str, np.ndarray], min_side: int = 320) -> np.ndarray:
    """Predicted masks, boxes (with scores) and grasps on the scene, ground-truth boxes
    in white (:func:`eval.predict.draw_detections`), the target image in a column on
    the right."""
    import cv2
    from eval.predict import draw_detections
    from jaxtog import viz
    img = draw_detections(query.scene, det, min_side, gt_boxes=query.gt_boxes)
    viz.put_label(img, f"{query.name}: {len(det['scores'])} det / {len(query.gt_boxes)} gt",
                  (2, img.shape[0] - 16))
    side = max(16, img.shape[0] // 3)
    column = np.full((img.shape[0], side + 4, 3), 255, np.uint8)
    column[2:side + 2, 2:side + 2] = cv2.resize(query.target, (side, side), interpolation=cv2.INTER_AREA)
    return np.concatenate([img, column], axis=1)


def save_examples(path: Path, examples: Sequence[tuple[Query, Mapping]]) -> Path | None:
    """A grid of :func:`draw_query` pictures at ``path`` (None, and no file, without examples)."""
    from jaxtog import viz
    if not examples:
        return None
    return viz.save_image(path, viz.make_grid([draw_query(q, d) for q, d in examples], cols=3))


# ----------------------------------------------------------------------- workdir in, files out
def config_section(cfg: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    """``cfg[name]`` of a workdir's ``config.json`` when it is a mapping, else ``{}``."""
    d = cfg.get(name)
    return d if isinstance(d, Mapping) else {}


def load_predictor(args: argparse.Namespace, cfg: Mapping[str, Any], threshold: float) -> tuple[Any, str]:
    """``(predictor cutting at min(0.05, threshold), target background)`` of the workdir."""
    from jaxtog.predict import GSMRPredictor
    background = config_section(cfg, "data").get("target_background", "mean")
    predictor = GSMRPredictor.from_workdir(args.workdir, step=args.step,
                                           score_threshold=min(COCO_SCORE_THRESHOLD, threshold),
                                           target_background=background)
    return predictor, background


def write_outputs(args: argparse.Namespace, stem: str, summary: Mapping[str, Any],
                  examples: Sequence[tuple[Query, Mapping]]) -> tuple[Path, Path | None]:
    """``OUT/<stem>.json`` and ``OUT/<stem>_predictions.png`` (OUT: ``--out`` or WORKDIR/eval)."""
    out = Path(args.out) if args.out else Path(args.workdir) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / f"{stem}.json"
    json_path.write_text(json.dumps(summary, indent=2, sort_keys=True))
    return json_path, save_examples(out / f"{stem}_predictions.png", examples)
