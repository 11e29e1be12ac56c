"""Composite test scenes: real UMD_i objects pasted on procedural tables, in the OCID layout.

    python -m sim.composite --umd ../shared/datasets/UMD_i --out DIR --scenes N --seed S
        [--width 640 --height 480] [--min-objects 2 --max-objects 6]
        [--zoom 0.6,1.1] [--max-occlusion 0.25] [--sheet PNG]

**A TEST SET ONLY.** These scenes check whether a model trained on the synthetic world
finds *real* object appearance. Never train, tune or pick checkpoints on them
(``composite.json`` says so too, and no training split file is written).

Each scene: a procedural table (wood planks, laminate, woven or checked cloth, stone;
random colours, a lighting gradient and sensor noise -- no downloaded textures), then
2-6 UMD_i objects of *distinct* categories (categories drawn uniformly, then one of the
category's crops uniformly), each its crop's RGB under its mask (the mask smoothed and
eroded 1 px: :func:`refine_mask`), mirrored with probability 1/2, scaled by the scene's
zoom (log-uniform in ``--zoom``, so the crops keep their relative sizes) times a
per-object jitter of up to +-15 % (the mask box's longer side clipped to 40-300 px),
rotated in the image plane (uniform in [-180, 180) degrees; the side-view containers
bowl, cup, mug, pot only within +-15 so they stay upright), with a soft drop shadow.

Masks are exact: an instance's mask is the pixels its paste wrote that no later paste
overwrote (later pastes occlude earlier ones). Placement rule: a placement is accepted
only if, after it, every instance keeps at least ``1 - max_occlusion`` of its pasted
pixels visible and the object lies fully inside the image; otherwise a new scale,
rotation and position are drawn, up to ``PLACEMENT_TRIES`` times, after which the object
is left out of the scene (counted in ``composite.json``). A scene that would end with
fewer than ``--min-objects`` objects is an error. Same seed, same files (scene ``i`` is
seeded by ``(seed, i)``).

Categories: the 16 UMD_i names. ``in_synthetic`` marks those the synthetic world
(:data:`sim.objects.CATEGORIES`) also has, by exact name or through
:data:`SYNTHETIC_ALIASES` (turner = spatula): 12 of 16; pot, shears, shovel and
tenderizer are not in it. An evaluation reports the two groups separately.

Layout (what :class:`jaxtog.data.ocid.OCIDGrasp` reads, written by
:func:`jaxtog.data.ocid.write_ocid_image`, plus the extras)::

    DIR/class_names.txt                 line i = class id i: background, then the UMD_i
                                        category names sorted (id = UMD_i category id + 1)
    DIR/data_split/test_0.txt           every scene ("scenes/<i:06d>,<i:06d>.png");
                                        there is deliberately no training_0 / validation_0
    DIR/scenes/<i:06d>/
        rgb/<i:06d>.png                 640x480 RGB
        depth/<i:06d>.png               all 0 (= no reading): composites have no depth
        seg_mask_instances_combi/<i:06d>.png  instance id (paste order 1..n), 0 = table
        seg_mask_labeled_combi/<i:06d>.png    class id per pixel
        labels.txt                      class id of instance 1..n
        Annotations/<i:06d>.txt         empty: no grasp labels
        composite/<i:06d>.json          table texture, zoom, and per instance: UMD_i
                                        source folder, category, scale, angle (deg,
                                        counter-clockwise), flip, offset (patch top-left
                                        x, y), patch size, pasted / visible pixels
    DIR/composite.json                  settings, seed, source path, test_only, and per
                                        category its id, crop count, instance count and
                                        in_synthetic (also in sim.objects' world or not)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from jaxtog.data.io import DatasetError
from jaxtog.data.ocid import OCIDGrasp, write_class_names, write_ocid_image
from jaxtog.data.umd_i import load_umd_i
from sim.objects import CATEGORIES as SYNTHETIC_CATEGORIES
from sim.scene_encoding import compact_json

FORMAT = "jaxtog-composite"
VERSION = 1
SPLIT = "test_0"
PLACEMENT_TRIES = 100
EDGE_MARGIN = 4                       # px between an object and the image border
UPRIGHT_CATEGORIES = ("bowl", "cup", "mug", "pot")   # side-view crops: keep them upright
UPRIGHT_ROTATION_DEG = 15.0
# UMD_i names that are a synthetic category under another name (a turner is a spatula).
SYNTHETIC_ALIASES = {"turner": "spatula"}
TEST_ONLY_NOTE = ("TEST set only: real UMD_i objects pasted on procedural tables. Never train, "
                  "tune or select checkpoints on it.")


@dataclasses.dataclass(frozen=True)
class CompositeConfig:
    scenes: int = 200
    seed: int = 0
    width: int = 640
    height: int = 480
    min_objects: int = 2
    max_objects: int = 6
    zoom: tuple[float, float] = (0.6, 1.1)
    jitter: float = 0.15
    long_side: tuple[float, float] = (40.0, 300.0)
    max_occlusion: float = 0.25

    def __post_init__(self):
        if self.scenes < 1:
            raise ValueError(f"scenes must be >= 1, got {self.scenes}")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}")
        lo, hi = self.long_side
        if not 8 <= lo <= hi or hi * math.sqrt(2) + 2 * EDGE_MARGIN > min(self.width, self.height):
            raise ValueError(f"long_side {self.long_side} must satisfy 8 <= lo <= hi and fit the "
                             f"{self.width}x{self.height} image rotated")
        if not 0 < self.zoom[0] <= self.zoom[1] or not 0 <= self.jitter < 1:
            raise ValueError(f"need 0 < zoom min <= max and 0 <= jitter < 1, got {self.zoom}, {self.jitter}")
        if not 0 <= self.max_occlusion < 1:
            raise ValueError(f"max_occlusion must be in [0, 1), got {self.max_occlusion}")


@dataclasses.dataclass
class Crop:
    """One UMD_i object: its crop, mask and mask box (``x1, y1, x2, y2``, exclusive)."""
    name: str
    category: str
    rgb: np.ndarray                 # [H, W, 3] uint8
    mask: np.ndarray                # [H, W] bool
    box: tuple[int, int, int, int]


def refine_mask(mask: np.ndarray) -> np.ndarray:
    """A UMD_i mask smoothed (5 px median: its JPEG edge is ragged) and eroded by 1 px
    (its edge holds pixels of the blue UMD mat, which would show as a halo)."""
    import cv2
    m = cv2.medianBlur(mask.astype(np.uint8) * 255, 5)
    return cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))) > 0


def load_crops(umd_root: str | Path, refine: bool = True) -> list[Crop]:
    """Every UMD_i object via :func:`jaxtog.data.umd_i.load_umd_i` (which raises
    :class:`DatasetError` naming the file for a missing folder, mask or unreadable image),
    masks through :func:`refine_mask` when ``refine``."""
    out = []
    for s in load_umd_i(umd_root):
        mask = refine_mask(s.masks[0]) if refine else s.masks[0]
        if not mask.any():
            raise DatasetError(f"{s.meta['files']['mask.jpg']}: mask is empty"
                               + (" after smoothing" if refine and s.masks[0].any() else ""))
        ys, xs = np.nonzero(mask)
        box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
        out.append(Crop(s.meta["name"], s.category_names[0], s.image, mask, box))
    return out


def synthetic_name(category: str) -> str | None:
    """The synthetic world's name for a UMD_i category, or None if it has none."""
    name = SYNTHETIC_ALIASES.get(category, category)
    return name if name in SYNTHETIC_CATEGORIES else None


