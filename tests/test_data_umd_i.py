"""UMD_i reader: the real 94 objects, and broken fixture folders."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxtog.affordances import AFFORDANCES, NUM_AFFORDANCES
from jaxtog.data import io
from jaxtog.data.umd_i import (UMD_I_AFFORDANCE_CLASSES, UMD_I_CLASS_AFFORDANCES, affordance_classes,
                               class_affordance_differences, class_affordances_from_labels,
                               load_umd_i, load_umd_i_object)
from reader_fixtures import write_umd_i_object as _write_object

UMD_I = Path(__file__).resolve().parents[1] / ".." / "shared" / "datasets" / "UMD_i"


@pytest.fixture(scope="module")
def umd_i():
    if not (UMD_I / "dataset").is_dir():
        pytest.skip(f"UMD_i not found at {UMD_I.resolve()}")
    return load_umd_i(UMD_I)


def test_all_94_objects_with_masks_and_all_7_affordances(umd_i):
    assert len(umd_i) == 94
    cats = sorted({s.category_names[0] for s in umd_i})
    assert len(cats) == 16
    present = np.zeros(NUM_AFFORDANCES, bool)
    for s in umd_i:
        s.validate(s.meta["path"])
        h, w = s.height, s.width
        assert s.masks.shape == (1, h, w) and s.masks.sum() > 500
        assert s.affordance_masks.shape == (14, h, w) and s.affordance_masks.dtype == bool
        assert not s.affordance_masks[7:].any()
        assert s.depth.dtype == np.float32 and 0.3 < np.median(s.depth[s.masks[0]]) < 2.0  # metres
        assert s.grasps.shape == (1, 0, 5)
        assert s.category_ids[0] == cats.index(s.category_names[0])
        x1, y1, x2, y2 = s.boxes[0]
        ys, xs = np.nonzero(s.masks[0])
        assert (x1, y1, x2, y2) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        present |= s.affordance_masks.reshape(14, -1).any(1)
    assert present[:7].all() and not present[7:].any()
    knife = next(s for s in umd_i if s.meta["name"] == "knife_10")
    assert knife.meta["category"] == "knife"
    assert set(a for a, on in zip(AFFORDANCES, knife.affordance_masks.reshape(14, -1).any(1)) if on) == {"grasp", "cut"}
    # Affordance parts lie on the object (the jpeg mask edge may lose a few pixels).
    off = sum(int((s.affordance_masks.any(0) & ~s.masks[0]).sum()) for s in umd_i)
    on = sum(int(s.affordance_masks.any(0).sum()) for s in umd_i)
    assert off < 0.02 * on


def test_class_affordance_lists(umd_i):
    assert UMD_I_CLASS_AFFORDANCES["mug"] == ("grasp", "contain", "wrap-grasp")
    assert UMD_I_CLASS_AFFORDANCES["bowl"] == ("contain",)
    assert len(UMD_I_CLASS_AFFORDANCES) == 16
    assert affordance_classes(UMD_I_CLASS_AFFORDANCES)["cut"] == ("knife", "scissors", "shears")
    assert sorted(affordance_classes(UMD_I_CLASS_AFFORDANCES)["grasp"]) == sorted(UMD_I_AFFORDANCE_CLASSES["grasp"])
    labels = class_affordances_from_labels(umd_i)
    assert labels["knife"] == ("grasp", "cut")
    # The one disagreement: the README says ladles scoop, their labels say contain.
    assert class_affordance_differences(umd_i) == {"ladle": {"readme_only": ("scoop",), "labels_only": ("contain",)}}


def test_fixture_object(tmp_path):
    _write_object(tmp_path / "dataset" / "knife_01")
    _write_object(tmp_path / "dataset" / "bowl_02")
    (tmp_path / "dataset" / "notes").mkdir()                 # foreign folders are ignored
    samples = load_umd_i(tmp_path)
    assert [s.meta["name"] for s in samples] == ["bowl_02", "knife_01"]
    s = samples[1]
    assert s.category_ids.tolist() == [1] and s.category_names == ["knife"]
    assert s.image[0, 0].tolist()[0] > 150 and s.image[0, 0, 2] < 50   # RGB order
    assert s.boxes[0].tolist() == [20, 10, 40, 30]
    np.testing.assert_allclose(s.depth, 0.75)
    assert s.affordance_masks[0].sum() == 200 and s.affordance_masks[1].sum() == 200
    assert not s.affordance_masks[2:].any()


@pytest.mark.parametrize("kwargs, match, exc", [
    (dict(skip=("rgb.jpg",)), r"knife_01: missing \*_rgb.jpg", FileNotFoundError),
    (dict(mask_size=(40, 64)), r"_mask.jpg: mask is 40x64 \(HxW\), the image is 48x64", ValueError),
    (dict(rank_shape=(48, 64, 5)), r"_label_rank.npy: label_rank has shape \(48, 64, 5\)", ValueError),
])
def test_broken_object(tmp_path, kwargs, match, exc):
    _write_object(tmp_path / "knife_01", **kwargs)
    with pytest.raises(exc, match=match):
        load_umd_i_object(tmp_path / "knife_01")


def test_truncated_image(tmp_path):
    _write_object(tmp_path / "knife_01")
    rgb = next((tmp_path / "knife_01").glob("*_rgb.jpg"))
    rgb.write_bytes(rgb.read_bytes()[:20])
    with pytest.raises(io.DatasetError, match="_rgb.jpg: cannot decode colour image"):
        load_umd_i_object(tmp_path / "knife_01")


@pytest.mark.parametrize("rank, match", [
    (np.zeros((48, 64, 7), dtype=[("a", "u1"), ("b", "f4")]), r"label_rank has dtype \["),   # was a TypeError
    (np.full((48, 64, 7), np.nan), r"label_rank has NaN/inf or fractional values"),
    (np.full((48, 64, 7), -1, np.int8), r"label_rank ids span -1..-1, expected 0..255"),
])
def test_label_rank_must_hold_integer_ranks(tmp_path, rank, match):
    _write_object(tmp_path / "knife_01")
    np.save(next((tmp_path / "knife_01").glob("*_label_rank.npy")), rank)
    with pytest.raises(io.DatasetError, match="_label_rank.npy: " + match):
        load_umd_i_object(tmp_path / "knife_01")


def test_empty_mask_or_missing_file_is_an_error_naming_it(tmp_path):
    _write_object(tmp_path / "knife_01")
    cv2.imwrite(str(next((tmp_path / "knife_01").glob("*_mask.jpg"))), np.zeros((48, 64), np.uint8))
    with pytest.raises(io.DatasetError, match=r"knife_01_00000001_mask.jpg: object mask is empty"):
        load_umd_i_object(tmp_path / "knife_01")
    next((tmp_path / "knife_01").glob("*_depth.png")).unlink()
    with pytest.raises(io.MissingFileError, match=r"missing \*_depth.png \(.*knife_01_00000001_depth.png\)"):
        load_umd_i_object(tmp_path / "knife_01")
