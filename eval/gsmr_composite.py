"""``eval.gsmr --detection-only``: GSMR-CNN's box and mask AP on a dataset without grasp
labels, by category group -- the real-object composites of :mod:`sim.composite`.

::

    python -m sim.composite --umd ../shared/datasets/UMD_i --out DIR --scenes 200 --seed 0
    python -m eval.gsmr --workdir W --data DIR --detection-only

Protocol (issue 15, "Real object appearance"):

* test images: ``data_split/test_0.txt`` (``--test-split`` overrides);
* categories: every id of ``class_names.txt``;
* one query per (image, category present): the target is the category's largest instance
  cut from the same scene (:func:`eval.gsmr_engine.make_queries`, the model's target size and
  background), the ground truth every instance of that category; no category is skipped
  for missing grasps (composites have none);
* metrics: COCO box and mask AP / AP50 / AP75 (no grasp accuracy: ``"grasps": "none"``).
  The model runs once at score 0.05 (``max_detections`` as configured); every figure is
  given at 0.05, as COCO AP is usually reported (``coco``; **the goal: box AP50 >= 50**)
  and at the protocol's 0.9 (``protocol``; ``--score-threshold`` overrides), the second by
  dropping the detections below it (:func:`eval.gsmr_engine.above_threshold`);
* groups, from ``DIR/composite.json``'s ``categories[*].in_synthetic``: ``all``,
  ``in_synthetic`` (categories the synthetic world also has) and ``not_in_synthetic``;
  without that file ``all`` only. A group's AP is COCO's: the mean over its categories'
  APs (each query is its own COCO image with one category, so a category's AP is the
  same inside a group as in ``all``). Per category: AP50, box and mask.

The composites are a test set only: a workdir whose ``config.json`` ``dataset.root`` is a
folder whose ``composite.json`` says ``test_only`` is refused (error, exit status 2), in
this mode and in the Tables I/II one.

Writes ``OUT/gsmr_composite.json`` (``detection_only: true``, data, composite seed,
``test_only``, ``thresholds``, ``groups``) and ``OUT/gsmr_composite_predictions.png``.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from pycocotools.cocoeval import COCOeval

from eval import gsmr_engine as engine
from jaxtog.data.io import DatasetError, read_json
from jaxtog.data.ocid import OCIDGrasp
from jaxtog.metrics.coco import build_coco
from jaxtog.splits import resolve_split_file

COMPOSITE_FILE = "composite.json"
DEFAULT_SPLIT = "test_0"
GOAL_BOX_AP50 = 0.5                    # issue 15: box AP50 >= 50 on the composites, at score 0.05
GROUPS = ("all", "in_synthetic", "not_in_synthetic")
STATS = ("AP", "AP50", "AP75")
IOU_TYPES = (("box", "bbox"), ("mask", "segm"))


# ----------------------------------------------------------------------- composite.json
def read_composite(root: str | Path, class_names: Sequence[str] | None = None) -> dict[str, Any] | None:
    """``root/composite.json`` checked (None when absent): a JSON object whose
    ``categories`` entries each have an ``id``, a ``name`` and a bool ``in_synthetic``;
    with ``class_names``, each id names that class."""
    path = Path(root) / COMPOSITE_FILE
    if not path.is_file():
        return None
    meta = read_json(path)
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    cats = meta.get("categories", [])
    ok = isinstance(cats, list) and all(
        isinstance(c, dict) and isinstance(c.get("id"), int) and isinstance(c.get("name"), str)
        and isinstance(c.get("in_synthetic"), bool) for c in cats)
    if not ok:
        raise DatasetError(f"{path}: 'categories' must be a list of {{id: int, name: str, in_synthetic: bool}}")
    if class_names is not None:
        for c in cats:
            if not 0 < c["id"] < len(class_names) or class_names[c["id"]] != c["name"]:
                have = class_names[c["id"]] if 0 <= c["id"] < len(class_names) else "no such class"
                raise DatasetError(f"{path}: category {c['id']} is {c['name']!r} but class_names.txt says "
                                   f"{have!r}")
    return meta


def refuse_trained_on_test_set(root: str | Path, cfg: Mapping[str, Any], workdir: str | Path) -> None:
    """A :class:`DatasetError` when ``root`` is a test-only set (``composite.json``) and
    the workdir's ``dataset.root`` is that folder: the model trained on its test set."""
    meta = read_composite(root)
    if not meta or not meta.get("test_only"):
        return
    trained = cfg.get("dataset", {}).get("root") if isinstance(cfg.get("dataset"), Mapping) else None
    if isinstance(trained, str) and trained and Path(trained).resolve() == Path(root).resolve():
        raise DatasetError(f"{Path(root) / COMPOSITE_FILE} says test_only, and {Path(workdir) / 'config.json'} "
                           f"names it as dataset.root: the model was trained on its test set; refusing")


