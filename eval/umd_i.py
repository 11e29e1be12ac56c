"""UMD_i one-shot affordance transfer benchmark (the AffCorrs paper's table).

    python -m eval.umd_i --data ../shared/datasets/UMD_i [--extractor classical]
        [--preset affcorrs|synthetic_tuned|tuned] [--target-mask gt none [segmenter gt-clip]]
        [--segmenter-workdir W] [--rotation-search off|on|both] [--flip-search off|on|both]
        [--seeds 0 1 2] [--empty-parts skip|score] [--classes readme|labels]
        [--max-pairs N] [--out DIR]

Pairs (UMD_i README): for every affordance, the classes having it (the README's list, or
the label maps with ``--classes labels``); intra-class = every ordered pair (reference i,
target j != i) of one such class, inter-class = every ordered pair across two such
classes. Each prediction is scored at the target's own size (IoU, Margolin F^w); pairs
are averaged per affordance, affordances averaged.

Empty parts (:func:`apply_empty_part_rule`): the README builds pairs from "classes that
have this affordance", yet 7 of 19 mugs have no grasp pixels and the ladles carry
*contain*, not *scoop*. A pair whose reference part is empty is skipped (there is nothing
to transfer; AffCorrs' own code cannot cluster an empty part), and so is a pair whose
target part is empty (that object does not have the affordance, and IoU / F^w of an empty
truth are 0/0: scoring it 0 or 1 measures a convention, not the method). Both are counted
and printed. ``--empty-parts score`` keeps them (IoU 1 for an empty prediction of an empty
part, else 0), the rule the benchmark used before, as a labelled variant.

Target mask protocols (``--target-mask``, :data:`MASK_PROTOCOLS`); no protocol clips the
prediction to a mask except the labelled variant ``gt-clip``; the "floor" row of each
predicts that protocol's own foreground (the whole object as the protocol knows it):

* ``gt``: the ground-truth object mask is given. As in AffCorrs it only seeds the
  foreground/background split: foreground cells are clustered (80) and background cells
  (every 8th, 80 clusters), then every cell takes the argmax over [foreground
  similarities, best background similarity]. The classical descriptors, which are
  object-relative, are computed with this mask (the paper's DINO features use no mask).
* ``none``: no mask. Foreground = the extractor's saliency map thresholded (AffCorrs: DINO
  CLS attention > 0.065). The classical extractor has no attention: its map is the
  weight-free :func:`~jaxtog.models.classical_features.border_contrast_saliency` (Lab
  distance to the crop's border colours) cut at Otsu's threshold; its descriptors see
  that foreground, never the ground truth.
* ``segmenter``: the foreground is the mask of the project's class-agnostic segmenter
  (``--segmenter-workdir``, :func:`load_segmenter`), its highest-scoring instance in the
  crop; descriptors see that mask.
* ``gt-clip`` (variant, the benchmark's old protocol): the ground-truth mask decides the
  cells outright (strict split), feeds the descriptors and clips the prediction.

Seeds (``--seeds``) are the k-means seeds; every row is run for each and reported as the
mean +- the standard deviation over seeds (per-seed figures in results.json).

Output: the tables on stdout, ``results.json`` (every figure, settings, counts, command,
commit; per-pair scores with ``--save-pairs``) and ``transfers.png`` in ``--out``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from eval.affordance_transfer import (MASK_PROTOCOLS, SegmentFn, apply_empty_part_rule,
                                      benchmark_pairs, part_presence, run_rows, subsample)
from jaxtog.affordances import UMD_AFFORDANCES
from jaxtog.configs import override_dataclass, parse_override
from jaxtog.data.umd_i import (UMD_I_CLASS_AFFORDANCES, affordance_classes,
                               class_affordances_from_labels, load_umd_i)
from jaxtog.models import affcorrs as ac
from jaxtog.models.crf import CRFParams
from jaxtog.models.extractors import make_extractor

# ----------------------------------------------------------------------------- settings

# Settings tuned for the classical/backbone extractor on UMD_i itself (the test set: kept
# only as a labelled ablation, "optimistic"), with the k-means/upsampling of that time.
TUNED_ON_UMD_I = {
    "contrast": True, "unary_bg": 0.0, "kmeans_iters": 20, "kmeans_tol": 0.0, "upsample": "bilinear",
    "crf": CRFParams(gauss_sxy=1.5, gauss_compat=3.0, bilateral_sxy=6.0, bilateral_srgb=8.0,
                     bilateral_compat=5.0, dilation=2),
}

# Tuned on synthetic reference/target crops only, never on UMD_i:
#   python -m sim.make_dataset --out /tmp/syn_tune --scenes 40 --seed 5
#   python -m eval.tune_affcorrs --data /tmp/syn_tune      (gt protocol, k-means seed 0)
# 142 crops of 24 categories, 174 intra / 192 inter pairs; objective (mean of intra and
# inter IoU) 0.606 untuned -> 0.734 (2-core CPU dev machine, 2026-12-17, 1734 s). --set
# items on the affcorrs preset, and the classical extractor's keyword arguments.
SYNTHETIC_TUNED = {"classical": {"set": ["crf.gauss_compat=10.0", "crf.bilateral_compat=6.25"],
                                 "extractor": {"coord_weight": 0.5, "colour_weight": 0.25, "shape_weight": 1.0}}}

PRESETS = ("affcorrs", "synthetic_tuned", "tuned")

# The saliency stand-in's clean-up (non-DINO maps), chosen on the synthetic crops of
# eval.tune_affcorrs (/tmp/syn_tune, 188 crops; object IoU of the foreground: none 0.814,
# 0.1 -> 0.818, 0.3 -> 0.828, largest only 0.830; hole filling lowered each by ~0.01).
SALIENCY_MIN_COMPONENT = 0.3


def preset_extractor_args(extractor: str, preset: str) -> dict:
    """Extractor keyword arguments a preset sets (only ``synthetic_tuned`` sets any)."""
    if preset == "synthetic_tuned":
        return dict(SYNTHETIC_TUNED.get(extractor, {}).get("extractor", {}))
    return {}


def build_config(extractor: str, preset: str, size: int, overrides: list[str] = ()) -> ac.AffCorrsConfig:
    """The run's AffCorrsConfig.

    ``affcorrs``: the paper's settings (:class:`AffCorrsConfig` defaults), adapted where
    the extractor forces it: CRF kernels (pixels of a 256 crop) scaled to ``size``;
    log-binning only for DINO features; the saliency cut 0.065 only for DINO's attention
    (other maps: Otsu, then components under 0.3 x the largest dropped, a choice made on
    synthetic crops). ``synthetic_tuned`` / ``tuned`` replace fields on top, then
    ``--set`` items (``crf=None`` drops the CRF, ``crf.NAME=v`` sets one CRF field).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    scale = size / 256.0
    base = CRFParams()
    crf = dataclasses.replace(base, gauss_sxy=base.gauss_sxy * scale, bilateral_sxy=base.bilateral_sxy * scale)
    dino = extractor == "dino_vits8"
    kw = {"crf": crf, "log_bin": dino, "saliency_threshold": 0.065 if dino else None,
          "saliency_min_component": 0.0 if dino else SALIENCY_MIN_COMPONENT}
    if preset == "tuned":
        kw.update(TUNED_ON_UMD_I)
    elif preset == "synthetic_tuned":
        if extractor not in SYNTHETIC_TUNED:
            raise ValueError(f"preset synthetic_tuned has no settings for extractor {extractor!r}")
        overrides = list(SYNTHETIC_TUNED[extractor]["set"]) + list(overrides)
    config = ac.AffCorrsConfig(**kw)
    crf_items = [o for o in overrides if o.strip().startswith("crf.")]
    if crf_items and any(parse_override(o) == (("crf",), None) for o in overrides):
        raise ValueError("crf.* overrides given with crf=None")
    return override_dataclass(config, list(overrides), sections=("crf",))


