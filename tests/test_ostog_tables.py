"""Table V, the speed split and the Table VI grasp source, with an oracle pipeline on a
rendered synthetic scene (marker, two bowls, frying pan).

The oracle segments every instance but the frying pan's, embeds each segment as the
one-hot of its true category, transfers "the whole object" and puts one grasp per
instance on its grasp part (else its centre). So the expected counts are known: 3
presentations, 2 matched; intra-class scores equal the floor's; Table VI's in-region
verdicts follow the ground-truth part masks.
"""
import argparse
import json

import numpy as np
import pytest

from eval.ostog_tables import SceneTruth, crop_scores, format_table_v, speed, table_v
from eval.sim_source_ostog import OSTOGSource, touched_task_part
from jaxtog.data.segments import magnified_segment
from jaxtog.database import load_database, reference_image
from jaxtog.ostog import OSTOG
from sim import trial_data as td
from test_ostog_models import rendered_scene

SIZE = 64
DROPPED = "frying_pan"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return rendered_scene(tmp_path_factory.mktemp("ostog_tables") / "data")


def _centre(mask):
    ys, xs = np.nonzero(mask)
    k = np.argmin((ys - ys.mean()) ** 2 + (xs - xs.mean()) ** 2)
    return float(xs[k]) + 0.5, float(ys[k]) + 0.5


def oracle(root):
    db = load_database(root / "reference" / "database.json")
    names = list(db.objects)
    images = td.discover_images(root, None)
    truths = {img.key: SceneTruth.load(img) for img in images}
    crops = {}
    for t in truths.values():
        for k, c in enumerate(t.categories):
            crops[magnified_segment(t.image, t.masks[k], SIZE)[0].tobytes()] = names.index(c)
    refs = {magnified_segment(reference_image(db, o), db.objects[o].mask, SIZE)[0].tobytes(): i
            for i, o in enumerate(names)}
    eye = np.eye(len(names), dtype=np.float32)

    def embed(x):
        return np.stack([eye[crops[c.tobytes()]] if c.tobytes() in crops else np.zeros(len(names), np.float32)
                         for c in x])

    def embed_reference(x):                  # every turn of one reference: its one-hot (ties -> 0 deg)
        return np.tile(eye[refs[x[0].tobytes()]], (len(x), 1))

    def segment(image):
        t = next(t for t in truths.values() if np.array_equal(t.image, image))
        keep = [k for k, c in enumerate(t.categories) if c != DROPPED]
        m = t.masks[keep]
        boxes = np.array([[*np.nonzero(x.any(0))[0][[0, -1]], *np.nonzero(x.any(1))[0][[0, -1]]] for x in m],
                         np.float32)[:, [0, 2, 1, 3]] + [0, 0, 1, 1]
        return {"boxes": boxes, "scores": np.full(len(m), 0.95, np.float32), "masks": m, "num_valid": len(m)}

    def grasps(image):
        t = next(t for t in truths.values() if np.array_equal(t.image, image))
        g = []
        for k in range(len(t.ids)):
            part = t.affordance(k, "grasp")
            g.append((*_centre(part if part.any() else t.masks[k]), 20.0, 8.0, 0.0))
        g.append((2.5, 2.5, 10.0, 5.0, 0.0))                      # on the table, the most confident
        s = [0.9] * len(t.ids) + [0.99]
        return {"grasps": np.array(g, np.float32), "scores": np.array(s, np.float32),
                "classes": np.ones(len(s), np.int32), "num_valid": len(s)}

    def everything(key, ref_image, ref_obj, ref_part, angle, tgt_image, tgt_mask):
        return np.ones(tgt_mask.shape, np.float32)           # cut to the segment: the whole object

    ostog = OSTOG(segment, embed, grasps, db, transfer=everything, embed_reference=embed_reference,
                  segment_size=SIZE)
    return ostog, images, truths


