"""Detection components on hand cases and numpy references (CPU, tiny shapes)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.geometry import box_iou, encode_grasps
from jaxtog.models import losses as L
from jaxtog.models.anchors import level_anchors, pyramid_anchors
from jaxtog.models.nms import nms
from jaxtog.models.roi_align import fpn_levels, multilevel_roi_align, roi_align
from jaxtog.data.pipeline import unpack_mask_bits
from jaxtog.models.sampling import (batch_gt_masks, label_anchors, mask_targets, sample_labels, sample_rois)


# ----------------------------------------------------------------------------- RoIAlign
def _np_bilinear(f, y, x):
    """torchvision's bilinear_interpolate on one [H, W] map."""
    h, w = f.shape
    if y < -1.0 or y > h or x < -1.0 or x > w:
        return 0.0
    y, x = max(y, 0.0), max(x, 0.0)
    yl, xl = int(y), int(x)
    if yl >= h - 1:
        yh = yl = h - 1
        y = float(yl)
    else:
        yh = yl + 1
    if xl >= w - 1:
        xh = xl = w - 1
        x = float(xl)
    else:
        xh = xl + 1
    ly, lx = y - yl, x - xl
    return ((1 - ly) * (1 - lx) * f[yl, xl] + (1 - ly) * lx * f[yl, xh]
            + ly * (1 - lx) * f[yh, xl] + ly * lx * f[yh, xh])


def _np_roi_align(f, box, out, scale, ratio):
    """torchvision roi_align(aligned=True) of one box on one [H, W] map (loops)."""
    x1, y1, x2, y2 = [v * scale - 0.5 for v in box]
    bh, bw = (y2 - y1) / out, (x2 - x1) / out
    res = np.zeros((out, out))
    for ph in range(out):
        for pw in range(out):
            acc = 0.0
            for iy in range(ratio):
                for ix in range(ratio):
                    y = y1 + ph * bh + (iy + 0.5) * bh / ratio
                    x = x1 + pw * bw + (ix + 0.5) * bw / ratio
                    acc += _np_bilinear(f, y, x)
            res[ph, pw] = acc / ratio ** 2
    return res


@pytest.fixture(scope="module")
def align_fn():
    return jax.jit(lambda f, b: roi_align(f, b, 2, 1.0, 1))


def test_roi_align_hand_computed(align_fn):
    # f(y, x) = 10 y + x; bilinear interpolation reproduces a linear map exactly.
    f = (10.0 * np.arange(4)[:, None] + np.arange(5)[None, :]).astype(np.float32)
    feats = jnp.asarray(f[None, :, :, None])
    # Box [1, 3] x [1, 3]: aligned start 0.5, bin 1, one sample per bin at 1.0 and 2.0.
    # Box [0, 2] x [0.5, 2.5]: samples x in {0.0, 1.0}, y in {0.5, 1.5} -> 10 y + x.
    # Box [3.5, 5.5] x [2.5, 4.5]: x samples 3.5 and 4.5 -> clamped to the last column 4;
    # y samples 2.5 and 3.5 -> 2.5 then the last row 3.
    boxes = jnp.asarray([[[1, 1, 3, 3], [0, 0.5, 2, 2.5], [3.5, 2.5, 5.5, 4.5]]], jnp.float32)
    got = np.asarray(align_fn(feats, boxes))[0, ..., 0]
    np.testing.assert_allclose(got[0], [[11, 12], [21, 22]], atol=1e-5)
    np.testing.assert_allclose(got[1], [[5, 6], [15, 16]], atol=1e-5)
    np.testing.assert_allclose(got[2], [[28.5, 29], [33.5, 34]], atol=1e-5)


def test_roi_align_matches_numpy_reference():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(2, 9, 11, 3)).astype(np.float32)
    xy = rng.uniform(-6, 14, size=(2, 6, 2))
    wh = rng.uniform(0.3, 9, size=(2, 6, 2))
    boxes = np.concatenate([xy, xy + wh], -1).astype(np.float32)
    for scale, ratio in ((1.0, 2), (0.5, 3)):
        got = np.asarray(jax.jit(lambda a, b: roi_align(a, b, 3, scale, ratio))(f, boxes))
        for b in range(2):
            for r in range(6):
                for c in range(3):
                    ref = _np_roi_align(f[b, :, :, c], boxes[b, r], 3, scale, ratio)
                    np.testing.assert_allclose(got[b, r, :, :, c], ref, atol=1e-5, err_msg=f"{b} {r} {c}")


