"""OS-TOG Table III, grasp detection: grasp accuracy (GA) with the real-rectangle check.

::

    python -m eval.grasp_detector --workdir runs/grasp_detector [--data DIR] [--format auto|ocid|cornell]
        [--split NAME] [--max-images N] [--candidate-score class|grasp] [--out DIR]

Protocol: the validation images of the dataset the run trained on (``--data``
overrides): an OCID-grasp layout's ``data_split`` validation file (or ``--split``), or
Cornell's held-out fold (the run's ``dataset.folds`` / ``test_fold``). The detector
(:class:`jaxtog.ostog_models.GraspDetectorPredictor`, grasps in the input's own pixels)
gives its candidates, every detection with score >= 0.5 (OS-TOG's). An image counts as
a success when its most confident candidate is a correct grasp for the image: within 30
degrees of some ground-truth grasp of the image (any object) with rotated IoU > 0.25 on
the real rectangles (:func:`jaxtog.metrics.grasp.grasp_success`); an image with no
candidate is a failure. **GA** = successes / images (OS-TOG: 98.1 % OCID, 96.6 %
Cornell; this check is stricter than the public code's, see README). Also reported: the
share of all candidates that are correct, and the images without a candidate.

**Instance coverage** (datasets with instance masks, e.g. the OCID layout): OS-TOG keeps only
the candidates whose centre lies in the task region of *one* object, so GA (any object, the
top candidate) can be high while some objects get no candidate at all. Of the instances with
ground-truth grasps, ``covered`` is the share with some candidate whose centre pixel lies in
the instance's mask, and ``covered_correct`` the share where one of those is also a correct
grasp of that instance. It bounds Table VI's "grasp in the task region" for whole-object
tasks (``eval.ostog_ceiling`` gives the labels' own bound).

A missing or broken workdir, dataset folder or split file is one line ``error: ...`` and
exit status 2.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from eval.segmenter import USER_ERRORS, report, workdir_dataset
from jaxtog import cli
from jaxtog.data.detection_batches import FORMATS
from jaxtog.geometry import grasp_centres_in
from jaxtog.metrics.grasp import grasp_success
from jaxtog.models.grasp_rcnn import CANDIDATE_SCORES
from jaxtog.ostog_models import GraspDetectorPredictor

PAPER = {"ocid": 98.1, "cornell": 96.6}          # OS-TOG Table III, GA %


def image_grasps(sample) -> np.ndarray:
    """Every valid ground-truth grasp of a sample, ``[K, 5]``, whatever instance."""
    return np.asarray(sample.grasps[sample.grasp_valid], np.float64).reshape(-1, 5)


def evaluate(predict: Callable[[np.ndarray], dict], reader, max_images: int | None = None,
             log_every: int = 0) -> dict[str, Any]:
    """GA and the candidate figures (module doc) of ``predict`` (an image -> padded dict
    of ``grasps [D, 5]``, ``scores [D]``, ``num_valid``, sorted by score) over ``reader``."""
    n = len(reader) if max_images is None else min(len(reader), int(max_images))
    top_ok = np.zeros(n, bool)
    cand_ok = cand_total = no_candidate = no_gt = 0
    cover = {"instances": 0, "covered": 0, "covered_correct": 0}
    t0 = time.perf_counter()
    for i in range(n):
        s = reader[i]
        gt = image_grasps(s)
        out = predict(s.image)
        k = out["num_valid"]
        cands = np.asarray(out["grasps"][:k], np.float64).reshape(-1, 5)
        if s.masks is not None:
            for key, v in instance_coverage(cands, s).items():
                cover[key] += v
        if len(gt) == 0:
            no_gt += 1          # still counted: a grasp is never right without ground truth
        if k == 0:
            no_candidate += 1
            continue
        ok = grasp_success(cands, gt) if len(gt) else np.zeros(k, bool)
        top_ok[i] = bool(ok[0])
        cand_ok += int(ok.sum())
        cand_total += k
        if log_every and (i + 1) % log_every == 0:
            print(f"  {i + 1}/{n} images, {time.perf_counter() - t0:.0f} s", flush=True)
    m = cover["instances"]
    return {"num_images": n, "GA": float(top_ok.mean()) if n else 0.0, "num_success": int(top_ok.sum()),
            "candidate_precision": cand_ok / max(cand_total, 1), "num_candidates": cand_total,
            "images_without_candidate": no_candidate, "images_without_ground_truth": no_gt,
            "instances_with_grasps": m,
            "covered": cover["covered"] / m if m else None,
            "covered_correct": cover["covered_correct"] / m if m else None,
            "seconds": time.perf_counter() - t0}


def instance_coverage(cands: np.ndarray, sample) -> dict[str, int]:
    """Of ``sample``'s instances with ground-truth grasps: how many have a candidate of
    ``cands [D, 5]`` centred (floor pixel) on their mask, and how many have one that is also
    correct for that instance (module doc)."""
    out = {"instances": 0, "covered": 0, "covered_correct": 0}
    for j in range(sample.num_instances):
        g = np.asarray(sample.grasps[j][sample.grasp_valid[j]], np.float64).reshape(-1, 5)
        if not len(g):
            continue
        out["instances"] += 1
        on = grasp_centres_in(sample.masks[j], cands)
        if on.any():
            out["covered"] += 1
            out["covered_correct"] += int(grasp_success(cands[on], g).any())
    return out


def table_rows(summary: dict[str, Any], fmt: str) -> list[str]:
    """Table III's grasp-detection rows (percent)."""
    s = summary
    return [f"{'grasp detection: GA (top candidate)':46s} {100 * s['GA']:6.1f} %   "
            f"({s['num_success']} of {s['num_images']} images; paper, {fmt}: {PAPER.get(fmt, float('nan')):.1f} %)",
            f"{'  candidates >= 0.5 that are correct':46s} {100 * s['candidate_precision']:6.1f} %   "
            f"({s['num_candidates']} candidates; {s['images_without_candidate']} images without one)"] + (
        [f"{'  instances with a candidate centred on them':46s} {100 * s['covered']:6.1f} %   "
         f"({s['instances_with_grasps']} instances with ground-truth grasps; a correct one on "
         f"{100 * s['covered_correct']:.1f} %)"] if s.get("covered") is not None else [])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.grasp_detector", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, help="a train.grasp_detector run")
    ap.add_argument("--data", help="OCID-grasp layout or Cornell folder (default: the run's training dataset)")
    ap.add_argument("--format", choices=FORMATS, help="dataset format (default: the run's, else auto)")
    ap.add_argument("--split", help="OCID layout: data_split file (default: validation_0 or the only validation*.txt)")
    ap.add_argument("--step", type=int, help="checkpoint step (default: the latest)")
    ap.add_argument("--max-images", type=int)
    ap.add_argument("--candidate-score", choices=CANDIDATE_SCORES, default=None,
                    help="class (the run's default, OS-TOG's): each angle's softmax score; grasp (an option): one "
                         "candidate per RoI at its best angle, scored 1 - P(invalid)")
    ap.add_argument("--out", help="folder for grasp_detector_summary.json (grasp_detector_summary_grasp.json "
                                  "with --candidate-score grasp)")
    args = ap.parse_args(argv)
    from train import grasp_detector as tg
    from train.detection import dataset
    from jaxtog.data.detection_batches import detect_format
    try:
        config, root = workdir_dataset(args.workdir, args.data)
        ds = dict(config.get("dataset") or {})
        if args.data:
            ds["format"] = "auto"
        if args.format:
            ds["format"] = args.format
        fmt = ds.get("format", "auto")
        fmt = detect_format(root) if fmt == "auto" else fmt
        reader, desc = dataset(tg.GRASP_DETECTOR, {**ds, "format": fmt}, Path(root), "validation", args.split)
        pred = GraspDetectorPredictor.from_workdir(
            args.workdir, args.step,
            config_overrides={"candidate_score": args.candidate_score} if args.candidate_score else None)
    except USER_ERRORS as e:
        return cli.report_user_error(e)
    print(f"grasp detector {args.workdir} (step {pred.step}) on {desc}")
    summary = evaluate(pred, reader, args.max_images, log_every=100)
    score = pred.config.candidate_score
    summary.update(workdir=str(args.workdir), step=pred.step, data=desc, format=fmt, candidate_score=score)
    report(summary, f"grasp detection (candidate score: {score})", table_rows(summary, fmt), args.out,
           "grasp_detector_summary" + ("" if score == "class" else f"_{score}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
