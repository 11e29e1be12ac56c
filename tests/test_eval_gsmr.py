"""eval.gsmr on a tiny hand-made OCID-layout dataset with an oracle stand-in model."""
from __future__ import annotations

import json
import math

import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import pytest

from eval import gsmr as ev
from eval import gsmr_engine as engine
from jaxtog import splits
from jaxtog.data.ocid import OCIDGrasp, write_class_names, write_ocid_image
from jaxtog.data.schema import SkipCounter
from jaxtog.models.gsmr import GSMRConfig
from jaxtog.predict import GSMRPredictor

H, W = 48, 64                      # dataset images; the model frame is twice this
BG = 100
COLORS = {1: (255, 0, 0), 2: (0, 200, 0), 3: (0, 0, 255)}
NAMES = ["background", "red", "green", "blue"]
CONFIG = GSMRConfig(backbone="resnet_tiny", image_size=(96, 128), target_size=32, max_detections=3)
# (category, x1, y1, x2, y2, has grasps) per image
SCENES = [
    [(1, 4, 6, 20, 22, True), (2, 30, 10, 50, 30, True)],
    [(1, 40, 20, 60, 44, True), (3, 6, 4, 22, 30, True)],
    [(2, 8, 8, 24, 20, True), (3, 34, 18, 58, 40, False)],       # blue lacks grasps: skipped
]


