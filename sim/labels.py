"""Antipodal parallel-jaw grasp labels from object geometry, and the honesty check.

Labels are made in 3D first, once per scene, then projected into every view:

1. Seeds from each geom of each part: across a capsule's axis at points along it,
   across each horizontal axis of a box at points along the other, through a sphere's
   centre at twelve angles, some 0.3 radius (a lone ball: at most 7.5 mm) to either side.
2. For a seed (point c, closing direction n, jaw length h) the object's top-down
   footprint along n is sampled on lines across the jaw: the connected interval that
   holds c is what the jaws close on. It must fit the gripper (width + 2 margin <= max
   opening) and have room for the jaws on both sides (free of the object for margin +
   jaw thickness).
3. At the pad height the two plates must hold the object: their first contacts (the
   extreme points along the closing axis) must lie nearly across from each other,
   within the friction cone (see :func:`_antipodal`), and thin round rods are not
   pinched far apart (:func:`_rod_pinch_ok`: scissor loops closed on diagonally), and a
   ball's single touch point lies well inside the trial pad (:func:`_ball_on_pad`).
4. The rectangle (opening = width + 2 margin, jaw = h) is projected into the image at
   the object's top height; where an oblique view shows the object's sides under a jaw,
   :func:`~sim.label_images.fit_to_mask` widens it to the visible run of the label's
   part plus the margin. Corners are rounded as they are written.
5. :func:`~sim.label_images.check_grasps` keeps a label only if its centre pixel is on
   the object's visible mask, both jaw regions are off the object (and, strictly, off
   every object), and no other object shows between the jaws.

Steps 1-3 are here; steps 4 and 5 live in :mod:`sim.label_images`.

Every label carries the object's instance id, the part under its centre and that
part's affordances; the 3D grasp (centre, closing axis, opening, heights) goes into the
per-label metadata so simulated trials can execute exactly this grasp.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from sim.gripper import GripperConfig
from sim.objects.primitives import (BOX, CAPSULE, SPHERE, GeomArray, bounding_radius, column_extent,
                                    height_map, signed_distance_by_geom)


@dataclasses.dataclass(frozen=True)
class GripperParams:
    """Parallel-jaw gripper used for labelling (metres, radians)."""

    max_opening: float = 0.085
    margin: float = 0.008          # free space between object and each jaw when open
    # Where the trial's pads come down (sim.trials.TrialConfig.open_margin beyond the
    # rectangle, sim.gripper.GripperConfig pad_thickness x pad_jaw) must be free too.
    open_margin: float = 0.008     # == TrialConfig.open_margin (tests/test_sim_labels.py)
    jaw_thickness: float = GripperConfig.pad_thickness
    pad_jaw: float = GripperConfig.pad_jaw
    finger_depth: float = 0.03     # how far below the object top the pads may go
    jaw_range: tuple[float, float] = (0.015, 0.028)
    min_height: float = 0.004      # object top above the table needed to pinch it
    table_clearance: float = 0.003
    friction_cone: float = np.radians(30.0)
    spacing: float = 0.010         # seeds along a long axis
    angle_offsets: tuple[float, ...] = (0.0, 0.1, -0.1)
    pad_compliance: float = 0.0015  # contacts this close to a plate's first touch also touch
    max_candidates: int = 48        # per object, before the exact contact check
    step: float = 0.0015           # top-down raster cell and sampling step
    min_thickness: float = 0.004   # vertical extent under each pad: thin plates squeezed
                                   # edge-on (3 mm blades) slip out of the pads
    max_chord_offset: float = 0.015  # closing line to a round container's axis: further off,
                                     # the pads meet the walls at a slant and squeeze it out
    thin_rod_radius: float = 0.0045  # rounded parts this thin (scissor loops, shafts) ...
    max_rod_span: float = 0.040      # ... are pinched between both plates only this far apart
                                     # (see :func:`_rod_pinch_ok`)
    pad_edge_margin: float = 0.002   # a ball's single touch point stays this far inside the
                                     # trial pad's side edges (see :func:`_ball_on_pad`)
    max_round_offset: float = 0.0075  # a lone ball's seeds lie 0.3 radius off its centre, at most this


@dataclasses.dataclass
class Grasps3D:
    """G top-down grasps of one object in the world frame.

    centre ``[G, 3]`` (x, y at the middle of the jaws, z = object top), axis ``[G, 3]``
    unit closing direction (horizontal), opening/jaw/width ``[G]`` m, top_z, bottom_z,
    grasp_z ``[G]`` (pad height suggested for execution), part ``[G]`` part index.
    """

    instance_id: int
    centre: np.ndarray
    axis: np.ndarray
    opening: np.ndarray
    jaw: np.ndarray
    width: np.ndarray
    top_z: np.ndarray
    bottom_z: np.ndarray
    grasp_z: np.ndarray
    part: np.ndarray

    def __len__(self) -> int:
        return int(self.centre.shape[0])

    def take(self, idx) -> "Grasps3D":
        return Grasps3D(self.instance_id, *(getattr(self, f.name)[idx] for f in dataclasses.fields(self)[1:]))


# --------------------------------------------------------------------------- 3D grasps
def _seeds(ga: GeomArray, p: GripperParams) -> tuple[np.ndarray, np.ndarray]:
    """Seed points [S, 2] and closing directions [S, 2] from every geom.

    Along long axes the seeds cycle through ``p.angle_offsets`` (one angle per point),
    round shapes get twelve directions at three offsets across the centre.
    """
    pts, dirs = [], []
    offs = tuple(p.angle_offsets)

    def add_line(c, along, n, half_len, middle=False):
        n = np.asarray(n, np.float64) / math.hypot(n[0], n[1])
        k = max(1, int(round(2 * 0.9 * half_len / p.spacing)) + 1)
        s, co, si = _line_pattern(k, offs)
        pts.append(np.asarray(c, np.float64)[None, :] + (s * half_len)[:, None] * along[None, :])
        dirs.append(np.stack([co * n[0] - si * n[1], si * n[0] + co * n[1]], -1))
        if middle:      # every angle offset at the middle, square to the geom: a ring
            _, co, si = _line_pattern(len(offs), offs)     # wall's radial pinches
            pts.append(np.repeat(np.asarray(c, np.float64)[None, :], len(offs), 0))
            dirs.append(np.stack([co * n[0] - si * n[1], si * n[0] + co * n[1]], -1))

    def add_round(c, radius, limit=np.inf):
        d, across, off = _ROUND_DIRS
        pts.append(c[None, :] + np.clip(off * radius, -limit, limit)[:, None] * across)
        dirs.append(d)

    # A lone ball's mass centre lies on the line through both touch points, wherever the
    # pads meet it, so only the pad's edge bounds its seeds (0.3 r of a big fruit is near
    # it). A ball with a second geom (a pear's neck) swings about that line, and seeds
    # off to the far side of the neck dropped it: those stay at 0.3 r for the ball rule.
    lone_ball = len(ga.types) == 1 and ga.types[0] == SPHERE
    up_axis = np.argmax(np.abs(ga.rot[:, 2, :]), -1).tolist()     # each box's most vertical axis
    for t, size, c, r, iz in zip(ga.types, ga.size, ga.pos, ga.rot, up_axis):
        if t == SPHERE:
            add_round(c[:2], size[0], p.max_round_offset if lone_ball else np.inf)
        elif t == CAPSULE:
            a_xy = r[:2, 2]
            na = math.hypot(a_xy[0], a_xy[1])
            if na * size[1] < 0.5 * size[0]:     # standing capsule
                add_round(c[:2], size[0])
                continue
            d = a_xy / na
            add_line(c[:2], d, (-d[1], d[0]), na * size[1])
        elif t == BOX:
            horiz = [i for i in range(3) if i != iz]
            for close, along in (horiz, horiz[::-1]):
                if 2 * size[close] + 2 * p.margin > p.max_opening:
                    continue
                a_xy = r[:2, along]
                na = math.hypot(a_xy[0], a_xy[1])
                if na < 1e-6:
                    continue
                add_line(c[:2], a_xy / na, r[:2, close], na * size[along], middle=True)
    if not pts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(pts), np.concatenate(dirs)


@functools.lru_cache(maxsize=256)
def _line_pattern(k: int, offs: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``k`` seed positions along a line (fractions of its half length, -0.9..0.9) and
    the cosine/sine of the angle offset each takes, cycling through ``offs``.

    The same for every line of ``k`` seeds, so made once (read-only: shared).
    """
    s = np.linspace(-0.9, 0.9, k) if k > 1 else np.zeros(1)
    turn = [(np.cos(off), np.sin(off)) for off in offs]      # scalar calls, as per seed before
    co, si = (np.array(v) for v in zip(*(turn[j % len(offs)] for j in range(k))))
    for a in (s, co, si):
        a.flags.writeable = False
    return s, co, si


