"""Geometry of MuJoCo's three MJX-friendly primitives: box, capsule, sphere.

Everything here is numpy and vectorised over points and geoms, so grasp labelling
(:mod:`sim.labels`) and scene placement (:mod:`sim.scene`) can query whole objects at
once. Conventions follow MuJoCo:

* quaternions are ``(w, x, y, z)``;
* ``size`` is MuJoCo's: box half-extents ``(hx, hy, hz)``, capsule ``(radius,
  half-length)`` with its axis along the geom's local z, sphere ``(radius,)``;
* a :class:`GeomArray` holds G geoms in the world frame with sizes padded to 3.
"""
from __future__ import annotations

import dataclasses

import numpy as np

GEOM_TYPES: tuple[str, ...] = ("box", "capsule", "sphere")
BOX, CAPSULE, SPHERE = 0, 1, 2


# --------------------------------------------------------------------------- rotations
def quat_to_mat(q) -> np.ndarray:
    """``[..., 4]`` unit quaternions (w, x, y, z) -> ``[..., 3, 3]`` rotation matrices."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def mat_to_quat(m) -> np.ndarray:
    """``[3, 3]`` rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    m = np.asarray(m, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2 * np.sqrt(tr + 1)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions (rotate by b, then a)."""
    aw, ax, ay, az = np.asarray(a, np.float64)
    bw, bx, by, bz = np.asarray(b, np.float64)
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def axis_angle_quat(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def quat_from_z(direction) -> np.ndarray:
    """Quaternion turning the local z axis onto ``direction`` (for capsule axes)."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c > 1 - 1e-12:
        return np.array([1.0, 0, 0, 0])
    if c < -1 + 1e-12:
        return np.array([0.0, 1, 0, 0])
    axis = np.cross(z, d)
    return axis_angle_quat(axis, float(np.arccos(np.clip(c, -1, 1))))


# --------------------------------------------------------------------------- geoms
@dataclasses.dataclass
class GeomArray:
    """G primitive geoms in one frame.

    Attributes:
      types: ``[G] int`` 0 box, 1 capsule, 2 sphere.
      size: ``[G, 3] float64`` MuJoCo sizes, zero padded.
      pos: ``[G, 3]`` centres.
      rot: ``[G, 3, 3]`` rotation matrices (columns = geom axes).
    """

    types: np.ndarray
    size: np.ndarray
    pos: np.ndarray
    rot: np.ndarray

    def __len__(self) -> int:
        return int(self.types.shape[0])

    def subset(self, idx) -> "GeomArray":
        return GeomArray(self.types[idx], self.size[idx], self.pos[idx], self.rot[idx])

    def transformed(self, pos, quat) -> "GeomArray":
        """These geoms (given in a body frame) moved by the body pose ``pos``, ``quat``."""
        r = quat_to_mat(quat)
        return GeomArray(self.types.copy(), self.size.copy(),
                         self.pos @ r.T + np.asarray(pos, np.float64), r @ self.rot)


def geom_array(types, sizes, pos, quats) -> GeomArray:
    """Build a :class:`GeomArray` from per-geom type names or codes, sizes, pos, quats."""
    codes = np.array([GEOM_TYPES.index(t) if isinstance(t, str) else int(t) for t in types], np.int64)
    size = np.zeros((len(codes), 3))
    for i, s in enumerate(sizes):
        s = np.atleast_1d(np.asarray(s, np.float64))
        size[i, :len(s)] = s
    pos = np.asarray(pos, np.float64).reshape(-1, 3)
    rot = quat_to_mat(np.asarray(quats, np.float64).reshape(-1, 4)) if len(codes) else np.zeros((0, 3, 3))
    return GeomArray(codes, size, pos, rot)


def geom_corners(ga: GeomArray) -> np.ndarray:
    """``[G, 8, 3]`` corners of each geom's oriented bounding box (tight for boxes)."""
    half = np.zeros((len(ga), 3))
    b, c, s = ga.types == BOX, ga.types == CAPSULE, ga.types == SPHERE
    half[b] = ga.size[b]
    half[c] = np.stack([ga.size[c, 0], ga.size[c, 0], ga.size[c, 0] + ga.size[c, 1]], -1)
    half[s] = ga.size[s, :1]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    local = signs[None] * half[:, None, :]
    return np.einsum("gij,gkj->gki", ga.rot, local) + ga.pos[:, None, :]


def geom_extents(ga: GeomArray) -> np.ndarray:
    """``[G, 3]`` half-extents of each geom's world axis-aligned box (exact for every type)."""
    ext = np.empty((len(ga), 3))
    b, c, s = ga.types == BOX, ga.types == CAPSULE, ga.types == SPHERE
    ext[b] = np.einsum("gij,gj->gi", np.abs(ga.rot[b]), ga.size[b])
    ext[c] = np.abs(ga.rot[c][:, :, 2]) * ga.size[c, 1:2] + ga.size[c, 0:1]
    ext[s] = ga.size[s, 0:1]
    return ext


def aabb(ga: GeomArray) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned bounds ``(lo [3], hi [3])`` of all geoms (exact for every type)."""
    if len(ga) == 0:
        return np.full(3, np.inf), np.full(3, -np.inf)
    ext = geom_extents(ga)
    return (ga.pos - ext).min(0), (ga.pos + ext).max(0)


# --------------------------------------------------------------------------- queries
def column_extent(ga: GeomArray, xy: np.ndarray,
                  radius: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where vertical lines through ``xy [P, 2]`` cross each geom: ``(zlo, zhi) [P, G]``.

    NaN where a line misses a geom. Exact for all three types (a convex shape meets a
    line in one interval; a capsule is the union of two spheres and a finite cylinder).
    ``radius`` is :func:`bounding_radius` of ``ga`` (pass it when calling often).
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    p_n, g_n = xy.shape[0], len(ga)
    zlo = np.full((p_n, g_n), np.nan)
    zhi = np.full((p_n, g_n), np.nan)
    if radius is None:
        radius = bounding_radius(ga)
    # Only lines within a geom's bounding circle can hit it ([P, G], all geoms at once:
    # the same sums of squares as one geom at a time).
    near = np.sum((xy[:, None, :] - ga.pos[None, :, :2]) ** 2, -1) <= radius ** 2
    n_near = near.sum(0)
    boxes = np.nonzero((ga.types == BOX) & (n_near > 0))[0]
    if len(boxes):
        lo, hi = _box_columns(xy, ga.pos[boxes], ga.rot[boxes], ga.size[boxes])      # [B, P]
        m = near[:, boxes]
        zlo[:, boxes] = np.where(m, lo.T, np.nan)
        zhi[:, boxes] = np.where(m, hi.T, np.nan)
    for g in range(g_n):
        t = ga.types[g]
        # A box met by one line only: a one-row matrix product takes another BLAS path
        # (gemv, not gemm) whose last bits differ; redo it alone, as it always was.
        if n_near[g] == 0 or (t == BOX and n_near[g] > 1):
            continue
        idx = np.nonzero(near[:, g])[0]
        zlo[idx, g], zhi[idx, g] = _geom_column(t, xy[idx], ga.pos[g], ga.rot[g], ga.size[g])
    return zlo, zhi


def _geom_column(t: int, pts: np.ndarray, c: np.ndarray, r: np.ndarray, size: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi) [N]``: where vertical lines through ``pts [N, 2]`` enter and leave one
    geom of type ``t`` (centre ``c``, rotation ``r [3, 3]``, MuJoCo ``size``); NaN if missed."""
    if t == SPHERE:
        return _sphere_column(pts, c, size[0])
    if t == BOX:
        return _box_column(pts, c, r, size)
    return _capsule_column(pts, c, r[:, 2], size[0], size[1])


def bounding_radius(ga: GeomArray) -> np.ndarray:
    """``[G]`` radius of a sphere around each geom centre that holds the geom."""
    r = np.empty(len(ga))
    b, c, s = ga.types == BOX, ga.types == CAPSULE, ga.types == SPHERE
    r[b] = np.linalg.norm(ga.size[b], axis=-1)
    r[c] = ga.size[c, 0] + ga.size[c, 1]
    r[s] = ga.size[s, 0]
    return r * (1 + 1e-9) + 1e-12


def _sphere_column(xy, c, radius):
    d2 = np.sum((xy - c[:2]) ** 2, axis=-1)
    h = np.sqrt(np.maximum(radius ** 2 - d2, 0))
    hit = d2 <= radius ** 2
    return np.where(hit, c[2] - h, np.nan), np.where(hit, c[2] + h, np.nan)


def _box_column(xy, c, r, half):
    # Slab test of the ray (x, y, 0) + t * e_z in the box frame.
    o = (np.concatenate([xy, np.zeros((len(xy), 1))], -1) - c) @ r       # [P, 3] in box frame
    e = r[2]                                                             # e_z in box frame
    tmin = np.full(len(xy), -np.inf)
    tmax = np.full(len(xy), np.inf)
    ok = np.ones(len(xy), bool)
    for i in range(3):
        if abs(e[i]) < 1e-12:
            ok &= np.abs(o[:, i]) <= half[i]
        else:
            t1, t2 = (-half[i] - o[:, i]) / e[i], (half[i] - o[:, i]) / e[i]
            tmin = np.maximum(tmin, np.minimum(t1, t2))
            tmax = np.minimum(tmax, np.maximum(t1, t2))
    hit = ok & (tmin <= tmax)
    return np.where(hit, tmin, np.nan), np.where(hit, tmax, np.nan)


def _box_columns(xy, c, r, half):
    """:func:`_box_column` of B boxes (``c [B, 3]``, ``r [B, 3, 3]``, ``half [B, 3]``) for
    every point: ``(lo, hi) [B, P]``, bit for bit the same wherever ``P >= 2``.

    One stacked matrix product runs one BLAS gemm per box, as the single-box version
    does, and the slab test is the same elementwise arithmetic, only for all boxes at once.
    """
    b_n, p_n = len(c), len(xy)
    w = np.empty((b_n, p_n, 3))
    w[:, :, 0] = xy[None, :, 0] - c[:, 0:1]
    w[:, :, 1] = xy[None, :, 1] - c[:, 1:2]
    w[:, :, 2] = 0.0 - c[:, 2:3]
    o = w @ r                                                            # [B, P, 3] box frames
    e = r[:, 2, :]                                                       # [B, 3] e_z in box frames
    tmin = np.full((b_n, p_n), -np.inf)
    tmax = np.full((b_n, p_n), np.inf)
    ok = np.ones((b_n, p_n), bool)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for i in range(3):
            flat = (np.abs(e[:, i]) < 1e-12)[:, None]                    # ray parallel to the slab
            oi, hi_, ei = o[:, :, i], half[:, i:i + 1], e[:, i:i + 1]
            ok &= ~flat | (np.abs(oi) <= hi_)
            t1, t2 = (-hi_ - oi) / ei, (hi_ - oi) / ei
            tmin = np.where(flat, tmin, np.maximum(tmin, np.minimum(t1, t2)))
            tmax = np.where(flat, tmax, np.minimum(tmax, np.maximum(t1, t2)))
    hit = ok & (tmin <= tmax)
    return np.where(hit, tmin, np.nan), np.where(hit, tmax, np.nan)


def _capsule_column(xy, c, axis, radius, half_len):
    a0 = c - axis * half_len
    lo0, hi0 = _sphere_column(xy, a0, radius)
    lo1, hi1 = _sphere_column(xy, c + axis * half_len, radius)
    w = np.concatenate([xy, np.zeros((len(xy), 1))], -1) - a0          # [P, 3]
    d = np.array([0.0, 0.0, 1.0])
    d_perp = d - axis[2] * axis
    w_perp = w - (w @ axis)[:, None] * axis
    qa = float(d_perp @ d_perp)
    qb = 2 * (w_perp @ d_perp)
    qc = np.sum(w_perp ** 2, -1) - radius ** 2
    wa = w @ axis
    if qa < 1e-12:                     # vertical capsule: inside the infinite cylinder or not
        hit = qc <= 0
        t1 = np.where(hit, -np.inf, np.nan)
        t2 = np.where(hit, np.inf, np.nan)
    else:
        disc = qb ** 2 - 4 * qa * qc
        hit = disc >= 0
        sq = np.sqrt(np.maximum(disc, 0))
        t1 = np.where(hit, (-qb - sq) / (2 * qa), np.nan)
        t2 = np.where(hit, (-qb + sq) / (2 * qa), np.nan)
    # Clip to the finite body: 0 <= (w + t d) . axis <= 2 L.
    if abs(axis[2]) < 1e-12:
        inside = (wa >= 0) & (wa <= 2 * half_len)
        t1 = np.where(inside, t1, np.nan)
        t2 = np.where(inside, t2, np.nan)
    else:
        s1, s2 = (0 - wa) / axis[2], (2 * half_len - wa) / axis[2]
        t1 = np.maximum(t1, np.minimum(s1, s2))
        t2 = np.minimum(t2, np.maximum(s1, s2))
        bad = ~(t1 <= t2)
        t1, t2 = np.where(bad, np.nan, t1), np.where(bad, np.nan, t2)
    lo = np.fmin(np.fmin(lo0, lo1), t1)
    hi = np.fmax(np.fmax(hi0, hi1), t2)
    return lo, hi


def signed_distance(ga: GeomArray, q: np.ndarray) -> np.ndarray:
    """``[P, 3]`` points -> ``[P, G]`` signed distances to each geom (negative inside)."""
    return signed_distance_by_geom(ga, q).T


def signed_distance_by_geom(ga: GeomArray, q: np.ndarray) -> np.ndarray:
    """:func:`signed_distance` laid out ``[G, P]`` (each geom's row contiguous).

    The arithmetic of the per-geom formulas, to the last bit, on all geoms at once:
    coordinates are kept as separate ``[G, P]`` planes (fast elementwise passes), the
    3-vector norms are summed in :func:`dot3`'s order, and the points near each geom are
    turned into its frame by one matrix product per geom, as before.
    """
    q = np.asarray(q, np.float64).reshape(-1, 3)
    g_n = len(ga)
    radius = bounding_radius(ga)[:, None]
    # Far from the bounding sphere the distance to it is a (positive) lower bound,
    # which is all a minimum over geoms needs there.
    d = [q[None, :, i] - ga.pos[:, i:i + 1] for i in range(3)]                 # 3 x [G, P]
    dist = np.sqrt(dot3(d, d))
    out = dist - radius
    near = dist <= radius
    gi, pi = np.nonzero(near)                                                   # geom-major
    if len(gi) == 0:
        return out
    starts = np.searchsorted(gi, np.arange(g_n + 1))
    diff = np.stack([di[gi, pi] for di in d], -1)                              # [N, 3] near points
    local = np.empty_like(diff)
    for g in range(g_n):
        s0, s1 = starts[g], starts[g + 1]
        if s1 - s0 == 1:    # a one-row product is a gemv (other last bits): fresh row, as before
            local[s0:s1] = diff[s0:s1].copy() @ ga.rot[g]
        elif s1 > s0:
            local[s0:s1] = diff[s0:s1] @ ga.rot[g]
    size = ga.size[gi]
    lx, ly, lz = local[:, 0], local[:, 1], local[:, 2]
    types = ga.types[gi]
    val = np.empty(len(gi))
    sel = types == SPHERE
    val[sel] = dist[gi[sel], pi[sel]] - size[sel, 0]
    sel = types == BOX
    if sel.any():
        e = [np.abs(li[sel]) - size[sel, i] for i, li in enumerate((lx, ly, lz))]
        ep = [np.maximum(ei, 0) for ei in e]
        val[sel] = np.sqrt(dot3(ep, ep)) + np.minimum(np.maximum(np.maximum(e[0], e[1]), e[2]), 0)
    sel = types == CAPSULE
    if sel.any():
        cz = lz[sel]
        cz = cz - np.clip(cz, -size[sel, 1], size[sel, 1])
        c3 = [lx[sel], ly[sel], cz]
        val[sel] = np.sqrt(dot3(c3, c3)) - size[sel, 0]
    out[gi, pi] = val
    return out


def dot3(a, b) -> np.ndarray:
    """``a . b`` of 3-vectors given as coordinate planes ``(x, y, z)``, summed as
    ``np.einsum("pi,pi->p")`` sums three terms: ``(x*x' + z*z') + y*y'`` (its SIMD
    pairs), so values match einsum on ``[P, 3]`` rows bit for bit
    (tests/test_label_speed.py checks it)."""
    return (a[0] * b[0] + a[2] * b[2]) + a[1] * b[1]


def surface_normal(ga: GeomArray, q: np.ndarray) -> np.ndarray:
    """Outward unit normals ``[P, 3]`` of the union of geoms at (near-)surface points ``q``.

    Each point takes the analytic normal of the geom whose signed distance is smallest.
    """
    q = np.asarray(q, np.float64).reshape(-1, 3)
    nearest = np.argmin(signed_distance(ga, q), axis=1)
    out = np.zeros_like(q)
    for g in np.unique(nearest):
        idx = np.nonzero(nearest == g)[0]
        t, size, c, r = ga.types[g], ga.size[g], ga.pos[g], ga.rot[g]
        local = (q[idx] - c) @ r
        if t == SPHERE:
            n_local = local
        elif t == CAPSULE:
            z = np.clip(local[:, 2], -size[1], size[1])
            n_local = local - np.stack([0 * z, 0 * z, z], -1)
        else:
            d = np.abs(local) - size
            outside = np.maximum(d, 0) * np.sign(local)
            face = np.zeros_like(local)
            k = np.argmax(d, axis=1)
            face[np.arange(len(idx)), k] = np.sign(local[np.arange(len(idx)), k])
            n_local = np.where((d > 0).any(1, keepdims=True), outside, face)
        out[idx] = n_local @ r.T
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


@dataclasses.dataclass
class HeightMap:
    """Top-down raster of geoms: cell (i, j) covers x in origin_x + [j, j+1) * cell, y likewise.

    ``top``/``bottom`` ``[ny, nx]`` are the highest/lowest surface z over each cell
    centre (-inf/+inf where free), ``geom`` the index of the geom giving ``top`` (-1 free).
    """

    origin: np.ndarray
    cell: float
    top: np.ndarray
    bottom: np.ndarray
    geom: np.ndarray

    @property
    def occupied(self) -> np.ndarray:
        return self.geom >= 0

    def lookup(self, xy: np.ndarray):
        """``(occupied, top, bottom, geom)`` at points ``xy [..., 2]`` (outside = free)."""
        xy = np.asarray(xy, np.float64)
        j = np.floor((xy[..., 0] - self.origin[0]) / self.cell).astype(np.int64)
        i = np.floor((xy[..., 1] - self.origin[1]) / self.cell).astype(np.int64)
        ny, nx = self.geom.shape
        inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        # One flat index into each raster: cheaper than indexing with (i, j) pairs.
        flat = np.clip(i, 0, ny - 1) * nx + np.clip(j, 0, nx - 1)
        geom = np.where(inside, self.geom.ravel().take(flat), -1)
        occ = geom >= 0
        return (occ, np.where(occ, self.top.ravel().take(flat), -np.inf),
                np.where(occ, self.bottom.ravel().take(flat), np.inf), geom)


def height_map(ga: GeomArray, cell: float = 0.001, pad: float = 0.0) -> HeightMap:
    """Rasterise geoms top-down; each geom is evaluated only over its own bounding box."""
    lo, hi = aabb(ga)
    origin = lo[:2] - pad - cell
    nx, ny = (np.ceil((hi[:2] - lo[:2] + 2 * pad + 2 * cell) / cell).astype(int) + 1)
    top = np.full((ny, nx), -np.inf)
    bottom = np.full((ny, nx), np.inf)
    geom = np.full((ny, nx), -1, np.int64)
    ext = geom_extents(ga)
    radius = bounding_radius(ga)
    # Cell bounds of every geom's bounding box, for all geoms at once.
    ji0 = np.maximum(np.floor((ga.pos[:, :2] - ext[:, :2] - origin) / cell).astype(int), 0)
    ji1 = np.minimum(np.ceil((ga.pos[:, :2] + ext[:, :2] - origin) / cell).astype(int), (nx, ny))
    for g in range(len(ga)):
        (j0, i0), (j1, i1) = ji0[g].tolist(), ji1[g].tolist()
        if j1 <= j0 or i1 <= i0:
            continue
        t_g, size, c, r = ga.types[g], ga.size[g], ga.pos[g], ga.rot[g]
        grid = np.empty((i1 - i0, j1 - j0, 2))
        grid[:, :, 0] = origin[0] + (np.arange(j0, j1) + 0.5) * cell
        grid[:, :, 1] = (origin[1] + (np.arange(i0, i1) + 0.5) * cell)[:, None]
        pts = grid.reshape(-1, 2)
        if t_g == CAPSULE:
            # A vertical line meets a capsule iff it is within the radius of the axis
            # segment's shadow: a cheap 2D test that skips most of a slanted bounding box.
            cand = np.nonzero(_segment_distance2(pts, c, r[:, 2], size[1]) <= size[0] ** 2)[0]
            pts_c = pts[cand]
        else:
            cand, pts_c = None, pts
        # column_extent of this one geom, inlined: its bounding-circle test, then the
        # exact column of the lines inside it.
        near = np.nonzero(np.sum((pts_c - c[:2]) ** 2, -1) <= radius[g] ** 2)[0]
        zlo = np.full(len(pts), np.nan)
        zhi = np.full(len(pts), np.nan)
        if len(near):
            lo_c, hi_c = _geom_column(t_g, pts_c[near], c, r, size)
            at = near if cand is None else cand[near]
            zlo[at], zhi[at] = lo_c, hi_c
        zlo, zhi = zlo.reshape(grid.shape[:2]), zhi.reshape(grid.shape[:2])
        hit = np.isfinite(zhi)
        t = top[i0:i1, j0:j1]
        better = hit & (zhi > t)
        t[better] = zhi[better]
        geom[i0:i1, j0:j1][better] = g
        b = bottom[i0:i1, j0:j1]
        b[hit] = np.minimum(b[hit], zlo[hit])
    return HeightMap(origin, cell, top, bottom, geom)


def _segment_distance2(xy, centre, axis, half_len):
    """Squared 2D distance of points to the vertical shadow of a 3D segment."""
    a = centre[:2] - axis[:2] * half_len
    d = axis[:2] * 2 * half_len
    dd = float(d @ d)
    w = xy - a
    t = np.clip((w @ d) / dd, 0, 1) if dd > 1e-18 else np.zeros(len(xy))
    return np.sum((w - t[:, None] * d) ** 2, -1)
