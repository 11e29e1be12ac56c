"""GSMR-CNN input pipeline: Samples -> static-shape numpy batch dicts, prefetched.

One example (GSMR-CNN's recipe):

1. read a sample; pick a random instance that has grasps -- its category is the target
   (images where no instance has a grasp are skipped and counted);
2. ground truth = every instance of that category in the image (up to ``I``; the
   picked one always kept), each with up to ``G`` grasps (random subset);
3. the target image: that instance cut out with its mask (or the same instance/category
   taken from another image, see :class:`jaxtog.data.targets.TargetIndex`), squared to
   ``T x T``, randomly flipped/turned;
4. scene augmentation that moves labels with pixels (:mod:`jaxtog.data.augment`);
5. resize (aspect kept) and pad bottom/right to ``image_size``; the scale is recorded.

Batch ``k`` depends only on ``(seed, k)``: example ``j`` reads position ``k * B + j`` of
a per-epoch permutation and draws its randomness from ``default_rng((seed, k, j))``, so
a resumed run sees exactly the data an uninterrupted one would, whatever the number of
workers. :class:`Prefetcher` computes batches ahead in worker processes (shared-memory
slots) or threads.

Batch dict (what :class:`jaxtog.models.gsmr.GSMRCNN` trains on): ``scene [B, H, W, 3] uint8``,
``target [B, T, T, 3] uint8``, ``gt_boxes [B, I, 4] float32``, ``gt_mask_bits [B, I, H,
ceil(W / 8)] uint8`` (the instance masks, ``np.packbits`` along W: 8x fewer bytes to copy
and send to the device, unpacked there; :func:`unpack_mask_bits` on the host), ``gt_valid
[B, I] bool``, ``gt_grasps [B, I, G, 5] float32``, ``gt_grasp_valid [B, I, G] bool``, plus
bookkeeping the model ignores: ``scale [B] float32`` (input pixels x scale = batch
pixels), ``sample_index [B] int32``, ``target_category [B] int32``.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Protocol

import cv2
import numpy as np

from jaxtog.data.augment import AugmentConfig, augment_scene
from jaxtog.data.io import DatasetError
from jaxtog.data.schema import Sample, SkipCounter, pad_grasps
from jaxtog.data.targets import TargetIndex, make_target
# Prefetcher lives in its own module; imported here too, where callers have always found it.
from jaxtog.data.prefetch import BatchSource, Prefetcher  # noqa: F401

MODEL_KEYS = ("scene", "target", "gt_boxes", "gt_mask_bits", "gt_valid", "gt_grasps", "gt_grasp_valid")
TARGET_MODES = ("same", "instance", "category")
SKIP_NO_GRASPS = "target lacks grasps (no instance with a grasp)"
SKIP_NO_MASKS = "sample has no instance masks"
SKIP_UNREADABLE = "unreadable sample"


class SampleSource(Protocol):
    def __len__(self) -> int: ...
    def __getitem__(self, i: int) -> Sample: ...


@dataclasses.dataclass(frozen=True)
class ExampleConfig:
    """How one training example is made (fields mirror the training config's ``data``)."""

    image_size: tuple[int, int] = (480, 640)
    target_size: int = 96
    max_instances: int = 5
    max_grasps: int = 10
    target_mode: str = "same"              # "same" | "instance" | "category"
    # with target_mode "instance" / "category": the chance an example takes its target from
    # another image; otherwise it is the same-image cut (a mix: 1.0 = always another image)
    target_other_prob: float = 1.0
    target_background: str = "mean"       # "mean" | "zero"
    target_flip_prob: float = 0.5
    target_rotate_prob: float = 0.5
    augment: AugmentConfig = AugmentConfig()
    max_tries: int = 100                   # replacement draws for a skipped image

    def __post_init__(self):
        if self.target_mode not in TARGET_MODES:
            raise ValueError(f"data.target_mode must be one of {TARGET_MODES}, got {self.target_mode!r}")
        if not 0.0 <= self.target_other_prob <= 1.0:
            raise ValueError(f"data.target_other_prob must be in [0, 1], got {self.target_other_prob!r}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"data.image_size must be (H, W), got {self.image_size!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ExampleConfig":
        return data_config_from_dict(cls, d)


def data_config_from_dict(cls: type, d: Mapping[str, Any]) -> Any:
    """A ``data`` config dataclass (``cls``: :class:`ExampleConfig` or
    :class:`jaxtog.data.detection_batches.DetectionExampleConfig`) from a config
    section: unknown keys are a ValueError listing the known ones; ``augment`` becomes an
    :class:`AugmentConfig`, ``image_size`` a tuple of ints."""
    d = dict(d)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"unknown data settings {unknown}; known: {sorted(fields)}")
    if "augment" in d and not isinstance(d["augment"], AugmentConfig):
        d["augment"] = AugmentConfig.from_dict(d["augment"])
    if "image_size" in d:
        d["image_size"] = tuple(int(v) for v in d["image_size"])
    return cls(**d)


# --------------------------------------------------------------------------- one example
def fit_to_size(sample: Sample, size: tuple[int, int]) -> tuple[Sample, float]:
    """Resize (aspect kept) so the image fits ``size = (H, W)``, pad bottom/right.

    Returns the new sample and the scale (new pixels = old pixels x scale). Masks are
    resized by area and thresholded at one half, so thin parts survive a downscale."""
    H, W = size
    h, w = sample.height, sample.width
    scale = min(H / h, W / w)
    if (h, w) == (H, W):
        return sample, 1.0
    nh, nw = min(H, max(1, round(h * scale))), min(W, max(1, round(w * scale)))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR

    def canvas(a: np.ndarray, resized: np.ndarray) -> np.ndarray:
        out = np.zeros((H, W) + a.shape[2:], a.dtype)
        out[:nh, :nw] = resized.reshape((nh, nw) + a.shape[2:])
        return out

    image = canvas(sample.image, cv2.resize(sample.image, (nw, nh), interpolation=interp))
    depth = None
    if sample.depth is not None:
        depth = canvas(sample.depth, cv2.resize(sample.depth, (nw, nh), interpolation=cv2.INTER_NEAREST))

    def resize_masks(m: np.ndarray | None) -> np.ndarray | None:
        if m is None:
            return None
        out = np.zeros((m.shape[0], H, W), bool)
        # cv2 resizes up to 512 channels at once; chunk to stay under it.
        for c0 in range(0, m.shape[0], 256):
            chunk = np.ascontiguousarray(m[c0:c0 + 256].transpose(1, 2, 0)).astype(np.uint8) * 255
            r = cv2.resize(chunk, (nw, nh), interpolation=interp).reshape(nh, nw, -1)
            out[c0:c0 + 256, :nh, :nw] = (r >= 128).transpose(2, 0, 1)
        return out

    grasps = sample.grasps.copy()
    grasps[..., :4] *= scale
    return dataclasses.replace(
        sample, image=image, depth=depth, masks=resize_masks(sample.masks),
        affordance_masks=resize_masks(sample.affordance_masks),
        boxes=(sample.boxes * scale).astype(np.float32), grasps=grasps.astype(np.float32),
    ), float(scale)


def pick_target_instance(sample: Sample, rng: np.random.Generator) -> int | None:
    """A random instance with at least one grasp and a non-empty box, or None."""
    b = sample.boxes
    ok = sample.grasp_valid.any(axis=1) & (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    cands = np.flatnonzero(ok)
    if len(cands) == 0:
        return None
    return int(cands[rng.integers(len(cands))])


def target_category_instances(sample: Sample, target: int, max_instances: int,
                              rng: np.random.Generator) -> np.ndarray:
    """Indices of every instance sharing ``target``'s category, ``target`` first; when
    more than ``max_instances``, ``target`` plus a random subset of the others."""
    same = np.flatnonzero(sample.category_ids == sample.category_ids[target])
    others = same[same != target]
    if len(others) > max_instances - 1:
        others = np.sort(rng.choice(others, max_instances - 1, replace=False))
    return np.concatenate([[target], others]).astype(np.int64)


def subset_instances(sample: Sample, keep: np.ndarray, max_grasps: int,
                     rng: np.random.Generator) -> Sample:
    """``sample`` with only instances ``keep``, each with at most ``max_grasps`` grasps
    (a random subset, as GSMR-CNN)."""
    per = [sample.grasps[i][sample.grasp_valid[i]] for i in keep]
    grasps, valid, _ = pad_grasps(per, max_grasps, rng)
    return dataclasses.replace(
        sample, boxes=sample.boxes[keep].astype(np.float32),
        masks=None if sample.masks is None else sample.masks[keep],
        category_ids=sample.category_ids[keep],
        category_names=[sample.category_names[i] for i in keep],
        grasps=grasps, grasp_valid=valid,
    )


def packed_width(width: int) -> int:
    """Bytes per mask row once packed (``np.packbits`` along W): ``ceil(width / 8)``."""
    return -(-int(width) // 8)


def unpack_mask_bits(bits: np.ndarray, width: int) -> np.ndarray:
    """``[..., H, ceil(W / 8)] uint8`` packed masks (``gt_mask_bits``) -> ``[..., H, W] bool``."""
    return np.unpackbits(bits, axis=-1, count=int(width)).astype(bool)


def example_spec(cfg: ExampleConfig) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of every field of one example (batch adds a leading B)."""
    H, W = cfg.image_size
    T, I, G = cfg.target_size, cfg.max_instances, cfg.max_grasps
    return {
        "scene": ((H, W, 3), np.dtype(np.uint8)),
        "target": ((T, T, 3), np.dtype(np.uint8)),
        "gt_boxes": ((I, 4), np.dtype(np.float32)),
        "gt_mask_bits": ((I, H, packed_width(W)), np.dtype(np.uint8)),
        "gt_valid": ((I,), np.dtype(bool)),
        "gt_grasps": ((I, G, 5), np.dtype(np.float32)),
        "gt_grasp_valid": ((I, G), np.dtype(bool)),
        "scale": ((), np.dtype(np.float32)),
        "sample_index": ((), np.dtype(np.int32)),
        "target_category": ((), np.dtype(np.int32)),
    }


def write_example(sample: Sample, scale: float, target: np.ndarray, index: int,
                  out: Mapping[str, np.ndarray], j: int) -> None:
    """Write a prepared (subset, augmented, fitted) sample into row ``j`` of ``out``."""
    n = min(sample.num_instances, out["gt_valid"].shape[1])
    out["scene"][j] = sample.image
    out["target"][j] = target
    for key in ("gt_boxes", "gt_mask_bits", "gt_valid", "gt_grasps", "gt_grasp_valid"):
        out[key][j] = 0
    out["gt_boxes"][j, :n] = sample.boxes[:n]
    out["gt_mask_bits"][j, :n] = np.packbits(sample.masks[:n], axis=-1)
    out["gt_valid"][j, :n] = True
    out["gt_grasps"][j, :n] = sample.grasps[:n]
    out["gt_grasp_valid"][j, :n] = sample.grasp_valid[:n]
    out["scale"][j] = scale
    out["sample_index"][j] = index
    out["target_category"][j] = int(sample.category_ids[0])


# --------------------------------------------------------------------------- batches
def sample_name(sample: Sample, index: int) -> str:
    """A sample's name in skip reports: its path, else ``sample <index>``."""
    return str(sample.meta.get("path", f"sample {index}"))


class RandomAccessBatches:
    """What every batch source shares: ``fill(k, out)`` writes batch ``k`` (this
    process's share) into preallocated arrays, a function of ``(seed, k)`` only.

    Example ``j`` of batch ``k`` reads position ``k * B + j`` of a per-epoch permutation
    (:meth:`position_index`) and draws from ``default_rng((seed, k, j))``; a sample that
    :meth:`prepare` cannot use (None, counted in the skips) is replaced by a random draw
    from the same generator, up to ``cfg.max_tries`` times. Subclasses define
    :meth:`example_spec` (one example's arrays), :meth:`prepare` and :meth:`write`.

    Args:
      dataset: ``len()`` and ``[i] -> Sample`` (e.g. ``jaxtog.data.ocid.OCIDGrasp``).
      batch_size: the GLOBAL batch size (all processes together).
      cfg: the example config (a ``max_tries`` field).
      seed: data seed.
      process_index, process_count: multi-host share (process p makes examples
        ``p * B_local .. (p + 1) * B_local - 1`` of every global batch).
    Picklable (workers receive a copy) when ``dataset`` is.
    """

    def __init__(self, dataset: SampleSource, batch_size: int, cfg: Any, seed: int = 0,
                 process_index: int = 0, process_count: int = 1):
        if len(dataset) == 0:
            raise ValueError("the dataset has no samples")
        if batch_size % process_count:
            raise ValueError(f"batch size {batch_size} is not divisible by {process_count} processes")
        self.dataset, self.cfg, self.seed = dataset, cfg, int(seed)
        self.global_batch = int(batch_size)
        self.local_batch = batch_size // process_count
        self.offset = process_index * self.local_batch
        self._perm: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.dataset)

    def example_spec(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """``{key: (shape, dtype)}`` of one example."""
        raise NotImplementedError

    def prepare(self, index: int, rng: np.random.Generator, skips: SkipCounter) -> tuple | None:
        """The example of dataset index ``index`` (what :meth:`write` takes), or None
        (counted in ``skips``)."""
        raise NotImplementedError

    def write(self, example: tuple, index: int, out: Mapping[str, np.ndarray], j: int) -> None:
        """Write a prepared example into row ``j`` of ``out``."""
        raise NotImplementedError

    def spec(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        return {k: ((self.local_batch,) + s, d) for k, (s, d) in self.example_spec().items()}

    def position_index(self, position: int) -> int:
        """Dataset index at global position ``position`` (a fresh permutation per epoch)."""
        n = len(self.dataset)
        epoch, pos = divmod(position, n)
        perm = self._perm                      # one read: threads may replace it meanwhile
        if perm is None or perm[0] != epoch:
            perm = (epoch, np.random.default_rng((self.seed, 7919, epoch)).permutation(n))
            self._perm = perm
        return int(perm[1][pos])

    def read(self, index: int, skips: SkipCounter, need_masks: bool = False) -> Sample | None:
        """``dataset[index]``, or None (counted) for an unreadable sample or, with
        ``need_masks``, one without instance masks."""
        try:
            sample = self.dataset[index]
        except DatasetError as e:
            skips.skip(SKIP_UNREADABLE, str(e).splitlines()[0])
            return None
        if need_masks and sample.masks is None:
            skips.skip(SKIP_NO_MASKS, sample_name(sample, index))
            return None
        return sample

    def fill(self, k: int, out: Mapping[str, np.ndarray]) -> dict[str, int]:
        """Write this process's share of batch ``k`` into ``out``; returns skip counts."""
        skips = SkipCounter()
        for j in range(self.local_batch):
            g = self.offset + j
            rng = np.random.default_rng((self.seed, k, g))
            index = self.position_index(k * self.global_batch + g)
            for _ in range(self.cfg.max_tries):
                got = self.prepare(index, rng, skips)
                if got is not None:
                    break
                index = int(rng.integers(len(self.dataset)))
            else:
                raise RuntimeError(f"batch {k}: {self.cfg.max_tries} draws found no usable image; "
                                   f"{skips.report()}")
            self.write(got, index, out, j)
        return dict(skips.counts)

    def batch(self, k: int) -> tuple[dict[str, np.ndarray], dict[str, int]]:
        """Batch ``k`` as fresh arrays, and its skip counts."""
        out = {name: np.zeros(shape, dtype) for name, (shape, dtype) in self.spec().items()}
        return out, self.fill(k, out)


class GSMRBatches(RandomAccessBatches):
    """GSMR-CNN's batches (module doc); args as :class:`RandomAccessBatches`', with
    ``cfg`` an :class:`ExampleConfig` and ``target_index`` needed for
    ``cfg.target_mode`` "instance" / "category"."""

    def __init__(self, dataset: SampleSource, batch_size: int, cfg: ExampleConfig, seed: int = 0,
                 target_index: TargetIndex | None = None, process_index: int = 0,
                 process_count: int = 1):
        super().__init__(dataset, batch_size, cfg, seed, process_index, process_count)
        if cfg.target_mode != "same" and target_index is None:
            raise ValueError(f"target_mode {cfg.target_mode!r} needs a TargetIndex "
                             "(TargetIndex.build over the dataset)")
        self.target_index = target_index

    def example_spec(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        return example_spec(self.cfg)

    def _target_image(self, sample: Sample, index: int, inst: int, rng: np.random.Generator) -> np.ndarray:
        c = self.cfg
        src, src_inst = sample, inst
        # the draw only exists for a mix, so target_other_prob 1.0 keeps the random stream of
        # the plain "instance" / "category" modes and 0.0 that of "same"
        p = c.target_other_prob
        other = c.target_mode != "same" and (p >= 1.0 or (p > 0.0 and rng.random() < p))
        if other:
            key = TargetIndex.instance_keys(sample)[inst]
            cands = self.target_index.candidates(c.target_mode, index, int(sample.category_ids[inst]), key)
            if cands:
                si, ii = cands[rng.integers(len(cands))]
                if si != index:
                    src, src_inst = self.dataset[si], ii
        mask = None if src.masks is None else src.masks[src_inst]
        return make_target(src.image, mask, src.boxes[src_inst], rng, c.target_size,
                           c.target_background, c.target_flip_prob, c.target_rotate_prob)

    def prepare(self, index: int, rng: np.random.Generator, skips: SkipCounter
                ) -> tuple[Sample, float, np.ndarray] | None:
        """Example from dataset index ``index``, or None (counted in ``skips``)."""
        c = self.cfg
        sample = self.read(index, skips, need_masks=True)
        if sample is None:
            return None
        t = pick_target_instance(sample, rng)
        if t is None:
            skips.skip(SKIP_NO_GRASPS, sample_name(sample, index))
            return None
        keep = target_category_instances(sample, t, c.max_instances, rng)
        target = self._target_image(sample, index, t, rng)
        sample = subset_instances(sample, keep, c.max_grasps, rng)
        sample = augment_scene(sample, rng, c.augment)
        sample, scale = fit_to_size(sample, c.image_size)
        return sample, scale, target

    def write(self, example: tuple[Sample, float, np.ndarray], index: int, out: Mapping[str, np.ndarray],
              j: int) -> None:
        write_example(*example, index, out, j)


def model_inputs(batch: Mapping[str, Any]) -> dict[str, Any]:
    """The contract's keys only (what the model's ``apply`` receives)."""
    return {k: batch[k] for k in MODEL_KEYS}


def merge_skips(total: dict[str, int], new: Mapping[str, int]) -> dict[str, int]:
    for reason, n in new.items():
        total[reason] = total.get(reason, 0) + int(n)
    return total

__all__ = ["BatchSource", "ExampleConfig", "GSMRBatches", "RandomAccessBatches", "MODEL_KEYS", "Prefetcher", "example_spec",
           "packed_width", "unpack_mask_bits",
           "data_config_from_dict", "fit_to_size", "model_inputs", "merge_skips", "pick_target_instance",
           "subset_instances", "target_category_instances"]