def _round_dirs():
    """Twelve closing directions [12, 2], their perpendiculars and the seed offsets
    (fractions of the radius) of a round shape."""
    d = np.array([[np.cos(a), np.sin(a)] for a in np.arange(12) * np.pi / 12])
    off = np.array([(0.0, 0.3, -0.3)[j % 3] for j in range(12)])
    return d, np.stack([-d[:, 1], d[:, 0]], -1), off


_ROUND_DIRS = _round_dirs()


def object_grasps(ga: GeomArray, geom_part: np.ndarray, instance_id: int, rng: np.random.Generator,
                  p: GripperParams = GripperParams(), table_z: float = 0.0) -> Grasps3D:
    """Antipodal top-down grasps of one object (its geoms ``ga`` in the world frame).

    The object is rasterised top-down once (``p.step`` cells); every seed samples its
    centre line and both jaw-edge lines from that raster, finds the footprint interval
    holding the seed, checks width and jaw clearance, and finally the contact normals
    are checked exactly (signed distances) at the pad height.
    """
    empty = Grasps3D(instance_id, *(np.zeros((0, 3)),) * 2, *(np.zeros(0),) * 6, np.zeros(0, np.int64))
    seeds, dirs = _seeds(ga, p)
    s_n = len(seeds)
    if s_n == 0:
        return empty
    hm = height_map(ga, p.step)
    w_max = p.max_opening - 2 * p.margin
    clear_m = p.margin + p.open_margin + p.jaw_thickness
    k0 = int(np.ceil((w_max + clear_m) / p.step)) + 1
    k_n = 2 * k0 + 1
    u = (np.arange(k_n) - k0) * p.step
    jaw = rng.uniform(*p.jaw_range, size=s_n)
    perp = np.stack([-dirs[:, 1], dirs[:, 0]], -1)
    # Lines across the jaw: the rectangle's jaw edges and centre (the grasped interval),
    # then the pads' own side edges (their clearance only).
    across = np.stack([-0.5 * jaw, 0 * jaw, 0.5 * jaw, np.full(s_n, -0.5 * p.pad_jaw),
                       np.full(s_n, 0.5 * p.pad_jaw)], 1)                       # [S, 5]
    xy = (seeds[:, None, None, :] + u[None, None, :, None] * dirs[:, None, None, :]
          + across[:, :, None, None] * perp[:, None, None, :])
    hit, top, bot, _ = hm.lookup(xy)                                          # [S, 5, K]
    busy = hit.any(1)
    hit, top, bot = hit[:, :3], top[:, :3], bot[:, :3]
    occ = hit.any(1)
    idx = np.arange(k_n)
    free_left = np.where(~occ[:, :k0], idx[:k0], -1).max(1)
    free_right = np.where(~occ[:, k0 + 1:], idx[k0 + 1:], k_n).min(1)
    lo, hi = free_left + 1, free_right - 1
    # Free of the object: the sweep of the closing pads up to the interval (jaw lines),
    # and the footprint where the open pads come down (all lines).
    sweep = int(np.ceil((p.margin + p.open_margin) / p.step))
    clear = int(np.ceil(clear_m / p.step))
    ok = occ[:, k0] & (lo - clear >= 0) & (hi + clear < k_n)
    rows = np.arange(s_n)
    ok &= (_count(occ, rows, lo - sweep, lo) == 0) & (_count(occ, rows, hi + 1, hi + 1 + sweep) == 0)
    ok &= (_count(busy, rows, lo - clear, lo - sweep) == 0) & (_count(busy, rows, hi + 1 + sweep, hi + 1 + clear) == 0)
    ok &= _edge_thickness(hit, top, bot, lo, hi) >= p.min_thickness
    todo = np.nonzero(ok)[0]
    ok[todo] &= _geom_edge_thickness(ga, xy[todo, :3], lo[todo], hi[todo]) >= p.min_thickness
    # Interval ends half way to the first free cell on each side (raster resolution).
    u_lo, u_hi = u[np.clip(lo, 0, k_n - 1)] - p.step / 2, u[np.clip(hi, 0, k_n - 1)] + p.step / 2
    width = u_hi - u_lo + p.step          # one cell of slack for rasterisation
    opening = width + 2 * p.margin
    span = (idx[None, :] >= lo[:, None]) & (idx[None, :] <= hi[:, None])
    top_z = np.where(span[:, None, :] & hit, top, -np.inf).max((1, 2))
    bot_z = np.where(span[:, None, :] & hit, bot, np.inf).min((1, 2))
    centre_xy = seeds + ((u_lo + u_hi) / 2)[:, None] * dirs
    ok &= (opening <= p.max_opening) & (width >= 0.002) & (top_z - table_z >= p.min_height)
    ok &= _near_container_axis(ga, geom_part, centre_xy, dirs, u_lo, u_hi, p.max_chord_offset)
    ok &= _first_of_duplicates(centre_xy, dirs, ok)
    many = np.nonzero(ok)[0]
    if len(many) > p.max_candidates:           # bound the exact checks per object
        ok[:] = False
        ok[many[np.sort(rng.choice(len(many), p.max_candidates, replace=False))]] = True
    grasp_z = np.full(s_n, np.nan)
    floor = table_z + p.table_clearance
    for frac in (0.5, 0.7, 0.3):       # a few pad heights; thin parts need one off-centre
        todo = np.nonzero(ok & np.isnan(grasp_z))[0]
        if len(todo) == 0:
            break
        top, bot = top_z[todo], bot_z[todo]
        z = np.maximum(np.maximum(bot + frac * (top - bot), top - p.finger_depth), floor)
        z = np.minimum(z, top - 0.0005)
        good = _antipodal(ga, centre_xy[todo], dirs[todo], width[todo], z, jaw[todo], p)
        grasp_z[todo[good]] = z[good]
    sel = np.nonzero(ok & np.isfinite(grasp_z))[0]
    c_hit, _, _, c_geom = hm.lookup(centre_xy[sel])
    sel, c_geom = sel[c_hit], c_geom[c_hit]
    if len(sel) == 0:
        return empty
    part = np.asarray(geom_part)[c_geom].astype(np.int64)
    centre = np.concatenate([centre_xy[sel], top_z[sel, None]], -1)
    axis = np.concatenate([dirs[sel], np.zeros((len(sel), 1))], -1)
    return Grasps3D(instance_id, centre, axis, opening[sel], jaw[sel], width[sel], top_z[sel],
                    bot_z[sel], grasp_z[sel], part)


