"""OS-TOG: one scene image, an object name and a task name in; a task-oriented grasp out.

::

    ostog = OSTOG.from_workdirs(segmenter="runs/seg", matcher="runs/matcher",
                                grasp_detector="runs/grasp", database="db/database.json")
    res = ostog.predict(image, "mug", "pouring")      # image [H, W, 3] uint8
    res.status, res.grasp                             # "ok", (x, y, w, h, theta) image pixels

The steps (Holomjova et al., OS-TOG; the database: :mod:`jaxtog.database`):

1. **segment** the scene with the class-agnostic Mask R-CNN; detections scoring below
   ``segment_threshold`` (OS-TOG: 0.9) or with an empty pasted mask are dropped; at most
   ``max_segments`` (by score) go on.
2. **magnify** each segment the way the matcher's training segments were made
   (:func:`jaxtog.data.segments.magnified_segment`: crop the mask's box, zero the
   background, longer side to the matcher's ``segment_size``, pad to a square).
3. **embed** all segments in one call of the matcher (padded to ``max_segments``, so one
   compile), and pick the segment nearest (L2) the database reference of the object,
   magnified the same way. No segment: ``status = "no_segment"``; the nearest farther
   than ``max_match_distance`` (when given): ``"no_match"``.
4. the **reference region** from the task's constraint
   (:func:`jaxtog.database.reference_mask`): ``"a"`` the object's ``a`` part, ``""``
   the whole object, ``"NOT a"`` the object minus ``a`` (whole when it has no ``a``).
5. **rotation**: the reference turned by 0, 45, ..., 315 degrees
   (:func:`jaxtog.models.affcorrs.rotate`, counter-clockwise; OS-TOG's own loop skips
   0) is embedded by the matcher and the angle nearest the matched segment is kept.
6. **transfer** the reference region onto the matched segment with AffCorrs
   (:mod:`jaxtog.models.affcorrs`), the reference turned by that angle; both crops are
   magnified to ``transfer_size`` (OS-TOG: 256), and the transferred part is mapped back
   to image pixels (:meth:`~jaxtog.data.segments.SegmentTransform.to_source`: un-padded,
   resized bilinearly, cut at 0.5) and kept inside the matched segment's mask (a grasp centre off the object is no task grasp).
   When the region is the whole object (``""``, or ``"NOT a"`` on an object without
   ``a``) nothing is transferred: the region is the matched segment's mask.
7. **grasps**: candidates of the oriented grasp detector scoring above
   ``grasp_threshold`` (OS-TOG: 0.5) whose centre pixel lies in the region; the most
   confident is the answer, else ``status = "no_grasp_in_region"``.

Steps 1, 2, 3's embedding and 7's detection depend on the image only
(:meth:`OSTOG.analyse` -> :class:`SceneAnalysis`); the rest on the object and task
(:meth:`OSTOG.reason`), so several (object, task) questions about one scene pay for the
networks once. Reference embeddings and AffCorrs' reference encodings are cached per
object. Every stage is timed in milliseconds with ``jax.block_until_ready``.

The sub-models are injected (any callables with the contracts below), so tests can pass
fakes; :meth:`OSTOG.from_workdirs` builds the trained ones (:mod:`jaxtog.ostog_models`):

* ``segment(image) -> {"boxes" [D, 4], "scores" [D], "masks" [D, H, W] bool, "num_valid"}``
  (or ``"masks_packed" [D, H, ceil(W / 8)] uint8``, ``np.packbits`` along W: only the kept
  segments are unpacked)
* ``embed(segments [N, S, S, 3] uint8) -> [N, E]`` (and ``embed_reference``, default
  ``embed``, for the database side)
* ``detect_grasps(image) -> {"grasps" [D, 5], "scores" [D], "classes" [D], "num_valid"}``
* ``transfer(key, ref_image, ref_object, ref_part, angle, target_image, target_mask) ->
  [T, T]`` P(part) on the target crop, the reference crop (``[S, S]``, unturned) turned
  by ``angle`` degrees first (:func:`jaxtog.models.affcorrs.rotate`); ``key`` names the
  (object, region) for caching (default :class:`PartTransfer`, AffCorrs).
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import os
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import numpy as np

from jaxtog.data.segments import SEGMENT_SIZE, SegmentTransform, magnified_segment
from jaxtog.database import Database, load_database, reference_image, reference_mask, task_applies
from jaxtog.geometry import grasp_centres_in

SEGMENT_THRESHOLD = 0.9       # OS-TOG's instance-segmentation confidence
GRASP_THRESHOLD = 0.5         # OS-TOG's grasp candidates: confidence > 0.5
ROTATIONS: tuple[int, ...] = (0, 45, 90, 135, 180, 225, 270, 315)
STATUSES = ("ok", "no_segment", "no_match", "no_grasp_in_region")


# ============================================================================ results
@dataclasses.dataclass
class Segments:
    """Kept instance segments of a scene, by score: ``boxes [N, 4]``, ``scores [N]``,
    ``masks [N, H, W] bool`` (image pixels)."""

    boxes: np.ndarray
    scores: np.ndarray
    masks: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


@dataclasses.dataclass
class GraspCandidates:
    """Grasp detections above the threshold: ``grasps [G, 5]``, ``scores [G]``, ``classes [G]``."""

    grasps: np.ndarray
    scores: np.ndarray
    classes: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    def take(self, keep: np.ndarray) -> "GraspCandidates":
        return GraspCandidates(self.grasps[keep], self.scores[keep], self.classes[keep])


@dataclasses.dataclass
class SceneAnalysis:
    """What a scene gives before any object or task: segments, their magnified crops
    ``[N, S, S, 3]`` and transforms, embeddings ``[N, E]``, grasp candidates, the
    detections dropped (``dropped``: reason -> count) and stage timings (ms)."""

    image: np.ndarray
    segments: Segments
    crops: np.ndarray
    transforms: list[SegmentTransform]
    embeddings: np.ndarray
    candidates: GraspCandidates
    dropped: dict[str, int]
    timings_ms: dict[str, float]


@dataclasses.dataclass
class OSTOGResult:
    """The answer and every intermediate of one (image, object, task) question.

    Attributes:
      status: one of :data:`STATUSES`; ``message`` says why when not "ok".
      grasp: ``[5]`` (x, y, w, h, theta) in input-image pixels, or None; ``grasp_score``.
      segments: the kept segments; ``match_distances [N]`` L2 to the reference;
        ``chosen_segment`` index (-1 when none).
      rotation: the reference angle kept (degrees) and ``rotation_distances [8]`` (L2 of
        each turned reference to the matched segment, :data:`ROTATIONS` order).
      constraint: the task's constraint text; ``reference_region [h, w] bool`` the region
        on the reference image; ``task_region [H, W] bool`` on the scene (None before it).
      candidates: every grasp candidate above the threshold, by score; ``in_region [G]
        bool`` (:attr:`in_region_candidates` the ones inside).
      timings_ms: per stage (the scene's and this question's), and ``total``.
    """

    status: str
    object_name: str
    task_name: str
    constraint: str
    grasp: np.ndarray | None
    grasp_score: float | None
    segments: Segments
    match_distances: np.ndarray
    chosen_segment: int
    rotation: int | None
    rotation_distances: np.ndarray | None
    reference_region: np.ndarray
    task_region: np.ndarray | None
    candidates: GraspCandidates
    in_region: np.ndarray
    timings_ms: dict[str, float]
    dropped: dict[str, int]
    message: str = ""

    @property
    def in_region_candidates(self) -> GraspCandidates:
        """The candidates whose centre lies in the task region, by score."""
        return self.candidates.take(self.in_region)

    def summary(self) -> str:
        """A few lines for a terminal."""
        lines = [f"OS-TOG: object {self.object_name!r}, task {self.task_name!r} "
                 f"(constraint {self.constraint!r}): {self.status}" + (f" -- {self.message}" if self.message else "")]
        drop = ", ".join(f"{v} {k}" for k, v in self.dropped.items() if v)
        lines.append(f"  segments: {len(self.segments)}" + (f" (dropped: {drop})" if drop else ""))
        if len(self.match_distances):
            order = np.argsort(self.match_distances)
            lines.append("  match distances (nearest first): " + ", ".join(
                f"#{i} {self.match_distances[i]:.3f}" for i in order[:5]))
        if self.chosen_segment >= 0:
            b = self.segments.boxes[self.chosen_segment]
            lines.append(f"  matched segment #{self.chosen_segment} box ({b[0]:.0f}, {b[1]:.0f}, {b[2]:.0f}, "
                         f"{b[3]:.0f}), reference rotation {self.rotation} deg")
        if self.task_region is not None:
            lines.append(f"  task region: {int(self.task_region.sum())} px")
        lines.append(f"  grasp candidates: {len(self.candidates)}, in the region: {int(self.in_region.sum())}")
        if self.grasp is not None:
            x, y, w, h, t = self.grasp
            lines.append(f"  grasp: x {x:.1f} y {y:.1f} w {w:.1f} h {h:.1f} theta {np.degrees(t):.1f} deg, "
                         f"score {self.grasp_score:.3f}")
        lines.append("  timings (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in self.timings_ms.items()))
        return "\n".join(lines)


# ============================================================================ affordance transfer
class PartTransfer:
    """AffCorrs transfer of a reference part onto a target crop. The reference's encoding
    (descriptors, part clusters) is cached by ``(key, angle)``, the target's (descriptors,
    foreground/background clusters) by its pixels, so the parts of several tasks or
    references transferred onto one segment encode it once.

    ``__call__(key, ref_image [S, S, 3], ref_object [S, S], ref_part [S, S], angle,
    target_image [T, T, 3], target_mask [T, T]) -> [T, T] float32`` P(part).

    ``flip_search``: also encode the mirrored reference and keep whichever of the two the
    extractor's pooled embedding finds nearer the target (AffCorrs' flip hypothesis; off
    in OS-TOG). ``rotation_search``: ignore the pipeline's ``angle`` and let the extractor's
    pooled embedding choose among AffCorrs' turns (``config.angles``) the same way (off: the
    matcher's rotation choice, as in OS-TOG).
    """

    def __init__(self, extractor: Any, config: Any = None, seed: int = 0, cache_size: int = 256,
                 target_cache_size: int = 4, flip_search: bool = False, rotation_search: bool = False):
        from jaxtog.models import affcorrs as ac
        self._ac = ac
        self.flip_search, self.rotation_search = bool(flip_search), bool(rotation_search)
        self.affcorrs = ac.AffCorrs(extractor, ac.AffCorrsConfig() if config is None else config, seed)
        self._refs: dict[Any, dict] = {}
        self._targets: dict[str, dict] = {}
        self.cache_size, self.target_cache_size = cache_size, target_cache_size

    def forget_targets(self) -> None:
        """Drop the cached target encodings (timings of a new scene's transfer)."""
        self._targets.clear()

    @staticmethod
    def _put(cache: dict, key, value, size: int) -> None:
        if len(cache) >= size:
            cache.pop(next(iter(cache)))
        cache[key] = value

    def __call__(self, key, ref_image, ref_object, ref_part, angle: int, target_image, target_mask) -> np.ndarray:
        ac = self._ac
        if self.rotation_search:
            angle = None                 # one encoding of every turn, whatever the pipeline chose
        ref = self._refs.get((key, angle))
        if ref is None:
            if angle is None:
                poses = ac.pose_hypotheses(True, self.flip_search, self.affcorrs.config.angles)
            else:
                poses = ((int(angle), False), (int(angle), True)) if self.flip_search else ((int(angle), False),)
            ref = self.affcorrs.encode_reference(ref_image, ref_object, ref_part, poses=poses)
            self._put(self._refs, (key, angle), ref, self.cache_size)
        target_mask = np.asarray(target_mask, bool)
        tkey = hashlib.sha1(np.ascontiguousarray(target_image).tobytes() + np.packbits(target_mask).tobytes()).hexdigest()
        tgt = self._targets.get(tkey)
        if tgt is None:
            enc = self.affcorrs.encode_target(target_image, target_mask)
            tgt = (ac.target_slice(enc, 0), enc["embed"][0])
            self._put(self._targets, tkey, tgt, self.target_cache_size)
        tgt, tgt_embed = tgt
        pose = int(ac.select_pose(ref["embed"], tgt_embed)) if len(ref["embed"]) > 1 else 0
        one = {k: v[pose:pose + 1] for k, v in ref.items() if k != "embed"}
        prob = ac.transfer_onto_target(one, tgt, self.affcorrs.config)
        return ac.paste_back(np.asarray(prob[0]), target_image.shape[:2])


def _rotate(image: np.ndarray, mask: np.ndarray, angle: int) -> np.ndarray:
    from jaxtog.models.affcorrs import rotate
    return rotate(image, mask[None], angle)[0]


def _l2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).sum(-1), 0.0))


