"""Synthetic dataset end to end: render, write, read back with the OCID reader.

Renders with MuJoCo's offscreen GL (MUJOCO_GL, egl by default); skipped with the reason
when no GL context can be made. Scenes are 320x240 to stay fast on CI's CPU renderer.
"""
import json
import os
import shutil

import numpy as np
import pytest

from sim import make_dataset as md

CFG = md.DatasetConfig(scenes=3, seed=5, views=("top", "oblique"), max_objects=4, width=320, height=240,
                       instances=4)


def _gl_or_skip():
    try:
        from sim.render import SceneRenderer
        r = SceneRenderer(CFG.width, CFG.height)
    except Exception as e:  # no EGL/OSMesa here
        pytest.skip(f"no offscreen OpenGL (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'egl')}): {e}")
    return r


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    _gl_or_skip().close()
    root = tmp_path_factory.mktemp("syn") / "data"
    md.generate(root, CFG, workers=1, progress=False)
    return root


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_ocid_reader_loads_everything_without_skips(dataset):
    from jaxtog.data.ocid import OCIDGrasp
    assert (dataset / "COMPLETE").is_file()
    for split in ("training_0", "validation_0", "objectwise_training_0", "objectwise_validation_0"):
        lines = (dataset / "data_split" / f"{split}.txt").read_text().split()
        reader = OCIDGrasp(dataset, split)
        assert len(reader) == len(lines)
        for i in range(len(reader)):
            s = reader[i]
            assert s.image.shape == (CFG.height, CFG.width, 3) and s.num_instances >= 1
            assert s.grasp_valid.sum() >= 1
        assert reader.skips.total == 0, reader.report()
    n_img = CFG.scenes * len(CFG.views)
    both = [(dataset / "data_split" / f"{s}_0.txt").read_text().split() for s in ("training", "validation")]
    assert sorted(both[0] + both[1]) == sorted(set(both[0] + both[1])) and len(both[0] + both[1]) == n_img


def test_every_label_is_honest_and_matches_its_metadata(dataset):
    from jaxtog.data.ocid import OCIDGrasp
    from sim.label_images import check_grasps
    reader = OCIDGrasp(dataset, None, grasp_source="all")
    total = 0
    for i in range(len(reader)):
        s = reader[i]
        p = reader.paths(i)
        inst = np.asarray(__import__("cv2").imread(str(p["instances"]), -1))
        meta = json.loads((p["sequence"] / "grasp_meta" / f"{p['rgb'].stem}.json").read_text())["grasps"]
        ids = s.meta["instance_ids"]
        for j, k in enumerate(ids):
            g = s.grasps[j][s.grasp_valid[j]]
            assert check_grasps(g, inst, int(k)).all()
            mine = np.array([m["rect"] for m in meta if m["instance_id"] == k]).reshape(-1, 5)
            np.testing.assert_allclose(np.sort(g[:, 0]), np.sort(mine[:, 0]), atol=1e-3)
            total += len(g)
        assert len(meta) == sum(int(v.sum()) for v in s.grasp_valid)
        for m in meta:
            assert m["affordances"] and m["part"] and m["world"]["opening"] <= 0.085 + 1e-9
    assert total >= 20


def test_masks_agree_with_depth_and_camera(dataset):
    from jaxtog.data.io import read_depth_mm, read_label_image
    from sim.scene import load_scene
    for seq in sorted((dataset / "scenes").iterdir()):
        for js in sorted((seq / "scene").glob("*.json")):
            spec = load_scene(js)
            cam = spec.camera
            depth = read_depth_mm(seq / "depth" / f"{js.stem}.png")
            inst = read_label_image(seq / "seg_mask_instances_combi" / f"{js.stem}.png")
            # Back-project every pixel with K and world_T_cam onto the table plane z = 0.
            h, w = depth.shape
            xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            k = cam.K
            rays = np.stack([(xs - k[0, 2]) / k[0, 0], (ys - k[1, 2]) / k[1, 1], np.ones_like(xs)], -1)
            t = cam.world_T_cam
            dirs_w = rays @ t[:3, :3].T
            plane_depth = -t[2, 3] / dirs_w[..., 2]            # z-depth where the ray meets z = 0
            hit = t[:3, 3] + dirs_w * plane_depth[..., None]
            on_table = np.all(np.abs(hit[..., :2]) < np.array(spec.table_half[:2]) - 0.01, axis=-1)
            table = (inst == 0) & (depth > 0) & (plane_depth > 0) & on_table
            obj = inst > 0
            assert obj.sum() > 100 and table.sum() > 1000
            np.testing.assert_allclose(depth[table], plane_depth[table], atol=0.004)
            # Objects are never below the table and mostly well above it (mm depth steps).
            above = plane_depth[obj] - depth[obj]
            assert above.min() > -0.002 and np.median(above) > 0.003
            assert np.all(depth[obj] > 0.2)
            # Each object's visible pixels back-project into its own bounding box.
            pts = (rays * depth[..., None]) @ t[:3, :3].T + t[:3, 3]
            from sim.objects.primitives import aabb
            for o in spec.objects:
                m = inst == o.instance_id
                if m.sum() < 20:
                    continue
                lo, hi = aabb(o.world_geoms())
                inside = np.all((pts[m] > lo - 0.004) & (pts[m] < hi + 0.004), axis=1)
                assert inside.mean() > 0.97, (js.name, o.category, inside.mean())


