"""Simulated grasp trials in MJX: label quality (ground truth), Table III (GSMR-CNN) or Table VI (OS-TOG).

    python -m eval.sim_trials --grasps gt   [--data DIR] --trials 2000
    python -m eval.sim_trials --grasps gsmr --workdir runs/gsmr [--data DIR] --trials 500
    python -m eval.sim_trials --grasps ostog --workdir RUN [--data DIR] --trials 500
    python -m eval.sim_trials --benchmark --batch 8192          # GPU vs all-core CPU MuJoCo
    python -m eval.sim_trials --backend cpu --grasps gt --trials 0   # no JAX device: CPU MuJoCo only

Data: ``--data`` (a :mod:`sim.make_dataset` folder), else the default synthetic dataset
if it is already built, else a small one built now (``--scenes``). Grasps come from a
grasp source of :mod:`eval.sim_sources` (:data:`~eval.sim_sources.GRASP_SOURCES`):

* ``gt``: every ground-truth rectangle of the split (``--trials`` sampled), executed
  through the depth image (``--gt-pose image``) or as the label's own 3D grasp
  (``--gt-pose world``). Prints label quality = share of labels that lift their object.
* ``gsmr``: per (image, target object) the target is cut from the scene's other view;
  the top GSMR-CNN detection is matched to the ground-truth boxes (IoU >= 0.5); its grasp
  is executed when it hit the target. Prints per category: detected, grasp success over
  detected, false positives (top detection on something else).
* ``ostog`` (:mod:`eval.sim_source_ostog`): per (image, database object in view, task)
  the OS-TOG pipeline picks a segment and a grasp; its grasp is executed when it matched.
  Prints Table VI: detected, matched, grasp in the task region, grasp success, task part
  touched. ``--workdir RUN``: RUN holds the three trained sub-models as ``RUN/segmenter``,
  ``RUN/matcher`` and ``RUN/grasp_detector`` (each a workdir with ``config.json``), or an
  ``RUN/ostog.json`` naming them (paths relative to RUN) with the pipeline settings; the
  database is the dataset's ``reference/database.json``.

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
from typing import Any, Sequence

import numpy as np

from eval import sim_source_ostog  # noqa: F401 -- registers --grasps ostog
from eval.sim_sources import GRASP_SOURCES, GroundTruthSource
from jaxtog.configs import ConfigError, override_dataclass
from jaxtog.data.io import DatasetError
from sim import trial_data as td
from sim import trials as tr
from sim.trial_bench import group_config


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
        # only the worlds these trials use: every CPU process compiles each world it is given
        part = g.batch.take(idx)
        used, part.variant = np.unique(part.variant, return_inverse=True)
        cpu_out, rate = ct.run_cpu_trials([g.variants[v] for v in used], part, group_config(cfg, g),
                                          processes=processes)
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
    named = {0: "start", int(e[0] / cfg.timestep) - 1: "approached", cfg.grasp_steps - 1: "closed",
             int(e[2] / cfg.timestep) - 1: "lifted", int(e[3] / cfg.timestep) - 1: "shaken",
             cfg.num_steps - 1: "end"}          # two phases ending on one step: the later name
    steps = sorted(named)
    names = [named[s] for s in steps]
    strips = []
    try:
        for r in pick:
            k, g = r["trial"], groups[r["group"]]
            frames, out = ct.render_trial(g.variants[int(g.batch.variant[k])], g.batch, k, group_config(cfg, g),
                                          steps)
            row = strip_row(frames, names)
            label = f"{r['image']} obj{r['target']} {r['category']}: {'SUCCESS' if r['success'] else 'FAIL'}" \
                    f" (run), CPU re-run {'success' if out['success'] else 'fail'}" \
                    f"{' (unstable)' if out['unstable'] else ''}"
            cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 2, cv2.LINE_AA)
            cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            strips.append(row)
    except Exception as e:  # noqa: BLE001 -- no GL on this machine: say so, keep the results
        return f"pictures skipped: rendering failed ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa"
    cv2.imwrite(str(path), np.concatenate(strips, axis=0))
    return f"picture strip: {path} ({len(pick)} trials x {len(steps)} frames)"


def strip_row(frames: Sequence[np.ndarray], names: Sequence[str], size: tuple[int, int] = (240, 320)
              ) -> np.ndarray:
    """One picture-strip row ``[H, len(names) * W, 3]`` (BGR) from RGB ``frames`` ``[H, W, 3]``
    (``size`` = (H, W)), each named below. A CPU re-run that went unstable stops early (it was
    stable in the batched run): its missing frames are drawn grey and say so, so every row
    has one frame per name and the rows stack."""
    import cv2
    (h, w), n = size, len(names)
    cells = [np.asarray(f)[..., ::-1] for f in frames[:n]]
    cells += [np.full((h, w, 3), 64, np.uint8) for _ in range(n - len(cells))]
    row = np.concatenate(cells, axis=1).copy()
    for j in range(n):
        text = names[j] if j < len(frames) else "(unstable: stopped)"
        cv2.putText(row, text, (j * w + 6, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return row


def apply_overrides(cfg: tr.TrialConfig, items: Sequence[str]) -> tr.TrialConfig:
    """``["physics.iterations=4", "gripper.grip_force=20", "lift=0.25"]`` -> a new config
    (:func:`jaxtog.configs.override_dataclass`); a :class:`jaxtog.configs.ConfigError`
    names the unknown field or the value of the wrong kind."""
    return override_dataclass(cfg, items, sections=("physics", "gripper"))


def enable_compile_cache(path: str | None) -> str:
    """``--compile-cache`` or :func:`sim.trials.use_compile_cache`'s default; returns the folder."""
    return tr.use_compile_cache(path)


