"""OS-TOG's three trained sub-models as jitted predictors in the input image's pixels.

The pipeline (:class:`jaxtog.ostog.OSTOG`) takes plain callables; these build them from
training workdirs (``config.json`` + orbax checkpoints, read by :mod:`jaxtog.workdir`):

* :class:`SegmenterPredictor` -- the class-agnostic Mask R-CNN
  (:class:`jaxtog.models.mask_rcnn.MaskRCNN`): ``image [H, W, 3] uint8`` ->
  ``boxes [D, 4]``, ``scores [D]``, ``masks [D, H, W] bool`` (or bit-packed), ``num_valid``;
* :class:`GraspDetectorPredictor` -- the oriented grasp detector
  (:class:`jaxtog.models.grasp_rcnn.GraspRCNN`): ``image`` -> ``boxes [D, 4]``,
  ``scores [D]``, ``classes [D]`` (1..12 angle bins, 0 padding), ``grasps [D, 5]``,
  ``num_valid``;
* :class:`MatcherEmbedder` -- the N-net matcher (:class:`jaxtog.models.embedder.Embedder`):
  ``segments [N, S, S, 3] uint8`` -> ``[N, E]`` unit embeddings, with
  :meth:`MatcherEmbedder.embed_references` for the reference stream (a frozen copy of the
  initial parameters when the run trained with ``loss.reference_stream = "frozen"``).

Input and output mapping are the GSMR predictor's own (:mod:`jaxtog.predict`): the image
is letterboxed to the model's ``image_size`` (:func:`~jaxtog.predict.letterbox`),
detections come back divided by the scale, and masks are pasted into their boxes at
input resolution by :func:`~jaxtog.predict.map_detections`. The model call compiles once
(fixed model size); the mapping once per input size.

A workdir's ``config.json`` needs a ``model`` section of the model config's fields
(:class:`~jaxtog.models.mask_rcnn.MaskRCNNConfig`,
:class:`~jaxtog.models.grasp_rcnn.GraspRCNNConfig`, read by
:func:`jaxtog.predict.model_config_from` like GSMR-CNN's; the matcher's ``trunk``,
``embed_dim``, ``norm``, ``dtype``) -- what ``train.loop`` writes.
"""
from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxtog.predict import boxes_to_input, grasps_to_input, letterbox, map_detections, model_config_from
from jaxtog.workdir import read_config, restore_variables


def _check_image(image: Any) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8 or min(arr.shape[:2]) < 1:
        raise ValueError(f"image must be [H, W, 3] uint8 RGB, got {arr.shape} {arr.dtype}")
    return arr


class _Detector:
    """Letterbox -> jitted ``detect`` -> jitted mapping back; subclasses name their model
    (``model_classes``) and map its outputs (``_map``)."""

    def __init__(self, model: Any, variables: Mapping[str, Any]):
        self.model, self.config = model, model.config
        self._map_kw: dict[str, Any] = {}
        self.variables = jax.device_put(variables, jax.local_devices()[0])
        self.image_size = tuple(int(v) for v in self.config.image_size)
        self._detect = jax.jit(lambda v, x: model.apply(v, x, method=type(model).detect))
        self.workdir: Path | None = None
        self.step: int | None = None

    @staticmethod
    def model_classes() -> tuple[type, type]:
        """``(model class, model config class)`` (imported when first needed)."""
        raise NotImplementedError

    @classmethod
    def from_workdir(cls, workdir: str | Path, step: int | None = None, score_threshold: float | None = None,
                     config_overrides: dict[str, Any] | None = None, **kw):
        """Config + checkpoint ``step`` (default latest) of a workdir; ``score_threshold``
        replaces the config's ``detection_score_threshold`` (the model's own cut, inside
        ``detect``); ``config_overrides`` other inference-time fields of the model config
        (e.g. the grasp detector's ``candidate_score``), checked as the config is; ``kw`` go to
        the constructor."""
        model_cls, config_cls = cls.model_classes()
        config = model_config_from(read_config(workdir), str(Path(workdir) / "config.json"), config_cls)
        if score_threshold is not None:
            config = config.replace(detection_score_threshold=float(score_threshold))
        if config_overrides:
            unknown = sorted(set(config_overrides) - {f.name for f in dataclasses.fields(config)})
            if unknown:
                raise ValueError(f"{workdir}: unknown {config_cls.__name__} field(s) {', '.join(unknown)}")
            config = config.replace(**config_overrides)
        variables, step = restore_variables(workdir, step)
        pred = cls(model_cls(config), variables, **kw)
        pred.workdir, pred.step = Path(workdir), step
        return pred

    def __call__(self, image: np.ndarray) -> dict[str, np.ndarray]:
        return self.fetch(self.dispatch(image))

    def dispatch(self, image: np.ndarray) -> dict[str, jax.Array]:
        """Start the detection of ``image [H, W, 3] uint8`` and return without waiting (JAX
        runs it asynchronously): the device arrays, for :meth:`fetch`. So a caller can let the
        host work while the device detects (:meth:`jaxtog.OSTOG.analyse`)."""
        image = _check_image(image)
        h, w = image.shape[:2]
        fitted, scale = letterbox(image, self.image_size)
        det = self._detect(self.variables, fitted[None])
        return self._map(det, jnp.asarray([scale], jnp.float32), height=int(h), width=int(w), **self._map_kw)

    @staticmethod
    def fetch(pending: dict[str, jax.Array]) -> dict[str, np.ndarray]:
        """Wait for a :meth:`dispatch` and bring its outputs to the host (``__call__``'s dict)."""
        out = {k: np.asarray(v)[0] for k, v in jax.device_get(pending).items()}
        out["num_valid"] = int(out["num_valid"])
        return out


