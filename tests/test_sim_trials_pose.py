"""Image grasp -> world grasp with a synthetic tilted camera, and dataset-backed trial building."""
from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from jaxtog.geometry import angle_difference
from sim import grasp_pose as gp

H, W = 120, 160
BOX_TOP = 0.05
BOX_HALF = (0.04, 0.03)          # the box's top face: |x| < 0.04, |y| < 0.03 around the origin


def _camera(polar_deg: float, azimuth_deg: float, dist: float = 0.5):
    """A pinhole camera looking at the origin from ``polar`` degrees off vertical."""
    phi, az = math.radians(polar_deg), math.radians(azimuth_deg)
    back = np.array([math.sin(phi) * math.cos(az), math.sin(phi) * math.sin(az), math.cos(phi)])
    up = np.array([-math.cos(phi) * math.cos(az), -math.cos(phi) * math.sin(az), math.sin(phi)])
    right = np.cross(up, back)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, -up, -back], axis=1)      # OpenCV: x right, y down, z forward
    T[:3, 3] = dist * back
    f = (H / 2) / math.tan(math.radians(45) / 2)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return K, T


def _depth(K, T):
    """z-depth of a scene with a box top at BOX_TOP over a table at z = 0 (no box sides:
    the cameras here see the top face wherever it is)."""
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    uv = np.stack([jj, ii], -1)
    on_top = gp.cast_to_height(uv, BOX_TOP, K, T)
    inside = (np.abs(on_top[..., 0]) < BOX_HALF[0]) & (np.abs(on_top[..., 1]) < BOX_HALF[1])
    pts = np.where(inside[..., None], on_top, gp.cast_to_height(uv, 0.0, K, T))
    cam = (pts - T[:3, 3]) @ T[:3, :3]
    return cam[..., 2].astype(np.float32)


@pytest.mark.parametrize("polar,azimuth", [(0.0, 0.0), (40.0, 30.0), (50.0, -120.0)])
def test_round_trip_tilted_camera(polar, azimuth):
    K, T = _camera(polar, azimuth)
    depth = _depth(K, T)
    pos, angle, opening, jaw = np.array([0.005, -0.004, BOX_TOP]), 0.6, 0.09, 0.02
    g = gp.world_grasp_to_image(pos, angle, opening, jaw, K, T)
    wg = gp.image_grasp_to_world(g, depth, K, T)
    assert wg.valid
    # depth pixels are 0.5 px apart: millimetre accuracy at this resolution
    np.testing.assert_allclose(wg.pos, pos, atol=2e-3)
    assert float(angle_difference(wg.angle, angle)) < math.radians(0.5)
    assert wg.opening == pytest.approx(opening, abs=2e-3)
    # the jaw edge is the one perspective foreshortens most: an image rectangle only
    # approximates the projected trapezoid (labels are drawn the same way)
    assert wg.jaw == pytest.approx(jaw, rel=0.3)


def test_angle_is_the_table_angle_not_the_image_angle():
    K, T = _camera(45.0, 0.0)
    depth = _depth(K, T)
    g = gp.world_grasp_to_image(np.array([0.0, 0.0, BOX_TOP]), math.pi / 4, 0.08, 0.02, K, T)
    assert float(angle_difference(g[4], math.pi / 4)) > math.radians(5)   # foreshortened on screen
    wg = gp.image_grasp_to_world(g, depth, K, T)
    assert float(angle_difference(wg.angle, math.pi / 4)) < math.radians(0.5)


def test_no_depth_is_invalid_not_a_crash():
    K, T = _camera(10.0, 0.0)
    wg = gp.image_grasp_to_world([80, 60, 30, 10, 0.2], np.zeros((H, W), np.float32), K, T)
    assert not wg.valid and "depth" in wg.reason
    assert not gp.image_grasp_to_world([np.nan, 60, 30, 10, 0.2], _depth(K, T), K, T).valid


def _same(a: gp.WorldGrasp, b: gp.WorldGrasp) -> bool:
    return (a.valid == b.valid and a.reason == b.reason and np.array_equal(a.pos, b.pos, equal_nan=True)
            and all(x == y or (x != x and y != y) for x, y in
                    [(a.angle, b.angle), (a.opening, b.opening), (a.jaw, b.jaw)]))