def test_table_v_counts_matches_and_scores_where_matched(data):
    ostog, images, truths = oracle(data)
    res = table_v(ostog, images, inter_refs=2, progress=False)
    s = res["summary"]
    cats = sorted({c for t in truths.values() for c in t.categories})
    assert cats == ["bowl", "frying_pan", "marker"]
    assert s["presentations"] == 3 and s["matched"] == 2 and s["detected"] == 2
    assert {r["object"]: r["matched"] for r in res["rows"]} == {"bowl": True, "frying_pan": False, "marker": True}
    # the transfer returns the whole object: intra (and inter) = the floor, pair for pair
    for a, v in s["floor"]["per_affordance"].items():
        assert s["intra"]["per_affordance"][a] == pytest.approx(v)
    assert set(s["intra"]["per_affordance"]) <= {"grasp", "write", "contain"}
    assert s["inter"]["pairs"] > 0
    # the one "grasp" pair is the marker's (bowls have no grasp part, the pan is unmatched):
    # its floor is the marker's mask against its grasp part, IoU by hand
    t = next(iter(truths.values()))
    k = t.categories.index("marker")
    gt = t.affordance(k, "grasp")
    floor = s["floor"]["per_affordance"]["grasp"]
    assert floor["pairs"] == 1
    assert floor["iou"] == pytest.approx(gt.sum() / t.masks[k].sum())
    assert floor["fw"] == pytest.approx(crop_scores(t.masks[k], gt, t.masks[k])[1])
    assert s["images_scored"] == 1 and not s["stopped_by_time"]
    # every turn of a reference embeds alike here, so the other matching rule agrees
    assert s["matching_rate_other_rule"] == s["matching_rate"] and not s["match_rotations"]
    assert "nearest of the reference's 8 turns (an option, not OS-TOG's): 66.7 %" in format_table_v(s)
    # a time limit already spent stops after the first image, and the table says so
    cut = table_v(ostog, images * 3, inter_refs=2, progress=False, max_seconds=0.0)["summary"]
    assert cut["images_scored"] == 1 and cut["stopped_by_time"] and cut["presentations"] == 3
    assert "1 images (stopped by its time limit), 3 presentations" in format_table_v(cut)


def test_oracle_gives_every_segment_and_the_true_match(data):
    """``--oracle``: ground-truth segments (the frying pan too) and the true match; with the
    whole-object transfer the intra-class scores are the floor's, and the table says so."""
    from eval.ostog_tables import TruthSegmenter, no_embedding, no_grasps
    ostog, images, truths = oracle(data)
    seg = TruthSegmenter()
    o = OSTOG(seg, no_embedding, no_grasps, ostog.database, transfer=ostog.transfer, segment_size=SIZE,
              segment_threshold=0.0)
    with pytest.raises(ValueError, match="show"):
        o.analyse(truths[images[0].key].image)        # no truth shown yet: refused, not guessed
    res = table_v(o, images, inter_refs=2, progress=False)
    s = res["summary"]
    assert s["oracle"] and s["presentations"] == 3 and s["matched"] == 3
    assert {r["status"] for r in res["rows"]} == {"oracle"}
    assert "frying_pan" in {r["object"] for r in res["rows"] if r["matched"]}
    for a, v in s["floor"]["per_affordance"].items():
        assert s["intra"]["per_affordance"][a] == pytest.approx(v)
    assert "fry" in s["intra"]["per_affordance"]               # the pan's part is now scored
    assert "ORACLE" in format_table_v(s)
    assert o.choose_rotation(o.analyse(truths[images[0].key].image), 0, "bowl")[0] == 0   # ties: 0 degrees


def test_oracle_cli_needs_no_detectors_and_refuses_speed(data, tmp_path, capsys):
    from eval.ostog_tables import main
    with pytest.raises(SystemExit):
        main(["--data", str(data), "--split", "all"])                       # no models, no --oracle
    assert "--segmenter" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--data", str(data), "--split", "all", "--oracle", "--speed"])
    assert "cannot run with --oracle" in capsys.readouterr().err


