"""Padded, jit-friendly greedy non-maximum suppression with static output shapes.

Greedy NMS keeps box j (in descending score order) iff no kept box i < j overlaps it
above the threshold. We compute the strictly upper-triangular suppression matrix once
and iterate ``keep <- valid & ~any_i(keep_i & S_ij)`` from ``keep = valid``. After t
rounds the first t boxes are final (box j only reads boxes before it), and the greedy
answer is the unique fixed point, so stopping at the first round that changes nothing
gives exactly greedy NMS. The number of rounds is the longest suppression chain
(typically < 20 for RPN proposals), each one a fused [N, N] reduction, instead of N
sequential steps.

Two implementations of these rounds (``impl``; identical kept sets, ``tests/test_nms.py``):

* ``"fixed_point"``: the bool ``[N, N]`` matrix, a while loop from the first round on.
  On a GPU each round of a while loop reads its predicate back to the host, and under
  ``vmap`` the loop runs as many rounds as the worst image needs.
* ``"packed"``: the matrix packed 32 suppressors to a uint32 word (``[ceil(N/32), N]``,
  1/8 of the bytes: 16 MB for 32 images x 2,000 boxes, which stays in an H100's L2),
  ``unrolled_rounds`` rounds as straight-line code, then the same exact while loop for
  whatever chain is longer (its predicate read once when the unrolled rounds sufficed).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxtog.geometry import box_iou, clip_boxes, decode_boxes

NMS_IMPLS = ("fixed_point", "packed")
UNROLLED_ROUNDS = 8


def _check_impl(impl: str) -> None:
    if impl not in NMS_IMPLS:
        raise ValueError(f"nms_impl must be one of {NMS_IMPLS}, got {impl!r}")


def _converge(step, keep0: jax.Array, max_rounds: int, unrolled: int = 0):
    """Iterate ``keep <- step(keep)`` from ``keep0`` until nothing changes (or
    ``max_rounds`` rounds): ``unrolled`` rounds first, then a while loop. Returns
    ``(keep, rounds)``; ``rounds`` counts the steps run, the confirming one included."""
    keep, r = keep0, 0
    for _ in range(min(unrolled, max_rounds - 1)):
        keep, r = step(keep), r + 1

    def cond(state):
        keep, prev, r = state
        return jnp.any(keep != prev) & (r < max_rounds)

    def body(state):
        keep, _, r = state
        return step(keep), keep, r + 1

    keep, _, rounds = jax.lax.while_loop(cond, body, (step(keep), keep, jnp.int32(r + 1)))
    return keep, rounds


def suppression_bits(boxes: jax.Array, valid: jax.Array, iou_threshold: float) -> jax.Array:
    """Packed suppression matrix of boxes sorted by descending score: word ``w`` of
    column j has bit t set iff box ``i = 32 w + t`` (i < j, valid) overlaps box j above the
    threshold. ``[N, 4]``, ``[N]`` -> ``[ceil(N / 32), N] uint32``."""
    n = boxes.shape[0]
    nw = -(-n // 32)
    pad = nw * 32 - n
    bi = jnp.pad(boxes, ((0, pad), (0, 0)))
    vi = jnp.pad(valid, (0, pad))
    i = jnp.arange(nw * 32)
    sup = (box_iou(bi, boxes) > iou_threshold) & (i[:, None] < jnp.arange(n)[None, :]) & vi[:, None]
    bits = jnp.left_shift(jnp.uint32(1), jnp.arange(32, dtype=jnp.uint32))
    return jnp.sum(jnp.where(sup.reshape(nw, 32, n), bits[None, :, None], jnp.uint32(0)), axis=1,
                   dtype=jnp.uint32)


def _pack(keep: jax.Array, nw: int) -> jax.Array:
    """``[N] bool`` -> ``[nw] uint32`` (bit t of word w = element 32 w + t)."""
    k = jnp.pad(keep, (0, nw * 32 - keep.shape[0])).reshape(nw, 32)
    bits = jnp.left_shift(jnp.uint32(1), jnp.arange(32, dtype=jnp.uint32))
    return jnp.sum(jnp.where(k, bits[None, :], jnp.uint32(0)), axis=1, dtype=jnp.uint32)


@jax.named_scope("nms")   # names its ops in profiles (eval.profile_summary)
def greedy_keep(boxes: jax.Array, valid: jax.Array, iou_threshold: float,
                max_rounds: int | None = None, impl: str = "fixed_point",
                unrolled_rounds: int = UNROLLED_ROUNDS, return_rounds: bool = False):
    """Greedy NMS over boxes ALREADY sorted by descending score.

    Args:
      boxes: ``[N, 4] float32``; valid: ``[N] bool`` (invalid boxes are neither kept nor
        suppress others).
      max_rounds: cap on fixed-point rounds (default N: always exact).
      impl: one of :data:`NMS_IMPLS` (module docstring); ``unrolled_rounds`` for "packed".
      return_rounds: also return the rounds run (int32; a diagnostic).
    Returns:
      ``keep [N] bool`` (and the rounds).
    """
    _check_impl(impl)
    n = boxes.shape[0]
    cap = max_rounds or n
    if impl == "packed":
        sup = suppression_bits(boxes, valid, iou_threshold)
        nw = sup.shape[0]

        def step(keep):
            hit = jnp.any((_pack(keep, nw)[:, None] & sup) != 0, axis=0)
            return valid & ~hit

        keep, rounds = _converge(step, valid, cap, unrolled_rounds)
    else:
        idx = jnp.arange(n)
        sup = (box_iou(boxes, boxes) > iou_threshold) & (idx[:, None] < idx[None, :])
        sup = sup & valid[:, None]

        def step(keep):
            return valid & ~jnp.any(sup & keep[:, None], axis=0)

        keep, rounds = _converge(step, valid, cap)
    return (keep, rounds) if return_rounds else keep


def nms(boxes: jax.Array, scores: jax.Array, iou_threshold: float, max_output: int,
        valid: jax.Array | None = None, impl: str = "fixed_point") -> tuple[jax.Array, jax.Array]:
    """Greedy NMS of one image with a fixed output count.

    Args:
      boxes: ``[N, 4] float32``; scores: ``[N]``; valid: ``[N] bool`` or None (all).
      max_output: static number of output slots; impl: one of :data:`NMS_IMPLS`.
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
    keep = greedy_keep(boxes[order], valid[order], iou_threshold, impl=impl)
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
                valid: jax.Array | None = None, impl: str = "fixed_point") -> tuple[jax.Array, jax.Array]:
    """:func:`nms` over a leading batch axis: ``[B, N, 4]`` -> ``[B, max_output]`` x 2."""
    if valid is None:
        valid = jnp.ones(scores.shape, bool)
    return jax.vmap(lambda b, s, v: nms(b, s, iou_threshold, max_output, v, impl))(boxes, scores, valid)


