"""Write a synthetic dataset in the OCID-grasp layout (plus scene, part and 3D-grasp files).

    python -m sim.make_dataset --out DIR --scenes N --seed S [--workers K]
        [--views top,oblique] [--max-objects 8] [--width 640 --height 480]

Same seed, same files (scenes are seeded by ``(seed, index)``, independent of the
worker that draws them); re-running continues an interrupted run (each scene folder is
written under a temporary name and renamed when complete, finished ones are skipped).

Layout (everything :class:`jaxtog.data.ocid.OCIDGrasp` reads, then the extras)::

    DIR/class_names.txt                 line i = name of class id i (0 background)
    DIR/data_split/training_0.txt       image-wise split, "<sequence>,<image>" lines
    DIR/data_split/validation_0.txt     (80/20 by scene: both views of a scene together)
    DIR/data_split/objectwise_training_0.txt, objectwise_validation_0.txt
                                        object-wise split: scenes built only from train
                                        categories / only from held-out categories
    DIR/data_split/objectwise_categories.json   {"train": [...], "held_out": [...]}
    DIR/scenes/<index:06d>/             one sequence per scene, one image per view:
        rgb/<stem>.png                  stem = "<index:06d>_<view>", 640x480 RGB
        depth/<stem>.png                uint16 millimetres, 0 = no reading
        seg_mask_instances_combi/<stem>.png   uint8 instance id, 0 = table/background
        seg_mask_labeled_combi/<stem>.png     uint8 class id (class_names.txt)
        labels.txt                      class id of instance 1, 2, ... (comma separated)
        Annotations/<stem>.txt          every grasp rectangle (4 "x y" lines each)
        Annotations_per_class/<stem>/<class id>/<stem>.txt   the same, per class
        grasp_meta/<stem>.json          per rectangle of Annotations/<stem>.txt, in order:
                                        instance_id, class_id, category, part,
                                        affordances, rect (x, y, w, h, theta) and the
                                        3D grasp "world": centre (x, y at the jaws' middle,
                                        z = object top), axis (closing direction),
                                        opening, jaw, width (m), top_z, bottom_z, grasp_z
        parts/<stem>.png                uint16: instance_id * 32 + part index + 1 (0 none);
                                        part order = the scene JSON's parts list
        affordance/<stem>.png           uint16 bit mask: bit (k - 1) set where affordance
                                        id k (jaxtog.affordances) covers the pixel
        scene/<stem>.json               the scene spec (sim.scene.load_scene): objects,
                                        settled poses, geoms, lights, cameras; "camera" =
                                        this view's intrinsics K, world_T_cam, cam_T_world
    DIR/reference/database.json         OS-TOG database: one top-view reference image per
                                        category with object and affordance masks, tasks
    DIR/dataset.json                    generator settings, categories, counts
    DIR/COMPLETE                        written last

Object instances come from a pool of ``--instances`` seeded instances per category, so
the same objects recur across scenes as in OCID.

Work: each worker process draws runs of consecutive scenes (:func:`run_scenes`); a
scene's PNG/JSON files are encoded and written by the worker's writer thread while its
main thread settles, renders and labels the next scene. ``python -m sim.bench`` times
exactly this path.
"""
from __future__ import annotations

import argparse
import atexit
import dataclasses
import functools
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from jaxtog.affordances import AFFORDANCES
from jaxtog.data.io import DatasetError
from sim.dataset_config import DatasetConfig, instance_seed
from sim.json_values import read_json
from sim.label_images import (check_grasps, fit_to_mask, geom_luts, grasp_corners_blocks, part_code,
                              project_grasps, subsample, written_grasps)
from sim.labels import GripperParams, Grasps3D, object_grasps
from sim.objects import CATEGORIES, class_id, get_category
from sim.reference_db import write_reference_database
from sim.scene import SceneSpec, build_scene
from sim.scene_encoding import compact_json, depth_png_mm, png_bytes, rgb_png_bytes, round6, view_json

# Files and labels of this version; bump it when either changes: the default dataset
# cache is keyed on it, and an interrupted run only resumes into its own version.
VERSION = "2"


