"""The encode stage's faster paths give the old bytes (sim.scene_encoding, sim.label_images)."""
import json

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from sim import scene_encoding as se  # noqa: E402
from sim.label_images import grasp_corners_blocks, grasp_corners_text  # noqa: E402


def _images(h=480, w=640):
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[:h, :w]
    smooth = ((3 * xx + yy) // 5 % 256).astype(np.uint8)
    rgb = np.stack([smooth, (smooth + rng.integers(0, 40, smooth.shape)).astype(np.uint8), smooth[::-1]], -1)
    rgb[100:300, 200:400] = (12, 200, 90)
    label = np.zeros((h, w), np.uint8)
    label[(xx - 300) ** 2 + (yy - 200) ** 2 < 90 ** 2] = 4
    label[300:, 50:260] = 2
    depth = np.where(label > 0, 550 + yy // 3, 800 + xx // 9).astype(np.uint16)
    depth[:20] = 0
    return rgb, label, depth


def test_png_bytes_match_opencv_and_skip_it(monkeypatch):
    rgb, label, depth = _images()
    parts = label.astype(np.uint16) * 32 + 1
    expect = [se.cv2_png_bytes(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), "rgb"), se.cv2_png_bytes(label),
              se.cv2_png_bytes(parts), se.cv2_png_bytes(depth, "depth"), se.cv2_png_bytes(depth)]
    assert se._zlib_png_ok()
    # where the probe passed, 640x480 images never go through OpenCV
    monkeypatch.setattr(se, "cv2_png_bytes", lambda *a: pytest.fail("OpenCV path taken"))
    got = [se.rgb_png_bytes(rgb), se.png_bytes(label), se.png_bytes(parts), se.png_bytes(depth, "depth"),
           se.png_bytes(depth)]
    assert got == expect
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    assert se.png_bytes(bgr, "rgb") == expect[0]
    assert np.array_equal(cv2.imdecode(np.frombuffer(got[0], np.uint8), cv2.IMREAD_UNCHANGED), bgr)
    assert np.array_equal(cv2.imdecode(np.frombuffer(got[2], np.uint8), cv2.IMREAD_UNCHANGED), parts)


def test_png_bytes_small_and_odd_images_as_opencv():
    rgb, label, depth = _images(40, 40)        # small: libpng shrinks its zlib window
    assert se.rgb_png_bytes(rgb) == se.cv2_png_bytes(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), "rgb")
    assert se.png_bytes(label) == se.cv2_png_bytes(label)
    assert se.png_bytes(depth, "depth") == se.cv2_png_bytes(depth, "depth")
    view = _images()[1][::2, ::3]              # not contiguous
    assert se.png_bytes(view) == se.cv2_png_bytes(np.ascontiguousarray(view))


def test_compact_json_is_json_dumps():
    obj = {"a": [1, 2.5, -0.0, 1e-05, float("inf")], "b": {"c": "é\"x", "d": None, "e": True}, "f": []}
    assert se.compact_json(obj) == json.dumps(obj, separators=(",", ":"))


def test_corner_blocks_join_to_the_text_of_any_subset():
    rng = np.random.default_rng(2)
    g = np.column_stack([rng.uniform(0, 640, 57), rng.uniform(0, 480, 57), rng.uniform(5, 90, 57),
                         rng.uniform(5, 40, 57), rng.uniform(-np.pi, np.pi, 57)])
    blocks = grasp_corners_blocks(g)
    assert len(blocks) == len(g) and "".join(blocks) == grasp_corners_text(g)
    for _ in range(20):
        m = rng.random(len(g)) < 0.4
        assert "".join(b for b, k in zip(blocks, m) if k) == grasp_corners_text(g[m])
    assert grasp_corners_blocks(np.zeros((0, 5))) == []


def test_png_bytes_of_a_four_channel_image_are_opencvs():
    # only 3-channel images are reordered for the direct path; others go to OpenCV untouched
    from sim.scene_encoding import cv2_png_bytes, png_bytes
    img = np.random.default_rng(0).integers(0, 256, (90, 120, 4), dtype=np.uint8)
    assert png_bytes(img, "rgb") == cv2_png_bytes(img, "rgb")