def oracle_grasp(box, theta=0.0):
    x1, y1, x2, y2 = box
    return np.array([(x1 + x2) / 2, (y1 + y2) / 2, 0.6 * (x2 - x1), 0.3 * (y2 - y1), theta], np.float32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_ocid")
    write_class_names(root, NAMES)
    for n, objects in enumerate(SCENES):
        rgb = np.full((H, W, 3), BG, np.uint8)
        inst = np.zeros((H, W), np.int32)
        labels, grasps = [], {}
        for k, (c, x1, y1, x2, y2, has) in enumerate(objects, start=1):
            rgb[y1:y2, x1:x2] = COLORS[c]
            inst[y1:y2, x1:x2] = k
            labels.append(c)
            if has:   # the oracle's grasp and a second one, shifted and turned by 0.2 rad
                g = oracle_grasp((x1, y1, x2, y2))
                grasps[k] = np.stack([g, g + np.array([2, 1, 0, 0, 0.2], np.float32)])
        write_ocid_image(root, f"tiny/seq{n:02d}", "0000.png", rgb, inst, labels, grasps, split="validation_0")
    return root


class Oracle(nn.Module):
    """Finds the pixels of the target's colour (the centre pixel of the target image) in
    the model-frame scene; one detection: their box, a full mask, a centred grasp."""

    config: GSMRConfig
    theta: float = 0.0
    score: float = 0.95

    def detect(self, scene, target):
        t = target.shape[1] // 2
        color = target[:, t, t].astype(jnp.float32)                              # [B, 3]
        s = scene.astype(jnp.float32)
        dist = jnp.abs(s - color[:, None, None]).sum(-1)
        to_bg = jnp.abs(color - BG).sum(-1)[:, None, None]
        hit = dist < 0.5 * to_bg                                                 # [B, H, W]
        ys, xs = jnp.arange(s.shape[1]), jnp.arange(s.shape[2])
        rows, cols = hit.any(2), hit.any(1)
        big = 1e9
        x1 = jnp.min(jnp.where(cols, xs, big), 1)
        x2 = jnp.max(jnp.where(cols, xs + 1, -big), 1)
        y1 = jnp.min(jnp.where(rows, ys, big), 1)
        y2 = jnp.max(jnp.where(rows, ys + 1, -big), 1)
        found = hit.any((1, 2))
        d = self.config.max_detections
        box = jnp.stack([x1, y1, x2, y2], -1) * found[:, None]
        g = jnp.stack([(x1 + x2) / 2, (y1 + y2) / 2, 0.6 * (x2 - x1), 0.3 * (y2 - y1),
                       jnp.full_like(x1, self.theta)], -1) * found[:, None]
        pad = lambda a: jnp.zeros((a.shape[0], d) + a.shape[1:], jnp.float32).at[:, 0].set(a)
        return {"boxes": pad(box), "scores": pad(self.score * found.astype(jnp.float32)),
                "masks": pad(jnp.ones((s.shape[0], 28, 28)) * found[:, None, None]),
                "grasps": pad(g), "num_valid": found.astype(jnp.int32)}


def predictor(theta=0.0, threshold=0.05, score=0.95):
    return GSMRPredictor(CONFIG, {}, model=Oracle(CONFIG, theta, score), score_threshold=threshold)


def test_queries_follow_the_protocol(dataset):
    reader = OCIDGrasp(dataset, "validation_0", load_depth=False)
    assert splits.evaluation_categories(reader.class_names, "image") == (1, 2, 3)
    held_out = splits.evaluation_categories(reader.class_names, "object")
    assert len(held_out) == 1 and held_out[0] in (1, 2, 3)
    skips = SkipCounter()
    qs = [q for i in range(len(reader)) for q in engine.make_queries(reader[i], i, (1, 2, 3), 32, "mean", skips)]
    assert [(q.sample_index, q.category) for q in qs] == [(0, 1), (0, 2), (1, 1), (1, 3), (2, 2)]
    assert skips.counts == {engine.SKIP_MISSING_GRASPS: 1}
    assert qs[0].target.shape == (32, 32, 3) and tuple(qs[0].target[16, 16]) == COLORS[1]
    # Two instances of one category: both are ground truth, the larger one is the target.
    s = reader[0]
    s.category_ids[:] = 1
    two = engine.make_queries(s, 0, (1,), 32, "mean", SkipCounter())
    assert len(two) == 1 and len(two[0].gt_boxes) == 2
    assert tuple(two[0].target[16, 16]) == COLORS[2]          # the green box is larger


def test_oracle_scores_full_marks_and_wrong_angle_fails_grasps(dataset):
    reader = OCIDGrasp(dataset, "validation_0", load_depth=False)
    summary, run = ev.evaluate(predictor(), reader, "image", score_threshold=0.9, batch_size=2, workers=2,
                               num_examples=2, progress=False)
    assert summary["num_queries"] == 5 and summary["num_images"] == 3
    for r in (summary, summary["coco_threshold"]):
        for key in ("bbox", "segm"):
            assert r[key]["AP"] == pytest.approx(1.0) and r[key]["AP75"] == pytest.approx(1.0)
            assert r[key]["AR100"] == pytest.approx(1.0) and r[key]["num_tp50"] == 5
            assert r[key]["GA"] == pytest.approx(1.0) and r[key]["GA50"] == pytest.approx(1.0)
    assert len(run.examples) == 2 and run.examples[0][1]["masks"].shape == (1, H, W)
    # The same detections with the grasp turned 90 degrees: every grasp fails.
    turned, _ = ev.evaluate(predictor(theta=math.pi / 2 - 1e-3), reader, "image", batch_size=4,
                            workers=0, num_examples=0, progress=False)
    assert turned["bbox"]["AP"] == pytest.approx(1.0)
    assert turned["bbox"]["GA"] == 0.0 and turned["segm"]["GA50"] == 0.0


def test_both_score_thresholds_from_one_prediction(dataset, capsys):
    """Right answers at score 0.5: full marks at 0.05 (coco_threshold), none at the
    protocol's 0.9 (bbox / segm, the keys older readers know); a predictor that cut at
    0.9 cannot give the 0.05 table, and no threshold below its own cut is accepted."""
    reader = OCIDGrasp(dataset, "validation_0", load_depth=False)
    summary, _ = ev.evaluate(predictor(score=0.5), reader, "image", score_threshold=0.9, batch_size=4,
                             workers=0, num_examples=0, progress=False)
    assert summary["score_threshold"] == 0.9 and summary["thresholds"]["predicted_at"] == 0.05
    assert summary["bbox"]["AP"] == 0.0 and summary["segm"]["AR100"] == 0.0 and summary["bbox"]["num_tp50"] == 0
    coco = summary["coco_threshold"]
    assert coco["score_threshold"] == 0.05
    assert coco["bbox"]["AP"] == pytest.approx(1.0) and coco["segm"]["GA50"] == pytest.approx(1.0)
    ev.print_tables(summary)
    out = capsys.readouterr().out
    protocol_at = out.index("score >= 0.9 (GSMR-CNN's image-wise threshold)")
    coco_at = out.index("score >= 0.05 (as COCO AP is usually reported)")
    assert protocol_at < coco_at
    assert out[:coco_at].split("\n")[2].split()[1] == "0.0"           # box AP at 0.9
    assert out[coco_at:].split("\n")[2].split()[1] == "100.0"         # box AP at 0.05
    cut, _ = ev.evaluate(predictor(threshold=0.9), reader, "image", workers=0, num_examples=0, progress=False)
    assert cut["score_threshold"] == 0.9 and cut["coco_threshold"] is None
    with pytest.raises(ValueError, match="cannot report score threshold"):
        ev.evaluate(predictor(threshold=0.9), reader, "image", score_threshold=0.7, progress=False)


def test_object_wise_categories_and_split_file_from_the_dataset(tmp_path):
    d = tmp_path / "data_split"
    d.mkdir()
    for name in ("training_0", "validation_0", "objectwise_validation_0"):
        (d / f"{name}.txt").write_text("")
    assert splits.resolve_split_file(tmp_path, None, "validation", "object") == "objectwise_validation_0"
    assert splits.resolve_split_file(tmp_path, None, "validation", "image") == "validation_0"
    (d / "mine.txt").write_text("")
    assert splits.resolve_split_file(tmp_path, "mine", "validation", "image") == "mine"
    with pytest.raises(ValueError, match="no split file 'theirs'"):
        splits.resolve_split_file(tmp_path, "theirs", "validation", "image")
    (d / "objectwise_categories.json").write_text(json.dumps({"held_out_ids": [3, 1]}))
    assert splits.evaluation_categories(NAMES, "object", tmp_path) == (1, 3)
    (d / "objectwise_categories.json").write_text(json.dumps({"held_out_ids": [7]}))
    with pytest.raises(ValueError, match="objectwise_categories.json"):
        splits.evaluation_categories(NAMES, "object", tmp_path)
    (d / "objectwise_categories.json").write_text("{broken")
    with pytest.raises(ValueError, match="objectwise_categories.json: not valid JSON"):
        splits.evaluation_categories(NAMES, "object", tmp_path)
    # OCID: GSMR-CNN's ignored classes never count; its published held-out set.
    from jaxtog.data.ocid import OCID_CLASSES
    assert 5 not in splits.evaluation_categories(OCID_CLASSES, "image")
    assert splits.evaluation_categories(OCID_CLASSES, "object") == (2, 3, 8, 10, 19, 20, 21, 26)


def test_table_formatting():
    res = {"bbox": {**{n: 0.5 for n in ev.TABLE1}, **{n: 0.25 for n in ev.TABLE2}, "num_tp50": 7},
           "segm": {**{n: -1.0 for n in ev.TABLE1}, **{n: 1.0 for n in ev.TABLE2}, "num_tp50": 3}}
    text = ev.format_tables(res)
    lines = text.splitlines()
    box1 = next(l for l in lines if l.startswith("box"))
    assert box1.split()[1:] == ["50.0"] * len(ev.TABLE1)
    mask1 = next(l for l in lines if l.startswith("mask"))
    assert mask1.split()[1:] == ["-"] * len(ev.TABLE1)
    box2 = [l for l in lines if l.startswith("box")][1]
    assert box2.split()[1:] == ["25.0"] * len(ev.TABLE2) + ["7"]
    assert "Table I" in text and "Table II" in text and "GA50" in text


def test_cli_writes_json_png_and_prints_tables(dataset, tmp_path, monkeypatch, capsys):
    workdir = tmp_path / "run"
    workdir.mkdir()
    (workdir / "config.json").write_text(json.dumps({"dataset": {"root": str(dataset), "split": "object"}}))

    def fake_from_workdir(cls, wd, step=None, score_threshold=None, **kw):
        p = predictor(threshold=score_threshold)
        p.step = 123
        return p

    monkeypatch.setattr(GSMRPredictor, "from_workdir", classmethod(fake_from_workdir))
    rc = ev.main(["--workdir", str(workdir), "--split", "object", "--batch-size", "2",
                  "--no-progress", "--examples", "3"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "NOT inflated" in out and "Table I" in out and "Table II" in out
    assert "object-wise split" in out and "step 123" in out
    saved = json.loads((workdir / "eval" / "gsmr_object.json").read_text())
    assert saved["score_threshold"] == pytest.approx(0.7) and saved["split"] == "object"
    assert saved["thresholds"]["predicted_at"] == 0.05 and saved["coco_threshold"]["segm"]["AP"] == pytest.approx(1.0)
    assert "score >= 0.7 (GSMR-CNN's object-wise threshold)" in out
    assert saved["bbox"]["AP"] == pytest.approx(1.0) and saved["segm"]["GA"] == pytest.approx(1.0)
    assert saved["num_queries"] >= 1
    assert (workdir / "eval" / "gsmr_object_predictions.png").stat().st_size > 1000


def test_predict_cli_on_own_images(dataset, tmp_path, monkeypatch, capsys):
    from eval import predict as ep
    from jaxtog import viz
    scene_path = dataset / "tiny" / "seq01" / "rgb" / "0000.png"
    target = np.full((30, 18, 3), COLORS[3], np.uint8)          # a blue object, any size
    viz.save_image(tmp_path / "t.png", target)

    def fake_from_workdir(cls, wd, step=None, score_threshold=None, **kw):
        p = predictor(threshold=0.5 if score_threshold is None else score_threshold)
        p.step = 5
        return p

    monkeypatch.setattr(GSMRPredictor, "from_workdir", classmethod(fake_from_workdir))
    rc = ep.main(["--workdir", str(tmp_path), "--scene", str(scene_path), "--target",
                  str(tmp_path / "t.png"), "--out", str(tmp_path / "p.png"), "--json", str(tmp_path / "p.json"),
                  "--time", "2"])
    assert rc == 0
    records = json.loads((tmp_path / "p.json").read_text())["detections"]
    assert len(records) == 1
    np.testing.assert_allclose(records[0]["box"], [6, 4, 22, 30])          # SCENES[1] blue, input pixels
    assert records[0]["mask_area"] == 16 * 26
    printed = capsys.readouterr().out
    assert "1 detection(s)" in printed and "batch-1 latency" in printed
    saved = json.loads((tmp_path / "p.json").read_text())
    assert saved["detections"][0]["score"] == pytest.approx(0.95) and saved["latency"]["model_ms"] > 0
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_cli_end_to_end_with_a_real_tiny_checkpoint(dataset, tmp_path, capsys):
    """train.loop checkpoint layout + config.json -> from_workdir -> Tables I/II (random
    weights, so only the plumbing and the value ranges are checked)."""
    from test_predict import TINY, random_variables          # same model: its compile is shared
    from train.loop import TrainState, checkpoint_manager, save_checkpoint
    workdir = tmp_path / "run"
    state = TrainState(step=jnp.asarray(3, jnp.int32), params=random_variables(TINY)["params"],
                       opt_state={}, extra={})
    mngr = checkpoint_manager(workdir)
    save_checkpoint(mngr, state)
    mngr.wait_until_finished()
    mngr.close()
    model = {k: getattr(TINY, k) for k in (
        "backbone", "image_size", "target_size", "fpn_channels", "fused_channels", "rpn_channels", "fc_dim",
        "mask_head_channels", "mask_head_convs", "rpn_pre_nms_topk_test", "rpn_post_nms_topk",
        "max_detections", "detection_score_threshold", "dtype", "anchor_scales")}
    cfg = {"model": model, "dataset": {"root": str(dataset), "split": "image"},
           "data": {"target_background": "mean"}}
    (workdir / "config.json").write_text(json.dumps(cfg))
    assert ev.main(["--workdir", str(workdir), "--split", "image", "--batch-size", "1", "--score-threshold", "0",
                    "--no-progress", "--out", str(tmp_path / "out")]) == 0
    saved = json.loads((tmp_path / "out" / "gsmr_image.json").read_text())
    assert saved["step"] == 3 and saved["num_queries"] == 5 and saved["score_threshold"] == 0.0
    for key in ("bbox", "segm"):
        assert all(-1.0 <= saved[key][n] <= 1.0 for n in ev.TABLE1 + ev.TABLE2)
    assert "Table II" in capsys.readouterr().out
