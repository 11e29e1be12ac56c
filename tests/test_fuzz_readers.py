"""Seeded fuzz of every dataset reader: a broken file is a clear error, never a crash or a lie.

Each reader's fixture tree (tests/reader_fixtures.py, the trees its own tests read) is
written once; then, one at a time, a file of it is mutated -- truncated, bytes flipped,
a number replaced by a huge / negative / nan / inf / 30-digit / non-ASCII-digit value,
re-encoded (UTF-16, invalid UTF-8), JSON nested 50,000 deep or given wrong types, an
image / .npy / .mat rewritten with an empty mask, another size, dtype or channel count,
NaN / inf / negative depth, or the file deleted -- the reader runs, and the file is
restored. Every outcome must be one of

* a :class:`jaxtog.data.io.DatasetError` (or subclass) whose message names the mutated
  file (its last two path parts, e.g. ``rgb/result_a.png``), or
* a result whose every field is finite, sizes positive, boxes and grasps within one image
  size of the image, depth >= 0, every mask non-empty -- and if it holds fewer instances
  or grasps than the unmutated tree, the reader's skip count grew (nothing dropped
  silently). Exempt: a truncated or emptied text file (it can end on a record boundary
  and look like a shorter, valid file), and deleting a file the layout makes optional or
  that defines an item (an image found by name: without it there is one image fewer).

Anything else -- another exception type (OverflowError, UnicodeDecodeError, RecursionError,
TypeError ...) or a DatasetError that does not name the file -- fails the test.

``python tests/test_fuzz_readers.py [--n N]`` prints the per-reader table (tried / clear
errors / clean reads / crashes / unhelpful errors / lies) and the first failures.
"""
from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import math
import re
import sys
import traceback
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
import scipy.io

sys.path.insert(0, str(Path(__file__).parent))
import reader_fixtures as fx  # noqa: E402

from jaxtog.data.io import DatasetError  # noqa: E402

MUTATIONS_PER_READER = 150            # OCID x 2: 1,200 in all, ~15 s of CPU on the 2-core dev machine
BAD_NUMBERS = ("nan", "-nan", "inf", "-inf", "1e39", "-1e39", "2e39", "1e308", "-1e308", "-7", "0", "-0",
               "123456789012345678901234567890", "9" * 400, "9" * 5000, "4294967296", "1e-45",
               "0.5", "\u00b2", "\u0663", "1_0", "0x10", "")
NUMBER = re.compile(rb"-?\d+(?:\.\d+)?")


# ---------------------------------------------------------------------- mutations
def _flip(data: bytes, rng) -> bytes:
    if not data:
        return b"\x00"
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        b[int(rng.integers(len(b)))] ^= int(rng.integers(1, 256))
    return bytes(b)


def _text_mutation(path: Path, data: bytes, rng) -> tuple[str, bytes | None]:
    kind = rng.choice(["truncate", "flip", "number", "number", "number", "encoding", "delete", "empty"]
                      + (["nest", "json_type", "json_type"] if path.suffix == ".json" else []))
    if kind == "truncate":
        return kind, data[:int(rng.integers(max(len(data), 1)))]
    if kind == "flip":
        return kind, _flip(data, rng)
    if kind == "number":
        spots = list(NUMBER.finditer(data))
        if not spots:
            return "flip", _flip(data, rng)
        m = spots[int(rng.integers(len(spots)))]
        new = BAD_NUMBERS[int(rng.integers(len(BAD_NUMBERS)))]
        return f"number {new[:12]!r}", data[:m.start()] + new.encode() + data[m.end():]
    if kind == "encoding":
        text = data.decode("utf-8", "replace")
        how = int(rng.integers(3))
        if how == 0:
            return "utf-16", text.encode("utf-16")
        if how == 1:
            i = int(rng.integers(len(data) + 1))
            return "invalid utf-8", data[:i] + b"\xff\xfe\x80" + data[i:]
        return "latin-1", (text + "caf\u00e9\n").encode("latin-1", "replace")
    if kind == "delete":
        return kind, None
    if kind == "empty":
        return kind, b""
    if kind == "nest":
        depth = 50_000
        text = data.decode()
        strings = list(re.finditer(r'"[^"]*"(?=\s*[,}\]])', text))
        m = strings[int(rng.integers(len(strings)))]
        return "nest", (text[:m.start()] + "[" * depth + "]" * depth + text[m.end():]).encode()
    # json_type: a string value becomes another JSON type
    text = data.decode()
    strings = list(re.finditer(r'"[^"]*"(?=\s*[,}\]])', text))
    m = strings[int(rng.integers(len(strings)))]
    new = ["1e999", "null", "[]", "{}", "true", "NaN", "-Infinity", "7", '"\\u0000"', '"' + "x" * 300 + '"'][
        int(rng.integers(10))]
    return f"json {new[:10]}", (text[:m.start()] + new + text[m.end():]).encode()


