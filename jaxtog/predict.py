"""GSMR-CNN inference on images of any size, answers in the input image's own pixels.

::

    predictor = GSMRPredictor.from_workdir("runs/gsmr")        # config + latest params
    out = predictor.predict(scene, target)                      # [h, w, 3] / [t, t', 3] uint8
    out["boxes"][:out["num_valid"]]                             # (x1, y1, x2, y2), scene pixels

How an input reaches the model and comes back:

* the scene is resized keeping its aspect ratio so it fits the model's ``image_size``
  and padded bottom/right with zeros -- exactly :func:`jaxtog.data.pipeline.fit_to_size`,
  the training pipeline's transform (scale ``s``: model pixels = input pixels x ``s``);
* the target is squared to ``target_size`` like the training targets
  (:func:`jaxtog.data.targets.square_resize`, padded with the model's mean pixel);
* boxes and grasps come back divided by ``s`` (theta unchanged: the scale is uniform),
  boxes clipped to the input image; each 28 x 28 mask probability map is pasted into its
  box at input resolution by bilinear sampling (torchvision ``roi_align(aligned=True)`` /
  detectron2 ``paste_masks_in_image`` geometry: mask cell k covers
  ``[x1 + k w / M, x1 + (k + 1) w / M)``, zero outside the box) and thresholded at 0.5.

The paste is separable -- ``P = W_y M W_x^T`` with ``W_y [H, M]``, ``W_x [W, M]``
bilinear weights -- so all detections of a batch are pasted by two batched matmuls on
the accelerator. The model call (one compile per batch size) and the mapping back (one
compile per input size) are separate jits, so a new image size never recompiles the
network.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxtog.configs import ConfigError
from jaxtog.data.pipeline import fit_to_size
from jaxtog.data.schema import Sample
from jaxtog.data.targets import MEAN_PIXEL, square_resize
from jaxtog.geometry import clip_boxes
from jaxtog.workdir import read_config as read_workdir_config, restore_variables

MASK_THRESHOLD = 0.5


# ----------------------------------------------------------------------- input side
def letterbox(image: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, float]:
    """``[h, w, 3] uint8`` -> ``([H, W, 3] uint8, scale)``: the training pipeline's
    aspect-keeping resize + bottom/right zero padding (model pixels = input x scale)."""
    empty = Sample(image=image, boxes=np.zeros((0, 4), np.float32),
                   category_ids=np.zeros((0,), np.int32), category_names=[],
                   grasps=np.zeros((0, 0, 5), np.float32), grasp_valid=np.zeros((0, 0), bool))
    fitted, scale = fit_to_size(empty, tuple(size))
    return fitted.image, float(scale)


def prepare_target(target: np.ndarray, size: int, fill: Sequence[int] = MEAN_PIXEL) -> np.ndarray:
    """``[h, w, 3] uint8`` -> ``[size, size, 3] uint8`` as training targets are squared
    (longer side to ``size``, centred, padded with ``fill``); ``size``-square inputs pass."""
    if target.shape[:2] == (size, size):
        return target
    return square_resize(target, size, fill)


def _check_image(image: Any, what: str) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"{what} must be [H, W, 3] uint8 RGB, got {arr.shape} {arr.dtype}")
    if min(arr.shape[:2]) < 1:
        raise ValueError(f"{what} is empty: {arr.shape}")
    return arr


# ----------------------------------------------------------------------- output side
def _array_module(x):
    return jnp if isinstance(x, jax.Array) else np


def boxes_to_input(boxes, scale, height: int, width: int):
    """Model-frame ``[..., D, 4]`` boxes -> input pixels (``/ scale[...]``), clipped to
    the ``height x width`` input. ``scale`` broadcasts over the leading dims."""
    xp = _array_module(boxes)
    s = xp.asarray(scale, boxes.dtype)[..., None, None]
    return clip_boxes(boxes / s, height, width)


def grasps_to_input(grasps, scale):
    """Model-frame ``[..., D, 5]`` grasps -> input pixels: x, y, w, h divided by
    ``scale``; theta kept (a uniform scale turns nothing)."""
    xp = _array_module(grasps)
    s = xp.asarray(scale, grasps.dtype)[..., None, None]
    return xp.concatenate([grasps[..., :4] / s, grasps[..., 4:]], axis=-1)


def _bilinear_weights(xp, starts, ends, n_out: int, m: int):
    """``[..., n_out, m]`` weights sampling m box-frame cells at output pixel centres.

    Output pixel centre ``c = j + 0.5`` sits at mask coordinate
    ``u = (c - start) / (end - start) * m - 0.5`` (cell k has its centre at k); the
    weight of cell k is ``max(0, 1 - |u - k|)``, so outside the box everything is 0."""
    centres = xp.arange(n_out, dtype=np.float32) + 0.5
    extent = xp.maximum(ends - starts, 1e-6)[..., None]
    u = (centres - starts[..., None]) / extent * m - 0.5                    # [..., n_out]
    k = xp.arange(m, dtype=np.float32)
    return xp.maximum(0.0, 1.0 - xp.abs(u[..., None] - k))                 # [..., n_out, m]


def paste_mask_probs(probs, boxes, height: int, width: int):
    """Paste box-frame probabilities ``[..., D, M, M]`` into ``[..., D, H, W]`` images.

    ``boxes [..., D, 4]`` in the output image's pixels. Works on numpy and jnp arrays
    (jnp inside jit: two batched matmuls at full float32 precision)."""
    xp = _array_module(probs)
    m = probs.shape[-1]
    probs = probs.astype(np.float32)
    boxes = boxes.astype(np.float32)
    wy = _bilinear_weights(xp, boxes[..., 1], boxes[..., 3], height, m)      # [..., D, H, M]
    wx = _bilinear_weights(xp, boxes[..., 0], boxes[..., 2], width, m)       # [..., D, W, M]
    if xp is jnp:
        hi = jax.lax.Precision.HIGHEST
        rows = jnp.matmul(wy, probs, precision=hi)                           # [..., D, H, M]
        return jnp.matmul(rows, jnp.swapaxes(wx, -1, -2), precision=hi)
    return (wy @ probs) @ np.swapaxes(wx, -1, -2)


def paste_masks(probs, boxes, height: int, width: int, threshold: float = MASK_THRESHOLD):
    """:func:`paste_mask_probs` thresholded: ``[..., D, H, W] bool`` (``p >= threshold``)."""
    return paste_mask_probs(probs, boxes, height, width) >= threshold


def unpack_masks(packed: np.ndarray, width: int) -> np.ndarray:
    """``[..., H, ceil(W / 8)] uint8`` bit-packed masks -> ``[..., H, W] bool``."""
    return np.unpackbits(packed, axis=-1, count=width).astype(bool)


def map_detections(det: Mapping[str, jax.Array], scale: jax.Array, height: int, width: int,
                   threshold: float = MASK_THRESHOLD, with_logits: bool = False,
                   pack: bool = False) -> dict[str, jax.Array]:
    """Model-frame detections -> the input's frame (jnp; jit with static sizes).

    Args:
      det: the model's ``detect`` output: ``boxes [B, D, 4]``, ``scores [B, D]``,
        ``masks [B, D, M, M]`` probabilities, ``num_valid [B]`` and, from a model with
        a grasp head, ``grasps [B, D, 5]`` (a segmenter has none).
      scale: ``[B]`` model pixels per input pixel.
      height, width: the input image size.
      pack: return ``masks_packed [B, D, H, ceil(W / 8)] uint8`` (np.packbits layout,
        8x less to copy to the host) instead of ``masks [B, D, H, W] bool``.
    Returns:
      ``boxes``, ``scores``, ``grasps`` (when given), ``num_valid``, masks as above, and with
      ``with_logits`` ``mask_logits [B, D, M, M]`` (from the probabilities, clipped).
      Slots past ``num_valid`` are zero / False.
    """
    num_valid = jnp.asarray(det["num_valid"], jnp.int32)
    d = det["boxes"].shape[1]
    valid = jnp.arange(d)[None, :] < num_valid[:, None]                          # [B, D]
    scale = jnp.asarray(scale, jnp.float32)
    raw_boxes = det["boxes"].astype(jnp.float32) / scale[:, None, None]
    probs = det["masks"].astype(jnp.float32)
    masks = paste_masks(probs, raw_boxes, height, width, threshold) & valid[..., None, None]
    vf = valid.astype(jnp.float32)
    out = {
        "boxes": clip_boxes(raw_boxes, height, width) * vf[..., None],
        "scores": det["scores"].astype(jnp.float32) * vf,
        "num_valid": num_valid,
    }
    if "grasps" in det:
        out["grasps"] = grasps_to_input(det["grasps"].astype(jnp.float32), scale) * vf[..., None]
    if pack:
        out["masks_packed"] = jnp.packbits(masks, axis=-1)
    else:
        out["masks"] = masks
    if with_logits:
        p = jnp.clip(probs, 1e-6, 1 - 1e-6)
        out["mask_logits"] = (jnp.log(p) - jnp.log1p(-p)) * vf[..., None, None]
    return out


# ----------------------------------------------------------------------- checkpoints
# Workdirs are read by jaxtog.workdir (the same module train.loop writes them with):
# read_workdir_config and restore_variables are its read_config and restore_variables.


def model_config_from(config: Mapping[str, Any], where: str = "config", cls: type | None = None) -> Any:
    """The model config of a training config dict: ``cls(**config["model"])``.

    ``cls`` is a model config dataclass, by default
    :class:`~jaxtog.models.gsmr.GSMRConfig` (the segmenter's and grasp detector's
    predictors and :mod:`train.detection` pass theirs). JSON lists become tuples. A
    missing section, an unknown field or a value the config rejects is a
    :class:`jaxtog.configs.ConfigError` (a ValueError) naming ``where`` and the fields."""
    import dataclasses
    if cls is None:
        from jaxtog.models.gsmr import GSMRConfig as cls
    section = config.get("model")
    if not isinstance(section, Mapping):
        raise ConfigError(f"{where}: needs a 'model' section of {cls.__name__} fields, got "
                          f"{type(section).__name__ if section is not None else 'none'}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(section) - fields)
    if unknown:
        raise ConfigError(f"{where}: unknown model settings {unknown}; {cls.__name__} has {sorted(fields)}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in section.items()}
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: model section: {e}") from None


# ----------------------------------------------------------------------- predictor
F32_LAYERS = ("cls", "box", "grasp")          # the heads' float32 output layers (jaxtog.models.heads)


def cast_params_for_inference(params: Any, dtype: Any) -> Any:
    """``params`` with every conv / dense ``kernel`` and ``bias`` that Flax casts to the
    compute ``dtype`` on each call cast once here, so a call skips the casts and the
    weights take half the memory. Norm parameters and the float32 output layers
    (:data:`F32_LAYERS`) stay float32.

    Not bit-identical: with float32 masters XLA may keep the cast-inside-jit weights at
    float32 precision (``xla_allow_excess_precision``), so ``detect`` moves by bf16
    rounding (boxes within 0.31 px, scores within 1.3e-5, the same masks, on the
    random-weight tiny model of tests/test_predict.py on a CPU)."""
    def cast(path, a):
        names = [getattr(k, "key", str(k)) for k in path]
        keep = (names[-1] not in ("kernel", "bias") or any(n in F32_LAYERS for n in names[-2:-1])
                or names[-2] == "gn" or names[-2].startswith("norm"))
        return a if keep or a.dtype != np.float32 else a.astype(dtype)

    return jax.tree_util.tree_map_with_path(cast, params)


_map_jit = jax.jit(map_detections, static_argnames=("height", "width", "threshold", "with_logits", "pack"))
_DETECT_CACHE: dict[Any, Any] = {}


def _jitted_method(model: Any, method: str):
    """One jitted ``model.<method>`` (``detect``, ``embed_target``, ...) per (hashable,
    equal) model, shared by every predictor, so a second predictor of the same model --
    another checkpoint -- compiles nothing."""
    try:
        hash(model)
        key = (model, method)
    except TypeError:
        key = (id(model), method)
    if key not in _DETECT_CACHE:
        fn = getattr(type(model), method)
        _DETECT_CACHE[key] = jax.jit(lambda v, *a: model.apply(v, *a, method=fn))
    return _DETECT_CACHE[key]


@dataclasses.dataclass(frozen=True)
class TargetEmbedding:
    """Targets embedded once (:meth:`GSMRPredictor.embed_targets`): per FPN level the
    pooled target features ``[N, 1, 1, C] float32`` on the device. Pass it where a
    predictor takes targets; N = 1 serves every scene of a batch."""

    codes: Mapping[str, jax.Array]
    count: int


class GSMRPredictor:
    """Jitted GSMR-CNN inference: ``predict`` one (scene, target), ``predict_batch`` many.

    Args:
      config: a :class:`~jaxtog.models.gsmr.GSMRConfig` (``image_size``, ``target_size``).
      variables: the model's variables (``{"params": ..., [frozen stats]}``).
      model: a flax module with a ``detect(scene [B, H, W, 3], target [B, T, T, 3])``
        method returning ``boxes``, ``scores``, ``masks`` (box-frame probabilities),
        ``grasps`` and ``num_valid`` in model pixels, as
        :meth:`jaxtog.models.gsmr.GSMRCNN.detect` (the default, ``GSMRCNN(config)``).
      score_threshold: overrides ``config.detection_score_threshold``.
      target_background: fill of the target's padding, "mean" (training default) or "zero".
      cast_params: cast the GSMR-CNN layers' weights to the compute dtype once
        (:func:`cast_params_for_inference`: no per-call casts, outputs equal to bf16
        rounding, not bitwise). Off by default until the GPU latency gain is measured
        (``eval.bench_gsmr --detect-bf16``).
    """

    def __init__(self, config: Any, variables: Mapping[str, Any], model: Any = None,
                 score_threshold: float | None = None, target_background: str = "mean",
                 cast_params: bool = False):
        if score_threshold is not None:
            config = config.replace(detection_score_threshold=float(score_threshold))
        if model is None:
            from jaxtog.models.gsmr import GSMRCNN
            model = GSMRCNN(config)
        if cast_params:
            variables = {**variables, "params": cast_params_for_inference(variables["params"], config.compute_dtype)}
        if target_background not in ("mean", "zero"):
            raise ValueError(f"target_background must be 'mean' or 'zero', got {target_background!r}")
        self.config, self.model = config, model
        # Committed to one device whatever their origin (orbax restores committed arrays,
        # an init does not): jit caches by committedness, so this keeps one compile.
        self.variables = jax.device_put(variables, jax.local_devices()[0])
        self.image_size = tuple(int(v) for v in config.image_size)
        self.target_size = int(config.target_size)
        self.target_fill = MEAN_PIXEL if target_background == "mean" else (0, 0, 0)
        self.step: int | None = None
        self.workdir: Path | None = None
        self._detect = _jitted_method(model, "detect")
        self._map = _map_jit

    @classmethod
    def from_workdir(cls, workdir: str | Path, step: int | None = None, **kw) -> "GSMRPredictor":
        """Config (``workdir/config.json``'s ``model`` section) + params of checkpoint
        ``step`` (default latest) of a :mod:`train.gsmr` run; ``kw`` as in ``__init__``."""
        cfg = read_workdir_config(workdir)
        config = model_config_from(cfg, str(Path(workdir) / "config.json"))
        data = cfg.get("data") if isinstance(cfg.get("data"), Mapping) else {}
        kw.setdefault("target_background", data.get("target_background", "mean"))
        variables, step = restore_variables(workdir, step)
        pred = cls(config, variables, **kw)
        pred.step, pred.workdir = step, Path(workdir)
        return pred

    # ------------------------------------------------------------------ host side
    def prepare(self, scenes: Sequence[np.ndarray], targets: Sequence[np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model inputs ``([B, H, W, 3], [B, T, T, 3], scale [B])`` from raw images."""
        if len(scenes) != len(targets):
            raise ValueError(f"{len(scenes)} scenes but {len(targets)} targets")
        s_in, scales = self.prepare_scenes(scenes)
        return s_in, self.prepare_targets(targets), scales

    def prepare_scenes(self, scenes: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """``([B, H, W, 3] uint8, scale [B])``: the scenes letterboxed to the model's size."""
        if len(scenes) == 0:
            raise ValueError("predict_batch needs at least one scene")
        s_in, scales = [], []
        for i, s in enumerate(scenes):
            fitted, scale = letterbox(_check_image(s, f"scene {i}"), self.image_size)
            s_in.append(fitted)
            scales.append(scale)
        return np.stack(s_in), np.asarray(scales, np.float32)

    def prepare_targets(self, targets: Sequence[np.ndarray]) -> np.ndarray:
        """``[N, T, T, 3] uint8``: the targets padded square and resized, as in training."""
        if len(targets) == 0:
            raise ValueError("needs at least one target")
        return np.stack([prepare_target(_check_image(t, f"target {i}"), self.target_size, self.target_fill)
                         for i, t in enumerate(targets)])

    def embed_targets(self, targets: Sequence[np.ndarray]) -> TargetEmbedding:
        """Embed N target images once (their pyramid runs here, not in every later call);
        pass the result as ``targets`` to :meth:`predict`, :meth:`predict_batch` or
        :meth:`dispatch`. The detections are those of the images themselves."""
        if not hasattr(self.model, "embed_target"):
            raise TypeError(f"{type(self.model).__name__} has no embed_target: it cannot cache targets")
        t_in = self.prepare_targets(targets)
        codes = _jitted_method(self.model, "embed_target")(self.variables, t_in)
        return TargetEmbedding(codes, int(t_in.shape[0]))

    def embed_target(self, target: np.ndarray) -> TargetEmbedding:
        """One target image ``[t, t', 3] uint8`` embedded once (see :meth:`embed_targets`)."""
        return self.embed_targets([target])

    def dispatch(self, scenes: Sequence[np.ndarray] | np.ndarray,
                 targets: Sequence[np.ndarray] | np.ndarray, return_logits: bool = False,
                 packed_masks: bool = False) -> "PendingPrediction":
        """Start :meth:`predict_batch` on the device and return at once; ``.result()``
        waits and copies to the host (so the host can prepare the next batch meanwhile)."""
        sizes = {tuple(np.shape(s)[:2]) for s in scenes}
        if len(sizes) != 1:
            raise ValueError(f"predict_batch needs same-size scenes, got sizes {sorted(sizes)}; "
                             "call it per size (or use predict)")
        (h, w), = sizes
        if isinstance(targets, TargetEmbedding):
            if targets.count not in (1, len(scenes)):
                raise ValueError(f"{len(scenes)} scenes but a TargetEmbedding of {targets.count} targets "
                                 "(give one per scene, or one for all)")
            s_in, scales = self.prepare_scenes(scenes)
            det = _jitted_method(self.model, "detect_embedded")(self.variables, s_in, dict(targets.codes))
        else:
            s_in, t_in, scales = self.prepare(scenes, targets)
            det = self._detect(self.variables, s_in, t_in)
        out = self._map(det, scales, height=int(h), width=int(w), threshold=MASK_THRESHOLD,
                        with_logits=bool(return_logits), pack=bool(packed_masks))
        return PendingPrediction(out)

    def predict_batch(self, scenes: Sequence[np.ndarray] | np.ndarray,
                      targets: Sequence[np.ndarray] | np.ndarray, return_logits: bool = False,
                      packed_masks: bool = False) -> dict[str, np.ndarray]:
        """Detections for B (scene, target) pairs; all scenes must share one size.

        Args:
          scenes: ``[B, h, w, 3] uint8`` (or a list of same-size images).
          targets: ``[B, t, t', 3] uint8`` or a list of any-size target images, or a
            :class:`TargetEmbedding` of B targets or of one for every scene.
          return_logits: also return ``mask_logits [B, D, M, M]`` (box frame).
          packed_masks: return ``masks_packed [B, D, h, ceil(w / 8)] uint8`` (see
            :func:`unpack_masks`) instead of ``masks`` -- 8x less host memory.
        Returns:
          numpy ``boxes [B, D, 4]``, ``scores [B, D]``, ``masks [B, D, h, w] bool``,
          ``grasps [B, D, 5]``, ``num_valid [B] int32``, in the scenes' pixels;
          D = ``config.max_detections``, sorted by score, slots past ``num_valid`` zero.
        """
        return self.dispatch(scenes, targets, return_logits, packed_masks).result()

    def predict(self, scene: np.ndarray, target: "np.ndarray | TargetEmbedding", return_logits: bool = False
                ) -> dict[str, np.ndarray]:
        """One scene ``[h, w, 3] uint8`` and target ``[t, t', 3] uint8`` (or one embedded
        with :meth:`embed_target`) -> ``boxes [D, 4]``, ``scores [D]``, ``masks [D, h, w]
        bool``, ``grasps [D, 5]``, ``num_valid`` (int), optional ``mask_logits [D, M, M]``;
        the scene's pixels (see :meth:`predict_batch`)."""
        if isinstance(target, TargetEmbedding) and target.count != 1:
            raise ValueError(f"predict takes one target; this TargetEmbedding has {target.count}")
        targets = target if isinstance(target, TargetEmbedding) else [target]
        out = self.predict_batch([scene], targets, return_logits=return_logits)
        res = {k: v[0] for k, v in out.items()}
        res["num_valid"] = int(res["num_valid"])
        return res


class PendingPrediction:
    """Device arrays of a dispatched batch; :meth:`result` copies them to numpy once."""

    def __init__(self, out: Mapping[str, jax.Array]):
        self._out, self._host = out, None

    def result(self) -> dict[str, np.ndarray]:
        if self._host is None:
            self._host = {k: np.asarray(v) for k, v in jax.device_get(self._out).items()}
            self._out = None
        return self._host


def trim(det: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One image's padded predictor output cut to its ``num_valid`` detections."""
    n = int(np.asarray(det["num_valid"]))
    return {k: (v if k == "num_valid" else np.asarray(v)[:n]) for k, v in det.items()}


__all__ = ["GSMRPredictor", "PendingPrediction", "TargetEmbedding", "letterbox", "prepare_target", "boxes_to_input", "grasps_to_input",
           "paste_mask_probs", "paste_masks", "unpack_masks", "map_detections",
           "read_workdir_config", "model_config_from", "restore_variables", "trim", "MASK_THRESHOLD"]
