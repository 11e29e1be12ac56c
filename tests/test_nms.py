"""NMS and proposal speed options keep their results: the bit-packed, partly unrolled
greedy NMS ("packed") keeps exactly the fixed-point one's boxes (random clustered sets,
sizes around the 32-bit word boundary, chains longer than the unrolled rounds, batches
under vmap, the numpy greedy reference), and the per-level top-k equals one global top-k."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.geometry import box_iou
from jaxtog.models.anchors import pyramid_anchors
from jaxtog.models.nms import (NMS_IMPLS, UNROLLED_ROUNDS, batched_nms, greedy_keep, nms, select_detections,
                               suppression_bits)
from jaxtog.models.rpn import level_sizes, propose, top_k_per_level


def _clustered(rng, n, clusters=8, spread=6.0):
    c = rng.uniform(0, 200, size=(clusters, 2))[rng.integers(0, clusters, n)] + rng.normal(0, spread, (n, 2))
    wh = rng.uniform(8, 40, (n, 2))
    return np.concatenate([c - wh / 2, c + wh / 2], 1).astype(np.float32)


def _np_greedy(boxes, valid, thr):
    """Greedy NMS of boxes in the given (score) order, invalid ones skipped."""
    iou = np.asarray(box_iou(boxes, boxes))
    keep = np.zeros(len(boxes), bool)
    for j in range(len(boxes)):
        keep[j] = valid[j] and not np.any(keep[:j] & (iou[:j, j] > thr))
    return keep


_keep = jax.jit(lambda b, v, thr, impl: greedy_keep(b, v, thr, impl=impl, return_rounds=True),
                static_argnames=("thr", "impl"))


@pytest.mark.parametrize("n", [1, 31, 32, 33, 257])
def test_packed_keeps_exactly_the_fixed_point_boxes(n):
    rng = np.random.default_rng(n)
    for trial in range(3):
        boxes = _clustered(rng, n, clusters=max(1, n // 12))
        valid = rng.uniform(size=n) > 0.15
        for thr in (0.3, 0.7):
            ref = _np_greedy(boxes, valid, thr)
            for impl in NMS_IMPLS:
                keep, _ = _keep(boxes, valid, thr=thr, impl=impl)
                np.testing.assert_array_equal(np.asarray(keep), ref, err_msg=f"{impl} n={n} thr={thr} trial {trial}")


def test_suppression_bits_pack_the_upper_triangle():
    rng = np.random.default_rng(1)
    boxes = _clustered(rng, 70, clusters=4)
    valid = rng.uniform(size=70) > 0.2
    bits = np.asarray(suppression_bits(jnp.asarray(boxes), jnp.asarray(valid), 0.5))
    assert bits.shape == (3, 70) and bits.dtype == np.uint32
    iou = np.asarray(box_iou(boxes, boxes))
    i, j = np.meshgrid(np.arange(70), np.arange(70), indexing="ij")
    want = (iou > 0.5) & (i < j) & valid[:, None]
    got = (bits[i // 32, j] >> (i % 32).astype(np.uint32)) & 1
    np.testing.assert_array_equal(got.astype(bool), want)


def test_a_chain_longer_than_the_unrolled_rounds_is_still_exact():
    # Boxes shifted by 1/4 width along a row, scores falling along it: each overlaps the next
    # (IoU 0.6 > 0.5) but not the one after (IoU 1/3), so greedy keeps every other box and
    # the fixed point needs one round per box of the chain.
    n = 3 * UNROLLED_ROUNDS + 5
    x = np.arange(n, dtype=np.float32) * 2.5
    boxes = np.stack([x, np.zeros(n), x + 10, np.full(n, 10.0)], 1).astype(np.float32)
    valid = np.ones(n, bool)
    want = np.arange(n) % 2 == 0
    for impl in NMS_IMPLS:
        keep, rounds = _keep(boxes, valid, thr=0.5, impl=impl)
        np.testing.assert_array_equal(np.asarray(keep), want, err_msg=impl)
        assert int(rounds) > UNROLLED_ROUNDS + 1, (impl, int(rounds))


def test_nms_slots_and_batches_agree_between_impls():
    rng = np.random.default_rng(2)
    b, n = 4, 300
    boxes = np.stack([_clustered(rng, n, clusters=6 + 4 * i) for i in range(b)])
    scores = rng.normal(size=(b, n)).astype(np.float32)
    valid = rng.uniform(size=(b, n)) > 0.1
    out = {impl: jax.jit(lambda x, s, v, impl=impl: batched_nms(x, s, 0.5, 64, v, impl))(boxes, scores, valid)
           for impl in NMS_IMPLS}
    for a, r in zip(out["packed"], out["fixed_point"]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(r))
    idx, ok = map(np.asarray, jax.jit(lambda x, s, v: nms(x, s, 0.5, 64, v, "packed"))(boxes[0], scores[0], valid[0]))
    order = np.argsort(-np.where(valid[0], scores[0], -np.inf), kind="stable")
    ref = order[_np_greedy(boxes[0][order], valid[0][order], 0.5)]
    k = min(len(ref), 64)
    assert ok.sum() == k
    np.testing.assert_array_equal(idx[:k], ref[:k])


def test_select_detections_agree_between_impls():
    rng = np.random.default_rng(3)
    b, r = 2, 120
    rois = jnp.asarray(np.stack([_clustered(rng, r, clusters=10) for _ in range(b)]))
    logits = jnp.asarray(rng.normal(0, 2, (b, r, 2)), jnp.float32)
    deltas = jnp.asarray(rng.normal(0, 0.1, (b, r, 2, 4)), jnp.float32)
    valid = jnp.asarray(rng.uniform(size=(b, r)) > 0.1)
    run = lambda impl: jax.jit(lambda *a: select_detections(*a, (220, 220), (10.0, 10.0, 5.0, 5.0), 0.5, 0.3, 20,
                                                            nms_impl=impl))(logits, deltas, rois, valid)
    got, ref = run("packed"), run("fixed_point")
    assert int(ref[2].sum()) > 5
    for a, c in zip(got, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


def test_per_level_top_k_is_the_global_top_k():
    rng = np.random.default_rng(4)
    sizes = (3840, 960, 240, 60, 18)
    logits = jnp.asarray(rng.normal(size=sum(sizes)), jnp.float32)
    for k in (50, 500, 1000):              # above the small levels' sizes too
        v1, i1 = jax.jit(lambda x: top_k_per_level(x, k, sizes))(logits)
        v2, i2 = jax.lax.top_k(logits, k)
        np.testing.assert_array_equal(np.asarray(i1), np.asarray(i2))
        np.testing.assert_array_equal(np.asarray(v1), np.asarray(v2))


def test_proposals_agree_across_topk_and_nms_options():
    rng = np.random.default_rng(5)
    hw = (128, 160)
    shapes = [(-(-hw[0] // s), -(-hw[1] // s)) for s in (4, 8, 16, 32, 64)]
    anchors, _ = pyramid_anchors(shapes, (4, 8, 16, 32, 64), (32, 64, 128, 256, 512), (0.5, 1.0, 2.0))
    n = anchors.shape[0]
    assert level_sizes(hw, n) == tuple(3 * h * w for h, w in shapes)
    logits = jnp.asarray(rng.normal(size=(2, n)), jnp.float32)
    deltas = jnp.asarray(rng.normal(0, 0.2, (2, n, 4)), jnp.float32)
    run = lambda impl, topk: jax.jit(lambda l, d: propose(l, d, jnp.asarray(anchors), hw, 600, 100, 0.7,
                                                          nms_impl=impl, topk=topk))(logits, deltas)
    ref = run("fixed_point", "global")
    assert int(ref[2].sum()) > 50
    for impl, topk in (("packed", "global"), ("fixed_point", "per_level"), ("packed", "per_level")):
        for a, r in zip(run(impl, topk), ref):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(r), err_msg=f"{impl} {topk}")


def test_bad_options_are_clear_errors():
    with pytest.raises(ValueError, match="nms_impl must be one of"):
        greedy_keep(jnp.zeros((4, 4)), jnp.ones(4, bool), 0.5, impl="bitmask")
    with pytest.raises(ValueError, match="do not fit the P2..P6 grids"):
        level_sizes((128, 160), 1000)
    with pytest.raises(ValueError, match="proposal_topk must be one of"):
        propose(jnp.zeros((1, 15)), jnp.zeros((1, 15, 4)), jnp.zeros((15, 4)), (32, 32), 10, 5, 0.7, topk="level")
