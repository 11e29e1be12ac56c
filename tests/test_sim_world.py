"""Synthetic world without rendering: categories, primitive geometry, grasp labels, MJCF."""
import math

import mujoco
import numpy as np
import pytest

from jaxtog.affordances import AFFORDANCES
from sim.label_images import check_grasps, fit_to_mask, grasp_corners_text, written_grasps
from sim.labels import GripperParams, object_grasps
from sim.objects import CATEGORIES, class_id, get_category, make_object
from sim.objects.primitives import (aabb, axis_angle_quat, column_extent, geom_array, height_map,
                                    signed_distance, surface_normal)
from sim.scene import SceneConfig, build_scene, object_primitives, scene_from_json, scene_mjcf

PAPER_OBJECTS = {
    "hammer": {"grasp", "pound"}, "spoon": {"grasp", "scoop"}, "screwdriver": {"grasp", "screw"},
    "marker": {"grasp", "write"}, "bowl": {"contain"}, "chisel": {"grasp", "file"},
    "frying_pan": {"grasp", "fry"}, "wrench": {"grasp", "loosen", "unscrew"}, "pliers": {"grasp", "hold"},
    "screw": {"grasp", "screw"}, "knife": {"grasp", "cut"}, "mug": {"wrap-grasp", "contain", "grasp"},
    "scissors": {"grasp", "cut"}, "fruit": {"grasp"}, "can": {"grasp", "wrap-grasp"}, "box": {"grasp"},
    "tape_roll": {"grasp"},
}


def test_categories_cover_the_papers_objects_with_valid_parts():
    assert len(CATEGORIES) >= 20
    for name, affs in PAPER_OBJECTS.items():
        assert set(get_category(name).affordances) == affs, name
    for name in CATEGORIES:
        for seed in range(3):
            obj = make_object(name, seed)
            geoms = obj.geoms
            assert 1 <= len(geoms) <= 12
            assert {g.type for g in geoms} <= {"box", "capsule", "sphere"}
            assert set(obj.affordances) == set(get_category(name).affordances)
            assert all(a in AFFORDANCES for p in obj.parts for a in p.affordances)
            lo, hi = aabb(obj.geom_array())
            assert np.all(hi - lo < 0.35) and np.all(hi - lo > 0.004), (name, hi - lo)
        assert class_id(name) == CATEGORIES.index(name) + 1


def test_instances_are_seeded_and_vary():
    a, b = make_object("hammer", 1), make_object("hammer", 1)
    c = make_object("hammer", 2)
    assert a == b
    assert a.geoms[0].size != c.geoms[0].size and a.geoms[0].rgba != c.geoms[0].rgba


def _random_geoms(rng, n=6):
    types = rng.choice(["box", "capsule", "sphere"], n)
    sizes = [{"box": rng.uniform(0.01, 0.04, 3), "capsule": rng.uniform(0.01, 0.04, 2),
              "sphere": rng.uniform(0.01, 0.04, 1)}[t] for t in types]
    quats = [axis_angle_quat(rng.normal(size=3), rng.uniform(0, np.pi)) for _ in types]
    return geom_array(types, sizes, rng.uniform(-0.05, 0.05, (n, 3)), quats)


def test_column_extent_matches_dense_sampling_of_signed_distance():
    rng = np.random.default_rng(0)
    ga = _random_geoms(rng)
    xy = rng.uniform(-0.08, 0.08, (300, 2))
    zlo, zhi = column_extent(ga, xy)
    zs = np.linspace(-0.15, 0.15, 3001)
    for g in range(len(ga)):
        one = ga.subset([g])
        pts = np.concatenate([np.repeat(xy, len(zs), 0), np.tile(zs, len(xy))[:, None]], 1)
        inside = (signed_distance(one, pts)[:, 0] <= 0).reshape(len(xy), len(zs))
        count = inside.sum(1)
        chord = np.where(np.isfinite(zlo[:, g]), zhi[:, g] - zlo[:, g], 0.0)
        assert np.all(count[chord > 5e-4] > 0) and np.all(np.isfinite(zlo[count >= 6, g]))
        assert np.all(count[~np.isfinite(zlo[:, g])] <= 2)
        assert 20 < np.sum(count >= 6) < 290          # both hits and misses were tested
        rows = np.nonzero(count >= 6)[0]
        first = zs[np.argmax(inside[rows], 1)]
        last = zs[len(zs) - 1 - np.argmax(inside[rows, ::-1], 1)]
        np.testing.assert_allclose(zlo[rows, g], first, atol=2e-4)
        np.testing.assert_allclose(zhi[rows, g], last, atol=2e-4)