def top_detections(boxes: jax.Array, scores: jax.Array, valid: jax.Array, iou_threshold: float,
                   score_threshold: float, max_detections: int,
                   impl: str = "fixed_point") -> tuple[jax.Array, jax.Array]:
    """Score threshold + NMS + top ``max_detections`` over a batch.

    ``boxes [B, N, 4]``, ``scores [B, N]``, ``valid [B, N]`` -> ``indices [B, D]``,
    ``valid [B, D]``, sorted by score.
    """
    ok = valid & (scores >= score_threshold)
    return batched_nms(boxes, scores, iou_threshold, max_detections, ok, impl)


@jax.named_scope("select_detections")   # names its ops in profiles (eval.profile_summary)
def select_detections(cls_logits: jax.Array, box_deltas: jax.Array, rois: jax.Array, roi_valid: jax.Array,
                      image_hw: tuple[int, int], box_weights, iou_threshold: float, score_threshold: float,
                      max_detections: int, target_class: int = 1, nms_impl: str = "fixed_point"):
    """Box-head outputs -> final detections (Mask R-CNN inference).

    ``cls_logits [B, R, K]``, ``box_deltas [B, R, K, 4]``, ``rois [B, R, 4]``,
    ``roi_valid [B, R]``: softmax score of ``target_class``, its deltas decoded on the
    RoIs and clipped, score threshold, NMS (``nms_impl``), top ``max_detections``.
    Returns ``boxes [B, D, 4]``, ``scores [B, D]``, ``valid [B, D]`` (invalid slots zero).
    """
    h, w = image_hw
    scores = jax.nn.softmax(cls_logits, axis=-1)[..., target_class]
    boxes = clip_boxes(decode_boxes(box_deltas[:, :, target_class], rois, box_weights), h, w)
    ok = roi_valid & ((boxes[..., 2] - boxes[..., 0]) > 1e-3) & ((boxes[..., 3] - boxes[..., 1]) > 1e-3)
    idx, valid = top_detections(boxes, scores, ok, iou_threshold, score_threshold, max_detections, nms_impl)
    fb = jnp.take_along_axis(boxes, idx[..., None], axis=1)
    fs = jnp.take_along_axis(scores, idx, axis=1)
    v = valid.astype(boxes.dtype)
    return jax.lax.stop_gradient(fb * v[..., None]), fs * v, valid
