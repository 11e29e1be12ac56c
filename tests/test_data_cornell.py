"""Cornell reader: the pcd0100 round trip and broken files, on fixture trees."""
import math

import numpy as np
import pytest

from jaxtog.data import io
from jaxtog.data.cornell import Cornell, read_pcd_depth
from jaxtog.data.schema import SkipCounter
from jaxtog.geometry import grasp_to_corners

from reader_fixtures import CORNELL_FIRST as FIRST, CORNELL_SECOND as SECOND
from reader_fixtures import write_cornell as _write


def test_pcd0100_first_rectangle_round_trip(tmp_path):
    _write(tmp_path)
    _write(tmp_path, num=101)
    ds = Cornell(tmp_path, depth=None)
    assert len(ds) == 2 and ds[1].meta["image_id"] == 101
    s = ds[0]
    assert s.grasps.shape == (1, 2, 5) and s.grasp_valid.all() and s.masks is None
    x, y, w, h, t = s.grasps[0, 0]
    assert (x, y) == pytest.approx((280.0, 334.85))
    assert w == pytest.approx(56.16, abs=0.01) and h == pytest.approx(26.08, abs=0.01)
    assert t == pytest.approx(math.atan2(4.3, 56), abs=1e-4)
    corners = np.array([[253, 319.7], [309, 324], [307, 350], [251, 345.7]])
    assert np.abs(grasp_to_corners(s.grasps[0, 0].astype(np.float64)) - corners).max() < 0.05
    np.testing.assert_allclose(s.grasps[0, 1], [95.25, 220, 40, 10.5, -math.pi / 2], atol=1e-4)
    # The box encloses both positive grasps.
    assert s.boxes[0].tolist() == pytest.approx([90, 200, 309, 350], abs=0.05)
    assert s.meta["negative_grasps"].shape == (1, 5)
    assert ds.skips.total == 0


def test_nan_rectangle_is_counted_and_rest_read(tmp_path):
    _write(tmp_path, pos=FIRST + "nan nan\nnan nan\n3 4\n5 6\n" + SECOND)
    ds = Cornell(tmp_path, depth=None, max_grasps=4)
    s = ds[0]
    assert s.grasp_valid.sum() == 2 and s.grasps.shape == (1, 4, 5)
    assert ds.skips.counts == {"rectangle with NaN/inf": 1}
    assert "pcd0100cpos.txt:5" in ds.report()


def test_point_cloud_depth(tmp_path):
    pcd = "# .PCD v.7\nFIELDS x y z rgb index\nDATA ascii\n1 2 750.5 0 0\n1 2 800 0 641\n"
    _write(tmp_path, pcd=pcd)
    s = Cornell(tmp_path)[0]
    assert s.depth[0, 0] == pytest.approx(0.7505) and s.depth[1, 1] == pytest.approx(0.8)
    assert (s.depth > 0).sum() == 2
    (tmp_path / "01" / "pcd0100.txt").write_text(pcd + "1 2 3 4\n")
    with pytest.raises(io.DatasetError, match=r"pcd0100.txt:6: expected 'x y z rgb index'"):
        read_pcd_depth(tmp_path / "01" / "pcd0100.txt", SkipCounter())


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(pos=FIRST + "1 2\n3 4\n"), io.DatasetError, r"pcd0100cpos.txt:5: truncated rectangle"),
    (dict(pos="253 319.7\n309 abc\n307 350\n251 345.7\n"), io.DatasetError,
     r"pcd0100cpos.txt:2: non-numeric field in '309 abc'"),
    (dict(pos=None), FileNotFoundError, r"pcd0100cpos.txt: missing annotation file"),
])
def test_broken_files(tmp_path, kwargs, exc, match):
    pos = kwargs.get("pos")
    d = _write(tmp_path, pos=pos or "")
    if pos is None:
        (d / "pcd0100cpos.txt").unlink()
    with pytest.raises(exc, match=match):
        Cornell(tmp_path, depth=None)[0]


def test_missing_image(tmp_path):
    _write(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"no pcd0200r.png"):
        Cornell(tmp_path, ids=[100, 200])


def test_bad_depth_and_grasps_never_reach_the_sample(tmp_path):
    pcd = "# .PCD v.7\nDATA ascii\n1 2 nan 0 0\n1 2 -750 0 1\n1 2 1e300 0 2\n1 2 800 0 3\n"
    _write(tmp_path, pos=FIRST + "253 319.7\n309 324\n307 350\n251 1e39\n", pcd=pcd)
    ds = Cornell(tmp_path)
    s = ds[0]
    assert s.depth[0, :4].tolist() == pytest.approx([0, 0, 0, 0.8]) and np.isfinite(s.depth).all()
    assert s.grasp_valid.sum() == 1
    # A corner at y = 1e39 makes the jaw ~5e38: finite in float64, inf in float32.
    assert ds.skips.counts == {io.SKIP_BAD_DEPTH: 3, "grasp with NaN/inf (in float32)": 1}


def test_no_positive_grasp_means_no_instance(tmp_path):
    _write(tmp_path, pos="")
    ds = Cornell(tmp_path, depth=None)
    s = ds[0]
    assert s.num_instances == 0 and s.boxes.shape == (0, 4) and s.grasps.shape[0] == 0
    assert ds.skips.counts == {"instance with an empty mask or box, dropped": 1}