def test_height_map_and_normals():
    ga = geom_array(["sphere", "box"], [[0.02], [0.03, 0.01, 0.005]], [[0, 0, 0.02], [0.08, 0, 0.005]],
                    [[1, 0, 0, 0], [1, 0, 0, 0]])
    hm = height_map(ga, 0.001)
    occ, top, _, geom = hm.lookup(np.array([[0.0, 0.0], [0.08, 0.0], [0.04, 0.0]]))
    np.testing.assert_array_equal(occ, [True, True, False])
    np.testing.assert_allclose(top[:2], [0.04, 0.01], atol=1e-3)
    np.testing.assert_array_equal(geom, [0, 1, -1])
    n = surface_normal(ga, np.array([[0.02, 0, 0.02], [0.08, 0.01, 0.005], [0.11, 0, 0.005]]))
    np.testing.assert_allclose(n, [[1, 0, 0], [0, 1, 0], [1, 0, 0]], atol=1e-6)


def _on_table(name, seed, yaw=0.3, xy=(0.0, 0.0)):
    """Object ``name`` in its model pose turned by ``yaw``, resting on z = 0 at ``xy``:
    (model, world geoms, part index per geom)."""
    obj = make_object(name, seed)
    q = axis_angle_quat([0, 0, 1], yaw)
    lo, _ = aabb(obj.geom_array().transformed(np.zeros(3), q))
    ga = obj.geom_array().transformed([xy[0], xy[1], -lo[2]], q)
    part = np.array([i for i, p in enumerate(obj.parts) for _ in p.geoms])
    return obj, ga, part


@pytest.mark.parametrize("name", ["hammer", "mug", "fruit", "scissors", "tape_roll", "can"])
def test_object_grasps_are_antipodal_and_fit_the_gripper(name):
    p = GripperParams()
    obj, ga, part = _on_table(name, 4)
    g = object_grasps(ga, part, 1, np.random.default_rng(0), p)
    assert len(g) >= 5, f"{name}: only {len(g)} grasps"
    assert np.all(g.opening <= p.max_opening + 1e-9)
    assert np.all(np.abs(g.axis[:, 2]) < 1e-12) and np.allclose(np.linalg.norm(g.axis, axis=1), 1)
    perp = np.stack([-g.axis[:, 1], g.axis[:, 0], 0 * g.axis[:, 0]], 1)
    for k in np.linspace(0, len(g) - 1, min(len(g), 16)).round().astype(int):   # a spread of them
        c = np.array([*g.centre[k, :2], g.grasp_z[k]])
        # Each open jaw plate (margin outside, jaw long, from the top down to the
        # pad height) is free of the object.
        zs = np.linspace(g.grasp_z[k], g.top_z[k] + 0.005, 6)
        for side in (-1, 1):
            for a in np.linspace(-0.5, 0.5, 5) * g.jaw[k]:
                pts = np.stack([np.full(6, 0.0)] * 3, 1) + c
                pts[:, :2] += side * (g.opening[k] / 2 - 0.001) * g.axis[k, :2] + a * perp[k, :2]
                pts[:, 2] = zs
                assert signed_distance(ga, pts).min() > 0, (name, k)
        # The plates' first contacts (dense sampling of the plate region) hold the object:
        # some left and right contact lie within the friction cone of the closing axis.
        rows = [(a, dz) for a in np.linspace(-0.45, 0.45, 7) * g.jaw[k] for dz in (-0.004, 0.0, 0.004)]
        ts = np.linspace(-0.5, 0.5, 801) * g.opening[k]
        firsts, lasts = [], []
        for a, dz in rows:
            pts = c + ts[:, None] * g.axis[k] + a * perp[k] + np.array([0, 0, dz])
            hit = signed_distance(ga, pts).min(1) < 0
            firsts.append(ts[np.argmax(hit)] if hit.any() else np.inf)
            lasts.append(ts[len(ts) - 1 - np.argmax(hit[::-1])] if hit.any() else -np.inf)
        firsts, lasts = np.array(firsts), np.array(lasts)
        assert np.isfinite(firsts).any(), (name, k)          # something between the plates
        lo, hi = firsts.min(), lasts.max()
        assert -0.5 * g.opening[k] < lo and hi < 0.5 * g.opening[k]
        xy = np.array(rows)
        left, right = xy[firsts <= lo + 0.002], xy[lasts >= hi - 0.002]
        gap = np.linalg.norm(left[:, None] - right[None], axis=-1).min()
        assert gap <= math.tan(p.friction_cone) * (hi - lo) + 0.004, (name, k, gap)
    assert set(g.part.tolist()) <= set(range(len(obj.parts)))


