"""The two-stage detector core that every detector of the project extends.

image(s) -> ResNet -> FPN (P2..P6) -> [``features`` hook: e.g. Siamese fusion] -> RPN
(P2..P6) -> proposals -> RoI sampling (training) -> multi-level RoIAlign (P2..P5) ->
box/class head (class-specific deltas) -> [hooks: extra heads and their losses].

A detector extends another instead of copying it (scenic's ``CenterNet2Detector``
extends ``CenterNetDetector`` the same way)::

    DetectorConfig ── MaskDetectorConfig ── GSMRConfig, MaskRCNNConfig
                   └─ GraspRCNNConfig
    TwoStageDetector ── MaskDetector ── GSMRCNN (jaxtog.models.gsmr)
                     │               └─ MaskRCNN (jaxtog.models.mask_rcnn)
                     └─ GraspRCNN (jaxtog.models.grasp_rcnn)

Hooks a subclass overrides (each has the base behaviour documented on it):
``input_keys`` (the batch keys of the input images), ``features`` (images -> the
``{P2..P6}`` maps the RPN and heads read), ``ground_truth`` (the GT boxes trained on),
``roi_classes`` (the class label of each sampled RoI), ``roi_losses`` (extra losses on
the sampled RoIs), ``select_detections`` (box-head outputs -> final boxes),
``detection_outputs`` (extra per-detection outputs) and ``init_heads``. The stages
themselves are methods too (``pyramid``, ``rpn``, ``proposals``, ``head_pyramid``,
``pool``), so one component (RoIAlign, NMS, ...) can be swapped in one place.

Parameter names are the attribute names of ``setup`` (``backbone``, ``fpn``,
``rpn_head``, ``box_head``, then the extensions' heads), so checkpoints and
:mod:`jaxtog.weights` see one tree per assembly.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping, NamedTuple

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxtog.geometry import box_iou, clip_boxes, decode_boxes
from jaxtog.models import losses as L
from jaxtog.models.anchors import pyramid_anchors
from jaxtog.models.fpn import FPN, LEVELS
from jaxtog.models.heads import BoxHead, MaskHead
from jaxtog.models.nms import NMS_IMPLS, batched_nms, select_detections
from jaxtog.models.resnet import BACKBONES, NORM_IMPLS, build_resnet
from jaxtog.models.roi_align import ROI_ALIGN_IMPLS, FlatPyramid, flatten_levels, pyramid_roi_align
from jaxtog.models.rpn import PROPOSAL_TOPK, RPNHead, propose, rpn_losses_and_rois
from jaxtog.models.sampling import RoiSample, batch_gt_masks, box_targets, mask_targets, max_positives

HEAD_LEVELS = LEVELS[:4]          # P2..P5 feed the RoI heads
STRIDES = (4, 8, 16, 32, 64)
CORE_LOSS_NAMES = ("rpn_class", "rpn_box", "class", "box")


# ============================================================================ configs
@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """The fields every two-stage detector has. Hashable (a static jit argument).

    Subclasses add their own fields, may redeclare a field with their own default, and
    set the class variables ``loss_names`` / ``default_loss_weights``; ``loss_weights``
    given by the user override those defaults term by term. Errors name the subclass.
    """

    loss_names: ClassVar[tuple[str, ...]] = CORE_LOSS_NAMES
    default_loss_weights: ClassVar[Mapping[str, float]] = {k: 1.0 for k in CORE_LOSS_NAMES}
    tuple_fields: ClassVar[tuple[str, ...]] = ("image_size", "pixel_mean", "pixel_std", "anchor_scales",
                                               "anchor_ratios", "box_weights")

    backbone: str = "resnet50"             # resnet50 | resnet18 | resnet_tiny
    norm: str = "group"                    # group | frozen_bn (imported weights)
    freeze_at: int = 0                     # 2 = stem + layer1 frozen (torchvision, with imported weights)
    image_size: tuple[int, int] = (480, 640)
    pixel_mean: tuple[float, float, float] = (123.7, 116.8, 103.9)
    pixel_std: tuple[float, float, float] = (58.4, 57.1, 57.4)   # torchvision's; (1, 1, 1) = Matterport
    fpn_channels: int = 256
    anchor_scales: tuple[float, ...] = (32, 64, 128, 256, 512)
    anchor_ratios: tuple[float, ...] = (0.5, 1.0, 2.0)           # h / w
    rpn_channels: int = 256                # width of the RPN's shared 3x3 conv
    rpn_pre_nms_topk: int = 2000           # training
    rpn_pre_nms_topk_test: int = 1000
    rpn_post_nms_topk: int = 1000          # train and test
    rpn_nms_iou: float = 0.7
    rpn_batch_per_image: int = 256
    rpn_positive_fraction: float = 0.5
    rpn_pos_iou: float = 0.7
    rpn_neg_iou: float = 0.3
    roi_batch_per_image: int = 256
    roi_positive_fraction: float = 0.25
    roi_fg_iou: float = 0.5
    box_pool: int = 7
    sampling_ratio: int = 2                # RoIAlign samples per bin side
    box_weights: tuple[float, float, float, float] = (10.0, 10.0, 5.0, 5.0)
    fc_dim: int = 1024
    num_classes: int = 2                   # background + foreground classes
    max_detections: int = 100
    detection_nms_iou: float = 0.5
    detection_score_threshold: float = 0.5
    loss_weights: Mapping[str, float] = dataclasses.field(default_factory=dict)
    dtype: str = "bfloat16"                # compute dtype; params are float32
    # Speed switches (issue 14), each the same function to rounding, so the old form stays
    # the default until measured: eval.bench_gsmr --variants.
    norm_impl: str = "flax"                # flax | fused GroupNorm (jaxtog.models.norm)
    roi_align_impl: str = "gather"         # gather | gather_f32 | dense (jaxtog.models.roi_align)
    nms_impl: str = "fixed_point"          # fixed_point | packed (jaxtog.models.nms)
    proposal_topk: str = "global"          # global | per_level (jaxtog.models.rpn)

    def __post_init__(self):
        name = type(self).__name__
        unknown = set(self.loss_weights) - set(self.loss_names)
        if unknown:
            raise ValueError(f"{name}.loss_weights: unknown terms {sorted(unknown)}; known {self.loss_names}")
        lw = {k: float(self.default_loss_weights[k]) for k in self.loss_names}
        lw.update({k: float(v) for k, v in self.loss_weights.items()})
        object.__setattr__(self, "loss_weights", flax.core.FrozenDict(lw))
        for f in self.tuple_fields:
            object.__setattr__(self, f, tuple(getattr(self, f)))
        for ok, msg in self.checks():
            if not ok:
                raise ValueError(f"{name}: {msg}")

    def checks(self) -> list[tuple[bool, str]]:
        """``(condition, message)`` pairs; extend with ``super().checks() + [...]``."""
        return [
            (self.backbone in BACKBONES, f"backbone must be one of {sorted(BACKBONES)}, got {self.backbone!r}"),
            (self.norm in ("group", "frozen_bn"), f"norm must be 'group' or 'frozen_bn', got {self.norm!r}"),
            (len(self.image_size) == 2 and all(s % 32 == 0 and s > 0 for s in self.image_size),
             f"image_size must be (H, W) multiples of 32, got {self.image_size}"),
            (len(self.anchor_scales) == len(LEVELS), f"anchor_scales needs one scale per level {LEVELS}, got {self.anchor_scales}"),
            (self.dtype in ("bfloat16", "float32", "float16"), f"dtype must be bfloat16|float32|float16, got {self.dtype!r}"),
            (self.num_classes >= 2, f"num_classes must be >= 2 (background + classes), got {self.num_classes}"),
            (self.norm_impl in NORM_IMPLS, f"norm_impl must be one of {NORM_IMPLS}, got {self.norm_impl!r}"),
            (self.roi_align_impl in ROI_ALIGN_IMPLS,
             f"roi_align_impl must be one of {ROI_ALIGN_IMPLS}, got {self.roi_align_impl!r}"),
            (self.nms_impl in NMS_IMPLS, f"nms_impl must be one of {NMS_IMPLS}, got {self.nms_impl!r}"),
            (self.proposal_topk in PROPOSAL_TOPK, f"proposal_topk must be one of {PROPOSAL_TOPK}, got {self.proposal_topk!r}"),
        ]

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)

    @property
    def compute_dtype(self):
        return jnp.dtype(self.dtype)

    @property
    def feature_channels(self) -> int:
        """Channels of the maps the RPN and the RoI heads read."""
        return self.fpn_channels

    @property
    def num_positive_slots(self) -> int:
        """Static number of RoI slots that can hold positives."""
        return max_positives(self.roi_batch_per_image, self.roi_positive_fraction)


# The fast form of every speed switch above that keeps the function (GroupNorm in one
# fused pass, RoIAlign's backward accumulated in float32, NMS on packed bit masks, the
# proposal top-k per level): GSMR-CNN `paper` trained 343 -> 421 images/s and `quick`
# 456 -> 619 with all four (H200, 2026-12-24, eval.bench_gsmr variant "all"), the loss
# over 5 steps within 7e-4 of the reference. The GPU training configs turn them on;
# `paper` / `quick` keep the reference as the benchmark's base, `tiny` for the CPU tests.
EXACT_SPEED_SWITCHES: Mapping[str, str] = {"norm_impl": "fused", "roi_align_impl": "gather_f32",
                                           "nms_impl": "packed", "proposal_topk": "per_level"}


@dataclasses.dataclass(frozen=True)
class MaskDetectorConfig(DetectorConfig):
    """A detector with Mask R-CNN's mask head (trained on the positive RoI slots).
    Two classes (background, foreground): the mask is read at channel 1."""

    loss_names: ClassVar[tuple[str, ...]] = CORE_LOSS_NAMES + ("mask",)
    default_loss_weights: ClassVar[Mapping[str, float]] = {k: 1.0 for k in CORE_LOSS_NAMES + ("mask",)}

    mask_pool: int = 14
    mask_size: int = 28
    mask_rois_per_image: int | None = None  # mask (and grasp) training RoIs; None = all positive slots
    mask_head_channels: int = 256
    mask_head_convs: int = 4
    head_norm: str = "group"               # group | none (mask head, conv grasp head)

    def checks(self):
        return super().checks() + [
            (self.num_classes == 2, f"num_classes must be 2 (background, foreground), got {self.num_classes}"),
            (self.head_norm in ("group", "none"), f"head_norm must be 'group' or 'none', got {self.head_norm!r}"),
            (self.mask_size == 2 * self.mask_pool, f"mask_size ({self.mask_size}) must be 2 * mask_pool ({self.mask_pool})"),
            (self.mask_rois_per_image is None or self.mask_rois_per_image >= 1,
             f"mask_rois_per_image must be None or >= 1, got {self.mask_rois_per_image}"),
        ]

    @property
    def num_mask_rois(self) -> int:
        """RoI slots per image the mask (and grasp) branches train on (the first ones,
        which hold a random subset of the positives)."""
        p = self.num_positive_slots
        return p if self.mask_rois_per_image is None else min(p, self.mask_rois_per_image)


# ============================================================================ helpers
def normalize_image(image: jax.Array, mean, std, dtype) -> jax.Array:
    """``[B, H, W, 3] uint8`` -> ``(x - mean) / std`` in ``dtype``."""
    x = (image.astype(jnp.float32) - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)
    return x.astype(dtype)


def class_deltas(box_deltas: jax.Array, labels: jax.Array) -> jax.Array:
    """The deltas of each RoI's own class: ``[B, R, K, 4]``, ``[B, R]`` -> ``[B, R, 4]``."""
    return jnp.take_along_axis(box_deltas, labels[:, :, None, None].astype(jnp.int32), axis=2)[:, :, 0]


