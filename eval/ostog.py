"""OS-TOG on your own image: which object, which part for the task, which grasp.

::

    python -m eval.ostog --image scene.png --object mug --task pouring \\
        --segmenter runs/seg --matcher runs/matcher --grasp-detector runs/grasp \\
        [--database DB/database.json] --out ostog.png [--json ostog.json]

Prints the result (:meth:`jaxtog.ostog.OSTOGResult.summary`: status, segments, match
distances, the reference rotation kept, the region, the grasp candidates, per-stage
timings) and draws six panels: the segments, the matched object, the task region, all
grasp candidates, the candidates in the region, the chosen grasp. ``--database`` is any
OS-TOG database JSON (your own reference photos, object and affordance masks, tasks);
by default the synthetic default dataset's ``reference/database.json`` when it is built.
An unknown object or task is an error listing the known ones (exit code 2).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

PANEL_TITLES = ("segments", "matched object", "task region", "all grasps", "grasps in the region",
                "chosen grasp")
MATCH_COLOR = (0, 220, 90)
REGION_COLOR = (255, 0, 200)


def _panel(image: np.ndarray, title: str, note: str = "") -> np.ndarray:
    from jaxtog import viz
    out = image.copy()
    viz.put_label(out, title, (2, 2), scale=0.45)
    if note:
        viz.put_label(out, note, (2, out.shape[0] - 18), scale=0.4)
    return out


def _spotlight(image: np.ndarray, mask: np.ndarray, dim: float = 0.4) -> np.ndarray:
    """The image darkened outside ``mask`` (so a region shows whatever the objects' colours)."""
    out = image.astype(np.float32)
    out[~mask] *= dim
    return out.astype(np.uint8)


def draw_result(image: np.ndarray, res, min_side: int = 320) -> np.ndarray:
    """The six panels of an :class:`~jaxtog.ostog.OSTOGResult` on ``image``, 3 x 2."""
    import cv2
    from jaxtog import viz
    s = max(1.0, min_side / max(image.shape[:2]))
    size = (round(image.shape[1] * s), round(image.shape[0] * s))

    def up(m):
        return cv2.resize(np.asarray(m, np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0

    def scaled(g):
        g = np.asarray(g, np.float64).reshape(-1, 5).copy()
        g[:, :4] *= s
        return g

    base = cv2.resize(image, size, interpolation=cv2.INTER_NEAREST) if s > 1 else image.copy()
    segs = res.segments
    n = len(segs)
    masks = np.stack([up(m) for m in segs.masks]) if n else np.zeros((0, size[1], size[0]), bool)
    colors = viz.instance_colors(max(n, 1))[:n]
    labels = [f"#{i} {segs.scores[i]:.2f}" + (f" d={res.match_distances[i]:.2f}" if len(res.match_distances) else "")
              for i in range(n)]
    p1 = viz.draw_boxes(viz.overlay_masks(base, masks, colors), segs.boxes * s, labels, colors) if n else base
    p1 = _panel(p1, PANEL_TITLES[0], f"{n} segments")
    if res.chosen_segment >= 0:
        i = res.chosen_segment
        p2 = viz.draw_boxes(viz.overlay_masks(_spotlight(base, masks[i]), masks[i:i + 1], [MATCH_COLOR], alpha=0.3),
                            segs.boxes[i:i + 1] * s,
                            [f"{res.object_name} d={res.match_distances[i]:.2f}"], [MATCH_COLOR], thickness=2)
        p2 = _panel(p2, PANEL_TITLES[1], f"reference turned {res.rotation} deg")
    else:
        p2 = _panel(base, PANEL_TITLES[1], res.status)
    if res.task_region is not None:
        region = up(res.task_region)
        p3 = viz.overlay_masks(_spotlight(base, region), region[None], [REGION_COLOR], alpha=0.45)
        p3 = _panel(p3, PANEL_TITLES[2], f"{res.task_name}: {res.constraint or 'whole object'!s}")
    else:
        p3 = _panel(base, PANEL_TITLES[2], "no region")
    c = res.candidates
    p4 = _panel(viz.draw_grasps(base, scaled(c.grasps)), PANEL_TITLES[3], f"{len(c)} candidates")
    inside = res.in_region_candidates
    faint = (viz.overlay_masks(base, up(res.task_region)[None], [REGION_COLOR], alpha=0.3)
             if res.task_region is not None else base)
    p5 = _panel(viz.draw_grasps(faint, scaled(inside.grasps)), PANEL_TITLES[4], f"{len(inside)} in the region")
    if res.grasp is not None:
        p6 = viz.draw_grasps(base, scaled(res.grasp), thickness=2)
        p6 = _panel(p6, PANEL_TITLES[5], f"score {res.grasp_score:.2f}")
    else:
        p6 = _panel(base, PANEL_TITLES[5], res.status)
    return viz.make_grid([p1, p2, p3, p4, p5, p6], cols=3)


def result_json(res) -> dict:
    """The numbers of a result (no masks): JSON-ready."""
    return {"status": res.status, "message": res.message, "object": res.object_name, "task": res.task_name,
            "constraint": res.constraint,
            "grasp": None if res.grasp is None else [float(v) for v in res.grasp], "grasp_score": res.grasp_score,
            "segments": [{"box": [float(v) for v in b], "score": float(sc)}
                         for b, sc in zip(res.segments.boxes, res.segments.scores)],
            "match_distances": [float(v) for v in res.match_distances], "chosen_segment": res.chosen_segment,
            "rotation": res.rotation,
            "rotation_distances": None if res.rotation_distances is None else [float(v) for v in res.rotation_distances],
            "task_region_pixels": None if res.task_region is None else int(res.task_region.sum()),
            "candidates": [{"grasp": [float(v) for v in g], "score": float(sc), "in_region": bool(r)}
                           for g, sc, r in zip(res.candidates.grasps, res.candidates.scores, res.in_region)],
            "dropped": res.dropped, "timings_ms": res.timings_ms}


def default_database() -> Path | None:
    """The synthetic default dataset's database when that dataset is built."""
    from sim import default_data
    from sim.make_dataset import VERSION
    for n in (default_data.default_scene_count(), default_data.DEFAULT_SCENES_ACCELERATOR,
              default_data.DEFAULT_SCENES_CPU):
        p = default_data.cache_root() / f"synthetic-v{VERSION}-{n}-{default_data.DEFAULT_SEED}"
        if (p / "COMPLETE").is_file():
            return p / "reference" / "database.json"
    return None


def affcorrs_setup(extractor: str, preset: str, overrides: Sequence[str] = (), matcher: str | None = None):
    """``(extractor, AffCorrsConfig)`` as :mod:`eval.umd_i` builds them: ``preset`` one of
    its presets (``synthetic_tuned``: tuned on synthetic crops by ``eval.tune_affcorrs``;
    ``affcorrs``: the paper's), ``overrides`` as its ``--set`` items; the ``backbone``
    extractor reads the matcher's workdir."""
    from eval import umd_i
    from jaxtog.models.extractors import make_extractor
    kw = dict(umd_i.preset_extractor_args(extractor, preset))
    if extractor == "backbone":
        kw["workdir"] = matcher
    ext = make_extractor(extractor, **kw)
    return ext, umd_i.build_config(extractor, preset, ext.size, list(overrides))


def add_model_args(ap: argparse.ArgumentParser, required: bool = True) -> None:
    """The options every OS-TOG command shares (sub-model workdirs and thresholds);
    ``required=False`` where a command can stand in for some sub-models (it checks itself)."""
    from jaxtog.models.grasp_rcnn import CANDIDATE_SCORES
    ap.add_argument("--segmenter", required=required, help="class-agnostic Mask R-CNN workdir (train.segmenter)")
    ap.add_argument("--matcher", required=required, help="object matcher workdir (train.matcher)")
    ap.add_argument("--grasp-detector", required=required, help="oriented grasp detector workdir (train.grasp_detector)")
    ap.add_argument("--extractor", default="classical", help="AffCorrs extractor (classical | backbone | dino_vits8)")
    ap.add_argument("--affcorrs-preset", default="synthetic_tuned",
                    help="eval.umd_i preset: synthetic_tuned (default) | affcorrs (the paper's) | tuned (on UMD_i)")
    ap.add_argument("--affcorrs-set", action="append", default=[], metavar="KEY=VALUE",
                    help="AffCorrsConfig override (as eval.umd_i --set)")
    ap.add_argument("--segment-threshold", type=float, default=None, help="default 0.9 (OS-TOG)")
    ap.add_argument("--grasp-threshold", type=float, default=None, help="default 0.5 (OS-TOG)")
    ap.add_argument("--grasp-candidate-score", choices=CANDIDATE_SCORES, default=None,
                    help="class (default, OS-TOG's): each angle's softmax score; grasp (an option): one "
                         "candidate per RoI at its best angle, scored 1 - P(invalid)")
    ap.add_argument("--max-match-distance", type=float, default=None,
                    help="nearest segment farther than this from the reference: no match")
    ap.add_argument("--max-segments", type=int, default=16)
    ap.add_argument("--flip-search", action="store_true",
                    help="the transfer also tries the mirrored reference (AffCorrs' flip hypothesis; off in OS-TOG)")
    ap.add_argument("--transfer-rotation-search", action="store_true",
                    help="AffCorrs chooses the reference's turn by its own pooled embedding (an option; OS-TOG "
                         "uses the matcher's choice)")
    ap.add_argument("--match-rotations", action="store_true",
                    help="match against the nearest of the reference's 8 turns (an option; OS-TOG matches the "
                         "reference as stored)")


def build_ostog(args: argparse.Namespace, database):
    """An :class:`~jaxtog.ostog.OSTOG` from :func:`add_model_args`' options."""
    from jaxtog.ostog import GRASP_THRESHOLD, OSTOG, SEGMENT_THRESHOLD
    extractor, config = affcorrs_setup(args.extractor, args.affcorrs_preset, args.affcorrs_set, args.matcher)
    return OSTOG.from_workdirs(
        segmenter=args.segmenter, matcher=args.matcher, grasp_detector=args.grasp_detector, database=database,
        extractor=extractor, affcorrs_config=config,
        segment_threshold=SEGMENT_THRESHOLD if args.segment_threshold is None else args.segment_threshold,
        grasp_threshold=GRASP_THRESHOLD if args.grasp_threshold is None else args.grasp_threshold,
        max_match_distance=args.max_match_distance, max_segments=args.max_segments,
        match_rotations=bool(getattr(args, "match_rotations", False)),
        flip_search=bool(getattr(args, "flip_search", False)),
        transfer_rotation_search=bool(getattr(args, "transfer_rotation_search", False)),
        grasp_candidate_score=getattr(args, "grasp_candidate_score", None))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.ostog", description=__doc__.split("\n")[0])
    ap.add_argument("--image", required=True, help="scene image (any size)")
    ap.add_argument("--object", required=True, help="object name of the database")
    ap.add_argument("--task", required=True, help="task name of the database")
    ap.add_argument("--database", default=None, help="OS-TOG database JSON")
    ap.add_argument("--out", required=True, help="picture of the six panels (png/jpg)")
    ap.add_argument("--json", default=None, help="also write the numbers here")
    add_model_args(ap)
    args = ap.parse_args(argv)
    from jaxtog import viz
    from jaxtog.data import io
    from jaxtog.database import DatabaseError, load_database
    db_path = args.database or default_database()
    if db_path is None:
        print("error: no --database given and no synthetic default dataset is built "
              "(python -m sim.make_dataset writes one: DIR/reference/database.json)", file=sys.stderr)
        return 2
    try:
        db = load_database(db_path)
        image = io.read_rgb(args.image)
    except (DatabaseError, io.DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from jaxtog.ostog import check_question
    try:
        check_question(db, args.object, args.task)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ostog = build_ostog(args, db)
    res = ostog.predict(image, args.object, args.task)
    print(res.summary())
    print(f"wrote {viz.save_image(args.out, draw_result(image, res))}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result_json(res), indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
