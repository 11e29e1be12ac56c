"""Draw a grid of dataset samples with their annotations, to check a reader by eye.

    python -m eval.show PATH --format ocid|cornell|jacquard|umd|umd_i --out grid.png [--num 16]

Masks are translucent with outlines, boxes carry "name (id)", grasp rectangles show
opening edges thin blue and jaw edges thick red; datasets with affordances get a second
panel per sample with the affordance map and a legend. Samples are spread evenly over
the dataset (``--pick first`` or ``random`` otherwise). The reader's skip report is
printed at the end.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from jaxtog import viz

FORMATS = ("ocid", "cornell", "jacquard", "umd", "umd_i")


def open_reader(path: str | Path, fmt: str, split: str | None = None):
    """The reader of ``fmt`` over ``path``: a sequence of Samples (maybe with ``report()``)."""
    if fmt == "ocid":
        from jaxtog.data.ocid import OCIDGrasp
        return OCIDGrasp(path, split)
    if fmt == "cornell":
        from jaxtog.data.cornell import Cornell
        return Cornell(path)
    if fmt == "jacquard":
        from jaxtog.data.jacquard import Jacquard
        return Jacquard(path)
    if fmt == "umd":
        from jaxtog.data.umd import UMD
        return UMD(path, split)
    if fmt == "umd_i":
        from jaxtog.data.umd_i import load_umd_i
        return load_umd_i(path)
    raise ValueError(f"unknown format {fmt!r}; one of {', '.join(FORMATS)}")


def pick_indices(n: int, num: int, how: str = "spread", seed: int = 0) -> list[int]:
    """``num`` indices out of ``n``: evenly spread, the first ones, or a seeded draw."""
    num = min(num, n)
    if how == "first":
        return list(range(num))
    if how == "random":
        return sorted(np.random.default_rng(seed).choice(n, num, replace=False).tolist())
    if how == "spread":
        return sorted(set(np.linspace(0, n - 1, num).round().astype(int).tolist()))
    raise ValueError(f"pick must be spread, first or random, got {how!r}")


def render_grid(samples, cols: int = 4, size: int = 320, max_grasps: int = 20) -> np.ndarray:
    """Draw each sample (titled by its meta name/path) and tile them."""
    tiles = []
    for s in samples:
        title = str(s.meta.get("name") or Path(str(s.meta.get("path", ""))).name)
        tiles.append(viz.draw_sample(s, size=size, max_grasps=max_grasps, title=title))
    return viz.make_grid(tiles, cols)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.show", description=__doc__.splitlines()[0])
    ap.add_argument("path", help="dataset root")
    ap.add_argument("--format", required=True, choices=FORMATS)
    ap.add_argument("--out", required=True, help="output picture (png)")
    ap.add_argument("--num", type=int, default=16)
    ap.add_argument("--cols", type=int, default=None, help="default: 4 (2 with affordance panels)")
    ap.add_argument("--size", type=int, default=320, help="longer side of each drawn sample")
    ap.add_argument("--split", default=None, help="OCID split name/file; UMD: category or novel")
    ap.add_argument("--pick", default="spread", choices=("spread", "first", "random"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-grasps", type=int, default=20, help="grasps drawn per instance")
    args = ap.parse_args(argv)
    from jaxtog.data.io import DatasetError
    try:
        reader = open_reader(args.path, args.format, args.split)
    except (DatasetError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if len(reader) == 0:
        print(f"{args.path}: no samples for format {args.format}", file=sys.stderr)
        return 1
    idx = pick_indices(len(reader), args.num, args.pick, args.seed)
    samples = [reader[i] for i in idx]
    has_aff = any(s.affordance_masks is not None for s in samples)
    cols = args.cols or (2 if has_aff else 4)
    out = viz.save_image(args.out, render_grid(samples, cols, args.size, args.max_grasps))
    print(f"wrote {out}: {len(samples)} of {len(reader)} samples")
    if hasattr(reader, "report"):
        print(reader.report())
    return 0


if __name__ == "__main__":
    sys.exit(main())
