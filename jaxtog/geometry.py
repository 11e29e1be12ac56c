"""Grasp rectangles and boxes: the one geometric convention of the project.

Coordinates are continuous pixels, x to the right, y down; pixel (i, j) covers
[j, j+1) x [i, i+1). A grasp is ``(x, y, w, h, theta)``:

* ``(x, y)`` the rectangle centre,
* ``w`` the gripper opening (distance between the jaws, measured along ``theta``),
* ``h`` the jaw size,
* ``theta`` in [-pi/2, pi/2), the direction of the opening edge p0->p1,
  ``theta = atan2(y1 - y0, x1 - x0)``; with y down a positive theta turns clockwise
  on screen.

Corners come in Cornell order: p0->p1 is an opening edge (length w, direction theta),
p1->p2 a jaw edge (length h, direction theta + pi/2).

Boxes are ``(x1, y1, x2, y2)`` with width ``x2 - x1`` (no +1).

Every function works on numpy arrays and on ``jax.numpy`` arrays (the array module is
picked from the input), so the same code serves data readers and jitted models.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

Array = Any  # np.ndarray or jax.Array

BBOX_CLIP = math.log(1000.0 / 16)  # torchvision's clamp of log-size deltas


def _xp(*arrays: Array):
    """numpy for numpy/python inputs, jax.numpy as soon as one input is a jax array."""
    for a in arrays:
        if type(a).__module__.startswith(("jax", "jaxlib")):
            import jax.numpy as jnp
            return jnp
    return np


# --------------------------------------------------------------------------- angles
def wrap_angle(theta: Array) -> Array:
    """Map angles onto [-pi/2, pi/2): a grasp and its 180-degree turn are one grasp."""
    xp = _xp(theta)
    return xp.mod(theta + math.pi / 2, math.pi) - math.pi / 2


def angle_difference(a: Array, b: Array) -> Array:
    """Unsigned angle between two grasp directions, modulo pi, in [0, pi/2]."""
    xp = _xp(a, b)
    return xp.abs(wrap_angle(a - b))


# --------------------------------------------------------------------------- grasps
def grasp_to_corners(g: Array) -> Array:
    """``[..., 5]`` grasps -> ``[..., 4, 2]`` corners in Cornell order (p0->p1 opening)."""
    xp = _xp(g)
    x, y, w, h, t = (g[..., i] for i in range(5))
    c, s = xp.cos(t), xp.sin(t)
    ux, uy = c * w / 2, s * w / 2          # half opening edge, along theta
    vx, vy = -s * h / 2, c * h / 2         # half jaw edge, along theta + pi/2
    px = xp.stack([x - ux - vx, x + ux - vx, x + ux + vx, x - ux + vx], axis=-1)
    py = xp.stack([y - uy - vy, y + uy - vy, y + uy + vy, y - uy + vy], axis=-1)
    return xp.stack([px, py], axis=-1)


def corners_to_grasp(c: Array) -> Array:
    """``[..., 4, 2]`` corners (p0->p1 an opening edge) -> ``[..., 5]`` grasps.

    Both opening edges and both jaw edges are averaged, so slightly non-rectangular
    hand labels give the rectangle that fits them best.
    """
    xp = _xp(c)
    p0, p1, p2, p3 = c[..., 0, :], c[..., 1, :], c[..., 2, :], c[..., 3, :]
    centre = (p0 + p1 + p2 + p3) / 4
    opening = (p1 - p0 + p2 - p3) / 2
    jaw = (p2 - p1 + p3 - p0) / 2
    w = xp.sqrt(xp.sum(opening ** 2, axis=-1))
    h = xp.sqrt(xp.sum(jaw ** 2, axis=-1))
    t = wrap_angle(xp.arctan2(opening[..., 1], opening[..., 0]))
    return xp.stack([centre[..., 0], centre[..., 1], w, h, t], axis=-1)


def grasp_bounding_boxes(g: Array) -> Array:
    """``[..., 5]`` grasps -> ``[..., 4]`` axis-aligned boxes that enclose them."""
    xp = _xp(g)
    c = grasp_to_corners(g)
    return xp.concatenate([c.min(axis=-2), c.max(axis=-2)], axis=-1)


def transform_grasps(g: Array, matrix: Array) -> Array:
    """Apply a 2x3 similarity ``matrix`` (rotation/flip/scale + shift) to ``[..., 5]``.

    A reflection flips the orientation of the corner order; the result is still a
    valid grasp because opening and jaw edges are measured from the moved corners.
    """
    xp = _xp(g, matrix)
    c = grasp_to_corners(g)
    m = xp.asarray(matrix, dtype=c.dtype)
    moved = c @ m[:, :2].T + m[:, 2]
    return corners_to_grasp(moved)


def _polygon_area(pts: Array) -> Array:
    """Shoelace area of ``[..., K, 2]`` ordered polygons (closing edge included)."""
    xp = _xp(pts)
    x, y = pts[..., 0], pts[..., 1]
    xn, yn = xp.roll(x, -1, axis=-1), xp.roll(y, -1, axis=-1)
    return 0.5 * xp.abs(xp.sum(x * yn - xn * y, axis=-1))


def _rect_frame(g: Array):
    """Centre, unit opening axis, unit jaw axis and half sizes of ``[..., 5]`` grasps."""
    xp = _xp(g)
    t = g[..., 4]
    u = xp.stack([xp.cos(t), xp.sin(t)], axis=-1)
    v = xp.stack([-xp.sin(t), xp.cos(t)], axis=-1)
    return g[..., :2], u, v, g[..., 2] / 2, g[..., 3] / 2


def _inside(pts: Array, g: Array, eps: float) -> Array:
    """``pts[..., K, 2]`` inside rectangles ``g[..., 5]`` (boundary included)."""
    xp = _xp(pts, g)
    c, u, v, hw, hh = _rect_frame(g)
    d = pts - c[..., None, :]
    du = xp.abs(xp.sum(d * u[..., None, :], axis=-1))
    dv = xp.abs(xp.sum(d * v[..., None, :], axis=-1))
    return (du <= hw[..., None] + eps) & (dv <= hh[..., None] + eps)


def _pairwise_rotated_iou(a: Array, b: Array) -> Array:
    """IoU of rectangles paired element-wise: ``a[P, 5]``, ``b[P, 5]`` -> ``[P]``.

    The intersection of two convex polygons is the convex polygon whose vertices are
    the corners of each inside the other plus the edge-edge crossings; those points are
    sorted by angle around their mean and closed with the shoelace formula. Unused
    slots repeat the first valid point, which adds no area.
    """
    xp = _xp(a, b)
    ca, cb = grasp_to_corners(a), grasp_to_corners(b)             # [P, 4, 2]
    scale = xp.maximum(xp.max(xp.abs(a[:, 2:4]), axis=-1), xp.max(xp.abs(b[:, 2:4]), axis=-1))
    eps = 1e-6 * xp.maximum(scale, 1.0)[:, None]
    in_a = _inside(cb, a, 0) | _inside(cb, a, eps)                  # b corners in a
    in_b = _inside(ca, b, 0) | _inside(ca, b, eps)

    # All 16 edge pairs: p + t r  and  q + s w.
    p = ca[:, :, None, :]
    r = (xp.roll(ca, -1, axis=1) - ca)[:, :, None, :]
    q = cb[:, None, :, :]
    s = (xp.roll(cb, -1, axis=1) - cb)[:, None, :, :]

    def cross(m, n):
        return m[..., 0] * n[..., 1] - m[..., 1] * n[...,0]

    denom = cross(r, s)
    safe = xp.where(xp.abs(denom) < 1e-12, 1.0, denom)
    t = cross(q - p, s) / safe
    u = cross(q - p, r) / safe
    tol = 1e-9
    hit = (xp.abs(denom) >= 1e-12) & (t >= -tol) & (t <= 1 + tol) & (u >= -tol) & (u <= 1 + tol)
    crossings = (p + t[..., None] * r).reshape(-1, 16, 2)
    hit = hit.reshape(-1, 16)

    pts = xp.concatenate([ca, cb, crossings], axis=1)              # [P, 24, 2]
    valid = xp.concatenate([in_b, in_a, hit], axis=1)              # [P, 24]
    n = valid.sum(axis=1)
    w = valid.astype(pts.dtype)
    mean = (pts * w[..., None]).sum(axis=1) / xp.maximum(n, 1)[:, None]
    d = pts - mean[:, None, :]
    ang = xp.where(valid, xp.arctan2(d[..., 1], d[..., 0]), 10.0)  # invalid last
    order = xp.argsort(ang, axis=1)
    pts = xp.take_along_axis(pts, order[..., None], axis=1)
    valid = xp.take_along_axis(valid, order, axis=1)
    pts = xp.where(valid[..., None], pts, pts[:, :1, :])
    inter = xp.where(n >= 3, _polygon_area(pts), 0.0)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    return xp.where(union > 0, inter / xp.where(union > 0, union, 1.0), 0.0)


def rotated_iou(a: Array, b: Array, chunk: int = 1 << 16) -> Array:
    """Exact IoU of every rotated rectangle in ``a[N, 5]`` with every one in ``b[M, 5]``.

    Returns ``[N, M]``. Work is split into blocks of at most ``chunk`` pairs (numpy) so
    thousands of grasps fit in memory; under jit the whole ``N x M`` block is built.
    """
    xp = _xp(a, b)
    a = xp.asarray(a, dtype=xp.float64 if xp is np else None)
    b = xp.asarray(b, dtype=a.dtype)
    n, m = a.shape[0], b.shape[0]
    if xp is not np:
        aa = xp.repeat(a, m, axis=0)
        bb = xp.tile(b, (n, 1))
        return _pairwise_rotated_iou(aa, bb).reshape(n, m)
    out = np.zeros((n, m), dtype=np.float64)
    if n == 0 or m == 0:
        return out
    rows = max(1, chunk // max(m, 1))
    for i in range(0, n, rows):
        blk = a[i:i + rows]
        aa = np.repeat(blk, m, axis=0)
        bb = np.tile(b, (blk.shape[0], 1))
        out[i:i + rows] = _pairwise_rotated_iou(aa, bb).reshape(blk.shape[0], m)
    return out


def grasp_centres_in(region: Array, grasps: Array) -> Array:
    """``[G] bool``: grasps ``[G, 5]`` whose centre's pixel (``floor(x), floor(y)``, the pixel
    that covers it) is set in ``region [H, W] bool``; a centre off the image is False.
    OS-TOG's "grasp in the task region" test."""
    xp = _xp(region, grasps)
    h, w = region.shape
    col, row = xp.floor(grasps[..., 0]), xp.floor(grasps[..., 1])
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    r = xp.clip(row, 0, h - 1).astype(np.int32)
    c = xp.clip(col, 0, w - 1).astype(np.int32)
    return inside & region[r, c]


