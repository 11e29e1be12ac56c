"""Train OS-TOG's oriented grasp detector (Faster R-CNN over 12 angle bins + invalid).

    python -m train.grasp_detector                  # GPU: the default config on the synthetic default
                                                    # CPU only: a short demonstration (tiny config)
    python -m train.grasp_detector [--config default|tiny|FILE.py] [--data DIR] [--workdir DIR]
        [--steps N] [--batch-size B] [--init-from WORKDIR] [--set section.key=value ...]

Data: ``--data DIR`` is an OCID-grasp layout (real OCID-grasp or synthetic; every grasp
of every instance is a target) or Cornell (``pcd*r.png`` + ``cpos.txt``; an image-wise
split, ``dataset.folds`` folds of which ``dataset.test_fold`` is held out for
evaluation); ``dataset.format`` auto | ocid | cornell. Without it, the synthetic default.
Batches: :class:`jaxtog.data.detection_batches.GraspBatches`; the model:
:class:`jaxtog.models.grasp_rcnn.GraspRCNN`; evaluate with
``python -m eval.grasp_detector --workdir DIR``. The command line and workdir rules are
:mod:`train.detection`'s.
"""
from __future__ import annotations

import sys
from typing import Sequence

from jaxtog.data.detection_batches import GRASP_KEYS, GraspBatches
from jaxtog.models.grasp_rcnn import GraspRCNN, GraspRCNNConfig, init_grasp_rcnn_variables
from train import detection

GRASP_DETECTOR = detection.Detector(
    family="grasp_detector", title="oriented grasp detector (OS-TOG)", config_cls=GraspRCNNConfig,
    model_cls=GraspRCNN, init=init_grasp_rcnn_variables, batches=GraspBatches, keys=GRASP_KEYS,
    formats=("ocid", "cornell"))


def main(argv: Sequence[str] | None = None) -> int:
    return detection.main(GRASP_DETECTOR, argv)


if __name__ == "__main__":
    sys.exit(main())