def split_categories(cfg: DatasetConfig) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(train, held-out) category names, fixed by GSMR-CNN's split rule (seed 10)."""
    return _split_categories(cfg.held_out_fraction)


@functools.lru_cache(maxsize=8)
def _split_categories(held_out_fraction: float) -> tuple[tuple[str, ...], tuple[str, ...]]:
    from jaxtog.data.ocid import object_wise_split
    train, test = object_wise_split(range(1, len(CATEGORIES) + 1), held_out_fraction, ignore=())
    return tuple(CATEGORIES[c - 1] for c in train), tuple(CATEGORIES[c - 1] for c in test)


def scene_plan(cfg: DatasetConfig, index: int) -> dict:
    """Which category pool and which image-wise split scene ``index`` belongs to."""
    rng = np.random.default_rng([cfg.seed, index, 424242])
    held = bool(rng.random() < cfg.objectwise_test_scenes)
    val = bool(rng.random() < cfg.validation_fraction)
    return {"pool": "held_out" if held else "train", "split": "validation" if val else "training"}


def sequence_name(index: int) -> str:
    return f"scenes/{index:06d}"


# --------------------------------------------------------------------------- one scene
class _StageClock:
    """Wall and CPU (this thread's) seconds per stage, summed over calls."""

    def __init__(self, names):
        self.wall = dict.fromkeys(names, 0.0)
        self.cpu = dict.fromkeys(names, 0.0)
        self._t = None

    def start(self):
        self._t = (time.perf_counter(), time.thread_time())

    def stop(self, name):
        w, c = self._t
        self.wall[name] += time.perf_counter() - w
        self.cpu[name] += time.thread_time() - c


@dataclasses.dataclass
class DrawnScene:
    """A settled, rendered and labelled scene, before encoding (see :func:`draw_scene`)."""

    index: int
    spec: SceneSpec
    views: dict                 # view name -> sim.render.ViewRender
    labelled: dict              # view name -> (grasps [G, 5], meta list)
    luts: tuple                 # per-geom instance, class, part and affordance tables
    inst_maps: dict             # view name -> [H, W] uint8 instance ids
    part_maps: dict             # view name -> [H, W] uint16 part codes


def draw_scene(cfg: DatasetConfig, index: int, renderer, gripper: GripperParams = GripperParams()):
    """Build, settle, render and label scene ``index``: ``(DrawnScene, stats)``.

    ``stats`` has counts and per-stage wall (``times``) and CPU (``cpu_times``, this
    thread only: GL driver threads excluded) seconds. Retries with the next attempt seed
    when no object stays on the table or a view ends up without any labelled grasp.
    """
    from sim.render import compile_scene
    plan = scene_plan(cfg, index)
    train, held = split_categories(cfg)
    pool = held if plan["pool"] == "held_out" else train
    clock = _StageClock(("settle", "render", "labels"))
    for attempt in range(8):
        rng = np.random.default_rng([cfg.seed, index, attempt])
        clock.start()
        spec, st = build_scene(rng, pool, cfg.scene_config(),
                               instance_seeds=lambda c, r: instance_seed(cfg, c, int(r.integers(cfg.instances))),
                               scene_index=index, seed=cfg.seed)
        clock.stop("settle")
        if not spec.objects:
            continue
        clock.start()
        model, data = compile_scene(spec)
        renderer.load(model, spec)
        views = {v: renderer.render(data, v) for v in cfg.views}
        clock.stop("render")
        clock.start()
        luts = geom_luts(model, spec)
        inst_maps = {v: vr.lookup(luts[0]) for v, vr in views.items()}
        part_maps = {v: vr.lookup(luts[2]) for v, vr in views.items()}
        label_rng = np.random.default_rng([cfg.seed, index, attempt, 7])
        grasps3d = [object_grasps(o.world_geoms(), np.asarray(o.geom_parts()), o.instance_id, label_rng, gripper)
                    for o in spec.objects]
        labelled = {v: _label_view(spec, v, inst_maps[v], part_maps[v], grasps3d, label_rng, cfg, gripper)
                    for v in cfg.views}
        clock.stop("labels")
        if all(len(lv[0]) for lv in labelled.values()):
            break
    else:
        raise RuntimeError(f"scene {index}: no attempt gave labelled grasps in every view")
    stats = {"index": index, "objects": len(spec.objects), "attempts": attempt + 1,
             "grasps": sum(len(lv[0]) for lv in labelled.values()), "settle_steps": st["settle_steps"],
             "times": clock.wall, "cpu_times": clock.cpu}
    return DrawnScene(index, spec, views, labelled, luts, inst_maps, part_maps), stats


