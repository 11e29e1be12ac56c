"""Grasp sources for :mod:`eval.sim_trials`: what each trial grasps, and the report over them.

A source turns dataset images into trial requests and the finished trials into printed
lines and a JSON summary. ``--grasps NAME`` builds one from :data:`GRASP_SOURCES`
(register more with :func:`register_source`):

* ``gt`` (:class:`GroundTruthSource`): the ground-truth rectangles; label quality.
* ``gsmr`` (:class:`GSMRSource`): the top GSMR-CNN detection per (image, target);
  the Table III layout.
* ``ostog``: OS-TOG's Table VI, in :mod:`eval.sim_source_ostog` (registered when that
  module is imported, as :mod:`eval.sim_trials` does).
"""
from __future__ import annotations

import argparse
import math
from typing import Callable, Sequence

import numpy as np

from jaxtog.data.schema import SkipCounter
from sim import trial_data as td

GRASP_SOURCES: dict[str, Callable[[argparse.Namespace], "GraspSource"]] = {}


def register_source(name: str):
    """Class decorator: ``--grasps name`` builds the class from the parsed arguments."""
    def wrap(cls):
        GRASP_SOURCES[name] = cls
        return cls
    return wrap


class GraspSource:
    """What a grasp source provides: trial requests, and a report over finished trials."""

    name = "?"

    def requests(self, images: Sequence[td.ImageRecord], n: int, rng: np.random.Generator
                 ) -> list[td.TrialRequest]:
        raise NotImplementedError

    def report(self, rows: list[dict]) -> tuple[str, dict]:
        raise NotImplementedError


def rate(k: int, n: int) -> str:
    """``"k/n (p %)"``, or ``"k/0"``."""
    return f"{k}/{n} ({100.0 * k / n:.1f} %)" if n else f"{k}/0"


# --------------------------------------------------------------------------- ground truth
@register_source("gt")
class GroundTruthSource(GraspSource):
    name = "gt"

    def __init__(self, args: argparse.Namespace):
        self.pose = getattr(args, "gt_pose", "image")
        self.skips = SkipCounter()           # labels left out by the reader (td.read_labels)

    def requests(self, images, n, rng):
        reqs = []
        for img in images:
            grasps, meta = td.read_labels(img, self.skips)
            for k, (g, m) in enumerate(zip(grasps, meta)):
                world = td.label_world_grasp(m) if self.pose == "world" else None
                reqs.append(td.TrialRequest(img, int(m["instance_id"]), g, world,
                                            {"label": k, "label_part": m.get("part", ""),
                                             "label_world": m.get("world", {})}))
        if n and len(reqs) > n:
            reqs = [reqs[i] for i in np.sort(rng.choice(len(reqs), n, replace=False))]
        return reqs

    def report(self, rows):
        ran = [r for r in rows if not r["skipped"]]
        stable = [r for r in ran if not r["unstable"]]
        ok = sum(r["success"] for r in stable)
        lines = [f"label quality (ground-truth grasps that lift their object): {rate(ok, len(stable))}"
                 f"   goal >= 95 %",
                 f"  trials {len(rows)}: ran {len(ran)}, unstable worlds {len(ran) - len(stable)} "
                 f"(excluded), skipped {len(rows) - len(ran)}"]
        skips: dict[str, int] = {}
        for r in rows:
            if r["skipped"]:
                skips[r["skipped"]] = skips.get(r["skipped"], 0) + 1
        for why, k in sorted(skips.items()):
            lines.append(f"    skipped {k}: {why}")
        if self.skips.total:
            lines.append(f"  labels the reader left out: {self.skips.report()}")
        modes = {"missed (no pad touched it)": 0, "slipped (touched, not held)": 0,
                 "held but slid down the pads": 0}
        for r in stable:
            if r["success"]:
                continue
            if r["touch_grasp"] == [-1, -1]:
                modes["missed (no pad touched it)"] += 1
            elif -1 in r["touch_end"]:
                modes["slipped (touched, not held)"] += 1
            else:
                modes["held but slid down the pads"] += 1
        lines.append("  failures: " + ", ".join(f"{k} {v}" for k, v in modes.items()))
        by_cat: dict[str, list[int]] = {}
        for r in stable:
            c = by_cat.setdefault(r["category"], [0, 0])
            c[0] += int(r["success"])
            c[1] += 1
        lines.append(f"  {'category':14s} {'success':>16s}")
        for cat, (k, n) in sorted(by_cat.items(), key=lambda kv: kv[1][0] / max(kv[1][1], 1)):
            lines.append(f"  {cat:14s} {rate(k, n):>16s}")
        summary = {"label_quality": ok / len(stable) if stable else float("nan"), "stable_trials": len(stable),
                   "unstable": len(ran) - len(stable), "skipped": skips, "labels_left_out": dict(self.skips.counts),
                   "failure_modes": modes,
                   "per_category": {c: {"success": k, "trials": n} for c, (k, n) in by_cat.items()}}
        pose = _pose_errors(ran)
        if pose:
            summary["pose_vs_label_3d"] = pose
            lines.append(f"  image->world pose vs the label's 3D grasp: centre xy error median "
                         f"{pose['xy_median_mm']:.1f} mm (95 % {pose['xy_p95_mm']:.1f}), angle median "
                         f"{pose['angle_median_deg']:.2f} deg, opening +{pose['opening_median_mm']:.1f} mm")
        return "\n".join(lines), summary


