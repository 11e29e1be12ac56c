"""OCID-grasp reader on hand-written fixture trees in the real layout, broken ones included."""
import math

import cv2
import numpy as np
import pytest

from jaxtog.data import io
from jaxtog.data.ocid import (OCID_CLASSES, OCIDGrasp, object_wise_split, read_split,
                              write_class_names, write_ocid_image)

from reader_fixtures import H, W, OCID_SEQ as SEQ, ocid_instances as _instances
from reader_fixtures import rect as _rect, write_ocid_tree as _write_tree


@pytest.fixture()
def tree(tmp_path):
    _write_tree(tmp_path)
    return tmp_path


def test_reads_layout_and_assigns_grasps_by_mask(tree):
    ds = OCIDGrasp(tree, "training_0")
    assert len(ds) == 2
    s = ds[0]
    assert s.image.shape == (H, W, 3) and s.image[0, 0].tolist() == [0, 0, 255]
    np.testing.assert_allclose(s.depth, 1.234)
    assert s.category_ids.tolist() == [2, 8, 2]
    assert s.category_names == ["ball", "coffee_mug", "ball"]
    assert s.boxes.tolist() == [[5, 5, 25, 20], [30, 25, 60, 45], [40, 5, 60, 15]]
    assert s.masks.shape == (3, H, W) and s.masks[0].sum() == 15 * 20
    assert s.grasp_valid.sum(1).tolist() == [1, 1, 1]
    np.testing.assert_allclose(s.grasps[0, 0], [15, 14, 10, 4, 0], atol=1e-5)
    x, y, w, h, t = s.grasps[2, 0]
    assert (x, y, w, h) == pytest.approx((48, 10, 8, 4)) and t == pytest.approx(-math.pi / 2)
    assert s.grasps[1, 0, :3] == pytest.approx([43, 37, math.hypot(10, 10)], abs=1e-4)
    assert s.meta["sequence"] == SEQ and s.meta["image_name"] == "result_a.png"
    # NaN rectangle skipped, rest of the file still read; background and wrong-class grasps counted.
    assert ds.skips.counts == {"rectangle with NaN/inf": 1, "grasp centre in no instance of its class": 2}
    assert "result_a.txt:5" in ds.skips.examples["rectangle with NaN/inf"]
    ds[0]
    assert ds.skips.total == 3                              # an image counts once


def test_fallback_to_annotations_and_all_source(tree):
    ds = OCIDGrasp(tree, "training_0")
    s = ds[1]                                                # result_b has no per-class folder
    assert s.grasp_valid.sum(1).tolist() == [1, 1, 1]
    assert ds.skips.counts == {"rectangle with NaN/inf": 1, "grasp centre in no instance": 1}
    assert any("Annotations_per_class" in r for r in ds.notes.counts)
    every = OCIDGrasp(tree, "training_0", grasp_source="all", load_depth=False)[0]
    assert every.depth is None and every.grasp_valid.sum(1).tolist() == [1, 1, 1]
    assert "0/2 items read" in OCIDGrasp(tree, None).report() and len(OCIDGrasp(tree, None)) == 2
    assert "1 x rectangle with NaN" in ds.report()


def test_class_filter_and_object_wise_split(tree):
    balls = OCIDGrasp(tree, "training_0", classes=[2])[0]
    assert balls.category_ids.tolist() == [2, 2] and balls.grasps.shape[0] == 2
    train, test = object_wise_split()
    assert test == (2, 3, 8, 10, 19, 20, 21, 26)            # GSMR-CNN's held-out classes
    assert len(train) == 17 and not set(train) & set(test) and not set(train + test) & {5, 7, 11, 12, 16, 17}
    tr2, te2 = object_wise_split(range(1, 11), 0.5, seed=3, ignore=())
    assert len(te2) == 5 and sorted(tr2 + te2) == list(range(1, 11))
    assert OCIDGrasp(tree, "training_0").image_categories(0) == [2, 8]