def test_speed_split_reports_every_stage(data):
    ostog, images, _ = oracle(data)
    sp = speed(ostog, images, warmup=1, repeats=3, size=(240, 320))
    assert sp["object"] in ("bowl", "marker")
    assert {"segment", "magnify", "embed", "grasps", "match", "transfer", "select", "total"} <= set(sp["median_ms"])
    assert sp["median_ms"]["total"] >= sp["median_ms"]["transfer"] >= 0


def test_table_vi_source_requests_and_report(data):
    ostog, images, truths = oracle(data)
    src = OSTOGSource(argparse.Namespace(workdir=None), ostog=ostog)
    reqs = src.requests(images, 0, np.random.default_rng(0))
    db = ostog.database
    t = next(iter(truths.values()))
    pres = src.presentations
    # every (object in the image, task that applies): marker 13 tasks, bowl 13, frying pan 13
    # (-writing etc.), less the bowl's "pouring" (below)
    want = sum(1 for c in ("marker", "bowl", "frying_pan") for task in db.tasks
               if db.tasks[task].constraint.kind != "part" or db.tasks[task].constraint.affordance in db.objects[c].parts)
    want -= 1
    assert len(pres) == want and src.unanswerable == 1
    assert all(not p["matched"] and not p["detected"] for p in pres if p["object"] == DROPPED)
    verdicts = {(p["object"], p["task"]): p["in_region"] for p in pres}
    # the chosen grasp sits on the marker's grasp part: in the region of "grasp" tasks and of
    # the whole object, outside that of "NOT grasp"
    assert verdicts[("marker", "hammering")] and verdicts[("marker", "transport")]
    assert not verdicts[("marker", "handover")]
    # the bowl's reference is all "contain" (seen from above): "pouring" (NOT contain) has an
    # empty region, so no grasp can answer it and Table VI leaves it out (counted); the
    # pipeline itself says so; the bowl's other tasks take its one grasp, in their region
    ref = db.objects["bowl"]
    assert not (ref.mask & ~ref.parts["contain"]).any()
    assert not any(p["object"] == "bowl" and p["task"] == "pouring" for p in pres)
    pour = ostog.predict(t.image, "bowl", "pouring")
    assert pour.status == "no_grasp_in_region" and "task region is empty" in pour.message
    assert all(p["in_region"] for p in pres if p["object"] == "bowl")
    assert len(reqs) == sum(p["trial"] for p in pres) == sum(p["matched"] and p["has_grasp"] for p in pres)
    bowl_ids = {int(t.ids[k]) for k, c in enumerate(t.categories) if c == "bowl"}
    assert {r.target for r in reqs if r.info["task"] == "transport"} <= bowl_ids | {int(t.ids[t.categories.index("marker")])}
    rows = [{"info": r.info, "skipped": "", "success": i % 2 == 0, "unstable": False,
             "parts_grasp": [{"part": "handle", "affordances": ["grasp"]}, None]} for i, r in enumerate(reqs)]
    text, summary = src.report(rows)
    tot = summary["total"]
    assert tot["presentations"] == want and tot["with_grasp"] == len(reqs) == tot["trials"]
    assert tot["matched"] == len(reqs)
    assert tot["success"] == (len(reqs) + 1) // 2
    assert summary["unanswerable"] == 1 and "reference region empty: 1" in text
    # touched the grasp part: right for "grasp" and whole-object tasks, wrong for "NOT grasp"
    kinds = summary["per_constraint_kind"]
    assert kinds["part"]["task_part"] == kinds["part"]["trials"]
    assert kinds["whole"]["task_part"] == kinds["whole"]["trials"]
    not_grasp = sum(1 for r in reqs if db.tasks[r.info["task"]].constraint.affordance == "grasp"
                    and db.tasks[r.info["task"]].constraint.kind == "not_part")
    assert kinds["not_part"]["task_part"] == kinds["not_part"]["trials"] - not_grasp
    assert "Table VI" in text and "total" in text