def _pose_errors(rows: list[dict]) -> dict | None:
    xy, ang, op = [], [], []
    for r in rows:
        w = r["info"].get("label_world") or {}
        if not w or r["world"] is None:
            continue
        c, ax = np.asarray(w["centre"]), w["axis"]
        xy.append(float(np.hypot(r["world"]["pos"][0] - c[0], r["world"]["pos"][1] - c[1])))
        d = (r["world"]["angle"] - math.atan2(ax[1], ax[0]) + math.pi / 2) % math.pi - math.pi / 2
        ang.append(abs(d))
        op.append(r["world"]["opening"] - float(w["opening"]))
    if not xy:
        return None
    return {"xy_median_mm": 1e3 * float(np.median(xy)), "xy_p95_mm": 1e3 * float(np.percentile(xy, 95)),
            "angle_median_deg": math.degrees(float(np.median(ang))),
            "opening_median_mm": 1e3 * float(np.median(op))}


# --------------------------------------------------------------------------- GSMR-CNN
@register_source("gsmr")
class GSMRSource(GraspSource):
    """Top detection per (image, target): matched to ground truth, its grasp executed.

    Two readings of "detected", both reported:

    * *instance*: the top detection is the presented object itself;
    * *category*: it is an instance of the presented object's category. That is what
      GSMR-CNN is trained and scored (Tables I/II) to find: its ground truth is every
      instance of the target's category. The synthetic scenes draw categories with
      replacement, so a scene can hold two instances of the category. The top detection of
      the other one is a false positive in the instance reading and a hit in this one.

    Every category-level hit is executed, on the instance it matched; the instance columns
    count only the trials on the presented object."""

    name = "gsmr"
    iou_threshold = 0.5

    def __init__(self, args: argparse.Namespace):
        if not args.workdir:
            raise SystemExit("--grasps gsmr needs --workdir (a train.gsmr run folder)")
        from jaxtog.predict import GSMRPredictor
        self.predictor = GSMRPredictor.from_workdir(args.workdir,
                                                    score_threshold=getattr(args, "score_threshold", None))
        self.presentations: list[dict] = []

    @staticmethod
    def _instances(img: td.ImageRecord) -> tuple[np.ndarray, np.ndarray]:
        from jaxtog.data.io import read_label_image
        from jaxtog.data.schema import masks_to_boxes
        inst = read_label_image(img.path("seg_mask_instances_combi", "png"), "instance mask")
        ids = np.unique(inst)
        ids = ids[ids > 0]
        return ids, masks_to_boxes(inst[None] == ids[:, None, None]) if len(ids) else np.zeros((0, 4))

    @staticmethod
    def _other_view(img: td.ImageRecord) -> td.ImageRecord:
        views = sorted(p.stem for p in (img.seq / "rgb").glob("*.png") if p.stem != img.stem)
        return td.ImageRecord(img.seq, views[0]) if views else img

    def requests(self, images, n, rng):
        from jaxtog.data.io import read_label_image, read_rgb
        from jaxtog.data.targets import cut_target
        from jaxtog.geometry import box_iou
        pairs = []
        for img in images:
            ids, _ = self._instances(img)
            pairs += [(img, int(i)) for i in ids]
        if n and len(pairs) > n:
            pairs = [pairs[i] for i in np.sort(rng.choice(len(pairs), n, replace=False))]
        from sim.scene import load_scene
        reqs = []
        cached: dict[str, tuple] = {}                 # pairs come grouped by image
        for img, target in pairs:
            if img.key not in cached:
                cached.clear()
                ref = self._other_view(img)
                cached[img.key] = (
                    {o.instance_id: o.category for o in load_scene(img.path("scene", "json")).objects},
                    read_rgb(img.path("rgb", "png")), *self._instances(img), ref,
                    read_label_image(ref.path("seg_mask_instances_combi", "png"), "instance mask"))
            cats, scene, ids, boxes, ref, ref_inst = cached[img.key]
            mask = ref_inst == target
            if not mask.any():                      # hidden in the other view: same view
                ref, mask = img, read_label_image(img.path("seg_mask_instances_combi", "png")) == target
            ys, xs = np.nonzero(mask)
            box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float32)
            target_img = cut_target(read_rgb(ref.path("rgb", "png")), mask, box,
                                    self.predictor.target_size, "mean")
            det = self.predictor.predict(scene, target_img)
            category = cats.get(target, "?")
            pres = {"image": img.key, "target": target, "category": category, "score": None, "matched": None,
                    "matched_category": None, "detected": False, "false_positive": False,
                    "category_detected": False, "category_false_positive": False}
            if det["num_valid"] > 0:
                top = int(np.argmax(det["scores"][:det["num_valid"]]))
                iou = box_iou(det["boxes"][top:top + 1].astype(np.float64), boxes.astype(np.float64))[0] \
                    if len(boxes) else np.zeros(0)
                hit = int(ids[int(np.argmax(iou))]) if len(iou) and iou.max() >= self.iou_threshold else -1
                same_category = hit >= 0 and category != "?" and cats.get(hit) == category
                pres.update(score=float(det["scores"][top]), matched=hit, matched_category=cats.get(hit),
                            detected=hit == target, false_positive=hit != target,
                            category_detected=same_category, category_false_positive=not same_category)
                if same_category:
                    reqs.append(td.TrialRequest(img, hit, np.asarray(det["grasps"][top], np.float64),
                                                info={"presentation": len(self.presentations),
                                                      "score": pres["score"], "exact": hit == target}))
            self.presentations.append(pres)
        return reqs

    COUNTS = ("trials", "detected", "success", "false_positives", "unstable",
              "category_detected", "category_success", "category_false_positives", "category_unstable")

    def report(self, rows):
        by_pres = {r["info"]["presentation"]: r for r in rows}
        cats: dict[str, dict[str, int]] = {}
        for i, p in enumerate(self.presentations):
            r = by_pres.get(i)
            c = cats.setdefault(p["category"], dict.fromkeys(self.COUNTS, 0))
            c["trials"] += 1
            c["detected"] += int(p["detected"])
            c["false_positives"] += int(p["false_positive"])
            c["category_detected"] += int(p["category_detected"])
            c["category_false_positives"] += int(p["category_false_positive"])
            if r and not r["skipped"]:
                c["category_success"] += int(r["success"])
                c["category_unstable"] += int(r["unstable"])
                if p["detected"]:
                    c["success"] += int(r["success"])
                    c["unstable"] += int(r["unstable"])
        lines = ["Table III layout (simulated): per object, detected / presented, grasp success over "
                 "detected, false positives; as the presented instance, and as any instance of its "
                 "category (what GSMR-CNN is trained to find)",
                 f"  {'':14s} {'---- the presented instance ----':>45s}   {'---- any instance of its category ----':>47s}",
                 f"  {'object':14s} {'detected':>14s} {'grasp success':>18s} {'false pos.':>10s}"
                 f"   {'detected':>16s} {'grasp success':>18s} {'false pos.':>10s}"]
        tot = dict.fromkeys(self.COUNTS, 0)
        for cat in sorted(cats) + ["total"]:
            c = tot if cat == "total" else cats[cat]
            if cat != "total":
                for k in tot:
                    tot[k] += c[k]
            lines.append(f"  {cat:14s} {rate(c['detected'], c['trials']):>14s} "
                         f"{rate(c['success'], c['detected']):>18s} {c['false_positives']:>10d}"
                         f"   {rate(c['category_detected'], c['trials']):>16s} "
                         f"{rate(c['category_success'], c['category_detected']):>18s} "
                         f"{c['category_false_positives']:>10d}")
        if tot["category_unstable"]:
            lines.append(f"  ({tot['category_unstable']} detected trials had unstable worlds "
                         f"({tot['unstable']} on the presented instance): counted as not successful)")
        return "\n".join(lines), {"per_category": cats, "total": tot, "presentations": self.presentations}