def describe_trial(cfg: tr.TrialConfig) -> str:
    p = cfg.physics
    return (f"trial: {cfg.num_steps} steps x {p.timestep * 1e3:g} ms = {cfg.num_steps * p.timestep:.2f} s "
            f"(approach {cfg.approach_s}, close {cfg.close_s}, lift {cfg.lift} m in {cfg.lift_s}, "
            f"shake {cfg.shake_s}, hold {cfg.hold_s} s); {p.integrator}, {p.solver} "
            f"{p.iterations}/{p.ls_iterations} iterations, {p.cone} cones, <= {p.max_contact_points} contacts")


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m eval.sim_trials", description=__doc__.split("\n")[0])
    ap.add_argument("--grasps", default="gt", choices=sorted(GRASP_SOURCES),
                    help="gt: the ground-truth labels; gsmr: GSMR-CNN (--workdir a train.gsmr run); "
                         "ostog: the OS-TOG pipeline (--workdir RUN with segmenter/, matcher/, grasp_detector/)")
    ap.add_argument("--data", default=None, help="sim.make_dataset folder (default: the synthetic default)")
    ap.add_argument("--scenes", type=int, default=100, help="size of the dataset built when none exists")
    ap.add_argument("--split", default="validation_0", help="data_split/<name>.txt; 'all' = every image")
    ap.add_argument("--workdir", default=None,
                    help="--grasps gsmr: a train.gsmr run folder; --grasps ostog: RUN holding segmenter/, "
                         "matcher/, grasp_detector/ or an ostog.json naming them")
    ap.add_argument("--trials", type=int, default=1000, help="trials to run (0 = all requests)")
    ap.add_argument("--score-threshold", type=float, default=None,
                    help="--grasps gsmr: detection score threshold (default: the model config's); "
                         "--grasps ostog: the segment threshold (default: ostog.json's, else 0.9)")
    ap.add_argument("--gt-pose", default="image", choices=("image", "world"))
    ap.add_argument("--clutter", type=int, default=0, help="other scene objects in each trial's world")
    ap.add_argument("--backend", default="auto", choices=("auto", "mjx", "cpu"),
                    help="mjx: batched on the JAX devices; cpu: every trial in CPU MuJoCo; "
                         "auto: mjx when JAX sees an accelerator, else cpu")
    ap.add_argument("--batch", type=int, default=4096, help="trials per jit call")
    ap.add_argument("--batch-sweep", default=None, metavar="N,N,...",
                    help="--benchmark: time these batch sizes (default: --batch); the largest is also "
                         "timed grouped by layout")
    ap.add_argument("--layout-groups", type=int, default=None,
                    help="compiled slot layouts at most (trials grouped by the slots their worlds need); "
                         "1 = every world padded to the largest; default: see default_layout_groups")
    ap.add_argument("--cross-check", type=int, default=128, help="trials re-run in CPU MuJoCo")
    ap.add_argument("--cpu-procs", type=int, default=None, help="CPU processes (default: all cores)")
    ap.add_argument("--pictures", type=int, default=3, help="successes and failures drawn")
    ap.add_argument("--out", default="runs/sim_trials")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compile-cache", default=None,
                    help="persistent XLA compile cache folder (default: JAX_COMPILATION_CACHE_DIR if set, "
                         "else $JAXTOG_CACHE/jax_cache, i.e. ~/.cache/jaxtog/jax_cache)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a TrialConfig field (physics.iterations=4, gripper.grip_force=20, ...)")
    ap.add_argument("--benchmark", action="store_true", help="MJX vs all-core CPU MuJoCo trials/s")
    ap.add_argument("--baseline-set", action="append", default=[], metavar="FIELD=VALUE",
                    help="--benchmark: also run the trial configuration with these overrides on the same "
                         "trials (e.g. the settings before a change), side by side")
    ap.add_argument("--compare", action="append", default=[], metavar="FIELD=VALUE,...",
                    help="--benchmark: one more configuration (comma-separated overrides) on the same "
                         "trials at the first batch size; repeat for more")
    ap.add_argument("--profile-step", action="store_true",
                    help="--benchmark: time one batched step and its MJX stages")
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