# ============================================================================ pipeline
@dataclasses.dataclass
class _Reference:
    """A database object magnified for the matcher (turned by every rotation, embedded)
    and for the transfer (``crop``, ``mask``, ``transform`` at ``transfer_size``)."""

    embeddings: np.ndarray        # [len(ROTATIONS), E]
    crop: np.ndarray
    mask: np.ndarray
    transform: SegmentTransform


class OSTOG:
    """The OS-TOG pipeline over injected sub-models (module docstring).

    Args:
      segment, embed, detect_grasps: the sub-model callables (module docstring).
      database: a :class:`~jaxtog.database.Database` or the path of its JSON.
      extractor: AffCorrs' dense extractor (a name of
        :func:`jaxtog.models.extractors.make_extractor` or an extractor) for the default
        :class:`PartTransfer`; ignored when ``transfer`` is given.
      affcorrs_config: :class:`~jaxtog.models.affcorrs.AffCorrsConfig` (default: its defaults).
      transfer: a transfer callable replacing AffCorrs.
      embed_reference: the matcher's reference stream (default ``embed``).
      segment_size: the matcher's segment side (default ``embed.segment_size`` or 256).
      transfer_size: side of the crops given to the transfer (OS-TOG: 256).
      max_segments: segments embedded per scene (the fixed batch of the matcher call).
      segment_threshold, grasp_threshold: score cut-offs (OS-TOG: 0.9, > 0.5).
      max_match_distance: nearest L2 distance above which the object counts as absent.
      match_rotations: match against the nearest of the reference's 8 turns (the ones
        the rotation choice embeds anyway) instead of the reference as stored (OS-TOG:
        False). An option, for objects lying at any yaw; not OS-TOG's method.
      flip_search: the default transfer also tries the mirrored reference
        (:class:`PartTransfer`; off in OS-TOG).
      transfer_rotation_search: the default transfer chooses the reference's turn itself
        (:class:`PartTransfer`'s ``rotation_search``) instead of using the matcher's.
    """

    def __init__(self, segment: Callable, embed: Callable, detect_grasps: Callable,
                 database: Database | str | Path, extractor: Any = "classical", *,
                 affcorrs_config: Any = None, transfer: Callable | None = None,
                 embed_reference: Callable | None = None, segment_size: int | None = None,
                 transfer_size: int = SEGMENT_SIZE, max_segments: int = 16,
                 segment_threshold: float = SEGMENT_THRESHOLD, grasp_threshold: float = GRASP_THRESHOLD,
                 max_match_distance: float | None = None, match_rotations: bool = False,
                 flip_search: bool = False, transfer_rotation_search: bool = False):
        self.segment, self.embed, self.detect_grasps = segment, embed, detect_grasps
        self.embed_reference = embed_reference or getattr(embed, "embed_references", None) or embed
        self.database = database if isinstance(database, Database) else load_database(database)
        if transfer is None:
            if isinstance(extractor, str):
                from jaxtog.models.extractors import make_extractor
                extractor = make_extractor(extractor)
            transfer = PartTransfer(extractor, affcorrs_config, flip_search=flip_search,
                                    rotation_search=transfer_rotation_search)
        self.transfer = transfer
        self.segment_size = int(segment_size or getattr(embed, "segment_size", SEGMENT_SIZE))
        self.transfer_size = int(transfer_size)
        if max_segments < 1:
            raise ValueError(f"max_segments must be >= 1, got {max_segments}")
        self.max_segments = int(max_segments)
        self.segment_threshold, self.grasp_threshold = float(segment_threshold), float(grasp_threshold)
        self.max_match_distance = None if max_match_distance is None else float(max_match_distance)
        self.match_rotations = bool(match_rotations)
        self._references: dict[str, _Reference] = {}

    @classmethod
    def from_workdirs(cls, segmenter: str | Path, matcher: str | Path, grasp_detector: str | Path,
                      database: Database | str | Path, extractor: Any = "classical", **kw) -> "OSTOG":
        """The trained sub-models of three training workdirs (:mod:`jaxtog.ostog_models`);
        ``kw`` as in ``__init__``. The detectors' own score cuts are set to the pipeline's
        thresholds, so no candidate above them is lost inside the model. ``grasp_candidate_score``
        (kw, default the workdir's, "class"): the grasp detector's candidate scoring
        (:class:`~jaxtog.models.grasp_rcnn.GraspRCNNConfig`'s ``candidate_score``; "grasp" is an
        option, not OS-TOG's)."""
        from jaxtog.ostog_models import GraspDetectorPredictor, MatcherEmbedder, SegmenterPredictor
        score = kw.pop("grasp_candidate_score", None)
        emb = MatcherEmbedder.from_workdir(matcher)
        # packed: the pipeline unpacks only the <= max_segments masks it keeps
        seg = SegmenterPredictor.from_workdir(segmenter, score_threshold=kw.get("segment_threshold", SEGMENT_THRESHOLD),
                                              pack_masks=True)
        grasps = GraspDetectorPredictor.from_workdir(grasp_detector,
                                                     score_threshold=kw.get("grasp_threshold", GRASP_THRESHOLD),
                                                     config_overrides={"candidate_score": score} if score else None)
        return cls(seg, emb, grasps, database, extractor, embed_reference=emb.embed_references, **kw)

    # ------------------------------------------------------------------ names
    def check_question(self, object_name: str, task_name: str) -> None:
        """:func:`check_question` on this pipeline's database."""
        check_question(self.database, object_name, task_name)

    # ------------------------------------------------------------------ scene
    def analyse(self, image: np.ndarray) -> SceneAnalysis:
        """Segments, magnified crops, embeddings and grasp candidates of one image."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 1:
            raise ValueError(f"image must be [H, W, 3] uint8 RGB, got {image.shape} {image.dtype}")
        h, w = image.shape[:2]
        times: dict[str, float] = {}
        det, times["segment"] = _timed(self.segment, image)
        # A grasp detector that can be started without waiting (dispatch / fetch, as
        # jaxtog.ostog_models' predictors) runs on the device while the host cuts and
        # magnifies the segments; its "grasps" time is then its dispatch plus what is left
        # to wait for after the embedding, and the embedding's wait includes the grasp
        # detector's device time still queued before it. The outputs are the same.
        pending, t_dispatch = None, 0.0
        if callable(getattr(self.detect_grasps, "dispatch", None)) and callable(getattr(self.detect_grasps, "fetch", None)):
            t = time.perf_counter()
            pending = self.detect_grasps.dispatch(image)
            t_dispatch = (time.perf_counter() - t) * 1e3
        t0 = time.perf_counter()
        n = int(det["num_valid"])
        scores = np.asarray(det["scores"], np.float32)[:n]
        packed = "masks" not in det and "masks_packed" in det
        masks = np.asarray(det["masks_packed"], np.uint8)[:n] if packed else np.asarray(det["masks"], bool)[:n]
        if masks.shape[1:] != ((h, (w + 7) // 8) if packed else (h, w)):
            raise ValueError(f"segment() returned {'packed ' if packed else ''}masks {masks.shape[1:]} "
                             f"for a {h}x{w} image")
        dropped = {"below segment threshold": int((scores < self.segment_threshold).sum())}
        keep = np.flatnonzero(scores >= self.segment_threshold)
        empty = keep[~masks[keep].any(axis=(1, 2))]          # a packed mask is empty iff its bytes are
        dropped["empty mask"] = len(empty)
        keep = np.setdiff1d(keep, empty)
        keep = keep[np.argsort(-scores[keep], kind="stable")]
        dropped[f"over max_segments {self.max_segments}"] = max(0, len(keep) - self.max_segments)
        keep = keep[:self.max_segments]
        # unpackbits gives 0/1 bytes: viewed as bool, not copied (astype was 7x the unpacking)
        kept = (np.unpackbits(masks[keep], axis=-1, count=w).view(bool) if packed else masks[keep])
        segs = Segments(np.asarray(det["boxes"], np.float32)[keep].reshape(-1, 4), scores[keep], kept)
        cut = _magnify_pool().map(lambda m: magnified_segment(image, m, self.segment_size), segs.masks)
        crops, transforms = [], []
        for crop, _, t in cut:
            crops.append(crop)
            transforms.append(t)
        s = self.segment_size
        crops = np.stack(crops) if crops else np.zeros((0, s, s, 3), np.uint8)
        times["magnify"] = (time.perf_counter() - t0) * 1e3
        emb, times["embed"] = _timed(self._embed_padded, self.embed, crops)
        if not np.isfinite(emb).all():
            raise FloatingPointError(f"the matcher returned non-finite embeddings for "
                                     f"{int((~np.isfinite(emb).all(1)).sum())} of {len(emb)} segments")
        if pending is None:
            g, times["grasps"] = _timed(self.detect_grasps, image)
        else:
            g, t_wait = _timed(self.detect_grasps.fetch, pending)
            times["grasps"] = t_dispatch + t_wait
        ng = int(g["num_valid"])
        gs = np.asarray(g["scores"], np.float32)[:ng]
        ok = gs > self.grasp_threshold
        cands = GraspCandidates(np.asarray(g["grasps"], np.float32)[:ng][ok].reshape(-1, 5), gs[ok],
                                np.asarray(g["classes"], np.int32)[:ng][ok])
        order = np.argsort(-cands.scores, kind="stable")
        return SceneAnalysis(image, segs, crops, transforms, emb, cands.take(order), dropped, times)

    def _embed_padded(self, fn: Callable, crops: np.ndarray) -> np.ndarray:
        """``fn`` over ``crops`` in zero-padded batches of ``max_segments`` (one shape)."""
        m, out = self.max_segments, []
        for i in range(0, len(crops), m):
            part = crops[i:i + m]
            pad = np.zeros((m - len(part),) + part.shape[1:], part.dtype)
            out.append(np.asarray(fn(np.concatenate([part, pad])))[:len(part)])
        if not out:
            return np.zeros((0, 0), np.float32)
        return np.concatenate(out).astype(np.float32)

    # ------------------------------------------------------------------ database side
    def reference(self, object_name: str) -> _Reference:
        """The object's magnified reference, embedded at every rotation (cached)."""
        if object_name not in self._references:
            obj = self.database.objects[object_name]
            image = reference_image(self.database, object_name, masked=True)
            seg, seg_mask, _ = magnified_segment(image, obj.mask, self.segment_size)
            turned = np.stack([_rotate(seg, seg_mask, a) for a in ROTATIONS])
            emb = self._embed_padded(self.embed_reference, turned)
            if not np.isfinite(emb).all():
                raise FloatingPointError(f"the matcher returned non-finite embeddings for the reference of "
                                         f"{object_name!r}")
            crop, mask, t = magnified_segment(image, obj.mask, self.transfer_size)
            self._references[object_name] = _Reference(emb, crop, mask, t)
        return self._references[object_name]

    # ------------------------------------------------------------------ reasoning
    def match(self, scene: SceneAnalysis, object_name: str,
              rotations: bool | None = None) -> tuple[np.ndarray, int, str]:
        """``(distances [N], chosen index or -1, status)`` of the object among the segments.

        ``rotations`` (default ``self.match_rotations``): each segment's distance is to the
        nearest of the reference's turns, not to the reference as stored."""
        if not len(scene.segments):
            return np.zeros(0, np.float32), -1, "no_segment"
        ref = self.reference(object_name)
        turns = ref.embeddings if (self.match_rotations if rotations is None else rotations) else ref.embeddings[:1]
        d = _l2(scene.embeddings[:, None], turns[None]).min(axis=1).astype(np.float32)    # [N, turns] -> [N]
        i = int(np.argmin(d))
        if self.max_match_distance is not None and d[i] > self.max_match_distance:
            return d, -1, "no_match"
        return d, i, "ok"

    def choose_rotation(self, scene: SceneAnalysis, segment: int, object_name: str) -> tuple[int, np.ndarray]:
        """``(angle, distances [8])``: the turned reference nearest the segment (ties: first)."""
        d = _l2(self.reference(object_name).embeddings, scene.embeddings[segment][None]).astype(np.float32)
        return ROTATIONS[int(np.argmin(d))], d

    def region(self, scene: SceneAnalysis, segment: int, object_name: str, ref_region: np.ndarray,
               angle: int) -> np.ndarray:
        """The reference region ``[h, w] bool`` (on the object's reference image) turned
        by ``angle`` and transferred onto segment ``segment``: ``[H, W] bool`` in the
        scene, inside the segment's mask. The whole object maps to the segment's mask."""
        obj = self.database.objects[object_name]
        seg_mask = scene.segments.masks[segment]
        ref_region = np.asarray(ref_region, bool) & obj.mask
        if np.array_equal(ref_region, obj.mask):
            return seg_mask.copy()
        ref = self.reference(object_name)
        part = ref.transform.to_segment(ref_region) & ref.mask
        if not part.any():     # e.g. "NOT a" where a covers the whole reference: nothing to transfer
            return np.zeros_like(seg_mask)
        crop, crop_mask, t = magnified_segment(scene.image, seg_mask, self.transfer_size)
        key = (object_name, hashlib.sha1(np.packbits(ref_region).tobytes()).hexdigest())
        prob = self.transfer(key, ref.crop, ref.mask, part, int(angle), crop, crop_mask)
        prob = np.asarray(prob, np.float32)
        if prob.shape != crop_mask.shape:
            raise ValueError(f"transfer returned {prob.shape} for a {crop_mask.shape} crop")
        return t.to_source(prob) & seg_mask

    def select_grasp(self, candidates: GraspCandidates, region: np.ndarray) -> np.ndarray:
        """``[G] bool``: candidates whose centre pixel lies in ``region [H, W]``."""
        return grasp_centres_in(np.asarray(region, bool), np.asarray(candidates.grasps, np.float64).reshape(-1, 5))

    def reason(self, scene: SceneAnalysis, object_name: str, task_name: str) -> OSTOGResult:
        """The object/task half of :meth:`predict` on an analysed scene."""
        self.check_question(object_name, task_name)
        db = self.database
        times = dict(scene.timings_ms)
        t0 = time.perf_counter()
        ref_region = reference_mask(db, object_name, task_name)
        self.reference(object_name)
        times["reference"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        dist, chosen, status = self.match(scene, object_name)
        angle, rot_d = (self.choose_rotation(scene, chosen, object_name) if chosen >= 0 else (None, None))
        times["match"] = (time.perf_counter() - t0) * 1e3
        res = OSTOGResult(status=status, object_name=object_name, task_name=task_name,
                          constraint=str(db.tasks[task_name].constraint), grasp=None, grasp_score=None,
                          segments=scene.segments, match_distances=dist, chosen_segment=chosen, rotation=angle,
                          rotation_distances=rot_d, reference_region=ref_region, task_region=None,
                          candidates=scene.candidates, in_region=np.zeros(len(scene.candidates), bool),
                          timings_ms=times, dropped=dict(scene.dropped))
        if status == "no_segment":
            res.message = "the segmenter found no object above the threshold"
        elif status == "no_match":
            res.message = (f"nearest segment is {dist.min():.3f} from the reference, over "
                           f"max_match_distance {self.max_match_distance}")
        else:
            region, times["transfer"] = _timed(self.region, scene, chosen, object_name, ref_region, angle)
            t0 = time.perf_counter()
            res.task_region = region
            res.in_region = self.select_grasp(scene.candidates, region)
            if res.in_region.any():
                k = int(np.flatnonzero(res.in_region)[np.argmax(scene.candidates.scores[res.in_region])])
                res.grasp = scene.candidates.grasps[k].copy()
                res.grasp_score = float(scene.candidates.scores[k])
            else:
                res.status = "no_grasp_in_region"
                res.message = (f"none of {len(scene.candidates)} grasp candidates has its centre in the "
                               f"{int(region.sum())}-pixel task region")
                if not ref_region.any() or not region.any():
                    res.message = (f"the task region is empty (reference region {res.constraint or 'whole'!r} of "
                                   f"{object_name!r}: {int(ref_region.sum())} px)")
            times["select"] = (time.perf_counter() - t0) * 1e3
        times["total"] = sum(v for k, v in times.items() if k != "total")
        return res

    def predict(self, image: np.ndarray, object_name: str, task_name: str) -> OSTOGResult:
        """One scene ``[H, W, 3] uint8``, an object name and a task name of the database ->
        :class:`OSTOGResult`. Unknown names raise before any compute."""
        self.check_question(object_name, task_name)
        return self.reason(self.analyse(image), object_name, task_name)

    def predict_many(self, image: np.ndarray, questions: Sequence[tuple[str, str]]) -> list[OSTOGResult]:
        """Several (object, task) questions about one scene; the networks run once."""
        for o, t in questions:
            self.check_question(o, t)
        scene = self.analyse(image)
        return [self.reason(scene, o, t) for o, t in questions]


def check_question(db: Database, object_name: str, task_name: str) -> None:
    """ValueError naming the known objects / tasks for an unknown name, or the object's
    affordances when the task needs one it lacks (:func:`jaxtog.database.task_applies`)."""
    src = f"{db.path}: " if db.path else ""
    if object_name not in db.objects:
        raise ValueError(f"{src}unknown object {object_name!r}; known objects: {', '.join(db.objects) or '(none)'}")
    if task_name not in db.tasks:
        raise ValueError(f"{src}unknown task {task_name!r}; known tasks: {', '.join(db.tasks) or '(none)'}")
    if not task_applies(db, object_name, task_name):
        c = db.tasks[task_name].constraint
        have = ", ".join(db.objects[object_name].affordances) or "none"
        raise ValueError(f"{src}task {task_name!r} needs affordance {c.affordance!r}, which object "
                         f"{object_name!r} lacks (it has: {have})")


@functools.lru_cache(maxsize=1)
def _magnify_pool() -> concurrent.futures.ThreadPoolExecutor:
    """Threads for the segments' crops: OpenCV releases the GIL, so the <= max_segments
    crops of a scene are cut side by side (one pool per process, made when first needed)."""
    return concurrent.futures.ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1),
                                                 thread_name_prefix="ostog-magnify")


def _timed(fn: Callable, *args) -> tuple[Any, float]:
    """``(fn(*args) ready on the device, milliseconds)``."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, (time.perf_counter() - t0) * 1e3


__all__ = ["OSTOG", "OSTOGResult", "check_question", "SceneAnalysis", "Segments", "GraspCandidates", "PartTransfer",
           "ROTATIONS", "STATUSES", "SEGMENT_THRESHOLD", "GRASP_THRESHOLD"]