def test_touched_task_part_rules():
    from jaxtog.database import Constraint
    row = {"skipped": "", "parts_grasp": [{"part": "blade", "affordances": ["cut"]}, None]}
    assert touched_task_part(row, Constraint("part", "cut"))
    assert not touched_task_part(row, Constraint("not_part", "cut"))
    assert touched_task_part(row, Constraint("not_part", "grasp"))
    assert touched_task_part(row, Constraint("whole"))
    assert not touched_task_part({"skipped": "", "parts_grasp": [None, None]}, Constraint("whole"))
    assert touched_task_part({"skipped": "too far"}, Constraint("whole")) is None


@pytest.mark.slow
def test_sim_trials_runs_the_ostog_source_in_cpu_mujoco(data, tmp_path, monkeypatch):
    """``python -m eval.sim_trials --grasps ostog`` with the oracle pipeline: trials run in
    CPU MuJoCo and the report counts them."""
    import json
    from eval import sim_sources, sim_trials
    ostog, _, _ = oracle(data)
    monkeypatch.setitem(sim_sources.GRASP_SOURCES, "ostog", lambda args: OSTOGSource(args, ostog=ostog))
    rc = sim_trials.main(["--grasps", "ostog", "--data", str(data), "--split", "all", "--trials", "10",
                          "--backend", "cpu", "--cpu-procs", "1", "--pictures", "0", "--out", str(tmp_path)])
    assert rc in (0, None)
    res = json.loads((tmp_path / "sim_trials_ostog.json").read_text())
    tot, pres = res["summary"]["total"], res["summary"]["presentations"]
    assert res["grasps"] == "ostog" and tot["presentations"] == 10 == len(pres)
    ran = [r for r in res["trials"] if not r["skipped"]]
    assert tot["trials"] == len(ran) == sum(p["matched"] and p["has_grasp"] for p in pres) > 0
    assert tot["success"] == sum(r["success"] and not r["unstable"] for r in ran)
    assert all("parts_grasp" in r for r in ran)
    assert [p["success"] for p in pres if p["trial"]] == [r["success"] and not r["unstable"] for r in ran]


def test_table_v_with_nothing_scored_prints_dashes_and_writes_strict_json(tmp_path):
    from eval.ostog_tables import format_table_v, summarise
    from jaxtog.data.io import read_json
    s = summarise([], {"intra": {}, "inter": {}, "floor": {}})
    assert s["detection_rate"] is None and s["intra"]["mean_iou"] is None
    text = format_table_v(s)
    assert "nan" not in text and "object detected 0 (-)" in text
    path = tmp_path / "t.json"
    path.write_text(json.dumps(s))
    assert read_json(path)["inter"]["mean_fw"] is None


def test_run_settings_read_the_pipeline_switches_and_refuse_non_booleans(tmp_path):
    from eval.sim_source_ostog import run_settings
    from jaxtog.data.io import DatasetError
    for m in ("segmenter", "matcher", "grasp_detector"):
        (tmp_path / m).mkdir()
        (tmp_path / m / "config.json").write_text("{}")
    base = {"segmenter": "segmenter", "matcher": "matcher", "grasp_detector": "grasp_detector"}
    (tmp_path / "ostog.json").write_text(json.dumps({**base, "flip_search": True, "match_rotations": False}))
    s = run_settings(tmp_path)
    assert s["flip_search"] is True and s["match_rotations"] is False
    (tmp_path / "ostog.json").write_text(json.dumps({**base, "flip_search": "yes"}))
    with pytest.raises(DatasetError, match="flip_search must be true or false, got 'yes'"):
        run_settings(tmp_path)
    (tmp_path / "ostog.json").write_text(json.dumps({**base, "grasp_candidate_score": "grasp"}))
    assert run_settings(tmp_path)["grasp_candidate_score"] == "grasp"
    (tmp_path / "ostog.json").write_text(json.dumps({**base, "grasp_candidate_score": "best"}))
    with pytest.raises(DatasetError, match="grasp_candidate_score must be \"class\" or \"grasp\", got 'best'"):
        run_settings(tmp_path)
