"""GSMR-CNN (Grasping Siamese Mask R-CNN): the Mask R-CNN of :mod:`jaxtog.models.detector`
extended with a Siamese input and a grasp branch.

scene, target -> shared ResNet + FPN -> Siamese fusion (P2..P6) -> RPN (P2..P6) ->
proposals -> RoI sampling (training) -> multi-level RoIAlign (P2..P5) -> box head,
mask head (positives only in training), grasp head. Everything up to the mask head is
:class:`~jaxtog.models.detector.MaskDetector`; this file adds the fusion (the
``features`` hook), the grasp loss and the grasp output.

Choices (where the paper and its public code, valerija-h/grasping_siamese_mask_rcnn,
differ):

* Box regression is class-specific over K = 2 classes (Mask R-CNN form); the loss and
  decoding use the target class (channel 1). Mask and grasp outputs likewise.
* Box deltas of RPN and heads use weights (10, 10, 5, 5) (Matterport's std-dev 0.1 / 0.2),
  smooth-L1 with beta 1, so GSMR's loss weights mean what they meant there.
* Grasps at inference are re-run on the FINAL boxes (like masks): a second RoIAlign at
  the kept detections, decoded relative to those boxes.
* Pre-NMS top-k is taken over all levels together (Matterport), NMS is global.
* Training runs the mask and grasp branches only on the ``round(100 * 0.33)`` positive
  slots of the RoI sample (all positives live there), which is 3x cheaper than all RoIs.

Usage::

    cfg = GSMRConfig()                      # or GSMRConfig(backbone="resnet_tiny", ...)
    model = GSMRCNN(cfg)
    variables = init_variables(cfg, jax.random.key(0))
    losses, aux = model.apply(variables, batch, train=True, rngs={"sample": key})
    out = model.apply(variables, scene, target, method=GSMRCNN.detect)
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxtog.geometry import decode_grasps
from jaxtog.models import losses as L
from jaxtog.models.detector import (CORE_LOSS_NAMES, HEAD_LEVELS, STRIDES, MaskDetector,  # noqa: F401 (re-exported)
                                    MaskDetectorConfig, compile_once, init_detector_variables,
                                    normalize_image)
from jaxtog.models.fpn import LEVELS
from jaxtog.models.heads import GraspHead
from jaxtog.models.sampling import grasp_targets
from jaxtog.models.siamese import SiameseFusion, target_code

LOSS_NAMES = CORE_LOSS_NAMES + ("mask", "grasp")
DEFAULT_LOSS_WEIGHTS = {"rpn_class": 2.0, "rpn_box": 0.1, "class": 2.0, "box": 0.5,
                        "mask": 1.0, "grasp": 0.8}


@dataclasses.dataclass(frozen=True)
class GSMRConfig(MaskDetectorConfig):
    """Every GSMR-CNN hyper-parameter (the shared ones documented on
    :class:`~jaxtog.models.detector.DetectorConfig`). Hashable.

    Defaults are the paper's model (ResNet-50, fc 1024) with the public code's RPN/RoI
    numbers; norm defaults to GroupNorm so it trains from scratch.

    Cost at 480x640 (XLA cost analysis, forward multiply-adds per image): ResNet-50
    trunk 24.7 G; FPN 17.4 G (11.3 G of it the P2 3x3 output conv); fusion 5 G; RPN
    conv 22.6 G (``rpn_channels`` 256 on 384-channel maps, 17 G of it on P2); mask head
    0.58 G per RoI x 33 = 19 G (``mask_head_channels``, ``mask_rois_per_image``); box +
    grasp FC heads 2.7 G. A training step is ~544 GFLOP per image, 3.7x the trunk's 148.
    The speed knobs that keep the architecture: ``rpn_channels`` (128: 477 GFLOP),
    ``mask_head_channels`` + ``mask_rois_per_image`` (128 and 16: 454; with rpn 128: 387),
    ``fused_channels`` / ``fc_dim`` (256 / 512 on top: 343), ``freeze_at`` (2: -23),
    ``rpn_pre_nms_topk`` (NMS cost is quadratic in it).
    """

    loss_names: ClassVar[tuple[str, ...]] = LOSS_NAMES
    default_loss_weights: ClassVar[Mapping[str, float]] = DEFAULT_LOSS_WEIGHTS

    target_size: int = 96
    fused_channels: int = 384
    rpn_post_nms_topk: int = 500           # train and test (public code)
    rpn_batch_per_image: int = 64          # public code; Matterport's default is 256
    roi_batch_per_image: int = 100
    roi_positive_fraction: float = 0.33
    grasp_head: str = "fc"                 # fc (paper) | conv (public code's tower)
    max_detections: int = 30
    detection_score_threshold: float = 0.7   # public code: 0.9 image-wise, 0.7 object-wise

    def checks(self):
        return super().checks() + [
            (self.grasp_head in ("fc", "conv"), f"grasp_head must be 'fc' or 'conv', got {self.grasp_head!r}"),
        ]

    @property
    def feature_channels(self) -> int:
        return self.fused_channels


def tiny_config(**overrides) -> GSMRConfig:
    """A small GSMR-CNN for CPU tests and demos: ResNet-tiny, 128x160 scenes, 32 px
    targets, narrow heads, float32. Keyword arguments override fields."""
    kw = dict(backbone="resnet_tiny", image_size=(128, 160), target_size=32, fpn_channels=32,
              fused_channels=48, rpn_channels=32, fc_dim=64, mask_head_channels=16,
              rpn_pre_nms_topk=500, rpn_pre_nms_topk_test=300, rpn_post_nms_topk=100,
              roi_batch_per_image=32, dtype="float32")
    kw.update(overrides)
    return GSMRConfig(**kw)


class GSMRCNN(MaskDetector):
    """GSMR-CNN. ``__call__(batch, train)`` -> ``(losses, aux)``; ``detect(scene, target)``.

    Batch keys (the batch dict of :mod:`jaxtog.data.pipeline`'s docstring): ``scene``,
    ``target``, ``gt_boxes``, ``gt_mask_bits`` (or ``gt_masks``), ``gt_valid``, ``gt_grasps [B, I, G, 5]``,
    ``gt_grasp_valid [B, I, G]``. Losses rpn_class, rpn_box, class, box, mask, grasp and
    ``total``.
    """

    config: GSMRConfig
    input_keys: ClassVar[tuple[str, ...]] = ("scene", "target")

    def setup(self):
        super().setup()
        c = self.config
        self.fusion = SiameseFusion(c.fused_channels, LEVELS, c.compute_dtype)
        self.grasp_head = GraspHead(c.grasp_head, c.fc_dim, c.num_classes, c.head_norm, c.compute_dtype)

    def features(self, scene: jax.Array, target: jax.Array) -> dict[str, jax.Array]:
        """Scene and target share the trunk; their pyramids are fused level by level."""
        return self.fusion(self.pyramid(scene), self.pyramid(target))

    def roi_losses(self, batch, rb):
        losses = super().roi_losses(batch, rb)                                  # mask
        p = self.config.num_mask_rois
        bsz = rb.rois.shape[0]
        prois, pmatched, ppos = rb.rois[:, :p], rb.roi.matched[:, :p], rb.positive[:, :p]
        codes = self.grasp_head(rb.pooled[:, :p])[:, :, 1]                      # [B, P, 5]
        gcodes, gvalid = jax.vmap(grasp_targets)(jnp.asarray(batch["gt_grasps"], jnp.float32),
                                                 jnp.asarray(batch["gt_grasp_valid"], bool), pmatched, prois)
        losses["grasp"] = L.grasp_loss(codes.reshape(-1, 5), gcodes.reshape(bsz * p, -1, 5),
                                       gvalid.reshape(bsz * p, -1), ppos.reshape(-1))
        return losses

    def dummy_inputs(self):
        return super().dummy_inputs() + (jnp.zeros((1, 32, 32, 3), jnp.uint8),)

    def init_heads(self, num):
        c = self.config
        x = jnp.zeros((num, 1, c.box_pool, c.box_pool, c.feature_channels), c.compute_dtype)
        return super().init_heads(num) + self.grasp_head(x).sum()

    def detection_outputs(self, pyr, boxes, valid, extra):
        """Masks, then grasps re-run on the FINAL boxes (a second RoIAlign there),
        decoded relative to those boxes."""
        out = super().detection_outputs(pyr, boxes, valid, extra)
        codes = self.grasp_head(self.pool(pyr, boxes, self.config.box_pool))[:, :, 1]
        out["grasps"] = decode_grasps(codes, boxes) * valid[..., None].astype(jnp.float32)
        return out

    def detect(self, scene: jax.Array, target: jax.Array, score_threshold: float | None = None):
        """Detections of the target in each scene.

        Args:
          scene: ``[B, H, W, 3] uint8``; target: ``[B, T, T, 3] uint8``.
          score_threshold: overrides ``config.detection_score_threshold`` (static).
        Returns:
          dict of ``boxes [B, D, 4]``, ``scores [B, D]``, ``masks [B, D, M, M]`` float32
          probabilities in box frame, ``grasps [B, D, 5]`` (x, y, w, h, theta) pixels,
          ``num_valid [B] int32``; D = ``config.max_detections``, sorted by score,
          invalid slots zero.
        """
        return self.detect_features(self.features(scene, target), scene.shape[1:3], score_threshold)

    def embed_target(self, target: jax.Array) -> dict[str, jax.Array]:
        """``target [B, T, T, 3] uint8`` -> per level ``[B, 1, 1, C] float32``: the pooled
        target pyramid, all that the fusion reads of a target. Embed a target once, then
        :meth:`detect_embedded` many scenes without running its pyramid again."""
        pyr = self.pyramid(target)
        return {l: target_code(pyr[l]) for l in self.fusion.levels}

    def detect_embedded(self, scene: jax.Array, codes: dict[str, jax.Array], score_threshold: float | None = None):
        """:meth:`detect` with the target given by :meth:`embed_target`'s ``codes``
        (batch B or 1, broadcast over the scenes); the same outputs."""
        return self.detect_features(self.fusion(self.pyramid(scene), codes=codes), scene.shape[1:3], score_threshold)


# ---------------------------------------------------------------------- helpers
def dummy_batch(config: GSMRConfig, batch_size: int, rng: Any = 0, num_instances: int = 5,
                num_grasps: int = 10) -> dict[str, np.ndarray]:
    """A random batch with the contract's keys and shapes (for init, tests, benchmarks).

    Each image gets 1..num_instances valid rectangular instances with masks and 1..G
    grasps centred inside them; the target is a crop of the first instance. ``rng`` is a
    seed or a ``numpy.random.Generator``.
    """
    r = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(int(rng))
    h, w = config.image_size
    t = config.target_size
    b, i, g = batch_size, num_instances, num_grasps
    scene = r.integers(0, 256, (b, h, w, 3), dtype=np.uint8)
    target = np.zeros((b, t, t, 3), np.uint8)
    boxes = np.zeros((b, i, 4), np.float32)
    masks = np.zeros((b, i, h, w), bool)
    valid = np.zeros((b, i), bool)
    grasps = np.zeros((b, i, g, 5), np.float32)
    gvalid = np.zeros((b, i, g), bool)
    for n in range(b):
        for k in range(int(r.integers(1, i + 1))):
            bw, bh = r.uniform(0.1, 0.5) * w, r.uniform(0.1, 0.5) * h
            x1, y1 = r.uniform(0, w - bw), r.uniform(0, h - bh)
            xi, yi, xj, yj = int(x1), int(y1), int(np.ceil(x1 + bw)), int(np.ceil(y1 + bh))
            boxes[n, k] = (xi, yi, xj, yj)
            masks[n, k, yi:yj, xi:xj] = True
            valid[n, k] = True
            ng = int(r.integers(1, g + 1))
            grasps[n, k, :ng] = np.stack([r.uniform(xi, xj, ng), r.uniform(yi, yj, ng),
                                          r.uniform(0.2, 0.8, ng) * (xj - xi), r.uniform(0.1, 0.3, ng) * (yj - yi),
                                          r.uniform(-math.pi / 2, math.pi / 2, ng)], axis=1)
            gvalid[n, k, :ng] = True
        x1, y1, x2, y2 = boxes[n, 0].astype(int)
        crop = scene[n, y1:y2, x1:x2]
        ys = np.linspace(0, crop.shape[0] - 1, t).astype(int)
        xs = np.linspace(0, crop.shape[1] - 1, t).astype(int)
        target[n] = crop[ys][:, xs]
    return {"scene": scene, "target": target, "gt_boxes": boxes, "gt_masks": masks, "gt_valid": valid,
            "gt_grasps": grasps, "gt_grasp_valid": gvalid}


def init_variables(config: GSMRConfig, rng: jax.Array) -> dict[str, Any]:
    """Initial variables: ``params`` (float32) and, with frozen_bn, ``frozen_stats``.

    Same tree as ``GSMRCNN(config).init(rngs, batch)``, built through the cheap
    :meth:`GSMRCNN.init_forward` on a 64x64 dummy scene and a 32x32 target (see
    :func:`~jaxtog.models.detector.init_detector_variables`).
    """
    return init_detector_variables(GSMRCNN(config), rng)