def proposal_recall(proposals, pvalid, gt_boxes, gt_valid, iou: float) -> jax.Array:
    """Share of valid GT boxes that some valid proposal covers with IoU >= ``iou``."""
    m = jnp.where(pvalid[:, :, None], box_iou(proposals, gt_boxes), 0.0).max(axis=1)   # [B, I]
    return L._masked_mean((m >= iou).astype(jnp.float32), gt_valid)


def multiclass_detections(cls_logits: jax.Array, box_deltas: jax.Array, rois: jax.Array, roi_valid: jax.Array,
                          image_hw: tuple[int, int], box_weights, iou_threshold: float, score_threshold: float,
                          max_detections: int, pre_nms_topk: int, nms_impl: str = "fixed_point"):
    """Box-head outputs -> detections of every foreground class (torchvision's
    ``postprocess_detections``): one candidate per (RoI, class >= 1) with that class's
    softmax score and deltas, score threshold, the ``pre_nms_topk`` best, NMS within
    each class, the top ``max_detections``.

    ``cls_logits [B, R, K]``, ``box_deltas [B, R, K, 4]``, ``rois [B, R, 4]``, ``roi_valid
    [B, R]`` -> ``boxes [B, D, 4]``, ``scores [B, D]``, ``classes [B, D] int32`` (1..K-1),
    ``valid [B, D]``; sorted by score, invalid slots zero.
    """
    h, w = image_hw
    b, r, k = cls_logits.shape
    scores = jax.nn.softmax(cls_logits, axis=-1)[:, :, 1:].reshape(b, r * (k - 1))
    boxes = clip_boxes(decode_boxes(box_deltas[:, :, 1:], rois[:, :, None, :], box_weights), h, w)
    boxes = boxes.reshape(b, r * (k - 1), 4)
    classes = jnp.broadcast_to(jnp.arange(1, k, dtype=jnp.int32), (b, r, k - 1)).reshape(b, -1)
    ok = (jnp.repeat(roi_valid, k - 1, axis=1) & (scores >= score_threshold)
          & ((boxes[..., 2] - boxes[..., 0]) > 1e-3) & ((boxes[..., 3] - boxes[..., 1]) > 1e-3))
    n = min(pre_nms_topk, r * (k - 1))
    top, idx = jax.lax.top_k(jnp.where(ok, scores, -1.0), n)
    take = lambda x: jnp.take_along_axis(x, idx if x.ndim == 2 else idx[..., None], axis=1)
    boxes, classes, ok = take(boxes), take(classes), take(ok)
    # NMS within each class: boxes of different classes are moved apart so they never overlap.
    shifted = boxes + (classes.astype(boxes.dtype) * (max(h, w) + 1.0))[..., None]
    keep, kvalid = batched_nms(shifted, top, iou_threshold, max_detections, ok, nms_impl)
    g = lambda x: jnp.take_along_axis(x, keep if x.ndim == 2 else keep[..., None], axis=1)
    v = kvalid.astype(boxes.dtype)
    return (jax.lax.stop_gradient(g(boxes) * v[..., None]), g(top) * v,
            g(classes) * kvalid.astype(jnp.int32), kvalid)


