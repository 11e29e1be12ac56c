"""OS-TOG's oriented grasp detector: a Faster R-CNN whose classes are grasp angles.

The core :class:`~jaxtog.models.detector.TwoStageDetector` with a box head of 13
classes: class 0 "invalid / background" and classes 1..12 the orientation bins of 15
degrees over [-pi/2, pi/2) (class k covers [-pi/2 + (k-1) pi/12, -pi/2 + k pi/12)).
A ground-truth grasp ``(x, y, w, h, theta)`` (the project's convention: ``w`` the
opening along theta, ``h`` the jaw size) becomes the axis-aligned box
``(x - w/2, y - h/2, x + w/2, y + h/2)`` -- the rectangle's sizes, not its rotated
extent -- of class ``bin(theta)``; a detection of class k decodes back to the grasp
``(box centre, box width, box height, centre of bin k)``. Anchor ratios 0.25, 0.5, 1.0
(h / w: the boxes are wider than tall, since the opening exceeds the jaw).

Batch keys: ``image [B, H, W, 3] uint8``, ``gt_grasps [B, G, 5]`` float32 pixels,
``gt_valid [B, G] bool`` (grasps with ``w`` or ``h`` <= 0 are dropped as invalid).

``detect(image)`` -> ``boxes [B, D, 4]``, ``scores [B, D]`` (softmax score of the
class), ``classes [B, D] int32`` (1..12, 0 in padding), ``grasps [B, D, 5]`` (x, y, w,
h, theta) model pixels, ``num_valid [B] int32``; sorted by score, every valid slot
scores >= ``config.detection_score_threshold`` (0.5: OS-TOG's grasp candidates),
padding slots zero. NMS runs within each class, so grasps of different angles at one
place are all kept (torchvision's ``postprocess_detections``).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxtog.geometry import _xp, wrap_angle
from jaxtog.models.detector import DetectorConfig, TwoStageDetector, init_detector_variables, multiclass_detections

NUM_ANGLE_BINS = 12
CANDIDATE_SCORES = ("class", "grasp")
_BIN_EPS = 1e-5   # fraction of a bin: an angle on a bin edge goes to the upper bin in float32 and float64


# ============================================================================ grasps <-> boxes + bins
def theta_to_bins(theta: Any, num_bins: int = NUM_ANGLE_BINS) -> Any:
    """Angles (any real; wrapped onto [-pi/2, pi/2) first) -> class ids ``1..num_bins``
    (int32). Bin k covers ``[-pi/2 + (k-1) pi/num_bins, -pi/2 + k pi/num_bins)``;
    pi/2 wraps to -pi/2 (class 1). numpy or jax.numpy, like the input."""
    xp = _xp(theta)
    u = (wrap_angle(theta) + math.pi / 2) / (math.pi / num_bins)
    k = xp.clip(xp.floor(u + _BIN_EPS), 0, num_bins - 1)
    return (k + 1).astype(xp.int32)


def bins_to_theta(classes: Any, num_bins: int = NUM_ANGLE_BINS) -> Any:
    """Class ids ``1..num_bins`` -> the centre angle of each bin,
    ``-pi/2 + (k - 0.5) pi / num_bins`` (float32 for jax input, float64 for numpy)."""
    xp = _xp(classes)
    k = xp.asarray(classes).astype(xp.float32 if xp is not np else xp.float64)
    return -math.pi / 2 + (k - 0.5) * (math.pi / num_bins)


def grasps_to_boxes_and_bins(grasps: Any, num_bins: int = NUM_ANGLE_BINS) -> tuple[Any, Any]:
    """``[..., 5]`` grasps -> the detector's targets: boxes ``[..., 4]`` =
    ``(x - w/2, y - h/2, x + w/2, y + h/2)`` and classes ``[...] int32`` in 1..num_bins."""
    xp = _xp(grasps)
    x, y, w, h, t = (grasps[..., i] for i in range(5))
    boxes = xp.stack([x - w / 2, y - h / 2, x + w / 2, y + h / 2], axis=-1)
    return boxes, theta_to_bins(t, num_bins)


def boxes_and_bins_to_grasps(boxes: Any, classes: Any, num_bins: int = NUM_ANGLE_BINS) -> Any:
    """Inverse of :func:`grasps_to_boxes_and_bins` with theta the bin centre:
    ``[..., 4]``, ``[...]`` -> ``[..., 5]``."""
    xp = _xp(boxes, classes)
    w, h = boxes[..., 2] - boxes[..., 0], boxes[..., 3] - boxes[..., 1]
    t = bins_to_theta(classes, num_bins).astype(boxes.dtype)
    return xp.stack([boxes[..., 0] + w / 2, boxes[..., 1] + h / 2, w, h, t], axis=-1)


def grasp_score_logits(cls_logits: jax.Array) -> jax.Array:
    """``[..., K]`` class logits -> logits whose softmax puts ``1 - P(invalid)`` on the RoI's
    most likely angle class, ``P(invalid)`` on class 0 and nothing on the other angles
    (``candidate_score="grasp"``): one candidate per RoI, scored by how likely it is a grasp
    at all, through the same detection selection as the per-angle scores."""
    p = jax.nn.softmax(cls_logits.astype(jnp.float32), axis=-1)
    best = jnp.argmax(p[..., 1:], axis=-1) + 1
    k = cls_logits.shape[-1]
    q = (jax.nn.one_hot(best, k, dtype=jnp.float32) * (1.0 - p[..., :1])
         + jax.nn.one_hot(0, k, dtype=jnp.float32) * p[..., :1])
    return jnp.log(jnp.maximum(q, 1e-30))


# ============================================================================ config + model
@dataclasses.dataclass(frozen=True)
class GraspRCNNConfig(DetectorConfig):
    """The grasp detector's hyper-parameters (shared ones on
    :class:`~jaxtog.models.detector.DetectorConfig`; torchvision ``fasterrcnn_resnet50_fpn``
    numbers, OS-TOG's anchor ratios and classes)."""

    anchor_ratios: tuple[float, ...] = (0.25, 0.5, 1.0)   # OS-TOG (h / w)
    angle_bins: int = NUM_ANGLE_BINS
    num_classes: int = NUM_ANGLE_BINS + 1                  # 0 invalid / background, then the bins
    detection_pre_nms_topk: int = 1000                     # (RoI, class) candidates into the NMS
    detection_score_threshold: float = 0.5                 # OS-TOG's grasp candidates
    # "class": every (RoI, angle) with its softmax score (OS-TOG, torchvision); "grasp": one
    # candidate per RoI at its most likely angle, scored 1 - P(invalid). An inference-time
    # option (the same weights): where the labels hold many angles at one place (a sphere),
    # the angle classes share the probability and none may pass 0.5 (README, OS-TOG).
    candidate_score: str = "class"

    def checks(self):
        return super().checks() + [
            (self.candidate_score in CANDIDATE_SCORES,
             f"candidate_score must be one of {CANDIDATE_SCORES}, got {self.candidate_score!r}"),
            (self.angle_bins >= 1, f"angle_bins must be >= 1, got {self.angle_bins}"),
            (self.num_classes == self.angle_bins + 1,
             f"num_classes must be angle_bins + 1 = {self.angle_bins + 1} (class 0 is invalid), got {self.num_classes}"),
            (self.detection_pre_nms_topk >= self.max_detections,
             f"detection_pre_nms_topk ({self.detection_pre_nms_topk}) must be >= max_detections ({self.max_detections})"),
        ]


