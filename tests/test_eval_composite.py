"""eval.gsmr --detection-only on real-object composites (sim.composite) written from a
fake UMD_i tree, with stand-in predictors that know the ground truth."""
from __future__ import annotations

import json
import shutil
import types

import numpy as np
import pytest

from eval import gsmr as ev
from eval import gsmr_composite as ec
from jaxtog.data.ocid import OCIDGrasp
from jaxtog.data.targets import cut_target
from jaxtog.metrics.coco import coco_evaluate
from jaxtog.predict import GSMRPredictor
from reader_fixtures import write_umd_i_object
from sim.composite import CompositeConfig, write_composites

# bowl and knife are in the synthetic world, pot and shears are not (sim.composite).
CATEGORIES = ("bowl", "knife", "pot", "shears")
IN_SYNTHETIC = ("bowl", "knife")
TARGET = 32
D = 4                                  # max detections of the stand-ins


@pytest.fixture(scope="module")
def composites(tmp_path_factory):
    base = tmp_path_factory.mktemp("composite_eval")
    for cat in CATEGORIES:
        write_umd_i_object(base / "umd" / "dataset" / f"{cat}_01")
    meta = write_composites(base / "umd", base / "comp",
                            CompositeConfig(scenes=6, seed=3, width=200, height=150, long_side=(40, 70),
                                            min_objects=2, max_objects=4))
    return base / "comp", meta