def _image_array(path: Path, rng) -> tuple[str, np.ndarray]:
    """A replacement image for ``path``: empty, resized, recoloured, retyped or bad depth."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    h, w = img.shape[:2] if img is not None else (fx.H, fx.W)
    is_float = img is not None and img.dtype.kind == "f"
    kinds = ["zeros", "smaller", "colour", "uint16 noise", "uint8 noise", "one pixel"]
    if path.suffix == ".tiff":
        kinds += ["depth nan", "depth inf", "depth negative", "depth huge", "float64"] * 2
    kind = kinds[int(rng.integers(len(kinds)))]
    if kind == "zeros":
        return kind, np.zeros_like(img) if img is not None else np.zeros((h, w), np.uint8)
    if kind == "smaller":
        return kind, cv2.resize(img, (w, max(1, h - 8)), interpolation=cv2.INTER_NEAREST)
    if kind == "colour":
        return kind, rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    if kind == "uint16 noise":
        return kind, rng.integers(0, 65535, (h, w), dtype=np.uint16)
    if kind == "uint8 noise":
        return kind, rng.integers(0, 255, (h, w), dtype=np.uint8)
    if kind == "one pixel":
        return kind, np.full((1, 1), 255, np.uint8)
    depth = (img.astype(np.float32) if is_float else np.full((h, w), 1.0, np.float32)).copy()
    sel = rng.random((h, w)) < 0.1
    if kind == "float64":
        return kind, depth.astype(np.float64)
    depth[sel] = {"depth nan": np.nan, "depth inf": np.inf, "depth negative": -0.5,
                  "depth huge": 1e30}[kind]
    return kind, depth


def _npy_array(rng) -> tuple[str, np.ndarray]:
    h, w = fx.H, fx.W
    options = {
        "structured": lambda: np.zeros((h, w, 7), dtype=[("a", "u1"), ("b", "f4")]),
        "float nan": lambda: np.where(rng.random((h, w, 7)) < 0.1, np.nan, 1.0),
        "float": lambda: rng.integers(0, 3, (h, w, 7)).astype(np.float64),
        "complex": lambda: np.ones((h, w, 7), np.complex64),
        "bool": lambda: rng.random((h, w, 7)) < 0.5,
        "int64 huge": lambda: np.full((h, w, 7), 2 ** 40, np.int64),
        "negative": lambda: np.full((h, w, 7), -1, np.int8),
        "strings": lambda: np.full((h, w, 7), "1", "U1"),
        "2-D": lambda: np.ones((h, w), np.uint8),
        "0-d": lambda: np.array(1, np.uint8),
        "empty": lambda: np.zeros((0, 0, 7), np.uint8),
        "all zeros": lambda: np.zeros((h, w, 7), np.uint8),
        "datetime": lambda: np.zeros((h, w, 7), "datetime64[s]"),
    }
    name = list(options)[int(rng.integers(len(options)))]
    return name, options[name]()


def _mat_value(rng):
    h, w = fx.H, fx.W
    lab = fx.umd_label()
    options = {
        "float nan": lambda: np.where(lab > 0, np.nan, 0.0),
        "float fraction": lambda: lab + 0.5,
        "complex": lambda: lab.astype(np.complex128),
        "struct": lambda: {"a": 1},
        "cell": lambda: np.array([lab, "x"], dtype=object),
        "string": lambda: "labels",
        "3-D": lambda: np.stack([lab, lab], -1),
        "int64 huge": lambda: np.full((h, w), 2 ** 40, np.int64),
        "negative": lambda: -lab.astype(np.int16),
        "empty": lambda: np.zeros((0, 0)),
        "all zeros": lambda: np.zeros((h, w), np.uint8),
        "bool": lambda: lab > 0,
        "float inf": lambda: np.where(lab > 0, np.inf, 0.0),
    }
    name = list(options)[int(rng.integers(len(options)))]
    return name, options[name]()


def mutate(path: Path, rng) -> str:
    """Mutate ``path`` in place (or delete it); returns what was done."""
    data = path.read_bytes()
    if path.suffix in (".txt", ".json"):
        kind, new = _text_mutation(path, data, rng)
    else:
        kind = rng.choice(["truncate", "flip", "delete", "empty", "rewrite", "rewrite", "rewrite"])
        new = {"truncate": lambda: data[:int(rng.integers(max(len(data), 1)))],
               "flip": lambda: _flip(data, rng), "delete": lambda: None, "empty": lambda: b"",
               "rewrite": lambda: data}[kind]()
        if kind == "rewrite":
            if path.suffix == ".npy":
                kind, arr = _npy_array(rng)
                np.save(path, arr, allow_pickle=False) if arr.dtype != object else np.save(path, arr)
                return f"npy {kind}"
            if path.suffix == ".mat":
                kind, value = _mat_value(rng)
                scipy.io.savemat(path, {"gt_label": value} if rng.random() < 0.9 else {"other": value})
                return f"mat {kind}"
            kind, arr = _image_array(path, rng)
            ok = cv2.imwrite(str(path), arr)
            if not ok:                                       # e.g. float into a jpeg
                path.write_bytes(b"")
                return "empty"
            return f"image {kind}"
    if new is None:
        path.unlink()
    else:
        path.write_bytes(new)
    return str(kind)


# ---------------------------------------------------------------------- invariants
def _grasp_problems(g: np.ndarray, size: tuple[int, int], what: str) -> list[str]:
    """Independent check of grasps ``[G, 5]``: finite, w, h > 0, theta wrapped, corners near."""
    from jaxtog.geometry import grasp_to_corners
    out = []
    g = np.asarray(g, np.float64).reshape(-1, 5)
    h, w = size
    if not np.isfinite(g).all():
        return [f"{what}: non-finite grasp"]
    if (g[:, 2] <= 0).any() or (g[:, 3] <= 0).any():
        out.append(f"{what}: grasp with w or h <= 0")
    if (np.abs(g[:, 4]) > math.pi / 2 + 1e-5).any():
        out.append(f"{what}: theta outside [-pi/2, pi/2]")
    c = grasp_to_corners(g)
    if ((c[..., 0] < -w) | (c[..., 0] > 2 * w) | (c[..., 1] < -h) | (c[..., 1] > 2 * h)).any():
        out.append(f"{what}: grasp corner more than one image size outside the image")
    return out


def sample_problems(s) -> list[str]:
    """Every way a Sample breaks the readers' contract (empty list = clean)."""
    out = []
    tag = str(s.meta.get("path", "?"))
    if s.image.dtype != np.uint8 or s.image.ndim != 3 or s.image.shape[2] != 3 or s.image.size == 0:
        return [f"{tag}: image {s.image.shape} {s.image.dtype}"]
    h, w = s.image.shape[:2]
    n = s.boxes.shape[0]
    b = np.asarray(s.boxes, np.float64)
    if b.shape != (n, 4) or not np.isfinite(b).all():
        out.append(f"{tag}: non-finite or misshapen boxes {b.shape}")
    elif n and ((b[:, 2] <= b[:, 0]).any() or (b[:, 3] <= b[:, 1]).any()):
        out.append(f"{tag}: box with zero or negative size {b.tolist()}")
    elif n and ((b[:, [0, 2]] < -w).any() or (b[:, [0, 2]] > 2 * w).any()
                or (b[:, [1, 3]] < -h).any() or (b[:, [1, 3]] > 2 * h).any()):
        out.append(f"{tag}: box far outside the image")
    if s.masks is not None:
        if s.masks.shape != (n, h, w) or s.masks.dtype != bool:
            out.append(f"{tag}: masks {s.masks.shape} {s.masks.dtype}")
        elif n and not s.masks.reshape(n, -1).any(1).all():
            out.append(f"{tag}: empty instance mask")
    if s.category_ids.shape != (n,) or len(s.category_names) != n or (s.category_ids < 0).any():
        out.append(f"{tag}: category ids {s.category_ids}")
    if s.grasps.ndim != 3 or s.grasps.shape[0] != n or s.grasp_valid.shape != s.grasps.shape[:2]:
        out.append(f"{tag}: grasps {s.grasps.shape} / valid {s.grasp_valid.shape}")
    else:
        out += _grasp_problems(s.grasps[s.grasp_valid], (h, w), tag)
    if "negative_grasps" in s.meta:
        out += _grasp_problems(s.meta["negative_grasps"], (h, w), tag + " negative")
    if s.depth is not None:
        if s.depth.shape != (h, w) or not np.isfinite(s.depth).all() or (s.depth < 0).any():
            out.append(f"{tag}: depth non-finite, negative or misshapen")
    if s.affordance_masks is not None and (s.affordance_masks.dtype != bool
                                           or s.affordance_masks.shape[1:] != (h, w)):
        out.append(f"{tag}: affordance masks {s.affordance_masks.shape} {s.affordance_masks.dtype}")
    return out


