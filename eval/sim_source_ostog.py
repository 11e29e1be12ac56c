"""``python -m eval.sim_trials --grasps ostog --workdir RUN``: OS-TOG's Table VI, simulated.

Every (test image, database object whose category is in the image with at least 100
visible pixels, task that some grasp could answer on the object:
:func:`jaxtog.database.task_answerable`) is one *presentation* (``--trials N`` samples N of
them). Since 2026-12-25 a task whose reference region is empty (a "NOT a" task on an object
that is all ``a``, e.g. ``handover`` = "NOT grasp" of the synthetic banana) is left out and
counted; before, it was presented and could only fail "in region". The pipeline
(:class:`jaxtog.ostog.OSTOG`; the networks run once per image) answers it, and:

* **detected**: a kept segment covers an instance of the object's category (mask IoU >= 0.5);
* **matched**: the chosen segment does; its instance is the trial's target;
* **grasp in the task region**: the chosen grasp's centre pixel lies in the instance's
  ground-truth task region (the rendered part masks under the task's constraint:
  :meth:`eval.ostog_tables.SceneTruth.region`);
* **grasp success**: the grasp, executed in MJX with the target alone on the table,
  lifts and holds it (trials run for every matched presentation with a grasp);
* **task part touched**: the parts the pads touched at closing (the trial's
  ``parts_grasp``) carry the task's affordance (``"a"``), do not (``"NOT a"``), or exist
  (``""``).

``RUN`` (``--workdir``) holds the three sub-model workdirs as ``RUN/segmenter``,
``RUN/matcher``, ``RUN/grasp_detector``, or names them in ``RUN/ostog.json``
(``{"segmenter": ..., "matcher": ..., "grasp_detector": ..., "extractor": "classical",
"affcorrs_preset": ..., "segment_threshold": 0.9, "grasp_threshold": 0.5,
"max_match_distance": null, "match_rotations": false, "flip_search": false,
"grasp_candidate_score": "class"}``, paths relative to RUN); ``--score-threshold`` overrides
the segment threshold. The database is the dataset's ``reference/database.json``.

Importing this module registers the source in :data:`eval.sim_sources.GRASP_SOURCES`
(:mod:`eval.sim_trials` imports it).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from eval.sim_sources import GraspSource, rate, register_source
from jaxtog.data.io import DatasetError, MissingFileError
from jaxtog.geometry import grasp_centres_in
from jaxtog.models.grasp_rcnn import CANDIDATE_SCORES
from sim import json_values as jv
from sim import trial_data as td

MODELS = ("segmenter", "matcher", "grasp_detector")


def run_settings(run: str | Path) -> dict:
    """The sub-model workdirs and pipeline settings of an OS-TOG run folder (module doc);
    a broken ``ostog.json`` or a missing workdir is a DatasetError naming the file."""
    run = Path(run)
    spec = run / "ostog.json"
    settings = jv.read_json(spec, "OS-TOG run settings") if spec.is_file() else {}
    if not isinstance(settings, dict):
        raise DatasetError(f"{spec}: expected a JSON object")
    try:
        for key in ("extractor", "affcorrs_preset"):
            if key in settings:
                jv.text(settings[key], "", key=key)
        if settings.get("grasp_candidate_score") not in (None, *CANDIDATE_SCORES):
            raise DatasetError(f"{spec}: grasp_candidate_score must be \"class\" or \"grasp\", "
                               f"got {settings['grasp_candidate_score']!r}")
        for key in ("segment_threshold", "grasp_threshold"):
            if settings.get(key) is not None:
                jv.number(settings[key], "", 0.0, 1.0, key=key)
        if settings.get("max_match_distance") is not None:
            jv.number(settings["max_match_distance"], "", 0.0, 1e6, key="max_match_distance")
        for key in ("match_rotations", "flip_search"):
            if key in settings and not isinstance(settings[key], bool):
                raise DatasetError(f"{spec}: {key} must be true or false, got {settings[key]!r}")
        if "max_segments" in settings:
            jv.integer(settings["max_segments"], "", 1, 1000, key="max_segments")
        for k, item in enumerate(jv.field(settings, "affcorrs_set", "settings", list)
                                 if "affcorrs_set" in settings else []):
            jv.text(item, f"affcorrs_set[{k}]")
        for m in MODELS:
            jv.text(settings.get(m, m), "", key=m)
    except jv.BadValue as e:
        raise DatasetError(f"{spec}: {e}") from None
    for m in MODELS:
        p = Path(settings.get(m, m))
        settings[m] = str(p if p.is_absolute() else run / p)
        if not (Path(settings[m]) / "config.json").is_file():
            raise MissingFileError(f"--grasps ostog: no {m} workdir at {settings[m]} (expected RUN/{m}/config.json "
                                   f"or a path in {spec})")
    return settings


def touched_task_part(row: dict, constraint) -> bool | None:
    """Whether the pads' touched parts fit the constraint; None when the trial did not run."""
    if row.get("skipped") or "parts_grasp" not in row:
        return None
    touched = [p for p in row["parts_grasp"] if p]
    if not touched:
        return False
    affs = {a for p in touched for a in p["affordances"]}
    if constraint.kind == "whole":
        return True
    return (constraint.affordance in affs) == (constraint.kind == "part")


