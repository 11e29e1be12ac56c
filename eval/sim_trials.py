"""Simulated grasp trials in MJX: label quality (ground truth) or the Table III layout (GSMR-CNN).

    python -m eval.sim_trials --grasps gt   [--data DIR] --trials 2000
    python -m eval.sim_trials --grasps gsmr --workdir runs/gsmr [--data DIR] --trials 500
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

from eval.sim_sources import GRASP_SOURCES, GroundTruthSource
from sim import trial_data as td
from sim import trials as tr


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
