"""jaxtog: one-shot, target- and task-oriented robotic grasping in JAX/Flax.

The model functions are importable from the top level; submodules load lazily so that
``import jaxtog`` stays cheap (no JAX, OpenCV or pycocotools until they are used)::

    from jaxtog import GSMRCNN, GSMRConfig, GSMRPredictor, OSTOG, load_database
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "GSMRCNN": "jaxtog.models.gsmr",
    "GSMRConfig": "jaxtog.models.gsmr",
    "init_variables": "jaxtog.models.gsmr",
    "MaskRCNN": "jaxtog.models.mask_rcnn",
    "MaskRCNNConfig": "jaxtog.models.mask_rcnn",
    "GraspRCNN": "jaxtog.models.grasp_rcnn",
    "GraspRCNNConfig": "jaxtog.models.grasp_rcnn",
    "TwoStageDetector": "jaxtog.models.detector",
    "DetectorConfig": "jaxtog.models.detector",
    "OSTOG": "jaxtog.ostog",
    "OSTOGResult": "jaxtog.ostog",
    "Embedder": "jaxtog.models.embedder",
    "GSMRPredictor": "jaxtog.predict",
    "load_database": "jaxtog.database",
    "reference_mask": "jaxtog.database",
    "load_torchvision_resnet50": "jaxtog.weights",
    "grasp_to_corners": "jaxtog.geometry",
    "corners_to_grasp": "jaxtog.geometry",
    "rotated_iou": "jaxtog.geometry",
    "grasp_success": "jaxtog.metrics",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'jaxtog' has no attribute {name!r}")
