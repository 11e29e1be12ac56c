"""GSMR-CNN tiny: ResNet-tiny at 128 x 160, float32, for CPU tests and the CPU demonstration.

    python -m train.gsmr --config tiny --workdir /tmp/gsmr_tiny
    python -m train.gsmr --config tiny --steps 20 --workdir /tmp/gsmr_tiny   # smoke test

``python -m train.gsmr`` with no flags on a machine without a GPU runs this config with
:data:`DEMO` applied (a demonstration of well under 10 minutes on 2 cores).

Adam (lr 1.5e-3) instead of the paper's SGD: on this small model from scratch, SGD at
0.02 let the grasp loss spike before the decay, and Adam learns a scene in a few hundred
steps (tests/test_train_gsmr.py overfits one synthetic scene with it).
"""
from train.configs import gsmr_paper

# The CPU demonstration: enough steps for the losses to fall visibly.
DEMO = {"train.steps": 300, "train.batch_size": 4, "train.log_every": 25, "train.checkpoint_every": 150,
        "train.workers": 1}


def get_config() -> dict:
    c = gsmr_paper.get_config()
    c["model"].update(
        backbone="resnet_tiny", image_size=(128, 160), target_size=32, fpn_channels=32,
        fused_channels=48, anchor_scales=(16, 32, 64, 128, 256), rpn_channels=32,
        rpn_pre_nms_topk=300, rpn_pre_nms_topk_test=300, rpn_post_nms_topk=64,
        roi_batch_per_image=32, fc_dim=128, mask_head_channels=32, mask_head_convs=2,
        max_detections=10, dtype="float32")
    c["train"].update(steps=200, batch_size=2, log_every=20, checkpoint_every=100, workers=0, decode_cache=False,
                      prefetch="thread")
    c["optim"].update(name="adam", lr=1.5e-3, weight_decay=0.0, warmup_steps=20, decay_at=0.7)
    return c
