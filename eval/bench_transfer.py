"""OS-TOG's transfer stage alone, piece by piece: where its milliseconds go (issue 13's speed goal).

    python -m eval.bench_transfer --data DIR [--split validation_0] [--cases 3] [--warmup 3]
        [--repeats 20] [--affcorrs-preset affcorrs] [--affcorrs-set KEY=VALUE ...] [--profile DIR]

The stage is :meth:`jaxtog.ostog.OSTOG.region`, the step that ``OSTOG.predict`` times as
``transfer``: magnify the matched segment, encode it for AffCorrs (the classical
descriptors, the foreground / background k-means), score the reference part's clusters
on it, refine with the dense CRF, and map the result back to the image. No trained model
is needed: the segment is the ground-truth mask of an instance in a rendered test image
(``sim.make_dataset``), and the reference is turned by 0 degrees. The stage sees inputs of
the same shapes as in the pipeline, so its time is the pipeline's.

Cases: the first ``--cases`` (image, object, task) of the split whose task region is a part
of the object (not the whole, not empty: those transfer nothing). For each, after
``--warmup`` calls, the median of ``--repeats`` synchronised calls of:

* ``stage``: the whole of ``OSTOG.region`` with the target's cache cleared (the reference's
  encoding stays cached, as in the pipeline);
* ``magnify``, ``resize``: the host crops (the segment at 256, then the extractor's side);
* ``describe``: the extractor on the target crop;
* ``clusters``: cell masks, unit descriptors and the two k-means (``encode_targets``' rest);
* ``scores_crf``: :func:`jaxtog.models.affcorrs.transfer_onto_target` (cycle scores + CRF);
* ``scores``: the same without the CRF (``crf=None``; its own compile), so ``scores_crf -
  scores`` is the CRF;
* ``paste``: back to the crop and to the image (host).

Each row also says whether the pieces, chained, give the stage's region bit for bit
(``pieces_give_the_stage``): the pieces timed are the stage's.

``--profile DIR`` writes a ``jax.profiler`` trace of ``--repeats`` more ``stage`` calls of
the first case and prints what the device did per call (:func:`device_summary`).
Prints the table and one JSON line.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np


def timed(fn: Callable[[], Any], warmup: int, repeats: int) -> float:
    """Median milliseconds of ``repeats`` calls of ``fn`` (its result waited for)."""
    import jax
    for _ in range(warmup):
        jax.block_until_ready(fn())
    from eval.bench_components import spread
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return spread(ts)["median_ms"]


def part_cases(data: str, split: str, db, count: int) -> list[tuple[str, Any, int, str, str]]:
    """``(image key, SceneTruth, instance index, object, task)`` for the first ``count`` presentations
    whose reference region is a proper, non-empty part of the object."""
    from eval.ostog_tables import SceneTruth, presentations
    from jaxtog.database import reference_mask
    from sim import trial_data as td
    cases = []
    for img in td.discover_images(data, None if split == "all" else split):
        truth = SceneTruth.load(img)
        for c in presentations(truth, db):
            for t in db.tasks:
                region = reference_mask(db, c, t)
                if region.any() and not np.array_equal(region, db.objects[c].mask):
                    k = max((i for i, cat in enumerate(truth.categories) if cat == c),
                            key=lambda i: int(truth.masks[i].sum()))
                    cases.append((img.key, truth, k, c, t))
                    break
            if len(cases) >= count:
                return cases
    if not cases:
        raise SystemExit(f"bench_transfer: no image of {data} ({split}) has an object with a part task")
    return cases


def case_scene(ostog, truth, k: int):
    """``(scene analysis, segment index)``: the image analysed with the ground-truth segments
    (``ostog.segment`` is a :class:`eval.ostog_tables.TruthSegmenter`) and instance ``k``'s."""
    ostog.segment.show(truth)
    scene = ostog.analyse(truth.image)
    return scene, next(i for i, m in enumerate(scene.segments.masks) if np.array_equal(m, truth.masks[k]))


