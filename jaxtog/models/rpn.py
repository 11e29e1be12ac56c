"""Region proposal network: a head shared by all pyramid levels, and padded proposals.

The head is a 3x3 conv + ReLU, then 1x1 convs to ``A`` objectness logits and ``4A``
box deltas per cell (A = anchors per cell). Outputs of all levels are flattened in the
anchor order of :func:`jaxtog.models.anchors.pyramid_anchors`.

Proposals per image: top-k objectness over all levels, decode, clip to the image, drop
degenerate boxes, greedy NMS, keep a fixed number with a validity mask.

Speed options that keep the result (``tests/test_nms.py``): ``nms_impl`` (see
:mod:`jaxtog.models.nms`) and ``topk="per_level"``: the top ``k`` of each level first
(``min(k, level size)`` each, smaller sorts), then the top ``k`` of their union -- the
same boxes as one top-k over all levels (each level's share of the global top k is
inside its own top k), in the same order but for exactly tied scores. Detectron2's
per-level *NMS* (which keeps more boxes and costs more) is not offered.
"""
from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxtog.geometry import clip_boxes, decode_boxes
from jaxtog.models.losses import binary_logistic_loss, box_regression_loss
from jaxtog.models.nms import nms

PROPOSAL_TOPK = ("global", "per_level")
FPN_STRIDES = (4, 8, 16, 32, 64)      # P2..P6 (the detector core's STRIDES)
from jaxtog.models.sampling import box_targets, label_anchors, sample_labels, sample_rois


class RPNHead(nn.Module):
    """``[B, H, W, C]`` per level -> ``logits [B, N]``, ``deltas [B, N, 4]`` float32."""

    num_anchors: int = 3
    channels: int = 256
    dtype: Any = jnp.float32

    def setup(self):
        init = nn.initializers.normal(0.01)
        kw = dict(dtype=self.dtype, param_dtype=jnp.float32, kernel_init=init)
        self.conv = nn.Conv(self.channels, (3, 3), padding=((1, 1), (1, 1)), **kw)
        self.cls = nn.Conv(self.num_anchors, (1, 1), **kw)
        self.box = nn.Conv(4 * self.num_anchors, (1, 1), **kw)

    def __call__(self, levels: Sequence[jax.Array]) -> tuple[jax.Array, jax.Array]:
        logits, deltas = [], []
        for x in levels:
            h = nn.relu(self.conv(x))
            b = x.shape[0]
            logits.append(self.cls(h).reshape(b, -1))
            deltas.append(self.box(h).reshape(b, -1, 4))
        return (jnp.concatenate(logits, 1).astype(jnp.float32),
                jnp.concatenate(deltas, 1).astype(jnp.float32))