def tiny_grasp_rcnn_config(**overrides) -> GraspRCNNConfig:
    """A small grasp detector for CPU tests: ResNet-tiny, 128x160, anchors 16..256, float32."""
    kw = dict(backbone="resnet_tiny", image_size=(128, 160), fpn_channels=32, rpn_channels=32, fc_dim=64,
              anchor_scales=(16, 32, 64, 128, 256), rpn_pre_nms_topk=500, rpn_pre_nms_topk_test=300,
              rpn_post_nms_topk=100, roi_batch_per_image=64, max_detections=50, detection_pre_nms_topk=300,
              dtype="float32")
    kw.update(overrides)
    return GraspRCNNConfig(**kw)


class GraspRCNN(TwoStageDetector):
    """``__call__(batch)`` -> ``(losses, aux)`` (rpn_class, rpn_box, class, box, total);
    ``detect(image)`` -> padded grasp candidates (see the module docstring)."""

    config: GraspRCNNConfig

    def _gt(self, batch):
        g = jnp.asarray(batch["gt_grasps"], jnp.float32)
        valid = jnp.asarray(batch["gt_valid"], bool) & (g[..., 2] > 0) & (g[..., 3] > 0)
        boxes, classes = grasps_to_boxes_and_bins(g, self.config.angle_bins)
        return boxes, classes, valid

    def ground_truth(self, batch):
        boxes, _, valid = self._gt(batch)
        return boxes, valid

    def roi_classes(self, batch, roi):
        """The angle class of the GT grasp each positive RoI matched; 0 elsewhere."""
        _, classes, _ = self._gt(batch)
        matched = jnp.take_along_axis(classes, roi.matched, axis=1)
        return jnp.where(roi.labels == 1, matched, 0).astype(jnp.int32)

    def select_detections(self, cls_logits, box_deltas, proposals, pvalid, image_hw, threshold):
        c = self.config
        if c.candidate_score == "grasp":
            cls_logits = grasp_score_logits(cls_logits)
        boxes, scores, classes, valid = multiclass_detections(
            cls_logits, box_deltas, proposals, pvalid, image_hw, c.box_weights, c.detection_nms_iou, threshold,
            c.max_detections, c.detection_pre_nms_topk, c.nms_impl)
        return boxes, scores, valid, {"classes": classes}

    def detection_outputs(self, pyr, boxes, valid, extra):
        out = super().detection_outputs(pyr, boxes, valid, extra)
        classes = extra["classes"]
        grasps = boxes_and_bins_to_grasps(boxes, jnp.maximum(classes, 1), self.config.angle_bins)
        out["classes"] = classes
        out["grasps"] = grasps * valid[..., None].astype(grasps.dtype)
        return out