def test_many_grasps_at_once_equal_one_at_a_time():
    """The vectorised conversion gives each row exactly what that row alone gives, with
    rows of every outcome mixed: partly and wholly off the image, over no depth, NaN."""
    K, T = _camera(40.0, 30.0)
    depth = _depth(K, T)
    depth[:, :20] = 0.0                                   # a strip without readings
    rng = np.random.default_rng(0)
    good = np.stack([gp.world_grasp_to_image(np.array([x, y, BOX_TOP]), a, 0.06, 0.02, K, T)
                     for x, y, a in rng.uniform([-0.02, -0.015, -1.5], [0.02, 0.015, 1.5], (40, 3))])
    odd = np.array([[-50, -50, 20, 10, 0.3],      # off the image
                    [3, 60, 30, 10, 0.0],         # over the strip without depth
                    [5, 5, 40, 20, 1.0],          # partly off the image
                    [np.nan, 60, 30, 10, 0.2],
                    [80, 60, 0, 0, 0.0],          # zero size: one pixel read 77 times
                    [80, 60, 30, 10, np.inf]])
    rows = np.concatenate([good[:20], odd, good[20:]])
    many = gp.image_grasps_to_world(rows, depth, K, T, table_z=0.0)
    one = [gp.image_grasp_to_world(g, depth, K, T, table_z=0.0) for g in rows]
    assert len(many) == len(rows)
    assert all(_same(a, b) for a, b in zip(many, one))
    assert [w.valid for w in many[20:26]] == [False, False, True, False, True, False]
    assert "depth" in many[21].reason and "finite" in many[23].reason and "finite" in many[25].reason
    # reading the right pixels: the heights land on the box top, not the table
    assert all(abs(w.pos[2] - BOX_TOP) < 1e-3 for w in many[:20])
    with pytest.raises(ValueError, match=r"\[N, 5\]"):
        gp.image_grasps_to_world(np.zeros((3, 4)), depth, K, T)
    assert not gp.image_grasp_to_world([1.0, 2.0], depth, K, T).valid      # too few numbers


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One rendered scene (3 objects, top and oblique views) from sim.make_dataset."""
    from sim.make_dataset import DatasetConfig, generate
    root = tmp_path_factory.mktemp("simdata")
    try:
        generate(root, DatasetConfig(scenes=1, seed=3, max_objects=3), workers=1, progress=False,
                 reference=False)
    except Exception as e:  # noqa: BLE001 -- no GL context here
        pytest.skip(f"cannot render a scene on this machine: {e}")
    return root


def test_labels_of_a_generated_scene_map_back_to_their_3d_grasps(dataset):
    """Every top-view label maps back onto the generator's 3D grasp, and the trial
    builder turns the labels into runnable trials."""
    from sim import trial_data as td
    from sim import trials as tr
    imgs = [i for i in td.discover_images(dataset) if i.stem.endswith("_top")]
    assert imgs
    grasps, meta = td.read_labels(imgs[0])
    assert len(grasps) == len(meta) > 0
    grasps, meta = grasps[:12], meta[:12]            # each distinct world is one MuJoCo compile
    builder = td.TrialBuilder(tr.default_config())
    errs = []
    reqs = []
    for g, m in zip(grasps, meta):
        req = td.TrialRequest(imgs[0], int(m["instance_id"]), g)
        wg = builder.world_grasp(req)
        assert wg.valid
        c = np.asarray(m["world"]["centre"])
        errs.append(np.hypot(*(wg.pos[:2] - c[:2])))
        reqs.append(req)
    assert np.median(errs) < 0.003
    # the builder converts a view's requests in one call: the same as one at a time,
    # also with both views interleaved and a too-short grasp among them
    other = [i for i in td.discover_images(dataset) if i.stem.endswith("_oblique")][0]
    g2, m2 = td.read_labels(other)
    mixed = [x for pair in zip(reqs[:6], [td.TrialRequest(other, int(m["instance_id"]), g)
                                          for g, m in zip(g2[:6], m2[:6])]) for x in pair]
    mixed.append(td.TrialRequest(imgs[0], reqs[0].target, np.array([1.0, 2.0])))
    fresh = td.TrialBuilder(tr.default_config())
    assert all(_same(a, b) for a, b in zip(fresh.world_grasps(mixed), [fresh.world_grasp(r) for r in mixed]))
    assert not fresh.world_grasps(mixed)[-1].valid
    variants, batch, records, layout = builder.build(reqs)
    ran = [r for r in records if not r.skipped]
    assert batch is not None and len(batch) == len(ran) >= 1
    assert all(r.skipped.startswith("target rests") for r in records if r.skipped)
    # plans: the gripper starts above the scene and descends below the surface point
    assert np.all(batch.plan[:, 3] > batch.plan[:, 2])


def test_trial_build_bench_builds_and_dumps(dataset, tmp_path, capsys):
    """eval/bench_trial_build.py: the benchmark's draw built, timed and dumped for a bit-compare."""
    from eval import bench_trial_build as btb
    out = tmp_path / "b.npz"
    assert btb.main(["--data", str(dataset), "--split", "all", "--trials", "6", "--dump", str(out),
                     "--cpu-check", "3", "--cpu-procs", "0"]) == 0
    printed = capsys.readouterr().out
    assert "built 6 trials in 1 layout(s)" in printed and "CPU MuJoCo, 0 processes, 3 trials of " in printed
    dumped = np.load(out)
    assert dumped["0/plan"].shape[0] == len(dumped["0/target"]) >= 1 and "0/fields/geom_size" in dumped.files


