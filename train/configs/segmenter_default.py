"""OS-TOG's class-agnostic segmenter, the GPU default: Mask R-CNN ResNet-50 + FPN, 480 x 640.

    python -m train.segmenter --config default --workdir runs/segmenter             # synthetic default
    python -m train.segmenter --config default --data /data/OCID_grasp --workdir runs/segmenter_ocid
    python -m train.segmenter --config default --data /data/OCID_grasp --init-from runs/segmenter \\
        --workdir runs/segmenter_ocid_ft                                             # fine-tune

(``python -m train.segmenter`` with no flags on a GPU is the first line.)

The model is :class:`jaxtog.models.mask_rcnn.MaskRCNNConfig`'s defaults (torchvision
``maskrcnn_resnet50_fpn`` numbers: 256 RPN anchors and 256 RoIs per image, 25 %
positives, 1000 proposals, 100 detections, score 0.5) with GroupNorm, as every model
here trains from scratch. OS-TOG fine-tuned torchvision's COCO-pretrained model with Adam
1e-4; without pretrained weights this uses the optimiser GSMR-CNN's recipe A/B chose on the
same detector core from scratch (``gsmr_r18_adamw``: AdamW 2e-4, weight decay 0.05, clip 5,
200 warm-up steps, x0.1 for the last fifth; it beat the paper's SGD 0.02 at equal steps on
GSMR-CNN's selection set, box AP 7.8 vs 3.7). Not A/B-tested on this model: a starting
point. (Until 2026-12-24 it was the SGD recipe with 500 warm-up steps, which a 130 s run,
244 steps, never left: H100, mask IoU 64.8 % at 17 % recall.)

The four speed switches that keep the function are on (:data:`jaxtog.models.detector.
EXACT_SPEED_SWITCHES`; 1.23x for GSMR-CNN's ResNet-50 step on an H200); ``tiny`` keeps the
reference implementations.
"""
from jaxtog.models.detector import EXACT_SPEED_SWITCHES


def get_config() -> dict:
    return {
        "model": {"backbone": "resnet50", "norm": "group", "image_size": (480, 640), "dtype": "bfloat16",
                  **EXACT_SPEED_SWITCHES},
        "data": {                        # jaxtog.data.detection_batches.DetectionExampleConfig
            "max_instances": 20,
            "augment": {"flip_lr": 0.5, "brightness": 0.2, "contrast": 0.2, "saturation": 0.2, "hue": 0.02},
        },
        "dataset": {
            "root": None,                # None: sim.default_data.default_dataset(); --data DIR
            "train_split": None,         # data_split file; None: training_0 or the only training*.txt
            "format": "auto",
        },
        "train": {
            "steps": 4000, "batch_size": 16, "seed": 0, "log_every": 50, "checkpoint_every": 1000,
            "keep_checkpoints": 2, "workers": 14, "prefetch": "process", "max_train_seconds": None,
            "decode_cache": True,
        },
        "optim": {
            "name": "adamw", "lr": 2e-4, "weight_decay": 0.05, "clip_norm": 5.0, "warmup_steps": 200,
            "decay_at": 0.8, "decay_factor": 0.1,
        },
    }