def compile_once(fn, *args):
    """``jax.jit(fn)`` compiled for ``args``; on CPU without backend optimisation (for
    code that runs once or on tiny inputs, where compile time dominates)."""
    if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(args)):
        return fn  # already inside a trace (e.g. a jitted create_state): let it inline
    lowered = jax.jit(fn).lower(*args)
    if jax.default_backend() == "cpu":
        return lowered.compile({"xla_backend_optimization_level": 0})
    return lowered.compile()


def init_detector_variables(model: "TwoStageDetector", rng: jax.Array) -> dict[str, Any]:
    """Initial variables of ``model``: ``params`` (float32) and, with frozen_bn,
    ``frozen_stats``. Same tree as ``model.init(rngs, batch)``, built through the cheap
    :meth:`TwoStageDetector.init_forward` on small dummy images (parameter shapes do not
    depend on the image size); compiled once, without LLVM optimisation on CPU."""
    inputs = model.dummy_inputs()
    fn = lambda k, *x: model.init({"params": k}, *x, method=type(model).init_forward)
    return compile_once(fn, rng, *inputs)(rng, *inputs)


class RoiBatch(NamedTuple):
    """What the training RoI stage hands to :meth:`TwoStageDetector.roi_losses`.

    ``pyr`` the flat P2..P5 pyramid; ``rois [B, S, 4]`` (no gradient); ``roi`` the
    :class:`~jaxtog.models.sampling.RoiSample` (batched); ``labels [B, S] int32`` the
    class of each slot (0 background); ``positive [B, S] bool``; ``pooled
    [B, S, box_pool, box_pool, C]`` the box head's input.
    """

    pyr: FlatPyramid
    rois: jax.Array
    roi: RoiSample
    labels: jax.Array
    positive: jax.Array
    pooled: jax.Array