def _fake_rows(requests, success):
    return [{"image": r.image.key, "target": r.target, "category": f"cat{r.target}", "skipped": "",
             "success": ok, "unstable": False, "info": r.info, "world": None,
             "touch_grasp": [0, 0], "touch_end": [0, 0] if ok else [-1, -1]} for r, ok in zip(requests, success)]


def test_ground_truth_source_counts_label_quality(dataset):
    import argparse
    from eval import sim_sources as ss
    from sim import trial_data as td
    imgs = td.discover_images(dataset)
    src = ss.GRASP_SOURCES["gt"](argparse.Namespace(gt_pose="image"))
    reqs = src.requests(imgs, 5, np.random.default_rng(0))
    assert len(reqs) == 5 and all(r.grasp is not None for r in reqs)
    text, summary = src.report(_fake_rows(reqs, [True, True, True, False, True]))
    assert summary["label_quality"] == pytest.approx(0.8)
    assert "4/5" in text and summary["failure_modes"]["slipped (touched, not held)"] == 1


class _StubPredictor:
    """Answers like GSMRPredictor.predict, one scripted top detection per call."""

    target_size = 96

    def __init__(self, answers):
        self.answers = list(answers)

    def predict(self, scene, target):
        assert scene.dtype == np.uint8 and target.shape == (96, 96, 3)
        box, grasp = self.answers.pop(0)
        out = {"boxes": np.zeros((4, 4), np.float32), "scores": np.zeros(4, np.float32),
               "grasps": np.zeros((4, 5), np.float32), "num_valid": 0}
        if box is not None:
            out["boxes"][0], out["scores"][0], out["grasps"][0], out["num_valid"] = box, 0.95, grasp, 1
        return out


