"""Tune AffCorrs / classical-extractor settings on synthetic crops (never on UMD_i).

    python -m sim.make_dataset --out /tmp/syn_tune --scenes 40 --seed 5
    python -m eval.tune_affcorrs --data /tmp/syn_tune [--max-pairs 32] [--per-category 8]
        [--target-mask gt] [--out DIR]

UMD_i is a test set (there is no validation split), so the ``synthetic_tuned`` preset of
:mod:`eval.umd_i` is chosen here, on the synthetic world's part-affordance masks:

* crops (:func:`synthetic_crops`): every object instance of every view whose mask has at
  least ``min_area`` pixels, does not touch the image border and whose square crop
  (``margin`` x its larger box side, like UMD_i's object crops) holds at most
  ``max_intrusion`` of other objects' pixels; at most ``per_category`` per category (in
  file order). Object mask = the instance mask; part masks = the affordance image's bits
  of the seven UMD affordances AND the object;
* pairs: :func:`eval.affordance_transfer.benchmark_pairs` over categories, with the classes
  of an affordance read from the label maps, minus pairs of the same physical instance
  (same category and instance seed: the pool repeats instances across scenes and views),
  then the empty-part rule of the benchmark, then at most ``max_pairs`` per (intra/inter,
  affordance);
* objective: the mean of intra- and inter-class mean IoU under ``--target-mask`` (default
  ``gt``, the comparable protocol), k-means seed 0;
* search: coordinate descent from the untuned ``affcorrs`` preset over :data:`SEARCH`
  (one pass, each knob's values tried in turn with the others fixed; a change is kept
  when it raises the objective by more than ``min_gain``).

Prints every evaluation and the chosen settings as the dict to paste into
``eval.umd_i.SYNTHETIC_TUNED``; writes ``tuning.json`` to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from eval.affordance_transfer import (apply_empty_part_rule, benchmark_pairs, part_presence,
                                      run_rows, subsample)
from eval.umd_i import build_config
from jaxtog.affordances import NUM_AFFORDANCES, UMD_AFFORDANCES
from jaxtog.data.io import DatasetError, read_json, read_label_image
from jaxtog.data.ocid import OCIDGrasp
from jaxtog.data.schema import Sample, masks_to_boxes
from jaxtog.data.umd_i import affordance_classes, class_affordances_from_labels
from jaxtog.models.crf import CRFParams
from jaxtog.models.extractors import make_extractor

# Knob -> values to try (the first is the untuned value). "config.X": AffCorrsConfig,
# "extractor.X": ClassicalConfig. The values are generic multiples of the untuned ones
# (none was taken from the earlier UMD_i-tuned preset); a float for "config.crf" scales
# both CRF compatibilities (AffCorrs' 40 and 25), None drops the CRF.
SEARCH: dict[str, tuple] = {
    "config.contrast": (False, True),
    "config.unary_bg": (0.0625, 0.03, 0.0, 0.12),
    "config.crf": (1.0, 0.25, 0.1, None),
    "config.k_target": (80, 40),
    "config.k_target_bg": (80, 20),
    "extractor.coord_weight": (1.0, 0.5, 0.25, 0.0, 2.0),
    "extractor.colour_weight": (0.5, 0.25, 1.0),
    "extractor.hog_weight": (0.5, 0.25, 1.0),
    "extractor.shape_weight": (0.5, 0.0, 1.0),
}


def synthetic_crops(root: str | Path, margin: float = 1.3, min_area: int = 400,
                    max_intrusion: float = 0.03, per_category: int = 8) -> tuple[list[Sample], dict]:
    """Object crops of a ``sim.make_dataset`` folder (module doc) and the skip counts.

    Each crop is a :class:`Sample` with one instance; ``meta["instance"]`` is
    ``(category, instance seed)``, ``meta["window"]`` ``(top, left, side)`` in its image.
    """
    reader = OCIDGrasp(root, None)
    crops: list[Sample] = []
    skipped = {"small": 0, "border": 0, "too_big": 0, "crowded": 0, "category_full": 0}
    per_cat: dict[str, int] = {}
    for idx in range(len(reader)):
        s, paths = reader[idx], reader.paths(idx)
        stem = paths["rgb"].stem
        bits = read_label_image(paths["sequence"] / "affordance" / paths["rgb"].name, "affordance image")
        seeds = _instance_seeds(paths["sequence"] / "scene" / f"{stem}.json")
        h, w = s.image.shape[:2]
        for n in range(s.num_instances):
            cat, m = s.category_names[n], s.masks[n]
            if m.sum() < min_area:
                skipped["small"] += 1
                continue
            ys, xs = np.nonzero(m)
            y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
            if y0 == 0 or x0 == 0 or y1 == h or x1 == w:
                skipped["border"] += 1
                continue
            side = int(np.ceil(max(y1 - y0, x1 - x0) * margin))
            if side > min(h, w):
                skipped["too_big"] += 1
                continue
            cy, cx = (y0 + y1) // 2, (x0 + x1) // 2
            top = int(np.clip(cy - side // 2, 0, h - side))
            left = int(np.clip(cx - side // 2, 0, w - side))
            win = (slice(top, top + side), slice(left, left + side))
            others = (s.masks[:, win[0], win[1]].any(0) & ~m[win]).mean()
            if others > max_intrusion:
                skipped["crowded"] += 1
                continue
            if per_cat.get(cat, 0) >= per_category:
                skipped["category_full"] += 1
                continue
            per_cat[cat] = per_cat.get(cat, 0) + 1
            obj = m[win]
            aff = np.zeros((NUM_AFFORDANCES, side, side), bool)
            for k in range(len(UMD_AFFORDANCES)):
                aff[k] = ((bits[win] >> k) & 1 > 0) & obj
            iid = int(s.meta["instance_ids"][n])
            crops.append(Sample(
                image=np.ascontiguousarray(s.image[win]), boxes=masks_to_boxes(obj[None]),
                category_ids=s.category_ids[n:n + 1], category_names=[cat],
                grasps=np.zeros((1, 0, 5), np.float32), grasp_valid=np.zeros((1, 0), bool),
                masks=obj[None], affordance_masks=aff,
                meta={"name": f"{cat}@{stem}#{iid}", "instance": (cat, seeds.get(iid, -1)),
                      "image": str(paths["rgb"]), "window": (top, left, side)}))
    return crops, skipped


def _instance_seeds(path: Path) -> dict[int, int]:
    """Scene JSON -> {instance id: instance seed} (the pool instance it was built from)."""
    try:
        return {int(o["instance_id"]): int(o["seed"]) for o in read_json(path, "scene file")["objects"]}
    except (ValueError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: cannot read the objects' instance_id/seed ({e})") from None


def drop_same_instance(pairs: dict, crops: list[Sample]) -> tuple[dict, int]:
    """Pairs whose two crops show the same physical instance are removed; returns the
    remaining pairs and how many were removed."""
    keys = [c.meta["instance"] for c in crops]
    out, dropped = {}, 0
    for proto, per_aff in pairs.items():
        out[proto] = {}
        for aff, lst in per_aff.items():
            keep = [(i, j) for i, j in lst if keys[i] != keys[j]]
            dropped += len(lst) - len(keep)
            out[proto][aff] = keep
    return out, dropped


def tuning_pairs(crops: list[Sample], max_pairs: int, seed: int = 0) -> tuple[dict, dict]:
    """The tuning pair set (module doc) and its counts."""
    cats = [c.category_names[0] for c in crops]
    aff_classes = affordance_classes(class_affordances_from_labels(crops))
    pairs, same = drop_same_instance(benchmark_pairs(cats, aff_classes), crops)
    pairs, counts = apply_empty_part_rule(pairs, *part_presence(crops), "skip")
    return subsample(pairs, max_pairs, seed), {"same_instance_dropped": same, "empty_parts": counts}


def setting_objects(setting: dict):
    """``{"config.X": v, "extractor.X": v}`` -> (AffCorrsConfig overrides as ``--set``
    items, extractor kwargs)."""
    sets, ext = [], {}
    for key, value in setting.items():
        group, name = key.split(".", 1)
        if group == "extractor":
            ext[name] = value
        elif name == "crf":
            if value is None:
                sets.append("crf=None")
            else:
                base = CRFParams()
                sets += [f"crf.gauss_compat={base.gauss_compat * value!r}",
                         f"crf.bilateral_compat={base.bilateral_compat * value!r}"]
        else:
            sets.append(f"{name}={value!r}")
    return sets, ext


def evaluate(crops, pairs, setting: dict, protocol: str, extractor_name: str = "classical") -> dict:
    """Objective and means of one setting on the tuning pairs."""
    sets, ext = setting_objects(setting)
    extractor = make_extractor(extractor_name, **ext)
    config = build_config(extractor_name, "affcorrs", extractor.size, sets)
    res = run_rows(crops, pairs, extractor, config, [protocol], [(False, False)], [0], progress=False)
    row = next(iter(res["rows"].values()))
    floor = res["floors"][protocol]
    unscored = [split for split in ("intra", "inter") if row[split]["mean_iou"] is None]
    if unscored:   # an objective needs both splits; say so rather than tune on NaN
        raise ValueError(f"the tuning pairs leave no scored pair in the {' and '.join(unscored)} split "
                         "(every reference or target part is empty); use more scenes")
    return {"objective": 0.5 * (row["intra"]["mean_iou"] + row["inter"]["mean_iou"]),
            "intra_iou": row["intra"]["mean_iou"], "inter_iou": row["inter"]["mean_iou"],
            "intra_fw": row["intra"]["mean_fw"], "inter_fw": row["inter"]["mean_fw"],
            "floor_intra_iou": floor["intra"]["mean_iou"], "floor_inter_iou": floor["inter"]["mean_iou"]}


def coordinate_descent(crops, pairs, protocol: str, search: dict = SEARCH, min_gain: float = 0.002,
                       log=print) -> tuple[dict, list]:
    """One pass of coordinate descent (module doc). Returns the best setting (only the
    knobs that moved off their first value) and every evaluation."""
    current = {k: v[0] for k, v in search.items()}
    history = []

    def run(setting):
        t0 = time.time()
        r = evaluate(crops, pairs, {k: v for k, v in setting.items() if v != search[k][0]}, protocol)
        r["setting"] = {k: v for k, v in setting.items() if v != search[k][0]}
        r["seconds"] = time.time() - t0
        history.append(r)
        log(f"  {r['objective']:.4f} (intra {r['intra_iou']:.3f}, inter {r['inter_iou']:.3f}; "
            f"{r['seconds']:.0f}s) {r['setting'] or 'untuned'}")
        return r["objective"]

    best = run(current)
    for knob, values in search.items():
        for v in values:
            if v == current[knob]:
                continue
            trial = dict(current, **{knob: v})
            score = run(trial)
            if score > best + min_gain:
                best, current = score, trial
    return {k: v for k, v in current.items() if v != search[k][0]}, history


def preset_dict(setting: dict) -> dict:
    """The chosen setting in ``eval.umd_i.SYNTHETIC_TUNED`` form: ``--set`` items for the
    AffCorrsConfig and the extractor's keyword arguments."""
    sets, ext = setting_objects(setting)
    return {"classical": {"set": sets, "extractor": ext}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="a python -m sim.make_dataset folder")
    p.add_argument("--max-pairs", type=int, default=32, help="pairs per (intra/inter, affordance)")
    p.add_argument("--per-category", type=int, default=8, help="crops per category")
    p.add_argument("--target-mask", choices=("gt", "none"), default="gt")
    p.add_argument("--min-gain", type=float, default=0.002)
    p.add_argument("--evaluate-only", action="store_true", help="score the untuned preset only")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    t0 = time.time()
    root = Path(args.data)
    if "umd_i" in str(root).lower():
        print(f"eval.tune_affcorrs: {root} looks like UMD_i, a test set; tune on synthetic data", file=sys.stderr)
        return 2
    try:
        crops, skipped = synthetic_crops(root, per_category=args.per_category)
    except (ValueError, FileNotFoundError) as e:
        print(f"eval.tune_affcorrs: {e}", file=sys.stderr)
        return 2
    if not crops:
        print(f"eval.tune_affcorrs: {root}: no usable object crops (skipped {skipped})", file=sys.stderr)
        return 2
    pairs, counts = tuning_pairs(crops, args.max_pairs)
    n = {k: sum(len(v) for v in pairs[k].values()) for k in pairs}
    print(f"{len(crops)} crops of {len({c.category_names[0] for c in crops})} categories (skipped {skipped}); "
          f"{n['intra']} intra / {n['inter']} inter pairs; same-instance pairs dropped: "
          f"{counts['same_instance_dropped']}", flush=True)
    try:
        if args.evaluate_only:
            best, history = {}, []
            r = evaluate(crops, pairs, {}, args.target_mask)
            print(json.dumps(r, indent=1))
            history.append(r | {"setting": {}})
        else:
            best, history = coordinate_descent(crops, pairs, args.target_mask, min_gain=args.min_gain)
    except ValueError as e:   # e.g. no scored pair left in a split
        print(f"eval.tune_affcorrs: {root}: {e}", file=sys.stderr)
        return 2
    preset = preset_dict(best)
    print(f"chosen ({args.target_mask} protocol): {best or 'untuned'}")
    print(f"SYNTHETIC_TUNED = {preset!r}")
    print(f"{time.time() - t0:.0f}s")
    if args.out:
        o = Path(args.out)
        o.mkdir(parents=True, exist_ok=True)
        (o / "tuning.json").write_text(json.dumps(
            {"command": "python -m eval.tune_affcorrs " + " ".join(sys.argv[1:] if argv is None else argv),
             "data": str(root), "crops": len(crops), "skipped": skipped, "pairs": n,
             "counts": counts, "history": history, "chosen": best, "preset": repr(preset),
             "seconds": time.time() - t0}, indent=1, default=repr))
    return 0


if __name__ == "__main__":
    sys.exit(main())
