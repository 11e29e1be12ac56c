"""OS-TOG Table III, instance segmentation: mask IoU of matched instances and COCO mask AP.

::

    python -m eval.segmenter --workdir runs/segmenter [--data DIR] [--split NAME] [--max-images N]
        [--score-threshold 0.5] [--out DIR]

Protocol: the validation images of the dataset the run trained on (``--data`` overrides;
an OCID-grasp layout, the ``data_split`` validation file or ``--split``); every instance
is an "object" (class-agnostic). The model (:class:`jaxtog.ostog_models.SegmenterPredictor`,
masks pasted at the input's own size and thresholded at 0.5) runs once per image at
score 0.05 (COCO's usual floor, for AP); then

* **mask IoU of matched instances** (OS-TOG reports 93.0 % on OCID): detections with
  score >= ``--score-threshold`` are matched one to one with the ground-truth instances,
  greedily by descending mask IoU, pairs with IoU >= ``--match-iou`` (0.5); the figure is
  the mean IoU of the matched pairs, reported with the share of ground-truth instances
  matched (recall) and of detections matched (precision), so a segmenter that finds few
  objects cannot look good;
* **COCO mask and box AP** over all detections (:func:`jaxtog.metrics.coco.coco_evaluate`).

Also :func:`class_agnostic_segmenter`, the ``SegmentFn`` that :mod:`eval.umd_i` and
:mod:`eval.affordance_transfer` take: ``crop [H, W, 3] uint8 -> (masks [N, H, W] bool,
scores [N])``.

A missing or broken workdir, dataset folder or split file is one line ``error: ...`` and
exit status 2.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from eval.gsmr_engine import CompactEntry
from jaxtog import cli
from jaxtog import workdir as workdirs
from jaxtog.configs import ConfigError
from jaxtog.data.io import DatasetError
from jaxtog.metrics.coco import coco_evaluate
from jaxtog.ostog_models import SegmenterPredictor

AP_SCORE_FLOOR = 0.05
PAPER_OCID = {"mask_iou": 93.0}          # OS-TOG Table III, OCID
# a bad model section in a workdir config.json surfaces as a ValueError from the config class
USER_ERRORS = (*cli.USER_ERRORS, ValueError)


# ----------------------------------------------------------------------- metric
def matched_mask_ious(pred: np.ndarray, gt: np.ndarray, match_iou: float = 0.5) -> np.ndarray:
    """IoUs of a one-to-one matching of predicted to ground-truth masks.

    ``pred [P, H, W] bool``, ``gt [G, H, W] bool`` -> ``[M]`` IoUs (M <= min(P, G)) of
    the pairs taken greedily by descending IoU, each mask used once, pairs below
    ``match_iou`` never taken.
    """
    if len(pred) == 0 or len(gt) == 0:
        return np.zeros(0)
    p = pred.reshape(len(pred), -1).astype(np.float32)
    g = gt.reshape(len(gt), -1).astype(np.float32)
    inter = p @ g.T
    union = p.sum(1)[:, None] + g.sum(1)[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    out, used_p, used_g = [], set(), set()
    for flat in np.argsort(-iou, axis=None):
        i, j = divmod(int(flat), iou.shape[1])
        if iou[i, j] < match_iou:
            break
        if i in used_p or j in used_g:
            continue
        used_p.add(i)
        used_g.add(j)
        out.append(iou[i, j])
    return np.asarray(out)


def evaluate(predict: Callable[[np.ndarray], dict], reader, score_threshold: float = 0.5, match_iou: float = 0.5,
             max_images: int | None = None, log_every: int = 0) -> dict[str, Any]:
    """Both metrics (module doc) of ``predict`` (an image -> padded dict of ``boxes``,
    ``scores``, ``masks [D, H, W] bool``, ``num_valid``) over ``reader``'s samples."""
    n = len(reader) if max_images is None else min(len(reader), int(max_images))
    ground_truth, detections, ious = [], [], []
    num_gt = num_pred = 0
    t0 = time.perf_counter()
    for i in range(n):
        s = reader[i]
        if s.masks is None:
            raise DatasetError(f"{s.meta.get('path', f'sample {i}')}: no instance masks to evaluate against")
        out = predict(s.image)
        k = out["num_valid"]
        masks = out["masks"][:k]
        confident = out["scores"][:k] >= score_threshold
        ious.append(matched_mask_ious(masks[confident], s.masks, match_iou))
        num_gt += s.num_instances
        num_pred += int(confident.sum())
        ground_truth.append(CompactEntry({"boxes": s.boxes}, s.masks))
        detections.append(CompactEntry({"boxes": out["boxes"][:k], "scores": out["scores"][:k]}, masks))
        if log_every and (i + 1) % log_every == 0:
            print(f"  {i + 1}/{n} images, {time.perf_counter() - t0:.0f} s", flush=True)
    iou = np.concatenate(ious) if ious else np.zeros(0)
    coco = coco_evaluate(ground_truth, detections, ("segm", "bbox"))
    return {"num_images": n, "num_instances": num_gt, "num_detections": num_pred,
            "num_matched": int(len(iou)), "mask_iou": float(iou.mean()) if len(iou) else 0.0,
            "recall": len(iou) / max(num_gt, 1), "precision": len(iou) / max(num_pred, 1),
            "score_threshold": score_threshold, "match_iou": match_iou,
            "mask_AP": coco["segm"]["AP"], "mask_AP50": coco["segm"]["AP50"], "box_AP": coco["bbox"]["AP"],
            "seconds": time.perf_counter() - t0}