def test_check_grasps_hand_made_cases():
    inst = np.zeros((60, 80), np.int32)
    inst[20:40, 30:40] = 1            # target: 10 px wide, 20 tall
    inst[20:40, 56:60] = 2            # a neighbour
    ok = np.array([35.0, 30.0, 20.0, 8.0, 0.0])          # across the target, jaws at x = 25 and 45
    on_jaw = np.array([35.0, 30.0, 8.0, 8.0, 0.0])       # jaws at x = 31, 39: on the target
    off_centre = np.array([28.0, 30.0, 20.0, 8.0, 0.0])  # centre on the table
    vertical = np.array([35.0, 30.0, 30.0, 6.0, -np.pi / 2])   # opening along y: jaws at y = 15, 45
    too_short = np.array([35.0, 30.0, 30.0, 6.0, -np.pi / 2 + 0.2])  # still fine: tilted 11 deg
    neighbour = np.array([35.0, 30.0, 40.0, 8.0, 0.0])   # jaw at x = 55, its region reaches object 2
    out = check_grasps(np.stack([ok, on_jaw, off_centre, vertical, too_short, neighbour]), inst, 1)
    np.testing.assert_array_equal(out, [True, False, False, True, True, False])
    assert check_grasps(neighbour, inst, 1, strict=False)[0]
    between = inst.copy()
    between[28:33, 43:45] = 3                            # something between the jaws
    assert not check_grasps(np.array([35.0, 30.0, 24.0, 8.0, 0.0]), between, 1, strict=False)[0]
    assert check_grasps(np.array([35.0, 30.0, 24.0, 8.0, 0.0]), inst, 1)[0]
    # Jaws outside the image are not verifiable.
    assert not check_grasps(ok, inst[:, :44], 1)[0]


def test_fit_to_mask_widens_only_when_a_jaw_is_on_the_object():
    inst = np.zeros((60, 80), np.int32)
    inst[20:40, 30:40] = 1
    g = np.array([[36.0, 30.0, 8.0, 8.0, 0.0], [35.0, 30.0, 20.0, 8.0, 0.0]])
    f = fit_to_mask(g, inst, 1, 3.0)
    np.testing.assert_allclose(f[0], [35.0, 30.0, 16.0, 8.0, 0.0], atol=0.5)
    np.testing.assert_allclose(f[1], g[1])
    assert check_grasps(f, inst, 1).all()


def test_fitting_on_the_part_map_drops_a_grasp_whose_run_crosses_onto_another_part():
    # A mug's handle (part code 33) beside its body (34), one instance: walked on the
    # instance map the run spans both and the handle grasp is widened over the body and
    # moved 4 px; walked on its own part's mask (as make_dataset does) it stays on the
    # handle, its jaw then lies on the body, and the check drops it.
    part = np.zeros((60, 80), np.int32)
    part[20:40, 30:40], part[20:40, 40:48] = 33, 34
    inst = np.where(part > 0, 1, 0)
    g = np.array([[35.0, 30.0, 8.0, 8.0, 0.0]])
    over_body = fit_to_mask(g, inst, 1, 3.0)
    np.testing.assert_allclose(over_body[0, :3], [39.0, 30.0, 24.0], atol=0.5)
    assert check_grasps(over_body, inst, 1).all()
    own_part = fit_to_mask(g, part, 33, 3.0)
    np.testing.assert_allclose(own_part[0, :3], [35.0, 30.0, 16.0], atol=0.5)
    assert not check_grasps(own_part, inst, 1).any()


def test_written_grasps_round_trip_the_rectangle_text():
    g = np.array([[100.1234, 50.98765, 30.5, 12.25, 0.3], [10.0, 20.0, 5.0, 2.0, -1.2]])
    text = grasp_corners_text(g)
    corners = np.array([[float(v) for v in line.split()] for line in text.splitlines()]).reshape(-1, 4, 2)
    from jaxtog.geometry import corners_to_grasp
    np.testing.assert_allclose(corners_to_grasp(corners), written_grasps(g), atol=1e-9)
    np.testing.assert_allclose(written_grasps(g), g, atol=2e-3)


@pytest.fixture(scope="module")
def settled():
    rng = np.random.default_rng(3)
    spec, stats = build_scene(rng, ["hammer", "mug", "fruit", "box", "can"], SceneConfig(width=160, height=120),
                              n_objects=5)
    return spec, stats


def test_settled_scene_rests_on_the_table(settled):
    spec, stats = settled
    assert len(spec.objects) >= 3 and stats["settle_steps"] <= 600
    for o in spec.objects:
        lo, _ = aabb(o.world_geoms())
        assert -0.003 < lo[2] < 0.01, (o.category, lo[2])


