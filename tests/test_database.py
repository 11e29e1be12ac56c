"""Object/task database: masks for "", "a", "NOT a", and every validation error."""
import json
import re

import numpy as np
import pytest

from jaxtog.database import (DatabaseError, database_to_dict, load_database, parse_constraint,
                             reference_image, reference_mask, task_answerable, task_applies)

from reader_fixtures import DB_H as H, DB_W as W, database_masks as _masks
from reader_fixtures import write_database as _build, write_png as _write_png


@pytest.fixture
def db(tmp_path):
    return load_database(_build(tmp_path))


def test_whole_object_constraint(db):
    obj, _, _ = _masks()
    m = reference_mask(db, "hammer", "transport")
    assert m.dtype == bool and m.shape == (H, W)
    np.testing.assert_array_equal(m, obj)


def test_part_constraint(db):
    _, handle, _ = _masks()
    np.testing.assert_array_equal(reference_mask(db, "hammer", "hammering"), handle)


def test_not_part_constraint_with_and_without_the_part(db):
    obj, handle, _ = _masks()
    m = reference_mask(db, "hammer", "handover")
    np.testing.assert_array_equal(m, obj & ~handle)
    assert m.sum() == obj.sum() - handle.sum()
    # the box has no grasp part: "NOT grasp" is the whole box
    np.testing.assert_array_equal(reference_mask(db, "box", "handover"), obj)


def test_part_constraint_on_object_without_part_is_an_error(db):
    assert not task_applies(db, "box", "hammering")
    assert task_applies(db, "box", "handover") and task_applies(db, "hammer", "hammering")
    with pytest.raises(ValueError, match=r"'hammering'.*'grasp'.*'box'"):
        reference_mask(db, "box", "hammering")


def test_a_not_a_task_on_an_object_that_is_all_a_applies_but_cannot_be_answered(tmp_path):
    obj, _, _ = _masks()

    def whole_box_is_grasp(data, root):
        _write_png(root / "masks" / "box_grasp.png", obj)
        data["objects"][1]["affordances"] = [{"name": "grasp", "mask_path": "masks/box_grasp.png"}]

    db = load_database(_build(tmp_path, whole_box_is_grasp))
    assert task_applies(db, "box", "handover") and not reference_mask(db, "box", "handover").any()
    assert not task_answerable(db, "box", "handover")
    assert task_answerable(db, "box", "hammering") and task_answerable(db, "box", "transport")
    assert task_answerable(db, "hammer", "handover")
    with pytest.raises(KeyError, match="no task 'juggling'"):
        task_answerable(db, "hammer", "juggling")


def test_unknown_names_in_queries(db):
    with pytest.raises(KeyError, match="no object 'saw'"):
        reference_mask(db, "saw", "transport")
    with pytest.raises(KeyError, match="no task 'juggling'"):
        reference_mask(db, "hammer", "juggling")


def test_paths_are_relative_to_the_json_folder(tmp_path, monkeypatch):
    path = _build(tmp_path)
    monkeypatch.chdir(tmp_path)          # cwd is not the JSON folder
    db = load_database(path)
    assert db.objects["hammer"].mask_path == path.parent / "masks" / "hammer_mask.png"
    assert db.objects["hammer"].affordances == ("grasp", "pound")
    img = reference_image(db, "hammer")
    assert img.shape == (H, W, 3) and not img[~db.objects["hammer"].mask].any()


def test_adding_an_entry_is_all_it_takes(tmp_path):
    def add(data, root):
        data["objects"].append(dict(data["objects"][1], name="crate"))
        data["tasks"].append({"name": "pounding", "constraints": "pound"})
    db = load_database(_build(tmp_path, add))
    _, _, head = _masks()
    np.testing.assert_array_equal(reference_mask(db, "hammer", "pounding"), head)
    assert db.object_names == ["hammer", "box", "crate"]


def test_round_trip_to_dict(tmp_path):
    path = _build(tmp_path)
    db = load_database(path)
    assert database_to_dict(db) == json.loads(path.read_text())


def test_parse_constraint():
    assert parse_constraint("").kind == "whole"
    assert parse_constraint("  ").kind == "whole"
    c = parse_constraint("NOT scoop")
    assert (c.kind, c.affordance, str(c)) == ("not_part", "scoop", "NOT scoop")
    for bad in ("NOT", "grasp pound", "NOT grasp pound", "jump", "NOT jump"):
        with pytest.raises(DatabaseError):
            parse_constraint(bad)


# Each broken database -> (regex the message must match). Every message names the JSON
# file, the entry (with its name once known) and the field.
def _set(path, value):
    def mutate(data, root):
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value(root) if callable(value) else value
    return mutate


