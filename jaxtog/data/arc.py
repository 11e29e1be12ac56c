"""Reader for the ARC 2017 cross-domain image-matching data (Zeng et al., ICRA 2018).

The layout below is what the authors' code reads (andyzeng/arc-robot-vision,
``image-matching/``: ``DataLoader.lua``, ``train.lua``, ``test.lua``, ``evaluateModel.m``,
``evaluateTwoStage.m``), checked file by file; the dataset itself is distributed from the
project page (arc.cs.princeton.edu) and is not shipped here. ``root`` is the ``data``
folder::

    <root>/train-imgs.txt             observed (camera) training images, one path a line
    <root>/train-labels.txt           their object labels, one integer a line (1-based)
    <root>/train-product-imgs.txt     product (reference) images of the training objects
    <root>/train-product-labels.txt
    <root>/test-imgs.txt              observed test images
    <root>/test-labels.txt            their labels: 1-based index into the sorted
                                      folder names of test-item-data/
    <root>/test-product-imgs.txt      product images of every test object
    <root>/test-product-labels.txt
    <root>/test-other-objects-list.txt
                                      per test image, the labels of the objects that were
                                      in the bin (its candidate list, "1 vs 20"); read with
                                      MATLAB's dlmread, so commas or blanks separate and
                                      trailing 0s pad short rows
    <root>/train-imgs/<Object>/...    the training images, one folder per object; the
                                      folder names are the known objects
    <root>/test-item-data/<Object>/   one folder per test object (sorted = label order)
    <root>/train-item-data/<Object>/  (used for the known list when train-imgs/ has no
                                      object folders)

Paths in the ``*-imgs.txt`` lists are relative to the folder the scripts run from, the
parent of ``data`` (e.g. ``data/train-imgs/...``); this reader also accepts paths relative
to ``root`` itself, or absolute. A test object is *known* when its folder name, lowercased,
is one of the known (training) folder names lowercased -- the rule of evaluateModel.m.

The brief for this module guessed split files named ``train-split.txt`` /
``test-split.txt``: the authors' code reads none; the split is the pair of list files above.

Observed images are 640x480 camera frames that the reference crops to the bin region
``(x1, y1, x2, y2) = (120, 30, 520, 430)`` (``image.crop(img,120,30,520,430)`` in
test.lua) before resizing; product images are used whole. No masks exist, so a
segment is the whole (cropped) image. Errors name the list file and line: the lists are
aligned line by line (image i has label i and candidate row i), so a bad line is an error,
not a skip. Labels are ASCII integers 1 .. 2**31 - 1 (and at most the number of
test-item-data folders for the test split, candidates included).
"""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import cv2
import numpy as np

from jaxtog.data import io
from jaxtog.data.io import DatasetError
from jaxtog.data.segments import SegmentSet

OBSERVED_CROP = (120, 30, 520, 430)
SPLITS = ("train", "test")
MAX_LABEL = int(np.iinfo(np.int32).max)


@dataclasses.dataclass
class ArcSplit:
    """One split of the ARC image-matching data.

    Attributes:
      images: observed image paths; ``labels [N] int32`` their 1-based object labels.
      product_images: reference image paths; ``product_labels [M] int32``.
      class_names: label l -> ``class_names[l - 1]`` (test split: sorted
        ``test-item-data`` folders; train split: None, the lists carry no names).
      known: for the test split, ``[num_classes] bool`` whether label l (index l - 1) is a
        known object; None for train.
      candidates: for the test split, per observed image the labels allowed as its match
        (``test-other-objects-list.txt``); None when that file is absent or for train.
    """

    split: str
    images: list[Path]
    labels: np.ndarray
    product_images: list[Path]
    product_labels: np.ndarray
    class_names: list[str] | None = None
    known: np.ndarray | None = None
    candidates: list[tuple[int, ...]] | None = None


def _label(token: str, where: str, what: str = "label") -> int:
    value = io.parse_int(token)
    if value is None or not 1 <= value <= MAX_LABEL:
        raise DatasetError(f"{where}: {what} must be a positive integer (at most {MAX_LABEL}), got {token!r}")
    return value


def _resolve_image(root: Path, rel: str, where: str) -> Path:
    p = Path(rel)
    for cand in ([p] if p.is_absolute() else [root.parent / p, root / p]):
        try:
            if cand.is_file():
                return cand
        except OSError:                  # e.g. a name longer than the file system allows
            continue
    raise io.MissingFileError(f"{where}: image {rel!r} not found (tried relative to {root.parent} and {root})")


def read_image_list(root: str | Path, images_file: str, labels_file: str) -> tuple[list[Path], np.ndarray]:
    """A ``*-imgs.txt`` / ``*-labels.txt`` pair -> (paths, ``[N] int32`` labels)."""
    root = Path(root)
    ipath = io.require_file(root / images_file, "ARC image list")
    lpath = io.require_file(root / labels_file, "ARC label list")
    imgs, labs = io.text_lines(ipath, "ARC image list"), io.text_lines(lpath, "ARC label list")
    if len(imgs) != len(labs):
        raise DatasetError(f"{ipath} has {len(imgs)} images but {lpath} has {len(labs)} labels")
    paths = [_resolve_image(root, line, f"{ipath}:{n}") for n, line in imgs]
    labels = [_label(line, f"{lpath}:{n}") for n, line in labs]
    return paths, np.asarray(labels, np.int32)


