"""OCID-grasp reader (Ainetter & Fraundorfer, ICRA 2021), in the dataset's real layout.

Layout -- exactly the files this reader opens (anything else beside them is ignored)::

    <root>/data_split/<split>.txt       one image per line: "<sequence>,<image name>", e.g.
                                        "ARID20/table/top/seq08,result_2018-08-21-14-44-31.png"
                                        (blank lines ignored)
    <root>/class_names.txt              OPTIONAL, not part of OCID: line i = name of class id i
                                        (line 0 "background"); without it the OCID names below
    <root>/<sequence>/
        rgb/<stem>.png                  colour image, 8 bit (read as RGB)
        depth/<stem>.png                uint16 depth in millimetres, 0 = no reading
                                        (only read when load_depth=True)
        seg_mask_instances_combi/<stem>.png
                                        instance id per pixel (8 or 16 bit, one channel),
                                        0 = background; ids need not be contiguous
        labels.txt                      first non-blank line: comma-separated class ids
                                        (or class names); instance id k has the k-th entry
                                        (1-based). OCID lists the objects in the order they
                                        were added to the sequence, so one labels.txt
                                        serves every image of the sequence.
        seg_mask_labeled_combi/<stem>.png
                                        semantic class id per pixel (0 background, 31
                                        unknown). Read only to cross-check labels.txt
                                        (disagreements are counted) and to give a class to
                                        an instance id past the end of labels.txt.
        Annotations_per_class/<stem>/<class id>/<stem>.txt
                                        grasp rectangles of that class (default source)
        Annotations/<stem>.txt          all grasp rectangles of the image (grasp_source=
                                        "all", or fallback when Annotations_per_class/<stem>/
                                        is absent)

``<stem>`` is the image name without its extension; the rgb, depth and mask files carry the
image name itself (so all of them are .png when the split lists .png names).

Rectangle files: 4 lines of ``x y`` floats per grasp, Cornell corner order (p0->p1 an
opening edge), converted with :func:`jaxtog.geometry.corners_to_grasp`. A rectangle with
a NaN, or a grasp that is invalid by :func:`jaxtog.data.schema.grasp_faults` (inf in
float32, width or height <= 0, reaching more than one image size outside the image), is
skipped and counted; the rest of the file is still read. A grasp belongs to the
instance (of its class, for per-class files) whose mask contains its centre pixel; a
grasp whose centre is in no such instance is skipped and counted, and so are the grasps
in a per-class folder of a class that no instance of the image has.
(The reference parser stops at the first NaN and assigns by bounding box.)

:func:`write_ocid_image` (and :func:`write_class_names`) write exactly this layout, e.g.
for synthetic scenes; the tests read what it writes back.

Splits: image-wise from ``data_split`` files; object-wise by held-out categories with
:func:`object_wise_split`, which by default reproduces GSMR-CNN exactly (classes 1-31
minus 5, 7, 11, 12, 16, 17; 30 % held out with sklearn's ``train_test_split(...,
random_state=10)`` permutation): held out 2 ball, 3 banana, 8 coffee_mug, 10 food_bag,
19 lime, 20 marker, 21 orange, 26 soda_can.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Collection, Sequence

import numpy as np

from jaxtog.data import io
from jaxtog.data.io import DatasetError
from jaxtog.data.schema import Sample, SkipCounter, finish_sample, masks_to_boxes, pad_grasps

OCID_CLASSES: tuple[str, ...] = (
    "background", "apple", "ball", "banana", "bell_pepper", "binder", "bowl", "cereal_box",
    "coffee_mug", "flashlight", "food_bag", "food_box", "food_can", "glue_stick",
    "hand_towel", "instant_noodles", "keyboard", "kleenex", "lemon", "lime", "marker",
    "orange", "peach", "pear", "potato", "shampoo", "soda_can", "sponge", "stapler",
    "tomato", "toothpaste", "unknown",
)
# GSMR-CNN leaves these out of training and testing: too many of their objects lack grasps.
GSMR_IGNORED_CLASSES: tuple[int, ...] = (5, 7, 11, 12, 16, 17)
GSMR_SPLIT_SEED = 10


def object_wise_split(categories: Sequence[int] | None = None, held_out_fraction: float = 0.3,
                      seed: int = GSMR_SPLIT_SEED,
                      ignore: Collection[int] = GSMR_IGNORED_CLASSES) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Split category ids into (train, held-out), both sorted.

    ``categories`` defaults to OCID's 1..31. After removing ``ignore``, the
    ``ceil(fraction * n)`` held-out classes are the first of
    ``np.random.RandomState(seed).permutation(n)`` and the next ``floor((1 - fraction) * n)``
    train -- the same draw as sklearn's ``train_test_split(test_size=fraction,
    random_state=seed)`` that GSMR-CNN used, so the defaults give its split.
    """
    if not 0 < held_out_fraction < 1:
        raise ValueError(f"held_out_fraction must be in (0, 1), got {held_out_fraction}")
    cats = np.array([c for c in (range(1, 32) if categories is None else categories) if c not in set(ignore)])
    n = len(cats)
    n_test = math.ceil(held_out_fraction * n)
    n_train = math.floor((1 - held_out_fraction) * n)
    if n_test == 0 or n_train == 0:
        raise ValueError(f"cannot split {n} categories with held_out_fraction={held_out_fraction}")
    perm = np.random.RandomState(seed).permutation(n)
    test = tuple(sorted(int(c) for c in cats[perm[:n_test]]))
    train = tuple(sorted(int(c) for c in cats[perm[n_test:n_test + n_train]]))
    return train, test