def test_multilevel_roi_align_uses_fpn_level_rule():
    # sqrt(area) 56 -> level 2 (P2), 112 -> 3, 224 -> 4, 448 and beyond -> 5.
    sizes = np.array([56.0, 112.0, 224.0, 448.0, 2000.0, 10.0])
    boxes = jnp.asarray(np.stack([np.zeros(6), np.zeros(6), sizes, sizes], -1)[None])
    np.testing.assert_array_equal(np.asarray(fpn_levels(boxes))[0], [0, 1, 2, 3, 3, 0])
    rng = np.random.default_rng(1)
    feats = [rng.normal(size=(2, 64 // s, 80 // s, 2)).astype(np.float32) for s in (4, 8, 16, 32)]
    bx = np.array([[[4, 4, 40, 36], [0, 0, 250, 250]], [[10, 2, 130, 120], [30, 40, 31, 42]]], np.float32)
    got = np.asarray(jax.jit(lambda f, b: multilevel_roi_align(f, b, 2, sampling_ratio=2))(feats, bx))
    lv = np.asarray(fpn_levels(jnp.asarray(bx)))
    for b in range(2):
        for r in range(2):
            l = lv[b, r]
            ref = _np_roi_align(feats[l][b, :, :, 1], bx[b, r], 2, 1.0 / (4 * 2 ** l), 2)
            np.testing.assert_allclose(got[b, r, :, :, 1], ref, atol=1e-5)


def test_mask_targets_are_thresholded_roi_align_of_gt_masks():
    m = np.zeros((2, 16, 16), bool)
    m[0, 4:12, 4:8] = True            # left half of the box [4, 12)^2 for instance 0
    m[1] = True
    rois = jnp.asarray([[4, 4, 12, 12], [0, 0, 16, 16]], jnp.float32)
    t = np.asarray(jax.jit(lambda a, i, r: mask_targets(a, i, r, 4, 2))(m, jnp.asarray([0, 0]), rois))
    np.testing.assert_array_equal(t[0], [[1, 1, 0, 0]] * 4)
    # Instance 0 seen through the whole image: rows 4..11, columns 4..7 -> bins (1..2, 1).
    np.testing.assert_array_equal(t[1], [[0, 0, 0, 0], [0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]])


def test_packed_gt_masks_unpack_on_the_device_to_the_same_masks():
    # 13 columns (not a multiple of 8): the last byte is padded, and `count` trims it.
    m = np.random.default_rng(0).random((2, 3, 5, 13)) > 0.5
    bits = np.packbits(m, axis=-1)
    assert bits.shape == (2, 3, 5, 2)
    got = jax.jit(lambda b: batch_gt_masks({"gt_mask_bits": b}, 13))(bits)
    assert got.dtype == jnp.bool_
    np.testing.assert_array_equal(np.asarray(got), m)
    np.testing.assert_array_equal(np.asarray(batch_gt_masks({"gt_masks": m}, 13)), m)
    np.testing.assert_array_equal(unpack_mask_bits(bits, 13), m)
    with pytest.raises(ValueError, match=r"uint8 \[B, I, H, 2\] for images 13 wide"):
        batch_gt_masks({"gt_mask_bits": bits[..., :1]}, 13)


# ----------------------------------------------------------------------------- anchors
def test_anchor_positions_and_order():
    a = level_anchors(2, 3, stride=4, scale=8, ratios=(1.0, 4.0))
    assert a.shape == (2 * 3 * 2, 4)
    # Cell (0, 0), ratio 1: centre (2, 2), 8 x 8.
    np.testing.assert_allclose(a[0], [-2, -2, 6, 6])
    # Cell (0, 0), ratio 4 (h / w): w = 8 / 2, h = 8 * 2.
    np.testing.assert_allclose(a[1], [0, -6, 4, 10])
    # Row-major cells: index 2 is cell (0, 1) centred at (6, 2); index 6 is (1, 0) at (2, 6).
    np.testing.assert_allclose(a[2], [2, -2, 10, 6])
    np.testing.assert_allclose(a[6], [-2, 2, 6, 10])
    anchors, level = pyramid_anchors([(4, 5), (2, 3)], (4, 8), (32, 64), (0.5, 1, 2))
    assert anchors.shape == ((20 + 6) * 3, 4)
    np.testing.assert_array_equal(np.bincount(level), [60, 18])
    area = (anchors[:, 2] - anchors[:, 0]) * (anchors[:, 3] - anchors[:, 1])
    np.testing.assert_allclose(area[level == 1], 64.0 ** 2, rtol=1e-5)


# ----------------------------------------------------------------------------- target assignment
def test_anchor_labels_hand_case():
    anchors = jnp.asarray([[0, 0, 10, 10],     # = GT 0 -> positive (IoU 1)
                           [0, 0, 10, 12],     # IoU 10/12 with GT 0 -> positive
                           [20, 20, 30, 30],   # GT 1's best anchor (IoU 0.25) -> positive
                           [35, 35, 45, 45],   # IoU 0.05 with GT 1 -> negative
                           [0, 5, 10, 15],     # IoU 1/3 with GT 0 -> ignored
                           [50, 50, 60, 60]],  # = padded GT -> must stay negative
                          jnp.float32)
    gt = jnp.asarray([[0, 0, 10, 10], [20, 20, 40, 40], [50, 50, 60, 60]], jnp.float32)
    valid = jnp.asarray([True, True, False])
    labels, matched = jax.jit(label_anchors)(anchors, gt, valid)
    np.testing.assert_array_equal(np.asarray(labels), [1, 1, 1, 0, -1, 0])
    np.testing.assert_array_equal(np.asarray(matched)[:3], [0, 0, 1])
    # No valid GT at all: everything negative.
    labels, _ = jax.jit(label_anchors)(anchors, gt, jnp.zeros(3, bool))
    np.testing.assert_array_equal(np.asarray(labels), [0] * 6)


def test_sample_labels_fixed_size_positives_first():
    labels = jnp.asarray([1, 0, -1, 1, 0, 0, 1, -1, 0, 1, 1, 0])     # 5 pos, 5 neg
    fn = jax.jit(lambda k: sample_labels(k, labels, 8, 0.25))
    for seed in range(3):
        s = fn(jax.random.key(seed))
        idx, pos, val = map(np.asarray, (s.index, s.positive, s.valid))
        assert int(s.num_pos) == 2 and pos.tolist() == [True, True] + [False] * 6
        assert val.tolist() == [True] * 7 + [False]                  # 2 pos + all 5 neg
        assert np.all(np.asarray(labels)[idx[:2]] == 1) and np.all(np.asarray(labels)[idx[2:7]] == 0)
        assert len(set(idx[:7].tolist())) == 7
    picks = {tuple(np.asarray(fn(jax.random.key(s)).index[:2]).tolist()) for s in range(8)}
    assert len(picks) > 1                                             # random, not the first two


def test_sample_rois_hand_case():
    proposals = jnp.asarray([[0, 0, 10, 10], [0, 0, 10, 19], [0, 0, 30, 30], [100, 100, 110, 110],
                             [5, 5, 6, 6]], jnp.float32)
    pvalid = jnp.asarray([True, True, True, True, False])
    gt = jnp.asarray([[0, 0, 10, 10], [100, 100, 110, 110]], jnp.float32)
    gvalid = jnp.asarray([True, False])                # GT 1 is padding
    s = jax.jit(lambda k: sample_rois(k, proposals, pvalid, gt, gvalid, 6, 0.5, 0.5))(jax.random.key(0))
    rois, labels, matched, valid = map(np.asarray, (s.rois, s.labels, s.matched, s.valid))
    # Candidates: proposals 0 (IoU 1), 1 (IoU 10/19 > 0.5), 2 (1/9), 3 (padded GT: bg),
    # plus GT 0 itself; proposal 4 and padded GT 1 are invalid. 3 positives, capped at 3.
    assert int(s.num_pos) == 3 and labels.tolist() == [1, 1, 1, 0, 0, 0]
    assert np.all(matched[:3] == 0)
    assert valid.tolist() == [True] * 5 + [False]
    pos_set = {tuple(r) for r in rois[:3].tolist()}
    assert pos_set == {(0, 0, 10, 10), (0, 0, 10, 19)}                 # proposal 0 and GT 0 coincide
    assert {tuple(r) for r in rois[3:5].tolist()} == {(0, 0, 30, 30), (100, 100, 110, 110)}


# ----------------------------------------------------------------------------- NMS
def _np_greedy_nms(boxes, scores, thr):
    order = np.argsort(-scores, kind="stable")
    iou = np.asarray(box_iou(boxes, boxes))
    keep = []
    for i in order:
        if all(iou[i, j] <= thr for j in keep):
            keep.append(i)
    return keep


def test_nms_matches_numpy_greedy():
    rng = np.random.default_rng(0)
    n = 300
    c = rng.uniform(0, 200, size=(12, 2))[rng.integers(0, 12, n)] + rng.normal(0, 6, (n, 2))
    wh = rng.uniform(10, 40, (n, 2))
    boxes = np.concatenate([c - wh / 2, c + wh / 2], 1).astype(np.float32)
    scores = rng.permutation(n).astype(np.float32)           # distinct scores, no ties
    valid = rng.uniform(size=n) > 0.1
    fn = jax.jit(lambda b, s, v: nms(b, s, 0.5, 64, v))
    idx, ok = map(np.asarray, fn(boxes, scores, valid))
    ref = _np_greedy_nms(boxes[valid], scores[valid], 0.5)
    ref = np.flatnonzero(valid)[ref]
    k = min(len(ref), 64)
    assert ok.sum() == k
    np.testing.assert_array_equal(idx[:k], ref[:k])
    # Everything suppressed except a few: padding slots are flagged invalid.
    same = np.tile(np.array([[0, 0, 10, 10]], np.float32), (n, 1))
    idx, ok = map(np.asarray, fn(same, scores, valid))
    assert ok.tolist() == [True] + [False] * 63 and idx[0] == np.flatnonzero(valid)[np.argmax(scores[valid])]


# ----------------------------------------------------------------------------- losses
def test_closest_grasp_skips_padding_and_wraps_theta():
    roi = np.asarray([0, 0, 100, 50], np.float32)
    g = np.asarray([[50, 25, 20, 10, math.pi / 2 - 0.05],    # same place, theta ~ +pi/2
                    [80, 25, 20, 10, 0.0],
                    [50, 25, 20, 10, -math.pi / 2 + 0.05]], np.float32)   # padded: = prediction
    codes = encode_grasps(g, roi)[None].astype(np.float32)   # [1, 3, 5]
    valid = np.asarray([[True, True, False]])
    pred = np.asarray([[0.5, 0.5, 0.2, 0.2, -math.pi / 2 + 0.05]], np.float32)   # ~ g0 turned by pi

    @jax.jit
    def run(pred, codes, valid):
        _, idx = L.closest_grasp(pred, codes, valid)
        one = jnp.ones(1)
        return (idx, L.grasp_loss(pred, codes, valid, one),
                L.grasp_loss(pred, codes, jnp.zeros_like(valid), one),
                L.grasp_loss(pred, codes, valid, 0 * one),
                L.grasp_distance(jnp.asarray([0.1, 0.2, 9, 9, 3.0]), jnp.zeros(5)))

    idx, loss, no_valid, negative, d = run(pred, codes, valid)
    assert int(idx[0]) == 0                                  # not the padded exact match (2)
    # The theta error is wrapped: 0.1 rad, not ~pi.
    np.testing.assert_allclose(float(loss), 0.5 * 0.1 ** 2 / 5, rtol=1e-3)
    # A row without valid grasps or a negative row contributes nothing.
    assert float(no_valid) == 0.0 and float(negative) == 0.0
    # Distance formula: |dx| + |dy| + |wrap(dtheta)|.
    np.testing.assert_allclose(float(d), 0.1 + 0.2 + (math.pi - 3.0), rtol=1e-5)


def test_smooth_l1_and_masked_means():
    @jax.jit
    def run():
        pred = jnp.asarray([[1.0, 0, 0, 0], [5.0, 5, 5, 5]])
        tgt = jnp.zeros((2, 4))
        return (L.smooth_l1(jnp.asarray([0.5, -2.0])),
                L.box_regression_loss(pred, tgt, jnp.asarray([True, False])),
                L.box_regression_loss(pred, tgt, jnp.asarray([False, False])),
                L.softmax_loss(jnp.asarray([[0.0, 0.0], [9.0, -9.0]]), jnp.asarray([1, 0]),
                               jnp.asarray([True, False])))

    sl1, box, box_none, ce = run()
    np.testing.assert_allclose(np.asarray(sl1), [0.125, 1.5])
    np.testing.assert_allclose(float(box), 0.5 / 4)
    assert float(box_none) == 0.0
    np.testing.assert_allclose(float(ce), math.log(2), rtol=1e-6)


def test_resnet_freeze_at_stops_gradients():
    from jaxtog.models.resnet import build_resnet
    model = build_resnet("resnet_tiny", freeze_at=2, module_name=None)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 32, 32, 3)), jnp.float32)
    rng = np.random.default_rng(1)
    params = jax.tree.map(lambda s: jnp.asarray(rng.normal(0.0, 0.3, s.shape), s.dtype),
                          jax.eval_shape(model.init, jax.random.key(0), x))["params"]
    from jaxtog.models.gsmr import compile_once
    grad = jax.grad(lambda p: jnp.sum(model.apply({"params": p}, x)["C5"] ** 2))
    g = compile_once(grad, params)(params)
    norm = lambda t: float(sum(np.abs(np.asarray(a)).sum() for a in jax.tree.leaves(t)))
    assert norm(g["conv1"]) == 0 and norm(g["layer1_block0"]) == 0
    assert norm(g["layer2_block0"]) > 0 and norm(g["layer4_block0"]) > 0


