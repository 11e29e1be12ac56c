"""The vectorised geometry behind grasp labelling equals the per-geom formulas it
replaced, bit for bit (the dataset's label files must not change with the speed-up).

Each oracle below is the old per-geom loop, written out plainly.
"""
from __future__ import annotations

import numpy as np
import pytest

from sim.objects.primitives import (BOX, CAPSULE, SPHERE, GeomArray, _box_column, _capsule_column,
                                    _sphere_column, bounding_radius, column_extent, dot3, geom_array,
                                    height_map, signed_distance, signed_distance_by_geom)


def _random_geoms(rng: np.random.Generator, g_n: int) -> GeomArray:
    """Boxes, capsules and spheres of 2-40 mm; some upright or lying exactly flat (the
    rays parallel to a box slab, vertical and horizontal capsules)."""
    types = rng.integers(0, 3, g_n)
    sizes = [rng.uniform(0.002, 0.04, 3) for _ in range(g_n)]
    pos = rng.uniform(-0.05, 0.05, (g_n, 3))
    quats = rng.normal(size=(g_n, 4))
    special = rng.integers(0, 3, g_n)
    quats[special == 0] = [1.0, 0.0, 0.0, 0.0]                                  # upright
    quats[special == 1] = [np.cos(0.6), 0.0, 0.0, np.sin(0.6)]                 # turned about z only
    return geom_array(types, sizes, pos, quats)


def _points(rng: np.random.Generator, ga: GeomArray, n: int, dim: int) -> np.ndarray:
    pts = rng.uniform(-0.09, 0.09, (n, dim))
    # One point just inside each of a few geoms' bounding circle, alone there: the
    # one-row (gemv) path must match too.
    lone = ga.pos[:2, :dim] + 0.5 * bounding_radius(ga)[:2, None] / np.sqrt(dim)
    return np.concatenate([pts, lone])


def _old_signed_distance(ga: GeomArray, q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float64).reshape(-1, 3)
    out = np.empty((q.shape[0], len(ga)))
    radius = bounding_radius(ga)
    for g in range(len(ga)):
        t, size, c, r = ga.types[g], ga.size[g], ga.pos[g], ga.rot[g]
        diff = q - c
        dist = np.sqrt(np.einsum("pi,pi->p", diff, diff))
        out[:, g] = dist - radius[g]
        near = np.nonzero(dist <= radius[g])[0]
        if len(near) == 0:
            continue
        local = diff[near] @ r
        if t == SPHERE:
            out[near, g] = dist[near] - size[0]
        elif t == BOX:
            d = np.abs(local) - size
            dp = np.maximum(d, 0)
            out[near, g] = np.sqrt(np.einsum("pi,pi->p", dp, dp)) + np.minimum(d.max(-1), 0)
        else:
            local[:, 2] -= np.clip(local[:, 2], -size[1], size[1])
            out[near, g] = np.sqrt(np.einsum("pi,pi->p", local, local)) - size[0]
    return out


