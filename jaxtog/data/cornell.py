"""Cornell grasping dataset reader.

Layout (folders ``01`` ... ``10`` as distributed; any nesting works, files are found by
name)::

    <root>/**/pcdXXXXr.png      colour image, 640x480
    <root>/**/pcdXXXXcpos.txt   positive grasp rectangles
    <root>/**/pcdXXXXcneg.txt   negative grasp rectangles (optional)
    <root>/**/pcdXXXXd.tiff     OPTIONAL float depth in metres (as made by GG-CNN's
                                generate_cornell_depth); read first when present
    <root>/**/pcdXXXX.txt       point cloud (PCD ascii: "x y z rgb index" lines, mm);
                                depth = z / 1000 at pixel (index // 640, index % 640)

Rectangles: 4 lines of ``x y`` (column, row) per grasp; p0->p1 is the gripper opening,
so :func:`jaxtog.geometry.corners_to_grasp` maps them directly (w = |p1 - p0| = opening,
h = |p2 - p1| = jaw). The first rectangle of ``pcd0100cpos.txt``, (253, 319.7), (309, 324),
(307, 350), (251, 345.7), is an opening of 56.2 px and a jaw of 26.1 px. Rectangles with
NaN (a few files have them) and grasps that are invalid by
:func:`jaxtog.data.schema.grasp_faults` are skipped and counted; the rest of the file is read.

Cornell has one object per image and no masks: each :class:`Sample` has one instance
whose box encloses its positive grasps (clipped to the image), ``masks=None``, and the
negative grasps in ``meta["negative_grasps"]`` ``[K, 5]``. An image whose box is empty
(no valid positive grasp inside the image) has no instance, counted as a skip.

Depth: NaN, inf, negative or absurd values (tiff or point cloud) become 0 = no reading,
counted per pixel (:func:`jaxtog.data.io.clean_depth`).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from jaxtog.data import io
from jaxtog.data.io import DatasetError
from jaxtog.data.schema import Sample, SkipCounter, finish_sample, pad_grasps
from jaxtog.geometry import clip_boxes, grasp_bounding_boxes

_IMAGE = re.compile(r"^pcd(\d{4})r\.png$")
CORNELL_SIZE = (480, 640)          # (H, W); the point clouds' pixel index assumes 640 columns


def read_pcd_depth(path: str | Path, skips: SkipCounter, size: tuple[int, int] = CORNELL_SIZE) -> np.ndarray:
    """Cornell PCD ascii point cloud -> ``[H, W] float32`` z depth in metres (0 = none).

    Bad z values become 0 and are counted in ``skips`` (:func:`jaxtog.data.io.clean_depth`).
    """
    h, w = size
    depth = np.zeros(h * w, np.float64)
    in_data = False
    for lineno, line in io.text_lines(path, "point cloud"):
        if not in_data:
            in_data = line.startswith("DATA")
            continue
        f = line.split()
        if len(f) != 5:
            raise DatasetError(f"{path}:{lineno}: expected 'x y z rgb index', got {line!r}")
        z = io.parse_float(f[2])           # ASCII only (float() takes other scripts' digits)
        if z is None:
            raise DatasetError(f"{path}:{lineno}: non-numeric field in {line!r}")
        idx = io.parse_int(f[4])
        if idx is None:
            raise DatasetError(f"{path}:{lineno}: pixel index {f[4]!r} is not an integer")
        if not 0 <= idx < h * w:
            raise DatasetError(f"{path}:{lineno}: pixel index {idx} outside a {w}x{h} image")
        depth[idx] = z / 1000.0
    if not in_data:
        raise DatasetError(f"{path}: no 'DATA' line, not a PCD file")
    with np.errstate(over="ignore"):
        return io.clean_depth(depth.reshape(h, w).astype(np.float32), path, skips)


class Cornell(io.ItemReader):
    """Cornell images as :class:`Sample` s, sorted by image number.

    Args:
      root: dataset root. ids: keep only these image numbers (e.g. 100 for pcd0100).
      max_grasps: grasp slots; None pads to the image's own count.
      depth: "auto" (tiff, else point cloud, else None), "tiff", "pcd" or None.
    """

    name = "Cornell"

    def __init__(self, root: str | Path, ids=None, *, max_grasps: int | None = None,
                 depth: str | None = "auto", seed: int = 0):
        self.root = io.require_dir(root, "Cornell root")
        if depth not in ("auto", "tiff", "pcd", None):
            raise ValueError(f"depth must be 'auto', 'tiff', 'pcd' or None, got {depth!r}")
        found = {}
        for p in self.root.rglob("pcd*r.png"):
            m = _IMAGE.match(p.name)
            if m:
                found[int(m[1])] = p
        keep = sorted(found) if ids is None else [int(i) for i in ids]
        missing = [i for i in keep if i not in found]
        if missing:
            raise io.MissingFileError(f"{self.root}: no pcd{missing[0]:04d}r.png "
                                      f"({len(missing)} requested images missing)")
        self.items = [found[i] for i in keep]
        self.max_grasps, self.depth, self.seed = max_grasps, depth, seed
        self._init_counters()

    def _depth(self, rgb: Path, size: tuple[int, int], skips: SkipCounter) -> np.ndarray | None:
        stem = rgb.parent / rgb.name[:-len("r.png")]
        tiff, pcd = Path(f"{stem}d.tiff"), Path(f"{stem}.txt")
        if self.depth == "tiff" or (self.depth == "auto" and tiff.is_file()):
            d = io.read_depth_float(tiff, skips)
            io.check_size(d, size, tiff, "depth", rgb)
            return d
        if self.depth == "pcd" or (self.depth == "auto" and pcd.is_file()):
            if tuple(size) != CORNELL_SIZE:
                raise DatasetError(f"{rgb}: image is {size[0]}x{size[1]} (HxW), but the point cloud {pcd} "
                                   f"indexes Cornell's {CORNELL_SIZE[0]}x{CORNELL_SIZE[1]} pixels")
            return read_pcd_depth(pcd, skips, size)
        return None

    def _load(self, index: int, skips: SkipCounter, notes: SkipCounter) -> Sample:
        rgb = self.items[index]
        stem = rgb.parent / rgb.name[:-len("r.png")]
        image = io.read_rgb(rgb)
        h, w = image.shape[:2]
        pos = io.read_rectangle_grasps(f"{stem}cpos.txt", (h, w), skips)
        neg_file = Path(f"{stem}cneg.txt")
        neg = (io.read_rectangle_grasps(neg_file, (h, w), skips) if neg_file.is_file()
               else np.zeros((0, 5), np.float32))
        box = np.zeros((1, 4), np.float32)              # stays empty (and is dropped) without grasps
        if len(pos):
            b = grasp_bounding_boxes(pos)
            box[0] = clip_boxes(np.concatenate([b[:, :2].min(0), b[:, 2:].max(0)])[None], h, w)[0]
        g = self.max_grasps if self.max_grasps is not None else len(pos)
        rng = np.random.default_rng([self.seed, index]) if self.max_grasps is not None else None
        grasps, valid, dropped = pad_grasps([pos], g, rng)
        if dropped:
            skips.skip("grasps beyond max_grasps (subsampled)", str(rgb), dropped)
        sample = Sample(image=image, depth=self._depth(rgb, (h, w), skips), boxes=box,
                        category_ids=np.zeros(1, np.int32), category_names=["object"],
                        grasps=grasps, grasp_valid=valid,
                        meta={"path": str(rgb), "image_id": int(rgb.name[3:7]),
                              "negative_grasps": neg, "dataset": "cornell"})
        return finish_sample(sample, skips, str(rgb))
