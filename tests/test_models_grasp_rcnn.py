"""OS-TOG's oriented grasp detector (jaxtog.models.grasp_rcnn): the grasp <-> box + angle
bin encoding by hand, the assembly's tree / losses / detect outputs, and a tiny overfit
on one drawn scene that reaches grasp accuracy 1.0 with the real-rectangle metric."""
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxtog.metrics.grasp import grasp_match_matrix, grasp_success
from jaxtog.models.detector import TwoStageDetector, compile_once
from jaxtog.models.grasp_rcnn import (GraspRCNN, GraspRCNNConfig, bins_to_theta, boxes_and_bins_to_grasps,
                                      dummy_grasp_batch, grasp_score_logits, grasps_to_boxes_and_bins,
                                      init_grasp_rcnn_variables, theta_to_bins, tiny_grasp_rcnn_config)

DEG = math.pi / 180


# ------------------------------------------------------------------ encoding, hand values
@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_theta_to_bins_hand_values_and_the_wrap(xp):
    theta = xp.asarray([-90.0, -89.0, -75.0, -60.1, -0.1, 0.0, 7.4, 14.9, 15.0, 45.0, 89.9, 90.0, 135.0, 180.0,
                        -95.0], dtype=xp.float32) * DEG
    # Bin k covers [-90 + 15 (k-1), -90 + 15 k) degrees; 90 wraps to -90 (class 1), 135 to -45
    # (class 4), 180 to 0 (class 7), -95 to 85 (class 12).
    expected = [1, 1, 2, 2, 6, 7, 7, 7, 8, 10, 12, 1, 4, 7, 12]
    got = theta_to_bins(theta)
    assert np.asarray(got).tolist() == expected and np.asarray(got).dtype == np.int32


def test_bins_to_theta_is_the_bin_centre():
    got = bins_to_theta(np.arange(1, 13)) / DEG
    np.testing.assert_allclose(got, [-82.5, -67.5, -52.5, -37.5, -22.5, -7.5, 7.5, 22.5, 37.5, 52.5, 67.5, 82.5],
                               atol=1e-9)
    assert np.all(theta_to_bins(bins_to_theta(np.arange(1, 13))) == np.arange(1, 13))
    np.testing.assert_allclose(np.asarray(bins_to_theta(jnp.asarray([1, 12]))) / DEG, [-82.5, 82.5], rtol=1e-6)


def test_grasps_to_boxes_and_bins_hand_values():
    # (x, y, w = opening, h = jaw, theta): the box is cx +- w/2, cy +- h/2 whatever theta is.
    g = np.asarray([[100.0, 50.0, 40.0, 10.0, 0.3],
                    [20.0, 30.0, 16.0, 8.0, -math.pi / 2],
                    [60.0, 70.0, 30.0, 12.0, math.pi / 2 - 1e-4]], np.float32)
    boxes, classes = grasps_to_boxes_and_bins(g)
    np.testing.assert_allclose(boxes, [[80, 45, 120, 55], [12, 26, 28, 34], [45, 64, 75, 76]])
    assert classes.tolist() == [8, 1, 12]                       # 0.3 rad = 17.2 deg: [15, 30) = bin 8
    back = boxes_and_bins_to_grasps(boxes, classes)
    np.testing.assert_allclose(back[:, :4], g[:, :4], rtol=1e-6)
    np.testing.assert_allclose(back[:, 4] / DEG, [22.5, -82.5, 82.5], rtol=1e-5)
    jb, jc = grasps_to_boxes_and_bins(jnp.asarray(g))
    np.testing.assert_allclose(np.asarray(jb), boxes)
    np.testing.assert_array_equal(np.asarray(jc), classes)


def test_config_checks():
    cfg = GraspRCNNConfig()
    assert (cfg.num_classes, cfg.angle_bins, cfg.anchor_ratios, cfg.detection_score_threshold) == \
        (13, 12, (0.25, 0.5, 1.0), 0.5)
    with pytest.raises(ValueError, match="GraspRCNNConfig: num_classes must be angle_bins \\+ 1 = 13"):
        GraspRCNNConfig(num_classes=2)
    with pytest.raises(ValueError, match="GraspRCNNConfig.loss_weights: unknown terms \\['mask'\\]"):
        GraspRCNNConfig(loss_weights={"mask": 1.0})
    assert GraspRCNNConfig(angle_bins=6, num_classes=7).num_classes == 7
    assert issubclass(GraspRCNN, TwoStageDetector)
    assert cfg.candidate_score == "class"
    with pytest.raises(ValueError, match="candidate_score must be one of \\('class', 'grasp'\\), got 'best'"):
        GraspRCNNConfig(candidate_score="best")