def test_writer_round_trip_and_subsampling(tmp_path):
    inst = _instances()
    rng = np.random.default_rng(0)
    grasps = {1: np.array([[15, 12, 12, 5, a] for a in np.linspace(-1.5, 1.5, 5)], np.float32),
              2: np.array([[45, 35, 9, 3, 0.3]], np.float32)}
    depth = rng.uniform(0.5, 1.5, (H, W)).astype(np.float32)
    write_ocid_image(tmp_path, "syn/seq00", "0001.png", np.zeros((H, W, 3), np.uint8), inst,
                     [2, 8, 2], grasps, depth=depth, split="training_0")
    ds = OCIDGrasp(tmp_path, "training_0")
    s = ds[0]
    np.testing.assert_allclose(s.grasps[0, :5], grasps[1], atol=2e-3)
    np.testing.assert_allclose(s.grasps[1, 0], grasps[2][0], atol=2e-3)
    assert s.grasp_valid.sum(1).tolist() == [5, 1, 0]
    np.testing.assert_allclose(s.depth, depth, atol=5e-4)
    assert ds.notes.total == 0 and ds.skips.total == 0
    sub = OCIDGrasp(tmp_path, "training_0", max_grasps=3, seed=1)
    a, b = sub[0], sub[0]
    assert a.grasps.shape == (3, 3, 5) and a.grasp_valid.sum(1).tolist() == [3, 1, 0]
    np.testing.assert_array_equal(a.grasps, b.grasps)
    assert sub.skips.counts == {"grasps beyond max_grasps (subsampled)": 2}
    write_class_names(tmp_path, ["background", "cube", "ball", "cup", "mug", "box", "jar", "can", "pan"])
    assert OCIDGrasp(tmp_path, "training_0")[0].category_names == ["ball", "pan", "ball"]
    with pytest.raises(ValueError, match="labels.txt: already holds"):
        write_ocid_image(tmp_path, "syn/seq00", "0002.png", np.zeros((H, W, 3), np.uint8), inst, [1, 1, 1])


def _break(root, what):
    seq = root / SEQ
    ann = seq / "Annotations_per_class" / "result_a" / "2" / "result_a.txt"
    if what == "missing image":
        (seq / "rgb" / "result_a.png").unlink()
    elif what == "truncated":
        ann.write_text(_rect(10, 12, 20, 12, 20, 16, 10, 16) + "1 2\n3 4\n")
    elif what == "non-numeric":
        ann.write_text("10 12\n20 12\n20 x16\n10 16\n")
    elif what == "three columns":
        ann.write_text("10 12 5\n20 12\n20 16\n10 16\n")
    elif what == "mask size":
        cv2.imwrite(str(seq / "seg_mask_instances_combi" / "result_a.png"), np.zeros((40, W), np.uint8))
    elif what == "split line":
        (root / "data_split" / "training_0.txt").write_text(f"{SEQ},result_a.png\n{SEQ} result_b.png\n")
    elif what == "labels":
        (seq / "labels.txt").write_text("2,mug?,2\n")
    elif what == "empty image":
        (seq / "rgb" / "result_a.png").write_bytes(b"")


@pytest.mark.parametrize("what, exc, match", [
    ("missing image", FileNotFoundError, r"rgb/result_a.png: missing colour image"),
    ("truncated", io.DatasetError, r"result_a.txt:5: truncated rectangle"),
    ("non-numeric", io.DatasetError, r"result_a.txt:3: non-numeric field in '20 x16'"),
    ("three columns", io.DatasetError, r"result_a.txt:1: expected 2 numbers, got 3"),
    ("mask size", io.DatasetError, r"seg_mask_instances_combi/result_a.png: instance mask is 40x64"),
    ("labels", io.DatasetError, r"labels.txt:1: 'mug\?' is neither a class id nor a known class name"),
    ("empty image", io.DatasetError, r"rgb/result_a.png: cannot decode colour image"),
])
def test_broken_trees_name_file_and_line(tree, what, exc, match):
    _break(tree, what)
    with pytest.raises(exc, match=match):
        OCIDGrasp(tree, "training_0")[0]


