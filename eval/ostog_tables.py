"""OS-TOG on the synthetic test scenes: Table V (affordance recognition) and the speed split.

::

    python -m eval.ostog_tables --segmenter S --matcher M --grasp-detector G \\
        [--data DIR] [--split validation_0] [--images N] [--inter-refs 3] [--speed] [--out FILE]

Table V. For every test image and every database object whose category is in it with at
least 100 visible pixels (one *presentation*), the pipeline (:class:`jaxtog.ostog.OSTOG`) segments the scene and
matches the object. *Detected*: some kept segment covers an instance of that category
(mask IoU >= 0.5); *matched*: the chosen segment does. Where it is matched, every
affordance ``a`` of the object is transferred onto the chosen segment and scored against
the rendered part mask of the instance the segment lies on (``affordance/<stem>.png``
bit ``a`` within the instance's mask; parts hidden in the view are skipped and counted):

* **intra-class**: the reference is the object's own database entry (what the pipeline
  does for a task ``"a"``);
* **inter-class**: the reference is another database object that has ``a`` (up to
  ``--inter-refs`` of them, a seeded sample), its rotation chosen the same way;
* the **floor**: the whole chosen segment as the prediction.

IoU and F^w (:mod:`jaxtog.metrics.affordance`) are computed on the box of the instance
and the segment together, grown by 8 pixels; the table gives the mean per affordance and
the mean over affordances, with the matching rate beside it.

``--oracle``: the transfer stage alone, given what the earlier stages should have found.
The segmenter is replaced by the ground truth (every instance with at least 100 visible
pixels, score 1) and matching by the true category (the largest instance of the object);
no segmenter or grasp detector is needed. The rotation is still chosen by the matcher when
``--matcher`` is given, else it is 0 degrees (stated in the table). The floor is given the
same ground-truth segment, so both rows have the same inputs.

Speed (``--speed``): one 640 x 480 test scene, an (object, task) whose answer needs a
transfer; after ``--warmup`` calls, the median of ``--repeats`` calls of
:meth:`~jaxtog.OSTOG.predict` per stage (each stage waited for with
``jax.block_until_ready``, except that since 2026-12-25 the grasp detector runs on the device
while the host magnifies the segments: its row is its dispatch plus the wait left after the
embedding, whose row then holds the grasp detector's queued device time; the reference
embeddings and AffCorrs' reference encoding are cached per object after the first call, so
``reference`` is then ~0; the scene's side, AffCorrs' target encoding included, is
recomputed every call).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from eval.ostog import add_model_args, build_ostog
from jaxtog.database import Constraint, load_database
from jaxtog.metrics.affordance import mask_iou, weighted_f_measure
from sim import trial_data as td

MATCH_IOU = 0.5
CROP_MARGIN = 8
MIN_VISIBLE = 100      # pixels: a category whose instances show fewer is not presented


# ============================================================================ ground truth
@dataclasses.dataclass
class SceneTruth:
    """A rendered test image and its labels: instance ``ids [K]``, ``categories``,
    ``masks [K, H, W]`` and the affordance bit image ``bits [H, W]`` (bit k - 1 = id k)."""

    image: np.ndarray
    ids: np.ndarray
    categories: list[str]
    masks: np.ndarray
    bits: np.ndarray

    @classmethod
    def load(cls, img: td.ImageRecord) -> "SceneTruth":
        from jaxtog.data.io import read_label_image, read_rgb
        from sim.scene import load_scene
        inst = read_label_image(img.path("seg_mask_instances_combi", "png"), "instance mask")
        cats = {o.instance_id: o.category for o in load_scene(img.path("scene", "json")).objects}
        ids = np.unique(inst)
        ids = ids[ids > 0]
        return cls(read_rgb(img.path("rgb", "png")), ids, [cats.get(int(i), "?") for i in ids],
                   inst[None] == ids[:, None, None], read_label_image(img.path("affordance", "png"), "affordance"))

    def affordance(self, k: int, name: str) -> np.ndarray:
        from jaxtog.affordances import affordance_id
        return self.masks[k] & ((self.bits >> (affordance_id(name) - 1)) & 1 > 0)

    def region(self, k: int, c: Constraint) -> np.ndarray:
        """The task region of instance ``k`` under a constraint (the database's rule)."""
        if c.kind == "whole":
            return self.masks[k].copy()
        part = self.affordance(k, c.affordance)
        return part if c.kind == "part" else self.masks[k] & ~part

    def hit(self, mask: np.ndarray) -> tuple[int, float]:
        """``(instance index with the highest mask IoU, that IoU)``; (-1, 0) without instances."""
        if not len(self.ids):
            return -1, 0.0
        inter = (self.masks & mask).sum((1, 2))
        union = (self.masks | mask).sum((1, 2))
        iou = inter / np.maximum(union, 1)
        k = int(np.argmax(iou))
        return k, float(iou[k])


def crop_scores(pred: np.ndarray, gt: np.ndarray, around: np.ndarray) -> tuple[float, float]:
    """``(IoU, F^w)`` of ``pred`` against ``gt`` on the box of ``around`` + 8 px."""
    ys, xs = np.nonzero(around)
    h, w = gt.shape
    sl = np.s_[max(ys.min() - CROP_MARGIN, 0):min(ys.max() + 1 + CROP_MARGIN, h),
               max(xs.min() - CROP_MARGIN, 0):min(xs.max() + 1 + CROP_MARGIN, w)]
    return mask_iou(pred[sl], gt[sl]), weighted_f_measure(pred[sl], gt[sl])


# ============================================================================ oracle
class TruthSegmenter:
    """OS-TOG's segmenter replaced by the ground truth (``--oracle``): every instance of
    the image set with :meth:`show` that has >= ``min_pixels`` visible pixels, score 1."""

    def __init__(self, min_pixels: int = MIN_VISIBLE):
        self.min_pixels = min_pixels
        self.truth: SceneTruth | None = None

    def show(self, truth: SceneTruth) -> None:
        self.truth = truth

    def __call__(self, image: np.ndarray) -> dict:
        from jaxtog.data.schema import masks_to_boxes
        t = self.truth
        if t is None or t.image.shape != image.shape or not np.array_equal(t.image, image):
            raise ValueError("TruthSegmenter: show() the image's SceneTruth before segmenting it")
        masks = t.masks[t.masks.sum((1, 2)) >= self.min_pixels]
        return {"boxes": masks_to_boxes(masks), "scores": np.ones(len(masks), np.float32), "masks": masks,
                "num_valid": len(masks)}


def no_grasps(image: np.ndarray) -> dict:
    """A grasp detector that finds nothing (Table V does not use grasps)."""
    return {"grasps": np.zeros((0, 5), np.float32), "scores": np.zeros(0, np.float32),
            "classes": np.zeros(0, np.int32), "num_valid": 0}


def no_embedding(crops: np.ndarray) -> np.ndarray:
    """An embedder without information: every rotation ties, so 0 degrees is chosen."""
    return np.zeros((len(crops), 1), np.float32)


def oracle_match(truth: SceneTruth, scene, category: str) -> tuple[int, str]:
    """``(segment index, status)``: the segment on the largest instance of ``category``."""
    best, chosen = 0, -1
    for i, m in enumerate(scene.segments.masks):
        k, iou = truth.hit(m)
        if iou >= MATCH_IOU and truth.categories[k] == category and m.sum() > best:
            best, chosen = int(m.sum()), i
    return chosen, "oracle" if chosen >= 0 else "no_segment"


# ============================================================================ Table V
def visible_categories(img: td.ImageRecord, min_pixels: int = MIN_VISIBLE) -> tuple[list[str], list[str]]:
    """``(categories with an instance of >= min_pixels visible pixels, the others)`` of an
    image, from its instance map and scene file only."""
    from jaxtog.data.io import read_label_image
    from sim.scene import load_scene
    inst = read_label_image(img.path("seg_mask_instances_combi", "png"), "instance mask")
    counts = np.bincount(inst.ravel())
    best: dict[str, int] = {}
    for o in load_scene(img.path("scene", "json")).objects:
        px = int(counts[o.instance_id]) if o.instance_id < len(counts) else 0
        best[o.category] = max(best.get(o.category, 0), px)
    return [c for c, n in best.items() if n >= min_pixels], [c for c, n in best.items() if n < min_pixels]


def presentations(truth: SceneTruth, db, min_pixels: int = MIN_VISIBLE) -> list[str]:
    """Database objects with an instance of >= ``min_pixels`` visible pixels in the image."""
    return [c for c in dict.fromkeys(truth.categories) if c in db.objects
            and max(int(truth.masks[k].sum()) for k, cat in enumerate(truth.categories) if cat == c) >= min_pixels]


def table_v(ostog, images: Sequence[td.ImageRecord], inter_refs: int = 3, seed: int = 0,
            progress: bool = True, max_seconds: float | None = None) -> dict:
    """Affordance recognition over ``images`` (module docstring): per-presentation rows and summary.

    ``max_seconds``: stop after the image during which this much time has passed (a GPU
    call has a hard limit; a table of fewer images beats none). The summary says how many
    images were scored and whether the time limit stopped it. An ``ostog`` whose
    ``segment`` is a :class:`TruthSegmenter` runs the oracle protocol (module docstring)."""
    oracle = isinstance(ostog.segment, TruthSegmenter)
    db = ostog.database
    rng = np.random.default_rng(seed)
    holders = {a: [o for o, obj in db.objects.items() if a in obj.parts]
               for obj in db.objects.values() for a in obj.parts}
    rows, scores = [], {"intra": {}, "inter": {}, "floor": {}}
    skipped = {"part not visible in the view": 0, "no other object has the affordance": 0}
    t0 = time.perf_counter()
    for n, img in enumerate(images):
        truth = SceneTruth.load(img)
        if oracle:
            ostog.segment.show(truth)
        scene = ostog.analyse(truth.image)
        for c in presentations(truth, db):
            present = [k for k, cat in enumerate(truth.categories) if cat == c]
            detected = any(truth.hit(m)[1] >= MATCH_IOU and truth.categories[truth.hit(m)[0]] == c
                           for m in scene.segments.masks)
            chosen, status = oracle_match(truth, scene, c) if oracle else ostog.match(scene, c)[1:]
            k, iou = truth.hit(scene.segments.masks[chosen]) if chosen >= 0 else (-1, 0.0)
            matched = chosen >= 0 and iou >= MATCH_IOU and truth.categories[k] == c
            row = {"image": img.key, "object": c, "instances": len(present), "detected": bool(detected),
                   "matched": bool(matched), "status": status, "match_iou": iou}
            if not oracle:      # the other matching rule on the same segments: an A/B at no cost
                other = ostog.match(scene, c, rotations=not ostog.match_rotations)[1]
                ko, io = truth.hit(scene.segments.masks[other]) if other >= 0 else (-1, 0.0)
                row["matched_other_rule"] = bool(other >= 0 and io >= MATCH_IOU and truth.categories[ko] == c)
            rows.append(row)
            if not matched:
                continue
            seg_mask = scene.segments.masks[chosen]
            around = seg_mask | truth.masks[k]
            angle, _ = ostog.choose_rotation(scene, chosen, c)
            for a, part in db.objects[c].parts.items():
                gt = truth.affordance(k, a)
                if not gt.any():
                    skipped["part not visible in the view"] += 1
                    continue
                pred = ostog.region(scene, chosen, c, part, angle)
                scores["intra"].setdefault(a, []).append(crop_scores(pred, gt, around))
                scores["floor"].setdefault(a, []).append(crop_scores(seg_mask, gt, around))
                others = [o for o in holders[a] if o != c]
                if not others:
                    skipped["no other object has the affordance"] += 1
                    continue
                for o in rng.permutation(others)[:inter_refs]:
                    o = str(o)
                    ang, _ = ostog.choose_rotation(scene, chosen, o)
                    pred = ostog.region(scene, chosen, o, db.objects[o].parts[a], ang)
                    scores["inter"].setdefault(a, []).append(crop_scores(pred, gt, around))
        if progress:
            print(f"\r  {n + 1}/{len(images)} images, {len(rows)} presentations, "
                  f"{time.perf_counter() - t0:.0f}s", end="", flush=True)
        if max_seconds is not None and time.perf_counter() - t0 >= max_seconds:
            break
    if progress:
        print(flush=True)
    summary = summarise(rows, scores)
    summary["oracle"] = oracle
    summary["match_rotations"] = bool(getattr(ostog, "match_rotations", False))
    if rows and "matched_other_rule" in rows[0]:
        summary["matching_rate_other_rule"] = sum(r["matched_other_rule"] for r in rows) / len(rows)
    summary["images_scored"] = n + 1 if images else 0
    summary["stopped_by_time"] = bool(images) and n + 1 < len(images)
    return {"rows": rows, "summary": summary, "skipped": skipped}


def summarise(rows: list[dict], scores: dict) -> dict:
    n = len(rows)
    out = {"presentations": n, "detected": sum(r["detected"] for r in rows),
           "matched": sum(r["matched"] for r in rows)}
    # None, not NaN, where nothing was counted: the JSON stays strict (io.read_json refuses NaN)
    out["detection_rate"] = out["detected"] / n if n else None
    out["matching_rate"] = out["matched"] / n if n else None
    for split, per in scores.items():
        affs = {a: {"iou": float(np.mean([s[0] for s in v])), "fw": float(np.mean([s[1] for s in v])),
                    "pairs": len(v)} for a, v in sorted(per.items())}
        out[split] = {"per_affordance": affs,
                      "mean_iou": float(np.mean([v["iou"] for v in affs.values()])) if affs else None,
                      "mean_fw": float(np.mean([v["fw"] for v in affs.values()])) if affs else None,
                      "pairs": sum(v["pairs"] for v in affs.values())}
    return out


def _num(x: float | None, width: int, fmt: str = ".3f") -> str:
    """``x`` formatted to ``width``, or ``-`` where there is no value (nothing scored)."""
    return f"{'-':>{width}s}" if x is None else f"{x:{width}{fmt}}"


def format_table_v(s: dict) -> str:
    pct = lambda r: "-" if r is None else f"{100 * r:.1f} %"
    scored = s.get("images_scored")
    where = "" if scored is None else f"{scored} images{' (stopped by its time limit)' if s.get('stopped_by_time') else ''}, "
    given = (" -- ORACLE (ground-truth segments and match given; only the transfer is measured)"
             if s.get("oracle") else "")
    lines = [f"Table V (synthetic test scenes){given}: {where}{s['presentations']} presentations; object detected "
             f"{s['detected']} ({pct(s['detection_rate'])}), matched {s['matched']} "
             f"({pct(s['matching_rate'])}); IoU / F^w where matched",
             f"  {'affordance':12s} {'intra IoU':>9s} {'F^w':>6s} {'n':>5s}   {'inter IoU':>9s} {'F^w':>6s} {'n':>5s}"
             f"   {'floor IoU':>9s} {'F^w':>6s}"]
    if s.get("matching_rate_other_rule") is not None:
        rule = ("the reference as stored" if s.get("match_rotations")
                else "the nearest of the reference's 8 turns (an option, not OS-TOG's)")
        lines.insert(1, f"  matched if matching used {rule}: {pct(s['matching_rate_other_rule'])} "
                        "(same segments; scores below use the pipeline's rule)")
    affs = sorted(set(s["intra"]["per_affordance"]) | set(s["inter"]["per_affordance"]))
    none = {"iou": None, "fw": None, "pairs": 0}
    for a in affs:
        i, e, f = (s[k]["per_affordance"].get(a, none) for k in ("intra", "inter", "floor"))
        lines.append(f"  {a:12s} {_num(i['iou'], 9)} {_num(i['fw'], 6)} {i['pairs']:5d}   {_num(e['iou'], 9)} "
                     f"{_num(e['fw'], 6)} {e['pairs']:5d}   {_num(f['iou'], 9)} {_num(f['fw'], 6)}")
    lines.append(f"  {'mean':12s} {_num(s['intra']['mean_iou'], 9)} {_num(s['intra']['mean_fw'], 6)} "
                 f"{s['intra']['pairs']:5d}   {_num(s['inter']['mean_iou'], 9)} {_num(s['inter']['mean_fw'], 6)} "
                 f"{s['inter']['pairs']:5d}   {_num(s['floor']['mean_iou'], 9)} {_num(s['floor']['mean_fw'], 6)}"
                 "   goal: mean IoU >= 0.80 (both)")
    return "\n".join(lines)


# ============================================================================ speed
def speed(ostog, images: Sequence[td.ImageRecord], warmup: int = 3, repeats: int = 20,
          size: tuple[int, int] = (480, 640)) -> dict:
    """Median per-stage milliseconds of ``predict`` on the first ``size`` (H, W) image with
    an object that has a part task (module docstring)."""
    db = ostog.database
    for img in images:
        truth = SceneTruth.load(img)
        if truth.image.shape[:2] != tuple(size):
            continue
        for c in presentations(truth, db):
            tasks = [t for t, task in db.tasks.items()
                     if task.constraint.kind != "whole" and task.constraint.affordance in db.objects[c].parts]
            if tasks:
                break
        else:
            continue
        break
    else:
        raise SystemExit(f"speed: no {size[1]}x{size[0]} test image with an object and a part task")
    task = tasks[0]
    # The database side stays cached (references are encoded once); the scene side is
    # recomputed every call, as for a new image.
    forget = getattr(ostog.transfer, "forget_targets", lambda: None)
    for _ in range(warmup):
        forget()
        ostog.predict(truth.image, c, task)
    runs = []
    for _ in range(repeats):
        forget()
        runs.append(ostog.predict(truth.image, c, task).timings_ms)
    stages = list(dict.fromkeys(k for r in runs for k in r))
    med = {k: float(np.median([r.get(k, 0.0) for r in runs])) for k in stages}
    import jax
    return {"image": img.key, "size": list(size), "object": c, "task": task, "warmup": warmup, "repeats": repeats,
            "device": str(jax.devices()[0].device_kind), "median_ms": med,
            "statuses": sorted({ostog.predict(truth.image, c, task).status})}


def format_speed(s: dict) -> str:
    med = s["median_ms"]
    parts = ", ".join(f"{k} {v:.2f}" for k, v in med.items() if k != "total")
    return (f"OS-TOG speed ({s['device']}, {s['size'][1]}x{s['size'][0]} {s['image']}, {s['object']} / {s['task']}, median of "
            f"{s['repeats']} after {s['warmup']} warm-up): total {med['total']:.1f} ms per scene "
            f"(goal <= 30 ms)\n  per stage (ms): {parts}")


# ============================================================================ main
def build_oracle(args: argparse.Namespace, db):
    """The ``--oracle`` pipeline: :class:`TruthSegmenter`, the matcher only for the rotation
    (none: 0 degrees), no grasp detector; AffCorrs as the real pipeline builds it."""
    from eval.ostog import affcorrs_setup
    from jaxtog.ostog import OSTOG
    extractor, config = affcorrs_setup(args.extractor, args.affcorrs_preset, args.affcorrs_set, args.matcher)
    embed, embed_ref = no_embedding, None
    if args.matcher:
        from jaxtog.ostog_models import MatcherEmbedder
        emb = MatcherEmbedder.from_workdir(args.matcher)
        embed, embed_ref = emb, emb.embed_references
    # every instance is a segment: no cap below a scene's instance count
    return OSTOG(TruthSegmenter(), embed, no_grasps, db, extractor, affcorrs_config=config,
                 embed_reference=embed_ref, segment_threshold=0.0, max_segments=max(args.max_segments, 64),
                 flip_search=args.flip_search, transfer_rotation_search=args.transfer_rotation_search)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.ostog_tables", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a sim.make_dataset folder (test scenes + reference/database.json)")
    ap.add_argument("--split", default="validation_0", help="data_split/<name>.txt; 'all' = every image")
    ap.add_argument("--images", type=int, default=0, help="at most this many images (0 = all), a seeded sample")
    ap.add_argument("--inter-refs", type=int, default=3)
    ap.add_argument("--max-seconds", type=float, default=None,
                    help="Table V stops after the image during which this many seconds passed (reported)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", action="store_true", help="also time the stages")
    ap.add_argument("--speed-only", action="store_true")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default=None, help="JSON of every row and summary")
    ap.add_argument("--oracle", action="store_true",
                    help="Table V of the transfer alone: ground-truth segments and match (no segmenter or grasp "
                         "detector needed; --matcher, if given, still chooses the rotation, else 0 degrees)")
    add_model_args(ap, required=False)
    args = ap.parse_args(argv)
    if args.oracle and (args.speed or args.speed_only):
        ap.error("--speed times the real pipeline; it cannot run with --oracle")
    missing = [f"--{k.replace('_', '-')}" for k in ("segmenter", "matcher", "grasp_detector")
               if getattr(args, k) is None and not args.oracle]
    if missing:
        ap.error(f"the following arguments are required (or --oracle): {', '.join(missing)}")
    root = Path(args.data)
    images = td.discover_images(root, None if args.split == "all" else args.split)
    if args.images and len(images) > args.images:
        pick = np.sort(np.random.default_rng(args.seed).choice(len(images), args.images, replace=False))
        images = [images[i] for i in pick]
    db = load_database(root / "reference" / "database.json")
    ostog = build_oracle(args, db) if args.oracle else build_ostog(args, db)
    out = {"oracle": args.oracle,
           "rotation": ("AffCorrs' own search" if args.transfer_rotation_search
                        else "matcher" if args.matcher else "0 degrees"),
           "flip_search": args.flip_search,
           "command": "python -m eval.ostog_tables " + " ".join(sys.argv[1:] if argv is None else argv),
           "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "data": str(root), "split": args.split,
           "images": len(images), "segment_threshold": ostog.segment_threshold,
           "grasp_threshold": ostog.grasp_threshold}
    if not args.speed_only:
        t0 = time.perf_counter()
        res = table_v(ostog, images, args.inter_refs, args.seed, max_seconds=args.max_seconds)
        out["table_v"] = res
        print(format_table_v(res["summary"]))
        if args.oracle:
            print(f"  rotation: {out['rotation']} (the oracle replaces segmentation and matching only)")
        print("  skipped: " + ", ".join(f"{v} {k}" for k, v in res["skipped"].items())
              + f"; {time.perf_counter() - t0:.0f}s")
    if args.speed or args.speed_only:
        out["speed"] = speed(ostog, images, args.warmup, args.repeats)
        print(format_speed(out["speed"]))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1, default=float))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
