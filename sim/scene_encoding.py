"""PNG and JSON encoding of the scene files :mod:`sim.make_dataset` writes."""
from __future__ import annotations

import json
import struct
import zlib

import numpy as np

from sim.scene import SceneSpec

_PNG_FLAGS: dict[str, list[int]] = {}
_PNG_FILTER = {"rgb": 2, "label": 2, "depth": 1}     # PNG row filter per kind: 1 sub, 2 up
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_IDAT_SIZE = 8192           # libpng's default compression buffer: one IDAT chunk per 8 KiB
_ZLIB_PNG: list[bool] = []  # [True] where this module's PNGs are OpenCV's bytes (probed once)


def png_bytes(img: np.ndarray, kind: str = "label") -> bytes:
    """PNG bytes of ``img`` (3 channels in OpenCV's BGR order); ``kind`` (rgb, depth,
    label) picks the fastest filter for it.

    zlib level 1 with run-length matching throughout; colour and label images use the
    "up" row filter, depth the "sub" filter (smooth along rows: 2x faster and 6x smaller
    than "up"). Older OpenCV builds lack the filter flag and use their default.

    The bytes are OpenCV's (``cv2.imencode`` with those flags: :func:`cv2_png_bytes`);
    where a one-time probe finds them equal, they are built here instead (row filter in
    numpy, the stdlib's zlib, chunks as libpng cuts them), which skips libpng's row
    copies and filter pass.
    """
    three = img.ndim == 3 and img.shape[2] == 3
    if (three or img.ndim == 2) and _zlib_png_ok():
        return _png_zlib(np.ascontiguousarray(img[..., ::-1]) if three else img, kind)
    return cv2_png_bytes(img, kind)       # any other layout (e.g. 4 channels) as it was


def rgb_png_bytes(rgb: np.ndarray) -> bytes:
    """:func:`png_bytes` of an ``[H, W, 3] uint8`` image in RGB order (no BGR copy)."""
    if _zlib_png_ok():
        return _png_zlib(rgb, "rgb")
    import cv2
    return cv2_png_bytes(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), "rgb")


def cv2_png_bytes(img: np.ndarray, kind: str = "label") -> bytes:
    """:func:`png_bytes` through ``cv2.imencode`` (3 channels in BGR order)."""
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


def _png_chunk(tag: bytes, data) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


def _png_zlib(img: np.ndarray, kind: str) -> bytes:
    """PNG of ``[H, W]`` uint8/uint16 or ``[H, W, 3]`` uint8 (file order) as libpng writes it
    with :func:`cv2_png_bytes`'s settings; other images go to OpenCV."""
    if img.dtype not in (np.uint8, np.uint16) or img.ndim not in (2, 3) or (img.ndim == 3 and (
            img.shape[2] != 3 or img.dtype != np.uint8)) or img.size == 0:
        return _cv2_file_order(img, kind)
    h, w = img.shape[:2]
    channels = 1 if img.ndim == 2 else 3
    bits = 16 if img.dtype == np.uint16 else 8
    rows = (img.astype(">u2") if bits == 16 else np.ascontiguousarray(img)).reshape(h, -1).view(np.uint8)
    f = np.empty((h, rows.shape[1] + 1), np.uint8)
    filt = _PNG_FILTER[kind]
    f[:, 0] = filt
    if filt == 2:           # up: byte minus the byte above (row 0: above is zero)
        f[0, 1:] = rows[0]
        np.subtract(rows[1:], rows[:-1], out=f[1:, 1:])
    else:                   # sub: byte minus the byte one pixel to the left
        bpp = channels * bits // 8
        f[:, 1:1 + bpp] = rows[:, :bpp]
        np.subtract(rows[:, bpp:], rows[:, :-bpp], out=f[:, 1 + bpp:])
    c = zlib.compressobj(1, zlib.DEFLATED, 15, 8, zlib.Z_RLE)
    z = c.compress(f) + c.flush()
    if f.nbytes <= 16384 or len(z) % _IDAT_SIZE == 0:
        # libpng shrinks the zlib window for small images and ends a stream that fills
        # its last buffer exactly in its own way: leave those to it
        return _cv2_file_order(img, kind)
    ihdr = struct.pack(">IIBBBBB", w, h, bits, 0 if channels == 1 else 2, 0, 0, 0)
    out = [_PNG_SIG, _png_chunk(b"IHDR", ihdr)]
    view = memoryview(z)
    out += [_png_chunk(b"IDAT", view[i:i + _IDAT_SIZE]) for i in range(0, len(z), _IDAT_SIZE)]
    out.append(_png_chunk(b"IEND", b""))
    return b"".join(out)


def _cv2_file_order(img: np.ndarray, kind: str) -> bytes:
    if img.ndim == 3 and img.shape[2] == 3:
        img = np.ascontiguousarray(img[..., ::-1])
    return cv2_png_bytes(img, kind)


def _zlib_png_ok() -> bool:
    """Whether :func:`_png_zlib` gives OpenCV's bytes here, probed once on test images
    (the stdlib's zlib and OpenCV's could be different builds)."""
    if not _ZLIB_PNG:
        rng = np.random.default_rng(16)
        yy, xx = np.mgrid[:160, :320]
        smooth = ((xx + 2 * yy) // 3 % 256).astype(np.uint8)
        noisy = (smooth + rng.integers(0, 24, smooth.shape)).astype(np.uint8)
        noisy[60:120, 80:200] = 7
        rgb = np.stack([smooth, noisy, smooth[::-1]], -1)
        label = np.where((xx - 150) ** 2 + (yy - 100) ** 2 < 50 ** 2, 3, 0).astype(np.uint8)
        label[110:, 40:90] = 9
        depth = np.where(label > 0, 600 + yy, 900 + xx // 7).astype(np.uint16)
        depth[:8] = 0
        cases = [(rgb, "rgb"), (label, "label"), (label.astype(np.uint16) * 97, "label"), (depth, "depth"),
                 (depth, "label"), (noisy, "label")]
        ok = True
        try:
            for img, kind in cases:
                z = _png_zlib(img, kind)
                ok &= z == _cv2_file_order(img, kind)
        except Exception:      # an OpenCV without these flags, or no zlib: OpenCV's path
            ok = False
        _ZLIB_PNG.append(bool(ok))
    return _ZLIB_PNG[0]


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


_COMPACT = json.JSONEncoder(separators=(",", ":"), check_circular=False)


def compact_json(obj: object) -> str:
    """JSON without spaces (the per-view files are many and small): ``json.dumps(obj,
    separators=(",", ":"))``'s text, without its check for circular containers (a
    circular one ends in RecursionError instead of ValueError)."""
    return _COMPACT.encode(obj)


def view_json(common: str, spec: SceneSpec, view: str) -> str:
    """The scene JSON of one view: the shared body serialised once, view fields prepended."""
    head = compact_json({"view": view, "camera": spec.cameras[view].to_json()})
    return head[:-1] + "," + common[1:]