def encode_scene(cfg: DatasetConfig, scene: DrawnScene) -> dict[str, bytes]:
    """The files of a drawn scene: path relative to its sequence folder -> bytes."""
    return _encode(cfg, scene.index, scene.spec, scene.views, scene.labelled, scene.luts, scene.inst_maps,
                   scene.part_maps)


def render_scene(cfg: DatasetConfig, index: int, renderer, gripper: GripperParams = GripperParams()):
    """Draw and encode scene ``index``: ``(files, stats)`` (see :func:`draw_scene`);
    ``files`` maps paths relative to the sequence folder to bytes."""
    scene, stats = draw_scene(cfg, index, renderer, gripper)
    clock = _StageClock(("encode",))
    clock.start()
    files = encode_scene(cfg, scene)
    clock.stop("encode")
    stats["times"].update(clock.wall)
    stats["cpu_times"].update(clock.cpu)
    return files, stats


def _label_view(spec, view, inst_map, part_map, grasps3d, rng, cfg, gripper):
    """Honest image grasps of one view: ``(grasps [G, 5], meta list)`` in file order.

    Every object's grasps are projected and checked together; those whose jaws land on
    the object's visible sides are fitted to the mask of their part (``part_map``, codes
    as in :func:`part_code`) and checked again against the instances.
    """
    cam = spec.cameras[view]
    objs = [g3 for g3 in grasps3d if len(g3)]
    if not objs:
        return np.zeros((0, 5), np.float64), []
    every = Grasps3D(-1, *(np.concatenate([getattr(g3, f.name) for g3 in objs])
                            for f in dataclasses.fields(Grasps3D)[1:]))
    counts = [len(g3) for g3 in objs]
    starts = np.concatenate([[0], np.cumsum(counts)])
    tid = np.repeat([g3.instance_id for g3 in objs], counts)
    g2 = project_grasps(every, cam)
    ok = check_grasps(g2, inst_map, tid)
    redo = np.nonzero(~ok)[0]
    if len(redo):           # jaws on the object's visible sides: fit to the mask, check again
        _, depth = cam.project(every.centre[redo])
        f_px = cam.K[0, 0] / np.maximum(depth, 1e-6)
        fitted = np.empty((len(redo), 5))
        for j in range(len(objs)):      # fit_to_mask's search reach is set per object
            sel = np.nonzero((redo >= starts[j]) & (redo < starts[j + 1]))[0]
            if len(sel):
                # The label's own part: walked on the whole object, a handle grasp grew over
                # the mug body beside it and was executed 10-36 mm off; now its jaw lands on
                # the body and the check drops it.
                codes = part_code(objs[j].instance_id, objs[j].part[redo[sel] - starts[j]])
                fitted[sel] = fit_to_mask(g2[redo[sel]], part_map, codes, gripper.margin * f_px[sel])
        fitted = written_grasps(fitted)
        good = check_grasps(fitted, inst_map, tid[redo]) & (fitted[:, 2] <= gripper.max_opening * f_px)
        g2[redo[good]] = fitted[good]
        ok[redo[good]] = True
    by_id = {o.instance_id: o for o in spec.objects}
    out_g, out_m = [], []
    for j, g3 in enumerate(objs):
        keep = np.nonzero(ok[starts[j]:starts[j + 1]])[0]
        keep = keep[subsample(len(keep), cfg.max_grasps_per_object, rng)]
        if len(keep) == 0:
            continue
        o = by_id[g3.instance_id]
        rows = g2[starts[j] + keep]
        out_g.append(rows)
        # Rounded per field over all kept grasps at once, then one dict per grasp.
        rect, centre, axis = round6(rows), round6(g3.centre[keep]), round6(g3.axis[keep])
        scalars = zip(*round6(np.stack([getattr(g3, f)[keep] for f in ("opening", "jaw", "width", "top_z",
                                                                       "bottom_z", "grasp_z")])))
        for i, (k, (opening, jaw, width, top_z, bottom_z, grasp_z)) in enumerate(zip(keep.tolist(), scalars)):
            part = o.parts[int(g3.part[k])]
            out_m.append({"instance_id": o.instance_id, "class_id": o.class_id, "category": o.category,
                          "part": part["name"], "affordances": list(part["affordances"]), "rect": rect[i],
                          "world": {"centre": centre[i], "axis": axis[i], "opening": opening, "jaw": jaw,
                                    "width": width, "top_z": top_z, "bottom_z": bottom_z, "grasp_z": grasp_z}})
    grasps = np.concatenate(out_g, 0) if out_g else np.zeros((0, 5), np.float64)
    return grasps, out_m