def init_grasp_rcnn_variables(config: GraspRCNNConfig, rng: jax.Array) -> dict[str, Any]:
    """Initial variables (``params``; ``frozen_stats`` with frozen_bn) of :class:`GraspRCNN`."""
    return init_detector_variables(GraspRCNN(config), rng)


def dummy_grasp_batch(config: GraspRCNNConfig, batch_size: int, seed: int = 0,
                      num_grasps: int = 8) -> dict[str, np.ndarray]:
    """A random image with 1..num_grasps random grasps per image (for init, tests, benchmarks)."""
    r = np.random.default_rng(seed)
    h, w = config.image_size
    image = r.integers(0, 256, (batch_size, h, w, 3), dtype=np.uint8)
    grasps = np.zeros((batch_size, num_grasps, 5), np.float32)
    valid = np.zeros((batch_size, num_grasps), bool)
    for b in range(batch_size):
        n = int(r.integers(1, num_grasps + 1))
        grasps[b, :n] = np.stack([r.uniform(0.2 * w, 0.8 * w, n), r.uniform(0.2 * h, 0.8 * h, n),
                                  r.uniform(0.1, 0.3, n) * w, r.uniform(0.05, 0.12, n) * h,
                                  r.uniform(-math.pi / 2, math.pi / 2, n)], axis=1)
        valid[b, :n] = True
    return {"image": image, "gt_grasps": grasps, "gt_valid": valid}
