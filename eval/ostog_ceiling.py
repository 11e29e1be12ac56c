"""How often OS-TOG's task region can hold a grasp at all: the ground-truth ceiling of
Table VI's "grasp in the task region" (no model involved).

    python -m eval.ostog_ceiling --data DIR [--split NAME] [--images N] [--json OUT]

Table VI (:mod:`eval.sim_source_ostog`) counts a matched presentation as *in region* when
the chosen grasp's centre pixel lies in the instance's ground-truth task region. Here every
presentation gets the best grasp detector there could be: the instance's own labelled
grasps (``Annotations``, the rectangles the synthetic world writes). For every (image,
database object with an instance of >= 100 visible pixels, task that applies) and every
such instance of the object's category, the table counts:

* ``region``: the task region (:meth:`eval.ostog_tables.SceneTruth.region`) is not empty;
  a "NOT a" region is empty where the visible part of the object is all ``a``;
* ``grasps``: the instance has labelled grasps;
* ``reachable``: some labelled grasp's centre pixel (``floor``, as Table VI reads it) lies in
  the region.

``reachable / presentations`` is what a pipeline with perfect segmentation, matching,
transfer and grasp candidates would score as "in region" (of matched). (Object, task) pairs
whose reference region is empty (:func:`jaxtog.database.task_answerable`) are left out and
listed, as Table VI leaves them out.

On the synthetic test set (``sim.make_dataset --scenes 200 --seed 1``, 400 images; 2-core CPU,
2026-12-25, 23 s) the ceiling is **94.9 %** of 23,736 presentations, just under the issue's
goal of 95 %. Most of the gap is instances with no labelled grasp at all (715 of 23,736:
the label generator found no grasp the gripper can make in that pose), mainly tape rolls
(ceiling 68.9 %) and boxes (83.7 %). The rest (501) is instances whose labelled grasps all
centre outside the task region, mainly "NOT grasp" on tools whose labelled grasps are all on
the handle (scissors, spatula, trowel, frying pan, mug, knife). 586 presentations of 7 pairs
with an empty reference region were left out (a banana, box, can, fruit or tape roll is all
``grasp``: ``handover``; a bowl or cup is all ``contain``: ``pouring``).

It also reports, per object, the instances on which OS-TOG's angle classes can pass 0.5 at
all (:func:`angle_majority`). A grasp's detector box does not depend on its angle, so where
the labels put many angles on one box (a sphere, a bowl seen from above), a detector that
learns them spreads the probability over the angles. On the same test set only 34 of 71 fruit
instances, 73 of 93 bowls and 67 of 76 cups have a labelled box with one angle over half of
the labels on it, against every instance of 18 of the 24 objects. The grasp detector's
``candidate_score="grasp"`` option (one candidate per RoI, scored 1 - P(invalid)) is the
lever for it.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np

from eval.ostog_tables import MIN_VISIBLE, SceneTruth
from jaxtog.database import Database, load_database, task_answerable, task_applies
from jaxtog.data.io import DatasetError
from jaxtog.data.schema import SkipCounter
from jaxtog.geometry import grasp_centres_in
from sim import trial_data as td

COUNTS = ("presentations", "region", "grasps", "reachable")


def image_rows(truth: SceneTruth, grasps: np.ndarray, grasp_ids: np.ndarray, db: Database,
               min_pixels: int = MIN_VISIBLE) -> list[dict]:
    """One row per (database object, task that applies, visible instance of its category) of
    one image: ``object, task, kind, instance, answerable, region, grasps, reachable``
    (``answerable``: :func:`jaxtog.database.task_answerable`, the reference region not empty).

    ``grasps [R, 5]`` are the image's labelled grasps and ``grasp_ids [R]`` their instance ids.
    """
    rows = []
    visible = [k for k in range(len(truth.ids)) if int(truth.masks[k].sum()) >= min_pixels]
    for obj in db.objects:
        ks = [k for k in visible if truth.categories[k] == obj]
        for task in db.tasks:
            if not ks or not task_applies(db, obj, task):
                continue
            c = db.tasks[task].constraint
            answerable = task_answerable(db, obj, task)     # else Table VI leaves the pair out
            for k in ks:
                region = truth.region(k, c)
                g = grasps[grasp_ids == truth.ids[k]]
                rows.append({"object": obj, "task": task, "kind": c.kind, "instance": int(truth.ids[k]),
                             "answerable": answerable, "region": bool(region.any()), "grasps": len(g) > 0,
                             "reachable": bool(grasp_centres_in(region, g).any())})
    return rows


def angle_majority(grasps: np.ndarray, min_iou: float = 0.5) -> float:
    """How much of one angle class the labels let a RoI hold: over the labelled grasps
    ``[G, 5]`` of one instance, the largest share that one angle bin takes among the grasps
    whose detector box (:func:`~jaxtog.models.grasp_rcnn.grasps_to_boxes_and_bins`) overlaps a
    labelled box by IoU >= ``min_iou`` (the RoI positive threshold). Where it is <= 0.5 (a
    sphere: grasps of every angle on one box), a detector that learns the labels' angle
    frequencies scores no angle above OS-TOG's 0.5. 0 without grasps."""
    from jaxtog.geometry import box_iou
    from jaxtog.models.grasp_rcnn import grasps_to_boxes_and_bins
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    if not len(g):
        return 0.0
    boxes, bins = grasps_to_boxes_and_bins(g)
    near = box_iou(boxes, boxes) >= min_iou                      # [G, G], the diagonal included
    counts = np.stack([np.bincount(bins[row], minlength=int(bins.max()) + 1) for row in near])
    return float((counts.max(1) / near.sum(1)).max())