# ----------------------------------------------------------------------- one object
def transform_object(rgb: np.ndarray, mask: np.ndarray, box: Sequence[int], scale: float,
                     angle_deg: float, flip: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The object mirrored (``flip``: left-right), scaled and rotated about its box centre.

    Returns ``(patch_rgb [h, w, 3] uint8, patch_mask [h, w] bool)`` cut tight to the mask.
    Scale 1, angle 0 copies the pixels exactly (the patch is the crop's mask box).
    Downscaling goes through an area resize first (no aliasing); the mask is resampled
    as a float and kept where >= 0.5."""
    import cv2
    m = 2                                               # interpolation margin
    x1, y1, x2, y2 = (int(v) for v in box)
    h0, w0 = mask.shape
    pad = ((max(0, m - y1), max(0, y2 + m - h0)), (max(0, m - x1), max(0, x2 + m - w0)))
    img = np.pad(rgb, pad + ((0, 0),), mode="edge")[y1 - m + pad[0][0]: y2 + m + pad[0][0],
                                                     x1 - m + pad[1][0]: x2 + m + pad[1][0]]
    msk = np.pad(mask, pad)[y1 - m + pad[0][0]: y2 + m + pad[0][0],
                            x1 - m + pad[1][0]: x2 + m + pad[1][0]].astype(np.float32)
    if flip:
        img, msk = img[:, ::-1], msk[:, ::-1]
    bw, bh = float(x2 - x1), float(y2 - y1)
    s = float(scale)
    if s < 1.0:
        img = cv2.resize(np.ascontiguousarray(img), (0, 0), fx=s, fy=s, interpolation=cv2.INTER_AREA)
        msk = cv2.resize(np.ascontiguousarray(msk), (0, 0), fx=s, fy=s, interpolation=cv2.INTER_AREA)
        bw, bh, m_src, s = bw * scale, bh * scale, m * scale, 1.0
    else:
        bw, bh, m_src = bw * s, bh * s, m * s
    a = math.radians(angle_deg)
    c, sn = math.cos(a), math.sin(a)
    out_w = int(math.ceil(abs(c) * bw + abs(sn) * bh - 1e-9)) + 2 * m
    out_h = int(math.ceil(abs(sn) * bw + abs(c) * bh - 1e-9)) + 2 * m
    # Continuous coordinates (pixel j covers [j, j + 1)): box centre -> patch centre.
    src_c = np.array([m_src + bw / 2, m_src + bh / 2]) / s       # in the source's pixels
    dst_c = np.array([out_w / 2, out_h / 2])
    lin = s * np.array([[c, sn], [-sn, c]])           # counter-clockwise on screen
    t = dst_c - lin @ src_c + lin @ [0.5, 0.5] - 0.5   # index coordinates = continuous - 0.5
    mat = np.concatenate([lin, t[:, None]], 1)
    img = cv2.warpAffine(np.ascontiguousarray(img), mat, (out_w, out_h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    msk = cv2.warpAffine(np.ascontiguousarray(msk), mat, (out_w, out_h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0) >= 0.5
    ys, xs = np.nonzero(msk)
    if len(ys) == 0:
        raise ValueError(f"object vanished at scale {scale} (box {tuple(box)})")
    sl = np.s_[ys.min(): ys.max() + 1, xs.min(): xs.max() + 1]
    return img[sl], msk[sl]


def paste(canvas: np.ndarray, instances: np.ndarray, patch_rgb: np.ndarray, patch_mask: np.ndarray,
          x0: int, y0: int, instance_id: int) -> None:
    """Write the patch's masked pixels at top-left ``(x0, y0)`` into ``canvas [H, W, 3]``
    and ``instance_id`` into ``instances [H, W]`` (in place; the patch lies inside)."""
    ph, pw = patch_mask.shape
    region = np.s_[y0:y0 + ph, x0:x0 + pw]
    canvas[region][patch_mask] = patch_rgb[patch_mask]
    instances[region][patch_mask] = instance_id


def occlusion_ok(instances: np.ndarray, pasted: Sequence[int], patch_mask: np.ndarray, x0: int, y0: int,
                 max_occlusion: float) -> bool:
    """Would every earlier instance (``pasted[k - 1]`` = its pasted pixels) keep at least
    ``1 - max_occlusion`` of them visible after this patch goes on top?"""
    ph, pw = patch_mask.shape
    visible = np.bincount(instances.ravel(), minlength=len(pasted) + 1)[1:]
    lost = np.bincount(instances[y0:y0 + ph, x0:x0 + pw][patch_mask], minlength=len(pasted) + 1)[1:]
    return bool(np.all(visible - lost >= (1.0 - max_occlusion) * np.asarray(pasted, np.float64) - 1e-9))


# ----------------------------------------------------------------------- tables
def _noise(rng: np.random.Generator, h: int, w: int, cells: tuple[int, int]) -> np.ndarray:
    """Smooth value noise in [0, 1]: a random ``cells`` grid, bicubically upsampled."""
    import cv2
    g = rng.random((max(2, cells[0]), max(2, cells[1]))).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def _fractal(rng, h, w, base: int = 3, octaves: int = 5) -> np.ndarray:
    """Sum of octaves of value noise, normalised to [0, 1]."""
    acc = np.zeros((h, w), np.float32)
    for k in range(octaves):
        n = base * 2 ** k
        acc += 0.5 ** k * _noise(rng, h, w, (max(2, n * h // max(h, w)), max(2, n * w // max(h, w))))
    acc -= acc.min()
    return acc / max(float(acc.max()), 1e-6)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    import colorsys
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v), np.float32) * 255


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a * (1 - t[..., None]) + b * t[..., None]


def _wood(rng, n):
    light = _hsv(rng.uniform(0.05, 0.11), rng.uniform(0.3, 0.65), rng.uniform(0.55, 0.9))
    dark = light * rng.uniform(0.45, 0.75)
    plank = int(rng.integers(60, 160))
    yy = np.arange(n, dtype=np.float32)[:, None]
    idx = (yy // plank).astype(np.int64)
    phase = rng.uniform(0, 2 * np.pi, idx.max() + 1).astype(np.float32)[idx]
    warp = _noise(rng, n, n, (4, 24)) * rng.uniform(6, 20)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (yy + warp) / rng.uniform(6, 18) + phase)
    streaks = _noise(rng, n, n, (n // 4, 6))               # fine lines along the grain
    t = np.clip(0.55 * rings + 0.45 * streaks, 0, 1) ** rng.uniform(0.8, 1.6)
    img = _mix(dark, light, t)
    img *= rng.uniform(0.88, 1.12, idx.max() + 1).astype(np.float32)[idx][..., None]
    img[(yy % plank < 2)[:, 0]] *= 0.55                     # seams between planks
    return img


def _laminate(rng, n):
    col = _hsv(rng.random(), rng.uniform(0.0, 0.35), rng.uniform(0.45, 0.95))
    img = col * (0.94 + 0.12 * _fractal(rng, n, n, base=2))[..., None]
    return img + rng.normal(0, 3, (n, n, 1)).astype(np.float32)


def _cloth(rng, n):
    a = _hsv(rng.random(), rng.uniform(0.3, 0.85), rng.uniform(0.35, 0.9))
    if rng.random() < 0.5:                                   # checked tablecloth
        b = _hsv(rng.random(), rng.uniform(0.0, 0.3), rng.uniform(0.8, 1.0))
        p = int(rng.integers(16, 48))
        yy, xx = np.mgrid[0:n, 0:n]
        t = (((yy // p) % 2) + ((xx // p) % 2)).astype(np.float32) / 2
        img = _mix(a, b, t)
    else:
        img = np.broadcast_to(a, (n, n, 3)).astype(np.float32)
    p = rng.uniform(2.5, 5.0)                                # the weave
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    over = ((np.floor(xx / p) + np.floor(yy / p)) % 2).astype(bool)
    thread = np.where(over, np.sin(np.pi * xx / p) ** 2, np.sin(np.pi * yy / p) ** 2)
    img = img * (0.85 + 0.15 * thread)[..., None]
    return img * (0.9 + 0.15 * _fractal(rng, n, n, base=3))[..., None]


def _stone(rng, n):
    base = _hsv(rng.uniform(0.0, 0.15), rng.uniform(0.0, 0.2), rng.uniform(0.6, 0.95))
    f = _fractal(rng, n, n, base=3)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    # Faint, sparse veins (strong ones read as contour lines) over speckled mottling.
    veins = np.abs(np.sin((xx + yy) / rng.uniform(60, 160) + 4 * f)) ** 0.12
    mottle = 0.6 * _fractal(rng, n, n, base=6) + 0.4 * _noise(rng, n, n, (n // 3, n // 3))
    img = base * (0.9 + 0.1 * veins)[..., None] * (0.88 + 0.14 * mottle)[..., None]
    return img + rng.normal(0, 2, (n, n, 1)).astype(np.float32)


TABLES = {"wood": _wood, "laminate": _laminate, "cloth": _cloth, "stone": _stone}


def table_background(rng: np.random.Generator, height: int, width: int) -> tuple[np.ndarray, str]:
    """A procedural table texture ``[H, W, 3] float32`` (0-255) and its kind, drawn on a
    square and rotated so the grain/weave runs in a random direction."""
    import cv2
    kind = list(TABLES)[int(rng.integers(len(TABLES)))]
    n = int(math.ceil(math.hypot(width, height))) + 2
    tex = TABLES[kind](rng, n).astype(np.float32)
    rot = cv2.getRotationMatrix2D((n / 2, n / 2), float(rng.uniform(-180, 180)), 1.0)
    rot[:, 2] -= [(n - width) / 2, (n - height) / 2]
    return cv2.warpAffine(tex, rot, (width, height), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT), kind


def lighting(rng: np.random.Generator, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """``([H, W] gain, unit light direction)``: a linear gradient plus a soft spot."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    a = rng.uniform(0, 2 * np.pi)
    d = np.array([math.cos(a), math.sin(a)], np.float32)
    u = ((xx - width / 2) * d[0] + (yy - height / 2) * d[1]) / max(width, height)
    gain = 1.0 + rng.uniform(0.15, 0.45) * u
    sx, sy = rng.uniform(0, width), rng.uniform(0, height)
    r2 = ((xx - sx) ** 2 + (yy - sy) ** 2) / (rng.uniform(0.4, 0.9) * max(width, height)) ** 2
    gain = gain * (rng.uniform(0.8, 0.95) + rng.uniform(0.1, 0.25) * np.exp(-r2))
    return gain.astype(np.float32), d


def _shadow(canvas: np.ndarray, patch_mask: np.ndarray, x0: int, y0: int, offset: np.ndarray,
            sigma: float, strength: float) -> None:
    """Darken ``canvas`` under a blurred, shifted copy of the patch mask (in place)."""
    import cv2
    h, w = canvas.shape[:2]
    sh = np.zeros((h, w), np.float32)
    ph, pw = patch_mask.shape
    dx, dy = int(round(offset[0])), int(round(offset[1]))
    ys0, xs0 = max(0, y0 + dy), max(0, x0 + dx)
    ys1, xs1 = min(h, y0 + dy + ph), min(w, x0 + dx + pw)
    if ys1 <= ys0 or xs1 <= xs0:
        return
    sh[ys0:ys1, xs0:xs1] = patch_mask[ys0 - y0 - dy: ys1 - y0 - dy, xs0 - x0 - dx: xs1 - x0 - dx]
    sh = cv2.GaussianBlur(sh, (0, 0), sigma)
    canvas *= (1.0 - strength * sh)[..., None]


# ----------------------------------------------------------------------- one scene
@dataclasses.dataclass
class CompositeScene:
    rgb: np.ndarray                 # [H, W, 3] uint8
    instances: np.ndarray           # [H, W] uint8, 0 = table, k = k-th pasted object
    labels: list[int]               # class id of instance k at k - 1
    record: dict                    # composite/<stem>.json


def compose_scene(crops: Sequence[Crop], class_names: Sequence[str], cfg: CompositeConfig,
                  index: int) -> CompositeScene:
    """Scene ``index`` of ``cfg`` (seeded by ``(cfg.seed, index)``); see the module doc."""
    rng = np.random.default_rng([cfg.seed, index])
    h, w = cfg.height, cfg.width
    by_cat: dict[str, list[Crop]] = {}
    for c in crops:
        by_cat.setdefault(c.category, []).append(c)
    cats = sorted(by_cat)
    if len(cats) < cfg.min_objects:
        raise ValueError(f"{len(cats)} UMD_i categories, fewer than min_objects={cfg.min_objects}")
    n = int(rng.integers(cfg.min_objects, min(cfg.max_objects, len(cats)) + 1))
    chosen = [cats[i] for i in rng.choice(len(cats), n, replace=False)]
    canvas, kind = table_background(rng, h, w)
    gain, light = lighting(rng, h, w)
    offset = -light * rng.uniform(3, 10)                    # shadows fall away from the light
    sigma, strength = rng.uniform(3, 7), rng.uniform(0.25, 0.45)
    instances = np.zeros((h, w), np.uint8)
    labels, pasted, objects, left_out = [], [], [], []
    zoom = math.exp(rng.uniform(math.log(cfg.zoom[0]), math.log(cfg.zoom[1])))
    for cat in chosen:
        crop = by_cat[cat][int(rng.integers(len(by_cat[cat])))]
        x1, y1, x2, y2 = crop.box
        for _ in range(PLACEMENT_TRIES):
            native = max(x2 - x1, y2 - y1)
            side = native * zoom * math.exp(rng.uniform(math.log(1 - cfg.jitter), -math.log(1 - cfg.jitter)))
            scale = min(max(side, cfg.long_side[0]), cfg.long_side[1]) / native
            lim = UPRIGHT_ROTATION_DEG if cat in UPRIGHT_CATEGORIES else 180.0
            angle = float(rng.uniform(-lim, lim))
            flip = bool(rng.random() < 0.5)
            prgb, pmask = transform_object(crop.rgb, crop.mask, crop.box, scale, angle, flip)
            ph, pw = pmask.shape
            if pw + 2 * EDGE_MARGIN > w or ph + 2 * EDGE_MARGIN > h:
                continue
            x0 = int(rng.integers(EDGE_MARGIN, w - pw - EDGE_MARGIN + 1))
            y0 = int(rng.integers(EDGE_MARGIN, h - ph - EDGE_MARGIN + 1))
            if occlusion_ok(instances, pasted, pmask, x0, y0, cfg.max_occlusion):
                break
        else:
            left_out.append({"category": cat, "source": crop.name})
            continue
        _shadow(canvas, pmask, x0, y0, offset, sigma, strength)
        k = len(pasted) + 1
        paste(canvas, instances, prgb.astype(np.float32), pmask, x0, y0, k)
        pasted.append(int(pmask.sum()))
        labels.append(class_names.index(cat))
        objects.append({"instance_id": k, "category": cat, "class_id": labels[-1], "source": crop.name,
                        "scale": round(scale, 6), "angle_deg": round(angle, 4), "flip": flip,
                        "offset": [x0, y0], "patch_size": [pw, ph], "pasted_pixels": pasted[-1]})
    if len(pasted) < cfg.min_objects:
        raise RuntimeError(f"scene {index}: only {len(pasted)} objects could be placed "
                           f"(max_occlusion {cfg.max_occlusion}, long_side {cfg.long_side})")
    visible = np.bincount(instances.ravel(), minlength=len(pasted) + 1)[1:]
    for o, v in zip(objects, visible):
        o["visible_pixels"] = int(v)
        o["visible_fraction"] = round(int(v) / o["pasted_pixels"], 4)
    img = canvas * gain[..., None] + rng.normal(0, 2.0, canvas.shape).astype(np.float32)
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    record = {"image": f"{index:06d}.png", "table": kind, "zoom": round(zoom, 6), "requested_objects": n,
              "objects": objects, "left_out": left_out}
    return CompositeScene(rgb, instances, labels, record)


# ----------------------------------------------------------------------- dataset
def sequence_name(index: int) -> str:
    return f"scenes/{index:06d}"


def category_table(crops: Sequence[Crop]) -> list[dict]:
    """Per UMD_i category: id, name, crop count, synthetic-world name and ``in_synthetic``."""
    cats = sorted({c.category for c in crops})
    return [{"id": i + 1, "name": c, "crops": sum(k.category == c for k in crops),
             "in_synthetic": synthetic_name(c) is not None, "synthetic_name": synthetic_name(c)}
            for i, c in enumerate(cats)]


def write_composites(umd_root: str | Path, out: str | Path, cfg: CompositeConfig) -> dict:
    """Write ``cfg.scenes`` composites to ``out`` (must be absent or empty); returns the
    ``composite.json`` dict. Written under a temporary name, renamed when complete."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out}: exists and is not an empty folder; choose another --out")
    crops = load_crops(umd_root)
    table = category_table(crops)
    class_names = ("background",) + tuple(c["name"] for c in table)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        write_class_names(tmp, class_names)
        counts = np.zeros(len(class_names), np.int64)
        left_out = 0
        for i in range(cfg.scenes):
            sc = compose_scene(crops, class_names, cfg, i)
            write_ocid_image(tmp, sequence_name(i), f"{i:06d}.png", sc.rgb, sc.instances, sc.labels,
                             depth=np.zeros(sc.instances.shape, np.float32), split=SPLIT)
            rec = tmp / sequence_name(i) / "composite" / f"{i:06d}.json"
            rec.parent.mkdir(parents=True, exist_ok=True)
            rec.write_text(compact_json(sc.record))
            np.add.at(counts, sc.labels, 1)
            left_out += len(sc.record["left_out"])
        for c in table:
            c["instances"] = int(counts[c["id"]])
        meta = {
            "format": FORMAT, "version": VERSION, "test_only": True, "note": TEST_ONLY_NOTE,
            "umd_i": str(Path(umd_root).resolve()), "seed": cfg.seed, "scenes": cfg.scenes,
            "image_size": [cfg.width, cfg.height], "split_file": f"data_split/{SPLIT}.txt",
            "objects_per_scene": [cfg.min_objects, cfg.max_objects],
            "category_draw": "distinct categories per scene, uniform; then a crop of the category, uniform",
            "mask_refine": "UMD_i mask: 5 px median, then eroded 1 px (its edge holds mat pixels)",
            "zoom": list(cfg.zoom), "jitter": cfg.jitter, "long_side_px": list(cfg.long_side),
            "scale_draw": ("scale = zoom (per scene, log-uniform) x jitter (per object, log-uniform in "
                           "[1 - jitter, 1 / (1 - jitter)]), then clipped so the mask box's longer "
                           "side is within long_side_px; UMD_i crops keep their relative sizes"),
            "rotation_deg": {"default": [-180.0, 180.0],
                             "upright": [-UPRIGHT_ROTATION_DEG, UPRIGHT_ROTATION_DEG],
                             "upright_categories": list(UPRIGHT_CATEGORIES)},
            "flip": "left-right with probability 0.5",
            "max_occlusion": cfg.max_occlusion, "placement_tries": PLACEMENT_TRIES,
            "placement_rule": ("later pastes occlude earlier ones; a placement is accepted only if "
                               "every instance keeps >= 1 - max_occlusion of its pasted pixels "
                               "visible and the object is inside the image; after placement_tries "
                               "failures the object is left out of the scene"),
            "objects_left_out": left_out, "instances": int(counts.sum()),
            "depth": "none (depth PNGs are all 0 = no reading)", "grasps": "none",
            "synthetic_aliases": SYNTHETIC_ALIASES, "categories": table,
        }
        (tmp / "composite.json").write_text(json.dumps(meta, indent=1) + "\n")
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


def contact_sheet(root: str | Path, png: str | Path, scenes: int = 12, size: int = 320) -> Path:
    """The first ``scenes`` composites with their masks and category boxes, 3 a row."""
    from jaxtog import viz
    reader = OCIDGrasp(root, SPLIT, load_depth=False)
    tiles = [viz.draw_sample(reader[i], size=size, max_grasps=0, title=reader.items[i][1])
             for i in range(min(scenes, len(reader)))]
    return viz.save_image(png, viz.make_grid(tiles, cols=3))


# ----------------------------------------------------------------------- CLI
def _pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'MIN,MAX', got {text!r}") from None
    return lo, hi


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.composite", description=__doc__.split("\n")[0])
    ap.add_argument("--umd", required=True, help="UMD_i root (holds dataset/<category>_<NN>/)")
    ap.add_argument("--out", required=True, help="output folder (must be absent or empty)")
    d = CompositeConfig()
    ap.add_argument("--scenes", type=int, default=d.scenes)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--width", type=int, default=d.width)
    ap.add_argument("--height", type=int, default=d.height)
    ap.add_argument("--min-objects", type=int, default=d.min_objects)
    ap.add_argument("--max-objects", type=int, default=d.max_objects)
    ap.add_argument("--zoom", type=_pair, default=d.zoom,
                    help="MIN,MAX scale of the crops per scene (log-uniform; 1 = UMD_i's pixels)")
    ap.add_argument("--long-side", type=_pair, default=d.long_side,
                    help="MIN,MAX pixels an object's longer mask-box side is clipped to")
    ap.add_argument("--max-occlusion", type=float, default=d.max_occlusion,
                    help="largest fraction of an object's pasted pixels later objects may cover")
    ap.add_argument("--sheet", help="also write a contact sheet PNG of the first 12 scenes here")
    a = ap.parse_args(argv)
    prog = "python -m sim.composite"
    try:
        cfg = CompositeConfig(scenes=a.scenes, seed=a.seed, width=a.width, height=a.height,
                              min_objects=a.min_objects, max_objects=a.max_objects,
                              zoom=tuple(a.zoom), long_side=tuple(a.long_side),
                              max_occlusion=a.max_occlusion)
        meta = write_composites(a.umd, a.out, cfg)
    except (DatasetError, FileExistsError, ValueError, RuntimeError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    inside = sum(c["instances"] for c in meta["categories"] if c["in_synthetic"])
    print(f"wrote {cfg.scenes} composite test scenes ({meta['instances']} objects, {inside} of "
          f"categories in the synthetic world, {meta['objects_left_out']} left out) to {a.out}")
    if a.sheet:
        print(f"contact sheet: {contact_sheet(a.out, a.sheet)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
