"""How much error the grasp-accuracy check tolerates, by object size (no model involved).

    python -m eval.ga_tolerance --data DIR [--split NAME] [--shifts 0,4,8,12] [--angles 15,25,35]
                                [--openings 0.5,2] [--seed 0] [--json OUT]

Every instance with grasps of an OCID-grasp folder (``sim.make_dataset`` writes one) gives one
of its ground-truth grasps, moved by a known error: its centre shifted by ``s`` pixels in a
random direction, its angle turned by ``d`` degrees, or its opening scaled. The moved grasp is
checked, as a prediction would be, against all of that instance's grasps
(:func:`jaxtog.metrics.grasp.grasp_success`: angle < 30 deg and rotated IoU > 0.25 with the real
rectangles). The share that still passes is printed per COCO area bucket (the instance's mask
area: small < 32^2, medium < 96^2, large).

So a GA figure can be read as a pixel error. On the synthetic selection set (``sim.make_dataset
--scenes 100 --seed 2``, 2026-12-25), every grasp shifted 4 px passes in every bucket, 97-100 %
of those shifted 8 px and 69-94 % of those shifted 12 px; turned 25 deg, 99-100 %. A
small-object GA of 59 % therefore means predictions about 10 px or 30 deg off or worse, not a
check that is harsh on small objects.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from jaxtog.metrics.grasp import grasp_success

BUCKETS = ("small", "medium", "large")


def area_bucket(area: float) -> str:
    """COCO's size bucket of an area in pixels."""
    return "small" if area < 32 ** 2 else ("medium" if area < 96 ** 2 else "large")


def instance_grasps(data: str | Path, split: str | None = None) -> dict[str, list[np.ndarray]]:
    """``{bucket: [G_i, 5] grasps of each instance that has any}`` of an OCID-grasp folder."""
    from jaxtog.data.ocid import OCIDGrasp
    reader = OCIDGrasp(data, split=split, load_depth=False)
    out: dict[str, list[np.ndarray]] = {b: [] for b in BUCKETS}
    for i in range(len(reader)):
        s = reader[i]
        for k in range(len(s.boxes)):
            g = np.asarray(s.grasps[k][s.grasp_valid[k]], np.float64)
            if len(g):
                out[area_bucket(float(s.masks[k].sum()))].append(g)
    if not any(out.values()):
        raise SystemExit(f"{data}: no instance with grasps (split {split or 'all images'})")
    return out


def moved(g: np.ndarray, rng: np.random.Generator, shift_px: float = 0.0, turn_deg: float = 0.0,
          opening: float = 1.0) -> np.ndarray:
    """One grasp of ``g [G, 5]``, picked at random, moved by the given errors: ``[5]``."""
    p = g[rng.integers(len(g))].copy()
    phi = rng.uniform(0.0, 2.0 * math.pi)
    p[0] += shift_px * math.cos(phi)
    p[1] += shift_px * math.sin(phi)
    p[4] += math.radians(turn_deg) * rng.choice((-1.0, 1.0))
    p[2] *= opening
    return p


def pass_rates(grasps: dict[str, list[np.ndarray]], rng: np.random.Generator, **error) -> dict[str, float | None]:
    """Share of instances whose moved grasp still passes, per bucket (None: no instance)."""
    out: dict[str, float | None] = {}
    for b in BUCKETS:
        ok = [bool(grasp_success(moved(g, rng, **error)[None], g)[0]) for g in grasps[b]]
        out[b] = float(np.mean(ok)) if ok else None
    return out


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m eval.ga_tolerance", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="an OCID-grasp folder")
    ap.add_argument("--split", default=None, help="a data_split name (default: every image)")
    ap.add_argument("--shifts", type=_floats, default=[0, 4, 6, 8, 12], help="centre shifts, pixels")
    ap.add_argument("--angles", type=_floats, default=[15, 25, 35], help="turns, degrees")
    ap.add_argument("--openings", type=_floats, default=[0.5, 2.0], help="opening scales")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the table here")
    args = ap.parse_args(argv)
    grasps = instance_grasps(args.data, args.split)
    rng = np.random.default_rng(args.seed)
    rows = ([(f"centre +{s:g} px", {"shift_px": s}) for s in args.shifts]
            + [(f"angle +-{d:g} deg", {"turn_deg": d}) for d in args.angles]
            + [(f"opening x{o:g}", {"opening": o}) for o in args.openings])
    table = {name: pass_rates(grasps, rng, **err) for name, err in rows}
    counts = {b: len(grasps[b]) for b in BUCKETS}
    print(f"GA check tolerance, {args.data}: share of moved ground-truth grasps that still pass")
    print(f"  {'error':18s} " + " ".join(f"{b} ({counts[b]})".rjust(14) for b in BUCKETS))
    for name, r in table.items():
        print(f"  {name:18s} " + " ".join(("-" if r[b] is None else f"{100 * r[b]:.1f} %").rjust(14)
                                          for b in BUCKETS))
    result = {"data": str(args.data), "split": args.split, "seed": args.seed, "instances": counts, "pass": table}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
