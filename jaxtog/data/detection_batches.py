"""Batches for OS-TOG's two detectors: the class-agnostic segmenter and the grasp detector.

Both are batch sources of :mod:`jaxtog.data.pipeline`'s protocol (``spec()``,
``fill(k, out)``; batch ``k`` a function of ``(seed, k)`` only, so :class:`~jaxtog.data.
pipeline.Prefetcher` and :func:`train.loop.train` use them as they use
:class:`~jaxtog.data.pipeline.GSMRBatches`), over any reader of
:class:`~jaxtog.data.schema.Sample` s (OCID-grasp layout, synthetic scenes, Cornell).
The batch logic is GSMR-CNN's, inherited from
:class:`~jaxtog.data.pipeline.RandomAccessBatches`: example ``j`` of batch ``k`` reads
position ``k * B + j`` of the per-epoch permutation and draws from
``default_rng((seed, k, j))``; a sample that cannot be used is replaced by a random
draw and counted. Scene augmentation (:func:`jaxtog.data.augment.augment_scene`) moves
labels with pixels; then the image is resized (aspect kept) and padded bottom/right to
``image_size`` (:func:`jaxtog.data.pipeline.fit_to_size`).

* :class:`SegmenterBatches` -- every instance is an "object": ``image [B, H, W, 3]
  uint8``, ``gt_boxes [B, I, 4] float32``, ``gt_mask_bits [B, I, H, ceil(W / 8)] uint8`` (the
  masks packed along W, as GSMR-CNN's batches hold them), ``gt_valid
  [B, I] bool`` (I = ``max_instances``; more instances: a random subset, counted).
* :class:`GraspBatches` -- every valid grasp of the image, whatever instance it belongs
  to: ``image``, ``gt_grasps [B, G, 5] float32`` (x, y, w, h, theta batch pixels),
  ``gt_valid [B, G] bool`` (G = ``max_grasps``; more grasps: a random subset, counted).

Both add bookkeeping the models ignore: ``scale [B] float32`` (input pixels x scale =
batch pixels) and ``sample_index [B] int32``; :func:`model_inputs` drops it.

:func:`open_dataset` opens the images of one role (training / validation) of a dataset
folder, for the trainers and the evaluations alike: an OCID-grasp layout (real OCID-grasp
or a synthetic dataset of :mod:`sim.make_dataset`; its ``data_split`` files, chosen by
:func:`jaxtog.splits.resolve_split_file`) or, for the grasp detector, Cornell (an
image-wise ``folds``-fold split of the sorted images: position ``p`` is validation when
``p % folds == test_fold``).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from jaxtog.data.augment import AugmentConfig, augment_scene
from jaxtog.data.io import DatasetError
from jaxtog.data.pipeline import RandomAccessBatches, data_config_from_dict, fit_to_size, packed_width, sample_name
from jaxtog.data.schema import Sample
from jaxtog.splits import check_root, resolve_split_file

SEGMENTER_KEYS = ("image", "gt_boxes", "gt_mask_bits", "gt_valid")
GRASP_KEYS = ("image", "gt_grasps", "gt_valid")
SKIP_NO_INSTANCES = "sample has no instances"
SKIP_NO_GRASPS = "sample has no valid grasp"
SKIP_EXTRA_INSTANCES = "instances beyond max_instances (random subset kept)"
SKIP_EXTRA_GRASPS = "grasps beyond max_grasps (random subset kept)"


@dataclasses.dataclass(frozen=True)
class DetectionExampleConfig:
    """How one example is made (the training config's ``data`` section).

    ``max_instances`` pads the segmenter's objects, ``max_grasps`` the grasp detector's
    grasps; each source reads the one it needs."""

    image_size: tuple[int, int] = (480, 640)
    max_instances: int = 20
    max_grasps: int = 100
    augment: AugmentConfig = AugmentConfig()
    max_tries: int = 100                   # replacement draws for an unusable sample

    def __post_init__(self):
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"data.image_size must be (H, W), got {self.image_size!r}")
        for name in ("max_instances", "max_grasps", "max_tries"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"data.{name} must be an integer >= 1, got {v!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "DetectionExampleConfig":
        return data_config_from_dict(cls, d)


class _DetectionBatches(RandomAccessBatches):
    """A prepared example is ``(fitted sample, scale)``; subclasses say what an example
    holds (``example_spec``), how a sample becomes one (``prepare``) and how its labels
    are written (``write_labels``); the bookkeeping is written here."""

    def write(self, example: tuple[Sample, float], index: int, out: Mapping[str, np.ndarray], j: int) -> None:
        sample, scale = example
        self.write_labels(sample, out, j)
        out["scale"][j] = scale
        out["sample_index"][j] = index

    def write_labels(self, sample: Sample, out: Mapping[str, np.ndarray], j: int) -> None:
        raise NotImplementedError


def _bookkeeping() -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    return {"scale": ((), np.dtype(np.float32)), "sample_index": ((), np.dtype(np.int32))}


class SegmenterBatches(_DetectionBatches):
    """Class-agnostic instance batches (module doc); args as
    :class:`~jaxtog.data.pipeline.RandomAccessBatches`', ``cfg`` a :class:`DetectionExampleConfig`."""

    def example_spec(self):
        (h, w), i = self.cfg.image_size, self.cfg.max_instances
        return {"image": ((h, w, 3), np.dtype(np.uint8)), "gt_boxes": ((i, 4), np.dtype(np.float32)),
                "gt_mask_bits": ((i, h, packed_width(w)), np.dtype(np.uint8)), "gt_valid": ((i,), np.dtype(bool)),
                **_bookkeeping()}

    def prepare(self, index, rng, skips):
        sample = self.read(index, skips, need_masks=True)
        if sample is None:
            return None
        if sample.num_instances == 0:
            skips.skip(SKIP_NO_INSTANCES, sample_name(sample, index))
            return None
        n = sample.num_instances
        keep = np.arange(n)
        if n > self.cfg.max_instances:
            skips.skip(SKIP_EXTRA_INSTANCES, sample_name(sample, index), n - self.cfg.max_instances)
            keep = np.sort(rng.choice(n, self.cfg.max_instances, replace=False))
        sample = dataclasses.replace(sample, boxes=sample.boxes[keep], masks=sample.masks[keep],
                                     category_ids=sample.category_ids[keep],
                                     category_names=[sample.category_names[i] for i in keep],
                                     grasps=sample.grasps[keep], grasp_valid=sample.grasp_valid[keep],
                                     depth=None, affordance_masks=None)
        return fit_to_size(augment_scene(sample, rng, self.cfg.augment), self.cfg.image_size)

    def write_labels(self, sample, out, j):
        n = sample.num_instances
        for key in ("gt_boxes", "gt_mask_bits", "gt_valid"):
            out[key][j] = 0
        out["image"][j] = sample.image
        out["gt_boxes"][j, :n] = sample.boxes
        out["gt_mask_bits"][j, :n] = np.packbits(sample.masks, axis=-1)
        out["gt_valid"][j, :n] = True


class GraspBatches(_DetectionBatches):
    """Grasp-rectangle batches over every instance's grasps (module doc)."""

    def example_spec(self):
        (h, w), g = self.cfg.image_size, self.cfg.max_grasps
        return {"image": ((h, w, 3), np.dtype(np.uint8)), "gt_grasps": ((g, 5), np.dtype(np.float32)),
                "gt_valid": ((g,), np.dtype(bool)), **_bookkeeping()}

    def prepare(self, index, rng, skips):
        sample = self.read(index, skips)
        if sample is None:
            return None
        grasps = sample.grasps[sample.grasp_valid].astype(np.float32)
        if len(grasps) == 0:
            skips.skip(SKIP_NO_GRASPS, sample_name(sample, index))
            return None
        if len(grasps) > self.cfg.max_grasps:
            skips.skip(SKIP_EXTRA_GRASPS, sample_name(sample, index), len(grasps) - self.cfg.max_grasps)
            grasps = grasps[np.sort(rng.choice(len(grasps), self.cfg.max_grasps, replace=False))]
        # One pseudo-instance holding every grasp, so augmentation moves them all; no masks
        # are needed (nor resized).
        h, w = sample.height, sample.width
        pooled = Sample(image=sample.image, boxes=np.asarray([[0, 0, w, h]], np.float32),
                        category_ids=np.zeros(1, np.int32), category_names=["grasps"], grasps=grasps[None],
                        grasp_valid=np.ones((1, len(grasps)), bool), meta=sample.meta)
        return fit_to_size(augment_scene(pooled, rng, self.cfg.augment), self.cfg.image_size)

    def write_labels(self, sample, out, j):
        n = sample.grasps.shape[1]
        out["image"][j] = sample.image
        out["gt_grasps"][j] = 0
        out["gt_valid"][j] = False
        out["gt_grasps"][j, :n] = sample.grasps[0]
        out["gt_valid"][j, :n] = True


# --------------------------------------------------------------------------- datasets
FORMATS = ("auto", "ocid", "cornell")


def detect_format(root: str | Path) -> str:
    """"ocid" when ``root`` has ``data_split/``, "cornell" when it holds ``pcd*r.png``
    images, else a DatasetError naming the folder."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"--data {root}: no such folder")
    if (root / "data_split").is_dir():
        return "ocid"
    if next(root.rglob("pcd*r.png"), None) is not None:
        return "cornell"
    raise DatasetError(f"--data {root}: neither an OCID-grasp layout (no data_split folder) "
                       "nor Cornell (no pcd*r.png images)")


def open_dataset(root: str | Path, role: str, *, format: str = "auto", split_name: str | None = None,
                 folds: int = 5, test_fold: int = 0):
    """``(reader, description)``: the ``role`` ("training" / "validation") images of ``root``.

    OCID layout: :class:`~jaxtog.data.ocid.OCIDGrasp` of the split file ``split_name``
    (default :func:`~jaxtog.splits.resolve_split_file`'s image-wise choice), depth not
    read. Cornell: :class:`~jaxtog.data.cornell.Cornell` (no depth), the images of the
    role's folds (module doc). An empty selection is a DatasetError naming it.
    """
    from jaxtog.data.cornell import Cornell
    from jaxtog.data.ocid import OCIDGrasp
    if format not in FORMATS:
        raise ValueError(f"dataset format must be one of {FORMATS}, got {format!r}")
    if role not in ("training", "validation"):
        raise ValueError(f"role must be 'training' or 'validation', got {role!r}")
    fmt = detect_format(root) if format == "auto" else format
    if fmt == "ocid":
        root = check_root(root, "--data")
        name = resolve_split_file(root, split_name, role, "image")
        reader = OCIDGrasp(root, name, load_depth=False)
        if len(reader) == 0:
            raise DatasetError(f"{reader.split_file}: no images")
        return reader, f"OCID layout {root}, {reader.split_file.name} ({len(reader)} images)"
    if not (isinstance(folds, int) and folds >= 2 and isinstance(test_fold, int) and 0 <= test_fold < folds):
        raise ValueError(f"Cornell folds must be an integer >= 2 and test_fold in 0..folds-1, got {folds}, {test_fold}")
    whole = Cornell(root, depth=None)
    held = [p for p in range(len(whole)) if p % folds == test_fold]
    keep = held if role == "validation" else [p for p in range(len(whole)) if p % folds != test_fold]
    if not keep:
        raise DatasetError(f"Cornell {root}: no {role} images ({len(whole)} images, fold {test_fold} of {folds})")
    return whole.subset(keep), (f"Cornell {root}, {role} = {len(keep)} of {len(whole)} images "
                                f"(fold {test_fold} of {folds} held out)")


def model_inputs(keys):
    """``batch -> {k: batch[k] for k in keys}`` (the ``input_fn`` of :func:`train.loop.train`)."""
    keys = tuple(keys)
    return lambda batch: {k: batch[k] for k in keys}


__all__ = ["DetectionExampleConfig", "SegmenterBatches", "GraspBatches", "SEGMENTER_KEYS", "GRASP_KEYS",
           "FORMATS", "detect_format", "open_dataset", "model_inputs"]