# ============================================================================ modules
class TwoStageDetector(nn.Module):
    """Faster R-CNN: ``__call__(batch, train)`` -> ``(losses, aux)``; ``detect(image)``.

    Batch keys: ``input_keys`` images ``[B, H, W, 3] uint8`` (the first is the one
    detected in), ``gt_boxes [B, I, 4]``, ``gt_valid [B, I] bool`` (see
    :meth:`ground_truth`), plus whatever the extensions' hooks read.
    """

    config: DetectorConfig
    input_keys: ClassVar[tuple[str, ...]] = ("image",)

    def setup(self):
        c, dt = self.config, self.config.compute_dtype
        self.backbone = build_resnet(c.backbone, c.norm, dt, module_name=None, freeze_at=c.freeze_at,
                                     norm_impl=c.norm_impl)
        self.fpn = FPN(c.fpn_channels, dt)
        self.rpn_head = RPNHead(len(c.anchor_ratios), c.rpn_channels, dt)
        self.box_head = BoxHead(c.fc_dim, c.num_classes, dt)

    # ------------------------------------------------------------------ stages
    def pyramid(self, image: jax.Array) -> dict[str, jax.Array]:
        """``[B, H, W, 3] uint8`` -> FPN ``{P2..P6}``."""
        c = self.config
        return self.fpn(self.backbone(normalize_image(image, c.pixel_mean, c.pixel_std, c.compute_dtype)))

    def features(self, *images: jax.Array) -> dict[str, jax.Array]:
        """Hook: the input images (``input_keys`` order) -> ``{P2..P6}`` of
        ``config.feature_channels``. Base: the FPN of the one image."""
        (image,) = images
        return self.pyramid(image)

    def anchors(self, levels) -> jax.Array:
        c = self.config
        a, _ = pyramid_anchors([x.shape[1:3] for x in levels], STRIDES, c.anchor_scales, c.anchor_ratios)
        return jnp.asarray(a)

    def rpn(self, feats):
        """``{P2..P6}`` -> objectness ``[B, N]``, deltas ``[B, N, 4]``, anchors ``[N, 4]``."""
        levels = [feats[l] for l in LEVELS]
        logits, deltas = self.rpn_head(levels)
        return logits, deltas, self.anchors(levels)

    def proposals(self, logits, deltas, anchors, image_hw):
        """Inference proposals: ``[B, K, 4]``, scores, ``valid [B, K]``."""
        c = self.config
        return propose(logits, deltas, anchors, image_hw, c.rpn_pre_nms_topk_test, c.rpn_post_nms_topk,
                       c.rpn_nms_iou, c.box_weights, c.nms_impl, c.proposal_topk)

    def head_pyramid(self, feats) -> FlatPyramid:
        """P2..P5 flattened once for every RoIAlign of a step."""
        return flatten_levels([feats[l] for l in HEAD_LEVELS], STRIDES[:4])

    def pool(self, pyr: FlatPyramid, boxes: jax.Array, size: int) -> jax.Array:
        """Multi-level RoIAlign: ``boxes [B, R, 4]`` -> ``[B, R, size, size, C]``."""
        return pyramid_roi_align(pyr, boxes, size, self.config.sampling_ratio, impl=self.config.roi_align_impl)

    # ------------------------------------------------------------------ training hooks
    def ground_truth(self, batch: Mapping[str, Any]) -> tuple[jax.Array, jax.Array]:
        """Hook: ``gt_boxes [B, I, 4] float32``, ``gt_valid [B, I] bool`` trained on."""
        return jnp.asarray(batch["gt_boxes"], jnp.float32), jnp.asarray(batch["gt_valid"], bool)

    def roi_classes(self, batch: Mapping[str, Any], roi: RoiSample) -> jax.Array:
        """Hook: class of each sampled RoI ``[B, S] int32`` (0 background). Base: 1 for
        every positive (class-agnostic)."""
        del batch
        return roi.labels

    def roi_losses(self, batch: Mapping[str, Any], rb: RoiBatch) -> dict[str, jax.Array]:
        """Hook: extra loss terms on the sampled RoIs (base: none)."""
        del batch, rb
        return {}

    def __call__(self, batch: Mapping[str, Any], train: bool = True):
        """Losses of one batch.

        Returns ``(losses, aux)``: ``losses`` has a float32 scalar per name in
        ``config.loss_names`` and ``total`` (weighted with ``config.loss_weights``);
        ``aux`` has logging scalars. Uses the ``"sample"`` rng (a fixed key if absent).
        """
        del train  # no train/eval difference in the layers (GroupNorm / frozen BN)
        c = self.config
        images = [jnp.asarray(batch[k]) for k in self.input_keys]
        gt_boxes, gt_valid = self.ground_truth(batch)
        height, width = images[0].shape[1:3]
        key = self.make_rng("sample") if self.has_rng("sample") else jax.random.key(0)
        feats = self.features(*images)
        logits, deltas, anchors = self.rpn(feats)
        rpn_class, rpn_box, rpn_pos, proposals, pvalid, roi = rpn_losses_and_rois(
            key, logits, deltas, anchors, gt_boxes, gt_valid, (height, width), c)
        rois = jax.lax.stop_gradient(roi.rois)
        labels = self.roi_classes(batch, roi)
        pos = labels > 0
        pyr = self.head_pyramid(feats)

        pooled = self.pool(pyr, rois, c.box_pool)
        cls_logits, box_deltas = self.box_head(pooled)
        cls_loss = L.softmax_loss(cls_logits, labels, roi.valid)
        tgt = jax.vmap(lambda g, m, r: box_targets(g, m, r, c.box_weights))(gt_boxes, roi.matched, rois)
        box_loss = L.box_regression_loss(class_deltas(box_deltas, labels), tgt, pos)

        losses = {"rpn_class": rpn_class, "rpn_box": rpn_box, "class": cls_loss, "box": box_loss}
        losses.update(self.roi_losses(batch, RoiBatch(pyr, rois, roi, labels, pos, pooled)))
        losses["total"] = sum(c.loss_weights[k] * losses[k] for k in c.loss_names)
        aux = {"num_pos_anchors": rpn_pos}
        aux["num_pos_rois"] = jnp.mean(roi.num_pos.astype(jnp.float32))
        aux["roi_class_accuracy"] = L._masked_mean(
            (jnp.argmax(cls_logits, -1) == labels).astype(jnp.float32), roi.valid)
        aux["proposal_recall"] = proposal_recall(proposals, pvalid, gt_boxes, gt_valid, c.roi_fg_iou)
        aux["num_valid_proposals"] = jnp.mean(jnp.sum(pvalid, axis=1).astype(jnp.float32))
        return losses, aux

    # ------------------------------------------------------------------ init
    def dummy_inputs(self) -> tuple[jax.Array, ...]:
        """Small zero images for :func:`init_detector_variables`, one per input key."""
        return (jnp.zeros((1, 64, 64, 3), jnp.uint8),)

    def init_heads(self, num: int) -> jax.Array:
        """Hook: touch the extension heads once on zero inputs (base: none)."""
        del num
        return jnp.float32(0)

    def init_forward(self, *images: jax.Array) -> jax.Array:
        """Touches every submodule once, cheaply (no proposals, sampling or losses): the
        init path of :func:`init_detector_variables`."""
        c, dt = self.config, self.config.compute_dtype
        feats = self.features(*images)
        logits, deltas = self.rpn_head([feats[l] for l in LEVELS])
        b = images[0].shape[0]
        cls, box = self.box_head(jnp.zeros((b, 1, c.box_pool, c.box_pool, c.feature_channels), dt))
        return logits.sum() + deltas.sum() + cls.sum() + box.sum() + self.init_heads(b)

    # ------------------------------------------------------------------ inference hooks
    def select_detections(self, cls_logits, box_deltas, proposals, pvalid, image_hw, threshold):
        """Hook: box-head outputs -> ``(boxes [B, D, 4], scores [B, D], valid [B, D],
        extra)`` where ``extra`` is a dict :meth:`detection_outputs` receives. Base: the
        class-1 (foreground) score and deltas (class-agnostic detection)."""
        c = self.config
        boxes, scores, valid = select_detections(cls_logits, box_deltas, proposals, pvalid, image_hw,
                                                 c.box_weights, c.detection_nms_iou, threshold, c.max_detections,
                                                 nms_impl=c.nms_impl)
        return boxes, scores, valid, {}

    def detection_outputs(self, pyr: FlatPyramid, boxes, valid, extra) -> dict[str, jax.Array]:
        """Hook: extra outputs at the final ``boxes [B, D, 4]`` (zero where not ``valid``)."""
        del pyr, boxes, valid, extra
        return {}

    def detect_features(self, feats, image_hw: tuple[int, int], score_threshold: float | None = None):
        """Detections from ``features``' maps: dict of ``boxes [B, D, 4]``, ``scores
        [B, D]``, the extensions' outputs and ``num_valid [B] int32``; D =
        ``config.max_detections``, sorted by score, invalid slots zero."""
        c = self.config
        thr = c.detection_score_threshold if score_threshold is None else float(score_threshold)
        logits, deltas, anchors = self.rpn(feats)
        proposals, _, pvalid = self.proposals(logits, deltas, anchors, image_hw)
        pyr = self.head_pyramid(feats)
        cls_logits, box_deltas = self.box_head(self.pool(pyr, proposals, c.box_pool))
        boxes, scores, valid, extra = self.select_detections(cls_logits, box_deltas, proposals, pvalid,
                                                             image_hw, thr)
        out = {"boxes": boxes, "scores": scores}
        out.update(self.detection_outputs(pyr, boxes, valid, extra))
        out["num_valid"] = jnp.sum(valid, axis=1).astype(jnp.int32)
        return out

    def detect(self, image: jax.Array, score_threshold: float | None = None):
        """``image [B, H, W, 3] uint8`` -> padded detections (see :meth:`detect_features`);
        ``score_threshold`` overrides ``config.detection_score_threshold`` (static)."""
        return self.detect_features(self.features(image), image.shape[1:3], score_threshold)