def load_segmenter(workdir: str) -> SegmentFn:
    """The project's class-agnostic segmenter trained in ``workdir``, as a :data:`SegmentFn`.

    ``eval.segmenter.class_agnostic_segmenter(workdir)`` (the OS-TOG segmenter's
    evaluation module, ``python -m train.segmenter`` runs); a missing module is a clear
    error, as is a workdir that is not a segmenter run (ValueError / FileNotFoundError).
    """
    try:
        from eval import segmenter as seg_module       # noqa: PLC0415 -- optional, not written yet
        make = seg_module.class_agnostic_segmenter
    except (ImportError, AttributeError):
        raise ValueError("--target-mask segmenter: the class-agnostic segmenter is not wired yet "
                         "(eval.segmenter.class_agnostic_segmenter(workdir) not found); "
                         "use --target-mask gt or none") from None
    return make(workdir)



# ----------------------------------------------------------------------------- report

SHORT = {"grasp": "grasp", "cut": "cut", "scoop": "scoop", "contain": "contain",
         "pound": "pound", "support": "support", "wrap-grasp": "wrap"}


def format_table(rows: dict[str, dict], affs: list[str]) -> str:
    """AffCorrs' layout: per protocol, columns = affordances + mean (+- std over seeds)."""
    lines = []
    width = max([32] + [len(n) + 2 for n in rows])
    for proto in ("intra", "inter"):
        for metric, mkey in (("IoU", "iou"), ("F^w", "fw")):
            head = f"{proto + '-class ' + metric:<{width}}" + "".join(f"{SHORT[a]:>8}" for a in affs) + \
                f"{'mean':>8}{'+-std':>7}"
            lines += [head, "-" * len(head)]
            for name, res in rows.items():
                r = res[proto]
                vals = "".join(f"{r['per_affordance'][a][mkey]:8.3f}" if a in r["per_affordance"] else f"{'-':>8}"
                               for a in affs)
                mean, std = r["mean_" + mkey], r.get(f"mean_{mkey}_std")
                mean_s = f"{mean:8.3f}" if mean is not None else f"{'-':>8}"   # None: no pair scored
                lines.append(f"{name:<{width}}{vals}{mean_s}" + (f"{std:7.3f}" if std is not None else ""))
            lines.append("")
    return "\n".join(lines)