# ----------------------------------------------------------------------------- fused GroupNorm
@pytest.mark.parametrize("shape,groups", [((2, 5, 7, 32), 8), ((3, 4, 6), 2), ((2, 3, 3, 64), 32)])
def test_fused_group_norm_equals_flax_values_and_gradients(shape, groups):
    import flax.linen as nn
    from jaxtog.models.norm import GroupNorm
    rng = np.random.default_rng(shape[-1])
    x = jnp.asarray(rng.normal(1.5, 2.0, shape), jnp.float32)       # off-centre: the mean matters
    w = jnp.asarray(rng.normal(size=shape), jnp.float32)
    ref = nn.GroupNorm(num_groups=groups, epsilon=1e-5)
    p = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape), a.dtype), ref.init(jax.random.key(0), x))
    for relu in (False, True):
        act = jax.nn.relu if relu else (lambda y: y)
        f_ref = jax.jit(jax.value_and_grad(lambda p, x: jnp.sum(act(ref.apply(p, x)) * w), argnums=(0, 1)))
        f_new = jax.jit(jax.value_and_grad(lambda p, x: jnp.sum(GroupNorm(groups, relu=relu).apply(p, x) * w),
                                           argnums=(0, 1)))
        (v1, g1), (v2, g2) = f_ref(p, x), f_new(p, x)
        np.testing.assert_allclose(float(v2), float(v1), rtol=1e-4)
        for a, b in zip(jax.tree.leaves(g2), jax.tree.leaves(g1)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_fused_group_norm_in_bfloat16_stays_close_to_float32():
    from jaxtog.models.norm import group_norm
    rng = np.random.default_rng(7)
    x = rng.normal(3.0, 2.0, (2, 16, 16, 64)).astype(np.float32)
    scale, bias = rng.normal(size=64).astype(np.float32), rng.normal(size=64).astype(np.float32)
    fn = jax.jit(lambda x: group_norm(x, scale, bias, 32, 1e-5, True))
    y16, y32 = fn(jnp.asarray(x, jnp.bfloat16)), fn(jnp.asarray(x))
    assert y16.dtype == jnp.bfloat16 and bool(jnp.all(y16 >= 0))
    err = np.linalg.norm(np.asarray(y16, np.float32) - np.asarray(y32)) / np.linalg.norm(np.asarray(y32))
    assert err < 1e-2


def test_resnet_norm_impls_share_parameters_and_function():
    from jaxtog.models.gsmr import compile_once
    from jaxtog.models.resnet import build_resnet
    x = jnp.asarray(np.random.default_rng(8).normal(size=(2, 64, 64, 3)), jnp.float32)   # C5 2x2: 8 values a group
    models = {impl: build_resnet("resnet_tiny", module_name=None, norm_impl=impl) for impl in ("flax", "fused")}
    trees = {impl: compile_once(m.init, jax.random.key(0), x)(jax.random.key(0), x) for impl, m in models.items()}
    assert jax.tree.structure(trees["flax"]) == jax.tree.structure(trees["fused"])
    for a, b in zip(jax.tree.leaves(trees["flax"]), jax.tree.leaves(trees["fused"])):
        assert a.shape == b.shape and np.array_equal(np.asarray(a), np.asarray(b))
    rng = np.random.default_rng(9)
    params = jax.tree.map(lambda a: jnp.asarray(a + rng.normal(0, 0.2, a.shape), a.dtype), trees["flax"])
    out = {}
    for impl, m in models.items():
        f = jax.value_and_grad(lambda p: sum(jnp.sum(jnp.sin(v)) for v in m.apply(p, x).values()))
        out[impl] = compile_once(f, params)(params)
    np.testing.assert_allclose(float(out["fused"][0]), float(out["flax"][0]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(out["fused"][1]), jax.tree.leaves(out["flax"][1])):
        assert np.linalg.norm(np.asarray(a) - np.asarray(b)) <= 1e-4 * np.linalg.norm(np.asarray(b)) + 1e-6


# ----------------------------------------------------------------------------- speed switches, whole model
@pytest.mark.slow
def test_speed_switches_keep_the_gsmr_losses_and_gradients():
    # The detector core's switches (norm_impl, roi_align_impl, nms_impl, proposal_topk) on a
    # tiny float32 GSMR-CNN: same parameter tree, same losses, same gradients to rounding.
    from jaxtog.models.detector import EXACT_SPEED_SWITCHES
    from jaxtog.models.gsmr import GSMRCNN, compile_once, dummy_batch, init_variables, tiny_config
    base = tiny_config()
    batch = dummy_batch(base, 2, 0)
    variables = init_variables(base, jax.random.key(0))

    def run(cfg):
        model = GSMRCNN(cfg)
        fn = lambda v, b: jax.value_and_grad(
            lambda p: model.apply({**v, "params": p}, b, rngs={"sample": jax.random.key(1)})[0]["total"])(v["params"])
        return compile_once(fn, variables, batch)(variables, batch)

    ref_loss, ref_grad = run(base)
    for sw in (EXACT_SPEED_SWITCHES,):
        cfg = base.replace(**sw)
        shapes = jax.eval_shape(lambda k: init_variables(cfg, k), jax.random.key(0))
        assert jax.tree.structure(shapes) == jax.tree.structure(variables)
        loss, grad = run(cfg)
        np.testing.assert_allclose(float(loss), float(ref_loss), rtol=1e-4, err_msg=str(sw))
        num = sum(float(jnp.sum((a - b) ** 2)) for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(ref_grad)))
        den = sum(float(jnp.sum(b ** 2)) for b in jax.tree.leaves(ref_grad))
        assert (num / den) ** 0.5 < 1e-3, (sw, (num / den) ** 0.5)


def test_mask_head_fused_norm_is_the_flax_norm():
    """MaskHead(norm_impl="fused") loads the flax head's parameters and computes the same
    logits and input gradients (float32, to rounding)."""
    from jaxtog.models.heads import MaskHead
    x = jax.random.normal(jax.random.key(3), (2, 3, 7, 7, 24), jnp.float32)
    flax_head = MaskHead(channels=16, num_convs=2, norm_impl="flax")
    fused_head = MaskHead(channels=16, num_convs=2, norm_impl="fused")
    params = flax_head.init(jax.random.key(0), x)
    assert jax.tree.structure(params) == jax.tree.structure(fused_head.init(jax.random.key(0), x))
    np.testing.assert_allclose(fused_head.apply(params, x), flax_head.apply(params, x), rtol=1e-5, atol=1e-5)
    loss = lambda head: lambda v: jnp.sum(jnp.sin(head.apply(params, v)))
    g_fused, g_flax = jax.grad(loss(fused_head))(x), jax.grad(loss(flax_head))(x)
    assert float(jnp.linalg.norm(g_fused - g_flax) / jnp.linalg.norm(g_flax)) < 1e-4   # float32 rounding