def test_gsmr_source_matches_detections_and_counts_table_iii(dataset, monkeypatch):
    import argparse
    import jaxtog.predict as jp
    from eval import sim_sources as ss
    from sim import trial_data as td
    img = [i for i in td.discover_images(dataset) if i.stem.endswith("_top")][0]
    ids, boxes = ss.GSMRSource._instances(img)
    assert len(ids) >= 2
    grasp = np.array([100.0, 100.0, 40.0, 15.0, 0.3])
    # instance 0: found; instance 1: the top detection is instance 0 (false positive);
    # the rest: nothing detected
    answers = [(boxes[0], grasp), (boxes[0], grasp)] + [(None, None)] * (len(ids) - 2)
    seen = {}

    def from_workdir(cls, wd, **kw):
        seen.update(kw)
        return _StubPredictor(answers)
    monkeypatch.setattr(jp.GSMRPredictor, "from_workdir", classmethod(from_workdir))
    # every object of another category than instance 0's, so the instance and the category
    # readings agree
    import sim.scene as scene_mod
    real_load = scene_mod.load_scene

    def categories(first, rest):
        def load(path):
            spec = real_load(path)
            objs = [dataclasses.replace(o, category=first if o.instance_id == int(ids[0]) else rest)
                    for o in spec.objects]
            return dataclasses.replace(spec, objects=objs)
        return load
    monkeypatch.setattr(scene_mod, "load_scene", categories("mug", "bowl"))
    src = ss.GRASP_SOURCES["gsmr"](argparse.Namespace(workdir="unused", score_threshold=0.4))
    assert seen == {"score_threshold": 0.4}
    reqs = src.requests([img], 0, np.random.default_rng(0))
    assert [p["detected"] for p in src.presentations] == [True] + [False] * (len(ids) - 1)
    assert [p["false_positive"] for p in src.presentations] == [False, True] + [False] * (len(ids) - 2)
    assert [p["category_detected"] for p in src.presentations] == [True] + [False] * (len(ids) - 1)
    assert [p["category_false_positive"] for p in src.presentations] == [False, True] + [False] * (len(ids) - 2)
    assert len(reqs) == 1 and reqs[0].target == int(ids[0]) and reqs[0].info["exact"]
    np.testing.assert_allclose(reqs[0].grasp, grasp)
    text, summary = src.report(_fake_rows(reqs, [True]))
    tot = summary["total"]
    assert (tot["trials"], tot["detected"], tot["success"], tot["false_positives"]) == (len(ids), 1, 1, 1)
    assert (tot["category_detected"], tot["category_success"], tot["category_false_positives"]) == (1, 1, 1)
    assert "Table III" in text and "?" not in summary["per_category"]
    assert summary["presentations"][1]["matched"] == int(ids[0])

    # instances 0 and 1 of one category: presented instance 1, the top detection is instance 0
    # -- a false positive as the instance, a hit as the category, and its grasp is executed on
    # instance 0 (the object it found); success there counts only in the category columns
    answers[:] = [(boxes[0], grasp), (boxes[0], grasp)] + [(None, None)] * (len(ids) - 2)
    monkeypatch.setattr(scene_mod, "load_scene", categories("mug", "mug"))
    src = ss.GRASP_SOURCES["gsmr"](argparse.Namespace(workdir="unused", score_threshold=0.4))
    reqs = src.requests([img], 0, np.random.default_rng(0))
    assert [p["detected"] for p in src.presentations][:2] == [True, False]
    assert [p["category_detected"] for p in src.presentations][:2] == [True, True]
    assert [r.target for r in reqs] == [int(ids[0]), int(ids[0])]
    assert [r.info["exact"] for r in reqs] == [True, False]
    text, summary = src.report(_fake_rows(reqs, [False, True]))
    tot = summary["total"]
    assert (tot["detected"], tot["success"], tot["false_positives"]) == (1, 0, 1)
    assert (tot["category_detected"], tot["category_success"], tot["category_false_positives"]) == (2, 1, 0)
    assert "2/%d" % len(ids) in text and "1/2 (50.0 %)" in text


def test_cpu_backend_runs_the_whole_command_without_mjx(dataset, tmp_path):
    """--backend cpu: every trial in CPU MuJoCo, the same report and JSON as MJX mode."""
    import json
    from eval import sim_trials as st
    res = st.run(["--backend", "cpu", "--data", str(dataset), "--split", "all", "--trials", "4",
                   "--cpu-procs", "1", "--pictures", "0", "--out", str(tmp_path)])
    assert res["backend"] == "cpu" and res["cross_check"] is None
    ran = [r for r in res["trials"] if not r["skipped"]]
    assert ran and all(isinstance(r["success"], bool) for r in ran)
    s = res["summary"]
    assert s["stable_trials"] + s["unstable"] == len(ran)
    assert s["label_quality"] == pytest.approx(sum(r["success"] for r in ran if not r["unstable"])
                                               / s["stable_trials"])
    saved = json.loads((tmp_path / "sim_trials_gt.json").read_text())
    assert saved["backend"] == "cpu" and len(saved["trials"]) == len(res["trials"])