def _count(mask, rows, start, stop) -> np.ndarray:
    """``[S]`` True cells of ``mask [S, K]`` in ``start:stop`` per row (clipped to the row)."""
    k_n = mask.shape[1]
    cum = np.concatenate([np.zeros((mask.shape[0], 1), np.int64), np.cumsum(mask, 1)], 1)
    return cum[rows, np.clip(stop, 0, k_n)] - cum[rows, np.clip(start, 0, k_n)]


def _edge_thickness(hit, top, bot, lo, hi, cells: int = 3) -> np.ndarray:
    """``[S]`` the smaller of the object's vertical extents under the two pads.

    Each pad's extent is the largest (top - bottom) over the first ``cells`` raster cells
    of the grasped interval from that side (``hit/top/bot [S, L, K]``, interval
    ``lo..hi``): a round part is thick a few cells in, a plate seen edge-on stays thin.
    """
    k_n = hit.shape[-1]
    idx = np.arange(k_n)[None, :]
    ext = np.where(hit, top - bot, 0.0).max(1)                                # [S, K]
    left = (idx >= lo[:, None]) & (idx < lo[:, None] + cells) & (idx <= hi[:, None])
    right = (idx <= hi[:, None]) & (idx > hi[:, None] - cells) & (idx >= lo[:, None])
    return np.minimum(np.where(left, ext, 0.0).max(1), np.where(right, ext, 0.0).max(1))


