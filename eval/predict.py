"""GSMR-CNN on your own images: find the target object in a scene, draw masks and grasps.

::

    python -m eval.predict --workdir runs/gsmr --scene scene.png --target mug.png --out pred.png

The scene and target may have any size (the predictor resizes and pads them the way the
training data was, and maps the answers back). The target should show the object alone,
ideally cut out on a plain background, as the training targets were. Prints one line per
detection (score, box, grasp in scene pixels) and writes the picture; ``--json`` also
writes the numbers. A missing or unreadable file is one line naming it, exit status 2.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np


def draw_detections(scene: np.ndarray, det: Mapping[str, np.ndarray], min_side: int = 0,
                    gt_boxes: np.ndarray | None = None, thickness: int = 2) -> np.ndarray:
    """Masks, scored boxes and grasps of ``det`` (one image, trimmed to its detections:
    ``boxes [n, 4]``, ``scores [n]``, ``masks [n, H, W]``, ``grasps [n, 5]``) on ``scene``;
    optional ground-truth boxes in white. Scenes whose longer side is under ``min_side``
    are enlarged first (nearest neighbour, coordinates scaled) so the drawing stays legible."""
    import cv2
    from jaxtog import viz
    n = len(det["scores"])
    colors = viz.instance_colors(max(n, 1))[:n]
    s = max(1.0, min_side / max(scene.shape[:2]))
    masks = np.asarray(det["masks"], bool).reshape(n, *scene.shape[:2])
    if s > 1:
        size = (round(scene.shape[1] * s), round(scene.shape[0] * s))
        scene = cv2.resize(scene, size, interpolation=cv2.INTER_NEAREST)
        masks = np.stack([cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
                          for m in masks]) if n else np.zeros((0, size[1], size[0]), bool)
    grasps = np.asarray(det["grasps"], np.float64).reshape(-1, 5).copy()
    grasps[:, :4] *= s
    img = viz.overlay_masks(scene, masks, colors) if n else scene.copy()
    if gt_boxes is not None and len(gt_boxes):
        img = viz.draw_boxes(img, np.asarray(gt_boxes) * s, colors=[(255, 255, 255)] * len(gt_boxes))
    img = viz.draw_boxes(img, np.asarray(det["boxes"]).reshape(-1, 4) * s,
                         [f"{v:.2f}" for v in det["scores"]], colors, thickness=thickness)
    return viz.draw_grasps(img, grasps, thickness=max(1, thickness // 2))


def draw_prediction(scene: np.ndarray, target: np.ndarray, det: Mapping[str, np.ndarray],
                    min_side: int = 480) -> np.ndarray:
    """:func:`draw_detections` with the target image beside the scene."""
    import cv2
    from jaxtog import viz
    img = draw_detections(scene, det, min_side)
    if len(det["scores"]) == 0:
        viz.put_label(img, "no detection above the score threshold", (2, 2))
    side = min(img.shape[0], max(96, img.shape[0] // 3))
    tscale = side / max(target.shape[:2])
    tsize = (max(1, round(target.shape[1] * tscale)), max(1, round(target.shape[0] * tscale)))
    tgt = cv2.resize(target, tsize, interpolation=cv2.INTER_AREA if tscale < 1 else cv2.INTER_LINEAR)
    tgt = viz.put_label(tgt.copy(), "target", (2, 2))
    return viz.make_grid([img, tgt], cols=2)


def detection_records(det: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """JSON-friendly detections: score, box, grasp, mask area (pixels)."""
    return [{"score": float(det["scores"][i]), "box": [float(v) for v in det["boxes"][i]],
             "grasp": [float(v) for v in det["grasps"][i]],
             "mask_area": int(np.asarray(det["masks"][i]).sum())} for i in range(len(det["scores"]))]


def time_latency(predictor: Any, scene: np.ndarray, target: np.ndarray, runs: int) -> dict[str, Any]:
    """Median wall times (ms) of ``predictor.predict`` (host work included) and of the
    model's jitted ``detect`` alone, batch 1, after a warm-up call of each."""
    import jax
    s_in, t_in, _ = predictor.prepare([scene], [target])
    jax.block_until_ready(predictor._detect(predictor.variables, s_in, t_in))
    predictor.predict(scene, target)
    e2e, model = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        predictor.predict(scene, target)
        e2e.append(time.perf_counter() - t0)
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(predictor._detect(predictor.variables, s_in, t_in))
        model.append(time.perf_counter() - t0)
    return {"end_to_end_ms": 1e3 * float(np.median(e2e)), "model_ms": 1e3 * float(np.median(model)),
            "runs": runs, "device": str(jax.devices()[0].device_kind)}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m eval.predict", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, help="training workdir (config.json + checkpoints/)")
    ap.add_argument("--scene", required=True, help="scene image (png/jpg)")
    ap.add_argument("--target", required=True, help="target object image (png/jpg)")
    ap.add_argument("--out", required=True, help="output picture (png/jpg)")
    ap.add_argument("--json", help="also write the detections here")
    ap.add_argument("--step", type=int, help="checkpoint step (default latest)")
    ap.add_argument("--score-threshold", type=float, help="default: the model config's")
    ap.add_argument("--time", type=int, default=0, metavar="N",
                    help="then time N more batch-1 predictions and print the median latency")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Predict, print, draw (and write the JSON); returns the detection records."""
    from jaxtog import viz
    from jaxtog.data.io import read_rgb
    from jaxtog.predict import GSMRPredictor, trim
    scene, target = read_rgb(args.scene), read_rgb(args.target)
    predictor = GSMRPredictor.from_workdir(args.workdir, step=args.step, score_threshold=args.score_threshold)
    det = trim(predictor.predict(scene, target))
    records = detection_records(det)
    print(f"{args.scene}: {len(records)} detection(s) of {args.target} "
          f"(model {args.workdir} step {predictor.step}, threshold {predictor.config.detection_score_threshold})")
    for i, r in enumerate(records):
        b, g = r["box"], r["grasp"]
        print(f"  {i}: score {r['score']:.3f}  box ({b[0]:.1f}, {b[1]:.1f}, {b[2]:.1f}, {b[3]:.1f})  "
              f"grasp x={g[0]:.1f} y={g[1]:.1f} w={g[2]:.1f} h={g[3]:.1f} "
              f"theta={np.degrees(g[4]):.1f} deg  mask {r['mask_area']} px")
    latency = None
    if args.time > 0:
        t = latency = time_latency(predictor, scene, target, args.time)
        print(f"batch-1 latency over {args.time} runs on {t['device']}: end to end (resize, model, "
              f"mask paste, copy back) median {t['end_to_end_ms']:.2f} ms; model alone "
              f"{t['model_ms']:.2f} ms")
    path = viz.save_image(args.out, draw_prediction(scene, target, det))
    print(f"wrote {path}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"scene": args.scene, "target": args.target,
                                               "step": predictor.step, "detections": records,
                                               "latency": latency}, indent=2))
    return records


def main(argv: Sequence[str] | None = None) -> int:
    from jaxtog.cli import run_main
    return run_main(run, parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