def test_the_results_json_is_written_before_the_pictures_are_drawn(dataset, tmp_path, monkeypatch):
    # an H200 run of 2026-12-23 lost its Table III JSON to a crash in the picture strip
    import json
    from eval import sim_trials as st

    def fail(*a, **k):
        assert (tmp_path / "sim_trials_gt.json").is_file()         # already written
        raise RuntimeError("picture strip failed")
    monkeypatch.setattr(st, "picture_strip", fail)
    with pytest.raises(RuntimeError, match="picture strip failed"):
        st.run(["--backend", "cpu", "--data", str(dataset), "--split", "all", "--trials", "2",
                "--cpu-procs", "1", "--pictures", "1", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "sim_trials_gt.json").read_text())
    assert saved["pictures"] == "not drawn yet" and saved["trials"]

def test_bucket_layouts_merges_the_cheapest_pair_first():
    """Costs (4 + 3 box + 1.5 capsule + 0.5 sphere slots): A 12 boxes 40, B 1 box 2 capsules
    10, C 1 sphere 4.5. Extra cost of a union x trials: A+B 1110, A+C 200, B+C 45 -> B, C."""
    from sim import trial_data as td
    from sim.trial_world import SlotLayout as L
    a, b, c = L(1, 12, 0, 0), L(1, 1, 2, 0), L(1, 0, 0, 1)
    assert td.layout_cost(a) == 40.0 and td.layout_cost(b) == 10.0 and td.layout_cost(c) == 4.5
    got = td.bucket_layouts({a: 40, b: 30, c: 5}, 2)
    assert got == {a: a, b: L(1, 1, 2, 1), c: L(1, 1, 2, 1)}
    assert set(td.bucket_layouts({a: 40, b: 30, c: 5}, 1).values()) == {L(1, 12, 2, 1)}
    assert td.bucket_layouts({a: 40, b: 30, c: 5}, 3) == {a: a, b: b, c: c}


def test_build_groups_covers_every_request_once_with_fitting_layouts(dataset):
    import argparse
    from eval import sim_sources as ss
    from sim import trial_data as td
    from sim import trials as tr
    imgs = td.discover_images(dataset)
    reqs = ss.GRASP_SOURCES["gt"](argparse.Namespace(gt_pose="image")).requests(imgs, 40, np.random.default_rng(1))
    builder = td.TrialBuilder(tr.default_config())
    groups = builder.build_groups(reqs, 3)
    assert 1 <= len(groups) <= 3
    assert sorted(i for g in groups for i in g.requests) == list(range(len(reqs)))
    for g in groups:
        assert [r.request for r in g.records] == [reqs[i] for i in g.requests]
        for v in g.variants:
            for o in v.objects:
                if o is not None and o.category != "parked":
                    assert sum(p.type == "box" for p in o.geoms) <= g.layout.boxes
                    assert sum(p.type == "capsule" for p in o.geoms) <= g.layout.capsules
    one = builder.build_groups(reqs, 1)
    assert len(one) == 1 and one[0].layout.boxes >= 12     # the old single padded template


def test_chunk_is_the_next_power_of_two_capped_on_the_cpu_backend():
    from eval import sim_trials as st
    assert st._chunk(3, 4096, 1) == 4 and st._chunk(1000, 4096, 1, "gpu") == 1024
    assert st._chunk(9000, 4096, 1) == 4096 and st._chunk(1, 4096, 8) == 8
    assert st._chunk(1000, 4096, 1, "cpu") == st.CPU_MAX_CHUNK == 256


def test_layout_groups_default_one_on_an_accelerator_four_on_the_cpu(monkeypatch):
    import jax
    from eval import sim_trials as st
    assert st.default_layout_groups("mjx") == 4 and st.default_layout_groups("cpu") == 4   # JAX CPU here
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert st.default_layout_groups("mjx") == 1 and st.default_layout_groups("cpu") == 4