def read_candidates(path: str | Path, num_classes: int | None = None) -> list[tuple[int, ...]]:
    """``test-other-objects-list.txt`` -> per line the candidate labels (0 padding dropped).

    Labels are integers (dlmread may write ``3.0``); with ``num_classes`` each must be at
    most that.
    """
    out = []
    top = MAX_LABEL if num_classes is None else num_classes
    for n, line in io.text_lines(path, "ARC candidate list"):
        toks = [re.sub(r"\.0*$", "", t) for t in re.split(r"[,\s]+", line) if t]
        values = [io.parse_int(t) for t in toks]
        if any(v is None or v < 0 for v in values):
            raise DatasetError(f"{path}:{n}: candidate labels must be integers, got {line!r}")
        if any(v > top for v in values):
            raise DatasetError(f"{path}:{n}: candidate label {max(values)} above the {top} test objects")
        out.append(tuple(v for v in values if v > 0))
    return out


def _folders(path: Path) -> list[str]:
    return sorted(p.name for p in path.iterdir() if p.is_dir()) if path.is_dir() else []


def known_objects(root: str | Path) -> list[str]:
    """Lowercased names of the training objects (``train-imgs/`` or ``train-item-data/`` folders)."""
    root = Path(root)
    names = _folders(root / "train-imgs") or _folders(root / "train-item-data")
    if not names:
        raise io.MissingFileError(f"{root}: no object folders in train-imgs/ or train-item-data/ "
                                  "to tell known from novel objects")
    return [n.lower() for n in names]


def load_arc(root: str | Path, split: str = "train") -> ArcSplit:
    """Read one split (``"train"`` or ``"test"``) of the layout in the module docstring."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    root = io.require_dir(root, "ARC image-matching data folder")
    images, labels = read_image_list(root, f"{split}-imgs.txt", f"{split}-labels.txt")
    prods, prod_labels = read_image_list(root, f"{split}-product-imgs.txt", f"{split}-product-labels.txt")
    out = ArcSplit(split, images, labels, prods, prod_labels)
    if split == "train":
        return out
    names = _folders(io.require_dir(root / "test-item-data", "test-item-data folder"))
    top = int(max(labels.max(initial=0), prod_labels.max(initial=0)))
    if top > len(names):
        raise DatasetError(f"{root}: label {top} but test-item-data/ has only {len(names)} object folders")
    known = set(known_objects(root))
    out.class_names = names
    out.known = np.array([n.lower() in known for n in names], bool)
    cand = root / "test-other-objects-list.txt"
    if cand.is_file():
        out.candidates = read_candidates(cand, len(names))
        if len(out.candidates) != len(images):
            raise DatasetError(f"{cand} has {len(out.candidates)} lines for {len(images)} test images")
    return out


def read_observed(path: str | Path, crop: tuple[int, int, int, int] | None = OBSERVED_CROP) -> np.ndarray:
    """An observed image, cropped to the bin region like the reference: ``[h, w, 3] uint8``."""
    img = io.read_rgb(path)
    if crop is None:
        return img
    x1, y1, x2, y2 = crop
    if img.shape[0] < y2 or img.shape[1] < x2:
        raise DatasetError(f"{path}: image is {img.shape[0]}x{img.shape[1]} (HxW), too small for the "
                           f"crop {crop}; pass crop=None for pre-cropped images")
    return img[y1:y2, x1:x2]


def _square(img: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Aspect-kept resize into a centred ``size`` x ``size`` canvas (as segments do),
    with the mask of the image area."""
    h, w = img.shape[:2]
    s = size / max(h, w)
    rw, rh = max(1, round(w * s)), max(1, round(h * s))
    small = cv2.resize(img, (rw, rh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    out = np.zeros((size, size, 3), np.uint8)
    mask = np.zeros((size, size), bool)
    ox, oy = (size - rw) // 2, (size - rh) // 2
    out[oy:oy + rh, ox:ox + rw] = small
    mask[oy:oy + rh, ox:ox + rw] = True
    return out, mask


def arc_segments(split: ArcSplit, size: int = 256, products: bool = False,
                 crop: tuple[int, int, int, int] | None = OBSERVED_CROP) -> SegmentSet:
    """Observed (or product) images of a split as a :class:`SegmentSet` (whole-image masks).

    Categories are ``str(label)`` (or the class name when the split has names).
    """
    paths, labels = (split.product_images, split.product_labels) if products else (split.images, split.labels)
    imgs, masks, cats = [], [], []
    for p, lab in zip(paths, labels):
        img = io.read_rgb(p) if products else read_observed(p, crop)
        seg, mask = _square(img, size)
        imgs.append(seg)
        masks.append(mask)
        cats.append(split.class_names[lab - 1] if split.class_names else str(int(lab)))
    if not imgs:
        return SegmentSet(np.zeros((0, size, size, 3), np.uint8), np.zeros((0, size, size), bool), [], [])
    images, masks = np.stack(imgs), np.stack(masks)
    return SegmentSet(images, masks, cats, [str(p) for p in paths])