def _small_mask(root):
    _write_png(root / "masks" / "small.png", np.ones((H // 2, W), bool))
    return "masks/small.png"


def _junk_image(root):
    (root / "junk.png").write_bytes(b"this is not a png")
    return "junk.png"


def _duplicate_object(data, root):
    data["objects"][1]["name"] = "hammer"


def _duplicate_task(data, root):
    data["tasks"][2]["name"] = "transport"


BROKEN = {
    "missing image": (_set(["objects", 0, "img_path"], "nope.png"),
                      r"objects\[0\] 'hammer'\.img_path: file not found: .*nope\.png"),
    "missing object mask": (_set(["objects", 1, "mask_path"], "masks/gone.png"),
                            r"objects\[1\] 'box'\.mask_path: file not found"),
    "missing part mask": (_set(["objects", 0, "affordances", 1, "mask_path"], "x.png"),
                          r"objects\[0\] 'hammer'\.affordances\[1\] 'pound'\.mask_path: file not found"),
    "unreadable image": (_set(["objects", 0, "img_path"], _junk_image),
                         r"objects\[0\] 'hammer'\.img_path: unreadable image: .*junk\.png"),
    "unreadable mask": (_set(["objects", 1, "mask_path"], _junk_image),
                        r"objects\[1\] 'box'\.mask_path: unreadable image"),
    "object mask wrong size": (_set(["objects", 1, "mask_path"], _small_mask),
                               r"objects\[1\] 'box'\.mask_path: mask .*small\.png is 12x32 \(HxW\), the image is 24x32"),
    "part mask wrong size": (_set(["objects", 0, "affordances", 0, "mask_path"], _small_mask),
                             r"affordances\[0\] 'grasp'\.mask_path: mask .* is 12x32"),
    "unknown affordance in task": (_set(["tasks", 1, "constraints"], "pinch"),
                                   r"tasks\[1\] 'hammering'\.constraints: unknown affordance 'pinch'"),
    "unknown affordance after NOT": (_set(["tasks", 2, "constraints"], "NOT pinch"),
                                     r"tasks\[2\] 'handover'\.constraints: unknown affordance 'pinch'"),
    "malformed constraint": (_set(["tasks", 2, "constraints"], "NOT grasp now"),
                             r"tasks\[2\] 'handover'\.constraints: 'NOT grasp now' is not"),
    "unknown affordance on object": (_set(["objects", 0, "affordances", 0, "name"], "bash"),
                                     r"objects\[0\] 'hammer'\.affordances\[0\] 'bash'\.name: unknown affordance"),
    "duplicate object": (_duplicate_object, r"objects\[1\]\.name: duplicate name 'hammer' \(first at objects\[0\]\)"),
    "duplicate task": (_duplicate_task, r"tasks\[2\]\.name: duplicate name 'transport' \(first at tasks\[0\]\)"),
    "duplicate affordance": (_set(["objects", 0, "affordances", 1, "name"], "grasp"),
                             r"affordances\[1\] 'grasp'\.name: duplicate affordance 'grasp'"),
    "missing field": (lambda d, r: d["objects"][0].pop("mask_path"),
                      r"objects\[0\] 'hammer': missing field 'mask_path'"),
    "missing name": (lambda d, r: d["tasks"][0].pop("name"), r"tasks\[0\]: missing field 'name'"),
    "wrong type": (_set(["tasks", 0, "constraints"], None),
                   r"tasks\[0\] 'transport'\.constraints: must be str, got NoneType"),
    "missing tasks": (lambda d, r: d.pop("tasks"), r"missing top-level field 'tasks'"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_every_error_names_file_entry_and_field(tmp_path, case):
    mutate, pattern = BROKEN[case]
    path = _build(tmp_path, mutate)
    with pytest.raises(DatabaseError) as err:
        load_database(path)
    msg = str(err.value)
    assert msg.startswith(str(path)), msg
    assert re.search(pattern, msg), msg


def test_missing_and_invalid_json_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing database JSON"):
        load_database(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"objects": [],\n "tasks": [,]}')
    with pytest.raises(DatabaseError, match=r"bad\.json: database JSON is not valid JSON "
                                            r"\(Expecting value at line 2 column 12\)"):
        load_database(bad)


def test_deep_nesting_huge_ints_and_empty_parts_are_database_errors(tmp_path):
    path = _build(tmp_path)
    path.write_text('{"objects": ' + "[" * 100_000 + "]" * 100_000 + ', "tasks": []}')
    with pytest.raises(DatabaseError, match=r"database\.json: database JSON is nested too deeply"):   # was a RecursionError
        load_database(path)
    path.write_text('{"objects": [], "tasks": [], "n": ' + "9" * 5000 + "}")
    with pytest.raises(DatabaseError, match=r"database\.json: database JSON is not valid JSON \(an integer of 5000 digits"):
        load_database(path)
    for number in ("NaN", "-Infinity", "1e999"):         # json.loads would give a non-finite float
        path.write_text('{"objects": [], "tasks": [], "n": ' + number + "}")
        with pytest.raises(DatabaseError, match=r"database\.json: database JSON is not valid JSON"):
            load_database(path)
    path.write_bytes(b'{"objects": [], "tasks": [{"name": "caf\xe9", "constraints": ""}]}')
    with pytest.raises(DatabaseError, match=r"database\.json: database JSON is not UTF-8"):
        load_database(path)
    path = _build(tmp_path / "b", _set(["objects", 0, "img_path"], "x" * 300 + ".png"))
    with pytest.raises(DatabaseError, match=r"objects\[0\] 'hammer'\.img_path: file not found"):
        load_database(path)
    path = _build(tmp_path / "c", lambda d, root: _write_png(root / "masks" / "hammer_grasp.png",
                                                             np.zeros((H, W), bool)))
    with pytest.raises(DatabaseError, match=r"affordances\[0\] 'grasp'\.mask_path: part mask .* has no pixel inside"):
        load_database(path)
