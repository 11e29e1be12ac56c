"""train.segmenter / train.grasp_detector (through train.detection and train.loop) and
eval.segmenter / eval.grasp_detector: configs, command-line errors, and on a drawn
OCID-layout dataset: the segmenter's loss falls and it segments the scene it trained on;
the grasp detector overfits one scene to grasp accuracy 1.0."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from train import detection
from train import grasp_detector as tg
from train import segmenter as ts

sys.path.insert(0, str(Path(__file__).parent))
from test_detection_batches import write_bar_dataset, write_cornell  # noqa: E402

FAMILIES = [ts.SEGMENTER, tg.GRASP_DETECTOR]


def rows(workdir: Path) -> list[dict]:
    return [json.loads(l) for l in (workdir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("det", FAMILIES, ids=lambda d: d.family)
@pytest.mark.parametrize("name", detection.CONFIG_NAMES)
def test_every_config_builds(det, name):
    cfg = detection.load_config(det, name)
    mcfg = detection.model_config(det, cfg)
    ecfg = detection.example_config(cfg, mcfg)
    assert isinstance(mcfg, det.config_cls) and ecfg.image_size == mcfg.image_size
    from train.loop import check_train_config, make_optimizer
    check_train_config(cfg)
    make_optimizer(cfg["optim"], cfg["train"]["steps"])
    doc = (detection.CONFIG_DIR / f"{det.family}_{name}.py").read_text()
    assert f"python -m train.{det.family} --config {name}" in doc
    json.dumps(cfg)
    if name == "default":
        assert (mcfg.backbone, mcfg.image_size, mcfg.norm) == ("resnet50", (480, 640), "group")


@pytest.mark.parametrize("det", FAMILIES, ids=lambda d: d.family)
def test_no_flags_on_a_cpu_is_the_tiny_demonstration(det):
    import importlib
    import jax
    if jax.default_backend() != "cpu":
        pytest.skip("this machine has an accelerator")
    demo = importlib.import_module(f"train.configs.{det.family}_tiny").DEMO
    cfg, name, is_demo = detection.build_config(det, detection.parse_args(det, []))
    assert is_demo and name == "tiny" and cfg["train"]["steps"] == demo["train.steps"]
    assert detection.model_config(det, cfg).backbone == "resnet_tiny"


def test_command_line_errors(tmp_path, capsys):
    def error(argv, main=ts.main):
        assert main(argv + ["--workdir", str(tmp_path / "w"), "--no-progress"]) == 2
        lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), lines
        return lines[0]

    assert "unknown key 'nope'" in error(["--config", "tiny", "--set", "optim.nope=1"])
    assert "model.fc_dim must be an integer" in error(["--config", "tiny", "--set", "model.fc_dim='x'"])
    assert "MaskRCNNConfig: backbone must be one of" in error(["--config", "tiny", "--set", "model.backbone='vgg'"])
    assert f"--data {tmp_path / 'none'}: no such folder" in error(["--config", "tiny", "--data", str(tmp_path / "none")])
    cornell = write_cornell(tmp_path / "cornell", 3)
    assert "a cornell folder, but the segmenter needs ocid" in error(["--config", "tiny", "--data", str(cornell)])
    assert "dataset.format must be one of" in error(["--config", "tiny", "--set", "dataset.format='cornell'",
                                                     "--data", str(cornell)])
    assert "train.steps must be an integer >= 1" in error(["--config", "tiny", "--steps", "0"], tg.main)
    assert not (tmp_path / "w").exists()


def _train(main, data: Path, workdir: Path, steps: int) -> None:
    rc = main(["--config", "tiny", "--data", str(data), "--workdir", str(workdir), "--steps", str(steps),
               "--batch-size", "1", "--no-progress", "--set", "data.augment={}", "--set", "train.log_every=20",
               "--set", f"train.checkpoint_every={steps}"])
    assert rc == 0


@pytest.mark.slow
def test_segmenter_loss_falls_and_it_segments_its_scene(tmp_path, capsys):
    data = write_bar_dataset(tmp_path / "bars", shifts_train=(0,), shifts_val=(0,))
    wd = tmp_path / "seg"
    _train(ts.main, data, wd, 60)
    r = rows(wd)
    assert r[-1]["step"] == 60 and r[-1]["loss"] < 0.5 * r[0]["loss"], [x["loss"] for x in r]
    for k in ("mask", "class", "rpn_class"):
        assert r[-1][k] < r[0][k], k
    import eval.segmenter as es
    capsys.readouterr()
    assert es.main(["--workdir", str(wd), "--out", str(tmp_path / "ev")]) == 0
    printed = capsys.readouterr().out
    assert "instance segmentation: mask IoU (matched)" in printed and "COCO mask AP" in printed
    s = json.loads((tmp_path / "ev" / "segmenter_summary.json").read_text())
    assert s["num_images"] == 1 and s["num_instances"] == 3
    assert s["recall"] == 1.0 and s["mask_iou"] >= 0.7, s          # every bar found, masks close
    assert s["mask_AP50"] >= 0.9, s


@pytest.mark.slow
def test_grasp_detector_overfits_one_scene_to_grasp_accuracy_one(tmp_path, capsys):
    data = write_bar_dataset(tmp_path / "bars", shifts_train=(0,), shifts_val=(0,))
    wd = tmp_path / "gd"
    _train(tg.main, data, wd, 150)
    r = rows(wd)
    assert r[-1]["loss"] < 0.25 * r[0]["loss"], [x["loss"] for x in r]
    import eval.grasp_detector as eg
    capsys.readouterr()
    assert eg.main(["--workdir", str(wd), "--out", str(tmp_path / "ev")]) == 0
    assert "grasp detection: GA (top candidate)" in capsys.readouterr().out
    s = json.loads((tmp_path / "ev" / "grasp_detector_summary.json").read_text())
    assert s["num_images"] == 1 and s["GA"] == 1.0, s
    assert s["num_candidates"] >= 5 and s["candidate_precision"] >= 0.8, s          # of 7 GT grasps
    assert s["covered"] is not None and s["covered_correct"] <= s["covered"], s
    # the same weights, one candidate per RoI scored 1 - P(invalid) (an option)
    assert eg.main(["--workdir", str(wd), "--candidate-score", "grasp", "--out", str(tmp_path / "ev")]) == 0
    assert "candidate score: grasp" in capsys.readouterr().out
    s2 = json.loads((tmp_path / "ev" / "grasp_detector_summary_grasp.json").read_text())
    assert s2["candidate_score"] == "grasp" and s["candidate_score"] == "class"
    assert s2["GA"] == 1.0 and s2["num_candidates"] >= 3, s2
    from jaxtog.ostog_models import GraspDetectorPredictor
    with pytest.raises(ValueError, match="unknown GraspRCNNConfig field\\(s\\) nope"):
        GraspDetectorPredictor.from_workdir(wd, config_overrides={"nope": 1})
    with pytest.raises(ValueError, match="candidate_score must be one of"):
        GraspDetectorPredictor.from_workdir(wd, config_overrides={"candidate_score": "best"})


def test_instance_coverage_counts_candidates_centred_on_each_object():
    """Hand-computed: three instances, two with grasps; candidates on the first (one of them
    correct for it), none on the second; the third has no grasps and is not counted."""
    import numpy as np
    from eval.grasp_detector import evaluate, instance_coverage
    from jaxtog.data.schema import Sample
    masks = np.zeros((3, 20, 30), bool)
    masks[0, 2:8, 2:12] = masks[1, 10:18, 2:12] = masks[2, 10:18, 20:28] = True
    grasps = np.zeros((3, 2, 5), np.float32)
    grasps[0, 0] = (6, 5, 8, 3, 0)
    grasps[1, 0] = (7, 14, 8, 3, 0)
    valid = np.array([[True, False], [True, False], [False, False]])
    s = Sample(np.zeros((20, 30, 3), np.uint8), np.zeros((3, 4), np.float32), np.arange(3, dtype=np.int32),
               ["a", "b", "c"], grasps, valid, masks=masks)
    cands = np.array([[6.2, 5.1, 8, 3, 0.05],      # on instance 0, correct
                      [3.0, 3.0, 8, 3, 1.5],       # on instance 0, turned 86 deg: wrong
                      [24.0, 14.0, 8, 3, 0]])      # on instance 2 (no grasps)
    assert instance_coverage(cands, s) == {"instances": 2, "covered": 1, "covered_correct": 1}
    assert instance_coverage(cands[1:], s) == {"instances": 2, "covered": 1, "covered_correct": 0}
    out = {"grasps": cands, "scores": np.array([0.9, 0.8, 0.7]), "num_valid": 3}
    summary = evaluate(lambda image: out, [s])
    assert summary["instances_with_grasps"] == 2 and summary["covered"] == 0.5 == summary["covered_correct"]
    assert summary["GA"] == 1.0
    no_masks = Sample(s.image, s.boxes, s.category_ids, s.category_names, grasps, valid)
    assert evaluate(lambda image: out, [no_masks])["covered"] is None      # Cornell: no instance masks