class MaskDetector(TwoStageDetector):
    """Mask R-CNN: the core plus a mask head (``config``: a :class:`MaskDetectorConfig`).

    Extra batch key ``gt_masks [B, I, H, W] bool`` or, as the data pipeline sends them,
    ``gt_mask_bits [B, I, H, ceil(W / 8)] uint8`` (packed along W; unpacked here, on the
    device, by :func:`~jaxtog.models.sampling.batch_gt_masks`); extra loss ``mask`` (per-pixel BCE of
    the foreground channel on the first ``num_mask_rois`` slots, which hold the
    positives); extra output ``masks [B, D, M, M]`` float32 probabilities in box frame.
    """

    config: MaskDetectorConfig

    def setup(self):
        super().setup()
        c = self.config
        self.mask_head = MaskHead(c.mask_head_channels, c.mask_head_convs, c.num_classes, c.head_norm,
                                  c.compute_dtype, norm_impl=c.norm_impl)

    def roi_losses(self, batch, rb: RoiBatch):
        c = self.config
        p = c.num_mask_rois
        prois, pmatched, ppos = rb.rois[:, :p], rb.roi.matched[:, :p], rb.positive[:, :p]
        mask_logits = self.mask_head(self.pool(rb.pyr, prois, c.mask_pool))[..., 1]      # [B, P, M, M]
        mtgt = jax.vmap(lambda m, i, r: mask_targets(m, i, r, c.mask_size, c.sampling_ratio))(
            batch_gt_masks(batch, batch[self.input_keys[0]].shape[2]), pmatched, prois)
        return {**super().roi_losses(batch, rb), "mask": L.mask_loss(mask_logits, mtgt, ppos)}

    def init_heads(self, num):
        c = self.config
        x = jnp.zeros((num, 1, c.mask_pool, c.mask_pool, c.feature_channels), c.compute_dtype)
        return super().init_heads(num) + self.mask_head(x).sum()

    def detection_outputs(self, pyr, boxes, valid, extra):
        c = self.config
        masks = jax.nn.sigmoid(self.mask_head(self.pool(pyr, boxes, c.mask_pool))[..., 1])
        out = super().detection_outputs(pyr, boxes, valid, extra)
        out["masks"] = masks * valid[..., None, None].astype(masks.dtype)
        return out
