"""``python -m eval.ostog`` end to end on a rendered synthetic scene.

The three sub-models are tiny and UNTRAINED (random weights in real training workdirs:
config.json + an orbax checkpoint; the segmenter's mask logits set to fill each box): what is tested is that the whole path runs, reads the
dataset's own database, answers with a stated outcome and draws the six panels, not that
the answer is right (the reasoning is tested with fakes in tests/test_ostog.py).
"""
import json

import cv2
import jax
import numpy as np
import pytest

from test_ostog_models import model_section, random_variables, rendered_scene, write_workdir

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene_and_models(tmp_path_factory):
    root = tmp_path_factory.mktemp("ostog_cli")
    data = rendered_scene(root / "data")
    from jaxtog.models.embedder import Embedder
    from jaxtog.models.detector import init_detector_variables
    from jaxtog.models.grasp_rcnn import GraspRCNN, tiny_grasp_rcnn_config
    from jaxtog.models.mask_rcnn import MaskRCNN, tiny_mask_rcnn_config
    wds = {}
    # threshold 0 so that the random models still hand segments and candidates on
    for name, cfg, cls in (("segmenter", tiny_mask_rcnn_config(detection_score_threshold=0.0, max_detections=8),
                            MaskRCNN),
                           ("grasp", tiny_grasp_rcnn_config(detection_score_threshold=0.0, max_detections=16),
                            GraspRCNN)):
        shapes = jax.eval_shape(lambda k, m=cls(cfg): init_detector_variables(m, k), jax.random.PRNGKey(0))
        rng = np.random.default_rng(1)
        variables = jax.tree.map(lambda s: rng.normal(0, 0.05, s.shape).astype(s.dtype), shapes)
        if name == "segmenter":   # a random mask head leaves masks empty: make them fill their boxes
            logits = variables["params"]["mask_head"]["logits"]
            logits["kernel"] = np.zeros_like(logits["kernel"])
            logits["bias"] = np.array([0.0, 3.0], np.float32)
        wds[name] = write_workdir(root / name, {"model": model_section(cfg)}, variables)
    emb = Embedder(trunk="resnet_tiny", embed_dim=16)
    variables = random_variables(emb, np.zeros((1, 64, 64, 3), np.uint8))
    wds["matcher"] = write_workdir(root / "matcher", {"model": {"trunk": "resnet_tiny", "embed_dim": 16,
                                                                "norm": "group", "dtype": "float32"},
                                                      "data": {"segment_size": 64}}, variables)
    image = next((data / "scenes").glob("*/rgb/*.png"))
    return data, image, wds, root


def _args(data, image, wds, out, obj, task, *extra):
    return ["--image", str(image), "--object", obj, "--task", task,
            "--database", str(data / "reference" / "database.json"), "--out", str(out),
            "--segmenter", wds["segmenter"], "--matcher", wds["matcher"], "--grasp-detector", wds["grasp"], *extra]


def test_eval_ostog_runs_and_draws_six_panels(scene_and_models, capsys):
    from eval import ostog
    from jaxtog.ostog import STATUSES
    data, image, wds, root = scene_and_models
    seq = image.parent.parent
    names = (data / "class_names.txt").read_text().split()
    obj = names[int((seq / "labels.txt").read_text().split(",")[0])]
    out, js = root / "ostog.png", root / "ostog.json"
    rc = ostog.main(_args(data, image, wds, out, obj, "handover", "--segment-threshold", "0",
                          "--grasp-threshold", "0", "--json", str(js),
                          "--affcorrs-set", "kmeans_iters=20", "--affcorrs-set", "k_target=16"))
    assert rc == 0
    text = capsys.readouterr().out
    res = json.loads(js.read_text())
    assert res["status"] in STATUSES and f"object '{obj}', task 'handover'" in text
    assert res["segments"] and res["candidates"]          # threshold 0: the random models give some
    assert {"segment", "magnify", "embed", "grasps", "match", "total"} <= set(res["timings_ms"])
    pic = cv2.imread(str(out))
    # 3 x 2 panels of the 320 x 240 scene, 4 px gaps
    assert pic.shape == (2 * 240 + 3 * 4, 3 * 320 + 4 * 4, 3)


def test_eval_ostog_bad_names_exit_2_listing_the_known(scene_and_models, capsys):
    from eval import ostog
    data, image, wds, root = scene_and_models
    assert ostog.main(_args(data, image, wds, root / "x.png", "spaceship", "handover")) == 2
    err = capsys.readouterr().err
    assert "unknown object 'spaceship'" in err and "hammer" in err and "mug" in err
    assert ostog.main(_args(data, image, wds, root / "x.png", "mug", "juggling")) == 2
    assert "known tasks: transport, handover" in capsys.readouterr().err
    assert not (root / "x.png").exists()


def test_detector_workdirs_take_the_pipeline_threshold(scene_and_models):
    from jaxtog.ostog_models import GraspDetectorPredictor, SegmenterPredictor
    _, _, wds, _ = scene_and_models
    assert SegmenterPredictor.from_workdir(wds["segmenter"]).config.detection_score_threshold == 0.0
    p = GraspDetectorPredictor.from_workdir(wds["grasp"], score_threshold=0.7)
    assert p.config.detection_score_threshold == 0.7 and p.step == 0 and p.config.candidate_score == "class"


def test_the_grasp_candidate_score_option_reaches_the_detector(scene_and_models):
    """--grasp-candidate-score grasp: the same weights, one candidate per RoI at its best angle,
    each scored 1 - P(invalid) >= any of its angle scores."""
    from eval.ostog import add_model_args, build_ostog
    import argparse
    from jaxtog.ostog_models import GraspDetectorPredictor
    data, image, wds, _ = scene_and_models
    ap = argparse.ArgumentParser()
    add_model_args(ap)
    models = ["--segmenter", wds["segmenter"], "--matcher", wds["matcher"], "--grasp-detector", wds["grasp"]]
    args = ap.parse_args(models + ["--grasp-candidate-score", "grasp", "--grasp-threshold", "0"])
    ostog = build_ostog(args, data / "reference" / "database.json")
    assert ostog.detect_grasps.config.candidate_score == "grasp"
    img = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    per_angle = GraspDetectorPredictor.from_workdir(wds["grasp"], score_threshold=0.0)(img)
    per_roi = ostog.detect_grasps(img)
    assert per_roi["num_valid"] >= 1 and per_angle["num_valid"] >= 1
    assert per_roi["scores"][0] >= per_angle["scores"][0] - 1e-6
