"""Coloured OpenCV shapes as matcher segments: one category per shape, no files needed.

Each instance draws its shape with a random colour, size, aspect, rotation and texture on
a random textured background (seeded by ``(seed, category, instance)``), then becomes a
magnified segment (:func:`jaxtog.data.segments.magnified_segment`). The object matcher's
``data.source = "shapes"`` (tests and the CPU ``tiny`` run) reads these.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from jaxtog.data.segments import SegmentSet, magnified_segment

SHAPES = ("circle", "square", "triangle", "star", "cross", "ring", "hexagon", "arrow", "crescent", "tee")


def _shape_polygon(name: str) -> list[np.ndarray]:
    """Unit-size outline(s) of a shape, centred at 0 (several = union; ring/crescent via holes)."""
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    circle = np.stack([np.cos(t), np.sin(t)], 1)
    reg = lambda n, r=1.0, a0=0.0: np.stack([r * np.cos(a0 + 2 * np.pi * np.arange(n) / n),
                                             r * np.sin(a0 + 2 * np.pi * np.arange(n) / n)], 1)
    if name == "circle":
        return [circle]
    if name == "square":
        return [np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * 0.85]
    if name == "triangle":
        return [reg(3, 1.0, -np.pi / 2)]
    if name == "star":
        outer, inner = reg(5, 1.0, -np.pi / 2), reg(5, 0.42, -np.pi / 2 + np.pi / 5)
        return [np.stack([outer, inner], 1).reshape(-1, 2)]
    if name == "cross":
        a, b = 0.3, 1.0
        return [np.array([[-a, -b], [a, -b], [a, -a], [b, -a], [b, a], [a, a], [a, b], [-a, b],
                          [-a, a], [-b, a], [-b, -a], [-a, -a]], float)]
    if name == "hexagon":
        return [reg(6)]
    if name == "arrow":
        return [np.array([[-1, -0.3], [0.2, -0.3], [0.2, -0.8], [1, 0], [0.2, 0.8], [0.2, 0.3], [-1, 0.3]], float)]
    if name == "tee":
        return [np.array([[-1, -1], [1, -1], [1, -0.5], [0.25, -0.5], [0.25, 1], [-0.25, 1],
                          [-0.25, -0.5], [-1, -0.5]], float)]
    if name in ("ring", "crescent"):
        return [circle]          # the hole is cut in _draw_shape
    raise ValueError(f"unknown shape {name!r}; known: {SHAPES}")


def _draw_shape(name: str, rng: np.random.Generator, canvas: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """One random instance of a shape on a random textured background -> (rgb, mask)."""
    h, w = canvas
    bg = rng.integers(0, 256, 3)
    img = np.clip(bg + rng.normal(0, 25, (h, w, 3)), 0, 255).astype(np.uint8)
    size = rng.uniform(0.25, 0.4) * min(h, w)
    aspect = rng.uniform(0.75, 1.33)
    angle = rng.uniform(0, 2 * np.pi)
    centre = np.array([rng.uniform(0.35, 0.65) * w, rng.uniform(0.35, 0.65) * h])
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    scale = np.array([size * aspect, size / aspect])
    to_px = lambda pts: np.round((pts * scale) @ rot.T + centre).astype(np.int32)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [to_px(p) for p in _shape_polygon(name)], 1)
    if name == "ring":
        cv2.fillPoly(mask, [to_px(_shape_polygon("circle")[0] * 0.55)], 0)
    elif name == "crescent":
        cv2.fillPoly(mask, [to_px(_shape_polygon("circle")[0] * 0.85 + np.array([0.45, 0.0]))], 0)
    colour = rng.integers(0, 256, 3)
    shade = np.clip(colour + rng.normal(0, 12, (h, w, 3)), 0, 255).astype(np.uint8)
    m = mask.astype(bool)
    img[m] = shade[m]
    return img, m


def shape_segments(categories: Sequence[str] = SHAPES, per_category: int = 30, size: int = 64,
                   seed: int = 0, canvas: tuple[int, int] = (96, 96)) -> SegmentSet:
    """Magnified segments of random shape instances; each instance is its own "image"."""
    imgs, masks, cats, sources = [], [], [], []
    for ci, name in enumerate(categories):
        for i in range(per_category):
            rng = np.random.default_rng((seed, ci, i))
            img, m = _draw_shape(name, rng, canvas)
            seg, sm, _ = magnified_segment(img, m, size)
            imgs.append(seg)
            masks.append(sm)
            cats.append(name)
            sources.append(f"shapes/{name}/{i}#0")
    return SegmentSet(np.stack(imgs), np.stack(masks), cats, sources)