def _geom_edge_thickness(ga: GeomArray, xy, lo, hi, cells: int = 3) -> np.ndarray:
    """``[S]`` like :func:`_edge_thickness`, but of single geoms: the thickest geom in the
    first ``cells`` cells from each side (``xy [S, L, K, 2]`` the sample points).

    Thin plates stacked (closed scissor blades, each 2.4 mm) look thick as a union, yet
    each pad squeezes one plate's edge, which slips out of it like a single blade.
    """
    s_n, l_n, k_n, _ = xy.shape
    if s_n == 0:
        return np.zeros(0)
    out = []
    radius = bounding_radius(ga)
    for first in (lo, hi - cells + 1):
        cols = np.clip(first[:, None] + np.arange(cells)[None, :], 0, k_n - 1)        # [S, C]
        inside = (cols >= lo[:, None]) & (cols <= hi[:, None])
        pts = np.take_along_axis(xy, np.broadcast_to(cols[:, None, :, None], (s_n, l_n, cells, 2)), 2)
        zlo, zhi = column_extent(ga, pts.reshape(-1, 2), radius)
        ext = np.nan_to_num(zhi - zlo, nan=0.0).max(-1).reshape(s_n, l_n, cells)
        out.append(np.where(inside[:, None, :], ext, 0.0).max((1, 2)))
    return np.minimum(*out)