def test_broken_split_file(tree):
    assert read_split(tree / "data_split" / "training_0.txt")[0] == (SEQ, "result_a.png")
    _break(tree, "split line")
    with pytest.raises(io.DatasetError, match=r"training_0.txt:2: expected '<sequence>,<image name>'"):
        OCIDGrasp(tree, "training_0")
    with pytest.raises(FileNotFoundError, match="validation_0.txt: missing split file"):
        OCIDGrasp(tree, "validation_0")
    assert OCID_CLASSES[31] == "unknown" and len(OCID_CLASSES) == 32


def test_bad_numbers_are_counted_skips_not_crashes(tree):
    """A corner of 2e39 (an inf centre in float32), w = 0 and a centre 3 image widths away
    are each skipped and counted with file:line; the good grasps are still read."""
    ann = tree / SEQ / "Annotations_per_class" / "result_a" / "2" / "result_a.txt"
    ann.write_text(_rect(10, 12, 20, 12, 20, 16, 10, 16)            # good, ball 1
                   + _rect(2e39, 12, 20, 12, 20, 16, 10, 16)        # centre inf in float32
                   + _rect(10, 12, 10, 12, 10, 16, 10, 16)          # opening 0
                   + _rect(200, 12, 210, 12, 210, 16, 200, 16))     # centre x = 205 > 2 * 64
    ds = OCIDGrasp(tree, "training_0")
    s = ds[0]
    assert s.grasp_valid.sum(1).tolist() == [1, 1, 0]
    assert ds.skips.counts == {"grasp with NaN/inf (in float32)": 1, "grasp with width or height <= 0": 1,
                               "grasp reaching more than one image size outside the image": 1}
    assert ds.skips.examples["grasp with width or height <= 0"].endswith("result_a.txt:9")


@pytest.mark.parametrize("content, match", [
    ("2,\u00b2,2\n", r"labels.txt:1: '\u00b2' is neither a class id"),          # '²'.isdigit() is True
    ("2,123456789012345678901234567890,2\n", r"labels.txt:1: '1234567890"),
    (b"2,8,\xff2\n", r"labels.txt: labels.txt is not UTF-8 text"),
])
def test_labels_need_ascii_ids_and_utf8(tree, content, match):
    f = tree / SEQ / "labels.txt"
    f.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(io.DatasetError, match=match):
        OCIDGrasp(tree, "training_0")[0]


def test_split_errors_name_the_split_file(tree):
    (tree / "data_split" / "training_0.txt").write_bytes(b"\xff\xfe" + f"{SEQ},result_a.png\n".encode("utf-16-le"))
    with pytest.raises(io.DatasetError, match=r"training_0.txt: split file is not UTF-8"):
        OCIDGrasp(tree, "training_0")
    (tree / "data_split" / "training_0.txt").write_text(f"{SEQ}x,result_a.png\n")
    with pytest.raises(io.MissingFileError, match=rf"entry '{SEQ}x,result_a.png' of .*training_0.txt"):
        OCIDGrasp(tree, "training_0")[0]


def test_instances_without_grasp_class_count_their_grasps(tree):
    cv2.imwrite(str(tree / SEQ / "seg_mask_instances_combi" / "result_a.png"), np.zeros((H, W), np.uint8))
    ds = OCIDGrasp(tree, "training_0")
    s = ds[0]
    assert s.num_instances == 0 and s.boxes.shape == (0, 4) and s.masks.shape == (0, H, W)
    # class 2's file: 4 finite rectangles (+1 NaN), class 8's: 1 -- all without an instance.
    assert ds.skips.counts == {"rectangle with NaN/inf": 1, "grasp of a class no instance of the image has": 5}
