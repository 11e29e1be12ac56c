"""Hand-computed and cross-checked tests of the grasp/box convention."""
import math

import numpy as np
import pytest

from jaxtog import geometry as G


def test_cornell_first_rectangle():
    c = np.array([[253, 319.7], [309, 324], [307, 350], [251, 345.7]])
    x, y, w, h, t = G.corners_to_grasp(c)
    assert (x, y) == pytest.approx((280.0, 334.85))
    assert w == pytest.approx(56.16, abs=0.05)      # opening p0->p1
    assert h == pytest.approx(26.08, abs=0.05)      # jaw p1->p2
    assert t == pytest.approx(math.atan2(4.3, 56), abs=2e-3)
    assert np.abs(G.grasp_to_corners(np.array([x, y, w, h, t])) - c).max() < 0.01


def test_corner_order_and_positive_theta_turns_clockwise():
    g = np.array([10.0, 20.0, 8.0, 4.0, math.pi / 2 - 1e-9])
    c = G.grasp_to_corners(g)
    # Opening edge points down the screen (y grows) for theta ~ +pi/2.
    assert c[1, 1] - c[0, 1] == pytest.approx(8.0, abs=1e-6)
    g0 = G.grasp_to_corners(np.array([0.0, 0, 4, 2, 0]))
    np.testing.assert_allclose(g0, [[-2, -1], [2, -1], [2, 1], [-2, 1]], atol=1e-12)


def test_round_trip_random():
    rng = np.random.default_rng(1)
    g = np.column_stack([rng.uniform(0, 640, 200), rng.uniform(0, 480, 200),
                         rng.uniform(1, 80, 200), rng.uniform(1, 40, 200),
                         rng.uniform(-math.pi / 2, math.pi / 2, 200)])
    back = G.corners_to_grasp(G.grasp_to_corners(g))
    np.testing.assert_allclose(back[:, :4], g[:, :4], atol=1e-9)
    assert np.all(G.angle_difference(back[:, 4], g[:, 4]) < 1e-9)


def test_wrap_and_angle_difference():
    assert G.wrap_angle(math.pi / 2) == pytest.approx(-math.pi / 2)
    assert G.angle_difference(math.radians(80), math.radians(-80)) == pytest.approx(math.radians(20))
    assert G.angle_difference(0.0, math.pi) == pytest.approx(0.0, abs=1e-12)


def test_shifted_grasp_iou_is_one_seventh():
    gt = np.array([[300, 250, 40, 20, 0.0]])
    pred = np.array([[330, 250, 40, 20, 0.0]])
    assert G.rotated_iou(pred, gt)[0, 0] == pytest.approx(10 * 20 / (2 * 800 - 200))


def test_rotated_iou_matches_shapely():
    shapely = pytest.importorskip("shapely.geometry")
    rng = np.random.default_rng(0)

    def rand(n):
        return np.column_stack([rng.uniform(0, 60, (n, 2)), rng.uniform(1, 50, (n, 2)),
                                rng.uniform(-math.pi / 2, math.pi / 2, n)])
    a, b = rand(80), rand(60)                          # 4,800 pairs
    b[:10] = a[:10]                                    # identical pairs
    b[10:20, :2] = a[10:20, :2]; b[10:20, 4] = a[10:20, 4] + math.pi / 2  # crossed
    iou = G.rotated_iou(a, b)
    pa = [shapely.Polygon(p) for p in G.grasp_to_corners(a)]
    pb = [shapely.Polygon(p) for p in G.grasp_to_corners(b)]
    ref = np.array([[p.intersection(q).area / p.union(q).area for q in pb] for p in pa])
    assert (ref > 0).sum() > 500
    np.testing.assert_allclose(iou, ref, atol=1e-9)


def test_rotated_iou_jax_matches_numpy():
    jnp = pytest.importorskip("jax.numpy")
    rng = np.random.default_rng(2)
    a = np.column_stack([rng.uniform(0, 30, (7, 2)), rng.uniform(2, 20, (7, 2)), rng.uniform(-1.5, 1.5, 7)])
    out = np.asarray(G.rotated_iou(jnp.asarray(a, jnp.float32), jnp.asarray(a[::-1], jnp.float32)))
    np.testing.assert_allclose(out, G.rotated_iou(a, a[::-1]), atol=1e-4)


def test_box_iou_hand_values():
    a = np.array([[0, 0, 10, 10], [0, 0, 0, 0]], float)
    b = np.array([[5, 5, 15, 15], [0, 0, 10, 10]], float)
    np.testing.assert_allclose(G.box_iou(a, b), [[25 / 175, 1.0], [0, 0]])


def test_box_encode_decode_round_trip_and_values():
    anchors = np.array([[0, 0, 10, 20.0]])
    boxes = np.array([[5, 0, 25, 20.0]])
    d = G.encode_boxes(boxes, anchors, (10, 10, 5, 5))
    np.testing.assert_allclose(d, [[10 * 1.0, 0, 5 * math.log(2), 0]])
    np.testing.assert_allclose(G.decode_boxes(d, anchors, (10, 10, 5, 5)), boxes)


def test_clip_boxes():
    b = np.array([[-5, -1, 700, 300.0]])
    np.testing.assert_allclose(G.clip_boxes(b, 480, 640), [[0, 0, 640, 300]])


def test_grasp_roi_codes_round_trip():
    rois = np.array([[10, 20, 110, 70.0]])
    g = np.array([[60, 45, 30, 10, 0.3]])
    code = G.encode_grasps(g, rois)
    np.testing.assert_allclose(code, [[0.5, 0.5, 0.3, 0.2, 0.3]])
    np.testing.assert_allclose(G.decode_grasps(code, rois), g)


def test_transform_grasps_flip():
    g = np.array([[10.0, 5, 8, 4, 0.4]])
    flip = np.array([[-1.0, 0, 100], [0, 1, 0]])       # x -> 100 - x
    out = G.transform_grasps(g, flip)
    np.testing.assert_allclose(out[0, :4], [90, 5, 8, 4], atol=1e-9)
    assert G.angle_difference(out[0, 4], -0.4) < 1e-9


def test_grasp_centres_in_reads_the_pixel_that_covers_the_centre():
    import jax.numpy as jnp
    region = np.zeros((4, 5), bool)
    region[1, 2] = True
    g = np.array([[2.9, 1.99, 5, 2, 0], [3.0, 1.0, 5, 2, 0], [-0.5, 1, 5, 2, 0], [2.5, 4.0, 5, 2, 0],
                  [2.0, -0.01, 5, 2, 0]])
    want = [True, False, False, False, False]
    np.testing.assert_array_equal(G.grasp_centres_in(region, g), want)
    np.testing.assert_array_equal(np.asarray(G.grasp_centres_in(jnp.asarray(region), jnp.asarray(g))), want)
    assert G.grasp_centres_in(region, np.zeros((0, 5))).shape == (0,)
