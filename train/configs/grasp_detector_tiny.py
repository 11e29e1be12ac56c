"""OS-TOG's grasp detector, tiny: :func:`jaxtog.models.grasp_rcnn.tiny_grasp_rcnn_config`
(ResNet-tiny, 128 x 160, anchors 16..256, float32) for CPU tests and the CPU demonstration.

    python -m train.grasp_detector --config tiny --workdir /tmp/grasp_detector_tiny
    python -m train.grasp_detector --config tiny --steps 20 --workdir /tmp/gd_tiny      # smoke test

``python -m train.grasp_detector`` with no flags on a machine without a GPU runs this
config with :data:`DEMO` applied. Adam (3e-3; tests/test_models_grasp_rcnn.py overfits
a drawn scene with it in 100 steps).
"""
from jaxtog.models.grasp_rcnn import tiny_grasp_rcnn_config
from train.configs import grasp_detector_default
from train.detection import model_section

DEMO = {"train.steps": 300, "train.batch_size": 4, "train.log_every": 25, "train.checkpoint_every": 150,
        "train.workers": 1}


def get_config() -> dict:
    c = grasp_detector_default.get_config()
    c["model"] = model_section(tiny_grasp_rcnn_config())
    c["data"]["max_grasps"] = 64
    c["train"].update(steps=200, batch_size=2, log_every=20, checkpoint_every=100, workers=0,
                      decode_cache=False, prefetch="thread")
    c["optim"].update(name="adam", lr=3e-3, weight_decay=0.0, warmup_steps=10, decay_at=0.7)
    return c
