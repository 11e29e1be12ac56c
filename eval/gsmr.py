"""GSMR-CNN's Tables I (COCO AP/AR, box and mask) and II (grasp accuracy) on a test split.

::

    python -m eval.gsmr --workdir runs/gsmr_image --split image
    python -m eval.gsmr --workdir runs/gsmr_object --split object --data /data/OCID_grasp

Protocol (that of ``evaluate_dataset`` in GSMR-CNN's public code,
valerija-h/grasping_siamese_mask_rcnn):

* test images: the split's validation images (``data_split/validation_0.txt``;
  object-wise ``objectwise_validation_0.txt`` where the dataset has it, as synthetic
  datasets do: scenes made of held-out categories only, none of them trained on;
  :func:`jaxtog.splits.resolve_split_file`);
* categories (:func:`jaxtog.splits.evaluation_categories`): image-wise every category but
  GSMR-CNN's ignored OCID classes (5, 7, 11, 12, 16, 17; none for non-OCID class lists),
  object-wise only the held-out ones (the dataset's ``objectwise_categories.json``, else
  :func:`jaxtog.data.ocid.object_wise_split`; the training split's complement);
* one query per (test image, category present): the target is the category's largest
  instance cut from the same scene with its mask (:func:`jaxtog.data.targets.cut_target`,
  no augmentation -- deterministic), the ground truth every instance of that category;
  a category with an instance that has no grasp is skipped (GSMR-CNN does too) and counted;
* each query is its own COCO image; detections carry the query's category, so COCO's
  per-category averages are GSMR-CNN's;
* detection confidence 0.9 image-wise, 0.7 object-wise (the public code's), up to
  ``max_detections``; ``--score-threshold`` overrides. The model runs once at
  ``min(0.05, threshold)`` and the tables are computed twice from the same detections,
  dropping those below each cut: at the protocol's threshold (the JSON's ``bbox`` /
  ``segm``, as before; an under-confident model loses AP there) and at 0.05, as COCO AP
  is usually reported (the JSON's ``coco_threshold``). Both are printed, each labelled;
* grasp accuracy with :func:`jaxtog.metrics.coco.coco_evaluate`: a true positive's grasp
  succeeds when it is within 30 degrees and has rotated IoU > 0.25 with a ground-truth
  grasp of its matched instance, on the real rectangles.

Queries, the prediction loop, the thresholds and the output files are
:mod:`eval.gsmr_engine`'s (shared with ``--detection-only``): queries stream through
:meth:`jaxtog.predict.GSMRPredictor.dispatch` in fixed-size batches (the device works on
batch k while the host reads images and encodes batch k - 1); masks travel bit-packed and
are kept as RLE, so memory stays small.

``--detection-only`` (no ``--split``): box and mask AP only, for datasets without grasp
labels such as the real-object composites of :mod:`sim.composite`
(:mod:`eval.gsmr_composite` has the protocol).

A missing or broken workdir file, dataset folder or split file is one line naming it
(``error: ...``) and exit status 2.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

from eval import gsmr_composite
from eval.gsmr_engine import (COCO_SCORE_THRESHOLD, PROTOCOL_SCORE_THRESHOLD, EvalRun, above_threshold,
                              check_thresholds, config_section, load_predictor, percent, predict_queries,
                              threshold_label, timing, write_outputs)
from jaxtog import workdir as workdirs
from jaxtog.cli import run_main
from jaxtog.configs import ConfigError
from jaxtog.data.io import DatasetError
from jaxtog.data.ocid import OCIDGrasp
from jaxtog.splits import check_root, evaluation_categories, resolve_split_file
from jaxtog.metrics.coco import GA_NAMES, coco_evaluate

THRESHOLD_NOTE = ("bbox/segm are at the protocol's score threshold (GSMR-CNN's public code: 0.9 "
                  "image-wise, 0.7 object-wise); coco_threshold holds the same metrics at score 0.05, "
                  "as COCO AP is usually reported. One prediction at predicted_at; each table drops "
                  "the detections below its threshold.")
GRASP_NOTE = ("Grasp accuracy is checked on the real rotated rectangles (angle < 30 deg, "
              "IoU > 0.25 with a ground-truth grasp of the matched instance). The public "
              "GSMR-CNN code passes (cx, cy, w, h) where corners are expected, which inflates "
              "its GA; these numbers are NOT inflated that way.")
TABLE1 = ("AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR100", "ARs", "ARm", "ARl")
TABLE2 = GA_NAMES


# ----------------------------------------------------------------------- tables
def format_tables(results: Mapping[str, Mapping[str, float]], label: str | None = None) -> str:
    """Tables I and II (percent; '-' where undefined) from ``coco_evaluate``'s result;
    ``label`` (the score threshold, in words) goes into the titles."""
    rows = [("box", "bbox"), ("mask", "segm")]
    at = f", {label}" if label else ""
    lines = [f"Table I: COCO average precision / recall (%){at}",
             "       " + " ".join(f"{n:>5}" for n in TABLE1)]
    lines += [f"{row:<6} " + " ".join(percent(results[key].get(n, -1)) for n in TABLE1)
              for row, key in rows if key in results]
    lines += ["", f"Table II: grasp accuracy over COCO true positives (%){at}",
              "       " + " ".join(f"{n:>5}" for n in TABLE2) + "  TP@0.5"]
    lines += [f"{row:<6} " + " ".join(percent(results[key].get(n, -1)) for n in TABLE2)
              + f"  {int(results[key].get('num_tp50', 0)):6d}"
              for row, key in rows if key in results]
    return "\n".join(lines)


def header_text(info: Mapping[str, Any]) -> str:
    return "\n".join([
        f"GSMR-CNN evaluation, {info['split']}-wise split: {info['num_queries']} queries from "
        f"{info['num_images']} test images, {len(info['categories'])} categories "
        f"(score thresholds {info['score_threshold']:g} and {COCO_SCORE_THRESHOLD:g}, predicted at "
        f"{info['thresholds']['predicted_at']:g}; max {info['max_detections']} detections)",
        f"model: {info['workdir']} step {info['step']}; data: {info['data']} ({info['data_split']})",
        GRASP_NOTE])


# ----------------------------------------------------------------------- data resolution
def resolve_data_root(arg: str | None, cfg: Mapping[str, Any]) -> Path:
    """``--data``, else the training config's ``dataset.root``, else the synthetic default;
    checked to be an OCID-layout folder."""
    if arg:
        return check_root(arg, "--data")
    root = config_section(cfg, "dataset").get("root")
    if isinstance(root, str) and root:
        return check_root(root, "the workdir config's dataset.root")
    try:
        from sim.default_data import default_dataset
    except ImportError as e:
        raise DatasetError(f"no --data given, the workdir config names no dataset.root, and the "
                           f"synthetic default is unavailable ({e})") from None
    return Path(default_dataset())


# ----------------------------------------------------------------------- entry point
def evaluate(predictor: Any, reader: Any, split: str, *, score_threshold: float | None = None,
             max_images: int | None = None, batch_size: int = 16, workers: int = 4, num_examples: int = 6,
             background: str = "mean", progress: bool = True) -> tuple[dict[str, Any], EvalRun]:
    """Run the protocol; returns ``(summary dict, EvalRun)`` (the dict is the JSON's core).

    ``score_threshold``: the protocol's cut (default: the predictor's own). The tables
    are computed at it (``bbox``, ``segm``) and, when the predictor cuts at <= 0.05, at
    0.05 too (``coco_threshold``; else that entry is None)."""
    predicted_at = float(predictor.config.detection_score_threshold)
    protocol = predicted_at if score_threshold is None else float(score_threshold)
    check_thresholds(predicted_at, [protocol])
    categories = evaluation_categories(reader.class_names, split, getattr(reader, "root", None))
    run = predict_queries(predictor, reader, categories, max_images=max_images, batch_size=batch_size,
                          workers=workers, num_examples=num_examples, background=background, progress=progress)
    results = coco_evaluate(run.ground_truth, above_threshold(run.detections, protocol))
    coco = None
    if predicted_at <= COCO_SCORE_THRESHOLD:
        at_coco = coco_evaluate(run.ground_truth, above_threshold(run.detections, COCO_SCORE_THRESHOLD))
        coco = {"score_threshold": COCO_SCORE_THRESHOLD, "bbox": at_coco["bbox"], "segm": at_coco["segm"]}
    summary = {
        "split": split, "categories": list(categories),
        "category_names": {int(c): reader.class_names[c] for c in categories},
        "num_images": run.num_images, "num_queries": len(run.ground_truth),
        "score_threshold": protocol,
        "thresholds": {"protocol": protocol, "coco": COCO_SCORE_THRESHOLD, "predicted_at": predicted_at,
                       "note": THRESHOLD_NOTE},
        "max_detections": int(predictor.config.max_detections),
        "skipped": dict(run.skips.counts),
        "bbox": results["bbox"], "segm": results["segm"], "coco_threshold": coco,
        "grasp_metric": GRASP_NOTE,
        "timing": timing(run, batch_size),
    }
    return summary, run


def print_tables(summary: Mapping[str, Any]) -> None:
    """Tables I and II at both thresholds, the protocol's first, each labelled."""
    print(format_tables(summary, threshold_label(summary["score_threshold"], True, summary["split"])))
    print()
    coco = summary.get("coco_threshold")
    if coco:
        print(format_tables(coco, threshold_label(coco["score_threshold"], False)))
    else:
        print(f"(no tables at score {COCO_SCORE_THRESHOLD:g}: the predictor cut at "
              f"{summary['thresholds']['predicted_at']:g})")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m eval.gsmr", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, help="training workdir (config.json + checkpoints/)")
    ap.add_argument("--split", choices=("image", "object"), help="required unless --detection-only")
    ap.add_argument("--detection-only", action="store_true",
                    help="box and mask AP only, every category, no grasp labels needed (the real-object "
                         "composites of sim.composite); writes gsmr_composite.json")
    ap.add_argument("--data", help="OCID-layout dataset root (default: the workdir config's, "
                                   "else the synthetic default dataset)")
    ap.add_argument("--test-split", help="data_split file name (default validation_0; test_0 with "
                                         "--detection-only)")
    ap.add_argument("--max-images", type=int, help="evaluate only the first N test images")
    ap.add_argument("--out", help="output folder (default WORKDIR/eval)")
    ap.add_argument("--step", type=int, help="checkpoint step (default latest)")
    ap.add_argument("--score-threshold", type=float,
                    help="the protocol's detection confidence (default GSMR-CNN's: 0.9 image-wise and "
                         "with --detection-only, 0.7 object-wise); 0.05 is always reported too")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1), help="image-reading threads")
    ap.add_argument("--examples", type=int, default=6, help="test scenes drawn in the PNG")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.split is None and not args.detection_only:
        ap.error("--split (image or object) is required unless --detection-only")
    return args