def _container_axes(ga: GeomArray, geom_part: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """(centre xy, body radius) of each upright round container in ``ga``.

    A container's base is a polygon prism: several boxes sharing one centre and size,
    turned about a common vertical axis. Its radius is the farthest horizontal centre
    of the geoms of the same part (the walls), so a handle (another part) is not in it,
    or the prism's apothem where that is larger (a solid prism: a can).
    """
    out = []
    boxes = np.nonzero(ga.types == BOX)[0]
    used = set()
    part = np.asarray(geom_part)
    # close[a, b]: box b shares box a's centre and size, the test of np.allclose(x[b], x[a])
    # (rtol 1e-5) for all pairs at once (sizes differ by sub-millimetre steps: see
    # separate_coplanar_faces)
    pos, size = ga.pos[boxes], ga.size[boxes]
    close = ((np.abs(pos[None, :] - pos[:, None]) <= 1e-5 + 1e-5 * np.abs(pos[:, None])).all(-1)
             & (np.abs(size[None, :] - size[:, None]) <= 5e-4 + 1e-5 * np.abs(size[:, None])).all(-1))
    for a, i in enumerate(boxes):
        if i in used:
            continue
        same = boxes[close[a]].tolist()
        used.update(same)
        if len(same) < 2 or abs(ga.rot[i][2, 2]) < 0.95:      # not a prism, or not upright
            continue
        c = ga.pos[i, :2]
        mates = np.nonzero(part == part[i])[0]
        walls = float(np.max(np.linalg.norm(ga.pos[mates, :2] - c, axis=-1)))
        out.append((c, max(walls, float(ga.size[i, 0]))))
    return out


def _near_container_axis(ga: GeomArray, geom_part: np.ndarray, centre_xy, dirs, u_lo, u_hi,
                         max_offset: float) -> np.ndarray:
    """``[S]`` False for chord grasps across a round container more than ``max_offset``
    from its axis (the grasped interval reaches inside the container's body radius)."""
    keep = np.ones(len(centre_xy), bool)
    for c, radius in _container_axes(ga, geom_part):
        rel = c[None, :] - centre_xy
        along = np.clip(np.sum(rel * dirs, -1), u_lo - (u_lo + u_hi) / 2, u_hi - (u_lo + u_hi) / 2)
        closest = np.linalg.norm(rel - along[:, None] * dirs, axis=-1)          # interval to the axis
        offset = np.abs(rel[:, 0] * dirs[:, 1] - rel[:, 1] * dirs[:, 0])        # closing line to the axis
        # (+ a wall's thickness: a chord along one wall lies on the walls' mid radius)
        keep &= ~((closest < radius + 0.005) & (offset > max_offset))
    return keep


def _first_of_duplicates(centre_xy, dirs, ok, pos_tol: float = 0.002, ang_tol: float = np.radians(4)) -> np.ndarray:
    """Keep one of the seeds that ended on the same grasp (containers: walls and base)."""
    keep = np.zeros(len(ok), bool)
    ang = np.mod(np.arctan2(dirs[:, 1], dirs[:, 0]), np.pi)
    key = np.stack([np.round(centre_xy[:, 0] / pos_tol), np.round(centre_xy[:, 1] / pos_tol),
                    np.round(ang / ang_tol) % round(np.pi / ang_tol)], -1)
    seen = set()
    for i in np.nonzero(ok)[0]:
        k = tuple(key[i].astype(np.int64))
        if k not in seen:
            seen.add(k)
            keep[i] = True
    return keep


# _plate_contacts' sample pattern: M points along the closing axis (fractions of the
# half span), 3 lines across the jaw (fractions of it) x 3 pad heights (m); rows are
# (across, height) pairs, across = row // 3.
_PLATE_T = np.linspace(-1, 1, 21)
_PLATE_ACROSS = np.array([-0.45, 0.0, 0.45])
_PLATE_DZ = np.array([-0.004, 0.0, 0.004])
_PLATE_ROWS = np.stack(np.meshgrid(_PLATE_ACROSS, _PLATE_DZ, indexing="ij"), -1).reshape(9, 2)
for _a in (_PLATE_T, _PLATE_ACROSS, _PLATE_DZ, _PLATE_ROWS):
    _a.flags.writeable = False


def _plate_contacts(ga: GeomArray, centre_xy, dirs, width, grasp_z, jaw, p: GripperParams) -> dict:
    """Where two plates closing along ``dirs`` at ``grasp_z`` first touch the object.

    Rows: 3 positions across the jaw (-0.45, 0, 0.45 of it; row // 3) x 3 pad heights
    (grasp_z - 4, + 0, + 4 mm). Returns ``t_first, t_last [N, 9]`` (first/last surface
    crossing along the closing axis, +-inf for rows without the object), ``lo, hi [N]``
    (each plate's first touch), ``left, right [N, 9]`` (rows within ``pad_compliance``
    of it), ``pair [N, 9, 9]`` (left x right touching rows), ``dist [N, 9, 9]`` (in-plane
    distance of the rows), ``good [N]`` (the object lies between the plates), ``geom_lo,
    geom_hi [N]`` (the geom each plate first touches).
    """
    n = len(centre_xy)
    m = len(_PLATE_T)
    half = width / 2 + 0.004
    t = _PLATE_T[None, :] * half[:, None]                                        # [N, M]
    a, dz = _PLATE_ACROSS, _PLATE_DZ                                            # across the jaw, pad height
    perp = np.stack([-dirs[:, 1], dirs[:, 0]], -1)
    xy = (centre_xy[:, None, None, None, :] + t[:, None, None, :, None] * dirs[:, None, None, None, :]
          + (a[None, :, None, None, None] * jaw[:, None, None, None, None]) * perp[:, None, None, None, :])
    z = np.broadcast_to((grasp_z[:, None, None, None] + dz[None, None, :, None]), (n, 3, 3, m))
    q = np.concatenate([np.broadcast_to(xy, (n, 3, 3, m, 2)), z[..., None]], -1)
    by_geom = signed_distance_by_geom(ga, q.reshape(-1, 3))                       # [G, N * 9 * M]
    sdf, geom = by_geom.min(0).reshape(n, 9, m), by_geom.argmin(0).reshape(n, 9, m)
    inside = sdf < 0
    rows_in = inside.any(-1)                                                     # [N, R]
    first = np.where(rows_in, np.argmax(inside, -1), 1)
    last = np.where(rows_in, m - 1 - np.argmax(inside[..., ::-1], -1), m - 2)
    good = rows_in.any(1) & (np.where(rows_in, first, m).min(1) > 0) & (np.where(rows_in, last, -1).max(1) < m - 1)
    first, last = np.clip(first, 1, m - 1), np.clip(last, 0, m - 2)
    # Sub-sample surface crossings by linear interpolation of the signed distance.
    # Samples are gathered by flat index (row r of grasp i starts at (9 i + r) m).
    sdf_flat, t_flat = sdf.reshape(-1), t.reshape(-1)
    row_start = np.arange(n * 9).reshape(n, 9) * m
    t_start = np.arange(n)[:, None] * m

    def crossing(i_out, i_in):
        s_out, s_in = sdf_flat[row_start + i_out], sdf_flat[row_start + i_in]
        t_out, t_in = t_flat[t_start + i_out], t_flat[t_start + i_in]
        return t_out + (t_in - t_out) * s_out / np.maximum(s_out - s_in, 1e-12)

    t_first = np.where(rows_in, crossing(first - 1, first), np.inf)
    t_last = np.where(rows_in, crossing(last + 1, last), -np.inf)
    lo, hi = t_first.min(1), t_last.max(1)
    rows = np.arange(n)
    row_lo, row_hi = t_first.argmin(1), t_last.argmax(1)
    geom_lo = geom[rows, row_lo, first[rows, row_lo]]
    geom_hi = geom[rows, row_hi, last[rows, row_hi]]
    left = t_first <= lo[:, None] + p.pad_compliance                            # rows touching each plate
    right = t_last >= hi[:, None] - p.pad_compliance
    coords = _PLATE_ROWS                                                         # (across fraction, dz)
    pos = np.stack([coords[None, :, 0] * jaw[:, None], np.broadcast_to(coords[None, :, 1], (n, 9))], -1)
    d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)         # [N, R, R]
    pair = left[:, :, None] & right[:, None, :]
    return {"good": good, "t_first": t_first, "t_last": t_last, "lo": lo, "hi": hi, "left": left,
            "right": right, "pair": pair, "dist": d, "geom_lo": geom_lo, "geom_hi": geom_hi}


