"""Image side of the grasp labels: steps 4 and 5 of :mod:`sim.labels`.

3D grasps (:class:`sim.labels.Grasps3D`) are projected into a view as they are written
to rectangle files (:func:`project_grasps`, :func:`written_grasps`,
:func:`grasp_corners_text`), widened to the object's visible mask where an oblique view
shows its sides (:func:`fit_to_mask`), and checked against the instance map
(:func:`check_grasps`); :func:`subsample` picks the labels kept of those that pass.
:func:`geom_luts` turns a render's geom ids into the dataset's label images (instance,
class, part and affordance maps).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from jaxtog.affordances import affordance_id
from jaxtog.geometry import corners_to_grasp, grasp_to_corners
from sim.labels import Grasps3D

if TYPE_CHECKING:
    from sim.scene import SceneSpec

CORNER_DECIMALS = 3      # rectangle files carry 3 decimals; labels are checked as written


def project_grasps(g3: Grasps3D, camera) -> np.ndarray:
    """3D grasps -> ``[G, 5]`` image grasps ``(x, y, w, h, theta)`` as written to files.

    The rectangle is the gripper's footprint at the object's top height: opening edge
    along the closing axis (length = opening), jaw edges of length = jaw. Corners are
    rounded to :data:`CORNER_DECIMALS` and refitted, i.e. exactly what a reader gets.
    """
    if len(g3) == 0:
        return np.zeros((0, 5), np.float32)
    u = g3.axis * (g3.opening / 2)[:, None]
    v = np.stack([-g3.axis[:, 1], g3.axis[:, 0], np.zeros(len(g3))], -1) * (g3.jaw / 2)[:, None]
    c = g3.centre
    corners3 = np.stack([c - u - v, c + u - v, c + u + v, c - u + v], 1)      # [G, 4, 3]
    uv, _ = camera.project(corners3)
    g = corners_to_grasp(uv)
    return written_grasps(g)


def written_grasps(g: np.ndarray) -> np.ndarray:
    """Grasps as they read back from a rectangle file with rounded corners."""
    corners = np.round(grasp_to_corners(np.asarray(g, np.float64)), CORNER_DECIMALS)
    return corners_to_grasp(corners).astype(np.float64)


def grasp_corners_text(g: np.ndarray) -> str:
    """Cornell/OCID rectangle text (4 ``x y`` lines per grasp) for ``[G, 5]`` grasps."""
    corners = np.round(grasp_to_corners(np.asarray(g, np.float64).reshape(-1, 5)), CORNER_DECIMALS)
    flat = corners.reshape(-1).tolist()
    line = f"%.{CORNER_DECIMALS}f %.{CORNER_DECIMALS}f\n"
    return (line * (len(flat) // 2)) % tuple(flat)


def grasp_corners_blocks(g: np.ndarray) -> list[str]:
    """:func:`grasp_corners_text` of each grasp alone, in order: the text of any subset of
    ``g`` is the concatenation of its blocks (corners are computed row by row)."""
    lines = grasp_corners_text(g).split("\n")
    return ["\n".join(lines[i:i + 4]) + "\n" for i in range(0, len(lines) - 1, 4)]


def fit_to_mask(grasps: np.ndarray, instance_map: np.ndarray, target_ids, margin_px) -> np.ndarray:
    """Widen image grasps whose jaws would land on the target's visible mask.

    A top-down grasp projected at the object's top height is exact for a camera looking
    straight down, but an oblique camera also sees the object's sides, and the jaw nearer
    the camera then falls on them. For each grasp the target's mask is walked along the
    opening axis (three lines across the jaw); when the run of mask pixels through the
    centre plus ``margin_px`` on each side is wider than the grasp, the grasp becomes
    that run plus margins, centred on it. Grasps whose run reaches the image border are
    returned unchanged (the check rejects them). ``instance_map`` may be any id map:
    :mod:`sim.make_dataset` passes part codes, so a run stops where the label's part does.
    """
    g = np.asarray(grasps, np.float64).reshape(-1, 5).copy()
    if len(g) == 0:
        return g
    n = len(g)
    tid = np.broadcast_to(np.asarray(target_ids), (n,)).astype(np.int64)
    m_px = np.broadcast_to(np.asarray(margin_px, np.float64), (n,))
    inst = np.asarray(instance_map)
    h_img, w_img = inst.shape
    reach = float(np.max(g[:, 2])) + 2 * float(np.max(m_px)) + 4
    step = 0.5
    k0 = int(np.ceil(reach / step))
    t = (np.arange(2 * k0 + 1) - k0) * step                              # [K]
    x, y, w, h, th = g.T
    u = np.stack([np.cos(th), np.sin(th)], -1)
    v = np.stack([-u[:, 1], u[:, 0]], -1)
    across = np.array([-0.45, 0.0, 0.45])
    pts = (g[:, None, None, :2] + t[None, None, :, None] * u[:, None, None, :]
           + (across[None, :, None, None] * h[:, None, None, None]) * v[:, None, None, :])
    vals = _pixels(inst, pts[..., 0], pts[..., 1])
    occ = (vals == tid[:, None, None]).any(1)                            # [G, K]
    edge = (vals < 0).all(1)                                             # off-image samples
    idx = np.arange(len(t))
    stop = ~occ | edge
    left = np.where(stop[:, :k0], idx[:k0], -1).max(1)
    right = np.where(stop[:, k0 + 1:], idx[k0 + 1:], len(t)).min(1)
    valid = occ[:, k0] & (left >= 0) & (right < len(t)) & ~edge[np.arange(n), np.clip(left, 0, len(t) - 1)] \
        & ~edge[np.arange(n), np.clip(right, 0, len(t) - 1)]
    t_lo = t[np.clip(left, 0, len(t) - 1)] + step / 2
    t_hi = t[np.clip(right, 0, len(t) - 1)] - step / 2
    need = (t_hi - t_lo) + 2 * m_px
    # Only widen where the projected rectangle does not already clear the run.
    widen = valid & ((t_hi + m_px > w / 2) | (-t_lo + m_px > w / 2))
    mid = (t_lo + t_hi) / 2
    g[widen, 0] = x[widen] + mid[widen] * u[widen, 0]
    g[widen, 1] = y[widen] + mid[widen] * u[widen, 1]
    g[widen, 2] = np.maximum(need[widen], w[widen])
    return g


def check_grasps(grasps: np.ndarray, instance_map: np.ndarray, target_ids, *, jaw_px: float = 3.0,
                 strict: bool = True) -> np.ndarray:
    """Which image grasps are honest for their target instance: ``[G] bool``.

    Args:
      grasps: ``[G, 5]`` (x, y, w, h, theta) pixels.
      instance_map: ``[H, W]`` int instance ids (0 background / table).
      target_ids: ``[G]`` (or one int) instance id each grasp is meant for.
      jaw_px: thickness of the jaw regions checked outward from each jaw edge.
      strict: jaw regions must also be off every other object; without it they must
        only be off the target.

    A grasp passes when (a) its centre pixel ``(floor(x), floor(y))`` is in the image
    and on the target's visible mask, (b) both jaw regions -- the jaw edges at +-w/2
    along theta, ``jaw_px`` outward, full jaw length -- lie in the image and off the
    target's mask (and off all objects if ``strict``), and (c) no other object's pixel
    lies inside the rectangle (nothing between the jaws or on top of the target there).
    """
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    n = len(g)
    tid = np.broadcast_to(np.asarray(target_ids), (n,)).astype(np.int64)
    inst = np.asarray(instance_map)
    x, y, w, h, th = g.T
    ux, uy = np.cos(th), np.sin(th)
    vx, vy = -uy, ux
    xs, ys = [x[:, None]], [y[:, None]]                           # the centre, then both jaws
    a = np.linspace(0.0, jaw_px, 3)                               # outward from the jaw edge
    b = np.linspace(-1.0, 1.0, 13)                                # along the jaw
    for side in (-1.0, 1.0):
        off = (w / 2)[:, None, None] + a[None, :, None]           # [G, A, 1]
        along = (h / 2)[:, None, None] * b[None, None, :]         # [G, 1, B]
        xs.append((x[:, None, None] + side * off * ux[:, None, None] + along * vx[:, None, None]).reshape(n, -1))
        ys.append((y[:, None, None] + side * off * uy[:, None, None] + along * vy[:, None, None]).reshape(n, -1))
    ai = np.linspace(-1.0, 1.0, 19)                               # inside the rectangle
    bi = np.linspace(-1.0, 1.0, 7)
    xs.append((x[:, None, None] + (w / 2)[:, None, None] * ai[None, :, None] * ux[:, None, None]
               + (h / 2)[:, None, None] * bi[None, None, :] * vx[:, None, None]).reshape(n, -1))
    ys.append((y[:, None, None] + (w / 2)[:, None, None] * ai[None, :, None] * uy[:, None, None]
               + (h / 2)[:, None, None] * bi[None, None, :] * vy[:, None, None]).reshape(n, -1))
    # One image lookup for every sample of every grasp; -1 = outside the image.
    vals = _pixels(inst, np.concatenate(xs, 1), np.concatenate(ys, 1))
    n_jaw = len(a) * len(b)
    centre, jaws, inner = vals[:, 0], vals[:, 1:1 + 2 * n_jaw], vals[:, 1 + 2 * n_jaw:]
    t = tid[:, None]
    bad = (jaws < 0) | (jaws == t)
    if strict:
        bad |= jaws > 0
    return (centre == tid) & ~bad.any(1) & ~((inner > 0) & (inner != t)).any(1)


def _pixels(image: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """``image`` at pixels ``(floor(px), floor(py))`` as int64, -1 outside the image."""
    h_img, w_img = image.shape
    col, row = np.floor(px).astype(np.int64), np.floor(py).astype(np.int64)
    inside = (col >= 0) & (col < w_img) & (row >= 0) & (row < h_img)
    vals = np.take(image.reshape(-1), np.where(inside, row * w_img + col, 0)).astype(np.int64)
    vals[~inside] = -1
    return vals


def subsample(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices of at most ``k`` of ``n`` items."""
    if n <= k:
        return np.arange(n)
    return np.sort(rng.choice(n, k, replace=False))