def level_sizes(image_hw: tuple[int, int], num_anchors_total: int,
                strides: Sequence[int] = FPN_STRIDES) -> tuple[int, ...]:
    """Anchors per level of the pyramid of an ``image_hw`` image (each stride-2 stage
    rounds up), checked against the total; the anchors per cell follow from it."""
    h, w = image_hw
    cells, prev = [], 1
    for s in strides:
        while prev < s:
            h, w, prev = -(-h // 2), -(-w // 2), prev * 2
        cells.append(h * w)
    per_cell, rem = divmod(num_anchors_total, sum(cells))
    if rem or per_cell < 1:
        raise ValueError(f"{num_anchors_total} anchors do not fit the P2..P6 grids {cells} of a {image_hw} image")
    return tuple(c * per_cell for c in cells)


def top_k_per_level(logits: jax.Array, k: int, sizes: Sequence[int]) -> tuple[jax.Array, jax.Array]:
    """``jax.lax.top_k(logits, k)`` of ``logits [N]`` (levels concatenated, ``sizes``)
    through per-level top-k: the top ``min(k, size)`` of each level, then of their union."""
    vals, idx, off = [], [], 0
    for n in sizes:
        v, i = jax.lax.top_k(logits[off:off + n], min(k, n))
        vals.append(v)
        idx.append(i + off)
        off += n
    top, j = jax.lax.top_k(jnp.concatenate(vals), k)
    return top, jnp.concatenate(idx)[j]


def propose_one(logits: jax.Array, deltas: jax.Array, anchors: jax.Array, height: int, width: int,
                pre_nms_topk: int, post_nms_topk: int, nms_iou: float,
                box_weights: Sequence[float], min_size: float = 1e-3, nms_impl: str = "fixed_point",
                topk: str = "global"):
    """Proposals of one image.

    ``logits [N]``, ``deltas [N, 4]``, ``anchors [N, 4]`` -> ``boxes [K, 4]``,
    ``scores [K]`` (logits), ``valid [K] bool``; K = ``post_nms_topk``. Invalid slots
    are zero boxes with score -inf. ``nms_impl``, ``topk``: the speed options of the
    module docstring.
    """
    if topk not in PROPOSAL_TOPK:
        raise ValueError(f"proposal_topk must be one of {PROPOSAL_TOPK}, got {topk!r}")
    k = min(pre_nms_topk, logits.shape[0])
    if topk == "per_level":
        scores, idx = top_k_per_level(logits, k, level_sizes((height, width), logits.shape[0]))
    else:
        scores, idx = jax.lax.top_k(logits, k)
    boxes = clip_boxes(decode_boxes(deltas[idx], anchors[idx], box_weights), height, width)
    ok = ((boxes[:, 2] - boxes[:, 0]) > min_size) & ((boxes[:, 3] - boxes[:, 1]) > min_size)
    ok = ok & jnp.isfinite(scores)
    keep, valid = nms(boxes, scores, nms_iou, post_nms_topk, ok, nms_impl)
    boxes = jnp.where(valid[:, None], boxes[keep], 0.0)
    scores = jnp.where(valid, scores[keep], -jnp.inf)
    return boxes, scores, valid


@jax.named_scope("proposals")   # names its ops in profiles (eval.profile_summary)
def propose(logits: jax.Array, deltas: jax.Array, anchors: jax.Array, image_hw: tuple[int, int],
            pre_nms_topk: int, post_nms_topk: int, nms_iou: float,
            box_weights: Sequence[float] = (10.0, 10.0, 5.0, 5.0), nms_impl: str = "fixed_point",
            topk: str = "global"):
    """Batched :func:`propose_one` (no gradient flows into proposals):
    ``[B, N]``, ``[B, N, 4]`` -> ``[B, K, 4]``, ``[B, K]``, ``[B, K]``."""
    logits, deltas = jax.lax.stop_gradient(logits), jax.lax.stop_gradient(deltas)
    h, w = image_hw
    fn = lambda l, d: propose_one(l, d, anchors, h, w, pre_nms_topk, post_nms_topk, nms_iou,
                                  tuple(box_weights), nms_impl=nms_impl, topk=topk)
    return jax.vmap(fn)(logits, deltas)


@jax.named_scope("rpn_loss")   # names its ops in profiles (eval.profile_summary)
def rpn_losses(key: jax.Array, logits: jax.Array, deltas: jax.Array, anchors: jax.Array,
               gt_boxes: jax.Array, gt_valid: jax.Array, batch_per_image: int = 256,
               positive_fraction: float = 0.5, pos_iou: float = 0.7, neg_iou: float = 0.3,
               box_weights: Sequence[float] = (10.0, 10.0, 5.0, 5.0)):
    """RPN objectness BCE over a fixed random sample of anchors per image and smooth-L1
    of the sampled positives' deltas.

    ``logits [B, N]``, ``deltas [B, N, 4]``, ``anchors [N, 4]``, ``gt_boxes [B, I, 4]``,
    ``gt_valid [B, I]`` -> ``(class_loss, box_loss, mean positives per image)``.
    """
    bsz = logits.shape[0]

    def one(k, lg, dl, g, gv):
        labels, matched = label_anchors(anchors, g, gv, pos_iou, neg_iou)
        s = sample_labels(k, labels, batch_per_image, positive_fraction)
        tgt = box_targets(g, matched[s.index], anchors[s.index], box_weights)
        return lg[s.index], s.positive, s.valid, dl[s.index], tgt, s.num_pos

    lg, pos, valid, dl, tgt, npos = jax.vmap(one)(jax.random.split(key, bsz), logits, deltas,
                                                  gt_boxes, gt_valid)
    return (binary_logistic_loss(lg, pos, valid), box_regression_loss(dl, tgt, pos),
            jnp.mean(npos.astype(jnp.float32)))


def rpn_losses_and_rois(key: jax.Array, logits: jax.Array, deltas: jax.Array, anchors: jax.Array,
                        gt_boxes: jax.Array, gt_valid: jax.Array, image_hw: tuple[int, int], c: Any):
    """The training-time RPN stage both assemblies share: RPN losses on sampled anchors,
    padded proposals, then fixed-size RoI sampling per image.

    ``c`` is a detector config with the ``rpn_*``, ``roi_*`` and ``box_weights`` fields of
    :class:`~jaxtog.models.gsmr.GSMRConfig` (and, where it has them, ``nms_impl`` and
    ``proposal_topk``). Returns
    ``(rpn_class, rpn_box, rpn_pos, proposals [B, R, 4], proposal_valid [B, R], roi)`` where
    ``roi`` is :func:`~jaxtog.models.sampling.sample_rois`' result batched over images.
    """
    k_rpn, k_roi = jax.random.split(key)
    rpn_class, rpn_box, rpn_pos = rpn_losses(k_rpn, logits, deltas, anchors, gt_boxes, gt_valid,
                                             c.rpn_batch_per_image, c.rpn_positive_fraction,
                                             c.rpn_pos_iou, c.rpn_neg_iou, c.box_weights)
    proposals, _, pvalid = propose(logits, deltas, anchors, image_hw, c.rpn_pre_nms_topk,
                                   c.rpn_post_nms_topk, c.rpn_nms_iou, c.box_weights,
                                   getattr(c, "nms_impl", "fixed_point"), getattr(c, "proposal_topk", "global"))
    roi = jax.vmap(lambda k, p, v, g, gv: sample_rois(
        k, p, v, g, gv, c.roi_batch_per_image, c.roi_positive_fraction, c.roi_fg_iou))(
            jax.random.split(k_roi, gt_boxes.shape[0]), proposals, pvalid, gt_boxes, gt_valid)
    return rpn_class, rpn_box, rpn_pos, proposals, pvalid, roi