def bench(ostog, cases, warmup: int, repeats: int) -> list[dict[str, Any]]:
    """The per-piece medians (module docstring) of each case."""
    import dataclasses
    from jaxtog.data.segments import magnified_segment
    from jaxtog.database import reference_mask
    from jaxtog.models import affcorrs as ac
    tr = ostog.transfer
    aff, ext = tr.affcorrs, tr.affcorrs.extractor
    config = aff.config
    no_crf = dataclasses.replace(config, crf=None)
    db = ostog.database
    rows = []
    for key, truth, k, obj, task in cases:
        scene, seg = case_scene(ostog, truth, k)
        ref_region = reference_mask(db, obj, task)

        def stage():
            tr.forget_targets()
            return ostog.region(scene, seg, obj, ref_region, 0)

        ms = {"stage": timed(stage, warmup, repeats)}
        seg_mask = scene.segments.masks[seg]
        crop, crop_mask, t = magnified_segment(scene.image, seg_mask, ostog.transfer_size)
        ms["magnify"] = timed(lambda: magnified_segment(scene.image, seg_mask, ostog.transfer_size), warmup, repeats)
        img, fg = ac.resize_crop(crop, crop_mask[None].astype(bool), ext.size)
        ms["resize"] = timed(lambda: ac.resize_crop(crop, crop_mask[None].astype(bool), ext.size), warmup, repeats)
        ms["describe"] = timed(lambda: ext.describe(img[None], fg), warmup, repeats)
        desc, _ = ext.describe(img[None], fg)
        ms["clusters"] = timed(lambda: ac.target_cells(aff.key, desc, fg, config), warmup, repeats)
        tgt = ac.target_slice(aff.encode_target(crop, crop_mask), 0)
        r = ostog.reference(obj)                  # the pipeline's reference crop, turn 0
        ref = aff.encode_reference(r.crop, r.mask, r.transform.to_segment(ref_region & db.objects[obj].mask) & r.mask)
        one = {name: v[:1] for name, v in ref.items() if name != "embed"}
        ms["scores_crf"] = timed(lambda: ac.transfer_onto_target(one, tgt, config), warmup, repeats)
        ms["scores"] = timed(lambda: ac.transfer_onto_target(one, tgt, no_crf), warmup, repeats)
        prob = np.asarray(ac.transfer_onto_target(one, tgt, config)[0])

        def paste():
            return t.to_source(ac.paste_back(prob, crop.shape[:2])) & seg_mask

        ms["paste"] = timed(paste, warmup, repeats)
        rows.append({"image": key, "object": obj, "task": task,
                     "segment_pixels": int(seg_mask.sum()), "foreground_cells": int(ac.cell_masks(fg, desc.shape[1]).sum()),
                     "pieces_give_the_stage": bool(np.array_equal(paste(), stage())), "median_ms": ms})
    return rows


def device_summary(trace_dir: str, calls: int, top: int = 12) -> dict[str, Any]:
    """What the device did per stage call in a trace of ``calls`` calls: kernel count,
    busy and span (:func:`eval.profile_summary.busy_and_span`) of the stream lines, host to
    device / device to host copies, and the XLA modules (each jitted function run) by
    total time. Empty where the trace has no device lines (the CPU)."""
    import collections
    from eval.profile_summary import busy_and_span, read_trace
    events = [e for e in read_trace(Path(trace_dir)) if e["process"].startswith("/device:")]
    kernels = [e for e in events if "Stream" in e["thread"]]
    copies = [e for e in kernels if "memcpy" in e["name"].lower()]
    modules = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        if "XLA Modules" in e["thread"]:
            name = str((e["args"] or {}).get("long_name") or e["name"]).split("(")[0]
            modules[name][0] += 1
            modules[name][1] += e["dur_us"]
    busy, span = busy_and_span([(e["ts"], e["dur_us"]) for e in kernels])
    order = sorted(modules.items(), key=lambda kv: -kv[1][1])[:top]
    return {"calls": calls, "kernels_per_call": len(kernels) / calls, "copies_per_call": len(copies) / calls,
            "busy_ms_per_call": busy / 1e3 / calls, "span_ms_per_call": span / 1e3 / calls,
            "modules": [{"name": n, "runs_per_call": c / calls, "ms_per_call": t / 1e3 / calls} for n, (c, t) in order]}