def _antipodal(ga: GeomArray, centre_xy, dirs, width, grasp_z, jaw, p: GripperParams) -> np.ndarray:
    """Parallel plates closing along ``dirs`` at ``grasp_z`` hold the object in equilibrium.

    Each plate first touches the object's extreme points along the closing axis within
    the plate (jaw length x pad height). Two contact forces balance only along the line
    joining a left and a right contact, and plate friction holds that line if it is
    within the friction cone of the closing axis: some pair of extreme points must be
    offset (in the plate plane) by at most ``tan(cone) * width``. A round part touches at
    tangent points straight across; a polygon touching with a vertex passes when the
    opposite contact lies nearly across from it. Each plate must also meet the object
    squarely (:func:`_square_touch`), and thin rods must not be pinched far apart
    (:func:`_rod_pinch_ok`).
    """
    c = _plate_contacts(ga, centre_xy, dirs, width, grasp_z, jaw, p)
    lo, hi = c["lo"], c["hi"]
    tol = np.tan(p.friction_cone) * np.maximum(hi - lo, 0)[:, None, None] + 1e-6
    good = c["good"] & (c["pair"] & (c["dist"] <= tol)).any((1, 2))
    good &= _square_touch(c["t_first"], lo, c["left"], jaw, p) & _square_touch(-c["t_last"], -hi, c["right"], jaw, p)
    good &= _rod_pinch_ok(ga, c["geom_lo"], c["geom_hi"], hi - lo, p)
    good &= _ball_on_pad(ga, c["geom_lo"], centre_xy, dirs, p) & _ball_on_pad(ga, c["geom_hi"], centre_xy, dirs, p)
    return good


