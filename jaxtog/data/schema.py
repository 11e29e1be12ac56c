"""The one sample schema every reader returns, and the padding rules.

A reader turns one image of its dataset into a :class:`Sample`. Everything variable in
length (instances, grasps per instance) is padded to a fixed maximum with a validity
mask by :func:`pad_grasps` / :func:`pad_instances`, so batches have static shapes.

What may reach a Sample is decided here, once, for every reader: :func:`clean_grasps`
drops (and counts, naming file:line) grasps that are non-finite in float32, have a width
or height <= 0, or reach more than :data:`FAR_OUTSIDE` image sizes beyond the image;
:func:`finish_sample` drops (and counts) instances with an empty mask or a box that is
empty, non-finite or that far out, then :meth:`Sample.validate` checks the whole contract.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from jaxtog.geometry import grasp_to_corners

# "Far outside the image": a coordinate more than FAR_OUTSIDE image sizes beyond its edge,
# i.e. outside [-FAR * W, (1 + FAR) * W] x [-FAR * H, (1 + FAR) * H]. Real labels lie in
# or just past the image; anything beyond is a corrupt number, not an annotation.
FAR_OUTSIDE = 1.0
SKIP_GRASP_NONFINITE = "grasp with NaN/inf (in float32)"
SKIP_GRASP_SIZE = "grasp with width or height <= 0"
SKIP_GRASP_FAR = "grasp reaching more than one image size outside the image"
SKIP_EMPTY_INSTANCE = "instance with an empty mask or box, dropped"
SKIP_FAR_INSTANCE = "instance box non-finite or more than one image size outside the image, dropped"


@dataclasses.dataclass
class Sample:
    """One annotated image.

    Attributes:
      image: ``[H, W, 3] uint8`` RGB.
      depth: ``[H, W] float32`` metres, or None.
      boxes: ``[N, 4] float32`` instance boxes ``(x1, y1, x2, y2)``.
      masks: ``[N, H, W] bool`` instance masks, or None (e.g. Cornell, Jacquard).
      category_ids: ``[N] int32`` dataset category ids.
      category_names: N category names.
      grasps: ``[N, G, 5] float32`` per-instance grasps ``(x, y, w, h, theta)``, padded.
      grasp_valid: ``[N, G] bool`` which grasp slots are real.
      affordance_masks: ``[A, H, W] bool`` over :data:`jaxtog.affordances.AFFORDANCES`
        (channel k is affordance id k + 1), or None.
      meta: free-form provenance (``path``, ``image_id``, ``sequence`` ...).
    """

    image: np.ndarray
    boxes: np.ndarray
    category_ids: np.ndarray
    category_names: list[str]
    grasps: np.ndarray
    grasp_valid: np.ndarray
    depth: np.ndarray | None = None
    masks: np.ndarray | None = None
    affordance_masks: np.ndarray | None = None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_instances(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    def validate(self, where: str = "") -> None:
        """Raise ValueError naming ``where`` if shapes, dtypes or values break the contract.

        Values: boxes finite, positive-sized and within :data:`FAR_OUTSIDE`; instance
        masks non-empty; valid grasps pass :func:`grasp_faults`; depth finite and >= 0.
        Readers clean their data first (:func:`clean_grasps`, :func:`finish_sample`,
        ``io.clean_depth``), so this firing is a reader bug, not a data problem.
        """
        tag = f"{where}: " if where else ""
        h, w = self.image.shape[:2]
        n = self.boxes.shape[0]
        checks = [
            (self.image.ndim == 3 and self.image.shape[2] == 3 and self.image.dtype == np.uint8,
             f"image must be [H, W, 3] uint8, got {self.image.shape} {self.image.dtype}"),
            (self.boxes.shape == (n, 4), f"boxes must be [N, 4], got {self.boxes.shape}"),
            (self.category_ids.shape == (n,), f"category_ids must be [{n}], got {self.category_ids.shape}"),
            (len(self.category_names) == n, f"{len(self.category_names)} category names for {n} instances"),
            (self.grasps.ndim == 3 and self.grasps.shape[0] == n and self.grasps.shape[2] == 5,
             f"grasps must be [{n}, G, 5], got {self.grasps.shape}"),
            (self.grasp_valid.shape == self.grasps.shape[:2],
             f"grasp_valid {self.grasp_valid.shape} does not match grasps {self.grasps.shape}"),
        ]
        if self.depth is not None:
            checks.append((self.depth.shape == (h, w), f"depth {self.depth.shape} is not the image size {(h, w)}"))
        if self.masks is not None:
            checks.append((self.masks.shape == (n, h, w), f"masks {self.masks.shape} are not [{n}, {h}, {w}]"))
        if self.affordance_masks is not None:
            checks.append((self.affordance_masks.ndim == 3 and self.affordance_masks.shape[1:] == (h, w),
                           f"affordance masks {self.affordance_masks.shape} are not [A, {h}, {w}]"))
        for ok, msg in checks:
            if not ok:
                raise ValueError(tag + msg)
        faults = [f for f in box_faults(self.boxes, (h, w), self.masks) if f]
        faults += [f for f in grasp_faults(self.grasps[self.grasp_valid], (h, w)) if f]
        if self.depth is not None and not (np.isfinite(self.depth).all() and (self.depth >= 0).all()):
            faults.append("depth has NaN/inf or negative values")
        if faults:
            raise ValueError(tag + f"{len(faults)} invalid values reached the sample, e.g. {faults[0]}")


def _limits(size: tuple[int, int]) -> tuple[float, float, float, float]:
    """``(x_lo, y_lo, x_hi, y_hi)``: the image grown by FAR_OUTSIDE image sizes on each side."""
    h, w = size
    return -FAR_OUTSIDE * w, -FAR_OUTSIDE * h, (1 + FAR_OUTSIDE) * w, (1 + FAR_OUTSIDE) * h


def grasp_faults(grasps: np.ndarray, size: tuple[int, int]) -> list[str | None]:
    """Per grasp of ``[G, 5]`` ``(x, y, w, h, theta)``, the reason it is invalid, or None.

    Values are judged as stored (float32: 1e39 is inf). Invalid: any NaN/inf, ``w <= 0``
    or ``h <= 0``, a corner beyond the image grown by :data:`FAR_OUTSIDE` image sizes.
    """
    g = np.asarray(grasps, np.float32).reshape(-1, 5)
    finite = np.isfinite(g).all(axis=1)
    g64 = np.where(finite[:, None], g, 0).astype(np.float64)
    sized = (g64[:, 2] > 0) & (g64[:, 3] > 0)
    x_lo, y_lo, x_hi, y_hi = _limits(size)
    c = grasp_to_corners(g64)                                           # [G, 4, 2]
    near = ((c[..., 0] >= x_lo) & (c[..., 0] <= x_hi) & (c[..., 1] >= y_lo) & (c[..., 1] <= y_hi)).all(axis=1)
    return [None if ok else SKIP_GRASP_NONFINITE if not f else SKIP_GRASP_SIZE if not s else SKIP_GRASP_FAR
            for ok, f, s in zip(finite & sized & near, finite, sized)]


def clean_grasps(grasps: np.ndarray, size: tuple[int, int], skips: SkipCounter | None,
                 wheres: Sequence[str]) -> np.ndarray:
    """``[G, 5]`` grasps -> ``[G', 5] float32`` without the invalid ones (:func:`grasp_faults`).

    Each dropped grasp is counted in ``skips`` by reason, ``wheres[i]`` (e.g. ``file:line``)
    its example. Call this before a grasp's centre is used (e.g. to index a mask).
    """
    g = np.asarray(grasps, np.float32).reshape(-1, 5)
    faults = grasp_faults(g, size)
    for fault, where in zip(faults, wheres):
        if fault and skips is not None:
            skips.skip(fault, where)
    return g[np.array([f is None for f in faults], bool)] if len(g) else g


def box_faults(boxes: np.ndarray, size: tuple[int, int], masks: np.ndarray | None = None) -> list[str | None]:
    """Per ``(x1, y1, x2, y2)`` box (and its mask, if given), the reason it is invalid, or None.

    Invalid: NaN/inf or beyond :data:`FAR_OUTSIDE` (:data:`SKIP_FAR_INSTANCE`), or zero or
    negative width/height or an empty mask (:data:`SKIP_EMPTY_INSTANCE`).
    """
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    x_lo, y_lo, x_hi, y_hi = _limits(size)
    with np.errstate(invalid="ignore"):
        near = (np.isfinite(b).all(axis=1) & (b[:, [0, 2]] >= x_lo).all(axis=1) & (b[:, [0, 2]] <= x_hi).all(axis=1)
                & (b[:, [1, 3]] >= y_lo).all(axis=1) & (b[:, [1, 3]] <= y_hi).all(axis=1))
        sized = (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    if masks is not None and len(b):
        sized &= np.asarray(masks).reshape(len(b), -1).any(axis=1)
    return [None if n and s else SKIP_FAR_INSTANCE if not n else SKIP_EMPTY_INSTANCE for n, s in zip(near, sized)]


# Per-instance entries of Sample.meta that must follow when instances are dropped.
PER_INSTANCE_META = ("instance_ids",)


def finish_sample(sample: Sample, skips: SkipCounter | None, where: str) -> Sample:
    """Drop (and count) the instances :func:`box_faults` rejects, then :meth:`Sample.validate`.

    The one last step of every reader: nothing with an empty mask or box, a non-finite or
    far-out box, reaches the caller. ``where`` names the image in the skip examples and in
    a validation error.
    """
    faults = box_faults(sample.boxes, (sample.height, sample.width), sample.masks)
    if any(faults):
        keep = np.array([f is None for f in faults], bool)
        for f in faults:
            if f and skips is not None:
                skips.skip(f, where)
        sample = dataclasses.replace(
            sample, boxes=sample.boxes[keep], category_ids=sample.category_ids[keep],
            category_names=[n for n, k in zip(sample.category_names, keep) if k],
            grasps=sample.grasps[keep], grasp_valid=sample.grasp_valid[keep],
            masks=None if sample.masks is None else sample.masks[keep],
            meta={k: (np.asarray(v)[keep] if k in PER_INSTANCE_META else v) for k, v in sample.meta.items()})
    sample.validate(where)
    return sample


def pad_grasps(per_instance: Sequence[np.ndarray], max_grasps: int,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Pad a list of ``[G_i, 5]`` grasp arrays to ``[N, max_grasps, 5]``.

    Instances with more grasps than ``max_grasps`` keep a random subset when ``rng`` is
    given (GSMR-CNN subsamples), else the first ones. Returns
    ``(grasps, valid, num_dropped)`` so callers can report what they dropped.
    """
    n = len(per_instance)
    out = np.zeros((n, max_grasps, 5), np.float32)
    valid = np.zeros((n, max_grasps), bool)
    dropped = 0
    for i, g in enumerate(per_instance):
        g = np.asarray(g, np.float32).reshape(-1, 5)
        if len(g) > max_grasps:
            dropped += len(g) - max_grasps
            idx = rng.choice(len(g), max_grasps, replace=False) if rng is not None else np.arange(max_grasps)
            g = g[np.sort(idx)]
        out[i, :len(g)] = g
        valid[i, :len(g)] = True
    return out, valid, dropped


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """``[N, H, W] bool`` -> ``[N, 4] float32`` tight pixel boxes (zeros for empty masks)."""
    n = masks.shape[0]
    boxes = np.zeros((n, 4), np.float32)
    if n == 0:
        return boxes
    # Row/column projections instead of np.nonzero: ~10x faster on 640x480 masks.
    rows, cols = masks.any(axis=2), masks.any(axis=1)          # [N, H], [N, W]
    present = rows.any(axis=1)
    h, w = rows.shape[1], cols.shape[1]
    y1 = rows.argmax(axis=1)
    y2 = h - rows[:, ::-1].argmax(axis=1)
    x1 = cols.argmax(axis=1)
    x2 = w - cols[:, ::-1].argmax(axis=1)
    boxes[present] = np.stack([x1, y1, x2, y2], axis=1)[present]
    return boxes


def pad_instances(sample: Sample, max_instances: int) -> dict[str, np.ndarray]:
    """Fixed-shape arrays of a sample for batching: instances padded to ``max_instances``.

    Returns ``boxes [I, 4]``, ``masks [I, H, W]`` (zeros where absent), ``category_ids
    [I]``, ``grasps [I, G, 5]``, ``grasp_valid [I, G]`` and ``instance_valid [I]``.
    Instances past ``max_instances`` are cut; callers decide whether to warn.
    """
    n = min(sample.num_instances, max_instances)
    h, w = sample.height, sample.width
    g = sample.grasps.shape[1]
    out = {
        "boxes": np.zeros((max_instances, 4), np.float32),
        "masks": np.zeros((max_instances, h, w), bool),
        "category_ids": np.zeros((max_instances,), np.int32),
        "grasps": np.zeros((max_instances, g, 5), np.float32),
        "grasp_valid": np.zeros((max_instances, g), bool),
        "instance_valid": np.zeros((max_instances,), bool),
    }
    out["boxes"][:n] = sample.boxes[:n]
    if sample.masks is not None:
        out["masks"][:n] = sample.masks[:n]
    out["category_ids"][:n] = sample.category_ids[:n]
    out["grasps"][:n] = sample.grasps[:n]
    out["grasp_valid"][:n] = sample.grasp_valid[:n]
    out["instance_valid"][:n] = True
    return out


class SkipCounter:
    """Counts skipped records by reason, so readers report what they left out."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.examples: dict[str, str] = {}

    def skip(self, reason: str, where: str, n: int = 1) -> None:
        """Count ``n`` records left out for ``reason``; ``where`` is kept as its first example."""
        self.counts[reason] = self.counts.get(reason, 0) + n
        self.examples.setdefault(reason, where)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def report(self) -> str:
        if not self.counts:
            return "no records skipped"
        parts = [f"{n} x {r} (e.g. {self.examples[r]})" for r, n in sorted(self.counts.items())]
        return f"skipped {self.total}: " + "; ".join(parts)