class TruthPredictor:
    """Stands in for a GSMRPredictor: finds the instance the target was cut from (by
    cutting every instance of the scene the same way) and reports every instance of its
    category, with their true boxes and masks, at ``score``; ``found(name)`` False: none.
    ``shift`` moves the boxes right by that many pixels for categories in ``shifted``."""

    def __init__(self, root, score=0.95, found=lambda name: True, threshold=0.05, shift=0, shifted=()):
        reader = OCIDGrasp(root, "test_0", load_depth=False)
        self.truth = {reader[i].image.tobytes(): reader[i] for i in range(len(reader))}
        self.names = reader.class_names
        self.config = types.SimpleNamespace(detection_score_threshold=threshold, max_detections=D)
        self.target_size, self.step = TARGET, 11
        self.score, self.found, self.shift, self.shifted = score, found, shift, shifted
        self.calls = 0

    def _one(self, scene, target):
        s = self.truth[scene.tobytes()]
        source = [t for t in range(len(s.boxes))
                  if np.array_equal(cut_target(s.image, s.masks[t], s.boxes[t], TARGET, "mean"), target)]
        assert len(source) == 1
        cat = int(s.category_ids[source[0]])
        rows = np.flatnonzero(s.category_ids == cat) if self.found(self.names[cat]) else np.zeros(0, int)
        boxes = s.boxes[rows].copy()
        if self.names[cat] in self.shifted:
            boxes[:, [0, 2]] += self.shift
        return boxes, s.masks[rows]

    def dispatch(self, scenes, targets, packed_masks=True):
        assert packed_masks
        self.calls += 1
        b, (h, w) = len(scenes), scenes[0].shape[:2]
        out = {"boxes": np.zeros((b, D, 4), np.float32), "scores": np.zeros((b, D), np.float32),
               "grasps": np.zeros((b, D, 5), np.float32), "num_valid": np.zeros(b, np.int32),
               "masks_packed": np.zeros((b, D, h, (w + 7) // 8), np.uint8)}
        for j, (scene, target) in enumerate(zip(scenes, targets)):
            boxes, masks = self._one(scene, target)
            n = len(boxes)
            out["boxes"][j, :n], out["scores"][j, :n], out["num_valid"][j] = boxes, self.score, n
            out["masks_packed"][j, :n] = np.packbits(masks, axis=-1)
        return types.SimpleNamespace(result=lambda: out)


def _evaluate(root, meta, predictor, threshold=0.9):
    reader = OCIDGrasp(root, "test_0", load_depth=False)
    return ec.evaluate(predictor, reader, meta, score_threshold=threshold, batch_size=3, workers=0,
                       num_examples=2, progress=False)


def test_groups_and_queries_follow_the_composite(composites):
    root, meta = composites
    reader = OCIDGrasp(root, "test_0", load_depth=False)
    groups = ec.category_groups(reader.class_names, ec.read_composite(root, reader.class_names))
    ids = {n: reader.class_names.index(n) for n in CATEGORIES}
    assert groups == {"all": (1, 2, 3, 4), "in_synthetic": (ids["bowl"], ids["knife"]),
                      "not_in_synthetic": (ids["pot"], ids["shears"])}
    assert ec.category_groups(reader.class_names, None) == {"all": (1, 2, 3, 4)}
    summary, run = _evaluate(root, meta, TruthPredictor(root))
    # One query per (scene, category present); composites have no grasps and none is skipped.
    expected = sum(len(set(reader[i].category_ids.tolist())) for i in range(len(reader)))
    assert summary["num_queries"] == len(run.ground_truth) == expected and not summary["skipped"]
    g = summary["groups"]
    assert g["all"]["num_queries"] == g["in_synthetic"]["num_queries"] + g["not_in_synthetic"]["num_queries"]
    assert sum(c["num_queries"] for c in g["all"]["categories"].values()) == expected
    assert summary["grasps"] == "none" and summary["detection_only"] is True


def test_oracle_scores_100_everywhere_and_empty_scores_0(composites):
    root, meta = composites
    summary, _ = _evaluate(root, meta, TruthPredictor(root))
    for group in ec.GROUPS:
        for label in ("coco", "protocol"):
            r = summary["groups"][group][label]
            for key in ("bbox", "segm"):
                assert r[key] == {"AP": pytest.approx(1.0), "AP50": pytest.approx(1.0), "AP75": pytest.approx(1.0)}
                per_category = r["per_category_AP50"][key]
                assert len(per_category) >= 1 and all(v == pytest.approx(1.0) for v in per_category.values())
    assert summary["thresholds"]["coco"] == 0.05 and summary["thresholds"]["protocol"] == 0.9
    empty, _ = _evaluate(root, meta, TruthPredictor(root, found=lambda name: False))
    for group in ec.GROUPS:
        for label in ("coco", "protocol"):
            assert empty["groups"][group][label]["bbox"]["AP50"] == 0.0
            assert empty["groups"][group][label]["segm"]["AP"] == 0.0


def test_thresholds_groups_and_coco_agree(composites):
    root, meta = composites
    # Right answers at score 0.5: full marks at 0.05, nothing left at the protocol's 0.9.
    timid, _ = _evaluate(root, meta, TruthPredictor(root, score=0.5))
    assert timid["groups"]["all"]["coco"]["bbox"]["AP50"] == pytest.approx(1.0)
    assert timid["groups"]["all"]["protocol"]["bbox"]["AP50"] == 0.0
    # Only the synthetic world's categories found: a group's AP is the mean of its categories'.
    part, _ = _evaluate(root, meta, TruthPredictor(root, found=lambda name: name in IN_SYNTHETIC))
    g = part["groups"]
    assert g["in_synthetic"]["coco"]["segm"]["AP"] == pytest.approx(1.0)
    assert g["not_in_synthetic"]["coco"]["segm"]["AP"] == 0.0
    present = [n for n, c in g["all"]["categories"].items() if c["num_queries"]]
    share = sum(n in IN_SYNTHETIC for n in present) / len(present)
    assert g["all"]["coco"]["bbox"]["AP50"] == pytest.approx(share)
    assert g["all"]["coco"]["per_category_AP50"]["bbox"] == {n: float(n in IN_SYNTHETIC) for n in present}
    # Boxes of two categories off by 6 px: the 'all' group equals COCOeval's own summary.
    moved, run = _evaluate(root, meta, TruthPredictor(root, shift=6, shifted=("bowl", "pot")))
    ref = coco_evaluate(run.ground_truth, run.detections, iou_types=("bbox",))["bbox"]
    got = moved["groups"]["all"]["coco"]["bbox"]
    assert 0 < got["AP"] < 1
    assert got == {k: pytest.approx(ref[k]) for k in ec.STATS}


def _workdir(tmp_path, root):
    wd = tmp_path / "run"
    wd.mkdir()
    (wd / "config.json").write_text(json.dumps({"dataset": {"root": str(root), "split": "image"},
                                                "data": {"target_background": "mean"}}))
    return wd


def test_cli_writes_the_composite_json_and_refuses_its_own_test_set(composites, tmp_path, monkeypatch, capsys):
    root, meta = composites
    asked = []

    def fake_from_workdir(cls, wd, step=None, score_threshold=None, **kw):
        asked.append(score_threshold)
        return TruthPredictor(root, threshold=score_threshold)

    monkeypatch.setattr(GSMRPredictor, "from_workdir", classmethod(fake_from_workdir))
    wd = _workdir(tmp_path, tmp_path / "synthetic")
    rc = ev.main(["--workdir", str(wd), "--data", str(root), "--detection-only", "--no-progress",
                  "--batch-size", "4", "--examples", "2"])
    assert rc == 0 and asked == [0.05]                    # predicted once, at 0.05
    printed = capsys.readouterr().out
    assert "score >= 0.05 (as COCO AP is usually reported)" in printed
    assert "score >= 0.9 (GSMR-CNN's image-wise threshold)" in printed
    assert "not_in_synthetic" in printed and "-- met" in printed
    saved = json.loads((wd / "eval" / "gsmr_composite.json").read_text())
    assert saved["detection_only"] is True and saved["test_only"] is True and saved["composite_seed"] == 3
    assert saved["data"] == str(root) and saved["data_split"] == "test_0" and saved["step"] == 11
    assert set(saved["groups"]) == set(ec.GROUPS)
    assert saved["groups"]["all"]["coco"]["bbox"]["AP50"] == pytest.approx(1.0)
    assert (wd / "eval" / "gsmr_composite_predictions.png").stat().st_size > 1000
    # Without composite.json: one group; a missing split file is named.
    plain = tmp_path / "plain"
    shutil.copytree(root, plain)
    (plain / "composite.json").unlink()
    assert ev.main(["--workdir", str(wd), "--data", str(plain), "--detection-only", "--no-progress",
                    "--out", str(tmp_path / "o")]) == 0
    assert set(json.loads((tmp_path / "o" / "gsmr_composite.json").read_text())["groups"]) == {"all"}
    capsys.readouterr()
    assert ev.main(["--workdir", str(wd), "--data", str(plain), "--detection-only", "--test-split", "nope"]) == 2
    assert "no split file 'nope'" in capsys.readouterr().err
    # A workdir trained on the composites is refused, in both modes.
    (tmp_path / "own").mkdir()
    own = _workdir(tmp_path / "own", root)
    for mode in (["--detection-only"], ["--split", "image"]):
        assert ev.main(["--workdir", str(own), "--data", str(root), "--no-progress"] + mode) == 2
        err = capsys.readouterr().err
        assert "composite.json says test_only" in err and "refusing" in err
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / "composite.json").write_text("{not json")
    assert ev.main(["--workdir", str(wd), "--data", str(broken), "--detection-only"]) == 2
    assert f"{broken / 'composite.json'}: not valid JSON" in capsys.readouterr().err
    with pytest.raises(SystemExit):                        # Tables I/II need --split
        ev.parse_args(["--workdir", str(wd)])