def table_rows(summary: dict[str, Any]) -> list[str]:
    """Table III's segmentation rows (percent)."""
    s = summary
    return [f"{'instance segmentation: mask IoU (matched)':46s} {100 * s['mask_iou']:6.1f} %   "
            f"(paper, OCID: {PAPER_OCID['mask_iou']:.1f} %)",
            f"{'  matched: of GT instances / of detections':46s} {100 * s['recall']:6.1f} % / "
            f"{100 * s['precision']:.1f} %  ({s['num_matched']} of {s['num_instances']} GT, "
            f"{s['num_detections']} detections >= {s['score_threshold']})",
            f"{'instance segmentation: COCO mask AP / AP50':46s} {100 * s['mask_AP']:6.1f} / "
            f"{100 * s['mask_AP50']:.1f}   (box AP {100 * s['box_AP']:.1f})"]


# ----------------------------------------------------------------------- predictors
def class_agnostic_segmenter(workdir: str | Path, score_threshold: float | None = None):
    """``crop [H, W, 3] uint8 -> (masks [N, H, W] bool, scores [N])`` of the segmenter
    trained in ``workdir`` (the ``SegmentFn`` of :mod:`eval.affordance_transfer`);
    ``score_threshold`` replaces the config's."""
    pred = SegmenterPredictor.from_workdir(workdir, score_threshold=score_threshold)

    def segment(crop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = pred(crop)
        k = out["num_valid"]
        return out["masks"][:k], out["scores"][:k]

    return segment


# ----------------------------------------------------------------------- command line
# Shared with eval.grasp_detector (the other Table III sub-model).
def workdir_dataset(workdir: str | Path, data: str | None) -> tuple[dict[str, Any], str]:
    """``(workdir config, dataset root)``: ``data`` (``--data``), else the run's
    ``dataset.root``; neither is a ConfigError naming the config file."""
    config = workdirs.read_config(workdir)
    root = data or (config.get("dataset") or {}).get("root")
    if not root:
        raise ConfigError(f"{workdirs.config_path(workdir)}: no dataset.root; give --data")
    return config, root


def report(summary: dict[str, Any], title: str, rows: Sequence[str], out: str | None, name: str) -> None:
    """Print Table III's ``rows`` under ``title``; ``OUT/<name>.json`` when ``out``."""
    print(f"OS-TOG Table III (sub-models), {title}")
    print("\n".join(rows))
    print(f"({summary['num_images']} images, {summary['seconds']:.0f} s)")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / f"{name}.json").write_text(json.dumps(summary, indent=1))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.segmenter", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, help="a train.segmenter run")
    ap.add_argument("--data", help="OCID-grasp layout folder (default: the run's training dataset)")
    ap.add_argument("--split", help="data_split file (default: validation_0 or the only validation*.txt)")
    ap.add_argument("--step", type=int, help="checkpoint step (default: the latest)")
    ap.add_argument("--max-images", type=int)
    ap.add_argument("--score-threshold", type=float, default=0.5, help="detections counted for the IoU")
    ap.add_argument("--match-iou", type=float, default=0.5)
    ap.add_argument("--out", help="folder for summary.json")
    args = ap.parse_args(argv)
    from train import segmenter as ts
    from train.detection import dataset
    try:
        _, root = workdir_dataset(args.workdir, args.data)
        reader, desc = dataset(ts.SEGMENTER, {"format": "ocid"}, Path(root), "validation", args.split)
        pred = SegmenterPredictor.from_workdir(args.workdir, args.step, score_threshold=AP_SCORE_FLOOR)
    except USER_ERRORS as e:
        return cli.report_user_error(e)
    print(f"segmenter {args.workdir} (step {pred.step}) on {desc}")
    summary = evaluate(pred, reader, args.score_threshold, args.match_iou, args.max_images, log_every=100)
    summary.update(workdir=str(args.workdir), step=pred.step, data=desc)
    report(summary, "segmentation", table_rows(summary), args.out, "segmenter_summary")
    return 0


if __name__ == "__main__":
    sys.exit(main())
