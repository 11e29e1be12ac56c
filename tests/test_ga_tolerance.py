"""eval.ga_tolerance on a hand-made OCID-grasp folder: the rates follow from the geometry."""
import numpy as np
import pytest

from eval import ga_tolerance as gt
from jaxtog.data.ocid import write_ocid_image


def _folder(tmp_path, grasps=True):
    inst = np.zeros((240, 320), np.int32)
    inst[20:40, 20:40] = 1            # 400 px: small
    inst[60:200, 100:260] = 2         # 22,400 px: large
    g = {1: np.array([[30.0, 30.0, 16.0, 8.0, 0.0]]), 2: np.array([[180.0, 130.0, 40.0, 20.0, 0.5]])}
    write_ocid_image(tmp_path, "seq", "a.png", np.zeros((240, 320, 3), np.uint8), inst, [1, 2],
                     grasps=g if grasps else {}, split="all")
    return tmp_path


def test_pass_rates_follow_the_rectangle_check(tmp_path):
    grasps = gt.instance_grasps(_folder(tmp_path), split="all")
    assert [len(grasps[b]) for b in gt.BUCKETS] == [1, 0, 1]
    rng = np.random.default_rng(0)
    assert gt.pass_rates(grasps, rng) == {"small": 1.0, "medium": None, "large": 1.0}
    # one ground-truth grasp each: turned 40 deg it fails the < 30 deg rule, 20 deg passes
    assert gt.pass_rates(grasps, rng, turn_deg=40.0) == {"small": 0.0, "medium": None, "large": 0.0}
    assert gt.pass_rates(grasps, rng, turn_deg=20.0)["large"] == 1.0
    # a 16x8 grasp shifted 16 px no longer overlaps itself; the 40x20 one shifted 2 px still does
    assert gt.pass_rates(grasps, rng, shift_px=16.0)["small"] == 0.0
    assert gt.pass_rates(grasps, rng, shift_px=2.0)["large"] == 1.0
    # half the opening: IoU 0.5 > 0.25, a pass
    assert gt.pass_rates(grasps, rng, opening=0.5) == {"small": 1.0, "medium": None, "large": 1.0}


def test_command_prints_the_table_and_writes_json(tmp_path, capsys):
    import json
    out = tmp_path / "t.json"
    res = gt.main(["--data", str(_folder(tmp_path / "d")), "--split", "all", "--shifts", "0,16",
                   "--angles", "40", "--openings", "", "--json", str(out)])
    text = capsys.readouterr().out
    assert "small (1)" in text and "centre +16 px" in text and "angle +-40 deg" in text
    assert res["pass"]["centre +16 px"]["small"] == 0.0 and res["pass"]["centre +0 px"]["large"] == 1.0
    assert json.loads(out.read_text())["instances"] == {"small": 1, "medium": 0, "large": 1}


def test_bad_input_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no instance with grasps"):
        gt.instance_grasps(_folder(tmp_path / "d", grasps=False), split="all")
    with pytest.raises((FileNotFoundError, NotADirectoryError, SystemExit, ValueError), match="nowhere"):
        gt.instance_grasps(tmp_path / "nowhere")
    with pytest.raises(SystemExit):
        gt.main(["--data", str(tmp_path), "--shifts", "a,b"])
