"""Label rules of issue 5 (ground-truth grasps must lift their object in the trials).

Each test builds a few primitives (or one seeded object) on the table and calls the
3D labeller; no rendering, no physics.
"""
import dataclasses
import numpy as np
import pytest

from sim.labels import (GripperParams, _antipodal, _ball_on_pad, _plate_contacts, _rod_pinch_ok, _seeds,
                        _square_touch, object_grasps)
from sim.objects import make_object
from sim.objects.primitives import CAPSULE, aabb, axis_angle_quat, geom_array, quat_from_z


def _capsule_x(y, r=0.006, half=0.05, yaw=0.0):
    """A capsule lying on the table along direction ``yaw`` through (0, y)."""
    d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    return "capsule", (r, half), (0.0, y, r), tuple(quat_from_z(d))


def _grasps(geoms, seed=0):
    types, sizes, pos, quats = zip(*geoms)
    ga = geom_array(types, sizes, pos, quats)
    return object_grasps(ga, np.zeros(len(ga), np.int64), 1, np.random.default_rng(seed)), ga


def test_a_pad_square_on_a_capsule_holds_but_an_oblique_one_does_not():
    # Issue 5 (scissor loops, ring chords): a pad meeting a part that crosses it
    # obliquely touches with its side edge, where the part's surface is slanted.
    _, ga = _grasps([_capsule_x(0.0)])
    angles = np.radians([90.0, 90.0 + 45.0])                   # square, 45 deg off
    dirs = np.stack([np.cos(angles), np.sin(angles)], -1)
    width = 2 * 0.006 / np.abs(np.sin(angles)) + 0.002       # the capsule's chord + slack
    ok = _antipodal(ga, np.zeros((2, 2)), dirs, width, np.full(2, 0.006), np.full(2, 0.022), GripperParams())
    assert ok.tolist() == [True, False]


def test_square_touch_by_hand():
    # rows: 3 across the jaw (-, middle, +) x 3 heights; first touches in metres
    p = GripperParams()
    jaw = np.full(1, 0.02)                                   # 0.45 jaw = 9 mm

    def touch(neg, mid, pos):
        t = np.repeat(np.array([neg, mid, pos]) * 1e-3, 3)[None, :]
        lo = t.min(1)
        return bool(_square_touch(t, lo, t <= lo[:, None] + p.pad_compliance, jaw, p)[0])

    assert touch(0.0, 5.0, 10.0)              # slope 5/9 < tan 30
    assert not touch(0.0, 6.0, 12.0)          # slope 6/9 > tan 30: squeezed out
    assert not touch(0.0, np.inf, np.inf)     # only the pad's edge on the object
    assert touch(0.0, 8.0, 3.0)               # a pocket around the pad
    assert touch(1.0, 0.0, 9.0)               # the middle touches


def test_no_grasp_where_the_open_pads_would_come_down_on_the_object():
    # Issue 5 (pliers): the trial opens the pads open_margin beyond the rectangle and
    # they are jaw_thickness thick; a second handle there is under a pad.
    p = GripperParams()
    gap = 0.020                                      # free space between the handles
    near, _ = _grasps([_capsule_x(0.0), _capsule_x(0.012 + gap)])
    assert p.margin + p.open_margin < gap < p.margin + p.open_margin + p.jaw_thickness
    # every grasp closes across both handles or along them, never across one alone
    single = near.width < 0.02
    across = np.abs(near.axis[:, 1]) > 0.9
    assert not np.any(single & across)
    far, _ = _grasps([_capsule_x(0.0), _capsule_x(0.012 + 0.04)])
    assert np.sum((far.width < 0.02) & (np.abs(far.axis[:, 1]) > 0.9)) >= 10


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tape_rolls_get_radial_wall_pinches_and_no_chords(seed):
    # Issue 5: chords across a ring off its axis (4-7 cm openings) all missed; the
    # wall pinches across one wall, square to it, lift the roll.
    obj = make_object("tape_roll", seed)
    q = axis_angle_quat([0, 0, 1], 0.3 + seed)
    lo, _ = aabb(obj.geom_array().transformed(np.zeros(3), q))
    ga = obj.geom_array().transformed([0, 0, -lo[2]], q)
    g = object_grasps(ga, np.zeros(len(ga), np.int64), 1, np.random.default_rng(seed))
    assert len(g) >= 8
    assert np.all(g.width < 0.03), g.width                   # chords were 4.2-6.8 cm wide
    # the closing line passes near the ring's axis (radial within the angle offsets)
    rel = -g.centre[:, :2]
    offset = np.abs(rel[:, 0] * g.axis[:, 1] - rel[:, 1] * g.axis[:, 0])
    radius = np.linalg.norm(g.centre[:, :2], axis=1)
    assert np.all(offset <= np.sin(np.radians(20)) * radius + 1e-6)
    assert np.sum(offset < 1e-3) >= 4                         # square to a wall


