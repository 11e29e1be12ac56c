"""eval.ostog_ceiling: the ground-truth ceiling of Table VI's "grasp in the task region",
hand-computed on a drawn scene, and the command on a rendered one."""
import json

import numpy as np
import pytest

from eval.ostog_ceiling import angle_majority, image_rows, main, tally
from eval.ostog_tables import SceneTruth
from jaxtog.affordances import affordance_id
from jaxtog.database import load_database
from reader_fixtures import write_database, write_png


def _scene():
    """A 20x20 image: a hammer (id 1) whose left third is its grasp part, and a box (id 2)."""
    hammer = np.zeros((20, 20), bool)
    hammer[2:8, 2:14] = True
    grasp = np.zeros((20, 20), bool)
    grasp[2:8, 2:6] = True
    box = np.zeros((20, 20), bool)
    box[10:18, 2:18] = True
    bits = np.where(grasp, 1 << (affordance_id("grasp") - 1), 0).astype(np.int64)
    return SceneTruth(np.zeros((20, 20, 3), np.uint8), np.array([1, 2]), ["hammer", "box"],
                      np.stack([hammer, box]), bits)


def _db(tmp_path, box_all_grasp=False):
    def mutate(data, root):
        from reader_fixtures import database_masks
        obj, _, _ = database_masks()
        write_png(root / "masks" / "box_grasp.png", obj)
        data["objects"][1]["affordances"] = [{"name": "grasp", "mask_path": "masks/box_grasp.png"}]
    return load_database(write_database(tmp_path, mutate if box_all_grasp else None))


def test_rows_follow_each_constraint(tmp_path):
    db = _db(tmp_path)
    truth = _scene()
    # hammer: one grasp on its grasp part, one on its head; box: one grasp off the image
    grasps = np.array([[3.5, 4.2, 6, 2, 0], [10.9, 5.0, 6, 2, 0], [30.0, 30.0, 6, 2, 0]])
    ids = np.array([1, 1, 2])
    rows = {(r["object"], r["task"]): r for r in image_rows(truth, grasps, ids, db, min_pixels=10)}
    # the box lacks a grasp part: "hammering" (grasp) does not apply to it
    assert set(rows) == {("hammer", "transport"), ("hammer", "hammering"), ("hammer", "handover"),
                         ("box", "transport"), ("box", "handover")}
    assert rows[("hammer", "hammering")]["reachable"] and rows[("hammer", "handover")]["reachable"]
    assert rows[("hammer", "transport")]["reachable"]
    assert rows[("box", "transport")]["grasps"] and not rows[("box", "transport")]["reachable"]
    assert all(r["answerable"] and r["region"] for r in rows.values())
    # without the head grasp, "NOT grasp" has no labelled grasp in its region
    rows2 = {(r["object"], r["task"]): r for r in image_rows(truth, grasps[[0, 2]], ids[[0, 2]], db, min_pixels=10)}
    assert not rows2[("hammer", "handover")]["reachable"] and rows2[("hammer", "hammering")]["reachable"]
    t = tally(list(rows.values()), "object")
    assert t["hammer"] == {"presentations": 3, "region": 3, "grasps": 3, "reachable": 3}
    assert t["box"] == {"presentations": 2, "region": 2, "grasps": 2, "reachable": 0}
    # an instance under the visibility floor is not presented
    assert not [r for r in image_rows(truth, grasps, ids, db, min_pixels=100) if r["object"] == "hammer"]


def test_angle_majority_by_hand():
    import math
    sphere = [(50, 50, 30, 10, t) for t in (-1.4, -0.7, 0.0, 0.7)]          # 4 bins on one box
    assert angle_majority(np.array(sphere)) == 0.25
    assert angle_majority(np.array(sphere[:2] + [(50, 50, 30, 10, -0.7)])) == 2 / 3
    bar = [(x, 40, 26, 10, -math.pi / 2) for x in (30, 34, 38)]                # one bin, overlapping boxes
    assert angle_majority(np.array(bar)) == 1.0
    # a box far from the sphere keeps its own angle: the best box decides
    assert angle_majority(np.array(sphere + [(200, 50, 30, 10, 0.0)])) == 1.0
    assert angle_majority(np.zeros((0, 5))) == 0.0


def test_a_pair_with_an_empty_reference_region_is_marked_unanswerable(tmp_path):
    db = _db(tmp_path, box_all_grasp=True)
    rows = {(r["object"], r["task"]): r for r in image_rows(_scene(), np.zeros((0, 5)), np.zeros(0, int), db,
                                                              min_pixels=10)}
    assert not rows[("box", "handover")]["answerable"]
    assert rows[("box", "hammering")]["answerable"] and rows[("hammer", "handover")]["answerable"]


def test_command_on_a_rendered_scene(tmp_path, capsys):
    from test_ostog_models import rendered_scene
    root = rendered_scene(tmp_path / "data")
    out = tmp_path / "ceiling.json"
    assert main(["--data", str(root), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ground-truth ceiling" in text and "  all " in text
    r = json.loads(out.read_text())
    tot = r["total"]
    assert tot["presentations"] == sum(d["presentations"] for d in r["per_object"].values()) > 0
    assert tot["reachable"] <= tot["grasps"] <= tot["presentations"]
    # the bowl's reference is all "contain": "pouring" (NOT contain) is left out, once per bowl instance
    assert r["unanswerable"] == {"bowl / pouring": 2}
    asked = [x for x in r["rows"] if x["answerable"]]
    assert len(asked) == tot["presentations"]
    assert all(0 <= d["one_angle_over_half"] <= d["instances"] for d in r["angle_majority"].values())
    assert "one angle bin over half" in text


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["--data", str(tmp_path / "empty")]) == 2
    assert "reference/database.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--data", str(tmp_path), "--images", "0"])
