"""GSMR-CNN, the paper's model and schedule: ResNet-50 + FPN, fc 1024, 480 x 640 unpadded.

    python -m train.gsmr --config paper --workdir runs/gsmr_paper               # synthetic default
    python -m train.gsmr --config paper --split object --workdir runs/gsmr_paper_obj
    python -m train.gsmr --config paper --data /data/OCID_grasp --workdir runs/gsmr_ocid
    python -m train.gsmr --config paper --data /data/OCID_grasp --init-from runs/gsmr_paper \\
        --workdir runs/gsmr_ocid_ft                                              # fine-tune

(``python -m train.gsmr`` with no flags on a GPU runs ``r18_adamw``, the recipe the A/B chose.)

From the paper / public code (valerija-h/grasping_siamese_mask_rcnn): SGD momentum 0.9, weight
decay 1e-4, lr 0.02 then 0.002 for the last fifth, gradient clip 5, 25 epochs x 150
steps = 3750 steps, loss weights 2 / 0.1 / 2 / 0.5 / 1 / 0.8, 5 GT instances x 10 GT
grasps, 96 x 96 targets cut with their mask, 50 % flip / 50 % +-90 deg turns of the
target. Our choices: GroupNorm (no ImageNet weights here, so training starts from
scratch and frozen BN has nothing to freeze), no padding to 640 x 640, a linear warm-up
of 500 steps, batch 32 instead of 4 (the paper used one GPU; one H100 takes far more,
with the same step count), and ``train.max_train_seconds`` as a safety stop for
fixed-time GPU sessions (the run then saves and stops; rerunning continues it).
"""


def get_config() -> dict:
    return {
        "model": {                       # jaxtog.models.gsmr.GSMRConfig fields
            "backbone": "resnet50", "norm": "group", "image_size": (480, 640), "target_size": 96,
            "fpn_channels": 256, "fused_channels": 384, "fc_dim": 1024, "grasp_head": "fc",
            "rpn_batch_per_image": 64, "rpn_post_nms_topk": 500, "roi_batch_per_image": 100,
            "roi_positive_fraction": 0.33, "max_detections": 30, "dtype": "bfloat16",
        },
        "data": {                        # jaxtog.data.pipeline.ExampleConfig (sizes come from model)
            "max_instances": 5, "max_grasps": 10, "target_mode": "same", "target_background": "mean",
            "target_other_prob": 1.0,    # with target_mode instance/category: the share from another image
            "target_flip_prob": 0.5, "target_rotate_prob": 0.5,
            "augment": {"flip_lr": 0.5, "brightness": 0.2, "contrast": 0.2, "saturation": 0.2, "hue": 0.02},
        },
        "dataset": {
            "root": None,                # None: sim.default_data.default_dataset(); --data DIR
            "split": "image",            # image | object (held-out categories, GSMR-CNN's split)
            "train_split": None,         # data_split file; None: training_0 or the only training*.txt
        },
        "train": {
            "steps": 3750, "batch_size": 32, "seed": 0, "log_every": 50, "checkpoint_every": 1000,
            "keep_checkpoints": 2, "workers": 14, "prefetch": "process", "max_train_seconds": None,
            "decode_cache": True,
        },
        "optim": {
            "name": "sgd", "lr": 0.02, "momentum": 0.9, "weight_decay": 1e-4, "clip_norm": 5.0, "warmup_steps": 500,
            "decay_at": 0.8, "decay_factor": 0.1,
        },
    }
