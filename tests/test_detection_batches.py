"""jaxtog.data.detection_batches: the segmenter's and the grasp detector's batch sources
(shapes, determinism, what is pooled, skipped and moved by augmentation) and
open_dataset over an OCID-grasp layout and Cornell."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxtog.data.augment import AugmentConfig
from jaxtog.data.detection_batches import (GRASP_KEYS, SEGMENTER_KEYS, DetectionExampleConfig, GraspBatches,
                                           SegmenterBatches, detect_format, model_inputs, open_dataset)
from jaxtog.data.io import DatasetError
from jaxtog.data.ocid import write_class_names, write_ocid_image
from jaxtog.data.pipeline import unpack_mask_bits
from jaxtog.data.schema import Sample

sys.path.insert(0, str(Path(__file__).parent))
from test_data_pipeline import ToyScenes  # noqa: E402


def bar_scene(shift: int = 0) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """128x160 grey scene with three bars (horizontal, vertical, +45 deg; instance ids 1-3)
    shifted right by ``shift`` px, and grasps across each bar's short side: -90 deg
    (class 1), 0 deg (class 7), -45 deg (class 4)."""
    img = np.full((128, 160, 3), 90, np.uint8)
    inst = np.zeros((128, 160), np.int32)
    s = shift
    cv2.rectangle(img, (20 + s, 30), (76 + s, 44), (220, 40, 40), -1)
    cv2.rectangle(inst, (20 + s, 30), (76 + s, 44), 1, -1)
    cv2.rectangle(img, (110 + s, 20), (124 + s, 80), (40, 200, 60), -1)
    cv2.rectangle(inst, (110 + s, 20), (124 + s, 80), 2, -1)
    c, u = np.array([60.0 + s, 95.0]), np.array([math.cos(math.pi / 4), math.sin(math.pi / 4)])
    v = np.array([-u[1], u[0]])
    bar = np.round(np.array([c - 28 * u - 7 * v, c + 28 * u - 7 * v, c + 28 * u + 7 * v, c - 28 * u + 7 * v]))
    cv2.fillPoly(img, [bar.astype(np.int32)], (40, 60, 220))
    cv2.fillPoly(inst, [bar.astype(np.int32)], 3)
    grasps = {1: np.asarray([(x + s, 37.5, 26, 10, -math.pi / 2) for x in (32, 48, 64)], np.float32),
              2: np.asarray([(117.5 + s, y, 26, 10, 0.0) for y in (35, 55)], np.float32),
              3: np.asarray([(*(c + k * u), 26, 10, -math.pi / 4) for k in (-12, 12)], np.float32)}
    return img, inst, grasps


def write_bar_dataset(root: Path, shifts_train=(0,), shifts_val=(0,)) -> Path:
    """An OCID-grasp layout of bar scenes (classes bar_h, bar_v, bar_d)."""
    write_class_names(root, ["background", "bar_h", "bar_v", "bar_d"])
    for role, shifts in (("training_0", shifts_train), ("validation_0", shifts_val)):
        for s in shifts:
            img, inst, grasps = bar_scene(s)
            write_ocid_image(root, f"{role}_seq", f"bars{s}.png", img, inst, [1, 2, 3], grasps=grasps, split=role)
    return root


def write_cornell(root: Path, n: int = 5) -> Path:
    """``n`` Cornell-named images (pcd0100r.png ...) with one grasp each."""
    from jaxtog.data.ocid import write_rectangles
    for i in range(n):
        d = root / "01"
        d.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / f"pcd{100 + i:04d}r.png"), np.full((48, 64, 3), 100 + i, np.uint8))
        write_rectangles(d / f"pcd{100 + i:04d}cpos.txt", np.asarray([[30.0, 20.0, 20.0, 8.0, 0.3]]))
    return root


def test_segmenter_batches_hold_every_instance_and_repeat():
    ds = ToyScenes(6, h=64, w=80, k=3)
    cfg = DetectionExampleConfig(image_size=(96, 96), max_instances=4)
    src = SegmenterBatches(ds, 2, cfg, seed=1)
    out, skips = src.batch(0)
    assert set(out) == set(SEGMENTER_KEYS) | {"scale", "sample_index"} and not skips
    assert out["image"].shape == (2, 96, 96, 3) and out["gt_mask_bits"].shape == (2, 4, 96, 12)
    masks = unpack_mask_bits(out["gt_mask_bits"], 96)
    for j in range(2):
        s = ds[int(out["sample_index"][j])]
        assert out["gt_valid"][j].sum() == s.num_instances == 3                       # every instance
        np.testing.assert_allclose(out["gt_boxes"][j, :3], s.boxes * out["scale"][j], rtol=1e-5)
        assert not masks[j, 3:].any() and not out["gt_boxes"][j, 3:].any()
        assert masks[j, :3].reshape(3, -1).any(1).all()                               # each mask kept
    again, _ = src.batch(0)
    assert all(np.array_equal(out[k], again[k]) for k in out)                         # batch k = f(seed, k)
    assert set(model_inputs(SEGMENTER_KEYS)(out)) == set(SEGMENTER_KEYS)


def test_segmenter_batches_subsample_and_skip():
    ds = ToyScenes(4, h=64, w=80, k=3)
    src = SegmenterBatches(ds, 2, DetectionExampleConfig(image_size=(64, 80), max_instances=2), seed=0)
    out, skips = src.batch(0)
    assert out["gt_valid"].sum(1).tolist() == [2, 2]
    assert skips == {"instances beyond max_instances (random subset kept)": 2}

    class NoMasks:
        def __len__(self):
            return 3

        def __getitem__(self, i):
            s = ds[i]
            return Sample(image=s.image, boxes=s.boxes, category_ids=s.category_ids, category_names=s.category_names,
                          grasps=s.grasps, grasp_valid=s.grasp_valid, masks=None if i < 2 else s.masks,
                          meta={"path": f"nomask/{i}"})

    out, skips = SegmenterBatches(NoMasks(), 2, DetectionExampleConfig(image_size=(64, 80)), seed=0).batch(0)
    assert set(out["sample_index"].tolist()) == {2} and skips["sample has no instance masks"] >= 1


def test_grasp_batches_pool_every_instance_and_flip_with_the_image():
    ds = ToyScenes(4, h=64, w=80, k=3)
    s = ds[0]
    n = int(s.grasp_valid.sum())
    src = GraspBatches(ds, 1, DetectionExampleConfig(image_size=(64, 80), max_grasps=64), seed=0)
    # find the batch that reads sample 0, then compare with the flipped source
    k = next(k for k in range(8) if src.position_index(k) == 0)
    out, _ = src.batch(k)
    assert set(out) == set(GRASP_KEYS) | {"scale", "sample_index"}
    assert out["gt_valid"][0].sum() == n                                              # all instances' grasps
    np.testing.assert_allclose(np.sort(out["gt_grasps"][0, :n, 0]), np.sort(s.grasps[s.grasp_valid][:, 0]), rtol=1e-5)
    flip = GraspBatches(ds, 1, DetectionExampleConfig(image_size=(64, 80), max_grasps=64,
                                                      augment=AugmentConfig(flip_lr=1.0)), seed=0)
    fo, _ = flip.batch(k)
    np.testing.assert_array_equal(fo["image"][0], out["image"][0][:, ::-1])
    np.testing.assert_allclose(np.sort(fo["gt_grasps"][0, :n, 0]), np.sort(80 - out["gt_grasps"][0, :n, 0]), rtol=1e-5)
    small = GraspBatches(ds, 1, DetectionExampleConfig(image_size=(64, 80), max_grasps=2), seed=0)
    so, skips = small.batch(k)
    assert so["gt_valid"][0].sum() == 2 and skips == {"grasps beyond max_grasps (random subset kept)": n - 2}


def test_open_dataset_ocid_and_cornell(tmp_path):
    root = write_bar_dataset(tmp_path / "bars", shifts_train=(0, 4), shifts_val=(8,))
    assert detect_format(root) == "ocid"
    reader, desc = open_dataset(root, "training")
    assert len(reader) == 2 and "training_0" in desc
    val, _ = open_dataset(root, "validation")
    s = val[0]
    assert s.num_instances == 3 and s.grasp_valid.sum() == 7 and s.masks is not None
    cornell = write_cornell(tmp_path / "cornell", 7)
    assert detect_format(cornell) == "cornell"
    tr, desc = open_dataset(cornell, "training", folds=5, test_fold=1)
    va, _ = open_dataset(cornell, "validation", folds=5, test_fold=1)
    ids = lambda r: [int(r[i].meta["image_id"]) for i in range(len(r))]
    assert ids(va) == [101, 106] and ids(tr) == [100, 102, 103, 104, 105]              # positions 1, 6 held out
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="neither an OCID-grasp layout"):
        detect_format(tmp_path / "empty")
    with pytest.raises(ValueError, match="test_fold in 0..folds-1"):
        open_dataset(cornell, "training", test_fold=5)
