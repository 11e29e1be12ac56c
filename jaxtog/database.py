"""OS-TOG's object/task database: reference objects with part masks, and tasks.

The JSON format is OS-TOG's own::

    {"objects": [{"name": "hammer", "img_path": "hammer.png", "mask_path": "hammer_mask.png",
                  "affordances": [{"name": "grasp", "mask_path": "hammer_grasp.png"},
                                  {"name": "pound", "mask_path": "hammer_pound.png"}]}],
     "tasks":   [{"name": "handover", "constraints": "NOT grasp"},
                 {"name": "hammering", "constraints": "grasp"},
                 {"name": "transport", "constraints": ""}]}

Paths are relative to the JSON file's folder (absolute paths are kept). A task's
``constraints`` is one of

- ``""``       the whole object,
- ``"a"``      the object's part with affordance ``a``,
- ``"NOT a"``  the object minus its ``a`` part; the whole object where it has no ``a``.

Affordance names must be in :data:`jaxtog.affordances.AFFORDANCES`. :func:`load_database`
reads every image and mask once and validates the whole file, so a broken entry fails at
load time with a :class:`DatabaseError` naming the JSON file, the entry (``objects[2]
'hammer'``) and the field, never later inside the pipeline. An object mask must be
non-empty and every part mask must overlap its object; a database is a handful of curated
entries, so a broken one is an error rather than a skip. Adding an object or a task is
adding one entry: nothing is trained on the database.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from jaxtog.affordances import AFFORDANCES
from jaxtog.data import io

_NOT = "NOT"


class DatabaseError(io.DatasetError):
    """A database file or entry is invalid; the message names the file, entry and field."""


@dataclasses.dataclass(frozen=True)
class Constraint:
    """A parsed task constraint: ``kind`` is "whole", "part" or "not_part"."""

    kind: str
    affordance: str | None = None

    def __str__(self) -> str:
        if self.kind == "whole":
            return ""
        return self.affordance if self.kind == "part" else f"{_NOT} {self.affordance}"


@dataclasses.dataclass
class ReferenceObject:
    """One database object, with its pixels loaded.

    Attributes:
      name: unique object name.
      image: ``[H, W, 3] uint8`` RGB reference image.
      mask: ``[H, W] bool`` object mask.
      parts: affordance name -> ``[H, W] bool`` part mask (JSON order).
      img_path, mask_path, part_paths: the resolved files, for provenance.
    """

    name: str
    image: np.ndarray
    mask: np.ndarray
    parts: dict[str, np.ndarray]
    img_path: Path
    mask_path: Path
    part_paths: dict[str, Path]

    @property
    def affordances(self) -> tuple[str, ...]:
        return tuple(self.parts)


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    constraint: Constraint


@dataclasses.dataclass
class Database:
    """Objects and tasks by name (JSON order kept); ``path`` is the JSON file."""

    objects: dict[str, ReferenceObject]
    tasks: dict[str, Task]
    path: Path | None = None

    @property
    def object_names(self) -> list[str]:
        return list(self.objects)

    @property
    def task_names(self) -> list[str]:
        return list(self.tasks)


def parse_constraint(text: str, where: str = "constraints") -> Constraint:
    """``""`` / ``"a"`` / ``"NOT a"`` -> :class:`Constraint`; unknown affordance -> error.

    ``where`` prefixes the error message (the caller names the file, entry and field).
    """
    if not isinstance(text, str):
        raise DatabaseError(f"{where}: must be a string, got {type(text).__name__} {text!r}")
    words = text.split()
    if not words:
        return Constraint("whole")
    if words[0] == _NOT:
        if len(words) != 2:
            raise DatabaseError(f"{where}: {text!r} is not '{_NOT} <affordance>'")
        kind, aff = "not_part", words[1]
    elif len(words) == 1:
        kind, aff = "part", words[0]
    else:
        raise DatabaseError(f"{where}: {text!r} is not '', '<affordance>' or '{_NOT} <affordance>'")
    if aff not in AFFORDANCES:
        raise DatabaseError(f"{where}: unknown affordance {aff!r} in {text!r}; "
                            f"known: {', '.join(AFFORDANCES)}")
    return Constraint(kind, aff)


def _field(entry: Any, key: str, where: str, kind: type = str) -> Any:
    if not isinstance(entry, dict):
        raise DatabaseError(f"{where}: must be a JSON object, got {type(entry).__name__}")
    if key not in entry:
        raise DatabaseError(f"{where}: missing field {key!r}")
    value = entry[key]
    if not isinstance(value, kind):
        raise DatabaseError(f"{where}.{key}: must be {kind.__name__}, got {type(value).__name__} {value!r}")
    if kind is str and key != "constraints" and not value.strip():
        raise DatabaseError(f"{where}.{key}: is empty")
    return value


def _resolve(base: Path, rel: str) -> Path:
    p = Path(rel)
    return p if p.is_absolute() else base / p


def _read(loader, path: Path, where: str) -> np.ndarray:
    """Run an io reader, re-raising its error with the entry and field in front."""
    try:
        return loader(path)
    except io.MissingFileError:
        raise DatabaseError(f"{where}: file not found: {path}") from None
    except io.DatasetError as e:
        raise DatabaseError(f"{where}: unreadable image: {e}") from None


def _check_mask(mask: np.ndarray, image: np.ndarray, path: Path, where: str, image_path: Path) -> None:
    if mask.shape != image.shape[:2]:
        raise DatabaseError(f"{where}: mask {path} is {mask.shape[0]}x{mask.shape[1]} (HxW), "
                            f"the image is {image.shape[0]}x{image.shape[1]} ({image_path})")


def _load_object(entry: Any, base: Path, where: str) -> ReferenceObject:
    name = _field(entry, "name", where)
    where = f"{where} {name!r}"
    img_path = _resolve(base, _field(entry, "img_path", where))
    mask_path = _resolve(base, _field(entry, "mask_path", where))
    image = _read(io.read_rgb, img_path, f"{where}.img_path")
    mask = _read(io.read_binary_mask, mask_path, f"{where}.mask_path")
    _check_mask(mask, image, mask_path, f"{where}.mask_path", img_path)
    if not mask.any():
        raise DatabaseError(f"{where}.mask_path: mask {mask_path} is empty (no pixel >= 128)")
    affs = entry.get("affordances", [])
    if not isinstance(affs, list):
        raise DatabaseError(f"{where}.affordances: must be a list, got {type(affs).__name__}")
    parts: dict[str, np.ndarray] = {}
    part_paths: dict[str, Path] = {}
    for j, aff in enumerate(affs):
        aw = f"{where}.affordances[{j}]"
        aname = _field(aff, "name", aw)
        aw = f"{aw} {aname!r}"
        if aname not in AFFORDANCES:
            raise DatabaseError(f"{aw}.name: unknown affordance {aname!r}; known: {', '.join(AFFORDANCES)}")
        if aname in parts:
            raise DatabaseError(f"{aw}.name: duplicate affordance {aname!r} in object {name!r}")
        apath = _resolve(base, _field(aff, "mask_path", aw))
        amask = _read(io.read_binary_mask, apath, f"{aw}.mask_path")
        _check_mask(amask, image, apath, f"{aw}.mask_path", img_path)
        if not (amask & mask).any():
            # An empty part would make every task on it transfer nothing.
            raise DatabaseError(f"{aw}.mask_path: part mask {apath} has no pixel inside the object mask")
        parts[aname] = amask
        part_paths[aname] = apath
    return ReferenceObject(name=name, image=image, mask=mask, parts=parts,
                           img_path=img_path, mask_path=mask_path, part_paths=part_paths)


def _load_task(entry: Any, where: str) -> Task:
    name = _field(entry, "name", where)
    where = f"{where} {name!r}"
    text = _field(entry, "constraints", where)
    return Task(name=name, constraint=parse_constraint(text, f"{where}.constraints"))


def _read_json(path: Path) -> Any:
    try:
        return io.read_json(path, "database JSON")
    except io.MissingFileError:
        raise
    except io.DatasetError as e:                 # the same message, as this module's error
        raise DatabaseError(str(e)) from None


def database_from_dict(data: Any, base_dir: str | Path, source: str = "<database>") -> Database:
    """Validate a parsed database dict; paths resolve against ``base_dir``.

    Raises :class:`DatabaseError` naming ``source``, the entry and the field.
    """
    base = Path(base_dir)
    if not isinstance(data, dict):
        raise DatabaseError(f"{source}: top level must be a JSON object with 'objects' and 'tasks'")
    for key in ("objects", "tasks"):
        if key not in data:
            raise DatabaseError(f"{source}: missing top-level field {key!r}")
        if not isinstance(data[key], list):
            raise DatabaseError(f"{source}: {key!r} must be a list, got {type(data[key]).__name__}")
    objects: dict[str, ReferenceObject] = {}
    for i, entry in enumerate(data["objects"]):
        obj = _load_object(entry, base, f"{source}: objects[{i}]")
        if obj.name in objects:
            first = list(objects).index(obj.name)
            raise DatabaseError(f"{source}: objects[{i}].name: duplicate name {obj.name!r} "
                                f"(first at objects[{first}])")
        objects[obj.name] = obj
    tasks: dict[str, Task] = {}
    for i, entry in enumerate(data["tasks"]):
        task = _load_task(entry, f"{source}: tasks[{i}]")
        if task.name in tasks:
            first = list(tasks).index(task.name)
            raise DatabaseError(f"{source}: tasks[{i}].name: duplicate name {task.name!r} "
                                f"(first at tasks[{first}])")
        tasks[task.name] = task
    return Database(objects=objects, tasks=tasks)


def load_database(path: str | Path) -> Database:
    """Read and validate an OS-TOG database JSON; see the module docstring."""
    path = Path(path)
    db = database_from_dict(_read_json(path), path.parent, source=str(path))
    db.path = path
    return db


def _lookup(table: dict, name: str, what: str, db: Database):
    if name not in table:
        src = f"{db.path}: " if db.path else ""
        raise KeyError(f"{src}no {what} {name!r}; known: {', '.join(table) or '(none)'}")
    return table[name]


def reference_mask(db: Database, object_name: str, task_name: str) -> np.ndarray:
    """The region of the reference object to transfer for a task: ``[H, W] bool``.

    ``""`` -> the object mask; ``"a"`` -> the object's ``a`` part (restricted to the
    object); ``"NOT a"`` -> object and not ``a``, or the whole object when it has no
    ``a``. A task ``"a"`` on an object without an ``a`` part raises ValueError (there
    is nothing to transfer); :func:`task_applies` checks this beforehand.
    """
    obj = _lookup(db.objects, object_name, "object", db)
    task = _lookup(db.tasks, task_name, "task", db)
    c = task.constraint
    if c.kind == "whole":
        return obj.mask.copy()
    part = obj.parts.get(c.affordance)
    if c.kind == "part":
        if part is None:
            raise ValueError(f"task {task_name!r} needs affordance {c.affordance!r}, which object "
                             f"{object_name!r} lacks (it has: {', '.join(obj.affordances) or 'none'})")
        return part & obj.mask
    if part is None:
        return obj.mask.copy()
    return obj.mask & ~part


def task_applies(db: Database, object_name: str, task_name: str) -> bool:
    """Whether :func:`reference_mask` can be asked (False only for "a" without an a part)."""
    obj = _lookup(db.objects, object_name, "object", db)
    c = _lookup(db.tasks, task_name, "task", db).constraint
    return c.kind != "part" or c.affordance in obj.parts


def task_answerable(db: Database, object_name: str, task_name: str) -> bool:
    """Whether some grasp could answer the task: it applies (:func:`task_applies`) and its
    reference region is not empty. A "NOT a" task on an object whose ``a`` part is the whole
    object (the synthetic database: a banana, box, can, fruit or tape roll is all ``grasp``, so
    ``handover`` leaves nothing; a bowl or cup is all ``contain``) is asked legitimately, and
    :meth:`jaxtog.OSTOG.predict` says its region is empty; the evaluations leave such pairs out
    of their presentations and count them."""
    return task_applies(db, object_name, task_name) and bool(reference_mask(db, object_name, task_name).any())


def reference_image(db: Database, object_name: str, masked: bool = True) -> np.ndarray:
    """``[H, W, 3] uint8`` reference image, background zeroed when ``masked`` (as OS-TOG)."""
    obj = _lookup(db.objects, object_name, "object", db)
    return obj.image * obj.mask[..., None] if masked else obj.image.copy()


def database_to_dict(db: Database, base_dir: str | Path | None = None) -> dict[str, Any]:
    """The JSON dict of a database; paths relative to ``base_dir`` where they lie under it."""
    base = Path(base_dir) if base_dir is not None else (db.path.parent if db.path else None)

    def rel(p: Path) -> str:
        if base is not None:
            try:
                return str(Path(p).relative_to(base))
            except ValueError:
                pass
        return str(p)

    return {
        "objects": [{"name": o.name, "img_path": rel(o.img_path), "mask_path": rel(o.mask_path),
                     "affordances": [{"name": a, "mask_path": rel(o.part_paths[a])} for a in o.parts]}
                    for o in db.objects.values()],
        "tasks": [{"name": t.name, "constraints": str(t.constraint)} for t in db.tasks.values()],
    }