# --------------------------------------------------------------------------- boxes
def box_area(boxes: Array) -> Array:
    """``[..., 4]`` -> ``[...]`` area; inverted boxes count as zero."""
    xp = _xp(boxes)
    return xp.maximum(boxes[..., 2] - boxes[..., 0], 0) * xp.maximum(boxes[..., 3] - boxes[..., 1], 0)


def box_iou(a: Array, b: Array) -> Array:
    """IoU of ``a[..., N, 4]`` with ``b[..., M, 4]`` -> ``[..., N, M]`` (0 where the union is 0)."""
    xp = _xp(a, b)
    lt = xp.maximum(a[..., :, None, :2], b[..., None, :, :2])
    rb = xp.minimum(a[..., :, None, 2:], b[..., None, :, 2:])
    wh = xp.maximum(rb - lt, 0)
    inter = wh[..., 0] * wh[..., 1]
    union = box_area(a)[..., :, None] + box_area(b)[..., None, :] - inter
    return xp.where(union > 0, inter / xp.where(union > 0, union, 1), 0)


def clip_boxes(boxes: Array, height: float, width: float) -> Array:
    """Clip ``[..., 4]`` boxes to the image ``[0, width] x [0, height]``."""
    xp = _xp(boxes)
    lo = xp.zeros(4, dtype=boxes.dtype)
    hi = xp.asarray([width, height, width, height], dtype=boxes.dtype)
    return xp.clip(boxes, lo, hi)