def main(argv: Sequence[str] | None = None) -> int:
    try:
        run(argv)
    except (ConfigError, DatasetError) as e:     # a bad --set or a broken dataset file: one line
        print(f"python -m eval.sim_trials: {e}", file=sys.stderr)
        return 2
    return 0


def run(argv: Sequence[str] | None = None) -> dict:
    """The command's work; returns its result (the JSON written to ``--out``)."""
    args = parse_args(argv)
    cfg = apply_overrides(tr.default_config(), args.set)        # a bad --set fails before any work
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
    result = {"grasps": args.grasps, "data": str(root), "split": args.split, "trial": describe_trial(cfg),
              "config": _jsonable(dataclasses.asdict(cfg)), "layouts": [dataclasses.asdict(g.layout) for g in groups],
              "summary": summary, "cross_check": agree, "backend": args.backend,
              "times_s": {"requests": t_req, "build": t_build, "trials": t_run}, "pictures": "not drawn yet",
              "trials": rows}
    path = outdir / f"sim_trials_{args.grasps}.json"
    # the results are on disk before the pictures are drawn: a failure there loses no trial
    path.write_text(json.dumps(_jsonable(result), indent=1))
    print(f"wrote {path}")
    result["pictures"] = picture_strip(groups, cfg, rows, outdir / f"sim_trials_{args.grasps}.png", args.pictures) \
        if n_run and args.pictures > 0 else "no pictures"
    print(result["pictures"])
    path.write_text(json.dumps(_jsonable(result), indent=1))
    return result


