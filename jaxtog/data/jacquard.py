"""Jacquard grasping dataset reader (Depierre et al., IROS 2018).

Layout (as distributed: ``Jacquard_Dataset_<k>/<object id>/``; files are found by name)::

    <root>/**/<n>_<object id>_RGB.png            colour image, 1024x1024
    <root>/**/<n>_<object id>_perfect_depth.tiff float32 depth in metres (rendered)
    <root>/**/<n>_<object id>_stereo_depth.tiff  float32 depth in metres (simulated stereo)
    <root>/**/<n>_<object id>_mask.png           object mask (non-zero = object)
    <root>/**/<n>_<object id>_grasps.txt         one grasp per line: x;y;theta;opening;jaw

Grasp lines: centre ``(x, y)`` in pixels, ``theta`` in degrees, ``opening`` (distance
between the jaws = our ``w``) and ``jaw`` size (our ``h``), all in image coordinates.
Sign of theta: Jacquard measures theta from the image's x axis in its pixel frame, whose
y axis points down, so a positive theta turns clockwise on screen -- the same sense as
this project's theta (``atan2(y1 - y0, x1 - x0)`` with y down). We therefore map
``theta_ours = wrap(+theta * pi / 180)``, no negation. (GG-CNN-style code writes
``-theta`` because its Grasp class measures angles counter-clockwise with y up; its
rectangles end up identical to ours.) The test suite pins this: a grasp of theta = +30
has its opening edge pointing down-right on screen.

One object per image: one instance with the mask, box from the mask and all its grasps
(an empty mask gives no instance, counted as a skip). Grasp lines that are invalid by
:func:`jaxtog.data.schema.grasp_faults` (NaN/inf in float32, opening or jaw <= 0, more
than one image size outside the image) are skipped and counted with their file:line.
Depth is read only when ``depth`` is "perfect" or "stereo" (scale with ``depth_scale``);
NaN, inf, negative or absurd values become 0 = no reading, counted per pixel.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxtog.data import io
from jaxtog.data.schema import Sample, SkipCounter, clean_grasps, finish_sample, masks_to_boxes, pad_grasps
from jaxtog.geometry import wrap_angle


def read_grasps(path: str | Path, size: tuple[int, int], skips: SkipCounter | None = None) -> np.ndarray:
    """``*_grasps.txt`` -> ``[G, 5] float32`` ``(x, y, w, h, theta)`` valid in an image of ``size``.

    Invalid lines (:func:`jaxtog.data.schema.clean_grasps`) are left out and counted in
    ``skips`` with their ``file:line``.
    """
    rows, lines = [], []
    for lineno, (x, y, t, opening, jaw) in io.number_lines(path, sep=";", columns=5):
        rows.append((x, y, opening, jaw, wrap_angle(math.radians(t)) if math.isfinite(t) else t))
        lines.append(f"{path}:{lineno}")
    return clean_grasps(np.asarray(rows, np.float64).reshape(-1, 5), size, skips, lines)


def write_grasps(path: str | Path, grasps: np.ndarray) -> None:
    """``[G, 5]`` grasps -> a Jacquard grasp file (inverse of :func:`read_grasps`)."""
    lines = [f"{x:.3f};{y:.3f};{math.degrees(t):.4f};{w:.3f};{h:.3f}\n"
             for x, y, w, h, t in np.asarray(grasps, np.float64).reshape(-1, 5)]
    Path(path).write_text("".join(lines))


class Jacquard(io.ItemReader):
    """Jacquard images as :class:`Sample` s, sorted by path.

    Args:
      root: dataset root. depth: "perfect", "stereo" or None. depth_scale: multiplies the
      tiff values (1.0: they are metres). max_grasps: grasp slots, None = all of them.
    """

    name = "Jacquard"

    def __init__(self, root: str | Path, *, depth: str | None = "perfect", depth_scale: float = 1.0,
                 max_grasps: int | None = None, seed: int = 0):
        self.root = io.require_dir(root, "Jacquard root")
        if depth not in ("perfect", "stereo", None):
            raise ValueError(f"depth must be 'perfect', 'stereo' or None, got {depth!r}")
        if not (math.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale must be a positive number, got {depth_scale!r}")
        self.items = sorted(self.root.rglob("*_RGB.png"))
        self.depth, self.depth_scale, self.max_grasps, self.seed = depth, depth_scale, max_grasps, seed
        self._init_counters()

    def _load(self, index: int, skips: SkipCounter, notes: SkipCounter) -> Sample:
        rgb = self.items[index]
        stem = str(rgb)[:-len("RGB.png")]
        image = io.read_rgb(rgb)
        size = image.shape[:2]
        mask_file = Path(stem + "mask.png")
        mask = io.read_binary_mask(mask_file, threshold=1)
        io.check_size(mask, size, mask_file, "mask", rgb)
        depth = None
        if self.depth is not None:
            depth_file = Path(f"{stem}{self.depth}_depth.tiff")
            depth = io.read_depth_float(depth_file, skips, self.depth_scale)
            io.check_size(depth, size, depth_file, "depth", rgb)
        grasps = read_grasps(stem + "grasps.txt", size, skips)
        g = self.max_grasps if self.max_grasps is not None else len(grasps)
        rng = np.random.default_rng([self.seed, index]) if self.max_grasps is not None else None
        padded, valid, dropped = pad_grasps([grasps], g, rng)
        if dropped:
            skips.skip("grasps beyond max_grasps (subsampled)", str(rgb), dropped)
        masks = mask[None]
        name = rgb.name[:-len("_RGB.png")]
        sample = Sample(image=image, depth=depth, masks=masks, boxes=masks_to_boxes(masks),
                        category_ids=np.zeros(1, np.int32), category_names=["object"],
                        grasps=padded, grasp_valid=valid,
                        meta={"path": str(rgb), "name": name, "object_id": rgb.parent.name,
                              "dataset": "jacquard"})
        return finish_sample(sample, skips, str(rgb))