def _old_column_extent(ga: GeomArray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    zlo = np.full((len(xy), len(ga)), np.nan)
    zhi = np.full((len(xy), len(ga)), np.nan)
    radius = bounding_radius(ga)
    for g in range(len(ga)):
        t, size, c, r = ga.types[g], ga.size[g], ga.pos[g], ga.rot[g]
        near = np.nonzero(np.sum((xy - c[:2]) ** 2, -1) <= radius[g] ** 2)[0]
        if len(near) == 0:
            continue
        pts = xy[near]
        if t == SPHERE:
            lo, hi = _sphere_column(pts, c, size[0])
        elif t == BOX:
            lo, hi = _box_column(pts, c, r, size)
        else:
            lo, hi = _capsule_column(pts, c, r[:, 2], size[0], size[1])
        zlo[near, g], zhi[near, g] = lo, hi
    return zlo, zhi


def _old_height_map_top(ga: GeomArray, cell: float):
    """The old raster: per geom, column_extent of that geom alone over its bounding box."""
    from sim.objects.primitives import _segment_distance2, aabb, geom_extents
    lo, hi = aabb(ga)
    origin = lo[:2] - cell
    nx, ny = (np.ceil((hi[:2] - lo[:2] + 2 * cell) / cell).astype(int) + 1)
    top, bottom = np.full((ny, nx), -np.inf), np.full((ny, nx), np.inf)
    geom = np.full((ny, nx), -1, np.int64)
    ext = geom_extents(ga)
    for g in range(len(ga)):
        glo, ghi = ga.pos[g] - ext[g], ga.pos[g] + ext[g]
        j0, i0 = np.floor((glo[:2] - origin) / cell).astype(int)
        j1, i1 = np.ceil((ghi[:2] - origin) / cell).astype(int)
        j0, i0, j1, i1 = max(j0, 0), max(i0, 0), min(j1, nx), min(i1, ny)
        if j1 <= j0 or i1 <= i0:
            continue
        gx, gy = np.meshgrid(origin[0] + (np.arange(j0, j1) + 0.5) * cell,
                             origin[1] + (np.arange(i0, i1) + 0.5) * cell)
        pts = np.stack([gx.ravel(), gy.ravel()], -1)
        cand = np.arange(len(pts))
        if ga.types[g] == CAPSULE:
            cand = cand[_segment_distance2(pts, ga.pos[g], ga.rot[g][:, 2], ga.size[g, 1]) <= ga.size[g, 0] ** 2]
        zlo, zhi = np.full(len(pts), np.nan), np.full(len(pts), np.nan)
        if len(cand):
            lo_c, hi_c = _old_column_extent(ga.subset([g]), pts[cand])
            zlo[cand], zhi[cand] = lo_c[:, 0], hi_c[:, 0]
        zlo, zhi = zlo.reshape(gx.shape), zhi.reshape(gx.shape)
        hit = np.isfinite(zhi)
        t = top[i0:i1, j0:j1]
        better = hit & (zhi > t)
        t[better] = zhi[better]
        geom[i0:i1, j0:j1][better] = g
        b = bottom[i0:i1, j0:j1]
        b[hit] = np.minimum(b[hit], zlo[hit])
    return origin, top, bottom, geom


def test_dot3_sums_like_einsum():
    rng = np.random.default_rng(0)
    for scale in (1e-4, 0.05, 3.0):
        x = rng.normal(size=(20000, 3)) * scale
        y = rng.normal(size=(20000, 3)) * scale
        want = np.einsum("pi,pi->p", x, y)
        assert np.array_equal(dot3(x.T, y.T), want)
        assert np.array_equal(dot3(x.T, x.T), np.einsum("pi,pi->p", x, x))


@pytest.mark.parametrize("seed", range(6))
def test_signed_distance_equals_the_per_geom_loop(seed):
    rng = np.random.default_rng(seed)
    ga = _random_geoms(rng, int(rng.integers(1, 9)))
    for n in (0, 1, 2, 3000):       # 0: only the lone points; then none at all
        q = _points(rng, ga, n, 3)
        for q in (q, q[:0]) if n == 0 else (q,):
            _check_signed_distance(ga, q)


def _check_signed_distance(ga: GeomArray, q: np.ndarray) -> None:
    want = _old_signed_distance(ga, q)
    got = signed_distance_by_geom(ga, q)
    assert got.shape == want.T.shape
    assert np.ascontiguousarray(want.T).tobytes() == got.tobytes()
    assert np.array_equal(signed_distance(ga, q), want)


@pytest.mark.parametrize("seed", range(6))
def test_column_extent_equals_the_per_geom_loop(seed):
    rng = np.random.default_rng(100 + seed)
    ga = _random_geoms(rng, int(rng.integers(1, 9)))
    for n in (0, 1, 2, 3000):       # 0: only the lone points
        xy = _points(rng, ga, n, 2)
        want = _old_column_extent(ga, xy)
        for got in (column_extent(ga, xy), column_extent(ga, xy, bounding_radius(ga))):
            assert want[0].tobytes() == got[0].tobytes() and want[1].tobytes() == got[1].tobytes()


@pytest.mark.parametrize("seed", range(4))
def test_height_map_and_lookup_equal_the_old_raster(seed):
    rng = np.random.default_rng(200 + seed)
    ga = _random_geoms(rng, int(rng.integers(1, 7)))
    hm = height_map(ga, 0.0015)
    origin, top, bottom, geom = _old_height_map_top(ga, 0.0015)
    for a, b in ((hm.origin, origin), (hm.top, top), (hm.bottom, bottom), (hm.geom, geom)):
        assert a.tobytes() == b.tobytes()
    # lookup: the old (i, j) pair indexing
    xy = rng.uniform(-0.12, 0.12, (7, 11, 2))
    j = np.floor((xy[..., 0] - hm.origin[0]) / hm.cell).astype(np.int64)
    i = np.floor((xy[..., 1] - hm.origin[1]) / hm.cell).astype(np.int64)
    ny, nx = hm.geom.shape
    inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
    i, j = np.clip(i, 0, ny - 1), np.clip(j, 0, nx - 1)
    g_old = np.where(inside, hm.geom[i, j], -1)
    occ = g_old >= 0
    want = (occ, np.where(occ, hm.top[i, j], -np.inf), np.where(occ, hm.bottom[i, j], np.inf), g_old)
    for a, b in zip(hm.lookup(xy), want):
        assert a.shape == b.shape and a.tobytes() == b.tobytes()