def category_groups(class_names: Sequence[str], meta: Mapping[str, Any] | None) -> dict[str, tuple[int, ...]]:
    """Group name -> category ids: ``all`` (every class but background) and, from the
    composite's ``in_synthetic`` flags, ``in_synthetic`` / ``not_in_synthetic``."""
    every = tuple(range(1, len(class_names)))
    if meta is None:
        return {"all": every}
    flag = {c["id"]: c["in_synthetic"] for c in meta["categories"]}
    return {"all": every, "in_synthetic": tuple(c for c in every if flag.get(c) is True),
            "not_in_synthetic": tuple(c for c in every if flag.get(c) is False)}


# ----------------------------------------------------------------------- metrics
def coco_precision(ground_truth: Sequence[Any], detections: Sequence[Any], iou_type: str
                   ) -> tuple[np.ndarray, Any]:
    """COCOeval's accumulated ``precision [T, R, K, A, M]`` (-1 where a category has no
    ground truth) and its params, so any category subset's AP is a mean over ``K``."""
    coco_gt, coco_dt, _, _ = build_coco(ground_truth, detections, iou_type)
    ev = COCOeval(coco_gt, coco_dt, iou_type)
    with contextlib.redirect_stdout(io.StringIO()):     # COCOeval prints its progress
        ev.evaluate()
        ev.accumulate()
    return ev.eval["precision"], ev.params


def average_precision(precision: np.ndarray, params: Any, categories: Sequence[int],
                      iou: float | None = None) -> float:
    """COCO's AP (all areas, 100 detections) over ``categories``: the mean of the
    defined precision entries at IoU ``iou`` (None: 0.50:0.95); -1 when none is defined."""
    k = [i for i, c in enumerate(params.catIds) if c in set(categories)]
    s = precision if iou is None else precision[np.isclose(params.iouThrs, iou)]
    s = s[:, :, k, list(params.areaRngLbl).index("all"), list(params.maxDets).index(100)]
    s = s[s > -1]
    return float(s.mean()) if s.size else -1.0