def format_counts(counts: dict, rule: str) -> str:
    """One line per protocol: pairs, reference-empty, target-empty and kept, per affordance."""
    lines = [f"empty-part rule: {rule} (pairs whose reference or target part is empty are "
             f"{'skipped' if rule == 'skip' else 'scored'})"]
    for proto, per in counts.items():
        tot = {k: sum(c[k] for c in per.values()) for k in ("pairs", "reference_empty", "target_empty", "kept")}
        detail = ", ".join(f"{SHORT[a]} {c['reference_empty']}/{c['target_empty']}" for a, c in per.items()
                           if c["reference_empty"] or c["target_empty"])
        lines.append(f"  {proto}: {tot['pairs']} pairs, {tot['reference_empty']} reference-empty, "
                     f"{tot['target_empty']} target-empty, {tot['kept']} scored"
                     + (f" (ref/target empty: {detail})" if detail else ""))
    return "\n".join(lines)


def draw_transfers(samples, examples: list, path: Path, tile: int = 160) -> None:
    """Rows of [reference + part | target + prediction | target + truth]."""
    def overlay(img, mask, colour):
        im = cv2.resize(img, (tile, tile)).astype(np.float32)
        m = cv2.resize(mask.astype(np.uint8), (tile, tile), interpolation=cv2.INTER_NEAREST) > 0
        im[m] = 0.45 * im[m] + 0.55 * np.array(colour, np.float32)
        return im.astype(np.uint8)

    rows = []
    for (i, j, k, label), pred in examples:
        ref, tgt = samples[i], samples[j]
        row = np.concatenate([overlay(ref.image, ref.affordance_masks[k], (255, 60, 60)),
                              overlay(tgt.image, pred, (60, 255, 60)),
                              overlay(tgt.image, tgt.affordance_masks[k], (60, 120, 255))], 1)
        cv2.putText(row, f"{ref.meta['name']} -> {tgt.meta['name']}: {UMD_AFFORDANCES[k]} ({label})",
                    (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))