def _sample_totals(samples) -> dict[str, int]:
    return {"instances": sum(s.num_instances for s in samples),
            "grasps": sum(int(s.grasp_valid.sum()) for s in samples),
            "negative grasps": sum(len(s.meta.get("negative_grasps", ())) for s in samples)}


@dataclasses.dataclass
class Outcome:
    problems: list[str]              # invariant violations (empty = clean)
    totals: dict[str, int]           # what was read, compared with the unmutated tree
    skipped: int                     # the reader's skip count (0 for readers that only raise)


# ---------------------------------------------------------------------- readers
def _item_reader(ds) -> Outcome:
    samples = [ds[i] for i in range(len(ds))]
    problems = [p for s in samples for p in sample_problems(s)]
    return Outcome(problems, {"items": len(ds), **_sample_totals(samples)}, ds.skips.total)


def build_ocid(tmp: Path) -> Path:
    fx.write_ocid_tree(tmp)
    return tmp


def read_ocid(root: Path) -> Outcome:
    from jaxtog.data.coco_export import samples_to_coco
    from jaxtog.data.ocid import OCIDGrasp
    ds = OCIDGrasp(root, "training_0")
    out = _item_reader(ds)
    # The COCO export of what was read must be valid, finite JSON with positive boxes.
    coco = samples_to_coco([ds[i] for i in range(len(ds))])
    json.dumps(coco, allow_nan=False)
    for a in coco["annotations"]:
        if not (a["bbox"][2] > 0 and a["bbox"][3] > 0 and a["area"] > 0):
            out.problems.append(f"coco annotation {a['id']}: bbox {a['bbox']} area {a['area']}")
    return out