def tally(rows: Sequence[dict], key: str) -> dict[str, dict[str, int]]:
    """``{rows[key]: {count: n}}`` over :data:`COUNTS`."""
    out: dict[str, dict[str, int]] = {}
    for r in rows:
        d = out.setdefault(r[key], dict.fromkeys(COUNTS, 0))
        d["presentations"] += 1
        for c in COUNTS[1:]:
            d[c] += int(r[c])
    return out


def ceiling(data: str | Path, split: str | None = None, images: int | None = None) -> dict:
    """Rows and tallies (per object, per constraint kind, total) of an OCID-grasp folder with a
    ``reference/database.json`` (what ``sim.make_dataset`` writes)."""
    root = Path(data)
    db_path = root / "reference" / "database.json"
    if not db_path.is_file():
        raise DatasetError(f"{db_path}: no database (this needs a synthetic dataset from sim.make_dataset)")
    db = load_database(db_path)
    recs = td.discover_images(root, split)[:images] if images else td.discover_images(root, split)
    if not recs:
        raise DatasetError(f"{root}: no images (split {split or 'all images'})")
    skips = SkipCounter()
    rows = []
    angles: dict[str, list[int]] = {}     # category -> [instances with grasps, one angle > 0.5]
    for img in recs:
        truth = SceneTruth.load(img)
        grasps, meta = td.read_labels(img, skips)
        ids = np.array([int(m["instance_id"]) for m in meta], np.int64)
        for r in image_rows(truth, grasps, ids, db):
            rows.append({"image": img.key, **r})
        for k, i in enumerate(truth.ids):
            g = grasps[ids == i]
            if len(g) and truth.categories[k] in db.objects:
                a = angles.setdefault(truth.categories[k], [0, 0])
                a[0] += 1
                a[1] += angle_majority(g) > 0.5
    if not rows:
        raise DatasetError(f"{root}: no presentation (no database object with {MIN_VISIBLE} visible pixels)")
    asked = [r for r in rows if r["answerable"]]
    total = tally(asked, "kind")
    return {"data": str(root), "split": split, "images": len(recs), "rows": rows,
            "unanswerable": {f"{o} / {t}": n for (o, t), n in
                             Counter((r["object"], r["task"]) for r in rows if not r["answerable"]).items()},
            "per_object": tally(asked, "object"), "per_kind": total,
            "angle_majority": {c: {"instances": n, "one_angle_over_half": k} for c, (n, k) in sorted(angles.items())},
            "total": {c: sum(d[c] for d in total.values()) for c in COUNTS}, "skipped_labels": skips.report()}


def format_table(result: dict) -> str:
    def pct(d):
        return f"{100 * d['reachable'] / d['presentations']:5.1f} %"

    head = f"  {'':14s} {'presentations':>13s} {'region':>8s} {'grasps':>8s} {'reachable':>10s} {'ceiling':>8s}"

    def line(name, d):
        return (f"  {name:14s} {d['presentations']:13d} {d['region']:8d} {d['grasps']:8d} "
                f"{d['reachable']:10d} {pct(d):>8s}")

    out = [f"Table VI's 'grasp in the task region', ground-truth ceiling: {result['images']} images of "
           f"{result['data']} (every visible instance; a labelled grasp's centre in the GT region)", head]
    per = result["per_object"]
    for name in sorted(per, key=lambda n: per[n]["reachable"] / per[n]["presentations"]):
        out.append(line(name, per[name]))
    out.append("  by constraint kind")
    for name, d in result["per_kind"].items():
        out.append(line(name, d))
    out.append(line("all", result["total"]))
    gone = result["unanswerable"]
    out.append(f"  left out, the reference region empty (as Table VI does): {sum(gone.values())} "
               f"({', '.join(f'{k} {n}' for k, n in gone.items()) or 'none'})")
    low = {c: d for c, d in result["angle_majority"].items() if d["one_angle_over_half"] < d["instances"]}
    out.append("  instances where some labelled box has one angle bin over half of the labels on it (else no "
               "angle can score > 0.5 for a detector that learns the labels): "
               + (", ".join(f"{c} {d['one_angle_over_half']}/{d['instances']}" for c, d in
                            sorted(low.items(), key=lambda kv: kv[1]["one_angle_over_half"] / kv[1]["instances"]))
                  or "all") + (f"; every instance of the other {len(result['angle_majority']) - len(low)} objects"
                               if low else ""))
    out.append(f"  labels: {result['skipped_labels']}")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.ostog_ceiling", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a sim.make_dataset folder (with reference/database.json)")
    p.add_argument("--split", default=None, help="a data_split file name (default: every image)")
    p.add_argument("--images", type=int, default=None, help="only the first N images")
    p.add_argument("--json", default=None, help="write the tallies (and rows) here")
    a = p.parse_args(argv)
    if a.images is not None and a.images < 1:
        p.error(f"--images must be >= 1, got {a.images}")
    try:
        result = ceiling(a.data, a.split, a.images)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_table(result))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
