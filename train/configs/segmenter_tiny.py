"""OS-TOG's segmenter, tiny: :func:`jaxtog.models.mask_rcnn.tiny_mask_rcnn_config`
(ResNet-tiny, 128 x 160, float32) for CPU tests and the CPU demonstration.

    python -m train.segmenter --config tiny --workdir /tmp/segmenter_tiny
    python -m train.segmenter --config tiny --steps 20 --workdir /tmp/segmenter_tiny    # smoke test

``python -m train.segmenter`` with no flags on a machine without a GPU runs this config
with :data:`DEMO` applied. Adam 1.5e-3, as GSMR-CNN's tiny config (SGD at 0.02 is
unstable on this small model from scratch).
"""
from jaxtog.models.mask_rcnn import tiny_mask_rcnn_config
from train.configs import segmenter_default
from train.detection import model_section

DEMO = {"train.steps": 300, "train.batch_size": 4, "train.log_every": 25, "train.checkpoint_every": 150,
        "train.workers": 1}


def get_config() -> dict:
    c = segmenter_default.get_config()
    c["model"] = model_section(tiny_mask_rcnn_config(anchor_scales=(16, 32, 64, 128, 256)))
    c["data"]["max_instances"] = 10
    c["train"].update(steps=200, batch_size=2, log_every=20, checkpoint_every=100, workers=0,
                      decode_cache=False, prefetch="thread")
    c["optim"].update(name="adam", lr=1.5e-3, weight_decay=0.0, warmup_steps=20, decay_at=0.7)
    return c
