"""PNG and JSON encoding of the scene files :mod:`sim.make_dataset` writes."""
from __future__ import annotations

import json

import numpy as np

from sim.scene import SceneSpec

_PNG_FLAGS: dict[str, list[int]] = {}


def png_bytes(img: np.ndarray, kind: str = "label") -> bytes:
    """PNG bytes of ``img``; ``kind`` (rgb, depth, label) picks the fastest filter for it.

    zlib level 1 with run-length matching throughout; colour and label images use the
    "up" row filter, depth the "sub" filter (smooth along rows: 2x faster and 6x smaller
    than "up"). Older OpenCV builds lack the filter flag and use their default.
    """
    import cv2
    if not _PNG_FLAGS:
        base = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        for k, f in (("rgb", "IMWRITE_PNG_FILTER_UP"), ("label", "IMWRITE_PNG_FILTER_UP"),
                     ("depth", "IMWRITE_PNG_FILTER_SUB")):
            _PNG_FLAGS[k] = base + ([cv2.IMWRITE_PNG_FILTER, getattr(cv2, f)] if hasattr(cv2, "IMWRITE_PNG_FILTER") else [])
    ok, buf = cv2.imencode(".png", img, _PNG_FLAGS[kind])
    if not ok:
        raise OSError("PNG encoding failed")
    return buf.tobytes()


def round6(a: np.ndarray) -> list:
    """``round(v, 6)`` of every value (micrometres / micro-radians) as nested lists.

    numpy's ``rint(v * 1e6) / 1e6`` is the same double as Python's correctly rounded
    ``round(v, 6)`` unless ``v * 1e6`` lies within rounding error of a half; those few
    go through ``round``.
    """
    a = np.asarray(a, np.float64)
    p = a * 1e6
    out = np.rint(p) / 1e6
    with np.errstate(invalid="ignore"):          # inf and nan go through round()
        tricky = ~(np.abs(p - np.floor(p) - 0.5) >= 1e-5) | ~(np.abs(p) < 2.0 ** 50)
    if tricky.any():
        out = out.copy()
        out[tricky] = [round(v, 6) for v in a[tricky].tolist()]
    return out.tolist()


def depth_png_mm(depth: np.ndarray) -> np.ndarray:
    """``[H, W] float32`` metres -> ``uint16`` millimetres, rounded, saturating at 65535."""
    mm = depth * np.float32(1000)
    mm += np.float32(0.5)
    np.minimum(mm, np.float32(65535), out=mm)
    return mm.astype(np.uint16)


def compact_json(obj: object) -> str:
    """JSON without spaces (the per-view files are many and small)."""
    return json.dumps(obj, separators=(",", ":"))


def view_json(common: str, spec: SceneSpec, view: str) -> str:
    """The scene JSON of one view: the shared body serialised once, view fields prepended."""
    head = compact_json({"view": view, "camera": spec.cameras[view].to_json()})
    return head[:-1] + "," + common[1:]