def _encode(cfg, index, spec, views, labelled, luts, inst_maps, part_maps):
    _, cls_lut, _, aff_lut = luts
    files: dict[str, bytes] = {}
    files["labels.txt"] = (",".join(str(o.class_id) for o in spec.objects) + "\n").encode()
    common = compact_json({k: v for k, v in spec.to_json().items() if k not in ("view", "camera")})
    for view, vr in views.items():
        stem = f"{index:06d}_{view}"
        files[f"rgb/{stem}.png"] = rgb_png_bytes(vr.rgb)
        files[f"depth/{stem}.png"] = png_bytes(depth_png_mm(vr.depth), "depth")
        for sub, img in (("seg_mask_instances_combi", inst_maps[view]),
                         ("seg_mask_labeled_combi", vr.lookup(cls_lut)),
                         ("parts", part_maps[view]), ("affordance", vr.lookup(aff_lut))):
            files[f"{sub}/{stem}.png"] = png_bytes(img, "label")
        grasps, meta = labelled[view]
        blocks = grasp_corners_blocks(grasps)          # formatted once, joined per class
        files[f"Annotations/{stem}.txt"] = "".join(blocks).encode()
        classes = [m["class_id"] for m in meta]
        for c in sorted(set(classes)):
            files[f"Annotations_per_class/{stem}/{c}/{stem}.txt"] = "".join(
                b for b, k in zip(blocks, classes) if k == c).encode()
        files[f"grasp_meta/{stem}.json"] = compact_json({"image": f"{stem}.png", "grasps": meta}).encode()
        files[f"scene/{stem}.json"] = view_json(common, spec, view).encode()
    return files


def write_sequence(out: Path, index: int, files: dict[str, bytes]) -> Path:
    """Write a scene's files under a temporary folder, then rename it into place."""
    final = out / sequence_name(index)
    tmp = final.parent / f".tmp-{index:06d}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    for rel, data in files.items():
        p = tmp / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    os.replace(tmp, final)
    return final


# --------------------------------------------------------------------------- workers
_RENDERER = None
_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _init_worker(width: int, height: int, pool_worker: bool = False) -> None:
    """One renderer per process (kept while the image size stays the same)."""
    global _RENDERER
    if pool_worker:
        # One busy process per core: no library thread pools on top (OpenCV's here,
        # BLAS's through _WORKER_ENV before numpy loaded).
        import cv2
        cv2.setNumThreads(1)
    if _RENDERER is not None and (_RENDERER.width, _RENDERER.height) == (width, height):
        return
    from sim.render import SceneRenderer
    first = _RENDERER is None
    if not first:
        _RENDERER.close()
    _RENDERER = SceneRenderer(width, height)
    if first:
        # after the context: EGL's own exit hook (registered by the first context) ends
        # the display, and a context freed after that fails in its __del__
        atexit.register(_close_renderer)


def _close_renderer() -> None:
    global _RENDERER
    if _RENDERER is not None:
        _RENDERER.close()
        _RENDERER = None