def build_cornell(tmp: Path) -> Path:
    fx.write_cornell(tmp, pcd=fx.CORNELL_PCD)
    d = fx.write_cornell(tmp, num=101)
    cv2.imwrite(str(d / "pcd0101d.tiff"), np.full((480, 640), 0.8, np.float32))
    return tmp


def read_cornell(root: Path) -> Outcome:
    from jaxtog.data.cornell import Cornell
    return _item_reader(Cornell(root))


def build_jacquard(tmp: Path) -> Path:
    fx.write_jacquard(tmp)
    return tmp


def read_jacquard(root: Path) -> Outcome:
    from jaxtog.data.jacquard import Jacquard
    return _item_reader(Jacquard(root))


def build_umd(tmp: Path) -> Path:
    fx.write_umd_frame(tmp)
    fx.write_umd_frame(tmp, obj="mug_03")
    (tmp / "novel_split.txt").write_text("1 knife\n2 mug\n")
    return tmp


def read_umd(root: Path) -> Outcome:
    from jaxtog.data.umd import UMD
    a, b = _item_reader(UMD(root, "novel", "train")), _item_reader(UMD(root, "novel", "test"))
    return Outcome(a.problems + b.problems, {k: a.totals[k] + b.totals[k] for k in a.totals},
                   a.skipped + b.skipped)


def build_umd_i(tmp: Path) -> Path:
    fx.write_umd_i_object(tmp / "dataset" / "knife_01")
    fx.write_umd_i_object(tmp / "dataset" / "bowl_02")
    return tmp