def read_split(path: str | Path) -> list[tuple[str, str]]:
    """``data_split`` file -> [(sequence, image name)]; bad lines raise naming file:line."""
    items = []
    for lineno, line in io.text_lines(path, "split file"):
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 2 or not parts[0] or not parts[1]:
            raise DatasetError(f"{path}:{lineno}: expected '<sequence>,<image name>', got {line!r}")
        items.append((parts[0], parts[1]))
    return items


def read_labels(path: str | Path, class_names: Sequence[str]) -> list[int]:
    """``labels.txt`` -> class id per instance id - 1 (ids or names accepted)."""
    lines = io.text_lines(path, "labels.txt")
    if not lines:
        raise DatasetError(f"{path}: empty labels file")
    lineno, line = lines[0]
    ids = []
    for tok in (t.strip() for t in line.split(",")):
        cid = io.parse_int(tok)
        if cid is None:
            if tok not in class_names:
                raise DatasetError(f"{path}:{lineno}: {tok!r} is neither a class id nor a known class name")
            cid = class_names.index(tok)
        if not 0 <= cid < len(class_names):
            raise DatasetError(f"{path}:{lineno}: class id {cid} outside 0..{len(class_names) - 1}")
        ids.append(cid)
    return ids


def read_class_names(path: str | Path) -> tuple[str, ...]:
    names = tuple(line for _, line in io.text_lines(path, "class_names.txt"))
    if len(names) < 2:
        raise DatasetError(f"{path}: needs 'background' and at least one class, one per line")
    return names


def discover_images(root: str | Path) -> list[tuple[str, str]]:
    """Every ``<sequence>/rgb/*.png`` under ``root`` whose sequence has instance masks."""
    root = Path(root)
    items = []
    for rgb_dir in sorted(root.rglob("rgb")):
        seq = rgb_dir.parent
        if rgb_dir.is_dir() and (seq / "seg_mask_instances_combi").is_dir():
            rel = seq.relative_to(root).as_posix()
            items += [(rel, p.name) for p in sorted(rgb_dir.glob("*.png"))]
    return items