def _finish_scene(cfg: DatasetConfig, out: Path, scene: DrawnScene, stats: dict) -> dict:
    clock = _StageClock(("encode", "write"))
    clock.start()
    files = encode_scene(cfg, scene)
    clock.stop("encode")
    clock.start()
    write_sequence(out, scene.index, files)
    clock.stop("write")
    stats["times"].update(clock.wall)
    stats["cpu_times"].update(clock.cpu)
    return stats


def run_scenes(cfg: DatasetConfig, indices: Sequence[int], out: str | Path, renderer) -> list[dict]:
    """Draw and write scenes ``indices`` in order; returns their stats once all are on disk.

    Each scene is encoded and written in a background thread while the next one is
    settled, rendered and labelled (PNG/zlib, MuJoCo and file writes release the GIL).
    At most one scene waits to be written.
    """
    from concurrent.futures import ThreadPoolExecutor
    out = Path(out)
    stats: list[dict] = []
    pending = None
    with ThreadPoolExecutor(1, thread_name_prefix="sim-writer") as writer:
        try:
            for i in indices:
                scene, st = draw_scene(cfg, i, renderer)
                if pending is not None:
                    stats.append(pending.result())
                pending = writer.submit(_finish_scene, cfg, out, scene, st)
        finally:
            if pending is not None:
                stats.append(pending.result())
    return stats


def _work(args) -> list[dict]:
    cfg, indices, out = args
    return run_scenes(cfg, indices, out, _RENDERER)