@register_source("ostog")
class OSTOGSource(GraspSource):
    """A grasp source of :mod:`eval.sim_trials`: ``requests`` and ``report`` (module doc)."""

    name = "ostog"
    iou_threshold = 0.5

    def __init__(self, args: argparse.Namespace, ostog=None):
        self.ostog = ostog
        self.args = args
        self.presentations: list[dict] = []
        self.hidden = 0
        self.unanswerable = 0

    def _pipeline(self, root: Path):
        if self.ostog is None:
            if not self.args.workdir:
                raise SystemExit("--grasps ostog needs --workdir RUN (RUN/segmenter, RUN/matcher, "
                                 "RUN/grasp_detector or RUN/ostog.json)")
            from eval.ostog import build_ostog
            from jaxtog.database import load_database
            s = run_settings(self.args.workdir)
            ns = argparse.Namespace(
                segmenter=s["segmenter"], matcher=s["matcher"], grasp_detector=s["grasp_detector"],
                extractor=s.get("extractor", "classical"), affcorrs_preset=s.get("affcorrs_preset", "synthetic_tuned"),
                affcorrs_set=list(s.get("affcorrs_set", [])), max_segments=int(s.get("max_segments", 16)),
                segment_threshold=(self.args.score_threshold if getattr(self.args, "score_threshold", None) is not None
                                   else s.get("segment_threshold")),
                grasp_threshold=s.get("grasp_threshold"), max_match_distance=s.get("max_match_distance"),
                match_rotations=s.get("match_rotations", False), flip_search=s.get("flip_search", False),
                grasp_candidate_score=s.get("grasp_candidate_score"))
            self.ostog = build_ostog(ns, load_database(root / "reference" / "database.json"))
        return self.ostog

    def requests(self, images: Sequence[td.ImageRecord], n: int, rng: np.random.Generator
                 ) -> list[td.TrialRequest]:
        from eval.ostog_tables import MIN_VISIBLE, SceneTruth, visible_categories
        from jaxtog.database import task_answerable, task_applies
        if not images:
            return []
        ostog = self._pipeline(images[0].seq.parent.parent)
        db = ostog.database
        todo = []
        self.hidden = 0
        # (object, task) pairs whose reference region is empty: no grasp can answer them
        # (jaxtog.database.task_answerable), so they are not presented; counted per image
        applies = [(c, t) for c in db.objects for t in db.tasks if task_applies(db, c, t)]
        empty = {(c, t) for c, t in applies if not task_answerable(db, c, t)}
        self.unanswerable = 0
        for img in images:
            cats, hidden = visible_categories(img, MIN_VISIBLE)
            self.hidden += sum(c in db.objects for c in hidden)
            self.unanswerable += sum(c in cats for c, _ in empty)
            todo += [(img, c, t) for c, t in applies if c in cats and (c, t) not in empty]
        if n and len(todo) > n:
            todo = [todo[i] for i in np.sort(rng.choice(len(todo), n, replace=False))]
        reqs: list[td.TrialRequest] = []
        key, truth, scene, matches = None, None, None, {}
        for img, c, t in todo:
            if img.key != key:
                key, truth = img.key, SceneTruth.load(img)
                scene, matches = ostog.analyse(truth.image), {}
            res = ostog.reason(scene, c, t)
            k, iou = truth.hit(scene.segments.masks[res.chosen_segment]) if res.chosen_segment >= 0 else (-1, 0.0)
            matched = res.chosen_segment >= 0 and iou >= self.iou_threshold and truth.categories[k] == c
            if c not in matches:
                matches[c] = any(truth.hit(m)[1] >= self.iou_threshold and truth.categories[truth.hit(m)[0]] == c
                                 for m in scene.segments.masks)
            constraint = db.tasks[t].constraint
            p = {"image": img.key, "object": c, "task": t, "constraint": str(constraint), "status": res.status,
                 "detected": bool(matches[c]), "matched": bool(matched), "has_grasp": res.grasp is not None,
                 "in_region": False, "trial": False, "grasp": None if res.grasp is None else res.grasp.tolist(),
                 "score": res.grasp_score, "rotation": res.rotation}
            if matched and res.grasp is not None:
                region = truth.region(k, constraint)
                p["in_region"] = bool(grasp_centres_in(region, np.asarray(res.grasp, np.float64)[None])[0])
                p["trial"] = True
                reqs.append(td.TrialRequest(img, int(truth.ids[k]), np.asarray(res.grasp, np.float64),
                                            info={"presentation": len(self.presentations), "task": t,
                                                  "score": res.grasp_score}))
            self.presentations.append(p)
        return reqs

    def report(self, rows: list[dict]) -> tuple[str, dict]:
        from eval.ostog_tables import MIN_VISIBLE
        db = self.ostog.database
        by_pres = {r["info"]["presentation"]: r for r in rows if "presentation" in r.get("info", {})}
        keys = ("presentations", "detected", "matched", "with_grasp", "in_region", "trials", "success",
                "unstable", "task_part")
        per_obj: dict[str, dict[str, int]] = {}
        per_kind: dict[str, dict[str, int]] = {}
        for i, p in enumerate(self.presentations):
            r = by_pres.get(i)
            c = db.tasks[p["task"]].constraint
            ran = r is not None and not r["skipped"]
            vals = {"presentations": 1, "detected": p["detected"], "matched": p["matched"],
                    "with_grasp": p["matched"] and p["has_grasp"], "in_region": p["in_region"], "trials": ran,
                    "success": ran and r["success"] and not r["unstable"], "unstable": ran and r["unstable"],
                    "task_part": ran and bool(touched_task_part(r, c))}
            p.update(success=bool(vals["success"]), task_part_touched=bool(vals["task_part"]))
            for table, name in ((per_obj, p["object"]), (per_kind, c.kind)):
                d = table.setdefault(name, dict.fromkeys(keys, 0))
                for k in keys:
                    d[k] += int(vals[k])
        tot = {k: sum(d[k] for d in per_obj.values()) for k in keys}
        lines = ["Table VI layout (simulated): per (image, object, task) presentation -- object detected, "
                 "object matched, grasp in the ground-truth task region (of matched), grasp success and "
                 "task part touched (of trials run)",
                 f"  {'object':14s} {'detected':>16s} {'matched':>16s} {'in region':>16s} {'success':>16s} "
                 f"{'task part':>16s}"]

        def line(name, d):
            return (f"  {name:14s} {rate(d['detected'], d['presentations']):>16s} "
                    f"{rate(d['matched'], d['presentations']):>16s} {rate(d['in_region'], d['matched']):>16s} "
                    f"{rate(d['success'], d['trials']):>16s} {rate(d['task_part'], d['trials']):>16s}")
        for name in sorted(per_obj):
            lines.append(line(name, per_obj[name]))
        lines.append(line("total", tot))
        for kind in sorted(per_kind):
            lines.append(line(f"[{kind}]", per_kind[kind]))
        lines.append(f"  matched presentations without a grasp in the region: {tot['matched'] - tot['with_grasp']}; "
                     f"unstable worlds (counted as failures): {tot['unstable']}; (image, object) pairs not "
                     f"presented, under {MIN_VISIBLE} visible pixels: {self.hidden}; (image, object, task) "
                     f"triples not presented, their reference region empty: {self.unanswerable}")
        lines.append("  goals: matched >= 90 %, in region >= 95 %, success >= 90 % (paper, physical: 75.0 / 88.8 / "
                     "77.4 % intra-class)")
        return "\n".join(lines), {"per_object": per_obj, "per_constraint_kind": per_kind, "total": tot,
                                  "unanswerable": self.unanswerable, "presentations": self.presentations}