def read_umd_i(root: Path) -> Outcome:
    from jaxtog.data.umd_i import load_umd_i
    samples = load_umd_i(root)
    return Outcome([p for s in samples for p in sample_problems(s)],
                   {"objects": len(samples), **_sample_totals(samples)}, 0)


def build_arc(tmp: Path) -> Path:
    return fx.write_arc_tree(tmp)


def read_arc(root: Path) -> Outcome:
    from jaxtog.data.arc import arc_segments, load_arc
    problems, totals = [], {}
    for split in ("train", "test"):
        sp = load_arc(root, split)
        n = len(sp.class_names) if sp.class_names is not None else None
        for what, labels, paths in (("labels", sp.labels, sp.images),
                                    ("product labels", sp.product_labels, sp.product_images)):
            if labels.dtype != np.int32 or len(labels) != len(paths) or (labels < 1).any() \
                    or (n is not None and (labels > n).any()):
                problems.append(f"{split} {what}: {labels.tolist()} for {n} classes")
            if not all(Path(p).is_file() for p in paths):
                problems.append(f"{split} {what}: a listed image does not exist")
        for cands in sp.candidates or ():
            if not all(isinstance(c, int) and 1 <= c <= n for c in cands):
                problems.append(f"{split} candidates {cands} for {n} classes")
        for products in (False, True):
            seg = arc_segments(sp, size=16, products=products)
            if seg.images.dtype != np.uint8 or seg.images.shape[1:] != (16, 16, 3) or not seg.masks.any(
                    axis=(1, 2)).all():
                problems.append(f"{split} segments {seg.images.shape} {seg.images.dtype}")
        totals[split] = len(sp.images) + len(sp.product_images) + len(sp.candidates or ())
    return Outcome(problems, totals, 0)


def build_database(tmp: Path) -> Path:
    return fx.write_database(tmp).parent


def read_database(root: Path) -> Outcome:
    from jaxtog.database import load_database, reference_mask, task_applies
    db = load_database(root / "database.json")
    problems = []
    for name, o in db.objects.items():
        if o.image.dtype != np.uint8 or o.image.ndim != 3 or o.mask.shape != o.image.shape[:2] \
                or not o.mask.any():
            problems.append(f"object {name!r}: image {o.image.shape}, mask {o.mask.shape} any={o.mask.any()}")
        for task in db.tasks:
            if task_applies(db, name, task):
                m = reference_mask(db, name, task)
                if m.dtype != bool or m.shape != o.mask.shape or not m.any():
                    problems.append(f"object {name!r} task {task!r}: empty or misshapen reference mask")
    return Outcome(problems, {"objects": len(db.objects), "tasks": len(db.tasks),
                              "parts": sum(len(o.parts) for o in db.objects.values())}, 0)


# The synthetic world's trial side (eval.sim_trials --grasps gt): one rendered scene, its
# labels read, each label turned into a trial twice (through the depth image, and as the
# label's own 3D grasp) and built into worlds and a trial batch.
SIM_CFG = dict(scenes=1, seed=3, views=("top",), max_objects=3, width=160, height=120, instances=2,
               max_grasps_per_object=8)
SIM_FILES = ("data_split/training_0.txt", "scenes/*/Annotations/*.txt", "scenes/*/grasp_meta/*.json",
             "scenes/*/scene/*.json", "scenes/*/depth/*.png")


def build_sim_trials(tmp: Path) -> Path:
    from sim import make_dataset as md
    try:
        from sim.render import SceneRenderer
        SceneRenderer(64, 48).close()
    except Exception as e:  # noqa: BLE001 -- no EGL/OSMesa here
        pytest.skip(f"no offscreen OpenGL to render the synthetic scene: {e}")
    cfg = md.DatasetConfig(**SIM_CFG)
    assert md.scene_plan(cfg, 0)["split"] == "training"
    md.generate(tmp, cfg, workers=1, progress=False, reference=False)
    return tmp


def _world_problems(pos, angle, opening, jaw, what: str) -> list[str]:
    vals = np.array([*np.ravel(pos), angle, opening, jaw], np.float64)
    if vals.shape != (6,) or not np.isfinite(vals).all():
        return [f"{what}: non-finite world grasp {vals.tolist()}"]
    if opening <= 0 or jaw <= 0 or np.abs(vals[:3]).max() > 10.0:
        return [f"{what}: world grasp with opening/jaw <= 0 or beyond 10 m {vals.tolist()}"]
    return []