def test_stacked_thin_plates_get_no_grasps_across_them():
    # Issue 5 (closed scissor blades): two 2.4 mm plates, one on the other and offset
    # sideways, are 4.8 mm thick together, but each pad squeezes one plate's edge.
    def plates(dy, half_z):
        boxes = [("box", (0.04, 0.007, half_z), (0.0, s * dy, (2 + s) * half_z), (1.0, 0.0, 0.0, 0.0))
                 for s in (1, -1)]                   # lower plate on the table, upper on it
        return _grasps(boxes)[0]
    stacked = plates(0.0015, 0.0012)
    assert not np.any(np.abs(stacked.axis[:, 1]) > 0.9), "a grasp across the stacked blades"
    thick = plates(0.0015, 0.003)
    assert np.sum(np.abs(thick.axis[:, 1]) > 0.9) >= 5


def test_label_gripper_matches_the_trial_gripper():
    """The labeller checks the footprint where the trial's open pads come down: its pad
    size and opening margin must be the trial's."""
    from sim import labels
    from sim import trials as tr
    p, cfg = labels.GripperParams(), tr.default_config()
    assert p.open_margin == cfg.open_margin
    assert (p.jaw_thickness, p.pad_jaw) == (cfg.gripper.pad_thickness, cfg.gripper.pad_jaw)


def _h_frame(gap, r):
    """Two rods along x, ``gap`` apart (axis to axis), joined by a crossbar along y at x = 0."""
    bar = ("capsule", (r, gap / 2), (0.0, gap / 2, r), tuple(quat_from_z([0.0, 1.0, 0.0])))
    return [_capsule_x(0.0, r=r), _capsule_x(gap, r=r), bar]


def test_thin_rods_are_not_pinched_far_apart():
    # Scissors: closing diagonally across both finger loops puts each plate on a 3-4 mm
    # rod 4-6 cm from the other; nothing but friction stops the object pitching, and it
    # dropped out in the trials. A frame of 4.4 mm rods loses its grasps across both
    # rods (4.5 cm apart) to the rule alone; 4.8 mm rods keep them.
    def across_both(r, p=GripperParams()):
        g = object_grasps(_grasps(_h_frame(0.045, r))[1], np.zeros(3, np.int64), 1, np.random.default_rng(0), p)
        return int(np.sum((g.width > 0.045) & (np.abs(g.axis[:, 1]) > 0.9)))

    p = GripperParams()
    assert p.thin_rod_radius < 0.0048 and p.max_rod_span < 0.045
    assert across_both(0.0044) == 0
    assert across_both(0.0044, GripperParams(max_rod_span=1.0)) >= 2     # only this rule
    assert across_both(0.0048) >= 2


def test_rod_pinch_rule_by_hand():
    _, ga = _grasps(_h_frame(0.045, 0.0035) + [_capsule_x(0.1, r=0.006)])    # geoms 0-2 thin, 3 thick
    p = GripperParams()
    ok = _rod_pinch_ok(ga, np.array([0, 0, 0, 3]), np.array([1, 1, 2, 1]), np.array([0.052, 0.038, 0.052, 0.052]), p)
    assert ok.tolist() == [False, True, False, True]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scissors_keep_grasps_but_none_from_loop_to_loop(seed):
    obj = make_object("scissors", seed)
    lo, _ = aabb(obj.geom_array())
    ga = obj.geom_array().transformed([0, 0, -lo[2]], np.array([1.0, 0, 0, 0]))
    parts = np.concatenate([np.full(len(pt.geoms), i) for i, pt in enumerate(obj.parts)])

    def loop_to_loop(p):
        g = object_grasps(ga, parts, 1, np.random.default_rng(seed), p)
        c = _plate_contacts(ga, g.centre[:, :2], g.axis[:, :2], g.width, g.grasp_z, g.jaw, p)
        rods = (ga.types[c["geom_lo"]] == CAPSULE) & (ga.types[c["geom_hi"]] == CAPSULE)
        return len(g), int(np.sum(rods & (c["hi"] - c["lo"] > 0.04)))

    n, bad = loop_to_loop(GripperParams())
    assert n >= 4 and bad == 0                               # blades' root and pivot kept
    assert loop_to_loop(GripperParams(max_rod_span=1.0))[1] >= 1  # what the rule removes


