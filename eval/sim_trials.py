"""Simulated grasp trials in MJX: label quality (ground truth) or the Table III layout (GSMR-CNN).

    python -m eval.sim_trials --grasps gt   [--data DIR] --trials 2000
    python -m eval.sim_trials --grasps gsmr --workdir runs/gsmr [--data DIR] --trials 500
    python -m eval.sim_trials --benchmark --batch 8192          # GPU vs all-core CPU MuJoCo
    python -m eval.sim_trials --backend cpu --grasps gt --trials 0   # no JAX device: CPU MuJoCo only

Data: ``--data`` (a :mod:`sim.make_dataset` folder), else the default synthetic dataset
if it is already built, else a small one built now (``--scenes``). Grasps come from a
grasp source (:data:`GRASP_SOURCES`; register more with :func:`register_source`):

* ``gt``: every ground-truth rectangle of the split (``--trials`` sampled), executed
  through the depth image (``--gt-pose image``) or as the label's own 3D grasp
  (``--gt-pose world``). Prints label quality = share of labels that lift their object.
* ``gsmr``: per (image, target object) the target is cut from the scene's other view;
  the top GSMR-CNN detection is matched to the ground-truth boxes (IoU >= 0.5); its grasp
  is executed when it hit the target. Prints per category: detected, grasp success over
  detected, false positives (top detection on something else).

Then trials run batched in MJX (all local devices), a sample is re-run in CPU MuJoCo
(``--cross-check``, all cores), a JSON goes to ``--out`` with every trial, and a picture
strip (``--pictures``) shows successes and failures frame by frame. ``--backend cpu``
runs every trial in CPU MuJoCo instead (same model files, controller and verdict; all
cores, or ``--cpu-procs``); there is no cross-check. The default ``--backend auto`` picks
MJX when JAX sees an accelerator and CPU MuJoCo otherwise.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from sim import trial_data as td
from sim import trials as tr

GRASP_SOURCES: dict[str, Callable[[argparse.Namespace], "GraspSource"]] = {}


def register_source(name: str):
    """Class decorator: ``--grasps name`` builds the class from the parsed arguments."""
    def wrap(cls):
        GRASP_SOURCES[name] = cls
        return cls
    return wrap


class GraspSource:
    """What a grasp source provides: trial requests, and a report over finished trials."""

    name = "?"

    def requests(self, images: Sequence[td.ImageRecord], n: int, rng: np.random.Generator
                 ) -> list[td.TrialRequest]:
        raise NotImplementedError

    def report(self, rows: list[dict]) -> tuple[str, dict]:
        raise NotImplementedError


def _rate(k: int, n: int) -> str:
    return f"{k}/{n} ({100.0 * k / n:.1f} %)" if n else f"{k}/0"


# --------------------------------------------------------------------------- ground truth
@register_source("gt")
class GroundTruthSource(GraspSource):
    name = "gt"

    def __init__(self, args: argparse.Namespace):
        self.pose = getattr(args, "gt_pose", "image")

    def requests(self, images, n, rng):
        reqs = []
        for img in images:
            grasps, meta = td.read_labels(img)
            for k, (g, m) in enumerate(zip(grasps, meta)):
                w = m.get("world", {})
                world = None
                if self.pose == "world" and w:
                    ax = w["axis"]
                    world = td.gp.WorldGrasp(np.asarray(w["centre"], np.float64), math.atan2(ax[1], ax[0]),
                                             float(w["opening"]), float(w["jaw"]))
                reqs.append(td.TrialRequest(img, int(m["instance_id"]), g, world,
                                            {"label": k, "label_part": m.get("part", ""),
                                             "label_world": w}))
        if n and len(reqs) > n:
            reqs = [reqs[i] for i in np.sort(rng.choice(len(reqs), n, replace=False))]
        return reqs

    def report(self, rows):
        ran = [r for r in rows if not r["skipped"]]
        stable = [r for r in ran if not r["unstable"]]
        ok = sum(r["success"] for r in stable)
        lines = [f"label quality (ground-truth grasps that lift their object): {_rate(ok, len(stable))}"
                 f"   goal >= 95 %",
                 f"  trials {len(rows)}: ran {len(ran)}, unstable worlds {len(ran) - len(stable)} "
                 f"(excluded), skipped {len(rows) - len(ran)}"]
        skips: dict[str, int] = {}
        for r in rows:
            if r["skipped"]:
                skips[r["skipped"]] = skips.get(r["skipped"], 0) + 1
        for why, k in sorted(skips.items()):
            lines.append(f"    skipped {k}: {why}")
        modes = {"missed (no pad touched it)": 0, "slipped (touched, not held)": 0,
                 "held but slid down the pads": 0}
        for r in stable:
            if r["success"]:
                continue
            if r["touch_grasp"] == [-1, -1]:
                modes["missed (no pad touched it)"] += 1
            elif -1 in r["touch_end"]:
                modes["slipped (touched, not held)"] += 1
            else:
                modes["held but slid down the pads"] += 1
        lines.append("  failures: " + ", ".join(f"{k} {v}" for k, v in modes.items()))
        by_cat: dict[str, list[int]] = {}
        for r in stable:
            c = by_cat.setdefault(r["category"], [0, 0])
            c[0] += int(r["success"])
            c[1] += 1
        lines.append(f"  {'category':14s} {'success':>16s}")
        for cat, (k, n) in sorted(by_cat.items(), key=lambda kv: kv[1][0] / max(kv[1][1], 1)):
            lines.append(f"  {cat:14s} {_rate(k, n):>16s}")
        summary = {"label_quality": ok / len(stable) if stable else float("nan"), "stable_trials": len(stable),
                   "unstable": len(ran) - len(stable), "skipped": skips, "failure_modes": modes,
                   "per_category": {c: {"success": k, "trials": n} for c, (k, n) in by_cat.items()}}
        pose = _pose_errors(ran)
        if pose:
            summary["pose_vs_label_3d"] = pose
            lines.append(f"  image->world pose vs the label's 3D grasp: centre xy error median "
                         f"{pose['xy_median_mm']:.1f} mm (95 % {pose['xy_p95_mm']:.1f}), angle median "
                         f"{pose['angle_median_deg']:.2f} deg, opening +{pose['opening_median_mm']:.1f} mm")
        return "\n".join(lines), summary


def _pose_errors(rows: list[dict]) -> dict | None:
    xy, ang, op = [], [], []
    for r in rows:
        w = r["info"].get("label_world") or {}
        if not w or r["world"] is None:
            continue
        c, ax = np.asarray(w["centre"]), w["axis"]
        xy.append(float(np.hypot(r["world"]["pos"][0] - c[0], r["world"]["pos"][1] - c[1])))
        d = (r["world"]["angle"] - math.atan2(ax[1], ax[0]) + math.pi / 2) % math.pi - math.pi / 2
        ang.append(abs(d))
        op.append(r["world"]["opening"] - float(w["opening"]))
    if not xy:
        return None
    return {"xy_median_mm": 1e3 * float(np.median(xy)), "xy_p95_mm": 1e3 * float(np.percentile(xy, 95)),
            "angle_median_deg": math.degrees(float(np.median(ang))),
            "opening_median_mm": 1e3 * float(np.median(op))}


# --------------------------------------------------------------------------- GSMR-CNN
@register_source("gsmr")
class GSMRSource(GraspSource):
    """Top detection per (image, target): matched to ground truth, its grasp executed."""

    name = "gsmr"
    iou_threshold = 0.5

    def __init__(self, args: argparse.Namespace):
        if not args.workdir:
            raise SystemExit("--grasps gsmr needs --workdir (a train.gsmr run folder)")
        from jaxtog.predict import GSMRPredictor
        self.predictor = GSMRPredictor.from_workdir(args.workdir,
                                                    score_threshold=getattr(args, "score_threshold", None))
        self.presentations: list[dict] = []

    @staticmethod
    def _instances(img: td.ImageRecord) -> tuple[np.ndarray, np.ndarray]:
        from jaxtog.data.io import read_label_image
        from jaxtog.data.schema import masks_to_boxes
        inst = read_label_image(img.path("seg_mask_instances_combi", "png"), "instance mask")
        ids = np.unique(inst)
        ids = ids[ids > 0]
        return ids, masks_to_boxes(inst[None] == ids[:, None, None]) if len(ids) else np.zeros((0, 4))

    @staticmethod
    def _other_view(img: td.ImageRecord) -> td.ImageRecord:
        views = sorted(p.stem for p in (img.seq / "rgb").glob("*.png") if p.stem != img.stem)
        return td.ImageRecord(img.seq, views[0]) if views else img

    def requests(self, images, n, rng):
        from jaxtog.data.io import read_label_image, read_rgb
        from jaxtog.data.targets import cut_target
        from jaxtog.geometry import box_iou
        pairs = []
        for img in images:
            ids, _ = self._instances(img)
            pairs += [(img, int(i)) for i in ids]
        if n and len(pairs) > n:
            pairs = [pairs[i] for i in np.sort(rng.choice(len(pairs), n, replace=False))]
        from sim.scene import load_scene
        reqs = []
        cached: dict[str, tuple] = {}                 # pairs come grouped by image
        for img, target in pairs:
            if img.key not in cached:
                cached.clear()
                ref = self._other_view(img)
                cached[img.key] = (
                    {o.instance_id: o.category for o in load_scene(img.path("scene", "json")).objects},
                    read_rgb(img.path("rgb", "png")), *self._instances(img), ref,
                    read_label_image(ref.path("seg_mask_instances_combi", "png"), "instance mask"))
            cats, scene, ids, boxes, ref, ref_inst = cached[img.key]
            mask = ref_inst == target
            if not mask.any():                      # hidden in the other view: same view
                ref, mask = img, read_label_image(img.path("seg_mask_instances_combi", "png")) == target
            ys, xs = np.nonzero(mask)
            box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float32)
            target_img = cut_target(read_rgb(ref.path("rgb", "png")), mask, box,
                                    self.predictor.target_size, "mean")
            det = self.predictor.predict(scene, target_img)
            pres = {"image": img.key, "target": target, "category": cats.get(target, "?"), "detected": False,
                    "false_positive": False, "score": None}
            if det["num_valid"] > 0:
                top = int(np.argmax(det["scores"][:det["num_valid"]]))
                iou = box_iou(det["boxes"][top:top + 1].astype(np.float64), boxes.astype(np.float64))[0] \
                    if len(boxes) else np.zeros(0)
                hit = int(ids[int(np.argmax(iou))]) if len(iou) and iou.max() >= self.iou_threshold else -1
                pres.update(score=float(det["scores"][top]), matched=hit, detected=hit == target,
                            false_positive=hit != target)
                if hit == target:
                    reqs.append(td.TrialRequest(img, target, np.asarray(det["grasps"][top], np.float64),
                                                info={"presentation": len(self.presentations),
                                                      "score": pres["score"]}))
            self.presentations.append(pres)
        return reqs

    def report(self, rows):
        by_pres = {r["info"]["presentation"]: r for r in rows}
        cats: dict[str, dict[str, int]] = {}
        for i, p in enumerate(self.presentations):
            r = by_pres.get(i)
            cat = p["category"]
            c = cats.setdefault(cat, {"trials": 0, "detected": 0, "success": 0, "false_positives": 0,
                                      "unstable": 0})
            c["trials"] += 1
            c["detected"] += int(p["detected"])
            c["false_positives"] += int(p["false_positive"])
            if r and not r["skipped"]:
                c["success"] += int(r["success"])
                c["unstable"] += int(r["unstable"])
        lines = ["Table III layout (simulated): per object, detected / presented, grasp success over "
                 "detected, false positives",
                 f"  {'object':14s} {'detected':>14s} {'grasp success':>18s} {'false pos.':>10s}"]
        tot = {"trials": 0, "detected": 0, "success": 0, "false_positives": 0, "unstable": 0}
        for cat in sorted(cats):
            c = cats[cat]
            for k in tot:
                tot[k] += c[k]
            lines.append(f"  {cat:14s} {_rate(c['detected'], c['trials']):>14s} "
                         f"{_rate(c['success'], c['detected']):>18s} {c['false_positives']:>10d}")
        lines.append(f"  {'total':14s} {_rate(tot['detected'], tot['trials']):>14s} "
                     f"{_rate(tot['success'], tot['detected']):>18s} {tot['false_positives']:>10d}")
        if tot["unstable"]:
            lines.append(f"  ({tot['unstable']} detected trials had unstable worlds: counted as not successful)")
        return "\n".join(lines), {"per_category": cats, "total": tot}


# --------------------------------------------------------------------------- running
def default_data_root(scenes: int) -> Path:
    """The default synthetic dataset if built, else a small one built now."""
    from sim import default_data
    from sim.make_dataset import VERSION
    for n in (default_data.default_scene_count(), default_data.DEFAULT_SCENES_ACCELERATOR,
              default_data.DEFAULT_SCENES_CPU, scenes):
        p = default_data.cache_root() / f"synthetic-v{VERSION}-{n}-{default_data.DEFAULT_SEED}"
        if (p / "COMPLETE").is_file():
            return p
    return default_data.default_dataset(scenes=scenes)


# XLA:CPU (jax 0.10.2, 2 cores) stalled -- every thread idle, no result -- running a
# 512-world chunk of the trial rollout twice in a row, while 256 ran; MJX on the CPU
# backend therefore runs at most this many worlds per call.
CPU_MAX_CHUNK = 256


def _chunk(n: int, batch: int, ndev: int, platform: str = "gpu") -> int:
    """Trials per jit call: the next power of two >= n, at most ``batch`` (and at most
    :data:`CPU_MAX_CHUNK` on the CPU backend), at least one per device."""
    if platform == "cpu":
        batch = min(batch, CPU_MAX_CHUNK)
    c = 1
    while c < min(n, batch):
        c *= 2
    return max(ndev, min(c, batch))


def group_config(cfg: tr.TrialConfig, group: td.TrialGroup) -> tr.TrialConfig:
    return dataclasses.replace(cfg, layout=group.layout)


def run_groups(groups: Sequence[td.TrialGroup], cfg: tr.TrialConfig, backend: str, batch: int,
               cpu_procs: int | None) -> list[dict[str, np.ndarray] | None]:
    """Every group's trials on ``backend`` ("mjx": one jit per group, chunks of ``batch``
    over all local devices; "cpu": CPU MuJoCo on ``cpu_procs`` processes)."""
    outs = []
    for g in groups:
        if g.batch is None:
            outs.append(None)
            continue
        gcfg = group_config(cfg, g)
        if backend == "cpu":
            from sim import cpu_trials as ct
            outs.append(ct.run_cpu_trials(g.variants, g.batch, gcfg, processes=cpu_procs)[0])
        else:
            import jax
            env = tr.GraspTrialEnv(g.variants[0].model, gcfg)
            runner = tr.TrialRunner(env, chunk=_chunk(len(g.batch), batch, len(jax.local_devices()),
                                                      jax.default_backend()))
            outs.append(runner.run(g.batch))
    return outs


def describe_groups(groups: Sequence[td.TrialGroup]) -> str:
    parts = [f"{len(g.batch) if g.batch is not None else 0} trials in {g.layout.boxes}/{g.layout.capsules}/"
             f"{g.layout.spheres}" for g in groups]
    return f"{len(groups)} slot layout(s) (box/capsule/sphere slots per object): " + ", ".join(parts)


def merged_rows(groups: Sequence[td.TrialGroup], outs: Sequence[dict | None], n: int) -> list[dict]:
    """One row per request, in request order; ``group`` and ``trial`` locate its run."""
    rows: list[dict | None] = [None] * n
    for gi, (g, out) in enumerate(zip(groups, outs)):
        for i, row in zip(g.requests, trial_rows(g.records, g.variants, out, g.batch)):
            row["group"] = gi
            rows[i] = row
    return rows


def trial_rows(records: Sequence[td.TrialRecord], variants, out: dict[str, np.ndarray] | None,
               batch: tr.TrialBatch | None) -> list[dict]:
    """One JSON-ready row per request (skipped ones included)."""
    rows, k = [], 0
    for rec in records:
        row = {"image": rec.request.image.key, "target": rec.request.target, "category": rec.category,
               "grasp_px": None if rec.request.grasp is None else [float(v) for v in rec.request.grasp],
               "world": None if rec.world is None else {"pos": [float(v) for v in rec.world.pos],
                                                        "angle": rec.world.angle, "opening": rec.world.opening},
               "skipped": rec.skipped, "info": rec.request.info, "success": False, "unstable": False,
               "lift": None, "rise": None, "touch_grasp": [-1, -1], "touch_end": [-1, -1]}
        if not rec.skipped:
            v = variants[rec.variant]
            row.update(success=bool(out["success"][k]), unstable=bool(out["unstable"][k]),
                       lift=None if not np.isfinite(out["lift"][k]) else float(out["lift"][k]),
                       rise=None if not np.isfinite(out["rise"][k]) else float(out["rise"][k]),
                       touch_grasp=out["touch_grasp"][k].tolist(), touch_end=out["touch_end"][k].tolist(),
                       plan=[float(x) for x in batch.plan[k]], trial=k)
            row["parts_grasp"] = [None if p is None else {"part": p[0], "affordances": list(p[1])}
                                  for p in td.part_names(v, 0, out["touch_grasp"][k])]
            row["parts_end"] = [None if p is None else {"part": p[0], "affordances": list(p[1])}
                                for p in td.part_names(v, 0, out["touch_end"][k])]
            k += 1
        rows.append(row)
    return rows


def cross_check(groups: Sequence[td.TrialGroup], outs: Sequence[dict | None], cfg: tr.TrialConfig, n: int,
                rng: np.random.Generator, processes: int | None) -> dict:
    """Re-run ``n`` trials (spread over the groups by size) in CPU MuJoCo; agreement of the
    verdicts and the CPU trials/s (all chosen trials over the summed CPU time)."""
    from sim import cpu_trials as ct
    sizes = np.array([0 if g.batch is None else len(g.batch) for g in groups])
    want = np.minimum(sizes, np.ceil(n * sizes / max(sizes.sum(), 1)).astype(int))
    same, total, seconds, disagreements = 0.0, 0, 0.0, []
    for gi, (g, out, k) in enumerate(zip(groups, outs, want)):
        if k == 0:
            continue
        idx = np.sort(rng.choice(len(g.batch), k, replace=False))
        cpu_out, rate = ct.run_cpu_trials(g.variants, g.batch.take(idx), group_config(cfg, g), processes=processes)
        agree = ct.agreement({key: v[idx] for key, v in out.items()}, cpu_out)
        for d in agree["disagreements"]:
            d["trial"], d["group"] = int(idx[d["trial"]]), gi
        same += agree["agreement"] * k
        total += int(k)
        seconds += k / rate
        disagreements += agree["disagreements"]
    return {"trials": total, "agreement": same / total if total else float("nan"),
            "disagreements": disagreements, "cpu_trials_per_s": total / seconds if seconds else float("nan"),
            "cpu_processes": processes if processes is not None else os.cpu_count()}


def picture_strip(groups: Sequence[td.TrialGroup], cfg: tr.TrialConfig, rows, path: Path, n: int) -> str:
    """Render up to n successes and n failures (CPU MuJoCo) into one PNG; returns a note."""
    import cv2
    from sim import cpu_trials as ct
    ran = [r for r in rows if not r["skipped"] and not r["unstable"]]
    pick = [r for r in ran if r["success"]][:n] + [r for r in ran if not r["success"]][:n]
    if not pick:
        return "no trials to draw"
    e = cfg.phase_ends
    steps = sorted({0, int(e[0] / cfg.timestep) - 1, cfg.grasp_steps - 1, int(e[2] / cfg.timestep) - 1,
                    int(e[3] / cfg.timestep) - 1, cfg.num_steps - 1})
    names = ["start", "approached", "closed", "lifted", "shaken", "end"]
    strips = []
    try:
        for r in pick:
            k, g = r["trial"], groups[r["group"]]
            frames, out = ct.render_trial(g.variants[int(g.batch.variant[k])], g.batch, k, group_config(cfg, g),
                                          steps)
            row = np.concatenate(frames, axis=1)[..., ::-1].copy()
            label = f"{r['image']} obj{r['target']} {r['category']}: {'SUCCESS' if r['success'] else 'FAIL'}" \
                    f" (run), CPU re-run {'success' if out['success'] else 'fail'}"
            cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 2, cv2.LINE_AA)
            cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            for j, nm in enumerate(names[:len(frames)]):
                cv2.putText(row, nm, (j * frames[0].shape[1] + 6, frames[0].shape[0] - 8),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            strips.append(row)
    except Exception as e:  # noqa: BLE001 -- no GL on this machine: say so, keep the results
        return f"pictures skipped: rendering failed ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa"
    cv2.imwrite(str(path), np.concatenate(strips, axis=0))
    return f"picture strip: {path} ({len(pick)} trials x {len(steps)} frames)"


def apply_overrides(cfg: tr.TrialConfig, items: Sequence[str]) -> tr.TrialConfig:
    """``["physics.iterations=4", "gripper.grip_force=20", "lift=0.25"]`` -> a new config;
    errors name the unknown field or the bad value."""
    import ast
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        head, _, name = key.rpartition(".")
        if head not in ("", "physics", "gripper"):
            raise SystemExit(f"--set {item!r}: use a trial field, physics.FIELD or gripper.FIELD")
        sub = cfg if not head else getattr(cfg, head)
        if name not in {f.name for f in dataclasses.fields(sub)}:
            raise SystemExit(f"--set {item!r}: {type(sub).__name__} has no field {name!r}")
        if isinstance(getattr(sub, name), tuple) and isinstance(value, list):
            value = tuple(value)
        sub = dataclasses.replace(sub, **{name: value})
        cfg = sub if not head else dataclasses.replace(cfg, **{head: sub})
    return cfg


def enable_compile_cache(path: str | None) -> None:
    import jax
    path = path or os.path.join(os.environ.get("JAXTOG_CACHE", os.path.expanduser("~/.cache/jaxtog")), "jax")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def describe_trial(cfg: tr.TrialConfig) -> str:
    p = cfg.physics
    return (f"trial: {cfg.num_steps} steps x {p.timestep * 1e3:g} ms = {cfg.num_steps * p.timestep:.2f} s "
            f"(approach {cfg.approach_s}, close {cfg.close_s}, lift {cfg.lift} m in {cfg.lift_s}, "
            f"shake {cfg.shake_s}, hold {cfg.hold_s} s); {p.integrator}, {p.solver} "
            f"{p.iterations}/{p.ls_iterations} iterations, {p.cone} cones, <= {p.max_contact_points} contacts")


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m eval.sim_trials", description=__doc__.split("\n")[0])
    ap.add_argument("--grasps", default="gt", choices=sorted(GRASP_SOURCES))
    ap.add_argument("--data", default=None, help="sim.make_dataset folder (default: the synthetic default)")
    ap.add_argument("--scenes", type=int, default=100, help="size of the dataset built when none exists")
    ap.add_argument("--split", default="validation_0", help="data_split/<name>.txt; 'all' = every image")
    ap.add_argument("--workdir", default=None, help="train.gsmr run folder (--grasps gsmr)")
    ap.add_argument("--trials", type=int, default=1000, help="trials to run (0 = all requests)")
    ap.add_argument("--score-threshold", type=float, default=None,
                    help="--grasps gsmr: detection score threshold (default: the model config's)")
    ap.add_argument("--gt-pose", default="image", choices=("image", "world"))
    ap.add_argument("--clutter", type=int, default=0, help="other scene objects in each trial's world")
    ap.add_argument("--backend", default="auto", choices=("auto", "mjx", "cpu"),
                    help="mjx: batched on the JAX devices; cpu: every trial in CPU MuJoCo; "
                         "auto: mjx when JAX sees an accelerator, else cpu")
    ap.add_argument("--batch", type=int, default=4096, help="trials per jit call")
    ap.add_argument("--layout-groups", type=int, default=None,
                    help="compiled slot layouts at most (trials grouped by the slots their worlds need); "
                         "1 = every world padded to the largest; default: see default_layout_groups")
    ap.add_argument("--cross-check", type=int, default=128, help="trials re-run in CPU MuJoCo")
    ap.add_argument("--cpu-procs", type=int, default=None, help="CPU processes (default: all cores)")
    ap.add_argument("--pictures", type=int, default=3, help="successes and failures drawn")
    ap.add_argument("--out", default="runs/sim_trials")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compile-cache", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a TrialConfig field (physics.iterations=4, gripper.grip_force=20, ...)")
    ap.add_argument("--benchmark", action="store_true", help="MJX vs all-core CPU MuJoCo trials/s")
    ap.add_argument("--cpu-trials", type=int, default=None,
                    help="--benchmark: trials for the CPU figure (default 48 per core)")
    return ap.parse_args(argv)


def default_layout_groups(backend: str) -> int:
    """Slot layouts to compile when ``--layout-groups`` is not given.

    On an accelerator one full batch beats several part-filled ones: on an H100
    (``--benchmark --batch 8192``, 2026-12-13) 8,192 ground-truth trials in one 12/6/2
    layout took 1.8 s, and the same trials in 4 smaller layouts (4 calls of 980-3,139
    trials) 2.4 s together, since a call's time falls far less than its trials and slots.
    On JAX's CPU backend, where the time follows the work, 4 layouts ran 1.45x (256 trials).
    """
    import jax
    return 1 if backend == "mjx" and jax.default_backend() != "cpu" else 4


def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(argv)
    enable_compile_cache(args.compile_cache)
    if args.benchmark:
        return benchmark(args)
    if args.backend == "auto":
        import jax
        args.backend = "cpu" if jax.default_backend() == "cpu" else "mjx"
    if args.layout_groups is None:
        args.layout_groups = default_layout_groups(args.backend)
    rng = np.random.default_rng(args.seed)
    root = Path(args.data) if args.data else default_data_root(args.scenes)
    images = td.discover_images(root, None if args.split == "all" else args.split)
    source = GRASP_SOURCES[args.grasps](args)
    t0 = time.perf_counter()
    requests = source.requests(images, args.trials, rng)
    t_req = time.perf_counter() - t0
    cfg = apply_overrides(tr.default_config(), args.set)
    builder = td.TrialBuilder(cfg, td.BuildOptions(clutter=args.clutter))
    t0 = time.perf_counter()
    groups = builder.build_groups(requests, args.layout_groups)
    t_build = time.perf_counter() - t0
    n_run = sum(len(g.batch) for g in groups if g.batch is not None)
    print(f"data {root} ({args.split}): {len(images)} images, {len(requests)} trials requested, "
          f"{n_run} to run in {sum(len(g.variants) for g in groups)} worlds")
    print(describe_trial(cfg))
    print(f"backend {args.backend}; " + describe_groups(groups))
    agree = None
    t0 = time.perf_counter()
    outs = run_groups(groups, cfg, args.backend, args.batch, args.cpu_procs)
    t_run = time.perf_counter() - t0
    if args.backend == "cpu":
        print(f"CPU MuJoCo: {n_run} trials in {t_run:.1f} s ({n_run / max(t_run, 1e-9):.0f} trials/s, "
              f"{args.cpu_procs or os.cpu_count()} processes, pool start-up included)")
    elif n_run:
        import jax
        print(f"MJX: {n_run} trials on {len(jax.local_devices())} {jax.default_backend()} device(s) in "
              f"{t_run:.1f} s (compile included)")
        if args.cross_check > 0:
            agree = cross_check(groups, outs, cfg, args.cross_check, rng, args.cpu_procs)
            print(f"CPU MuJoCo cross-check: {agree['agreement'] * 100:.1f} % of {agree['trials']} trials agree "
                  f"({len(agree['disagreements'])} differ; {agree['cpu_trials_per_s']:.0f} trials/s)")
    rows = merged_rows(groups, outs, len(requests))
    text, summary = source.report(rows)
    print(text)
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    note = picture_strip(groups, cfg, rows, outdir / f"sim_trials_{args.grasps}.png", args.pictures) \
        if n_run and args.pictures > 0 else "no pictures"
    print(note)
    result = {"grasps": args.grasps, "data": str(root), "split": args.split, "trial": describe_trial(cfg),
              "config": _jsonable(dataclasses.asdict(cfg)), "layouts": [dataclasses.asdict(g.layout) for g in groups],
              "summary": summary, "cross_check": agree, "backend": args.backend,
              "times_s": {"requests": t_req, "build": t_build, "trials": t_run}, "pictures": note, "trials": rows}
    path = outdir / f"sim_trials_{args.grasps}.json"
    path.write_text(json.dumps(_jsonable(result), indent=1))
    print(f"wrote {path}")
    return result


def benchmark(args: argparse.Namespace) -> dict:
    """MJX trials/s at ``--batch`` (compile excluded), one padded layout and grouped by
    layout (``--layout-groups``), vs CPU MuJoCo on all cores, same trials."""
    import jax
    rng = np.random.default_rng(args.seed)
    root = Path(args.data) if args.data else default_data_root(args.scenes)
    images = td.discover_images(root, None if args.split == "all" else args.split)
    requests = GroundTruthSource(args).requests(images, 0, rng)
    if not requests:
        raise SystemExit(f"{root}: no ground-truth grasps to benchmark with")
    requests = [requests[i] for i in rng.choice(len(requests), args.batch, replace=len(requests) < args.batch)]
    cfg = apply_overrides(tr.default_config(), args.set)
    builder = td.TrialBuilder(cfg)
    ndev = len(jax.local_devices())
    runs = {}
    k_groups = 4 if args.layout_groups is None else args.layout_groups
    modes = [("one layout", 1)] + ([(f"<= {k_groups} layouts", k_groups)] if k_groups > 1 else [])
    for name, k in modes:
        groups = builder.build_groups(requests, k)
        if all(g.batch is None for g in groups):
            raise SystemExit("every benchmark request was skipped: " + groups[0].records[0].skipped)
        runs[name] = (groups, *_time_groups(groups, cfg, ndev))
    print(describe_trial(cfg))
    for name, (groups, rate, first, outs) in runs.items():
        print(f"MJX, {name} ({describe_groups(groups)}): {rate:,.0f} trials/s "
              f"(compile + first calls {first:.0f} s)")
    best = max(runs, key=lambda k: runs[k][1])
    groups, gpu_rate, t_first, outs = runs[best]
    procs = args.cpu_procs if args.cpu_procs is not None else (os.cpu_count() or 1)
    n_cpu = args.cpu_trials or 48 * max(procs, 1)
    agree = cross_check(groups, outs, cfg, n_cpu, rng, procs)
    cpu_rate = agree["cpu_trials_per_s"]
    dev = jax.local_devices()[0]
    success = np.concatenate([o["success"][~o["unstable"]] for o in outs if o is not None])
    unstable = int(sum(o["unstable"].sum() for o in outs if o is not None))
    n = sum(len(g.batch) for g in groups if g.batch is not None)
    summary = {
        "device": f"{ndev} x {getattr(dev, 'device_kind', dev.platform)}", "batch": n,
        "mjx_trials_per_s": gpu_rate, "mjx_compile_and_first_call_s": t_first,
        "mjx_by_layouts": {k: {"trials_per_s": v[1], "groups": describe_groups(v[0])} for k, v in runs.items()},
        "mjx_used": best, "cpu_trials_per_s": cpu_rate, "cpu_processes": procs, "cpu_trials": agree["trials"],
        "ratio": gpu_rate / cpu_rate, "agreement": agree["agreement"],
        "disagreements": agree["disagreements"][:20], "trial": describe_trial(cfg),
        "layouts": [dataclasses.asdict(g.layout) for g in groups], "worlds": sum(len(g.variants) for g in groups),
        "success_rate_mjx": float(np.mean(success)) if len(success) else None,
        "unstable_mjx": unstable, "data": str(root)}
    if len(runs) > 1:
        rates = [v[1] for v in runs.values()]
        summary["layout_grouping_speedup"] = rates[1] / rates[0]
        print(f"layout grouping: {rates[1] / rates[0]:.2f}x the one-layout rate, same trials")
    print(f"CPU MuJoCo, {procs} processes: {cpu_rate:,.0f} trials/s on {agree['trials']} of the same trials")
    print(f"ratio MJX ({best}) / CPU: {gpu_rate / cpu_rate:.1f}x; MJX-CPU agreement {100 * agree['agreement']:.1f} % "
          f"({len(agree['disagreements'])} differ); MJX success {100 * (summary['success_rate_mjx'] or 0):.1f} %, "
          f"unstable {unstable}")
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "sim_benchmark.json").write_text(json.dumps(_jsonable(summary), indent=1))
    print(f"wrote {outdir / 'sim_benchmark.json'}")
    return summary


def _time_groups(groups: Sequence[td.TrialGroup], cfg: tr.TrialConfig, ndev: int
                 ) -> tuple[float, float, list[dict | None]]:
    """(trials/s over all groups -- each group one full on-device chunk, the best of two
    timed calls after a first call that compiles; the compile and first calls' seconds;
    the outcomes)."""
    import jax
    best, first, outs = 0.0, 0.0, []
    total = 0
    for g in groups:
        if g.batch is None:
            outs.append(None)
            continue
        if jax.default_backend() == "cpu" and len(g.batch) > CPU_MAX_CHUNK:
            raise SystemExit(f"--benchmark on the CPU backend: a group of {len(g.batch)} trials is over "
                             f"{CPU_MAX_CHUNK} per call (see CPU_MAX_CHUNK); use a smaller --batch")
        env = tr.GraspTrialEnv(g.variants[0].model, group_config(cfg, g))
        runner = tr.TrialRunner(env, chunk=len(g.batch))
        tree = runner.put(g.batch)
        t0 = time.perf_counter()
        jax.block_until_ready(runner.run_device(tree))
        first += time.perf_counter() - t0
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            res = jax.block_until_ready(runner.run_device(tree))
            times.append(time.perf_counter() - t0)
        best += min(times)
        total += len(g.batch)
        outs.append({k: np.asarray(v)[:len(g.batch)] for k, v in jax.device_get(res).items()})
    return total / best, first, outs


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


if __name__ == "__main__":
    main(sys.argv[1:])