def check_flags(args: argparse.Namespace) -> None:
    for flag, value, low in (("--batch-size", args.batch_size, 1), ("--workers", args.workers, 0),
                             ("--examples", args.examples, 0), ("--max-images", args.max_images, 1)):
        if value is not None and value < low:
            raise ConfigError(f"{flag} must be >= {low}, got {value}")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Evaluate ``args.workdir``; writes the JSON and PNG, prints the tables, returns the summary."""
    check_flags(args)
    cfg = workdirs.read_config(args.workdir)
    root = resolve_data_root(args.data, cfg)
    gsmr_composite.refuse_trained_on_test_set(root, cfg, args.workdir)
    if args.detection_only:
        return gsmr_composite.run(args, cfg, root)
    split_name = resolve_split_file(root, args.test_split, "validation", args.split)
    reader = OCIDGrasp(root, split_name, load_depth=False)
    trained = config_section(cfg, "dataset").get("split")
    if trained and trained != args.split:
        print(f"warning: {args.workdir} was trained {trained}-wise, evaluated here {args.split}-wise",
              file=sys.stderr)
    thr = args.score_threshold if args.score_threshold is not None else PROTOCOL_SCORE_THRESHOLD[args.split]
    predictor, background = load_predictor(args, cfg, thr)
    t0 = time.perf_counter()
    summary, run = evaluate(predictor, reader, args.split, score_threshold=thr, max_images=args.max_images,
                            batch_size=args.batch_size, workers=args.workers,
                            num_examples=args.examples, background=background,
                            progress=not args.no_progress)
    summary.update(workdir=str(args.workdir), step=predictor.step, data=str(root), data_split=split_name,
                   reader_report=reader.report(), total_s=time.perf_counter() - t0)
    json_path, png = write_outputs(args, f"gsmr_{args.split}", summary, run.examples)
    print(header_text(summary))
    print()
    print_tables(summary)
    print()
    if run.skips.total:
        print(f"queries: {run.skips.report()}")
    print(f"wrote {json_path}" + (f" and {png}" if png else ""))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(run, parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