def read_sim_trials(root: Path) -> Outcome:
    import argparse
    from eval.sim_sources import GroundTruthSource
    from sim import trial_data as td
    from sim import trials as tr
    images = td.discover_images(root, "training_0")
    problems, requests, label_skips = [], [], 0
    for pose in ("image", "world"):
        source = GroundTruthSource(argparse.Namespace(gt_pose=pose))
        requests += source.requests(images, 0, np.random.default_rng(0))
        skips = getattr(source, "skips", None)          # the labels the reader left out
        label_skips += skips.total if skips is not None else 0
    for r in requests:
        if r.world is not None:
            problems += _world_problems(r.world.pos, r.world.angle, r.world.opening, r.world.jaw, "label world")
    variants, batch, records, _ = td.TrialBuilder(tr.default_config()).build(requests)
    ran = [rec for rec in records if not rec.skipped]
    for rec in ran:
        problems += _world_problems(rec.world.pos, rec.world.angle, rec.world.opening, rec.world.jaw,
                                    f"trial {rec.request.image.key} obj{rec.request.target}")
    for v in variants:
        for o in v.objects:
            if o is None or o.category == "parked":
                continue
            vals = np.array([*o.pos, *o.quat] + [x for g in o.geoms for x in (*g.pos, *g.quat)], np.float64)
            sizes = np.array([x for g in o.geoms for x in g.size], np.float64)
            if not (np.isfinite(vals).all() and np.isfinite(sizes).all() and (sizes > 0).all()):
                problems.append(f"world object {o.name}: non-finite pose or non-positive size")
    if batch is not None:
        for name, arr in [("qpos", batch.qpos), ("qvel", batch.qvel), ("plan", batch.plan),
                          *batch.fields.items()]:
            if np.asarray(arr).dtype.kind == "f" and not np.isfinite(arr).all():
                problems.append(f"trial batch {name}: non-finite values")
    return Outcome(problems, {"images": len(images), "labels": len(requests), "trials": len(ran)},
                   label_skips + len(records) - len(ran))


@dataclasses.dataclass(frozen=True)
class Spec:
    build: Callable[[Path], Path]
    read: Callable[[Path], Outcome]
    optional: tuple[str, ...] = ()      # files (glob, relative to root) the layout lets be absent
    files: tuple[str, ...] = ()         # the files to mutate (glob, relative to root); () = all


READERS = {
    "ocid+coco": Spec(build_ocid, read_ocid, ("*/Annotations_per_class/*/*/*.txt",)),
    "cornell": Spec(build_cornell, read_cornell, ("*r.png", "*cneg.txt")),
    "jacquard": Spec(build_jacquard, read_jacquard, ("*_RGB.png",)),
    "umd": Spec(build_umd, read_umd, ("*_rgb.jpg", "*_label.mat")),
    "umd_i": Spec(build_umd_i, read_umd_i),
    "arc": Spec(build_arc, read_arc, ("test-other-objects-list.txt",)),
    "database": Spec(build_database, read_database),
    "sim_trials": Spec(build_sim_trials, read_sim_trials, files=SIM_FILES),
}
# OCID is fuzzed twice as often: it has the most file kinds.
WEIGHT = {"ocid+coco": 2, "sim_trials": 2}


# ---------------------------------------------------------------------- the fuzz loop
@dataclasses.dataclass
class Tally:
    tried: int = 0
    clear_errors: int = 0
    clean_reads: int = 0
    crashes: list[str] = dataclasses.field(default_factory=list)      # foreign exception types
    unhelpful: list[str] = dataclasses.field(default_factory=list)    # DatasetError not naming the file
    lies: list[str] = dataclasses.field(default_factory=list)         # bad data or silent drops


def _short(path: Path) -> str:
    return "/".join(path.parts[-2:])