class OCIDGrasp(io.ItemReader):
    """OCID-grasp images as :class:`Sample` s.

    Args:
      root: dataset root (holds ``data_split/`` and the sequence folders).
      split: a ``data_split`` name ("training_0", "validation_0"), a path to a split file,
        or None for every image found under ``root``.
      classes: keep only instances of these class ids (object-wise splits); None keeps all.
      max_grasps: grasp slots per instance; None pads to the sample's largest count.
        Extra grasps are subsampled (seeded per image) and counted.
      grasp_source: "per_class" (Annotations_per_class, GSMR-CNN's choice) or "all".
      load_depth: read ``depth/``.
      class_names: id -> name; default ``<root>/class_names.txt`` if present, else OCID's.
      seed: subsampling seed (same seed and index, same grasps).

    ``skips`` counts records left out (NaN rectangles, unassigned grasps, subsampled
    grasps); ``notes`` counts oddities that lose nothing. Each image counts once however
    often it is read. :meth:`report` summarises both.
    """

    name = "OCID-grasp"

    def __init__(self, root: str | Path, split: str | Path | None = "training_0", *,
                 classes: Collection[int] | None = None, max_grasps: int | None = None,
                 grasp_source: str = "per_class", load_depth: bool = True,
                 class_names: Sequence[str] | None = None, seed: int = 0):
        self.root = io.require_dir(root, "OCID-grasp root")
        if grasp_source not in ("per_class", "all"):
            raise ValueError(f"grasp_source must be 'per_class' or 'all', got {grasp_source!r}")
        if split is None:
            self.items = discover_images(self.root)
            self.split_file = None
        else:
            p = Path(split)
            if not p.is_file():
                p = self.root / "data_split" / (str(split) if str(split).endswith(".txt") else f"{split}.txt")
            self.split_file = p
            self.items = read_split(p)
        if class_names is None:
            names_file = self.root / "class_names.txt"
            class_names = read_class_names(names_file) if names_file.is_file() else OCID_CLASSES
        self.class_names = tuple(class_names)
        self.classes = None if classes is None else frozenset(int(c) for c in classes)
        self.max_grasps = max_grasps
        self.grasp_source = grasp_source
        self.load_depth = load_depth
        self.seed = seed
        self._labels_cache: dict[Path, list[int]] = {}
        self._init_counters()

    # ------------------------------------------------------------------ paths
    def paths(self, index: int) -> dict[str, Path]:
        seq, name = self.items[index]
        d = self.root / seq
        stem = Path(name).stem
        return {"sequence": d, "rgb": d / "rgb" / name, "depth": d / "depth" / name,
                "instances": d / "seg_mask_instances_combi" / name,
                "semantic": d / "seg_mask_labeled_combi" / name, "labels": d / "labels.txt",
                "annotations": d / "Annotations" / f"{stem}.txt",
                "per_class": d / "Annotations_per_class" / stem}

    def _labels(self, path: Path) -> list[int]:
        if path not in self._labels_cache:
            self._labels_cache[path] = read_labels(path, self.class_names)
        return self._labels_cache[path]

    def _instance_classes(self, p: dict[str, Path], ids: np.ndarray, inst: np.ndarray,
                          log: tuple[SkipCounter, SkipCounter]) -> list[int]:
        skips, notes = log
        labels = self._labels(p["labels"])
        semantic = None
        if p["semantic"].is_file():
            semantic = io.read_label_image(p["semantic"], "semantic mask")
            io.check_size(semantic, inst.shape, p["semantic"], "semantic mask", p["instances"])
        out = []
        for k in ids:
            from_sem = None
            if semantic is not None:
                vals, counts = np.unique(semantic[inst == k], return_counts=True)
                from_sem = int(vals[np.argmax(counts)])
            if k <= len(labels):
                cid = labels[k - 1]
                if from_sem is not None and from_sem != cid:
                    notes.skip("labels.txt class differs from seg_mask_labeled_combi", f"{p['instances']} id {k}")
            elif from_sem is not None:
                cid = from_sem
                notes.skip("instance id past labels.txt, class from semantic mask", f"{p['labels']} id {k}")
            else:
                raise DatasetError(f"{p['labels']}: has {len(labels)} classes but {p['instances']} "
                                   f"has instance id {k}, and {p['semantic']} is missing")
            if not 0 <= cid < len(self.class_names):
                raise DatasetError(f"{p['semantic']}: class id {cid} outside 0..{len(self.class_names) - 1}")
            out.append(cid)
        return out

    def _assign(self, grasps: np.ndarray, inst: np.ndarray, candidates: dict[int, int],
                where: str, skips: SkipCounter, per_instance: list[list[np.ndarray]]) -> None:
        """Give each grasp to the candidate instance (id -> slot) containing its centre.

        ``grasps`` are clean (finite, within one image size of the image), so the centre
        pixel is a small integer.
        """
        h, w = inst.shape
        for g in grasps:
            col, row = int(math.floor(g[0])), int(math.floor(g[1]))
            k = int(inst[row, col]) if 0 <= row < h and 0 <= col < w else 0
            if k in candidates:
                per_instance[candidates[k]].append(g)
            else:
                skips.skip("grasp centre in no instance" + (" of its class" if self.grasp_source == "per_class"
                                                             and where.find("Annotations_per_class") >= 0 else ""),
                           where)

    def _grasps(self, p: dict[str, Path], ids: list[int], classes: list[int], inst: np.ndarray,
                log: tuple[SkipCounter, SkipCounter]) -> list[list[np.ndarray]]:
        skips, notes = log
        per_instance: list[list[np.ndarray]] = [[] for _ in ids]
        if self.grasp_source == "per_class" and p["per_class"].is_dir():
            by_class: dict[int, dict[int, int]] = {}
            for slot, (k, c) in enumerate(zip(ids, classes)):
                by_class.setdefault(c, {})[k] = slot
            for c, cands in sorted(by_class.items()):
                f = p["per_class"] / str(c) / p["annotations"].name
                if not f.is_file():
                    notes.skip("no per-class grasp file for a class in the image", str(f))
                    continue
                self._assign(io.read_rectangle_grasps(f, inst.shape, skips), inst, cands, str(f), skips,
                             per_instance)
            for d in sorted(p["per_class"].iterdir()):
                cid = io.parse_int(d.name)
                f = d / p["annotations"].name
                if d.is_dir() and cid is not None and cid not in by_class and f.is_file():
                    unowned = io.read_rectangle_grasps(f, inst.shape, skips)
                    if len(unowned):
                        skips.skip("grasp of a class no instance of the image has", str(f), len(unowned))
        else:
            if self.grasp_source == "per_class":
                notes.skip("Annotations_per_class/<stem> missing, used Annotations/<stem>.txt", str(p["per_class"]))
            f = p["annotations"]
            self._assign(io.read_rectangle_grasps(f, inst.shape, skips), inst, {k: s for s, k in enumerate(ids)},
                         str(f), skips, per_instance)
        return per_instance

    # ------------------------------------------------------------------ items
    def instances(self, index: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """``(instance map [H, W] int32, instance ids, class ids)`` of one image, no grasps."""
        p = self.paths(index)
        inst = io.read_label_image(p["instances"], "instance mask")
        ids = io.label_ids(inst)
        ids = ids[ids > 0]
        classes = self._instance_classes(p, ids, inst, (SkipCounter(), SkipCounter()))
        return inst, ids, classes

    def image_categories(self, index: int) -> list[int]:
        """Class ids present in one image (reads only its masks and labels)."""
        return sorted(set(self.instances(index)[2]))

    def _load(self, index: int, skips: SkipCounter, notes: SkipCounter) -> Sample:
        p = self.paths(index)
        seq, name = self.items[index]
        try:
            image = io.read_rgb(p["rgb"])
        except io.MissingFileError as e:
            if self.split_file is None:
                raise
            raise io.MissingFileError(f"{e} (entry '{seq},{name}' of {self.split_file})") from None
        size = image.shape[:2]
        depth = None
        if self.load_depth:
            depth = io.read_depth_mm(p["depth"])
            io.check_size(depth, size, p["depth"], "depth", p["rgb"])
        inst = io.read_label_image(p["instances"], "instance mask")
        io.check_size(inst, size, p["instances"], "instance mask", p["rgb"])
        ids = io.label_ids(inst)
        ids = ids[ids > 0]
        classes = self._instance_classes(p, ids, inst, (skips, notes))
        grasps = self._grasps(p, list(ids), classes, inst, (skips, notes))
        keep = [i for i, c in enumerate(classes) if self.classes is None or c in self.classes]
        ids = ids[keep]
        classes = [classes[i] for i in keep]
        grasps = [np.asarray(grasps[i], np.float32).reshape(-1, 5) for i in keep]
        masks = inst[None] == ids[:, None, None] if len(ids) else np.zeros((0, *size), bool)
        g_max = self.max_grasps if self.max_grasps is not None else max([len(g) for g in grasps], default=0)
        rng = np.random.default_rng([self.seed, index]) if self.max_grasps is not None else None
        padded, valid, dropped = pad_grasps(grasps, g_max, rng)
        if dropped:
            skips.skip("grasps beyond max_grasps (subsampled)", str(p["rgb"]), dropped)
        sample = Sample(
            image=image, depth=depth, masks=masks, boxes=masks_to_boxes(masks),
            category_ids=np.asarray(classes, np.int32),
            category_names=[self.class_names[c] for c in classes],
            grasps=padded, grasp_valid=valid,
            meta={"path": str(p["rgb"]), "sequence": seq, "image_name": name, "image_id": index,
                  "instance_ids": ids.astype(np.int32), "dataset": "ocid"},
        )
        return finish_sample(sample, skips, str(p["rgb"]))


# ---------------------------------------------------------------------- writing
def write_rectangles(path: str | Path, grasps: np.ndarray) -> None:
    """``[G, 5]`` grasps -> a Cornell/OCID rectangle file (4 ``x y`` lines per grasp)."""
    from jaxtog.geometry import grasp_to_corners
    corners = grasp_to_corners(np.asarray(grasps, np.float64).reshape(-1, 5))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{x:.3f} {y:.3f}\n" for rect in corners for x, y in rect))


def write_class_names(root: str | Path, names: Sequence[str]) -> Path:
    """Write ``<root>/class_names.txt`` (line i = class id i; ``names[0]`` must be background)."""
    if not names or names[0] != "background":
        raise ValueError("class names must start with 'background' (id 0)")
    path = Path(root) / "class_names.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{n}\n" for n in names))
    return path