def format_device_summary(d: dict[str, Any]) -> str:
    lines = [f"device per stage call: {d['kernels_per_call']:.0f} kernels ({d['copies_per_call']:.0f} copies), "
             f"busy {d['busy_ms_per_call']:.2f} ms of a {d['span_ms_per_call']:.2f} ms span",
             "  XLA modules (runs, ms per call):"]
    lines += [f"    {m['name'][:60]:60s} {m['runs_per_call']:5.1f} {m['ms_per_call']:7.3f}" for m in d["modules"]]
    return "\n".join(lines)


PIECES = ("stage", "magnify", "resize", "describe", "clusters", "scores_crf", "scores", "paste")


def format_rows(rows: Sequence[dict], device: str) -> str:
    lines = [f"OS-TOG transfer stage, piece by piece ({device}; median ms)",
             f"{'object / task':28s} " + " ".join(f"{p:>10s}" for p in PIECES) + "    CRF"]
    for r in rows:
        m = r["median_ms"]
        lines.append(f"{r['object'] + ' / ' + r['task']:28s} " + " ".join(f"{m[p]:10.2f}" for p in PIECES)
                     + f" {m['scores_crf'] - m['scores']:6.2f}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a sim.make_dataset folder (scenes + reference/database.json)")
    ap.add_argument("--split", default="validation_0", help="data_split/<name>.txt; 'all' = every image")
    ap.add_argument("--cases", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--extractor", default="classical")
    ap.add_argument("--affcorrs-preset", default="affcorrs")
    ap.add_argument("--affcorrs-set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--profile", default=None, help="write a jax.profiler trace of the stage here")
    args = ap.parse_args(argv)
    if args.cases < 1 or args.repeats < 1 or args.warmup < 0:
        ap.error("--cases and --repeats must be >= 1, --warmup >= 0")
    import jax
    from eval.ostog import affcorrs_setup
    from eval.ostog_tables import TruthSegmenter, no_embedding, no_grasps
    from jaxtog.database import load_database
    from jaxtog.ostog import OSTOG
    db_path = Path(args.data) / "reference" / "database.json"
    if not db_path.is_file():
        raise SystemExit(f"bench_transfer: {db_path} not found (make the data with python -m sim.make_dataset)")
    db = load_database(db_path)
    extractor, config = affcorrs_setup(args.extractor, args.affcorrs_preset, args.affcorrs_set)
    ostog = OSTOG(TruthSegmenter(), no_embedding, no_grasps, db, extractor, affcorrs_config=config,
                  segment_threshold=0.0, max_segments=64)
    cases = part_cases(args.data, args.split, db, args.cases)
    rows = bench(ostog, cases, args.warmup, args.repeats)
    summary = None
    device = str(jax.devices()[0].device_kind)
    print(format_rows(rows, device))
    if args.profile:
        _, truth, k, obj, task = cases[0]
        from jaxtog.database import reference_mask
        scene, seg = case_scene(ostog, truth, k)
        region = reference_mask(db, obj, task)
        ostog.region(scene, seg, obj, region, 0)
        with jax.profiler.trace(args.profile, create_perfetto_trace=True):
            for _ in range(args.repeats):
                ostog.transfer.forget_targets()
                ostog.region(scene, seg, obj, region, 0)
        summary = device_summary(args.profile, args.repeats)
        print(f"profile: {args.profile}")
        if summary["kernels_per_call"]:
            print(format_device_summary(summary))
    print(json.dumps({"device": device, "preset": args.affcorrs_preset, "overrides": args.affcorrs_set,
                      "warmup": args.warmup, "repeats": args.repeats, "rows": rows, "profile": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
