"""sim.composite: pasted UMD_i objects on procedural tables, read back as OCID-grasp."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxtog.data.io import DatasetError
from jaxtog.data.ocid import OCIDGrasp, read_class_names
from sim import composite
from sim.composite import CompositeConfig, load_crops, occlusion_ok, paste, transform_object
from reader_fixtures import write_umd_i_object as _write_object
from test_data_umd_i import UMD_I

# bowl, knife, mug, turner (= spatula) are in the synthetic world; pot, shears are not.
CATEGORIES = ("bowl", "knife", "mug", "pot", "shears", "turner")
IN_SYNTHETIC = {"bowl": True, "knife": True, "mug": True, "pot": False, "shears": False, "turner": True}


# A small, crowded table so that objects overlap and the occlusion rule is exercised.
CROWDED = ["--scenes", "3", "--width", "200", "--height", "150", "--long-side", "40,70"]


def _fake_umd_i(root: Path) -> Path:
    """Six one-object categories; each crop a distinct colour gradient (the reader's
    fixture writes the 20x20 mask; the colour is rewritten so the crops differ)."""
    for k, cat in enumerate(CATEGORIES):
        folder = root / "dataset" / f"{cat}_01"
        _write_object(folder)
        yy, xx = np.mgrid[0:48, 0:64]
        rgb = np.stack([30 * k + xx, 200 - 20 * k + 0 * xx, 40 + 2 * yy], -1).clip(0, 255).astype(np.uint8)
        cv2.imwrite(str(next(folder.glob("*_rgb.jpg"))), rgb[..., ::-1])
    return root


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    base = tmp_path_factory.mktemp("composite")
    umd = _fake_umd_i(base / "umd")
    assert composite.main(CROWDED + ["--umd", str(umd), "--seed", "0", "--out", str(base / "a")]) == 0
    return base, umd


# ----------------------------------------------------------------------- one placement
def test_known_transform_paste_and_occlusion():
    yy, xx = np.mgrid[0:48, 0:64]
    rgb = np.stack([xx * 3, yy * 5, (xx + yy) % 256], -1).astype(np.uint8)
    mask = np.zeros((48, 64), bool)
    mask[10:30, 20:40] = True                                  # box (20, 10, 40, 30)
    prgb, pmask = transform_object(rgb, mask, (20, 10, 40, 30), 1.0, 0.0)
    assert pmask.shape == (20, 20) and pmask.all()
    np.testing.assert_array_equal(prgb, rgb[10:30, 20:40])     # scale 1, angle 0: exact copy
    canvas = np.zeros((100, 120, 3), np.uint8)
    inst = np.zeros((100, 120), np.uint8)
    paste(canvas, inst, prgb, pmask, 50, 30, 1)
    expect = np.zeros((100, 120), np.uint8)
    expect[30:50, 50:70] = 1
    np.testing.assert_array_equal(inst, expect)
    np.testing.assert_array_equal(canvas[30:50, 50:70], rgb[10:30, 20:40])
    assert not canvas[inst == 0].any()
    # A 10x10 object over the first one's corner hides exactly 100 of its 400 pixels.
    small = np.ones((10, 10), bool)
    assert not occlusion_ok(inst, [400], small, 60, 40, max_occlusion=0.2)    # 300 < 320
    assert occlusion_ok(inst, [400], small, 60, 40, max_occlusion=0.25)       # 300 >= 300
    paste(canvas, inst, np.full((10, 10, 3), 7, np.uint8), small, 60, 40, 2)
    assert (inst == 1).sum() == 300 and (inst == 2).sum() == 100
    assert (inst[40:50, 60:70] == 2).all() and (canvas[40:50, 60:70] == 7).all()


def test_transform_rotation_flip_and_scale():
    yy, xx = np.mgrid[0:48, 0:64]
    rgb = np.stack([xx * 3, yy * 5, 0 * xx + 9], -1).astype(np.uint8)
    mask = np.zeros((48, 64), bool)
    mask[10:20, 20:40] = True                                  # 20 wide, 10 tall
    prgb, pmask = transform_object(rgb, mask, (20, 10, 40, 20), 1.0, 90.0)
    assert pmask.shape == (20, 10) and pmask.all()            # a quarter turn: 10 wide, 20 tall
    assert np.abs(prgb.astype(int) - np.rot90(rgb[10:20, 20:40])).max() <= 1   # counter-clockwise
    prgb, pmask = transform_object(rgb, mask, (20, 10, 40, 20), 1.0, 0.0, flip=True)
    np.testing.assert_array_equal(prgb, rgb[10:20, 20:40][:, ::-1])
    _, pmask = transform_object(rgb, mask, (20, 10, 40, 20), 0.5, 0.0)
    assert pmask.shape == (5, 10) and pmask.all()             # area resize of an aligned box
    _, pmask = transform_object(rgb, mask, (20, 10, 40, 20), 2.0, 0.0)
    assert pmask.shape == (20, 40) and pmask.all()


# ----------------------------------------------------------------------- the writer
def test_layout_masks_categories_overlap(written):
    base, umd = written
    out = base / "a"
    reader = OCIDGrasp(out, "test_0")                          # the default reader, depth included
    assert len(reader) == 3 and not (out / "data_split" / "training_0.txt").exists()
    names = read_class_names(out / "class_names.txt")
    assert names == ("background",) + CATEGORIES
    meta = json.loads((out / "composite.json").read_text())
    assert meta["test_only"] is True and "never train" in meta["note"].lower()
    assert meta["seed"] == 0 and meta["umd_i"] == str(umd.resolve())
    assert {c["name"]: c["in_synthetic"] for c in meta["categories"]} == IN_SYNTHETIC
    assert next(c for c in meta["categories"] if c["name"] == "turner")["synthetic_name"] == "spatula"
    crops = {c.name: c for c in load_crops(umd)}
    max_occ = meta["max_occlusion"]
    total, occluded = 0, 0
    for i in range(len(reader)):
        s = reader[i]
        rec = json.loads((out / "scenes" / f"{i:06d}" / "composite" / f"{i:06d}.json").read_text())
        n = s.num_instances
        total += n
        assert 2 <= n <= 6 and n == len(rec["objects"])
        assert s.grasps.shape == (n, 0, 5) and not s.depth.any()
        assert s.meta["instance_ids"].tolist() == list(range(1, n + 1))
        assert s.category_names == [o["category"] for o in rec["objects"]]
        assert s.category_names == [o["source"].split("_")[0] for o in rec["objects"]]
        assert len(set(s.category_names)) == n                 # distinct categories per scene
        assert s.category_ids.tolist() == [names.index(c) for c in s.category_names]
        # Re-paste every object from its record: the written masks are its visible pixels.
        inst = np.zeros(s.image.shape[:2], np.uint8)
        pasted = []
        for o in rec["objects"]:
            c = crops[o["source"]]
            prgb, pmask = transform_object(c.rgb, c.mask, c.box, o["scale"], o["angle_deg"], o["flip"])
            assert list(pmask.shape[::-1]) == o["patch_size"]
            (x0, y0), (ph, pw) = o["offset"], pmask.shape
            inst[y0:y0 + ph, x0:x0 + pw][pmask] = o["instance_id"]    # later on top
            pasted.append(int(pmask.sum()))
        for k in range(n):
            np.testing.assert_array_equal(s.masks[k], inst == k + 1)
            assert rec["objects"][k]["pasted_pixels"] == pasted[k]
            assert s.masks[k].sum() >= (1 - max_occ) * pasted[k]   # the occlusion limit
            occluded += int(s.masks[k].sum() < pasted[k])
        assert s.image.shape == (150, 200, 3)
        assert s.image.std() > 3                                   # a textured table, not flat
    assert occluded >= 2                                           # the limit was tested
    assert total == meta["instances"] == sum(c["instances"] for c in meta["categories"])


def test_same_seed_same_bytes_other_seed_differs(written):
    base, umd = written
    args = CROWDED + ["--umd", str(umd)]
    assert composite.main(args + ["--seed", "0", "--out", str(base / "b")]) == 0
    assert composite.main(args + ["--seed", "1", "--out", str(base / "c")]) == 0
    a, b, c = _files(base / "a"), _files(base / "b"), _files(base / "c")
    assert a == b
    rgb = [k for k in a if "/rgb/" in k]
    assert len(rgb) == 3 and all(a[k] != c[k] for k in rgb)
    assert a["composite.json"] != c["composite.json"]


def test_bad_input_names_the_file(tmp_path, capsys, written):
    base, umd = written
    assert composite.main(["--umd", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert composite.main(["--umd", str(umd), "--out", str(base / "a")]) == 2   # not empty
    assert "not an empty folder" in capsys.readouterr().err
    broken = _fake_umd_i(tmp_path / "umd")
    next((broken / "dataset" / "knife_01").glob("*_mask.jpg")).unlink()
    with pytest.raises(FileNotFoundError, match=r"knife_01: missing \*_mask.jpg"):
        composite.write_composites(broken, tmp_path / "o", CompositeConfig(scenes=1))
    assert composite.main(["--umd", str(broken), "--out", str(tmp_path / "o")]) == 2
    assert "knife_01: missing *_mask.jpg" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    unreadable = _fake_umd_i(tmp_path / "umd2")
    rgb = next((unreadable / "dataset" / "mug_01").glob("*_rgb.jpg"))
    rgb.write_bytes(rgb.read_bytes()[:20])
    with pytest.raises(DatasetError, match=r"mug_01_00000001_rgb.jpg: cannot decode colour image"):
        composite.write_composites(unreadable, tmp_path / "o", CompositeConfig(scenes=1))


def test_real_umd_i_two_scenes(tmp_path):
    if not (UMD_I / "dataset").is_dir():
        pytest.skip(f"UMD_i not found at {UMD_I.resolve()}")
    meta = composite.write_composites(UMD_I, tmp_path / "c", CompositeConfig(scenes=2, seed=3))
    assert len(meta["categories"]) == 16 and meta["objects_left_out"] == 0
    inside = {c["name"] for c in meta["categories"] if c["in_synthetic"]}
    assert inside == {"bowl", "cup", "hammer", "knife", "ladle", "mallet", "mug", "scissors", "scoop",
                      "spoon", "trowel", "turner"}
    reader = OCIDGrasp(tmp_path / "c", "test_0", load_depth=False)
    s = reader[0]
    assert s.image.shape == (480, 640, 3) and 2 <= s.num_instances <= 6
    sheet = composite.contact_sheet(tmp_path / "c", tmp_path / "sheet.png")
    assert cv2.imread(str(sheet)).shape[1] > 600