def _ball(r, pos=(0.0, 0.0)):
    return "sphere", (r,), (pos[0], pos[1], r), (1.0, 0.0, 0.0, 0.0)


def test_ball_touch_point_must_lie_well_inside_the_trial_pad_by_hand():
    # A flat pad meets a ball straight across from its centre: the touch point is as far
    # across the jaw as the centre is from the closing line. 22 mm pads, 2 mm margin: 9 mm.
    _, ga = _grasps([_ball(0.03), _capsule_x(0.2)])                 # geom 0 ball, 1 capsule
    p = GripperParams()
    centre = np.array([[0.0, 0.0], [0.0, 0.0089], [0.0, -0.0091], [0.0, 0.0095], [0.0, 0.2095]])
    dirs = np.tile([1.0, 0.0], (5, 1))                               # closing along x
    ok = _ball_on_pad(ga, np.array([0, 0, 0, 0, 1]), centre, dirs, p)
    assert ok.tolist() == [True, True, False, False, True]           # the capsule: no rule
    assert _ball_on_pad(ga, np.array([0]), centre[3:4], dirs[:1], GripperParams(pad_edge_margin=0.0))[0]


@pytest.mark.parametrize("r", [0.031, 0.033])
def test_big_ball_is_seeded_near_its_centre_line_at_every_angle(r):
    # Seeded 0.3 r (9.3-10 mm) off their centre, 31-34 mm fruit dropped about half their
    # grasps in the trials. The seeds stop at 7.5 mm, which held, so all twelve angles
    # stay (a 34 mm one fills the 85 mm opening, and loses some to the raster); unclipped,
    # the ball rule alone removes the far ones.
    def grasps(p):
        return object_grasps(_grasps([_ball(r)])[1], np.zeros(1, np.int64), 1, np.random.default_rng(1), p)

    def offsets(g):
        return np.abs(g.centre[:, 0] * g.axis[:, 1] - g.centre[:, 1] * g.axis[:, 0])

    g = grasps(GripperParams())
    angles = np.round(np.degrees(np.arctan2(g.axis[:, 1], g.axis[:, 0])) % 180).astype(int)
    assert len(set(angles.tolist())) == 12 and np.all(offsets(g) <= 0.0076)
    assert np.sum(offsets(g) > 0.007) >= 4                         # the off-centre seeds are there
    unclipped = GripperParams(max_round_offset=1.0)
    assert np.sum(offsets(grasps(unclipped)) > 0.0091) == 0        # the rule removes them ...
    free = grasps(dataclasses.replace(unclipped, pad_edge_margin=-1.0))
    assert np.sum(offsets(free) > 0.0091) >= 4                     # ... which exist without it


def test_only_a_lone_ball_has_its_seeds_drawn_in():
    # A pear (ball + neck) swings about the line through the pad touches; seeded 5-7.5 mm
    # off to the far side of its neck it dropped in the trials, so only a lone ball's seeds
    # are drawn in to 7.5 mm; the pear's ball keeps 0.3 r (9.3 mm), past the ball rule's
    # 9 mm limit.
    def ball_offsets(geoms):
        pts, dirs = _seeds(_grasps(geoms)[1], GripperParams())
        pts, dirs = pts[:12], dirs[:12]                        # the first geom's seeds
        return np.round(np.abs(pts[:, 0] * dirs[:, 1] - pts[:, 1] * dirs[:, 0]), 6)

    neck = ("sphere", (0.018,), (0.025, 0.0, 0.031), (1.0, 0.0, 0.0, 0.0))
    assert sorted(set(ball_offsets([_ball(0.031)]).tolist())) == [0.0, 0.0075]
    assert sorted(set(ball_offsets([_ball(0.031), neck]).tolist())) == [0.0, 0.0093]


def test_small_ball_keeps_its_off_centre_grasps():
    # 25 mm fruit: 0.3 r = 7.5 mm off, inside the pad with margin; these held in the trials.
    g, _ = _grasps([_ball(0.025)], seed=1)
    off = np.abs(g.centre[:, 0] * g.axis[:, 1] - g.centre[:, 1] * g.axis[:, 0])
    assert np.sum(off > 0.007) >= 4