def encode_boxes(boxes: Array, anchors: Array,
                 weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0)) -> Array:
    """Regression targets ``(dx, dy, dw, dh)`` of ``boxes`` relative to ``anchors``.

    ``dx = wx (gx - ax) / aw``, ``dw = ww log(gw / aw)`` (R-CNN / torchvision form).
    Shapes broadcast: ``[..., 4]``.
    """
    xp = _xp(boxes, anchors)
    aw = anchors[..., 2] - anchors[..., 0]
    ah = anchors[..., 3] - anchors[..., 1]
    ax = anchors[..., 0] + 0.5 * aw
    ay = anchors[..., 1] + 0.5 * ah
    gw = boxes[..., 2] - boxes[..., 0]
    gh = boxes[..., 3] - boxes[..., 1]
    gx = boxes[..., 0] + 0.5 * gw
    gy = boxes[..., 1] + 0.5 * gh
    aw, ah = xp.maximum(aw, 1e-6), xp.maximum(ah, 1e-6)
    gw, gh = xp.maximum(gw, 1e-6), xp.maximum(gh, 1e-6)
    wx, wy, ww, wh = weights
    return xp.stack([wx * (gx - ax) / aw, wy * (gy - ay) / ah,
                     ww * xp.log(gw / aw), wh * xp.log(gh / ah)], axis=-1)


