"""Class-agnostic Mask R-CNN (object / background): OS-TOG's instance segmenter.

The core's :class:`~jaxtog.models.detector.MaskDetector` as it is -- ResNet + FPN
(P2..P6) -> RPN -> proposals -> RoI sampling -> multi-level RoIAlign (P2..P5) -> box
head (K = 2, class-specific deltas read at class 1) and mask head (trained on the
positive slots only) -- with torchvision ``maskrcnn_resnet50_fpn``'s numbers as defaults.

Batch keys: ``image [B, H, W, 3] uint8``, ``gt_boxes [B, I, 4]``, ``gt_masks [B, I, H, W]
bool`` (or ``gt_mask_bits``, packed along W, as the data pipeline sends them), ``gt_valid [B, I]
bool`` (every object instance of the scene).

``detect(image)`` -> ``boxes [B, D, 4]`` (x1, y1, x2, y2 model pixels), ``scores [B, D]``,
``masks [B, D, 28, 28]`` float32 probabilities in box frame (paste with
:func:`jaxtog.predict.paste_masks`), ``num_valid [B] int32``; sorted by score, slots past
``num_valid`` zero.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from jaxtog.models.detector import (STRIDES, MaskDetector, MaskDetectorConfig,  # noqa: F401 (re-exported)
                                    init_detector_variables)

LOSS_NAMES = MaskDetectorConfig.loss_names


@dataclasses.dataclass(frozen=True)
class MaskRCNNConfig(MaskDetectorConfig):
    """Hyper-parameters: :class:`~jaxtog.models.detector.MaskDetectorConfig` (torchvision
    ``maskrcnn_resnet50_fpn`` numbers where they exist; no field of its own)."""


class MaskRCNN(MaskDetector):
    """``__call__(batch)`` -> ``(losses, aux)``; ``detect(image)`` -> padded dict of
    ``boxes [B, D, 4]``, ``scores [B, D]``, ``masks [B, D, 28, 28]`` probabilities,
    ``num_valid [B]``."""

    config: MaskRCNNConfig


def init_mask_rcnn_variables(config: MaskRCNNConfig, rng: jax.Array) -> dict[str, Any]:
    """Initial variables via the cheap :meth:`MaskRCNN.init_forward` on a 64x64 image
    (parameter shapes do not depend on the image size)."""
    return init_detector_variables(MaskRCNN(config), rng)


def tiny_mask_rcnn_config(**overrides) -> MaskRCNNConfig:
    """A small class-agnostic Mask R-CNN for CPU tests (ResNet-tiny, 128x160, float32)."""
    kw = dict(backbone="resnet_tiny", image_size=(128, 160), fpn_channels=32, rpn_channels=32, fc_dim=64,
              mask_head_channels=16, rpn_pre_nms_topk=500, rpn_pre_nms_topk_test=300, rpn_post_nms_topk=100,
              roi_batch_per_image=32, max_detections=20, dtype="float32")
    kw.update(overrides)
    return MaskRCNNConfig(**kw)


def dummy_mask_rcnn_batch(config: MaskRCNNConfig, batch_size: int, seed: int = 0,
                          num_instances: int = 5) -> dict[str, np.ndarray]:
    """Random image with 1..num_instances rectangular instances (boxes + masks)."""
    r = np.random.default_rng(seed)
    h, w = config.image_size
    image = r.integers(0, 256, (batch_size, h, w, 3), dtype=np.uint8)
    boxes = np.zeros((batch_size, num_instances, 4), np.float32)
    masks = np.zeros((batch_size, num_instances, h, w), bool)
    valid = np.zeros((batch_size, num_instances), bool)
    for b in range(batch_size):
        for k in range(int(r.integers(1, num_instances + 1))):
            x1, y1 = int(r.integers(0, w // 2)), int(r.integers(0, h // 2))
            x2, y2 = x1 + int(r.integers(8, w // 2)), y1 + int(r.integers(8, h // 2))
            boxes[b, k] = (x1, y1, x2, y2)
            masks[b, k, y1:y2, x1:x2] = True
            valid[b, k] = True
    return {"image": image, "gt_boxes": boxes, "gt_masks": masks, "gt_valid": valid}
