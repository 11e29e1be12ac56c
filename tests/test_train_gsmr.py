"""train.gsmr: configs, flags, data selection; and the issue's acceptance test -- the tiny
config overfits one synthetic scene (grasp accuracy 1.0, box AP >= 0.9)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from jaxtog.configs import ConfigError
from jaxtog.data.io import DatasetError
from train import gsmr

sys.path.insert(0, str(Path(__file__).parent))
from test_data_pipeline import write_toy_ocid  # noqa: E402


# --------------------------------------------------------------------------- configs
@pytest.mark.parametrize("name", gsmr.CONFIG_NAMES)
def test_every_config_builds_its_model_and_pipeline(name):
    cfg = gsmr.load_config(name)
    mcfg = gsmr.model_config(cfg)
    ecfg = gsmr.example_config(cfg, mcfg)
    assert ecfg.image_size == mcfg.image_size and ecfg.target_size == mcfg.target_size
    assert cfg["train"]["steps"] > 0 and cfg["train"]["batch_size"] > 0
    from train.loop import make_optimizer
    make_optimizer(cfg["optim"], cfg["train"]["steps"])
    doc = Path(gsmr.CONFIG_DIR / f"gsmr_{name}.py").read_text()
    assert f"python -m train.gsmr --config {name}" in doc          # run command in its docstring
    json.dumps(cfg)                                                # goes into config.json


def test_paper_config_is_the_paper_recipe():
    cfg = gsmr.load_config("paper")
    m = gsmr.model_config(cfg)
    assert (m.backbone, m.image_size, m.target_size, m.fc_dim) == ("resnet50", (480, 640), 96, 1024)
    o = cfg["optim"]
    assert (o["name"], o["lr"], o["momentum"], o["weight_decay"], o["clip_norm"], o["decay_at"], o["decay_factor"]) \
        == ("sgd", 0.02, 0.9, 1e-4, 5.0, 0.8, 0.1)
    assert cfg["data"]["max_instances"] == 5 and cfg["data"]["max_grasps"] == 10


def test_flags_and_overrides(tmp_path):
    args = gsmr.parse_args(["--config", "quick", "--steps", "7", "--batch-size", "6", "--split", "object",
                            "--data", str(tmp_path), "--set", "optim.lr=0.5", "--set", "model.fc_dim=64",
                            "--set", "data.augment={'flip_lr': 0.25}"])
    cfg, name, demo = gsmr.build_config(args)
    assert (name, demo) == ("quick", False)
    assert cfg["train"]["steps"] == 7 and cfg["train"]["batch_size"] == 6
    assert cfg["dataset"]["split"] == "object" and cfg["dataset"]["root"] == str(tmp_path)
    assert cfg["optim"]["lr"] == 0.5 and gsmr.model_config(cfg).fc_dim == 64
    assert gsmr.example_config(cfg, gsmr.model_config(cfg)).augment.flip_lr == 0.25
    with pytest.raises(ConfigError, match="unknown key 'lrr'"):
        gsmr.apply_override(cfg, "optim.lrr=1")
    with pytest.raises(ConfigError, match="key=value"):
        gsmr.apply_override(cfg, "optim.lr")
    with pytest.raises(ConfigError, match="neither one of"):
        gsmr.load_config("nope")
    # a model key the config does not list is checked against GSMRConfig's default
    with pytest.raises(ConfigError, match="model.detection_score_threshold must be a number"):
        gsmr.apply_override(cfg, "model.detection_score_threshold=abc")
    own = tmp_path / "mine.py"
    own.write_text("from train.configs import gsmr_tiny\n"
                   "def get_config():\n    c = gsmr_tiny.get_config(); c['train']['steps'] = 3; return c\n")
    assert gsmr.load_config(str(own))["train"]["steps"] == 3


def test_no_flags_on_a_cpu_is_the_tiny_demonstration():
    import jax
    if jax.default_backend() != "cpu":
        pytest.skip("this machine has an accelerator")
    from train.configs.gsmr_tiny import DEMO
    cfg, name, demo = gsmr.build_config(gsmr.parse_args([]))
    assert demo and name == "tiny" and cfg["train"]["steps"] == DEMO["train.steps"]


def test_no_flags_on_a_gpu_is_the_recipe_the_ab_chose(monkeypatch):
    # issue 15: `python -m train.gsmr` with no flags on a GPU runs the A/B's winner: the
    # quick model with AdamW (lr 2e-4, wd 0.05) on a 5,500-step schedule, image-wise
    import jax
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    cfg, name, demo = gsmr.build_config(gsmr.parse_args([]))
    quick = gsmr.load_config("quick")
    assert not demo and name == "r18_adamw"
    # the quick model, plus the four switches that compute the same function (issue 14;
    # quick and paper keep the reference path as the benchmark's base)
    switches = dict(norm_impl="fused", roi_align_impl="gather_f32", nms_impl="packed", proposal_topk="per_level")
    assert cfg["model"] == {**quick["model"], **switches} and cfg["data"] == quick["data"]
    model = gsmr.model_config(cfg)
    assert (model.norm_impl, model.roi_align_impl, model.nms_impl, model.proposal_topk) == tuple(switches.values())
    reference = gsmr.model_config(quick)
    assert (reference.norm_impl, reference.nms_impl) == ("flax", "fixed_point")
    assert (cfg["optim"]["name"], cfg["optim"]["lr"], cfg["optim"]["weight_decay"]) == ("adamw", 2e-4, 0.05)
    assert cfg["train"]["steps"] == 9000 and cfg["train"]["batch_size"] == 32
    assert cfg["dataset"]["split"] == "image"


def _write_dataset(root: Path, held_out: list[int]) -> None:
    write_toy_ocid(root, scenes=6, k=3, validation_from=4, held_out=held_out)


def test_training_data_image_and_object_wise(tmp_path):
    _write_dataset(tmp_path, held_out=[2])
    reader, cats = gsmr.training_reader(tmp_path, "image", None)
    assert reader.split_file.name == "training_0.txt" and len(reader) == 4 and cats == (1, 2, 3)
    reader, cats = gsmr.training_reader(tmp_path, "object", None)
    assert cats == (1, 3)                                          # held-out category never trained
    assert all(2 not in reader[i].category_ids for i in range(len(reader)))
    (tmp_path / "data_split" / "objectwise_training_0.txt").write_text("seq0,img0.png\n")
    assert gsmr.resolve_train_split(tmp_path, None, "object") == "objectwise_training_0"
    assert gsmr.resolve_train_split(tmp_path, None, "image") == "training_0"
    with pytest.raises(DatasetError, match="nowhere: no such folder"):
        gsmr.resolve_train_split(tmp_path / "nowhere", None)
    (tmp_path / "data_split" / "training_0.txt").unlink()
    (tmp_path / "data_split" / "training_1.txt").write_text("")
    (tmp_path / "data_split" / "training_2.txt").write_text("")
    with pytest.raises(DatasetError, match="no single training split file .several: training_1, training_2"):
        gsmr.resolve_train_split(tmp_path, None, "image")


# --------------------------------------------------------------------------- acceptance
@pytest.mark.slow
def test_tiny_config_overfits_one_synthetic_scene(tmp_path, capsys):
    """One rendered 160x128 scene (5 objects, 4 categories, one of them twice); 450 steps
    of the tiny config on it, read through the decoded-sample cache; then the GSMR protocol
    (eval.gsmr) on the same image.

    450, not the earlier 900 and 600, to keep the suite within its time (it was 939 s on
    2026-12-24 with 600): on the 2-core AVX2 machine (2026-12-23) both 450 and 600 steps
    passed every assertion below with box AP 0.975, AP50 1.0, GA50 1.0 and all 5 instances
    found (loss ratio 0.08 and 0.11)."""
    pytest.importorskip("mujoco")
    from sim.make_dataset import DatasetConfig, generate
    root = tmp_path / "scene"
    try:
        generate(root, DatasetConfig(scenes=1, seed=7, width=160, height=128, views=("top",), max_objects=5),
                 workers=1, progress=False)
    except Exception as e:  # noqa: BLE001 -- no GL backend on this machine
        pytest.skip(f"cannot render a synthetic scene here: {type(e).__name__}: {e}")
    lines = sorted({l for p in (root / "data_split").glob("*.txt") for l in p.read_text().split()})
    assert len(lines) == 1
    (root / "data_split" / "one.txt").write_text(lines[0] + "\n")
    wd = tmp_path / "run"
    rc = gsmr.main(["--config", "tiny", "--data", str(root), "--workdir", str(wd), "--steps", "450",
                    "--batch-size", "1", "--no-progress", "--set", "dataset.train_split=one",
                    "--set", "data.augment={}", "--set", "data.target_flip_prob=0.0",
                    "--set", "data.target_rotate_prob=0.0", "--set", "train.log_every=100",
                    "--set", "train.checkpoint_every=450", "--set", "train.decode_cache=True"])
    assert rc == 0
    # trained from the decoded-sample cache (as the GPU configs do), which is gone afterwards
    assert "decoded 1 samples once into" in capsys.readouterr().out
    assert not list(wd.glob("decoded-p*"))
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 450 and rows[-1]["loss"] < 0.25 * rows[0]["loss"]

    import eval.gsmr as eg
    from jaxtog.data.ocid import OCIDGrasp
    from jaxtog.predict import GSMRPredictor
    pred = GSMRPredictor.from_workdir(wd, score_threshold=0.5)
    summary, _ = eg.evaluate(pred, OCIDGrasp(root, "one", load_depth=False), "image",
                             batch_size=4, workers=1, progress=False)
    box = summary["bbox"]
    print({k: box[k] for k in ("AP", "AP50", "GA50", "num_tp50")}, summary["num_queries"])
    assert summary["num_queries"] == 4 and not summary["skipped"]
    assert box["num_tp50"] == 5                                    # every instance found
    assert box["GA50"] == 1.0                                      # every TP's grasp succeeds
    assert box["AP"] >= 0.9