def _example_jobs(pairs: dict, per_aff: int = 1) -> dict:
    """A deterministic handful of pairs to draw: one intra and one inter pair per affordance."""
    want = {}
    for proto in ("intra", "inter"):
        for aff, lst in pairs[proto].items():
            for i, j in lst[::max(1, len(lst) // 3)][:per_aff]:
                want[(i, j, UMD_AFFORDANCES.index(aff))] = proto
    return want


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _jsonable(x):
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="UMD_i root (holding dataset/)")
    p.add_argument("--extractor", default="classical")
    p.add_argument("--preset", choices=PRESETS, default="affcorrs",
                   help="affcorrs: the paper's settings (default, the headline); synthetic_tuned: tuned on "
                        "synthetic crops (eval.tune_affcorrs); tuned: tuned on UMD_i itself (ablation, optimistic)")
    p.add_argument("--target-mask", nargs="+", choices=tuple(MASK_PROTOCOLS), default=["gt", "none"],
                   help="target mask protocols to run (module doc)")
    p.add_argument("--segmenter-workdir", default="", help="work directory of the class-agnostic segmenter")
    p.add_argument("--rotation-search", choices=("on", "off", "both"), default="off",
                   help="reference rotations 0, 45, ..., 315 deg, nearest pooled embedding kept (ablation)")
    p.add_argument("--flip-search", choices=("on", "off", "both"), default="off",
                   help="also the extractor's mirror hypothesis (classical: reversed object axis; ablation)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="k-means seeds (rows: mean +- std)")
    p.add_argument("--empty-parts", choices=("skip", "score"), default="skip", help="the empty-part rule")
    p.add_argument("--classes", choices=("readme", "labels"), default="readme",
                   help="which classes have an affordance: the README list or the label maps")
    p.add_argument("--max-pairs", type=int, default=0, help="cap pairs per (protocol, affordance); 0 = all")
    p.add_argument("--sample-seed", type=int, default=0, help="seed of the --max-pairs sample")
    p.add_argument("--out", default="", help="folder for results.json and transfers.png")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="AffCorrsConfig / CRF (crf.NAME=...) overrides")
    p.add_argument("--extractor-arg", nargs="*", default=[], metavar="KEY=VALUE",
                   help="keyword arguments of the extractor (e.g. coords=none, checkpoint=PATH)")
    p.add_argument("--save-pairs", action="store_true", help="write per-pair scores into results.json")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if "segmenter" in args.target_mask and not args.segmenter_workdir:
        p.error("--target-mask segmenter needs --segmenter-workdir")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t_start = time.time()
    try:
        samples = load_umd_i(args.data)
        ext_args = preset_extractor_args(args.extractor, args.preset)
        for item in args.extractor_arg:
            key, value = parse_override(item)
            ext_args[".".join(key)] = value
        extractor = make_extractor(args.extractor, **ext_args)
        config = build_config(args.extractor, args.preset, extractor.size, args.set)
        segment = load_segmenter(args.segmenter_workdir) if "segmenter" in args.target_mask else None
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"eval.umd_i: {e}", file=sys.stderr)
        return 2
    cats = [s.category_names[0] for s in samples]
    class_affs = UMD_I_CLASS_AFFORDANCES if args.classes == "readme" else class_affordances_from_labels(samples)
    aff_classes = affordance_classes(class_affs)
    affs = [a for a in UMD_AFFORDANCES if a in aff_classes]
    pairs, counts = apply_empty_part_rule(benchmark_pairs(cats, aff_classes), *part_presence(samples),
                                          args.empty_parts)
    pairs = subsample(pairs, args.max_pairs, args.sample_seed)

    choice = {"on": [True], "off": [False], "both": [False, True]}
    modes = [(r, f) for f in choice[args.flip_search] for r in choice[args.rotation_search]]
    want = _example_jobs(pairs)
    examples = []
    r0, f0 = modes[0]
    first = f"{args.target_mask[0]} | {extractor.name}" + (" +rot" if r0 else "") + (" +flip" if f0 else "")

    def keep(name, seed, job, prob):
        i, j, k, _ = job
        if name == first and seed == args.seeds[0] and (i, j, k) in want:
            examples.append(((i, j, k, want[(i, j, k)]), ac.part_mask(prob, samples[j].image.shape[:2])))

    res = run_rows(samples, pairs, extractor, config, args.target_mask, modes, args.seeds, segment,
                   on_prob=keep, progress=not args.no_progress)
    rows = {}
    for p in args.target_mask:
        rows[f"{p} | floor (its foreground)"] = res["floors"][p]
        rows.update({n: r for n, r in res["rows"].items() if n.startswith(p + " |")})
    n_intra = sum(len(v) for v in pairs["intra"].values())
    n_inter = sum(len(v) for v in pairs["inter"].values())
    print()
    print(format_table(rows, affs))
    print(format_counts(counts, args.empty_parts))
    for p in args.target_mask:
        print(f"  target mask {p}: {MASK_PROTOCOLS[p]}; targets with an empty foreground: "
              f"{res['foreground'][p]['empty']}")
    print(f"preset {args.preset}; classes from the {args.classes}; {n_intra} intra / {n_inter} inter pairs"
          + (f" (at most {args.max_pairs} per affordance, sample seed {args.sample_seed})" if args.max_pairs else "")
          + f"; k-means seeds {args.seeds}; {time.time() - t_start:.0f}s")
    out = {"command": "python -m eval.umd_i " + " ".join(sys.argv[1:] if argv is None else argv),
           "commit": _commit(), "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
           "extractor": args.extractor, "extractor_args": ext_args, "preset": args.preset,
           "config": _jsonable(config), "classes": args.classes, "empty_parts": args.empty_parts,
           "empty_part_counts": counts, "target_masks": {p: MASK_PROTOCOLS[p] for p in args.target_mask},
           "foreground": res["foreground"], "max_pairs": args.max_pairs, "seeds": args.seeds,
           "pairs": {"intra": n_intra, "inter": n_inter}, "rows": rows, "seconds_by_step": res["seconds"],
           "reference_affcorrs_dino": {"intra": {"mean_iou": 0.75, "mean_fw": 0.82},
                                       "inter": {"mean_iou": 0.66, "mean_fw": 0.68}},
           "seconds": time.time() - t_start}
    if args.save_pairs:
        out["per_pair"] = {f"{name} seed {seed}": [[samples[i].meta["name"], samples[j].meta["name"], a, *v]
                                                   for (i, j, a), v in sc.items()]
                           for (name, seed), sc in res["scores"].items()}
    if args.out:
        o = Path(args.out)
        o.mkdir(parents=True, exist_ok=True)
        (o / "results.json").write_text(json.dumps(_jsonable(out), indent=1))
        if examples:
            examples.sort(key=lambda e: list(want).index(e[0][:3]))
            draw_transfers(samples, examples, o / "transfers.png")
        print(f"wrote {o / 'results.json'}" + (f" and {o / 'transfers.png'}" if examples else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
