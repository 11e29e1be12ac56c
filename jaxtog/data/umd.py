"""UMD part-affordance dataset reader (Myers et al., ICRA 2015), the full "tools" set.

Layout (``part-affordance-dataset/`` as distributed)::

    <root>/tools/<obj>_<NN>/<obj>_<NN>_<frame>_rgb.jpg     colour image, 640x480
                            <obj>_<NN>_<frame>_depth.png   uint16 depth, millimetres
                            <obj>_<NN>_<frame>_label.mat   'gt_label': [H, W] ids 0-7
    <root>/category_split.txt   lines "<1|2> <object or category>": 1 train, 2 test
    <root>/novel_split.txt      same format; the split by unseen categories

Label ids: 0 background, 1 grasp, 2 cut, 3 scoop, 4 contain, 5 pound, 6 support,
7 wrap-grasp -- :data:`jaxtog.affordances.AFFORDANCES` keeps these ids, so channel k of
``affordance_masks`` is ``gt_label == k + 1`` (channels 7-13 False). Frames are those with a
``label.mat`` (an rgb without one is counted, not read). The object mask is
``gt_label > 0``; ``category_ids`` index :data:`UMD_CATEGORIES`. Other files
(``label_rank.mat``, ``clutter/``) are ignored.

A ``gt_label`` that is not a 2-D array of whole numbers 0-7 (NaN, fractions, complex,
structs, cells, strings) raises :class:`DatasetError` naming the file; a frame whose
``gt_label`` is all background has no instance (counted as a skip).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from jaxtog.affordances import NUM_AFFORDANCES, UMD_AFFORDANCES
from jaxtog.data import io
from jaxtog.data.io import DatasetError
from jaxtog.data.schema import Sample, SkipCounter, finish_sample, masks_to_boxes

UMD_CATEGORIES: tuple[str, ...] = (
    "bowl", "cup", "hammer", "knife", "ladle", "mallet", "mug", "pot", "saw", "scissors",
    "scoop", "shears", "shovel", "spoon", "tenderizer", "trowel", "turner",
)
_OBJECT = re.compile(r"^(?P<category>[a-z]+)_(?P<nn>\d+)$")


def read_label_mat(path: str | Path) -> np.ndarray:
    """``label.mat`` -> ``[H, W] int32`` affordance ids 0-7 from its ``gt_label``."""
    import scipy.io
    path = io.require_file(path, "label.mat")
    try:
        mat = scipy.io.loadmat(str(path))
    except Exception as e:                                   # scipy raises many kinds
        raise DatasetError(f"{path}: cannot read MATLAB file ({type(e).__name__}: {e})") from None
    if "gt_label" not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise DatasetError(f"{path}: no 'gt_label' variable (has {keys})")
    label = np.asarray(mat["gt_label"])
    if label.ndim != 2:
        raise DatasetError(f"{path}: gt_label has shape {label.shape}, expected [H, W]")
    return io.integer_labels(label, path, "gt_label", 0, len(UMD_AFFORDANCES))


def read_umd_split(path: str | Path) -> dict[str, str]:
    """Split file -> {object or category name: "train" | "test"}; bad lines name file:line."""
    out = {}
    for lineno, line in io.text_lines(path, "split file"):
        f = line.split()
        if len(f) != 2 or f[0] not in ("1", "2"):
            raise DatasetError(f"{path}:{lineno}: expected '<1|2> <name>', got {line!r}")
        out[f[1]] = "train" if f[0] == "1" else "test"
    return out


def label_to_affordance_masks(label: np.ndarray) -> np.ndarray:
    """``[H, W]`` ids 0-7 -> ``[14, H, W] bool`` over the project's vocabulary."""
    ids = np.arange(1, NUM_AFFORDANCES + 1)[:, None, None]
    return label[None] == ids


class UMD(io.ItemReader):
    """UMD frames as :class:`Sample` s, sorted by path.

    Args:
      root: the dataset folder holding ``tools/``.
      split: None (all), "category" or "novel" (``<split>_split.txt``), or a split file path.
      subset: "train" or "test" when ``split`` is given.
      every: keep every ``every``-th labelled frame of each object (the set is ~28k frames).
    """

    name = "UMD"

    def __init__(self, root: str | Path, split: str | Path | None = None, subset: str = "train",
                 *, every: int = 1, load_depth: bool = True):
        self.root = io.require_dir(root, "UMD root")
        tools = io.require_dir(self.root / "tools", "UMD tools/ folder")
        if subset not in ("train", "test"):
            raise ValueError(f"subset must be 'train' or 'test', got {subset!r}")
        assign = None
        if split is not None:
            p = Path(split)
            assign = read_umd_split(p if p.is_file() else self.root / f"{split}_split.txt")
        self._init_counters()
        self.items = []
        for obj in sorted(d for d in tools.iterdir() if d.is_dir()):
            m = _OBJECT.match(obj.name)
            if not m:
                continue
            if m["category"] not in UMD_CATEGORIES:
                raise DatasetError(f"{obj}: unknown UMD category {m['category']!r}")
            if assign is not None:
                side = assign.get(obj.name, assign.get(m["category"]))
                if side is None:
                    self.skips.skip("object in no split line, left out", str(obj))
                if side != subset:
                    continue
            frames = []
            for rgb in sorted(obj.glob(f"{obj.name}_*_rgb.jpg")):
                if Path(str(rgb)[:-len("rgb.jpg")] + "label.mat").is_file():
                    frames.append(rgb)
                else:
                    self.notes.skip("frame without label.mat", str(rgb))
            self.items += frames[::every]
        self.load_depth = load_depth

    def _load(self, index: int, skips: SkipCounter, notes: SkipCounter) -> Sample:
        rgb = self.items[index]
        stem = str(rgb)[:-len("rgb.jpg")]
        image = io.read_rgb(rgb)
        size = image.shape[:2]
        label = read_label_mat(stem + "label.mat")
        io.check_size(label, size, stem + "label.mat", "gt_label", rgb)
        depth = None
        if self.load_depth:
            depth = io.read_depth_mm(stem + "depth.png")
            io.check_size(depth, size, stem + "depth.png", "depth", rgb)
        obj = rgb.parent.name
        category = _OBJECT.match(obj)["category"]
        masks = (label > 0)[None]
        sample = Sample(image=image, depth=depth, masks=masks, boxes=masks_to_boxes(masks),
                        category_ids=np.array([UMD_CATEGORIES.index(category)], np.int32),
                        category_names=[category],
                        grasps=np.zeros((1, 0, 5), np.float32), grasp_valid=np.zeros((1, 0), bool),
                        affordance_masks=label_to_affordance_masks(label),
                        meta={"path": str(rgb), "name": obj, "category": category,
                              "frame": rgb.name[len(obj) + 1:-len("_rgb.jpg")], "dataset": "umd"})
        return finish_sample(sample, skips, str(rgb))
