"""Small file readers shared by the dataset readers.

Every function here fails with a :class:`DatasetError` (or :class:`MissingFileError` for
absent files) whose message names the file -- and, for text files, the line -- and says
what is wrong, so a broken dataset never surfaces as a crash deep inside numpy or JAX.

The rule every reader follows: a file that cannot be read raises :class:`DatasetError`
naming it; a record that is wrong (a grasp, an instance, a depth pixel) is left out and
counted in the reader's :class:`~jaxtog.data.schema.SkipCounter` with its reason; nothing
non-finite, non-positive-sized or far outside the image reaches a Sample (the grasp and
box checks are in :mod:`jaxtog.data.schema`, the file-level ones here). Depth: a NaN, inf,
negative or over-1-km value becomes 0, the "no reading" value of every depth format here,
and is counted per pixel (:func:`clean_depth`).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Iterator, Sequence

import cv2
import numpy as np

from jaxtog.data.schema import SkipCounter, clean_grasps
from jaxtog.geometry import corners_to_grasp


class DatasetError(ValueError):
    """A dataset file is malformed; the message names the file (and line)."""


class MissingFileError(DatasetError, FileNotFoundError):
    """A file the layout requires is absent."""


# Depth beyond this many metres is a corrupt value, not a reading (see clean_depth).
MAX_DEPTH_M = 1000.0
SKIP_BAD_DEPTH = "depth pixel NaN/inf/negative/over 1 km, set to 0 (no reading)"
_INT = re.compile(r"-?[0-9]{1,18}")
# An ASCII decimal number (parse_float); nan/inf are spelled out so that callers can count
# and skip them.
_FLOAT = re.compile(r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|nan|inf|infinity)",
                    re.IGNORECASE)
# A rectangle file as text_lines leaves it (stripped non-blank lines joined by newlines)
# when every line is two ASCII numbers separated by spaces or tabs: read_rectangles parses
# such a file in one pass and anything else line by line (which names the bad line).
_NUM = _FLOAT.pattern
_TWO_NUMBER_LINES = re.compile(rf"{_NUM}[ \t]+{_NUM}(?:\n{_NUM}[ \t]+{_NUM})*", re.IGNORECASE)
# No value of any file here needs more digits; int() of a longer one is slow (CPython
# refuses beyond 4300 digits anyway, with advice meant for programmers, not users).
MAX_JSON_INT_DIGITS = 100
# A "\udXXX" escape in JSON text: json.loads turns an unpaired one into a lone surrogate,
# a str that cannot be printed or used as a path (UnicodeEncodeError far from the file).
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F]")


def _exists(path: Path, test, what: str) -> bool:
    try:
        return test(path)
    except OSError as e:              # e.g. a name longer than the file system allows
        raise MissingFileError(f"{path}: cannot look up {what} ({e.strerror or e})") from None


def require_file(path: str | Path, what: str = "file") -> Path:
    """``path`` as a Path; raises :class:`MissingFileError` if it is not a file."""
    path = Path(path)
    if not _exists(path, Path.is_file, what):
        raise MissingFileError(f"{path}: missing {what}")
    return path


def require_dir(path: str | Path, what: str = "folder") -> Path:
    path = Path(path)
    if not _exists(path, Path.is_dir, what):
        raise MissingFileError(f"{path}: missing {what}")
    return path


def read_bytes(path: str | Path, what: str = "file") -> bytes:
    """The bytes of a required file; OS errors become :class:`DatasetError` naming it."""
    path = require_file(path, what)
    try:
        return path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read {what} ({e.strerror or e})") from None


def text_lines(path: str | Path, what: str = "text file") -> list[tuple[int, str]]:
    """``[(line number, stripped line)]`` of the non-blank lines of a UTF-8 text file.

    The one way readers open text: a file that is not UTF-8 raises :class:`DatasetError`
    naming it (never a bare UnicodeDecodeError).
    """
    path = Path(path)
    try:
        text = read_bytes(path, what).decode("utf-8")
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: {what} is not UTF-8 text (byte {e.start}: {e.reason})") from None
    return [(i, line.strip()) for i, line in enumerate(text.splitlines(), start=1) if line.strip()]


def _json_int(token: str) -> int:
    digits = len(token) - token.startswith("-")
    if digits > MAX_JSON_INT_DIGITS:
        raise ValueError(f"an integer of {digits} digits")
    return int(token)


def _json_float(token: str) -> float:
    value = float(token)
    if not math.isfinite(value):                 # 1e999: valid JSON, but not a double
        raise ValueError(f"number {token[:20]!r} overflows a 64-bit float")
    return value


def _json_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _has_lone_surrogate(value: Any) -> bool:
    stack = [value]
    while stack:                                 # iterative: the value may be deep
        v = stack.pop()
        if isinstance(v, str):
            try:
                v.encode("utf-8")
            except UnicodeEncodeError:
                return True
        elif isinstance(v, dict):
            stack.extend(v)
            stack.extend(v.values())
        elif isinstance(v, list):
            stack.extend(v)
    return False


def read_json(path: str | Path, what: str | None = None) -> Any:
    """The parsed JSON of ``path``; every way it cannot be used raises :class:`DatasetError` naming it.

    The one way the library and ``sim`` open a JSON file. Each of these is a one-line
    error, e.g. ``"PATH: WHAT is not valid JSON (Expecting value at line 3 column 5)"``:
    missing or unreadable; not UTF-8 (a byte-order mark is fine); not JSON; nested too
    deeply for the parser (a RecursionError otherwise); an integer of more than
    :data:`MAX_JSON_INT_DIGITS` digits; a ``NaN`` / ``Infinity`` literal or a number that
    overflows a double (``json.loads`` returns a non-finite float for both); a string
    with an unpaired surrogate escape (``"\\ud800"``: a str that cannot be printed or
    used as a path). ``what`` says what the file is ("scene JSON"); None when its name
    says it (``config.json``).
    """
    path = Path(path)
    data = read_bytes(path, what or "JSON file")
    subject = f"{what} is " if what else ""
    try:
        text = data.decode("utf-8-sig")          # a byte-order mark is UTF-8 too
        value = json.loads(text, parse_int=_json_int, parse_float=_json_float,
                           parse_constant=_json_constant)
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: {subject}not UTF-8 text (byte {e.start}: {e.reason})") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: {subject}not valid JSON ({e.msg} at line {e.lineno} "
                           f"column {e.colno})") from None
    except RecursionError:
        raise DatasetError(f"{path}: {subject}nested too deeply to parse") from None
    except ValueError as e:                      # raised by the three hooks above
        raise DatasetError(f"{path}: {subject}not valid JSON ({e})") from None
    if _SURROGATE_ESCAPE.search(text) and _has_lone_surrogate(value):
        raise DatasetError(f"{path}: {subject}not valid JSON (a string holds an unpaired "
                           "\\uD800-\\uDFFF escape)")
    return value


def parse_int(token: str) -> int | None:
    """An ASCII decimal integer (optional '-', at most 18 digits) or None.

    Stricter than ``int()``/``str.isdigit()``, which accept '²', Arabic-Indic digits,
    '1_000' and numbers of any length.
    """
    return int(token) if _INT.fullmatch(token) else None


def parse_float(token: str) -> float | None:
    """An ASCII decimal number (``-1.5``, ``.5``, ``2e-3``, ``nan``, ``inf``) or None.

    Stricter than ``float()``, which accepts Arabic-Indic or full-width digits and
    ``1_000``. ``nan``/``inf`` parse: callers count and skip them.
    """
    return float(token) if _FLOAT.fullmatch(token) else None


def _imread(path: str | Path, flags: int, what: str) -> np.ndarray:
    # np.frombuffer + imdecode copes with any path characters and never returns a partial
    # image silently: a truncated or foreign file gives None.
    data = np.frombuffer(read_bytes(path, what), np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise DatasetError(f"{path}: cannot decode {what} (empty, truncated or not an image)")
    return img


def read_rgb(path: str | Path) -> np.ndarray:
    """Colour image -> ``[H, W, 3] uint8`` RGB (grey images are expanded)."""
    img = _imread(path, cv2.IMREAD_COLOR, "colour image")
    if img.dtype != np.uint8:
        raise DatasetError(f"{path}: colour image has dtype {img.dtype}, expected 8-bit")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)          # ~20x faster than a reversed-stride copy


def read_gray(path: str | Path, what: str = "grey image") -> np.ndarray:
    """Single-channel 8-bit image -> ``[H, W] uint8`` (colour files are converted)."""
    img = _imread(path, cv2.IMREAD_GRAYSCALE, what)
    return img


def read_binary_mask(path: str | Path, threshold: int = 128) -> np.ndarray:
    """Mask image (png or lossy jpg) -> ``[H, W] bool``, pixel >= ``threshold``."""
    return read_gray(path, "mask image") >= threshold


def read_label_image(path: str | Path, what: str = "label image") -> np.ndarray:
    """Label/id png kept at its stored depth -> ``[H, W]`` int32 (first channel if colour)."""
    img = _imread(path, cv2.IMREAD_UNCHANGED, what)
    if img.ndim == 3:
        # Some tools save grey label maps as RGB with equal channels; anything else is
        # not a label map.
        if img.shape[2] >= 3 and not (np.array_equal(img[..., 0], img[..., 1])
                                      and np.array_equal(img[..., 0], img[..., 2])):
            raise DatasetError(f"{path}: {what} has {img.shape[2]} differing channels, "
                               "expected one id per pixel")
        img = img[..., 0]
    if img.dtype.kind not in "ui":
        raise DatasetError(f"{path}: {what} has dtype {img.dtype}, expected integer ids")
    return img.astype(np.int32)


def label_ids(labels: np.ndarray) -> np.ndarray:
    """The sorted distinct values of an integer label map ``[H, W]``, in its dtype:
    ``np.unique(labels)``, by a histogram when the ids are small non-negative numbers (a
    few times faster on a 640x480 map; the data loader does it for every image)."""
    labels = np.asarray(labels)
    if labels.size and labels.dtype.kind in "ui" and labels.min() >= 0 and labels.max() < 1 << 16:
        return np.flatnonzero(np.bincount(labels.ravel())).astype(labels.dtype)
    return np.unique(labels)


def read_depth_mm(path: str | Path) -> np.ndarray:
    """uint16 depth png in millimetres -> ``[H, W] float32`` metres (0 stays 0 = no reading)."""
    img = _imread(path, cv2.IMREAD_ANYDEPTH, "depth image")
    if img.ndim != 2:
        raise DatasetError(f"{path}: depth image has shape {img.shape}, expected one channel")
    if img.dtype != np.uint16:
        raise DatasetError(f"{path}: depth image has dtype {img.dtype}, expected uint16 millimetres")
    return img.astype(np.float32) / 1000.0


def read_depth_float(path: str | Path, skips: SkipCounter, scale: float = 1.0) -> np.ndarray:
    """Float (e.g. tiff) depth -> ``[H, W] float32`` times ``scale``, cleaned by :func:`clean_depth`."""
    img = _imread(path, cv2.IMREAD_ANYDEPTH, "depth image")
    if img.ndim != 2:
        raise DatasetError(f"{path}: depth image has shape {img.shape}, expected one channel")
    with np.errstate(over="ignore", invalid="ignore"):
        depth = img.astype(np.float32) * np.float32(scale)
    return clean_depth(depth, path, skips)


def clean_depth(depth: np.ndarray, path: str | Path, skips: SkipCounter) -> np.ndarray:
    """``[H, W]`` depth in metres with NaN, inf, negative and > :data:`MAX_DEPTH_M` values set to 0.

    0 is "no reading" in every depth format here, so a bad pixel becomes a missing one
    rather than rejecting the image; each such pixel is counted in ``skips`` (a
    SkipCounter) under :data:`SKIP_BAD_DEPTH`.
    """
    depth = np.asarray(depth, np.float32)
    with np.errstate(invalid="ignore"):
        bad = ~(np.isfinite(depth) & (depth >= 0) & (depth <= MAX_DEPTH_M))
    n = int(bad.sum())
    if n:
        depth = np.where(bad, np.float32(0), depth)
        skips.skip(SKIP_BAD_DEPTH, f"{path} ({n} pixels)", n)
    return depth


def integer_labels(arr: np.ndarray, path: str | Path, what: str, low: int, high: int) -> np.ndarray:
    """A label array (e.g. from .mat or .npy) -> int32, if every value is an integer in [low, high].

    Integer and bool arrays are accepted, float arrays only when all values are whole
    numbers (NaN is not: cast, it would become -2147483648); any other dtype (structured,
    complex, strings, objects) raises :class:`DatasetError` naming ``path``.
    """
    arr = np.asarray(arr)
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all() or (arr != np.round(arr)).any():
            raise DatasetError(f"{path}: {what} has NaN/inf or fractional values, expected integer labels")
    elif arr.dtype.kind not in "uib":
        raise DatasetError(f"{path}: {what} has dtype {arr.dtype}, expected integer labels")
    if arr.size and (arr.min() < low or arr.max() > high):
        raise DatasetError(f"{path}: {what} ids span {arr.min():g}..{arr.max():g}, expected {low}..{high}")
    return arr.astype(np.int32)


def check_size(arr: np.ndarray, size: tuple[int, int], path: str | Path, what: str,
               image: str | Path | None = None) -> None:
    """Raise naming ``path`` (and ``image``, the file ``size`` came from) unless ``arr`` is ``size`` = (H, W)."""
    if tuple(arr.shape[:2]) != tuple(size):
        of = f" ({image})" if image is not None else ""
        raise DatasetError(f"{path}: {what} is {arr.shape[0]}x{arr.shape[1]} (HxW), "
                           f"the image is {size[0]}x{size[1]}{of}")


def number_lines(path: str | Path, sep: str | None = None,
                 columns: int | Sequence[int] | None = None,
                 lines: Sequence[tuple[int, str]] | None = None) -> Iterator[tuple[int, list[float]]]:
    """Yield ``(line_number, values)`` for every non-blank line of a numeric text file.

    ``sep`` splits fields (None = any whitespace). ``columns`` (an int or allowed ints)
    checks the field count. A field that is not an ASCII decimal number (``float()`` also
    takes Arabic-Indic or full-width digits and ``1_000``) or a wrong count raises
    :class:`DatasetError` naming ``file:line``. ``nan`` and ``inf`` parse (callers count
    and skip them). ``lines``: the file's :func:`text_lines` when the caller has read them.
    """
    allowed = None if columns is None else ({columns} if isinstance(columns, int) else set(columns))
    for lineno, line in (text_lines(path, "annotation file") if lines is None else lines):
        fields = [f.strip() for f in (line.split(sep) if sep else line.split())]
        if allowed is not None and len(fields) not in allowed:
            raise DatasetError(f"{path}:{lineno}: expected {' or '.join(map(str, sorted(allowed)))} "
                               f"numbers, got {len(fields)}: {line!r}")
        values = [parse_float(f) for f in fields]
        if None in values:
            raise DatasetError(f"{path}:{lineno}: non-numeric field in {line!r}")
        yield lineno, values


def read_rectangles(path: str | Path, skips=None) -> tuple[np.ndarray, list[int]]:
    """Cornell/OCID rectangle file -> ``([R, 4, 2] float64 corners, [R] first line numbers)``.

    Each rectangle is 4 consecutive ``x y`` lines (p0->p1 the opening edge). A rectangle
    with any NaN is skipped -- counted in ``skips`` (a SkipCounter) when given -- and the
    rest of the file is still read. A line count that is not a multiple of 4 raises
    :class:`DatasetError` naming the file and the incomplete rectangle's first line.
    """
    lines = text_lines(path, "annotation file")
    joined = "\n".join(line for _, line in lines)
    if _TWO_NUMBER_LINES.fullmatch(joined):
        # the usual file: one pass; float() is what parse_float applies after the same pattern
        values = np.fromiter(map(float, joined.split()), np.float64).reshape(-1, 2)
        linenos = [n for n, _ in lines]
    else:                      # anything else line by line, which names the bad line
        rows = list(number_lines(path, columns=2, lines=lines))
        values = np.asarray([v for _, v in rows], np.float64).reshape(-1, 2)
        linenos = [n for n, _ in rows]
    if len(values) % 4:
        start = linenos[len(values) - len(values) % 4]
        raise DatasetError(f"{path}:{start}: truncated rectangle, {len(values)} point lines "
                           "is not a multiple of 4")
    corners, starts = values.reshape(-1, 4, 2), linenos[::4]
    finite = np.isfinite(corners).all(axis=(1, 2))
    if skips is not None:
        for i in np.flatnonzero(~finite):
            skips.skip("rectangle with NaN/inf", f"{path}:{starts[i]}")
    return corners[finite], [s for s, ok in zip(starts, finite) if ok]


def read_rectangle_grasps(path: str | Path, size: tuple[int, int], skips: SkipCounter | None) -> np.ndarray:
    """Rectangle file -> ``[G, 5] float32`` grasps, each valid (:func:`~jaxtog.data.schema.clean_grasps`).

    NaN rectangles and grasps that are invalid in an image of ``size`` = (H, W) are
    skipped and counted in ``skips`` with their ``file:line``.
    """
    corners, starts = read_rectangles(path, skips)
    with np.errstate(over="ignore", invalid="ignore"):       # huge corners: judged below
        grasps = corners_to_grasp(corners)
    return clean_grasps(grasps, size, skips, [f"{path}:{line}" for line in starts])


class ItemReader:
    """Base of the list-of-items readers: length, indexing, subsets and skip reports.

    Subclasses set ``self.items`` and implement ``_load(index, skips, notes) -> Sample``.
    ``skips`` counts records left out; ``notes`` oddities that lose nothing. Each item is
    counted once however often it is read, so epochs do not inflate the report.
    """

    name = "dataset"
    items: list

    def _init_counters(self) -> None:
        self.skips, self.notes = SkipCounter(), SkipCounter()
        self._counted: set[int] = set()

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def subset(self, indices):
        """A reader over ``items[indices]`` with these settings and fresh counters."""
        out = object.__new__(type(self))
        out.__dict__.update(self.__dict__)
        out.items = [self.items[i] for i in indices]
        out._init_counters()
        return out

    def report(self) -> str:
        return (f"{self.name} {getattr(self, 'root', '')}: {len(self._counted)}/{len(self)} items read; "
                f"{self.skips.report()}; notes: {self.notes.report()}")

    def __getitem__(self, index: int):
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} outside a {self.name} reader of {len(self)} items")
        index %= len(self)
        skips, notes = SkipCounter(), SkipCounter()
        sample = self._load(index, skips, notes)
        if index not in self._counted:
            self._counted.add(index)
            for mine, theirs in ((skips, self.skips), (notes, self.notes)):
                for reason, n in mine.counts.items():
                    theirs.counts[reason] = theirs.counts.get(reason, 0) + n
                    theirs.examples.setdefault(reason, mine.examples[reason])
        return sample

    def _load(self, index, skips, notes):
        raise NotImplementedError