def fuzz_reader(name: str, tmp: Path, n: int, seed: int = 0) -> Tally:
    spec = READERS[name]
    root = spec.build(tmp)
    base = spec.read(root)
    assert not base.problems, base.problems                 # the unmutated tree is clean
    # Pick a kind of file first (text, image, .npy, .mat), then a file of it, so trees with
    # many images still get their few text files mutated often.
    by_kind: dict[str, list[Path]] = {}
    for p in sorted(p for p in root.rglob("*") if p.is_file()):
        if spec.files and not any(fnmatch.fnmatch(p.relative_to(root).as_posix(), pat) for pat in spec.files):
            continue
        by_kind.setdefault("text" if p.suffix in (".txt", ".json") else p.suffix, []).append(p)
    kinds = sorted(by_kind)
    tally = Tally()
    for i in range(n):
        rng = np.random.default_rng([seed, list(READERS).index(name), i])
        group = by_kind[kinds[int(rng.integers(len(kinds)))]]
        target = group[int(rng.integers(len(group)))]
        saved = target.read_bytes()
        what = mutate(target, rng)
        tag = f"{_short(target)} [{what}]"
        tally.tried += 1
        try:
            out = spec.read(root)
        except DatasetError as e:
            if _short(target) in str(e):
                tally.clear_errors += 1
            else:
                tally.unhelpful.append(f"{tag}: {type(e).__name__}: {str(e)[:300]}")
        except Exception as e:                                # noqa: BLE001 -- the point of the test
            where = traceback.extract_tb(e.__traceback__)[-1]
            tally.crashes.append(f"{tag}: {type(e).__name__}: {str(e)[:200]} "
                                 f"(at {Path(where.filename).name}:{where.lineno})")
        else:
            problems = list(out.problems)
            rel = target.relative_to(root).as_posix()
            exempt = what in ("truncate", "empty") or (
                what == "delete" and any(fnmatch.fnmatch(rel, pat) for pat in spec.optional))
            lost = [k for k in base.totals if out.totals.get(k, 0) < base.totals[k]]
            if lost and not exempt and out.skipped <= base.skipped:
                problems.append(f"fewer {', '.join(lost)} than the intact tree ({out.totals} vs "
                                f"{base.totals}) but the skip count did not grow ({out.skipped})")
            if problems:
                tally.lies.append(f"{tag}: " + "; ".join(problems)[:400])
            else:
                tally.clean_reads += 1
        finally:
            target.write_bytes(saved)
    return tally


def _n(name: str, per_reader: int) -> int:
    return per_reader * WEIGHT.get(name, 1)


@pytest.mark.parametrize("name", list(READERS))
def test_fuzzed_reader_raises_clearly_or_returns_clean_data(tmp_path, name):
    t = fuzz_reader(name, tmp_path, _n(name, MUTATIONS_PER_READER))
    bad = t.crashes + t.unhelpful + t.lies
    assert not bad, (f"{name}: {len(t.crashes)} crashes, {len(t.unhelpful)} unhelpful errors, "
                     f"{len(t.lies)} lies in {t.tried} mutations:\n" + "\n".join(bad[:15]))
    # The fuzz must exercise both outcomes, or it tests nothing.
    assert t.clear_errors >= t.tried // 20 and t.clean_reads >= t.tried // 20, t


def main(argv=None) -> int:
    import tempfile
    import time
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=MUTATIONS_PER_READER, help="mutations per reader (OCID x2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--show", type=int, default=5, help="failures to print per reader")
    ap.add_argument("--readers", default=",".join(READERS), help="comma-separated subset of: " + ", ".join(READERS))
    args = ap.parse_args(argv)
    total_bad = 0
    print(f"{'reader':11s} {'tried':>5s} {'errors':>6s} {'clean':>5s} {'crash':>5s} {'unhelp':>6s} "
          f"{'lies':>4s} {'s':>5s}")
    for name in args.readers.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            t = fuzz_reader(name, Path(tmp), _n(name, args.n), args.seed)
            dt = time.perf_counter() - t0
        print(f"{name:11s} {t.tried:5d} {t.clear_errors:6d} {t.clean_reads:5d} {len(t.crashes):5d} "
              f"{len(t.unhelpful):6d} {len(t.lies):4d} {dt:5.1f}")
        for line in (t.crashes + t.unhelpful + t.lies)[:args.show]:
            print("    " + line)
        total_bad += len(t.crashes) + len(t.unhelpful) + len(t.lies)
    return 1 if total_bad else 0


if __name__ == "__main__":
    sys.exit(main())