def test_grasp_score_puts_the_grasp_probability_on_the_best_angle():
    """A sphere-like RoI: invalid 0.1 and four angles at 0.225 each (none passes 0.5 as
    OS-TOG scores it); "grasp" scoring gives 0.9 on the first of them and 0 elsewhere."""
    p = np.array([[0.1, 0.0, 0.225, 0.225, 0.225, 0.225], [0.7, 0.05, 0.05, 0.1, 0.05, 0.05]])
    logits = jnp.log(jnp.asarray(p))
    q = np.asarray(jax.nn.softmax(grasp_score_logits(logits), axis=-1))
    np.testing.assert_allclose(q[0], [0.1, 0, 0.9, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(q[1], [0.7, 0, 0, 0.3, 0, 0], atol=1e-6)
    assert grasp_score_logits(logits.astype(jnp.bfloat16)).dtype == jnp.float32


# ------------------------------------------------------------------ assembly
def test_tree_losses_and_detect_shapes():
    cfg = tiny_grasp_rcnn_config(max_detections=20)
    model = GraspRCNN(cfg)
    batch = dummy_grasp_batch(cfg, 2)
    variables = init_grasp_rcnn_variables(cfg, jax.random.key(0))
    full = jax.eval_shape(lambda k: model.init({"params": k, "sample": k}, batch), jax.random.key(1))
    assert jax.tree.map(lambda x: x.shape, full) == jax.tree.map(lambda x: x.shape, variables)
    assert sorted(variables["params"]) == ["backbone", "box_head", "fpn", "rpn_head"]
    assert variables["params"]["box_head"]["cls"]["kernel"].shape[-1] == 13
    assert variables["params"]["box_head"]["box"]["kernel"].shape[-1] == 13 * 4       # class-specific deltas
    losses, aux = jax.eval_shape(lambda v: model.apply(v, batch, rngs={"sample": jax.random.key(0)}), variables)
    assert set(losses) == {"rpn_class", "rpn_box", "class", "box", "total"}
    out = jax.eval_shape(lambda v, x: model.apply(v, x, method=GraspRCNN.detect), variables, batch["image"])
    assert {k: (v.shape, str(v.dtype)) for k, v in out.items()} == {
        "boxes": ((2, 20, 4), "float32"), "scores": ((2, 20), "float32"), "classes": ((2, 20), "int32"),
        "grasps": ((2, 20, 5), "float32"), "num_valid": ((2,), "int32")}


def drawn_scene() -> tuple[np.ndarray, np.ndarray]:
    """128x160 gray image with three bars (horizontal, vertical, +45 deg) and 7 grasps
    across them (closing across each bar's short side): angles -90 (class 1), 0 (class 7)
    and -45 deg (class 4)."""
    img = np.full((128, 160, 3), 90, np.uint8)
    grasps = []
    cv2.rectangle(img, (20, 30), (76, 44), (220, 40, 40), -1)
    grasps += [(x, 37.5, 26, 10, -math.pi / 2) for x in (32, 48, 64)]
    cv2.rectangle(img, (110, 20), (124, 80), (40, 200, 60), -1)
    grasps += [(117.5, y, 26, 10, 0.0) for y in (35, 55)]
    c, u = np.array([60.0, 95.0]), np.array([math.cos(math.pi / 4), math.sin(math.pi / 4)])
    v = np.array([-u[1], u[0]])
    bar = np.array([c - 28 * u - 7 * v, c + 28 * u - 7 * v, c + 28 * u + 7 * v, c - 28 * u + 7 * v])
    cv2.fillPoly(img, [np.round(bar).astype(np.int32)], (40, 60, 220))
    grasps += [(*(c + s * u), 26, 10, -math.pi / 4) for s in (-12, 12)]
    return img, np.asarray(grasps, np.float32)


@pytest.mark.slow
def test_tiny_overfit_reaches_grasp_accuracy_one():
    """150 Adam steps on the drawn scene (100 found 6 of the 7 ground-truth grasps on the
    AVX2 CPU of 2026-12-23 and 7 of 7 on the earlier sessions' CPU: XLA's float rounding
    differs between CPUs); then every candidate above 0.5 is a correct grasp (rotated
    IoU > 0.25 and < 30 deg against some ground truth), the top one included (grasp
    accuracy 1.0), and every ground-truth grasp is found by one."""
    img, gt = drawn_scene()
    cfg = tiny_grasp_rcnn_config()
    model = GraspRCNN(cfg)
    g = 16
    batch = {"image": img[None], "gt_grasps": np.zeros((1, g, 5), np.float32), "gt_valid": np.zeros((1, g), bool)}
    batch["gt_grasps"][0, :len(gt)], batch["gt_valid"][0, :len(gt)] = gt, True
    params = init_grasp_rcnn_variables(cfg, jax.random.key(0))["params"]
    opt = optax.adam(3e-3)
    state = opt.init(params)

    def step(params, state, key):
        def loss_fn(p):
            losses, _ = model.apply({"params": p}, batch, rngs={"sample": key})
            return losses["total"], losses
        (_, losses), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, losses

    fn = compile_once(step, params, state, jax.random.key(0))
    history = []
    for i in range(150):
        params, state, losses = fn(params, state, jax.random.fold_in(jax.random.key(1), i))
        history.append(float(losses["total"]))
    assert np.all(np.isfinite(history)) and history[-1] < 0.15 * history[0], history[::10]

    detect = compile_once(lambda p, x: model.apply({"params": p}, x, method=GraspRCNN.detect), params, img[None])
    out = {k: np.asarray(v)[0] for k, v in detect(params, img[None]).items()}
    n = int(out["num_valid"])
    assert n >= len(gt) and np.all(out["scores"][:n] >= 0.5)
    np.testing.assert_allclose(out["grasps"][:n, 4], bins_to_theta(out["classes"][:n]), atol=1e-6)
    assert not out["grasps"][n:].any() and not out["classes"][n:].any()
    ok = grasp_success(out["grasps"][:n], gt)
    assert ok[0], "top-1 grasp fails: grasp accuracy 0"
    assert ok.all(), (ok, out["classes"][:n], out["scores"][:n])
    assert grasp_match_matrix(out["grasps"][:n], gt).any(axis=0).all()     # every GT grasp found