def test_benchmark_runs_both_configurations_on_the_same_trials(dataset, tmp_path, monkeypatch, capsys):
    """--benchmark with a baseline: each configuration is timed (MJX timing replaced by a
    stub here: its compile is minutes on this CPU) and cross-checked in CPU MuJoCo on the
    same trials; the table has a column per configuration."""
    from eval import sim_trials as st
    from sim import trial_bench as tb
    seen = []

    def fake_time_groups(groups, cfg, repeats=2, max_chunk=None):
        seen.append((cfg.hold_s, [g.layout for g in groups], sum(len(g.batch) for g in groups if g.batch)))
        outs = [None if g.batch is None else
                {"success": np.ones(len(g.batch), bool), "unstable": np.zeros(len(g.batch), bool),
                 "lift": np.full(len(g.batch), 0.2), "rise": np.full(len(g.batch), 0.2),
                 "max_speed": np.ones(len(g.batch)), "touch_grasp": np.zeros((len(g.batch), 2), np.int32),
                 "touch_end": np.zeros((len(g.batch), 2), np.int32)} for g in groups]
        return {"trials_per_s": 1000.0, "first_call_s": 2.0, "seconds": 0.1, "outs": outs}

    monkeypatch.setattr(tb, "time_groups", fake_time_groups)
    monkeypatch.setattr(tb, "step_profile", lambda group, cfg: {"step": 2.0, "collision": 1.0})
    res = st.benchmark(st.parse_args(["--benchmark", "--profile-step", "--data", str(dataset), "--split", "all", "--batch", "6",
                                      "--batch-sweep", "4,6", "--layout-groups", "2", "--cpu-procs", "0",
                                      "--cpu-trials", "2", "--baseline-set", "hold_s=0.2", "--set", "hold_s=0.1",
                                      "--compare", "hold_s=0.15,physics.iterations=6",
                                      "--out", str(tmp_path), "--compile-cache", str(tmp_path / "cache")]))
    # new: batch 4 and 6 in one layout, then 6 grouped; baseline, compare1: the first size only
    # (a request whose target rests on another object is skipped: counts may fall short)
    assert [h for h, _, _ in seen] == [0.1, 0.1, 0.1, 0.2, 0.15]
    assert seen[0][2] == seen[3][2] == seen[4][2] <= 4 < seen[1][2] == seen[2][2] <= 6
    assert res["runs"]["compare1"]["set"] == ["hold_s=0.15", "physics.iterations=6"]
    assert len(seen[0][1]) == 1 and len(seen[2][1]) <= 2
    new, base = res["runs"]["new"], res["runs"]["baseline"]
    assert new["cpu_trials"] == 2 and base["cpu_trials"] == 2
    assert new["ratio"] == pytest.approx(1000.0 / new["cpu_trials_per_s"])
    assert 0.0 <= new["agreement"] <= 1.0 and new["success_rate_mjx"] == 1.0
    text = capsys.readouterr().out
    assert "| ratio MJX / CPU MuJoCo |" in text and "| new | baseline | compare1 | target |" in text
    assert (tmp_path / "sim_benchmark.json").is_file()
    # the one-step profile comes right after the new trial's MJX runs, before any CPU
    # cross-check, so a call cut off at its time limit still has it
    assert res["step_profile_ms"]["ms"] == {"step": 2.0, "collision": 1.0}
    assert text.index("one step of") < text.index("CPU MuJoCo")


