"""Jacquard reader: theta sign, units and broken files, on fixture trees."""
import math

import cv2
import numpy as np
import pytest

from jaxtog.data import io
from jaxtog.data.jacquard import Jacquard, read_grasps, write_grasps
from jaxtog.geometry import grasp_to_corners

from reader_fixtures import H, W, write_jacquard as _write


def test_theta_sign_and_fields(tmp_path):
    _write(tmp_path)
    ds = Jacquard(tmp_path)
    s = ds[0]
    np.testing.assert_allclose(s.depth, 1.25)
    assert s.boxes[0].tolist() == [15, 10, 45, 30] and s.masks.shape == (1, H, W)
    x, y, w, h, t = s.grasps[0, 0]
    assert (x, y, w, h) == (30, 20, 16, 6) and t == pytest.approx(math.radians(30))
    c = grasp_to_corners(s.grasps[0, 0].astype(np.float64))
    # Jacquard's +30 degrees, y down: the opening edge p0->p1 goes right and DOWN the screen.
    assert c[1, 0] - c[0, 0] == pytest.approx(16 * math.cos(math.radians(30)), abs=1e-4)
    assert c[1, 1] - c[0, 1] == pytest.approx(8.0, abs=1e-4)
    assert s.grasps[0, 1, 4] == pytest.approx(-math.pi / 2)            # -90 -> [-pi/2, pi/2)
    assert s.meta["object_id"] == "abc" and s.meta["name"] == "0_abc"


def test_write_read_round_trip_and_nan(tmp_path):
    g = np.array([[10, 11, 12, 5, 0.4], [20, 21, 9, 3, -1.2]], np.float32)
    write_grasps(tmp_path / "x_grasps.txt", g)
    np.testing.assert_allclose(read_grasps(tmp_path / "x_grasps.txt", (H, W)), g, atol=1e-4)
    _write(tmp_path, grasps="30;20;30;16;6\nnan;20;30;16;6\n1;2;3;4;5\n", depth=False)
    ds = Jacquard(tmp_path, depth=None, max_grasps=1, seed=0)
    assert ds[0].grasps.shape == (1, 1, 5)
    assert ds.skips.counts == {"grasp with NaN/inf (in float32)": 1, "grasps beyond max_grasps (subsampled)": 1}


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(grasps="30;20;30;16;6\n30;20;30;16\n"), io.DatasetError, r"0_abc_grasps.txt:2: expected 5 numbers, got 4"),
    (dict(grasps="30;20;thirty;16;6\n"), io.DatasetError, r"0_abc_grasps.txt:1: non-numeric field"),
    (dict(mask_size=(H, W - 4)), io.DatasetError, r"0_abc_mask.png: mask is 48x60 \(HxW\), the image is 48x64"),
    (dict(depth=False), FileNotFoundError, r"0_abc_perfect_depth.tiff: missing depth image"),
])
def test_broken_files(tmp_path, kwargs, exc, match):
    _write(tmp_path, **kwargs)
    with pytest.raises(exc, match=match):
        Jacquard(tmp_path)[0]


def test_invalid_grasps_are_skipped_with_their_line(tmp_path):
    # 1e39 is finite in float64 but inf in float32; w <= 0, h = 0 and a centre 200 px off a
    # 64 px image are not grasps.
    lines = ["30;20;30;16;6", "30;20;30;1e39;6", "30;20;30;-4;6", "30;20;30;16;0", "300;20;30;16;6",
             "nan;20;30;16;6", "30;20;1e300;16;6"]
    _write(tmp_path, grasps="\n".join(lines) + "\n", depth=False)
    ds = Jacquard(tmp_path, depth=None)
    s = ds[0]
    assert s.grasp_valid.sum() == 2 and np.isfinite(s.grasps).all()       # line 1 and line 7 (angle wraps)
    assert ds.skips.counts == {"grasp with NaN/inf (in float32)": 2, "grasp with width or height <= 0": 2,
                               "grasp reaching more than one image size outside the image": 1}
    assert ds.skips.examples["grasp with NaN/inf (in float32)"].endswith("0_abc_grasps.txt:2")


def test_bad_depth_becomes_no_reading_and_is_counted(tmp_path):
    d = _write(tmp_path)
    depth = np.full((H, W), 1.25, np.float32)
    depth[0, :4] = [np.nan, np.inf, -0.5, 1e30]
    cv2.imwrite(str(d / "0_abc_perfect_depth.tiff"), depth)
    ds = Jacquard(tmp_path)
    s = ds[0]
    assert s.depth[0, :5].tolist() == [0, 0, 0, 0, 1.25] and np.isfinite(s.depth).all()
    assert ds.skips.counts == {io.SKIP_BAD_DEPTH: 4}
    with pytest.raises(ValueError, match="depth_scale must be a positive number"):
        Jacquard(tmp_path, depth_scale=float("nan"))


def test_empty_mask_drops_the_instance_and_counts_it(tmp_path):
    d = _write(tmp_path)
    cv2.imwrite(str(d / "0_abc_mask.png"), np.zeros((H, W), np.uint8))
    ds = Jacquard(tmp_path)
    s = ds[0]
    assert s.num_instances == 0 and s.grasps.shape[0] == 0 and s.masks.shape == (0, H, W)
    assert ds.skips.counts == {"instance with an empty mask or box, dropped": 1}