def test_scene_json_rebuilds_the_same_physics_world(settled):
    spec, _ = settled
    spec2 = scene_from_json(__import__("json").loads(__import__("json").dumps(spec.to_json())))
    hook = '<body name="probe" pos="0 0 1"><geom name="probe" type="sphere" size="0.01"/></body>'
    model = mujoco.MjModel.from_xml_string(scene_mjcf(spec2, extra_worldbody=hook, render_assets=False))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert model.body("probe").id > 0
    for obj in object_primitives(spec2):
        for g in obj["geoms"]:
            gid = model.geom(g["name"]).id
            np.testing.assert_allclose(data.geom_xpos[gid], g["pos"], atol=1e-9)
            np.testing.assert_allclose(data.geom_xmat[gid].reshape(3, 3), g["xmat"], atol=1e-9)
    # A rebuilt scene is already at rest: a short simulation barely moves it.
    mujoco.mj_step(model, data, nstep=50)
    for o in spec2.objects:
        assert np.linalg.norm(data.xpos[model.body(f"obj{o.instance_id}").id] - o.pos) < 0.01


def test_view_render_lookup_maps_geom_tables_to_pixels():
    from sim.render import ViewRender
    rng = np.random.default_rng(0)
    seg_geom = np.array([-1, 4, -1, 0, 7, 2], np.int32)          # segment index -> geom id
    seg = rng.integers(0, len(seg_geom), (12, 16)).astype(np.uint8)
    table = rng.integers(0, 60000, 9).astype(np.uint16)             # per geom + 1 (0 = nothing)
    for s in (seg, seg.astype(np.int32)):                            # OpenCV LUT and numpy paths
        vr = ViewRender(np.zeros((12, 16, 3), np.uint8), np.zeros((12, 16), np.float32), s, seg_geom)
        np.testing.assert_array_equal(vr.geom, seg_geom[seg])
        got = vr.lookup(table)
        assert got.dtype == np.uint16
        np.testing.assert_array_equal(got, table[seg_geom[seg] + 1])


def test_metadata_rounding_equals_python_round():
    from sim.scene_encoding import round6
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-700, 700, 20000), rng.uniform(-0.5, 0.5, 20000),
                        (np.arange(-2000, 2000) + 0.5) / 1e6,        # exact decimal halves
                        [0.0, -0.0, 1e-7, -4.9999995e-7, 123.4564995, np.inf, 1e300]])
    got = round6(x.reshape(-1, 1))
    want = [[round(v, 6)] for v in x.tolist()]
    assert [repr(a) for (a,) in got] == [repr(b) for (b,) in want]


def test_thin_plates_edge_on_get_no_grasps_but_thick_bars_do():
    # Issue 5: 3 mm blades squeezed edge-on slip out of the pads in simulated trials.
    def bar(half_z):
        ga = geom_array(["box"], [(0.05, 0.012, half_z)], [(0, 0, half_z)], [(1, 0, 0, 0)])
        return object_grasps(ga, np.zeros(1, np.int64), 1, np.random.default_rng(0))
    assert len(bar(0.0016)) == 0
    thick = bar(0.005)
    assert len(thick) >= 5 and np.all(thick.top_z - thick.bottom_z >= GripperParams().min_thickness)


@pytest.mark.parametrize("name", ["bowl", "mug", "cup", "can"])
def test_chord_grasps_on_round_containers_stay_near_the_axis(name):
    p = GripperParams()
    n_body = 0
    for seed in range(3):
        obj, ga, part = _on_table(name, seed, xy=(0.1, -0.05))
        g = object_grasps(ga, part, 1, np.random.default_rng(seed), p)
        body = g.part == 0                          # the round body (not a mug's handle)
        rel = np.array([0.1, -0.05]) - g.centre[body, :2]
        offset = np.abs(rel[:, 0] * g.axis[body, 1] - rel[:, 1] * g.axis[body, 0])
        assert np.all(offset <= p.max_chord_offset + 1e-9), (name, seed, offset.max())
        n_body += int(body.sum())
    assert n_body >= 3, f"{name}: only {n_body} body grasps left"


def test_cans_weigh_like_hollow_cans():
    # Issue 5: solid cans of 0.35-1.9 kg slipped out of the gripper. MuJoCo sums the
    # geoms' masses (overlapping boxes included): density x box volume.
    for seed in range(16):
        geoms = [g for part in make_object("can", seed).parts for g in part.geoms]
        assert all(g.type == "box" for g in geoms)
        mass = sum(g.density * 8 * float(np.prod(g.size)) for g in geoms)
        assert 0.1 <= mass <= 0.4, (seed, mass)