def part_code(instance_id: int | np.ndarray, part_index: int | np.ndarray) -> int | np.ndarray:
    """The ``parts/`` image value of a part: ``instance_id * 32 + part index + 1`` (0 = none)."""
    return instance_id * 32 + part_index + 1


def geom_luts(model, spec: SceneSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-geom tables ``[ngeom + 1]`` (index = geom + 1, 0 = nothing): instance id, class id,
    part code (:func:`part_code`) and affordance bits."""
    n = model.ngeom + 1
    inst = np.zeros(n, np.uint8)
    cls = np.zeros(n, np.uint8)
    part = np.zeros(n, np.uint16)
    aff = np.zeros(n, np.uint16)
    by_id = {o.instance_id: o for o in spec.objects}
    for g in range(model.ngeom):
        name = model.geom(g).name
        if not name.startswith("obj"):
            continue
        head, pname, _ = name.split("/")
        o = by_id[int(head[3:])]
        pi = [p["name"] for p in o.parts].index(pname)
        inst[g + 1] = o.instance_id
        cls[g + 1] = o.class_id
        part[g + 1] = part_code(o.instance_id, pi)
        bits = 0
        for a in o.parts[pi]["affordances"]:
            bits |= 1 << (affordance_id(a) - 1)
        aff[g + 1] = bits
    return inst, cls, part, aff
