"""The host side of ``OSTOG.analyse`` (its "magnify" stage), timed with fake models.

    python eval/bench_ostog_magnify.py --data DIR [--scene 000003] [--repeats 15] [--rounds 3]

A view of a ``sim.make_dataset`` folder is "segmented" by a fake segmenter that answers
100 detection slots, 30 of them above the threshold (the view's instance masks, repeated),
so 16 are kept. Two A/Bs, alternated ``--rounds`` times in one process, each a median of
``--repeats`` calls: the masks as bool ``[D, H, W]`` (the old contract) against bit-packed
(``SegmenterPredictor(pack_masks=True)``), and the crops cut by 1 thread against the pool.
Both must give the same segments and crops (checked). The device side (the segmenter itself
and its copy to the host) is not in it: that needs the GPU command in docs/performance.md.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import sys
from pathlib import Path

import numpy as np

SLOTS, ABOVE, BELOW = 100, 30, 30


def fake_detections(instance_masks: list[np.ndarray]) -> dict[str, dict]:
    """The fake segmenter's answer, bool and packed."""
    h, w = instance_masks[0].shape
    masks = np.zeros((SLOTS, h, w), bool)
    scores = np.zeros(SLOTS, np.float32)
    for k in range(ABOVE + BELOW):
        masks[k] = instance_masks[k % len(instance_masks)]
        scores[k] = 0.99 - 0.01 * k if k < ABOVE else 0.3
    common = {"boxes": np.zeros((SLOTS, 4), np.float32), "scores": scores, "num_valid": ABOVE + BELOW}
    return {"bool": {**common, "masks": masks}, "packed": {**common, "masks_packed": np.packbits(masks, axis=-1)}}


def measure(image: np.ndarray, instance_masks: list[np.ndarray], database, repeats: int = 15,
            rounds: int = 3) -> dict[str, list[float]]:
    """Median magnify ms per round for "bool", "packed", "1 thread" and "pool" (packed)."""
    import jaxtog.ostog as jo
    dets = fake_detections(instance_masks)

    def embed(crops):
        return np.tile(np.eye(1, 8, dtype=np.float32), (len(crops), 1))

    def grasps(im):
        return {"grasps": np.zeros((1, 5), np.float32), "scores": np.zeros(1, np.float32),
                "classes": np.zeros(1, np.int32), "num_valid": 0}

    def pipeline(det):
        return jo.OSTOG(lambda im: det, embed, grasps, database, transfer=lambda *a: None, max_segments=16)

    def median_ms(o):
        return float(np.median([o.analyse(image).timings_ms["magnify"] for _ in range(repeats)]))

    a, b = pipeline(dets["bool"]).analyse(image), pipeline(dets["packed"]).analyse(image)
    if not (np.array_equal(a.segments.masks, b.segments.masks) and np.array_equal(a.crops, b.crops)):
        raise AssertionError("bool and packed masks gave different segments or crops")
    pool, one = jo._magnify_pool(), concurrent.futures.ThreadPoolExecutor(max_workers=1)
    out: dict[str, list[float]] = {}
    try:
        for _ in range(rounds):
            for name in ("bool", "packed"):
                out.setdefault(name, []).append(median_ms(pipeline(dets[name])))
            for name, p in (("1 thread", one), ("pool", pool)):
                jo._magnify_pool = lambda p=p: p
                out.setdefault(name, []).append(median_ms(pipeline(dets["packed"])))
    finally:
        jo._magnify_pool = lambda: pool
        one.shutdown()
    return out


def main(argv=None) -> int:
    import cv2

    from jaxtog.database import load_database
    ap = argparse.ArgumentParser(prog="eval/bench_ostog_magnify.py", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a sim.make_dataset folder (with reference/database.json)")
    ap.add_argument("--scene", default="000003")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    seq = Path(args.data) / "scenes" / args.scene
    rgb = sorted((seq / "rgb").glob("*_top.png"))
    if not rgb:
        raise SystemExit(f"{seq / 'rgb'}: no *_top.png view")
    image = cv2.imread(str(rgb[0]))[..., ::-1].copy()
    labels = cv2.imread(str(seq / "seg_mask_instances_combi" / rgb[0].name), cv2.IMREAD_UNCHANGED)
    if labels is None:
        raise SystemExit(f"{seq / 'seg_mask_instances_combi' / rgb[0].name}: missing or unreadable")
    inst = [labels == i for i in np.unique(labels) if i > 0]
    res = measure(image, inst, load_database(Path(args.data) / "reference" / "database.json"),
                  args.repeats, args.rounds)
    print(f"magnify stage, {SLOTS} slots of {rgb[0].name} ({image.shape[1]}x{image.shape[0]}), 16 kept; ms per "
          f"round (median of {args.repeats}); same segments and crops:")
    for k, v in res.items():
        print(f"  {k:9s} " + "  ".join(f"{x:.2f}" for x in v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
