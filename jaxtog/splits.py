"""Which images and categories a run trains and tests on, from an OCID-layout dataset.

The one place for the ``data_split`` rules that :mod:`train.gsmr`, :mod:`eval.gsmr` and
:mod:`train.matcher` share. An OCID-layout root holds ``data_split/*.txt`` (lines
``sequence,image``) and, in datasets made by :mod:`sim.make_dataset`,
``data_split/objectwise_categories.json``::

    {"train": [names], "held_out": [names], "train_ids": [ids], "held_out_ids": [ids]}

API:

* :func:`check_root` ``(root, what="--data") -> Path``: the folder exists and has a
  ``data_split`` folder, else a :class:`~jaxtog.data.io.DatasetError` naming it.
* :func:`resolve_split_file` ``(root, name, role, split="image") -> str``: the split file
  of ``role`` "training" or "validation". ``name`` if given (it must exist); else
  ``objectwise_<role>_0`` for ``split == "object"`` where the dataset has one (synthetic:
  scenes made only of training -- or only of held-out -- categories), then ``<role>_0``,
  then the only ``<role>*.txt``; several candidates or none is an error listing the
  folder's files.
* :func:`read_objectwise_categories` ``(root) -> ObjectwiseCategories | None``: the JSON
  above, validated (None when the dataset has none).
* :func:`evaluation_categories` ``(class_names, split, root=None) -> ids``: image-wise
  every category but GSMR-CNN's ignored OCID classes (5, 7, 11, 12, 16, 17; none for
  other class lists); object-wise the held-out ones: the dataset's ``held_out_ids`` when
  listed, else GSMR-CNN's draw (:func:`jaxtog.data.ocid.object_wise_split`, 30 %, seed 10).
* :func:`training_categories` ``(class_names, split, root=None) -> ids``: the image-wise
  set, minus the held-out ones when ``split == "object"`` (what ``eval.gsmr --split
  object`` tests is never trained on).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

from jaxtog.configs import ConfigError
from jaxtog.data.io import DatasetError, read_json
from jaxtog.data.ocid import GSMR_IGNORED_CLASSES, OCID_CLASSES, object_wise_split

ROLES = ("training", "validation")
SPLITS = ("image", "object")
OBJECTWISE_FILE = "objectwise_categories.json"


def check_root(root: str | Path, what: str = "--data") -> Path:
    """``root`` as a Path once it is a folder with ``data_split/``."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{what} {root}: no such folder")
    if not (root / "data_split").is_dir():
        raise DatasetError(f"{what} {root}: no data_split folder (is it an OCID-grasp layout?)")
    return root


def resolve_split_file(root: str | Path, name: str | None, role: str, split: str = "image") -> str:
    """The ``data_split`` file (stem) of ``role`` for ``split`` (module doc)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if split not in SPLITS:
        raise ConfigError(f"split must be 'image' or 'object', got {split!r}")
    split_dir = check_root(root, "dataset") / "data_split"
    if name:
        stem = Path(name).stem if Path(name).suffix == ".txt" else name
        if not (split_dir / f"{stem}.txt").is_file() and not Path(name).is_file():
            raise DatasetError(f"{split_dir}: no split file {name!r} "
                               f"(have {sorted(p.name for p in split_dir.glob('*.txt')) or 'nothing'})")
        return name
    prefer = ([f"objectwise_{role}_0"] if split == "object" else []) + [f"{role}_0"]
    for p in prefer:
        if (split_dir / f"{p}.txt").is_file():
            return p
    found = sorted(p.stem for p in split_dir.glob(f"{role}*.txt"))
    if len(found) == 1:
        return found[0]
    have = sorted(p.name for p in split_dir.glob("*.txt"))
    raise DatasetError(f"{split_dir}: no single {role} split file "
                       f"({'several: ' + ', '.join(found) if found else 'have ' + (', '.join(have) or 'nothing')}); "
                       "name one")


@dataclasses.dataclass(frozen=True)
class ObjectwiseCategories:
    """A dataset's own object-wise split; a field is None when the file lacks it."""

    path: Path
    train: tuple[str, ...] | None
    held_out: tuple[str, ...] | None
    train_ids: tuple[int, ...] | None
    held_out_ids: tuple[int, ...] | None


def read_objectwise_categories(root: str | Path) -> ObjectwiseCategories | None:
    """``root/data_split/objectwise_categories.json`` (module doc), or None if absent."""
    path = Path(root) / "data_split" / OBJECTWISE_FILE
    if not path.is_file():
        return None
    data = read_json(path)
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(data).__name__}")

    def field(key: str, kind: type):
        v = data.get(key)
        if v is None:
            return None
        if not isinstance(v, list) or not all(isinstance(x, kind) and not isinstance(x, bool) for x in v):
            raise DatasetError(f"{path}: {key!r} must be a list of {kind.__name__}, got {v!r}"[:300])
        return tuple(sorted(v)) if kind is int else tuple(v)

    out = ObjectwiseCategories(path, field("train", str), field("held_out", str),
                               field("train_ids", int), field("held_out_ids", int))
    if out.held_out is None and out.held_out_ids is None:
        raise DatasetError(f"{path}: lists neither 'held_out' names nor 'held_out_ids'")
    return out


def evaluation_categories(class_names: Sequence[str], split: str,
                          root: str | Path | None = None) -> tuple[int, ...]:
    """Category ids evaluated for ``split`` "image" or "object" (module doc)."""
    ocid = tuple(class_names) == OCID_CLASSES
    ignore = GSMR_IGNORED_CLASSES if ocid else ()
    cats = [c for c in range(1, len(class_names)) if c not in ignore]
    if split == "image":
        return tuple(cats)
    if split != "object":
        raise ConfigError(f"split must be 'image' or 'object', got {split!r}")
    listed = read_objectwise_categories(root) if root is not None else None
    if listed is not None:
        held = listed.held_out_ids
        if held is None:
            raise DatasetError(f"{listed.path}: expected 'held_out_ids' (a list of class ids)")
        bad = [c for c in held if not 0 < c < len(class_names)]
        if bad or not held:
            raise DatasetError(f"{listed.path}: held_out_ids {list(held)} must be non-empty class ids in "
                               f"1..{len(class_names) - 1}")
        return held
    return object_wise_split(cats, ignore=())[1]


def training_categories(class_names: Sequence[str], split: str,
                        root: str | Path | None = None) -> tuple[int, ...]:
    """Category ids trained on for ``split`` (module doc)."""
    cats = evaluation_categories(class_names, "image", root)
    if split == "object":
        held = set(evaluation_categories(class_names, "object", root))
        cats = tuple(c for c in cats if c not in held)
    elif split != "image":
        raise ConfigError(f"split must be 'image' or 'object', got {split!r}")
    return cats