def test_parts_and_affordance_masks_follow_the_instances(dataset):
    from jaxtog.affordances import affordance_id
    from jaxtog.data.io import read_label_image
    from sim.scene import load_scene
    seq = sorted((dataset / "scenes").iterdir())[0]
    for js in sorted((seq / "scene").glob("*.json")):
        spec = load_scene(js)
        inst = read_label_image(seq / "seg_mask_instances_combi" / f"{js.stem}.png")
        parts = read_label_image(seq / "parts" / f"{js.stem}.png")
        aff = read_label_image(seq / "affordance" / f"{js.stem}.png")
        np.testing.assert_array_equal(parts // 32, inst)
        np.testing.assert_array_equal(aff > 0, inst > 0)
        for o in spec.objects:
            for pi, p in enumerate(o.parts):
                m = parts == o.instance_id * 32 + pi + 1
                want = sum(1 << (affordance_id(a) - 1) for a in p["affordances"])
                assert np.all(aff[m] == want)


def test_object_wise_split_shares_no_category(dataset):
    from jaxtog.data.ocid import OCIDGrasp
    cats = {}
    for split in ("objectwise_training_0", "objectwise_validation_0"):
        r = OCIDGrasp(dataset, split)
        cats[split] = {c for i in range(len(r)) for c in r.image_categories(i)}
    assert not cats["objectwise_training_0"] & cats["objectwise_validation_0"]
    meta = json.loads((dataset / "data_split" / "objectwise_categories.json").read_text())
    assert not set(meta["train"]) & set(meta["held_out"]) and len(meta["train"]) + len(meta["held_out"]) >= 20
    assert cats["objectwise_validation_0"] <= set(meta["held_out_ids"])


def test_same_seed_same_bytes_and_resume(dataset, tmp_path):
    # Regenerate one scene from scratch: identical bytes.
    from sim.render import SceneRenderer
    before = _files(dataset / "scenes" / "000001")
    with SceneRenderer(CFG.width, CFG.height) as r:
        files, _ = md.render_scene(CFG, 1, r)
    assert {k: v for k, v in files.items()} == before
    # Resume: a half-written and a missing scene are redone, the rest kept.
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    shutil.rmtree(copy / "scenes" / "000002")
    (copy / "scenes" / ".tmp-000002-123").mkdir()
    (copy / "COMPLETE").unlink()
    mtime = (copy / "scenes" / "000000" / "labels.txt").stat().st_mtime_ns
    res = md.generate(copy, CFG, workers=1, progress=False)
    assert res["generated"] == 1
    assert (copy / "scenes" / "000000" / "labels.txt").stat().st_mtime_ns == mtime
    assert _files(copy) == _files(dataset)
    with pytest.raises(ValueError, match="other settings"):
        md.generate(copy, md.DatasetConfig(**{**CFG.to_json(), "views": ("top",), "seed": 6}), workers=1,
                    progress=False)
    # ... nor into another version's files (older labels), whatever the settings.
    meta = json.loads((copy / "dataset.json").read_text())
    (copy / "dataset.json").write_text(json.dumps({**meta, "version": "1"}))
    with pytest.raises(ValueError, match=r"version '1' \(.*dataset.json\)"):
        md.generate(copy, CFG, workers=1, progress=False)


def test_reference_database_loads(dataset):
    from jaxtog.database import load_database
    from sim.objects import CATEGORIES
    db = load_database(dataset / "reference" / "database.json")
    assert list(db.objects) == list(CATEGORIES)
    tasks = {name: str(t.constraint) for name, t in db.tasks.items()}
    assert tasks["handover"] == "NOT grasp" and tasks["transport"] == "" and tasks["hammering"] == "grasp"
    assert tasks["scooping"] == "NOT scoop" and tasks["screwing"] == "NOT screw" and tasks["writing"] == "grasp"
    for o in db.objects.values():
        assert o.mask.sum() > 200
        for a, m in o.parts.items():
            assert not np.any(m & ~o.mask)


def test_default_dataset_builds_once_then_reuses(dataset, tmp_path, monkeypatch):
    from sim import default_data
    calls = []
    real = md.generate

    def tiny(path, cfg, **kw):
        calls.append(cfg)
        return real(path, md.DatasetConfig(**{**CFG.to_json(), "scenes": 1, "views": ("top",)}), workers=1,
                    progress=False, reference=False)
    monkeypatch.setattr(md, "generate", tiny)
    monkeypatch.setenv("JAXTOG_CACHE", str(tmp_path / "cache"))
    p = default_data.default_dataset(scenes=1, seed=3)
    assert p == tmp_path / "cache" / f"synthetic-v{md.VERSION}-1-3" and (p / "COMPLETE").is_file()
    assert default_data.default_dataset(scenes=1, seed=3) == p and len(calls) == 1


def test_worker_processes_write_the_same_scenes(dataset, tmp_path):
    cfg = md.DatasetConfig(**{**CFG.to_json(), "scenes": 2})
    md.generate(tmp_path / "mp", cfg, workers=2, progress=False, reference=False)
    for i in range(2):
        seq = f"scenes/{i:06d}"
        assert _files(tmp_path / "mp" / seq) == _files(dataset / seq)


def test_benchmark_flag_points_to_sim_bench(capsys):
    """``python -m sim.bench`` is the benchmark's one entry point: make_dataset only names it."""
    assert md.main(["--benchmark", "--scenes", "7", "--workers", "3"]) == 2
    err = capsys.readouterr().err
    assert "python -m sim.bench --scenes 7 --workers 3" in err