def _ball_on_pad(ga: GeomArray, geom, centre_xy, dirs, p: GripperParams) -> np.ndarray:
    """``[N]`` False where a plate first touches a sphere whose single touch point lies
    within ``pad_edge_margin`` of the trial pad's side edge (or beyond it).

    A flat pad meets a ball at one point, straight across from the ball's centre, so
    that point sits as far across the jaw from the grasp's closing line as the centre
    does (``dirs [N, 2]`` through ``centre_xy [N, 2]``). The label's jaw (the rectangle's
    h, up to 28 mm) is not the trial's pad (``pad_jaw``, 22 mm): balls seeded 0.3 radius
    off their centre (9-10 mm for 30-34 mm fruit) are touched 1-2 mm from the pad's edge,
    and a millimetre or two of pose error or of the ball rolling while the first pad
    pushes it puts the touch on the edge, which squeezes the ball out sideways (in the
    trials grasps 9.6-10 mm off dropped about half their fruit, while 7.5 mm and
    8.8-9 mm off held every time: hence a 2 mm margin, a 9 mm limit).
    """
    g = np.asarray(geom, np.int64)
    ball = ga.types[g] == SPHERE
    rel = ga.pos[g, :2] - np.asarray(centre_xy)
    d = np.asarray(dirs)
    across = np.abs(rel[:, 0] * d[:, 1] - rel[:, 1] * d[:, 0])
    return ~ball | (across <= p.pad_jaw / 2 - p.pad_edge_margin)