def test_trial_overrides_go_through_the_shared_parser_and_fail_in_one_line(tmp_path, capsys):
    from eval import sim_trials as st
    from jaxtog.configs import ConfigError
    from sim import trials as tr
    base = tr.default_config()
    cfg = st.apply_overrides(base, ["physics.iterations=4", "gripper.grip_force=20", "lift=0.25",
                                    "gripper.palm_half=[0.01, 0.07, 0.01]"])
    assert (cfg.physics.iterations, cfg.gripper.grip_force, cfg.lift) == (4, 20.0, 0.25)
    assert cfg.gripper.palm_half == (0.01, 0.07, 0.01) and cfg.physics.solver == base.physics.solver
    for item, said in (("physics.nope=1", "no field 'nope'"), ("physics.iterations=abc", "must be an integer"),
                       ("layout.boxes=3", "physics.FIELD=VALUE or gripper.FIELD=VALUE"),
                       ("lift", "section.key=value")):
        with pytest.raises(ConfigError, match=re.escape(said)):
            st.apply_overrides(base, [item])
    # the command: one line naming the key, exit 2, before any data is looked for
    assert st.main(["--set", "physics.nope=1", "--data", str(tmp_path / "absent"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "physics.nope" in err[0] and err[0].startswith("python -m eval.sim_trials: ")
    # a missing dataset is one line naming the file, too
    assert st.main(["--data", str(tmp_path / "absent"), "--out", str(tmp_path), "--backend", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "absent" in err[0] and "validation_0.txt" in err[0]


def test_a_wrong_label_is_skipped_and_counted_a_wrong_scene_names_file_and_field(dataset, tmp_path):
    """The trial-side reader's rule (issue 12): a label whose 3D grasp has a zero opening,
    or whose rectangle is NaN, is left out with its record and counted; a scene file with a
    negative geom size, a depth image of another size than the camera's, or a grasp_meta
    file nested 50,000 deep is a DatasetError naming the file (and the field)."""
    import json
    import shutil

    import cv2
    from jaxtog.data.io import DatasetError
    from jaxtog.data.schema import SkipCounter
    from sim import trial_data as td
    from sim import trials as tr
    root = tmp_path / "d"
    shutil.copytree(dataset, root)
    img = [i for i in td.discover_images(root) if i.stem.endswith("_top")][0]
    grasps, meta = td.read_labels(img)
    meta_path, ann = img.path("grasp_meta", "json"), img.path("Annotations", "txt")
    doc = json.loads(meta_path.read_text())
    doc["grasps"][0]["world"]["opening"] = 0.0
    meta_path.write_text(json.dumps(doc))
    lines = ann.read_text().splitlines()
    lines[4] = "nan 1.0"                                   # the second rectangle's first corner
    ann.write_text("\n".join(lines) + "\n")
    skips = SkipCounter()
    g2, m2 = td.read_labels(img, skips)
    assert len(g2) == len(m2) == len(grasps) - 2 and skips.total == 2
    assert m2[0] == meta[2] and np.allclose(g2, grasps[2:])
    assert any("grasps[0].world.opening" in ex for ex in skips.examples.values())
    # a world grasp that is not finite never reaches a trial batch
    inf = td.gp.WorldGrasp(np.array([np.inf, 0.0, 0.0]), 0.0, 0.05, 0.02)
    bad = td.TrialRequest(img, int(m2[0]["instance_id"]), g2[0], inf)
    _, batch, records, _ = td.TrialBuilder(tr.default_config()).build([bad])
    assert batch is None and records[0].skipped == "world grasp is not finite"
    scene = img.path("scene", "json")
    doc = json.loads(scene.read_text())
    doc["objects"][0]["parts"][0]["geoms"][0]["size"][0] = -0.01
    scene.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match=re.escape(f"{scene}: objects[0].parts[0].geoms[0].size[0] must be")):
        td.read_labels(img)
    shutil.copy(dataset / scene.relative_to(root), scene)
    depth = img.path("depth", "png")
    cv2.imwrite(str(depth), np.zeros((100, 120), np.uint16))
    with pytest.raises(DatasetError, match=re.escape(f"{depth}: depth image is 100x120")):
        td.TrialBuilder(tr.default_config()).depth(img)
    meta_path.write_text('{"grasps": ' + "[" * 50000 + "]" * 50000 + "}")
    with pytest.raises(DatasetError, match=re.escape(f"{meta_path}: grasp_meta file is nested too deeply")):
        td.read_labels(img)


def test_picture_strip_rows_of_an_early_stopped_cpu_rerun_still_stack():
    # Seen on an H200 (2026-12-23): a trial stable in MJX went unstable in its CPU re-run, so
    # its row had 3 frames and the next 5; np.concatenate raised after Table III was printed
    # and before its JSON was written.
    from eval.sim_trials import strip_row
    names = ["start", "closed", "lifted", "end"]
    red = np.zeros((24, 32, 3), np.uint8)
    red[..., 0] = 255                                       # RGB red
    full = strip_row([red] * 4, names, size=(24, 32))
    short = strip_row([red] * 2, names, size=(24, 32))
    assert full.shape == short.shape == (24, 4 * 32, 3)
    assert np.concatenate([full, short], axis=0).shape == (48, 128, 3)
    assert short[2, 2].tolist() == [0, 0, 255]              # drawn frame, now BGR
    assert short[2, 2 * 32 + 2].tolist() == [64, 64, 64]    # missing frame: grey
    assert strip_row([], names, size=(24, 32)).shape == (24, 128, 3)