def decode_boxes(deltas: Array, anchors: Array,
                 weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0)) -> Array:
    """Inverse of :func:`encode_boxes`; log-size deltas are clamped like torchvision."""
    xp = _xp(deltas, anchors)
    aw = anchors[..., 2] - anchors[..., 0]
    ah = anchors[..., 3] - anchors[..., 1]
    ax = anchors[..., 0] + 0.5 * aw
    ay = anchors[..., 1] + 0.5 * ah
    wx, wy, ww, wh = weights
    dx, dy = deltas[..., 0] / wx, deltas[..., 1] / wy
    dw = xp.minimum(deltas[..., 2] / ww, BBOX_CLIP)
    dh = xp.minimum(deltas[..., 3] / wh, BBOX_CLIP)
    cx, cy = ax + dx * aw, ay + dy * ah
    w, h = aw * xp.exp(dw), ah * xp.exp(dh)
    return xp.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], axis=-1)


# ------------------------------------------------------------- grasps relative to RoIs
def encode_grasps(grasps: Array, rois: Array) -> Array:
    """GSMR-CNN's RoI-relative grasp code, ``[..., 5]`` against ``[..., 4]`` RoIs:
    ``((gx - x1) / rw, (gy - y1) / rh, gw / rw, gh / rh, theta)``."""
    xp = _xp(grasps, rois)
    rw = xp.maximum(rois[..., 2] - rois[..., 0], 1e-6)
    rh = xp.maximum(rois[..., 3] - rois[..., 1], 1e-6)
    return xp.stack([(grasps[..., 0] - rois[..., 0]) / rw, (grasps[..., 1] - rois[..., 1]) / rh,
                     grasps[..., 2] / rw, grasps[..., 3] / rh, grasps[..., 4]], axis=-1)


def decode_grasps(codes: Array, rois: Array) -> Array:
    """Inverse of :func:`encode_grasps`; the angle is wrapped onto [-pi/2, pi/2)."""
    xp = _xp(codes, rois)
    rw = rois[..., 2] - rois[..., 0]
    rh = rois[..., 3] - rois[..., 1]
    return xp.stack([rois[..., 0] + codes[..., 0] * rw, rois[..., 1] + codes[..., 1] * rh,
                     codes[..., 2] * rw, codes[..., 3] * rh, wrap_angle(codes[..., 4])], axis=-1)