def scene_chunks(todo: Sequence[int], workers: int, most: int = 8) -> list[list[int]]:
    """Runs of consecutive scenes, one task each: long enough to overlap drawing with
    writing, short enough (about 4 per worker at least) to spread evenly."""
    n = max(1, min(most, len(todo) // max(1, 4 * workers)))
    return [list(todo[i:i + n]) for i in range(0, len(todo), n)]


def worker_pool(workers: int, cfg: DatasetConfig):
    """A spawn pool of ``workers`` processes, each with its renderer and single-threaded
    libraries (the environment is set only while the processes start)."""
    import multiprocessing as mp
    saved = {k: os.environ.get(k) for k in _WORKER_ENV}
    for k, v in _WORKER_ENV.items():
        os.environ.setdefault(k, v)
    try:
        pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker,
                                            initargs=(cfg.width, cfg.height, True))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return pool


def generate(out: str | Path, cfg: DatasetConfig, workers: int = 1, progress: bool = True,
             reference: bool = True) -> dict:
    """Write (or finish) the dataset ``cfg`` under ``out``; returns a summary dict."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "dataset.json"
    if meta_path.is_file():
        held = read_json(meta_path, "dataset.json")
        if not isinstance(held, dict):
            raise DatasetError(f"{meta_path}: not a dataset.json object")
        if held.get("version") != VERSION:
            raise DatasetError(f"{out} holds a dataset of version {held.get('version')!r} ({meta_path}); this "
                             f"code writes version {VERSION!r}: use another --out")
        old = held.get("config")
        if old != cfg.to_json():
            raise DatasetError(f"{out} holds a dataset made with other settings ({meta_path}: {old}); "
                             f"use another --out or the same settings ({cfg.to_json()})")
    _write_meta(out, cfg, complete=False)
    (out / "scenes").mkdir(exist_ok=True)
    for stale in (out / "scenes").glob(".tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    todo = [i for i in range(cfg.scenes) if not (out / sequence_name(i)).is_dir()]
    stats: list[dict] = []
    t0 = time.perf_counter()
    bar = _bar(len(todo), progress, initial=cfg.scenes - len(todo), total=cfg.scenes)
    try:
        tasks = [(cfg, chunk, str(out)) for chunk in scene_chunks(todo, workers)]
        if workers <= 1:
            _init_worker(cfg.width, cfg.height)
            for task in tasks:
                stats += _work(task)
                bar.update(len(task[1]))
        else:
            with worker_pool(workers, cfg) as pool:
                for st in pool.imap_unordered(_work, tasks, chunksize=1):
                    stats += st
                    bar.update(len(st))
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    if reference and not (out / "reference" / "database.json").is_file():
        _init_worker(cfg.width, cfg.height)
        write_reference_database(out, cfg, _RENDERER)
    write_splits(out, cfg)
    _write_meta(out, cfg, complete=True)
    (out / "COMPLETE").write_text(f"{cfg.scenes} scenes\n")
    return {"generated": len(stats), "seconds": elapsed, "stats": stats}


def _bar(n, progress, initial, total):
    class _Null:
        def update(self, k):
            pass

        def close(self):
            pass
    if not progress:
        return _Null()
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit="scene", desc="sim scenes")


def _write_meta(out: Path, cfg: DatasetConfig, complete: bool) -> None:
    from jaxtog.data.ocid import write_class_names
    train, held = split_categories(cfg)
    write_class_names(out, ("background",) + CATEGORIES)
    meta = {"format": "jaxtog-synthetic", "version": VERSION, "config": cfg.to_json(),
            "categories": [{"id": class_id(c), "name": c, "affordances": list(get_category(c).affordances)}
                           for c in CATEGORIES],
            "objectwise": {"train": list(train), "held_out": list(held)},
            "affordances": list(AFFORDANCES), "complete": complete}
    (out / "dataset.json").write_text(json.dumps(meta, indent=1))


def write_splits(out: Path, cfg: DatasetConfig) -> None:
    """Image-wise and object-wise split files over every scene of ``cfg``."""
    lines = {"training_0": [], "validation_0": [], "objectwise_training_0": [], "objectwise_validation_0": []}
    for i in range(cfg.scenes):
        plan = scene_plan(cfg, i)
        for v in cfg.views:
            item = f"{sequence_name(i)},{i:06d}_{v}.png"
            lines[f"{plan['split']}_0"].append(item)
            lines["objectwise_validation_0" if plan["pool"] == "held_out" else "objectwise_training_0"].append(item)
    d = out / "data_split"
    d.mkdir(exist_ok=True)
    for name, items in lines.items():
        (d / f"{name}.txt").write_text("".join(f"{x}\n" for x in items))
    train, held = split_categories(cfg)
    (d / "objectwise_categories.json").write_text(json.dumps(
        {"train": list(train), "held_out": list(held),
         "train_ids": [class_id(c) for c in train], "held_out_ids": [class_id(c) for c in held]}, indent=1))


# --------------------------------------------------------------------------- CLI
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m sim.make_dataset", description=__doc__.split("\n")[0])
    ap.add_argument("--out", help="dataset folder (created; continued if present)")
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)))
    ap.add_argument("--views", default="top,oblique", help="comma list of top, oblique")
    ap.add_argument("--max-objects", type=int, default=8)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--instances", type=int, default=16, help="seeded instances per category")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--sheet", default=None, help="after writing, draw a contact sheet PNG here")
    ap.add_argument("--benchmark", action="store_true", help=argparse.SUPPRESS)   # moved: see main
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    a = parse_args(argv)
    views = tuple(v.strip() for v in a.views.split(",") if v.strip())
    try:
        cfg = DatasetConfig(scenes=a.scenes, seed=a.seed, views=views, max_objects=a.max_objects,
                            width=a.width, height=a.height, instances=a.instances)
    except ValueError as e:
        print(f"python -m sim.make_dataset: {e}", file=sys.stderr)
        return 2
    if a.benchmark:     # the benchmark has one entry point; say which, do not run it from here
        print(f"python -m sim.make_dataset: --benchmark moved; run: python -m sim.bench --scenes {a.scenes} "
              f"--workers {a.workers} --views {a.views} --max-objects {a.max_objects} --width {a.width} "
              f"--height {a.height}", file=sys.stderr)
        return 2
    if not a.out:
        print("python -m sim.make_dataset: --out DIR is required", file=sys.stderr)
        return 2
    try:
        res = generate(a.out, cfg, workers=a.workers, progress=not a.no_progress)
    except DatasetError as e:       # another version or other settings in --out, a broken dataset.json
        print(f"python -m sim.make_dataset: {e}", file=sys.stderr)
        return 2
    print(f"wrote {res['generated']} scenes to {a.out} in {res['seconds']:.1f} s "
          f"({cfg.scenes} total, views {','.join(views)})")
    if a.sheet:
        from sim.contact_sheet import contact_sheet
        print(f"contact sheet: {contact_sheet(a.out, a.sheet)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
