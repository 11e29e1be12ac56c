"""Train OS-TOG's class-agnostic instance segmenter (Mask R-CNN, object / background).

    python -m train.segmenter                       # GPU: the default config on the synthetic default
                                                    # CPU only: a short demonstration (tiny config)
    python -m train.segmenter [--config default|tiny|FILE.py] [--data DIR] [--workdir DIR]
        [--steps N] [--batch-size B] [--init-from WORKDIR] [--set section.key=value ...]

Data: ``--data DIR`` reads an OCID-grasp layout (real OCID-grasp or a synthetic dataset)
with :class:`jaxtog.data.ocid.OCIDGrasp`; every instance of every image is an "object"
(:class:`jaxtog.data.detection_batches.SegmenterBatches`). Without it, the synthetic
default (``sim.default_data.default_dataset()``). Training images: the ``data_split``
training file (``dataset.train_split``, else :func:`jaxtog.splits.resolve_split_file`).
The model: :class:`jaxtog.models.mask_rcnn.MaskRCNN`; evaluate with
``python -m eval.segmenter --workdir DIR``. The command line and workdir rules are
:mod:`train.detection`'s.
"""
from __future__ import annotations

import sys
from typing import Sequence

from jaxtog.data.detection_batches import SEGMENTER_KEYS, SegmenterBatches
from jaxtog.models.mask_rcnn import MaskRCNN, MaskRCNNConfig, init_mask_rcnn_variables
from train import detection

SEGMENTER = detection.Detector(
    family="segmenter", title="class-agnostic Mask R-CNN (OS-TOG segmenter)", config_cls=MaskRCNNConfig,
    model_cls=MaskRCNN, init=init_mask_rcnn_variables, batches=SegmenterBatches, keys=SEGMENTER_KEYS,
    formats=("ocid",))


def main(argv: Sequence[str] | None = None) -> int:
    return detection.main(SEGMENTER, argv)


if __name__ == "__main__":
    sys.exit(main())
