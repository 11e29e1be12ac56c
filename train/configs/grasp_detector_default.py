"""OS-TOG's oriented grasp detector, the GPU default: Faster R-CNN ResNet-50 + FPN, 480 x 640,
13 classes (invalid + 12 angle bins of 15 degrees), anchor ratios 0.25 / 0.5 / 1.

    python -m train.grasp_detector --config default --workdir runs/grasp_detector          # synthetic
    python -m train.grasp_detector --config default --data /data/OCID_grasp --workdir runs/gd_ocid
    python -m train.grasp_detector --config default --data /data/cornell --workdir runs/gd_cornell

(``python -m train.grasp_detector`` with no flags on a GPU is the first line.)

The model is :class:`jaxtog.models.grasp_rcnn.GraspRCNNConfig`'s defaults (torchvision
``fasterrcnn_resnet50_fpn`` numbers, OS-TOG's classes and anchor ratios, candidates at
score >= 0.5) with GroupNorm (from scratch). OS-TOG trained on Cornell with 400 x 400
crops, +-25 px shifts and flips for 5 epochs from ImageNet weights; here whole images are
fitted to 480 x 640 with flips and colour jitter, and the optimiser is the one GSMR-CNN's
recipe A/B chose on the same detector core from scratch (AdamW 2e-4, weight decay 0.05,
clip 5, 200 warm-up steps; the model switches, schedule and optimiser are
``segmenter_default``'s). Not A/B-tested on this model: a
starting point. (Until 2026-12-24 it was SGD 0.02 with 500 warm-up steps: GA 70.0 % after
1,217 steps, H100.)

The four speed switches that keep the function are on (:data:`jaxtog.models.detector.
EXACT_SPEED_SWITCHES`; 1.23x for GSMR-CNN's ResNet-50 step on an H200); ``tiny`` keeps the
reference implementations.
"""
from train.configs import segmenter_default


def get_config() -> dict:
    c = segmenter_default.get_config()   # the same model switches, schedule and optimiser
    c["data"] = {                        # jaxtog.data.detection_batches.DetectionExampleConfig
        "max_grasps": 100,
        "augment": {"flip_lr": 0.5, "flip_ud": 0.5, "brightness": 0.2, "contrast": 0.2, "saturation": 0.2,
                    "hue": 0.02},
    }
    c["dataset"].update(
        train_split=None,                # OCID layout: data_split file; None: training_0 or the only training*.txt
        format="auto",                   # auto | ocid | cornell
        folds=5, test_fold=0,            # Cornell: image-wise folds, the test fold held out
    )
    return c
