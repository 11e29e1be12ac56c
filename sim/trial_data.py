"""From a synthetic dataset (the OCID-grasp layout of :mod:`sim.make_dataset`) to trials.

* :func:`discover_images` lists the images of a split with the paths of their files;
* :func:`read_labels` reads one image's ground-truth rectangles with their
  ``grasp_meta`` records (instance, part, affordances, the 3D grasp);
* :class:`TrialBuilder` turns requests "grasp this object of this image with this image
  grasp" into compiled world variants and a :class:`sim.trials.TrialBatch`, reading the
  scene JSON (settled poses, geoms, camera) and the depth image.

World per trial (:class:`BuildOptions`): by default the target object alone on the table
in its settled pose; ``clutter = K`` adds the K nearest other objects of the scene. A
target that rests on another object (its lowest point above the table) cannot stand
alone: such requests are skipped with a reason unless clutter holds its neighbours.

Reading follows the rule of :mod:`jaxtog.data.io`: a file that cannot be read raises a
:class:`~jaxtog.data.io.DatasetError` naming it; a label that is wrong is left out and
counted (:func:`read_labels`); nothing non-finite, non-positive or absurd reaches a trial
batch (the scene JSON is checked by :func:`sim.scene.load_scene`, every world grasp by
:func:`world_grasp_fault`).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from jaxtog.data.io import (DatasetError, MissingFileError, check_size, read_depth_mm, read_rectangles, require_file,
                            text_lines)
from jaxtog.data.schema import SkipCounter, grasp_faults
from jaxtog.geometry import corners_to_grasp
from sim import grasp_pose as gp
from sim import json_values as jv
from sim import trial_world as tw
from sim import trials as tr
from sim.scene import load_scene

TABLE_Z = 0.0                     # the synthetic world's table top (sim.scene)
SUPPORTED_TOL = 0.006             # lowest point this far above the table = resting on others


@dataclasses.dataclass(frozen=True)
class ImageRecord:
    """One image of the dataset: its sequence folder and stem."""

    seq: Path
    stem: str

    def path(self, sub: str, ext: str) -> Path:
        return self.seq / sub / f"{self.stem}.{ext}"

    @property
    def key(self) -> str:
        return f"{self.seq.name}/{self.stem}"


def discover_images(root: str | Path, split: str | None = None) -> list[ImageRecord]:
    """Images listed in ``root/data_split/<split>.txt`` (``"<sequence>,<image>"`` lines), or
    every ``scenes/*/Annotations/*.txt`` when ``split`` is None. A listed image without its
    rectangle file raises naming the file and the split entry."""
    from jaxtog.data.ocid import read_split
    root = Path(root)
    if split is None:
        anns = sorted(root.glob("scenes/*/Annotations/*.txt"))
        if not anns:
            raise DatasetError(f"{root}: no scenes/*/Annotations/*.txt (not a sim.make_dataset folder?)")
        return [ImageRecord(a.parent.parent, a.stem) for a in anns]
    path = require_file(root / "data_split" / f"{split}.txt", "split file")
    out = []
    for seq, name in read_split(path):
        img = ImageRecord(root / seq, Path(name).stem)
        try:
            require_file(img.path("Annotations", "txt"), "rectangle file")
        except MissingFileError as e:
            raise MissingFileError(f"{e} (entry '{seq},{name}' of {path})") from None
        out.append(img)
    return out


# Reasons a grasp_meta record (and its rectangle) is left out of the trials.
SKIP_LABEL_RECORD = "grasp_meta record malformed or out of range"


def _checked_label(m: Any, where: str) -> dict:
    """A grasp_meta record whose values can go into a trial, or BadValue naming the field."""
    jv.integer(jv.field(m, "instance_id", where), f"{where}.instance_id", 1, 255)
    for key in ("category", "part"):
        if key in m:
            jv.text(m[key], f"{where}.{key}")
    affordances = m.get("affordances", [])
    if not isinstance(affordances, list):
        raise jv.BadValue(f"{where}.affordances must be a list of names")
    for k, a in enumerate(affordances):
        jv.text(a, f"{where}.affordances[{k}]")
    w = m.get("world")
    if w is not None:
        ww = f"{where}.world"
        jv.numbers(jv.field(w, "centre", ww), 3, f"{ww}.centre")
        ax = jv.numbers(jv.field(w, "axis", ww), (2, 3), f"{ww}.axis", -2.0, 2.0)
        if math.hypot(ax[0], ax[1]) < 1e-6:
            raise jv.BadValue(f"{ww}.axis has no direction in the table plane")
        for key in ("opening", "jaw"):
            jv.number(jv.field(w, key, ww), f"{ww}.{key}", hi=1.0, positive=True)
        for key in ("width", "top_z", "bottom_z", "grasp_z"):
            if key in w:
                jv.number(w[key], f"{ww}.{key}")
    return m


def read_labels(img: ImageRecord, skips: SkipCounter | None = None) -> tuple[np.ndarray, list[dict]]:
    """``([R, 5] image grasps, R grasp_meta records)`` of one image, in file order.

    Files that cannot be read, or whose rectangle and record counts differ, raise a
    DatasetError naming them. A rectangle that is NaN, not positive-sized or far outside
    the image (:func:`jaxtog.data.schema.grasp_faults`, image size from the view's camera
    in the scene JSON), or whose record is malformed (:func:`_checked_label`: instance id,
    finite 3D grasp with positive opening and jaw), is left out with its record and
    counted in ``skips``.
    """
    ann = img.path("Annotations", "txt")
    meta_path = img.path("grasp_meta", "json")
    meta = jv.read_json(meta_path, "grasp_meta file")
    if not isinstance(meta, dict) or not isinstance(meta.get("grasps"), list):
        raise DatasetError(f"{meta_path}: not a grasp_meta file with a 'grasps' list")
    meta = meta["grasps"]
    rows = text_lines(ann, "rectangle file")
    corners, starts = read_rectangles(ann, skips)
    n_rect = len(rows) // 4
    if n_rect != len(meta):
        raise DatasetError(f"{ann}: {n_rect} rectangles but {meta_path} describes {len(meta)}")
    cam = load_scene(require_file(img.path("scene", "json"), "scene file")).camera
    if cam is None:
        raise DatasetError(f"{img.path('scene', 'json')}: no 'camera' for this view")
    index = {rows[4 * k][0]: k for k in range(n_rect)}      # first line of a rectangle -> its record
    with np.errstate(over="ignore", invalid="ignore"):    # huge corners: judged by grasp_faults
        grasps = corners_to_grasp(corners).astype(np.float64)
        faults = grasp_faults(grasps, (cam.height, cam.width))
    keep, records = [], []
    for i, (line, fault) in enumerate(zip(starts, faults)):
        where = f"{ann}:{line}"
        if fault:
            if skips is not None:
                skips.skip(fault, where)
            continue
        k = index[line]
        try:
            records.append(_checked_label(meta[k], f"{meta_path} grasps[{k}]"))
        except jv.BadValue as e:
            if skips is not None:
                skips.skip(SKIP_LABEL_RECORD, str(e))
            continue
        keep.append(i)
    return grasps[keep].reshape(-1, 5), records


def label_world_grasp(record: dict) -> gp.WorldGrasp | None:
    """The 3D grasp of a (checked) grasp_meta record, or None if it has none."""
    w = record.get("world")
    if not w:
        return None
    ax = w["axis"]
    return gp.WorldGrasp(np.asarray(w["centre"], np.float64), math.atan2(ax[1], ax[0]),
                         float(w["opening"]), float(w["jaw"]))


def world_grasp_fault(w: gp.WorldGrasp) -> str:
    """Why a world grasp cannot be executed ("" when it can): non-finite, opening or jaw
    not positive, or beyond :data:`sim.json_values.MAX_WORLD_M` of the table's centre."""
    vals = np.array([*np.ravel(w.pos), w.angle, w.opening, w.jaw], np.float64)
    if vals.shape != (6,) or not np.isfinite(vals).all():
        return "world grasp is not finite"
    if w.opening <= 0 or w.jaw <= 0:
        return "world grasp opening or jaw is not positive"
    if np.abs(vals[:3]).max() > jv.MAX_WORLD_M:
        return f"world grasp more than {jv.MAX_WORLD_M:g} m from the table centre"
    return ""


@dataclasses.dataclass(frozen=True)
class TrialRequest:
    """Grasp object ``target`` (instance id) of ``image`` with image grasp ``grasp [5]``.

    ``world``: a :class:`sim.grasp_pose.WorldGrasp` to use instead of mapping ``grasp``
    through the depth image (ground-truth 3D grasps). ``info``: free-form, copied into
    the trial's record (the source's bookkeeping: label index, detection score ...).
    """

    image: ImageRecord
    target: int
    grasp: np.ndarray | None
    world: gp.WorldGrasp | None = None
    info: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class BuildOptions:
    clutter: int = 0                 # other objects of the scene in the world (nearest first)
    layout: tw.SlotLayout = tw.SlotLayout(1, 12, 6, 2)   # grown if an object needs more


def scene_objects(spec) -> dict[int, tw.TrialObject]:
    """``{instance_id: TrialObject}`` of a :class:`sim.scene.SceneSpec`."""
    out = {}
    for o in spec.objects:
        geoms = []
        for p in o.parts:
            for g in p["geoms"]:
                fr = g.get("friction")
                geoms.append(tw.Primitive(
                    type=g["type"], size=tuple(float(v) for v in g["size"]),
                    pos=tuple(float(v) for v in g["pos"]), quat=tuple(float(v) for v in g["quat"]),
                    part=p["name"], affordances=tuple(p.get("affordances", ())),
                    density=float(g.get("density", 1000.0)),
                    friction=None if fr is None else tuple(float(v) for v in fr),
                    rgba=tuple(float(v) for v in g.get("rgba", (0.7, 0.7, 0.7, 1.0)))))
        out[int(o.instance_id)] = tw.TrialObject(f"obj{o.instance_id}", o.category,
                                                 tuple(float(v) for v in o.pos),
                                                 tuple(float(v) for v in o.quat), tuple(geoms))
    return out


def object_bottom_z(obj: tw.TrialObject) -> float:
    """Lowest point of an object's primitives (world z)."""
    return tw.object_z_range(obj)[0]


def _needed_layout(objs: Sequence[tw.TrialObject], base: tw.SlotLayout, max_objects: int) -> tw.SlotLayout:
    need = {t: max([sum(g.type == t for g in o.geoms) for o in objs] + [base.count(t)])
            for t in tw.GEOM_TYPES}
    return tw.SlotLayout(max_objects, need["box"], need["capsule"], need["sphere"])


def layout_cost(layout: tw.SlotLayout) -> float:
    """Relative MJX cost per step of a slot layout. MJX computes every candidate pair of
    every slot, parked or not: each box slot meets both pads with the costly box-box test.
    Weights from CPU MJX timings (12/6/2 slots: 3.4x the time of 4/4/2)."""
    per_object = 3.0 * layout.boxes + 1.5 * layout.capsules + 0.5 * layout.spheres
    return 4.0 + layout.max_objects * per_object


def _union(a: tw.SlotLayout, b: tw.SlotLayout) -> tw.SlotLayout:
    return tw.SlotLayout(max(a.max_objects, b.max_objects), max(a.boxes, b.boxes),
                         max(a.capsules, b.capsules), max(a.spheres, b.spheres))


def bucket_layouts(needs: dict[tw.SlotLayout, int], max_groups: int) -> dict[tw.SlotLayout, tw.SlotLayout]:
    """``{needed layout: trials}`` -> ``{needed layout: compiled layout}`` with at most
    ``max_groups`` compiled layouts: greedily merge the two groups whose union adds the
    least total cost (trials x :func:`layout_cost`). Each compiled layout is one jit."""
    groups = {k: (k, n) for k, n in needs.items()}           # key -> (layout, trials)
    members = {k: [k] for k in needs}
    while len(groups) > max(1, max_groups):
        keys = list(groups)
        best = None
        for i, a in enumerate(keys):
            for b in keys[i + 1:]:
                (la, na), (lb, nb) = groups[a], groups[b]
                u = _union(la, lb)
                extra = (na + nb) * layout_cost(u) - na * layout_cost(la) - nb * layout_cost(lb)
                if best is None or extra < best[0]:
                    best = (extra, a, b, u)
        _, a, b, u = best
        groups[a] = (u, groups[a][1] + groups.pop(b)[1])
        members[a] += members.pop(b)
    return {m: groups[k][0] for k, ms in members.items() for m in ms}


@dataclasses.dataclass
class TrialGroup:
    """Trials that share one compiled slot layout (one MJX jit).

    ``requests[i]`` is the index, in the list given to :meth:`TrialBuilder.build_groups`,
    of ``records[i]``; ``batch`` rows follow the records that were not skipped.
    """

    layout: tw.SlotLayout
    requests: list[int]
    variants: list[tw.Variant]
    batch: "tr.TrialBatch | None"
    records: list["TrialRecord"]


@dataclasses.dataclass
class TrialRecord:
    """One requested trial: what it is, and why it was skipped (if it was)."""

    request: TrialRequest
    category: str = ""
    world: gp.WorldGrasp | None = None
    variant: int = -1
    skipped: str = ""


def _five(grasp) -> np.ndarray:
    """``[5]`` float64 of an image grasp; NaN (an invalid grasp, with its reason) if it has
    fewer than 5 numbers or is None."""
    g = np.asarray(grasp, np.float64).reshape(-1)[:5]
    return g if len(g) == 5 else np.full(5, np.nan)


class TrialBuilder:
    """Requests -> variants + :class:`TrialBatch`, caching scenes and compiled worlds."""

    def __init__(self, cfg: tr.TrialConfig, options: BuildOptions = BuildOptions()):
        self.cfg = cfg
        self.options = options
        self._scenes: dict[Path, Any] = {}
        self._objects: dict[Path, dict[int, tw.TrialObject]] = {}
        self._depth: dict[Path, np.ndarray] = {}
        self._worlds: dict[tuple[ImageRecord, int], tuple[list[tw.TrialObject], str]] = {}

    def scene(self, img: ImageRecord):
        p = img.path("scene", "json")
        if p not in self._scenes:
            self._scenes[p] = load_scene(require_file(p, "scene file"))
        return self._scenes[p]

    def objects(self, img: ImageRecord) -> dict[int, tw.TrialObject]:
        """:func:`scene_objects` of the image's scene (cached: many requests share a scene)."""
        p = img.path("scene", "json")
        if p not in self._objects:
            self._objects[p] = scene_objects(self.scene(img))
        return self._objects[p]

    def depth(self, img: ImageRecord) -> np.ndarray:
        p = img.path("depth", "png")
        if p not in self._depth:
            if len(self._depth) > 64:
                self._depth.clear()
            depth = read_depth_mm(p)
            cam = self.scene(img).camera
            if cam is not None:
                check_size(depth, (cam.height, cam.width), p, "depth image", img.path("scene", "json"))
            self._depth[p] = depth
        return self._depth[p]

    def world_grasp(self, req: TrialRequest) -> gp.WorldGrasp:
        """The request's world grasp (:meth:`world_grasps` of one)."""
        return self.world_grasps([req])[0]

    def world_grasps(self, requests: Sequence[TrialRequest]) -> list[gp.WorldGrasp]:
        """World grasps of the requests: their own ``world``, else their image grasps
        mapped through their view's depth (:func:`sim.grasp_pose.image_grasps_to_world`),
        one vectorised call per view -- per grasp it was most of a large build's time."""
        out: list[gp.WorldGrasp | None] = [r.world for r in requests]
        by_view: dict[Path, list[int]] = {}
        for n, r in enumerate(requests):
            if r.world is None:
                by_view.setdefault(r.image.path("scene", "json"), []).append(n)
        for where, idx in by_view.items():
            img = requests[idx[0]].image
            cam = self.scene(img).camera
            if cam is None:
                raise DatasetError(f"{where}: no 'camera' for this view")
            grasps = np.stack([_five(requests[n].grasp) for n in idx])
            for n, wg in zip(idx, gp.image_grasps_to_world(grasps, self.depth(img), cam.K, cam.world_T_cam,
                                                            table_z=TABLE_Z)):
                out[n] = wg
        return out

    def _world_objects(self, req: TrialRequest) -> tuple[list[tw.TrialObject], str]:
        """The objects of the request's trial world (target first, then its nearest
        ``options.clutter`` neighbours) or a reason to skip it; cached per (view, target):
        a benchmark asks for the same ones thousands of times."""
        key = (req.image, req.target)
        if key not in self._worlds:
            self._worlds[key] = self._find_world_objects(req)
        objs, why = self._worlds[key]
        return list(objs), why

    def _find_world_objects(self, req: TrialRequest) -> tuple[list[tw.TrialObject], str]:
        objs = self.objects(req.image)
        if req.target not in objs:
            return [], f"instance {req.target} is not in the scene"
        target = objs[req.target]
        others = sorted((o for i, o in objs.items() if i != req.target),
                        key=lambda o: float(np.linalg.norm(np.subtract(o.pos[:2], target.pos[:2]))))
        world = [target] + others[:self.options.clutter]
        if object_bottom_z(target) > TABLE_Z + SUPPORTED_TOL and len(world) < len(objs):
            return [], "target rests on another object (raise --clutter)"
        return world, ""

    def build_groups(self, requests: Sequence[TrialRequest], max_groups: int = 4) -> list[TrialGroup]:
        """Like :meth:`build`, but split by the slots each world needs into at most
        ``max_groups`` layouts (:func:`bucket_layouts`), so a knife's world is not padded
        to a bowl's twelve boxes. ``max_groups = 1``: one layout for all (:meth:`build`).
        Requests that will be skipped join the first group (they only keep their reason)."""
        if max_groups <= 1:
            variants, batch, records, layout = self.build(requests)
            return [TrialGroup(layout, list(range(len(requests))), variants, batch, records)]
        floor = dataclasses.replace(self.options.layout, boxes=0, capsules=0, spheres=0)
        need, layout_of = [], {}
        for req in requests:
            key = (req.image, req.target)       # one world per (view, target): its layout once
            if key not in layout_of:
                objs, why = self._world_objects(req)
                layout_of[key] = None if why else _needed_layout(objs, floor, 1 + self.options.clutter)
            need.append(layout_of[key])
        counts: dict[tw.SlotLayout, int] = {}
        for n in need:
            if n is not None:
                counts[n] = counts.get(n, 0) + 1
        if not counts:
            variants, batch, records, layout = self.build(requests)
            return [TrialGroup(layout, list(range(len(requests))), variants, batch, records)]
        bucket = bucket_layouts(counts, max_groups)
        order = sorted(set(bucket.values()), key=lambda l: -sum(n for k, n in counts.items() if bucket[k] == l))
        members: dict[tw.SlotLayout, list[int]] = {l: [] for l in order}
        for i, n in enumerate(need):
            members[bucket[n] if n is not None else order[0]].append(i)
        groups = []
        for layout in order:
            idx = members[layout]
            variants, batch, records, layout = self.build([requests[i] for i in idx], layout)
            groups.append(TrialGroup(layout, idx, variants, batch, records))
        return groups

    def build(self, requests: Sequence[TrialRequest], layout: tw.SlotLayout | None = None
              ) -> tuple[list[tw.Variant], tr.TrialBatch | None, list[TrialRecord], tw.SlotLayout]:
        """Compile the variants the requests need; skipped requests keep a reason.
        ``layout``: the smallest template (default ``options.layout``), grown if an object
        needs more slots."""
        records: list[TrialRecord] = []
        worlds: dict[tuple, list[tw.TrialObject]] = {}
        slot: dict[tuple, int] = {}
        placed: list[tuple[TrialRecord, list[tw.TrialObject]]] = []
        for req in requests:
            rec = TrialRecord(req)
            objs, why = self._world_objects(req)
            rec.category = objs[0].category if objs else ""
            if why:
                rec.skipped = why
            else:
                placed.append((rec, objs))
            records.append(rec)
        # in request order, as before: the variants' numbering does not depend on the batching
        for (rec, objs), world in zip(placed, self.world_grasps([r.request for r, _ in placed])):
            rec.world = world
            why = world_grasp_fault(world) if world.valid else world.reason
            if why:
                rec.skipped = why
            else:
                key = (rec.request.image, tuple(o.name for o in objs))
                if key not in worlds:
                    worlds[key], slot[key] = objs, len(slot)
                rec.variant = slot[key]
        all_objs = [o for objs in worlds.values() for o in objs]
        layout = _needed_layout(all_objs, layout or self.options.layout, 1 + self.options.clutter)
        cfg = dataclasses.replace(self.cfg, layout=layout)
        variants = [tw.compile_variant(objs, TABLE_Z, layout, cfg.gripper, cfg.physics)
                    for objs in worlds.values()]
        todo = [r for r in records if not r.skipped]
        if not todo:
            return variants, None, records, layout
        index = tw.world_index(variants[0].model, layout)
        tops = [max(tw.object_top_z(o) for o in v.objects if o is not None and o.category != "parked")
                for v in variants]
        trials = []
        for r in todo:
            cmd = tr.GraspCommand(tuple(r.world.pos), r.world.angle, r.world.opening)
            trials.append((r.variant, tr.make_plan(cmd, TABLE_Z, tops[r.variant], cfg)))
        batch = tr.build_batch(variants, trials, index)
        return variants, batch, records, layout


def part_names(variant: tw.Variant, target: int, slots: np.ndarray) -> list[tuple[str, tuple[str, ...]] | None]:
    """Part name and affordances behind touched geom slots (``-1`` = no touch -> None)."""
    parts = variant.slot_parts[target]
    return [None if s < 0 else parts[int(s)] for s in np.asarray(slots).reshape(-1)]