def _rod_pinch_ok(ga: GeomArray, geom_lo, geom_hi, span, p: GripperParams) -> np.ndarray:
    """``[N]`` False where both plates first touch thin round rods (capsules or spheres
    of radius <= ``thin_rod_radius``) more than ``max_rod_span`` apart.

    A plate on a round rod meets it on one tangent line whose normal always passes
    through the rod's axis, so turning the object about the jaw axis (pitch) changes no
    normal force: only friction holds that turn. Across two rods far apart (a scissors'
    finger loops closed on diagonally, 4-6 cm) the held object pitches while lifted and
    shaken, the rod low on one pad slides to the pad's lower edge and the object drops
    out; this happens in the trials even without gravity. Rods pinched close together
    (pliers handles, 3-4 cm, 5.5-8 mm thick) and flat faces (their normal forces shift
    across the face against a turn) hold.
    """
    g_lo, g_hi = np.asarray(geom_lo, np.int64), np.asarray(geom_hi, np.int64)

    def thin_rod(g):
        t = ga.types[g]
        return ((t == CAPSULE) | (t == SPHERE)) & (ga.size[g, 0] <= p.thin_rod_radius)

    return ~(thin_rod(g_lo) & thin_rod(g_hi) & (np.asarray(span) > p.max_rod_span))


def _square_touch(t_first, lo, touching, jaw, p: GripperParams) -> np.ndarray:
    """``[N]`` the plate's first touch is not a pad edge on a convex, slanted surface.

    ``t_first [N, 9]`` where the rows (3 across the jaw x 3 heights, across index =
    row // 3) first meet the object along the closing axis, ``lo [N]`` the plate's first
    touch, ``touching [N, 9]`` the rows within the pad compliance of it. A flat pad on
    a convex surface touches where that surface faces the pad squarely, unless the
    nearest point of the object in the pad's window lies on the window's side edge: a
    part crossing the pad obliquely (a scissor loop closed on diagonally, a ring's
    outer wall closed on off its axis). There the contact force follows the object's
    slanted surface and squeezes the object out sideways once the slant exceeds the
    friction cone. Passing: the middle rows touch; or both side edges meet the object
    before the middle does (a concave pocket or two prongs around the pad: the object
    cannot slide off sideways); or the surface between the touching edge and the middle
    rises by at most ``tan(friction_cone)`` per unit across the jaw.
    """
    # Rows 3k..3k+2 are side k (row // 3): 0 -, 1 middle, 2 +.
    t_n, t_m, t_p = (t_first[:, 3 * k:3 * k + 3].min(1) for k in (0, 1, 2))   # +inf: no object
    mid = touching[:, 3:6].any(1)
    pocket = np.isfinite(t_n) & np.isfinite(t_p) & (t_n < t_m) & (t_p < t_m)
    with np.errstate(invalid="ignore"):      # a plate that meets nothing: inf - inf, NaN fails
        slope = (t_m - lo) / (0.45 * jaw)
    return mid | pocket | (slope <= np.tan(p.friction_cone))