def write_ocid_image(root: str | Path, sequence: str, name: str, rgb: np.ndarray,
                     instances: np.ndarray, labels: Sequence[int],
                     grasps: dict[int, np.ndarray] | None = None,
                     depth: np.ndarray | None = None, split: str | None = None) -> None:
    """Write one image in the OCID-grasp layout this module reads (e.g. for synthetic data).

    Args:
      rgb: ``[H, W, 3] uint8`` RGB. instances: ``[H, W]`` int instance ids (0 background,
        < 65536). labels: class id of instance id k at position k - 1 -- the sequence's
        ``labels.txt``; every image of a sequence must pass the same list (checked).
      grasps: instance id -> ``[G, 5]`` grasps; written to ``Annotations`` and, by class,
        to ``Annotations_per_class``. depth: ``[H, W]`` metres (0 = no reading).
      split: append ``"<sequence>,<name>"`` to ``data_split/<split>.txt``.
    """
    import cv2
    root, seq = Path(root), Path(root) / sequence
    instances = np.asarray(instances)
    if instances.shape != rgb.shape[:2]:
        raise ValueError(f"instances {instances.shape} do not match rgb {rgb.shape[:2]}")
    ids = [int(k) for k in np.unique(instances) if k > 0]
    if ids and ids[-1] > len(labels):
        raise ValueError(f"instance id {ids[-1]} has no entry in labels (length {len(labels)})")
    labels_txt = ",".join(str(int(c)) for c in labels) + "\n"
    lf = seq / "labels.txt"
    if lf.is_file() and lf.read_text() != labels_txt:
        raise ValueError(f"{lf}: already holds {lf.read_text().strip()!r}, not {labels_txt.strip()!r}")
    stem = Path(name).stem
    for sub in ("rgb", "depth", "seg_mask_instances_combi", "seg_mask_labeled_combi", "Annotations"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    lf.write_text(labels_txt)
    dtype = np.uint8 if (ids[-1] if ids else 0) < 256 else np.uint16
    lut = np.zeros(max(ids, default=0) + 1, np.uint8)
    for k in ids:
        lut[k] = labels[k - 1]
    ok = [cv2.imwrite(str(seq / "rgb" / name), np.ascontiguousarray(rgb[..., ::-1])),
          cv2.imwrite(str(seq / "seg_mask_instances_combi" / name), instances.astype(dtype)),
          cv2.imwrite(str(seq / "seg_mask_labeled_combi" / name), lut[instances])]
    if depth is not None:
        mm = np.clip(np.round(np.nan_to_num(np.asarray(depth, np.float64)) * 1000), 0, 65535)
        ok.append(cv2.imwrite(str(seq / "depth" / name), mm.astype(np.uint16)))
    if not all(ok):
        raise OSError(f"could not write the images of {seq / name}")
    grasps = {int(k): np.asarray(g, np.float32).reshape(-1, 5) for k, g in (grasps or {}).items()}
    every = [grasps[k] for k in sorted(grasps)]
    write_rectangles(seq / "Annotations" / f"{stem}.txt", np.concatenate(every) if every else np.zeros((0, 5)))
    by_class: dict[int, list[np.ndarray]] = {}
    for k, g in sorted(grasps.items()):
        by_class.setdefault(int(labels[k - 1]), []).append(g)
    for c, gs in by_class.items():
        write_rectangles(seq / "Annotations_per_class" / stem / str(c) / f"{stem}.txt", np.concatenate(gs))
    if split is not None:
        sf = root / "data_split" / f"{split}.txt"
        sf.parent.mkdir(parents=True, exist_ok=True)
        with sf.open("a") as f:
            f.write(f"{sequence},{name}\n")
