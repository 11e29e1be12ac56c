"""UMD_i: the AffCorrs one-shot affordance benchmark (94 UMD object crops).

Layout (as unpacked from UCL-AffCorrs' ``UMD_i.zip``)::

    <root>/dataset/<category>_<NN>/<category>_<NN>_<frame>_rgb.jpg         colour crop
                                   <category>_<NN>_<frame>_mask.jpg        object mask (jpeg, >= 128)
                                   <category>_<NN>_<frame>_depth.png       uint16 millimetres
                                   <category>_<NN>_<frame>_label_rank.npy  [H, W, 7] uint8

``label_rank`` channel k holds UMD affordance k + 1 (grasp, cut, scoop, contain, pound,
support, wrap-grasp); a pixel has that affordance where the value is 1 (top rank; other
values are lower ranks or "not this part"). ``root`` may also be the ``dataset`` folder.

Each object is one :class:`~jaxtog.data.schema.Sample` with one instance (the object),
no grasps (``[1, 0, 5]``) and ``affordance_masks [14, H, W]`` over
:data:`jaxtog.affordances.AFFORDANCES` (channels 0-6 from ``label_rank``, 7-13 False).

UMD_i is a fixed benchmark, so a broken object is an error, not a skip (leaving one out
would silently change the benchmark's pairs): a missing or unreadable file, an empty
object mask, or a ``label_rank`` that is not ``[H, W, 7]`` whole numbers 0-255 raises
:class:`DatasetError` naming the file.

Which classes "have" an affordance decides the benchmark's pairs. Two sources:
:data:`UMD_I_CLASS_AFFORDANCES` (the benchmark README's list) and
:func:`class_affordances_from_labels` (what the label maps contain). They differ (see
:func:`class_affordance_differences`), so an evaluation must say which it uses.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from jaxtog.affordances import NUM_AFFORDANCES, UMD_AFFORDANCES
from jaxtog.data import io
from jaxtog.data.io import DatasetError
from jaxtog.data.schema import Sample, masks_to_boxes

_SUFFIXES = ("rgb.jpg", "mask.jpg", "depth.png", "label_rank.npy")
_FOLDER = re.compile(r"^(?P<category>[a-z]+)_(?P<nn>\d+)$")

# The UMD_i README's "Classes containing each affordance", affordance -> classes.
UMD_I_AFFORDANCE_CLASSES: dict[str, tuple[str, ...]] = {
    "contain": ("bowl", "mug", "cup", "pot"),
    "scoop": ("spoon", "trowel", "ladle", "scoop"),
    "support": ("turner", "shovel"),
    "grasp": ("mug", "hammer", "mallet", "knife", "scissors", "spoon", "tenderizer",
              "trowel", "shovel", "turner", "ladle", "scoop", "shears"),
    "wrap-grasp": ("mug", "cup", "pot"),
    "pound": ("hammer", "mallet", "tenderizer"),
    "cut": ("knife", "scissors", "shears"),
}


def _invert(aff_classes: dict[str, tuple[str, ...]]) -> dict[str, tuple[str, ...]]:
    out: dict[str, list[str]] = {}
    for aff in UMD_AFFORDANCES:                      # vocabulary order
        for cls in aff_classes.get(aff, ()):
            out.setdefault(cls, []).append(aff)
    return {c: tuple(a) for c, a in sorted(out.items())}


# Class -> affordances, from the README list (vocabulary order).
UMD_I_CLASS_AFFORDANCES: dict[str, tuple[str, ...]] = _invert(UMD_I_AFFORDANCE_CLASSES)


def _dataset_dir(root: str | Path) -> Path:
    root = Path(root)
    if (root / "dataset").is_dir():
        return root / "dataset"
    if root.is_dir() and any(_FOLDER.match(p.name) for p in root.iterdir() if p.is_dir()):
        return root
    raise io.MissingFileError(f"{root}: no UMD_i 'dataset/<category>_<NN>/' folders here")


def _object_files(folder: Path) -> dict[str, Path]:
    files = {}
    stems = {p.name[:-len(s)] for s in _SUFFIXES for p in folder.glob(f"*_{s}")}
    for suffix in _SUFFIXES:
        found = sorted(folder.glob(f"*_{suffix}"))
        if not found:
            # Name the file the object's other files imply (one frame per object).
            expected = f" ({folder / (next(iter(stems)) + suffix)})" if len(stems) == 1 else ""
            raise io.MissingFileError(f"{folder}: missing *_{suffix}{expected}")
        if len(found) > 1:
            raise DatasetError(f"{folder}: {len(found)} files match *_{suffix}, expected one")
        files[suffix] = found[0]
    return files


def read_label_rank(path: str | Path, size: tuple[int, int], image: str | Path | None = None) -> np.ndarray:
    """``label_rank.npy`` -> ``[7, H, W] bool`` (value == 1 per channel); ``image`` names the rgb in errors."""
    path = io.require_file(path, "label_rank array")
    try:
        rank = np.load(path, allow_pickle=False)
    except Exception as e:                                   # a corrupt header raises many kinds
        raise DatasetError(f"{path}: cannot read numpy array ({type(e).__name__}: {e})") from None
    if not isinstance(rank, np.ndarray) or rank.ndim != 3 or rank.shape[2] != len(UMD_AFFORDANCES):
        raise DatasetError(f"{path}: label_rank has shape {getattr(rank, 'shape', None)}, expected [H, W, 7]")
    io.check_size(rank, size, path, "label_rank", image)
    rank = io.integer_labels(rank, path, "label_rank", 0, 255)
    return np.moveaxis(rank == 1, -1, 0)


def load_umd_i_object(folder: str | Path, category_ids: dict[str, int] | None = None) -> Sample:
    """One ``dataset/<category>_<NN>/`` folder -> :class:`Sample`."""
    folder = Path(folder)
    m = _FOLDER.match(folder.name)
    if not m:
        raise DatasetError(f"{folder}: folder name is not <category>_<NN>")
    category = m["category"]
    files = _object_files(folder)
    image = io.read_rgb(files["rgb.jpg"])
    size = image.shape[:2]
    mask = io.read_binary_mask(files["mask.jpg"], threshold=128)
    io.check_size(mask, size, files["mask.jpg"], "mask", files["rgb.jpg"])
    if not mask.any():
        raise DatasetError(f"{files['mask.jpg']}: object mask is empty (no pixel >= 128)")
    depth = io.read_depth_mm(files["depth.png"])
    io.check_size(depth, size, files["depth.png"], "depth", files["rgb.jpg"])
    umd = read_label_rank(files["label_rank.npy"], size, files["rgb.jpg"])
    aff = np.zeros((NUM_AFFORDANCES, *size), bool)
    aff[:len(UMD_AFFORDANCES)] = umd
    masks = mask[None]
    cid = (category_ids or {}).get(category, -1)
    sample = Sample(
        image=image, depth=depth, masks=masks, boxes=masks_to_boxes(masks),
        category_ids=np.array([cid], np.int32), category_names=[category],
        grasps=np.zeros((1, 0, 5), np.float32), grasp_valid=np.zeros((1, 0), bool),
        affordance_masks=aff,
        meta={"name": folder.name, "category": category, "path": str(folder),
              "files": {k: str(v) for k, v in files.items()}},
    )
    sample.validate(str(folder))
    return sample


def umd_i_categories(root: str | Path) -> list[str]:
    """Sorted category names found under ``root`` (``category_ids`` index this list)."""
    names = {m["category"] for p in _dataset_dir(root).iterdir()
             if p.is_dir() and (m := _FOLDER.match(p.name))}
    return sorted(names)


def load_umd_i(root: str | Path) -> list[Sample]:
    """All UMD_i objects under ``root``, sorted by folder name.

    ``category_ids`` index :func:`umd_i_categories` (sorted names). Raises
    :class:`DatasetError` / :class:`MissingFileError` naming the file on broken data.
    """
    data = _dataset_dir(root)
    folders = sorted(p for p in data.iterdir() if p.is_dir() and _FOLDER.match(p.name))
    categories = umd_i_categories(data)
    ids = {c: i for i, c in enumerate(categories)}
    return [load_umd_i_object(f, ids) for f in folders]


def class_affordances_from_labels(samples: list[Sample], min_pixels: int = 1,
                                  rule: str = "any") -> dict[str, tuple[str, ...]]:
    """Class -> affordances that its label maps contain.

    A class has an affordance when ``rule`` = "any" (or "all") of its objects has at least
    ``min_pixels`` pixels of it. Affordances in vocabulary order.
    """
    if rule not in ("any", "all"):
        raise ValueError(f"rule must be 'any' or 'all', got {rule!r}")
    per_class: dict[str, list[np.ndarray]] = {}
    for s in samples:
        counts = s.affordance_masks[:len(UMD_AFFORDANCES)].reshape(len(UMD_AFFORDANCES), -1).sum(1)
        per_class.setdefault(s.category_names[0], []).append(counts >= min_pixels)
    reduce = np.any if rule == "any" else np.all
    return {c: tuple(a for a, on in zip(UMD_AFFORDANCES, reduce(np.stack(v), axis=0)) if on)
            for c, v in sorted(per_class.items())}


def affordance_classes(class_affordances: dict[str, tuple[str, ...]]) -> dict[str, tuple[str, ...]]:
    """Invert class -> affordances into affordance -> classes (UMD order, sorted classes)."""
    out = {a: tuple(sorted(c for c, affs in class_affordances.items() if a in affs))
           for a in UMD_AFFORDANCES}
    return {a: c for a, c in out.items() if c}


def class_affordance_differences(samples: list[Sample], min_pixels: int = 1) -> dict[str, dict[str, tuple[str, ...]]]:
    """Per class, affordances only in the README list and only in the labels."""
    labels = class_affordances_from_labels(samples, min_pixels)
    out = {}
    for c in sorted(set(labels) | set(UMD_I_CLASS_AFFORDANCES)):
        readme, lab = set(UMD_I_CLASS_AFFORDANCES.get(c, ())), set(labels.get(c, ()))
        if readme != lab:
            out[c] = {"readme_only": tuple(a for a in UMD_AFFORDANCES if a in readme - lab),
                      "labels_only": tuple(a for a in UMD_AFFORDANCES if a in lab - readme)}
    return out
