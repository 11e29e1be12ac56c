"""Padded, jit-friendly greedy non-maximum suppression with static output shapes.

Greedy NMS keeps box j (in descending score order) iff no kept box i < j overlaps it
above the threshold. We compute the strictly upper-triangular suppression matrix once
and iterate ``keep <- valid & ~any_i(keep_i & S_ij)`` from ``keep = valid``. After t
rounds the first t boxes are final (box j only reads boxes before it), and the greedy
answer is the unique fixed point, so stopping at the first round that changes nothing
gives exactly greedy NMS. The number of rounds is the longest suppression chain
(typically < 20 for RPN proposals), each one a fused [N, N] reduction, instead of N
sequential steps.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxtog.geometry import box_iou, clip_boxes, decode_boxes


def greedy_keep(boxes: jax.Array, valid: jax.Array, iou_threshold: float,
                max_rounds: int | None = None) -> jax.Array:
    """Greedy NMS over boxes ALREADY sorted by descending score.

    Args:
      boxes: ``[N, 4] float32``; valid: ``[N] bool`` (invalid boxes are neither kept nor
        suppress others).
      max_rounds: cap on fixed-point rounds (default N: always exact).
    Returns:
      ``keep [N] bool``.
    """
    n = boxes.shape[0]
    idx = jnp.arange(n)
    sup = (box_iou(boxes, boxes) > iou_threshold) & (idx[:, None] < idx[None, :])
    sup = sup & valid[:, None]

    def step(keep):
        return valid & ~jnp.any(sup & keep[:, None], axis=0)

    def cond(state):
        keep, prev, r = state
        return jnp.any(keep != prev) & (r < (max_rounds or n))

    def body(state):
        keep, _, r = state
        return step(keep), keep, r + 1

    keep0 = valid
    keep, _, _ = jax.lax.while_loop(cond, body, (step(keep0), keep0, jnp.int32(1)))
    return keep


def nms(boxes: jax.Array, scores: jax.Array, iou_threshold: float, max_output: int,
        valid: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Greedy NMS of one image with a fixed output count.

    Args:
      boxes: ``[N, 4] float32``; scores: ``[N]``; valid: ``[N] bool`` or None (all).
      max_output: static number of output slots.
    Returns:
      ``indices [max_output] int32`` into the inputs, kept boxes first in descending
      score order, and ``valid [max_output] bool`` (False for padding slots, whose index
      is that of some suppressed or invalid box).
    """
    n = boxes.shape[0]
    if valid is None:
        valid = jnp.ones((n,), bool)
    key = jnp.where(valid, scores.astype(jnp.float32), -jnp.inf)
    order = jnp.argsort(-key)
    keep = greedy_keep(boxes[order], valid[order], iou_threshold)
    # Kept boxes first, each group in score order; ints < 2**24 are exact in float32.
    rank = jnp.arange(n, dtype=jnp.float32)
    slot_key = jnp.where(keep, 2.0 * n - rank, n - rank)
    k = min(max_output, n)
    _, sel = jax.lax.top_k(slot_key, k)
    out_idx, out_valid = order[sel], keep[sel]
    if k < max_output:
        pad = max_output - k
        out_idx = jnp.concatenate([out_idx, jnp.zeros((pad,), out_idx.dtype)])
        out_valid = jnp.concatenate([out_valid, jnp.zeros((pad,), bool)])
    return out_idx.astype(jnp.int32), out_valid


def batched_nms(boxes: jax.Array, scores: jax.Array, iou_threshold: float, max_output: int,
                valid: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """:func:`nms` over a leading batch axis: ``[B, N, 4]`` -> ``[B, max_output]`` x 2."""
    if valid is None:
        valid = jnp.ones(scores.shape, bool)
    return jax.vmap(lambda b, s, v: nms(b, s, iou_threshold, max_output, v))(boxes, scores, valid)


def top_detections(boxes: jax.Array, scores: jax.Array, valid: jax.Array, iou_threshold: float,
                   score_threshold: float, max_detections: int) -> tuple[jax.Array, jax.Array]:
    """Score threshold + NMS + top ``max_detections`` over a batch.

    ``boxes [B, N, 4]``, ``scores [B, N]``, ``valid [B, N]`` -> ``indices [B, D]``,
    ``valid [B, D]``, sorted by score.
    """
    ok = valid & (scores >= score_threshold)
    return batched_nms(boxes, scores, iou_threshold, max_detections, ok)


@jax.named_scope("select_detections")   # names its ops in profiles (eval.profile_summary)
def select_detections(cls_logits: jax.Array, box_deltas: jax.Array, rois: jax.Array, roi_valid: jax.Array,
                      image_hw: tuple[int, int], box_weights, iou_threshold: float, score_threshold: float,
                      max_detections: int, target_class: int = 1):
    """Box-head outputs -> final detections (Mask R-CNN inference).

    ``cls_logits [B, R, K]``, ``box_deltas [B, R, K, 4]``, ``rois [B, R, 4]``,
    ``roi_valid [B, R]``: softmax score of ``target_class``, its deltas decoded on the
    RoIs and clipped, score threshold, NMS, top ``max_detections``.
    Returns ``boxes [B, D, 4]``, ``scores [B, D]``, ``valid [B, D]`` (invalid slots zero).
    """
    h, w = image_hw
    scores = jax.nn.softmax(cls_logits, axis=-1)[..., target_class]
    boxes = clip_boxes(decode_boxes(box_deltas[:, :, target_class], rois, box_weights), h, w)
    ok = roi_valid & ((boxes[..., 2] - boxes[..., 0]) > 1e-3) & ((boxes[..., 3] - boxes[..., 1]) > 1e-3)
    idx, valid = top_detections(boxes, scores, ok, iou_threshold, score_threshold, max_detections)
    fb = jnp.take_along_axis(boxes, idx[..., None], axis=1)
    fs = jnp.take_along_axis(scores, idx, axis=1)
    v = valid.astype(boxes.dtype)
    return jax.lax.stop_gradient(fb * v[..., None]), fs * v, valid