@partial(jax.jit, static_argnames=("height", "width", "pack"))
def _map_segments(det, scale, height: int, width: int, pack: bool = False):
    out = map_detections({k: det[k] for k in ("boxes", "scores", "masks", "num_valid")}, scale, height, width,
                         pack=pack)
    return {k: out[k] for k in ("boxes", "scores", "masks_packed" if pack else "masks", "num_valid")}


@partial(jax.jit, static_argnames=("height", "width"))
def _map_grasps(det, scale, height: int, width: int):
    d = det["scores"].shape[1]
    valid = jnp.arange(d)[None, :] < det["num_valid"][:, None]
    vf = valid.astype(jnp.float32)
    return {"boxes": boxes_to_input(det["boxes"].astype(jnp.float32), scale, height, width) * vf[..., None],
            "scores": det["scores"].astype(jnp.float32) * vf,
            "classes": jnp.where(valid, det["classes"], 0).astype(jnp.int32),
            "grasps": grasps_to_input(det["grasps"].astype(jnp.float32), scale) * vf[..., None],
            "num_valid": det["num_valid"].astype(jnp.int32)}


class SegmenterPredictor(_Detector):
    """Class-agnostic instance masks of one image, in its own pixels.

    ``__call__(image [H, W, 3] uint8)`` -> numpy ``boxes [D, 4]``, ``scores [D]``,
    ``masks [D, H, W] bool`` (box-frame probabilities pasted and thresholded at 0.5),
    ``num_valid`` int; sorted by score, slots past ``num_valid`` zero.

    ``pack_masks=True``: ``masks_packed [D, H, ceil(W / 8)] uint8`` (``np.packbits`` along
    W) instead of ``masks``: the same bits, 8x fewer bytes to copy to the host (all D = 100
    slots of a 640x480 image are 31 MB as bool), for a caller that unpacks only the masks it
    keeps (:class:`jaxtog.ostog.OSTOG` does).
    """

    _map = staticmethod(_map_segments)

    def __init__(self, model: Any, variables: Mapping[str, Any], pack_masks: bool = False):
        super().__init__(model, variables)
        self.pack_masks = bool(pack_masks)
        self._map_kw = {"pack": self.pack_masks}

    @staticmethod
    def model_classes():
        from jaxtog.models.mask_rcnn import MaskRCNN, MaskRCNNConfig
        return MaskRCNN, MaskRCNNConfig


class GraspDetectorPredictor(_Detector):
    """Oriented grasp candidates of one image, in its own pixels.

    ``__call__(image)`` -> numpy ``boxes [D, 4]``, ``scores [D]``, ``classes [D] int32``
    (angle bins 1..12, 0 padding), ``grasps [D, 5]`` (x, y, w, h, theta), ``num_valid``.
    """

    _map = staticmethod(_map_grasps)

    @staticmethod
    def model_classes():
        from jaxtog.models.grasp_rcnn import GraspRCNN, GraspRCNNConfig
        return GraspRCNN, GraspRCNNConfig


class MatcherEmbedder:
    """The matcher's embeddings of magnified segments: ``[N, S, S, 3] uint8 -> [N, E]``.

    ``segment_size`` is the side S the matcher trained on (``data.segment_size`` of the
    run's config). One jitted call per batch size (the pipeline pads to a fixed count).
    """

    def __init__(self, model: Any, variables: Mapping[str, Any], segment_size: int,
                 reference_variables: Mapping[str, Any] | None = None):
        dev = jax.local_devices()[0]
        self.model, self.segment_size = model, int(segment_size)
        self.variables = jax.device_put(dict(variables), dev)
        self.reference_variables = (self.variables if reference_variables is None
                                    else jax.device_put(dict(reference_variables), dev))
        self._apply = jax.jit(lambda v, x: model.apply(v, x))
        self.workdir: Path | None = None
        self.step: int | None = None

    @classmethod
    def from_workdir(cls, workdir: str | Path, step: int | None = None) -> "MatcherEmbedder":
        """The matcher of a ``train.matcher`` workdir (model from
        :func:`jaxtog.models.embedder.embedder_from_config`), with its reference stream."""
        from jaxtog.models.embedder import REFERENCE_COLLECTION, embedder_from_config
        where = str(Path(workdir) / "config.json")
        config = read_config(workdir)
        mc = config.get("model")
        if not isinstance(mc, Mapping):
            raise ValueError(f"{where}: needs a 'model' section (a train.matcher run)")
        try:
            model = embedder_from_config(mc)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        size = (config.get("data") or {}).get("segment_size")
        if not isinstance(size, int) or size < 8:
            raise ValueError(f"{where}: needs data.segment_size (the matcher's segment side), got {size!r}")
        raw, step = restore_variables(workdir, step)
        variables = {k: v for k, v in raw.items() if k != REFERENCE_COLLECTION}
        frozen = (config.get("loss") or {}).get("reference_stream") == "frozen" and REFERENCE_COLLECTION in raw
        ref = {**variables, "params": raw[REFERENCE_COLLECTION]} if frozen else None
        out = cls(model, variables, size, ref)
        out.workdir, out.step = Path(workdir), step
        return out

    def __call__(self, segments: np.ndarray) -> np.ndarray:
        return np.asarray(self._apply(self.variables, jnp.asarray(segments)))

    def embed_references(self, segments: np.ndarray) -> np.ndarray:
        return np.asarray(self._apply(self.reference_variables, jnp.asarray(segments)))


__all__ = ["SegmenterPredictor", "GraspDetectorPredictor", "MatcherEmbedder"]