def group_metrics(ground_truth: Sequence[Any], detections: Sequence[Any], groups: Mapping[str, Sequence[int]],
                  names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per group: ``{bbox: {AP, AP50, AP75}, segm: {...}, per_category_AP50: {bbox: {name:
    v}, segm: {...}}}`` (categories without a query left out of the per-category lists)."""
    out: dict[str, dict[str, Any]] = {g: {"per_category_AP50": {}} for g in groups}
    present = {int(e["category_ids"][0]) for e in ground_truth if len(e["category_ids"])}
    for _, key in IOU_TYPES:
        prec, params = coco_precision(ground_truth, detections, key)
        for g, cats in groups.items():
            out[g][key] = {"AP": average_precision(prec, params, cats),
                           "AP50": average_precision(prec, params, cats, 0.5),
                           "AP75": average_precision(prec, params, cats, 0.75)}
            out[g]["per_category_AP50"][key] = {names[c]: average_precision(prec, params, [c], 0.5)
                                                for c in cats if c in present}
    return out


def composite_summary(run: engine.EvalRun, groups: Mapping[str, Sequence[int]], names: Sequence[str],
                      thresholds: Mapping[str, float]) -> dict[str, dict[str, Any]]:
    """``groups`` JSON: per group its queries, categories and, per threshold label
    (``coco``, ``protocol``), :func:`group_metrics`."""
    cat_of = [int(e["category_ids"][0]) for e in run.ground_truth]
    out = {g: {"num_queries": sum(c in set(cats) for c in cat_of),
               "categories": {names[c]: {"id": c, "num_queries": cat_of.count(c)} for c in cats}}
           for g, cats in groups.items()}
    for label, thr in thresholds.items():
        metrics = group_metrics(run.ground_truth, engine.above_threshold(run.detections, thr), groups, names)
        for g in groups:
            out[g][label] = metrics[g]
    return out


# ----------------------------------------------------------------------- printing
def format_groups(summary: Mapping[str, Any]) -> str:
    """A table per threshold (groups x box/mask AP, AP50, AP75; percent) and one of the
    per-category AP50 at both thresholds."""
    th = summary["thresholds"]
    groups = summary["groups"]
    labels = (("coco", engine.threshold_label(th["coco"], False)),
              ("protocol", engine.threshold_label(th["protocol"], True, "image")))
    cols = [f"{kind} {s}" for kind, _ in IOU_TYPES for s in STATS]
    lines = []
    for label, words in labels:
        lines += [f"COCO AP (%), {words}:",
                  f"{'group':<17} {'queries':>7} " + " ".join(f"{c:>9}" for c in cols)]
        for g, r in groups.items():
            vals = [r[label][key][s] for _, key in IOU_TYPES for s in STATS]
            lines.append(f"{g:<17} {r['num_queries']:7d} " + " ".join(f"{engine.percent(v):>9}" for v in vals))
        lines.append("")
    lo, hi = f"{th['coco']:g}", f"{th['protocol']:g}"
    lines += [f"AP50 per category (%), score >= {lo} | >= {hi}:",
              f"{'category':<17} {'synthetic':>9} {'queries':>7} {'box@' + lo:>9} {'mask@' + lo:>9} "
              f"{'box@' + hi:>9} {'mask@' + hi:>9}"]
    inside = set(groups.get("in_synthetic", {}).get("categories", {}))
    outside = set(groups.get("not_in_synthetic", {}).get("categories", {}))
    every = groups["all"]
    for name, c in every["categories"].items():
        if not c["num_queries"]:
            continue
        syn = "yes" if name in inside else "no" if name in outside else "?"
        vals = [every[label]["per_category_AP50"][key].get(name, -1) for label in ("coco", "protocol")
                for _, key in IOU_TYPES]
        lines.append(f"{name:<17} {syn:>9} {c['num_queries']:7d} " + " ".join(f"{engine.percent(v):>9}" for v in vals))
    return "\n".join(lines)


def goal_line(summary: Mapping[str, Any]) -> str:
    v = summary["groups"]["all"]["coco"]["bbox"]["AP50"]
    verdict = "met" if v >= GOAL_BOX_AP50 else "MISSED"
    return (f"goal (issue 15): box AP50 >= {100 * GOAL_BOX_AP50:.0f} at score >= {summary['thresholds']['coco']:g}, "
            f"all categories: {engine.percent(v).strip()} -- {verdict}")


# ----------------------------------------------------------------------- the run
def evaluate(predictor: Any, reader: Any, meta: Mapping[str, Any] | None, *, score_threshold: float,
             max_images: int | None = None, batch_size: int = 16, workers: int = 4, num_examples: int = 6,
             background: str = "mean", progress: bool = True) -> tuple[dict[str, Any], engine.EvalRun]:
    """The detection-only protocol (module doc) on ``reader``; ``(summary, EvalRun)``.
    The predictor must cut at <= min(0.05, ``score_threshold``)."""
    predicted_at = float(predictor.config.detection_score_threshold)
    thresholds = {"coco": engine.COCO_SCORE_THRESHOLD, "protocol": float(score_threshold)}
    engine.check_thresholds(predicted_at, thresholds.values())
    names = reader.class_names
    groups = category_groups(names, meta)
    run = engine.predict_queries(predictor, reader, groups["all"], max_images=max_images, batch_size=batch_size,
                               workers=workers, num_examples=num_examples, background=background,
                               progress=progress, require_grasps=False)
    summary = {
        "detection_only": True, "grasps": "none",
        "num_images": run.num_images, "num_queries": len(run.ground_truth),
        "max_detections": int(predictor.config.max_detections),
        "skipped": dict(run.skips.counts),
        "thresholds": {**thresholds, "predicted_at": predicted_at,
                       "goal": f"box AP50 >= {100 * GOAL_BOX_AP50:.0f} at score >= {thresholds['coco']:g} (coco)",
                       "note": "coco: score >= 0.05, as COCO AP is usually reported; protocol: GSMR-CNN's "
                               "image-wise score threshold. One prediction; each drops the detections below it."},
        "groups": composite_summary(run, groups, names, thresholds),
        "timing": engine.timing(run, batch_size),
    }
    return summary, run


def run(args: argparse.Namespace, cfg: Mapping[str, Any], root: Path) -> dict[str, Any]:
    """``eval.gsmr --detection-only``: evaluate, write the JSON and PNG, print the tables."""
    split_name = resolve_split_file(root, args.test_split or DEFAULT_SPLIT, "validation")
    reader = OCIDGrasp(root, split_name, load_depth=False)
    meta = read_composite(root, reader.class_names)
    thr = args.score_threshold if args.score_threshold is not None else engine.PROTOCOL_SCORE_THRESHOLD["image"]
    predictor, background = engine.load_predictor(args, cfg, thr)
    t0 = time.perf_counter()
    summary, ev = evaluate(predictor, reader, meta, score_threshold=thr, max_images=args.max_images,
                           batch_size=args.batch_size, workers=args.workers, num_examples=args.examples,
                           background=background, progress=not args.no_progress)
    summary.update(workdir=str(args.workdir), step=predictor.step, data=str(root), data_split=split_name,
                   composite_seed=meta.get("seed") if meta else None,
                   test_only=bool(meta.get("test_only")) if meta else None,
                   reader_report=reader.report(), total_s=time.perf_counter() - t0)
    json_path, png = engine.write_outputs(args, "gsmr_composite", summary, ev.examples)
    print(f"GSMR-CNN detection-only evaluation: {summary['num_queries']} queries from {summary['num_images']} "
          f"images, {len(summary['groups']['all']['categories'])} categories, max {summary['max_detections']} "
          f"detections, predicted at score {summary['thresholds']['predicted_at']:g}; no grasp metrics")
    print(f"model: {args.workdir} step {predictor.step}; data: {root} ({split_name})"
          + (f", composite seed {summary['composite_seed']}" if meta else ", no composite.json: group 'all' only"))
    print()
    print(format_groups(summary))
    print()
    print(goal_line(summary))
    if ev.skips.total:
        print(f"queries: {ev.skips.report()}")
    print(f"wrote {json_path}" + (f" and {png}" if png else ""))
    return summary