def _batch_sizes(text: str | int) -> list[int]:
    try:
        sizes = [int(b) for b in str(text).split(",") if b.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise SystemExit(f"--batch-sweep: positive trial counts, comma separated; got {text!r}")
    return sizes


def benchmark(args: argparse.Namespace) -> dict:
    """MJX trials/s at each ``--batch-sweep`` size (compile excluded) in one padded layout,
    and at the largest size grouped by layout (``--layout-groups`` > 1), vs CPU MuJoCo on
    all cores with the same trials and the same verdict. ``--baseline-set`` (the settings
    before a change) and each ``--compare`` run another trial configuration on the same
    trials at the first size, beside it; ``--profile-step`` splits one step into stages."""
    import jax
    from sim import trial_bench as tb
    t_start = time.perf_counter()

    def at() -> str:    # wall clock since the start: where a long call's time went
        return f"[{time.perf_counter() - t_start:.0f} s]"

    configs = {"new": apply_overrides(tr.default_config(), args.set)}
    sets = {"new": list(args.set)}
    if args.baseline_set:
        configs["baseline"] = apply_overrides(tr.default_config(), args.baseline_set)
        sets["baseline"] = list(args.baseline_set)
    for k, text in enumerate(args.compare, start=1):
        sets[f"compare{k}"] = [x for x in text.split(",") if x.strip()]
        configs[f"compare{k}"] = apply_overrides(tr.default_config(), sets[f"compare{k}"])
    sizes = _batch_sizes(args.batch_sweep or args.batch)
    rng = np.random.default_rng(args.seed)
    root = Path(args.data) if args.data else default_data_root(args.scenes)
    images = td.discover_images(root, None if args.split == "all" else args.split)
    pool = GroundTruthSource(args).requests(images, 0, rng)
    if not pool:
        raise SystemExit(f"{root}: no ground-truth grasps to benchmark with")
    # one draw: every batch size takes the first trials of it, so a smaller batch is a subset
    order = rng.choice(len(pool), max(sizes), replace=len(pool) < max(sizes))
    print(f"{len(images)} images, {len(pool):,} ground-truth trials to draw from {at()}", flush=True)
    on_cpu = jax.default_backend() == "cpu"
    cache_dir = tr.use_compile_cache(args.compile_cache)
    cached_before = _count_files(cache_dir)
    k_groups = 4 if args.layout_groups is None else args.layout_groups
    procs = args.cpu_procs if args.cpu_procs is not None else (os.cpu_count() or 1)
    n_cpu = args.cpu_trials or 48 * max(procs, 1)
    runs, rows, profile = [], {}, None
    for cname, cfg in configs.items():
        print(f"[{cname}] {describe_trial(cfg)} {at()}", flush=True)
        builder = td.TrialBuilder(cfg)
        modes = [(b, 1) for b in (sizes if cname == "new" else sizes[:1])]
        if cname == "new" and k_groups > 1:
            modes.append((max(sizes), k_groups))
        for b, k in modes:
            t_build = time.perf_counter()
            groups = builder.build_groups([pool[i] for i in order[:b]], k)
            t_build = time.perf_counter() - t_build
            if all(g.batch is None for g in groups):
                raise SystemExit("every benchmark request was skipped: " + groups[0].records[0].skipped)
            t = tb.time_groups(groups, cfg, max_chunk=CPU_MAX_CHUNK if on_cpu else None)
            run = {"config": cname, "batch": b, "layouts": k, "groups": groups, "cfg": cfg, **t}
            runs.append(run)
            print(f"  MJX, batch {b:,}, {describe_groups(groups)}: {t['trials_per_s']:,.0f} trials/s "
                  f"(compile + first call {t['first_call_s']:.1f} s; trials built in {t_build:.1f} s) {at()}", flush=True)
        if cname == "new" and args.profile_step:
            # before any CPU cross-check: a call cut off at its limit still has the profile
            profile = _step_profile(tb, next(r for r in runs if r["config"] == "new" and r["layouts"] == 1))
            print(f"{profile_line(profile) if 'ms' in profile else 'step profile failed: ' + profile['error']} {at()}",
                  flush=True)
        rows[cname] = _benchmark_row(cname, cfg, sets[cname], [r for r in runs if r["config"] == cname],
                                     n_cpu, np.random.default_rng(args.seed + 1), procs)
        r = rows[cname]
        print(f"  CPU MuJoCo, {procs} processes: {r['cpu_trials_per_s']:,.0f} trials/s on {r['cpu_trials']} of the "
              f"same trials ({r['cpu_check_wall_s']:.0f} s with start-up) -> ratio {r['ratio']:.1f}x; agreement {100 * r['agreement']:.1f} %; MJX success "
              f"{100 * (r['success_rate_mjx'] or 0):.1f} %, {r['unstable_mjx']} of {r['trials_mjx']:,} unstable "
              f"{at()}", flush=True)
    dev = jax.local_devices()[0]
    summary = {"device": f"{len(jax.local_devices())} x {getattr(dev, 'device_kind', dev.platform)}",
               "data": str(root), "compile_cache": cache_dir, "compile_cache_files_before": cached_before,
               "runs": rows, "step_profile_ms": profile}
    print(benchmark_table(summary), flush=True)
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    path = outdir / "sim_benchmark.json"
    path.write_text(json.dumps(_jsonable(summary), indent=1))
    print(f"wrote {path}")
    return summary


def _step_profile(tb, run: dict) -> dict:
    """``{"batch", "ms"}`` of one step of ``run``'s first group split into stages, or
    ``{"error"}``: the profile is a diagnostic, so a failure keeps the table."""
    g = next(g for g in run["groups"] if g.batch is not None)
    try:
        return {"batch": len(g.batch), "ms": tb.step_profile(g, run["cfg"])}
    except Exception as e:  # noqa: BLE001
        return {"error": f"{type(e).__name__}: {e}"}


def _benchmark_row(cname: str, cfg: tr.TrialConfig, sets: list[str], mine: list[dict], n_cpu: int,
                   rng: np.random.Generator, procs: int) -> dict:
    """One configuration's column: its best MJX run, cross-checked in CPU MuJoCo."""
    from sim import trial_bench as tb
    best = max(mine, key=lambda r: r["trials_per_s"])
    t0 = time.perf_counter()
    agree = cross_check(best["groups"], best["outs"], cfg, n_cpu, rng, procs)
    check_wall_s = time.perf_counter() - t0     # with the processes' start and compiles
    outs = [o for o in best["outs"] if o is not None]
    success = np.concatenate([o["success"][~o["unstable"]] for o in outs])
    return {
        "trial": describe_trial(cfg), "set": sets,
        "mjx_trials_per_s": best["trials_per_s"], "best_batch": best["batch"], "best_layouts": best["layouts"],
        "mjx_compile_and_first_call_s": mine[0]["first_call_s"],
        "mjx_by_run": [{"batch": r["batch"], "layouts": r["layouts"], "trials_per_s": r["trials_per_s"],
                        "first_call_s": r["first_call_s"], "groups": describe_groups(r["groups"])} for r in mine],
        "cpu_trials_per_s": agree["cpu_trials_per_s"], "cpu_processes": procs, "cpu_trials": agree["trials"],
        "cpu_check_wall_s": check_wall_s,
        "ratio": best["trials_per_s"] / agree["cpu_trials_per_s"], "agreement": agree["agreement"],
        "disagreements": agree["disagreements"][:20],
        "success_rate_mjx": float(np.mean(success)) if len(success) else None,
        "unstable_mjx": int(sum(o["unstable"].sum() for o in outs)),
        "trials_mjx": int(sum(len(o["success"]) for o in outs)),
        "collision_pairs": tb.collision_pairs(best["groups"][0].variants[0].model)}


def benchmark_table(summary: dict) -> str:
    """The issue's target table (one column per configuration) and the step profile."""
    runs = summary["runs"]
    names = list(runs)
    pct = lambda v: "-" if v is None else f"{100 * v:.1f} %"
    lines = [f"MJX trial benchmark on {summary['device']} (compile cache {summary['compile_cache']}, "
             f"{summary['compile_cache_files_before']} files before this run)",
             "| | " + " | ".join(names) + " | target |", "|---|" + "---|" * (len(names) + 1)]
    rows = [("MJX trials/s (ground-truth trials of the data)",
             lambda r: f"{r['mjx_trials_per_s']:,.0f} (batch {r['best_batch']:,}, {r['best_layouts']} layout(s))",
             ">= 10,000"),
            ("CPU MuJoCo trials/s, same trials", lambda r: f"{r['cpu_trials_per_s']:,.0f} ({r['cpu_processes']} "
                                                          f"processes, {r['cpu_trials']} trials)", ""),
            ("ratio MJX / CPU MuJoCo", lambda r: f"{r['ratio']:.1f}x", ">= 10x"),
            ("MJX label quality (stable GT trials that lift)",
             lambda r: f"{pct(r['success_rate_mjx'])} ({r['unstable_mjx']} of {r['trials_mjx']:,} unstable)", ">= 95 %"),
            ("MJX-CPU agreement", lambda r: pct(r["agreement"]), ">= 95 %"),
            ("compile + first call", lambda r: f"{r['mjx_compile_and_first_call_s']:.1f} s", "report"),
            ("candidate geom pairs / contact rows", lambda r: f"{r['collision_pairs']['pairs']} / "
             + ", ".join(f"{n} of condim {c}" for c, n in r["collision_pairs"]["contacts"].items()), "")]
    for label, fn, target in rows:
        lines.append(f"| {label} | " + " | ".join(fn(runs[n]) for n in names) + f" | {target} |")
    for n in names:
        lines.append(f"[{n}] {runs[n]['trial']}" + (f"; --set {' '.join(runs[n]['set'])}" if runs[n]["set"] else ""))
        for r in runs[n]["mjx_by_run"]:
            lines.append(f"    batch {r['batch']:,}, {r['layouts']} layout(s): {r['trials_per_s']:,.0f} trials/s, "
                         f"first call {r['first_call_s']:.1f} s ({r['groups']})")
    prof = summary.get("step_profile_ms")
    if prof and "ms" in prof:
        lines.append(profile_line(prof))
    return "\n".join(lines)


def profile_line(prof: dict) -> str:
    """One line of :func:`sim.trial_bench.step_profile`'s stage times."""
    ms = prof["ms"]
    parts = [k for k in ms if k != "step"]
    return (f"one step of {prof['batch']:,} worlds: {ms['step']:.2f} ms; stages (each its own jit): "
            + ", ".join(f"{k} {ms[k]:.2f} ms ({100 * ms[k] / ms['step']:.0f} %)" for k in parts))


def _count_files(path: str) -> int:
    p = Path(path)
    return sum(1 for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0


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
    sys.exit(main())
