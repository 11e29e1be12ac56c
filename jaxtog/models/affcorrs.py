"""One-shot affordance (part) transfer: the AffCorrs algorithm in JAX.

Hadjivelichkov et al., "One-Shot Transfer of Affordance Regions? AffCorrs!" (CoRL 2022);
reference code ``RPL-CS-UCL/UCL-AffCorrs`` (``models/aff_corrs.py``). Given a reference
crop with an object mask and a part mask, and a target crop with a foreground mask (a
given object mask, which as in AffCorrs only seeds the foreground/background split and
does not clip the prediction, or the extractor's thresholded saliency), predict the
part's region on the target:

1. dense descriptors of both crops from a pluggable extractor
   (:mod:`jaxtog.models.extractors`), both resized to one fixed side ``S`` so that every
   image gives the same ``g x g`` grid (``P = g^2`` cells) and everything batches;
2. cosine k-means of the reference part's descriptors (``k_part``; and of the rest of the
   reference object, ``k_rest``, for the optional contrast score), and of the target's
   foreground (``k_target``) and background (``k_target_bg``) descriptors; each target
   cell is labelled with its foreground cluster or "background" (:func:`target_clusters`);
3. cycle-consistent cluster scores (:func:`cycle_scores`):
   ``P_ts = softmax_refcells(cos(target centroid, ref cell) / temp_ts)``,
   ``P_tq[k] = sum over part cells of P_ts[k]``,
   ``P_qt = softmax_targetclusters(cos(part centroid, target centroid) / temp_qt)``,
   ``S[k] = (sum_q P_qt[q, k]) * P_tq[k]``, painted on each target cell's cluster;
4. an edge-aware refinement: the dense CRF of :mod:`jaxtog.models.crf` on unary energies
   ``[S, unary_bg]`` (label 1 = part, as AffCorrs' ``label > 0``);
5. optionally, a reference rotation search (0, 45, ..., 315 degrees): the rotated
   reference whose pooled embedding is nearest the target's is used (:func:`select_pose`;
   with ``flip`` poses too: the extractor's mirror hypothesis).

The batched entry point is :func:`transfer_onto_target`: ``R`` references (padded to a
fixed chunk, with validity) onto one target, all jitted; :class:`AffCorrs` wraps the
steps for single pairs.
"""
from __future__ import annotations

import dataclasses
from functools import partial
from typing import Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxtog.models.crf import CRFParams, dense_crf
from jaxtog.models.extractors import log_bin
from jaxtog.models.kmeans import INITS as KMEANS_INITS, cosine_kmeans, l2_normalize

ANGLES: tuple[int, ...] = (0, 45, 90, 135, 180, 225, 270, 315)


@dataclasses.dataclass(frozen=True)
class AffCorrsConfig:
    """AffCorrs settings; the defaults are the paper's code (``UCL-AffCorrs``), with its
    CRF kernels (given in pixels of a 256 crop) scaled to the ``S = 128`` working side.

    ``unary_bg`` is the constant "not part" energy (AffCorrs: 0.5 k_part / k_target =
    0.0625). With ``contrast`` the rest of the reference object is scored like the part
    and its score, plus ``unary_bg``, is the not-part energy instead (not in AffCorrs).
    ``strict_mask``: foreground cells take only foreground clusters and background cells
    are background (not in AffCorrs, where every cell takes the argmax over [foreground
    similarities, best background similarity]). ``saliency_threshold``: foreground =
    saliency map > threshold when no target mask is given (AffCorrs: 0.065 on DINO's CLS
    attention); None = Otsu's threshold per image (for maps not calibrated like DINO's).
    ``saliency_min_component``: then drop foreground components smaller than this
    fraction of the largest (0 = keep all, as AffCorrs does).
    ``upsample``: cell scores -> pixels before the CRF (AffCorrs: ``torch.nn.Upsample``,
    nearest).
    """

    k_part: int = 10
    k_rest: int = 10
    k_target: int = 80
    k_target_bg: int = 80
    temp_ts: float = 0.02
    temp_qt: float = 0.2
    unary_bg: float = 0.0625
    contrast: bool = False
    kmeans_iters: int = 300           # AffCorrs: fast-pytorch-kmeans, max_iter 300, tol 1e-4
    kmeans_tol: float = 1e-4
    # "++" (k-means++, the default: better on the synthetic selection set, docs/performance.md)
    # or "random" (random data points: fast-pytorch-kmeans' default, AffCorrs'; no sequential
    # seeding steps, which cost a kernel launch each on a GPU)
    kmeans_init: str = "++"
    log_bin: bool = False             # AffCorrs' log-binned descriptors (applied to cached raw grids)
    strict_mask: bool = False
    saliency_threshold: float | None = 0.065
    saliency_min_component: float = 0.0
    upsample: str = "nearest"
    crf: CRFParams | None = CRFParams(gauss_sxy=1.5, bilateral_sxy=2.5)
    angles: tuple[int, ...] = ANGLES

    def __post_init__(self):
        if self.upsample not in ("nearest", "bilinear"):
            raise ValueError(f"upsample must be 'nearest' or 'bilinear', got {self.upsample!r}")
        if self.kmeans_init not in KMEANS_INITS:
            raise ValueError(f"kmeans_init must be one of {KMEANS_INITS}, got {self.kmeans_init!r}")


# ----------------------------------------------------------------------------- steps

def prepare(desc: jnp.ndarray, config: AffCorrsConfig) -> jnp.ndarray:
    """Raw descriptor grid ``[B, g, g, D]`` -> flat unit descriptors ``[B, g^2, D']``
    (log-binned first when ``config.log_bin``)."""
    if config.log_bin:
        desc = log_bin(desc)
    b, h, w, d = desc.shape
    return l2_normalize(desc.reshape(b, h * w, d))


def cell_masks(masks: np.ndarray | jnp.ndarray, grid: int) -> jnp.ndarray:
    """Pixel masks ``[B, S, S]`` -> cell masks ``[B, g, g] bool`` (cell >= half covered).

    An object (or part) too small to cover half of any cell keeps its best-covered cell,
    so a non-empty mask never loses all its cells.
    """
    m = jnp.asarray(masks, jnp.float32)
    b, s, _ = m.shape
    if s % grid == 0:
        cover = m.reshape(b, grid, s // grid, grid, s // grid).mean((2, 4))
    else:   # e.g. ViT grids, 1 + (S - 8) // 4 cells
        cover = jax.image.resize(m, (b, grid, grid), "linear", antialias=True)
    best = cover >= jnp.max(cover, axis=(1, 2), keepdims=True)
    return (cover >= 0.5) | (best & (cover > 0))


def point_budget(valid) -> int:
    """Smallest power of two (>= 64) holding every set's valid points: the k-means
    ``max_points`` (few distinct values, so few compilations)."""
    n = int(np.asarray(valid).sum(-1).max(initial=1))
    return max(64, 1 << (n - 1).bit_length())


def part_clusters(key: jax.Array, desc: jnp.ndarray, part: jnp.ndarray, k: int,
                  iters: int = 20, tol: float = 0.0, init: str = "++") -> tuple[jnp.ndarray, jnp.ndarray]:
    """Cosine k-means of the part's cells: ``desc [B, P, D]``, ``part [B, P] bool`` ->
    centroids ``[B, k, D]``, cluster validity ``[B, k]`` (host-side: picks the budget)."""
    cents, _, valid = cosine_kmeans(key, desc, part, k=k, iters=iters, max_points=point_budget(part), tol=tol,
                                    init=init)
    return cents, valid


def target_clusters(key: jax.Array, desc: jnp.ndarray, fg: jnp.ndarray, k_fg: int,
                    k_bg: int, iters: int = 20, strict: bool = False, tol: float = 0.0, init: str = "++"):
    """Foreground/background clusters of target crops.

    Args:
      desc: ``[B, P, D]`` target descriptors; fg: ``[B, P] bool`` foreground cells.
      strict: fg cells take their nearest foreground cluster and bg cells are background;
        otherwise (AffCorrs, with a given mask or with saliency alike) every cell takes
        the argmax over [foreground similarities, best background similarity].
      iters, tol: k-means iterations (the most, with ``tol > 0``) and stopping tolerance.
      init: k-means seeding (:func:`~jaxtog.models.kmeans.cosine_kmeans`).

    Returns:
      centroids ``[B, k_fg, D]``, cluster validity ``[B, k_fg]``, labels ``[B, P] int32``
      in ``0..k_fg`` (``k_fg`` = background).
    """
    fg_host = np.asarray(fg, bool)     # the point budgets are static: one read-back for both
    return _target_clusters(key, desc, jnp.asarray(fg_host), k_fg, k_bg, iters, strict, tol, init,
                            point_budget(fg_host), point_budget(background_sample(fg_host)))


def background_sample(fg):
    """The background cells AffCorrs fits its background clusters on: every 8th one
    (``fg [B, P] bool``, numpy or jnp)."""
    xp = np if isinstance(fg, np.ndarray) else jnp
    return (~fg) & (xp.arange(fg.shape[1]) % 8 == 0)


@partial(jax.jit, static_argnames=("k_fg", "k_bg", "iters", "strict", "tol", "init", "fg_points", "bg_points"))
def _target_clusters(key, desc, fg, k_fg: int, k_bg: int, iters: int, strict: bool, tol: float, init: str,
                     fg_points: int, bg_points: int):
    """:func:`target_clusters` on the device in one call, its k-means budgets given."""
    kf, kb = jax.random.split(key)
    cents, labels_fg, valid = cosine_kmeans(kf, desc, fg, k=k_fg, iters=iters, max_points=fg_points,
                                            tol=tol, init=init)
    if strict:
        labels = jnp.where(fg, labels_fg, k_fg)
        return cents, valid, labels
    sub = background_sample(fg)
    bg_cents, _, bg_valid = cosine_kmeans(kb, desc, sub, k=k_bg, iters=iters, max_points=bg_points,
                                          tol=tol, init=init)
    sim_fg = jnp.where(valid[:, None, :], jnp.einsum("bpd,bkd->bpk", desc, cents), -jnp.inf)
    sim_bg = jnp.where(bg_valid[:, None, :], jnp.einsum("bpd,bkd->bpk", desc, bg_cents), -jnp.inf)
    both = jnp.concatenate([sim_fg, jnp.max(sim_bg, -1, keepdims=True)], -1)
    return cents, valid, jnp.argmax(both, -1).astype(jnp.int32)


def _masked_softmax(x: jnp.ndarray, valid: jnp.ndarray, axis: int) -> jnp.ndarray:
    x = jnp.where(valid, x, -jnp.inf)
    x = x - jax.lax.stop_gradient(jnp.max(x, axis=axis, keepdims=True))
    e = jnp.where(valid, jnp.exp(x), 0.0)
    return e / jnp.maximum(e.sum(axis, keepdims=True), 1e-30)


def cycle_scores(ref_desc: jnp.ndarray, ref_valid: jnp.ndarray, part: jnp.ndarray,
                 part_cents: jnp.ndarray, part_valid: jnp.ndarray,
                 tgt_cents: jnp.ndarray, tgt_valid: jnp.ndarray,
                 temp_ts: float = 0.02, temp_qt: float = 0.2) -> jnp.ndarray:
    """AffCorrs' cycle-consistent score of each target cluster for the part.

    Args:
      ref_desc: ``[R, P, D]`` unit reference descriptors; ref_valid ``[R, P]`` the cells the
        target->reference softmax runs over (AffCorrs: the whole reference image).
      part: ``[R, P] bool`` the part's cells.
      part_cents, part_valid: ``[R, Kq, D]``, ``[R, Kq]`` the part's clusters.
      tgt_cents, tgt_valid: ``[R or 1, Kt, D]``, ``[R or 1, Kt]`` target clusters.

    Returns:
      ``[R, Kt]`` scores ``S = (sum_q P_qt[q, k]) * P_tq[k]`` (0 on invalid clusters).
    """
    a_ts = jnp.einsum("rkd,rpd->rkp", jnp.broadcast_to(tgt_cents, (ref_desc.shape[0],) + tgt_cents.shape[1:]),
                      ref_desc)
    p_ts = _masked_softmax(a_ts / temp_ts, ref_valid[:, None, :], axis=2)
    p_tq = jnp.sum(p_ts * part[:, None, :], axis=2)                       # [R, Kt]
    a_qt = jnp.einsum("rqd,rkd->rqk", part_cents,
                      jnp.broadcast_to(tgt_cents, (part_cents.shape[0],) + tgt_cents.shape[1:]))
    p_qt = _masked_softmax(a_qt / temp_qt, tgt_valid[:, None, :], axis=2)
    p_qt = p_qt * part_valid[:, :, None]
    return jnp.sum(p_qt, axis=1) * p_tq * tgt_valid


def paint(scores: jnp.ndarray, labels: jnp.ndarray) -> jnp.ndarray:
    """Cluster scores onto cells: ``[R, K]``, ``[R or 1, P]`` (K = background) -> ``[R, P]``."""
    padded = jnp.concatenate([scores, jnp.zeros_like(scores[:, :1])], axis=1)
    labels = jnp.broadcast_to(labels, (scores.shape[0], labels.shape[-1]))
    return jnp.take_along_axis(padded, labels, axis=1)


def upsample(cells: jnp.ndarray, size: int, method: str = "bilinear") -> jnp.ndarray:
    """``[R, g, g] -> [R, S, S]``, ``"bilinear"`` (cell values sit at cell centres) or
    ``"nearest"`` (AffCorrs' ``torch.nn.Upsample`` default)."""
    return jax.image.resize(cells, (cells.shape[0], size, size), method)


def refine(part_energy: jnp.ndarray, rest_energy: jnp.ndarray, image: jnp.ndarray,
           crf: CRFParams | None) -> jnp.ndarray:
    """Binary CRF of energies ``[R, S, S]`` (label 0 "not part" costs the part score,
    label 1 "part" the rest score -- AffCorrs' ``[S, 0.0625]`` with ``label > 0``) on
    ``image [1 or R, S, S, 3]``. Returns P(part) ``[R, S, S]``."""
    unary = jnp.stack([part_energy, rest_energy], axis=-1)
    if crf is None:
        return jax.nn.softmax(-unary, axis=-1)[..., 1]
    return dense_crf(unary, image, crf)[..., 1]


@partial(jax.jit, static_argnames=("config",))
def transfer_onto_target(ref: dict, tgt: dict, config: AffCorrsConfig) -> jnp.ndarray:
    """Transfer ``R`` reference parts onto one target crop.

    Args:
      ref: ``desc [R, P, D]`` raw descriptors (square grid, :func:`prepare` is applied
        here), ``valid [R, P]`` (cells of the ref softmax), ``part [R, P]``,
        ``part_cents [R, Kq, D]``, ``part_cvalid [R, Kq]``; with ``config.contrast`` also
        ``rest [R, P]``, ``rest_cents``, ``rest_cvalid``.
      tgt: ``cents [Kt, D]``, ``cvalid [Kt]``, ``labels [P]`` (Kt = background),
        ``image [S, S, 3]`` (other keys are ignored).

    Returns:
      ``[R, S, S] float32`` P(part) at the working size, not clipped to any mask
      (AffCorrs does not clip; a caller that wants it multiplies by its mask).
    """
    r = ref["desc"].shape[0]
    g = int(round(ref["desc"].shape[1] ** 0.5))
    size = tgt["image"].shape[0]
    desc = prepare(ref["desc"].reshape(r, g, g, -1), config)
    cents, cvalid = tgt["cents"][None], tgt["cvalid"][None]
    s_part = cycle_scores(desc, ref["valid"], ref["part"], ref["part_cents"],
                          ref["part_cvalid"], cents, cvalid, config.temp_ts, config.temp_qt)
    part_map = upsample(paint(s_part, tgt["labels"][None]).reshape(r, g, g), size, config.upsample)
    if config.contrast:
        s_rest = cycle_scores(desc, ref["valid"], ref["rest"], ref["rest_cents"],
                              ref["rest_cvalid"], cents, cvalid, config.temp_ts, config.temp_qt)
        rest_map = upsample(paint(s_rest, tgt["labels"][None]).reshape(r, g, g), size, config.upsample) \
            + config.unary_bg
    else:
        rest_map = jnp.full_like(part_map, config.unary_bg)
    return refine(part_map, rest_map, tgt["image"][None], config.crf)


# ----------------------------------------------------------------------------- rotation search

def rotate(image: np.ndarray, masks: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate a square crop and its masks about the centre by ``angle`` degrees
    (counter-clockwise on screen). ``[S, S, 3]``, ``[M, S, S] bool`` -> same shapes;
    the image's uncovered corners repeat its border, masks' are empty."""
    if angle % 360 == 0:
        return image, masks
    s = image.shape[0]
    rot = cv2.getRotationMatrix2D((s / 2 - 0.5, s / 2 - 0.5), float(angle), 1.0)
    img = cv2.warpAffine(image, rot, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ms = np.stack([cv2.warpAffine(m.astype(np.uint8), rot, (s, s), flags=cv2.INTER_NEAREST,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0 for m in masks])
    return img, ms


def pose_hypotheses(rotation_search: bool, flip_search: bool = False,
                    angles: Sequence[int] = ANGLES) -> list[tuple[int, bool]]:
    """Reference poses to try: ``(angle in degrees, flip)``; ``(0, False)`` always first."""
    rots = list(angles) if rotation_search else [0]
    if 0 in rots:
        rots.remove(0)
    rots = [0] + rots
    flips = [False, True] if flip_search else [False]
    return [(a, f) for f in flips for a in rots]


def pose_views(image: np.ndarray, masks: np.ndarray, poses: Sequence[tuple[int, bool]]):
    """The rotated crops of each pose: ``[S, S, 3]``, ``[M, S, S]`` -> lists per pose.

    The flip is not applied here: it is the extractor's (``describe(..., flip=)``)."""
    return [rotate(image, masks, a) for a, _ in poses]


def select_pose(ref_embeddings: jnp.ndarray, tgt_embedding: jnp.ndarray) -> jnp.ndarray:
    """Index of the pose whose embedding is nearest (cosine) the target's.

    ``[..., H, E]``, ``[..., E]`` -> ``[...] int32``; ties keep the earliest (0 degrees first).
    """
    sims = jnp.einsum("...ae,...e->...a", ref_embeddings, tgt_embedding)
    return jnp.argmax(sims, axis=-1).astype(jnp.int32)


# ----------------------------------------------------------------------------- single-pair API

def resize_crop(image: np.ndarray, masks: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Crop ``[H, W, 3]`` + masks ``[M, H, W]`` -> ``[S, S, 3]`` + ``[M, S, S] bool``.

    Non-square crops are padded (edge-replicated) to a square first, centred.
    """
    h, w = image.shape[:2]
    side = max(h, w)
    py, px = (side - h) // 2, (side - w) // 2
    if (h, w) != (side, side):
        image = cv2.copyMakeBorder(image, py, side - h - py, px, side - w - px, cv2.BORDER_REPLICATE)
        masks = np.pad(masks, ((0, 0), (py, side - h - py), (px, side - w - px)))
    img = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA if side > size else cv2.INTER_LINEAR)
    ms = np.stack([cv2.resize(m.astype(np.float32), (size, size), interpolation=cv2.INTER_LINEAR) >= 0.5
                   for m in masks]) if len(masks) else np.zeros((0, size, size), bool)
    return img, ms


def paste_back(prob: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Working-size P(part) ``[S, S]`` -> ``[H, W]`` float at the crop's own size
    (undoing :func:`resize_crop`'s square padding)."""
    h, w = shape
    side = max(h, w)
    big = cv2.resize(np.asarray(prob, np.float32), (side, side), interpolation=cv2.INTER_LINEAR)
    py, px = (side - h) // 2, (side - w) // 2
    return big[py:py + h, px:px + w]


def part_mask(prob: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Working-size P(part) ``[S, S]`` -> ``[H, W] bool`` part mask at the crop's size:
    ``P > 0.5``. A tie is "not part", as AffCorrs' ``argmax`` over [not part, part] picks
    the first label (e.g. a background cell whose part and not-part energies are equal)."""
    return paste_back(prob, shape) > 0.5


class AffCorrs:
    """Single-pair convenience wrapper around the batched steps.

    ``AffCorrs(make_extractor("classical")).transfer(ref_img, ref_obj, ref_part, tgt_img,
    tgt_obj)`` -> ``[H_t, W_t] bool``. ``tgt_obj`` (optional) seeds the target's
    foreground/background split as in AffCorrs; without it the extractor's saliency does.
    """

    def __init__(self, extractor, config: AffCorrsConfig = AffCorrsConfig(), seed: int = 0):
        self.extractor = extractor
        self.config = config
        self.key = jax.random.PRNGKey(seed)

    def encode_reference(self, image: np.ndarray, obj: np.ndarray, part: np.ndarray,
                         poses: Sequence[tuple[int, bool]] = ((0, False),)) -> dict:
        """Reference crop -> per-pose descriptors, clusters and embeddings ``[H, ...]``."""
        s = self.extractor.size
        img, ms = resize_crop(image, np.stack([obj, part]).astype(bool), s)
        encs = []
        for (a, flip), (ri, rm) in zip(poses, pose_views(img, ms, poses)):
            encs.append(encode_references(self.extractor, ri[None], rm[:1], (rm[1] & rm[0])[None],
                                          self.config, self.key, flip=flip))
        return jax.tree.map(lambda *x: jnp.concatenate(x), *encs)

    def encode_target(self, image: np.ndarray, obj: np.ndarray | None) -> dict:
        """Target crop (+ optional object mask) -> batched target dict of one target."""
        s = self.extractor.size
        if obj is None:
            img, _ = resize_crop(image, np.zeros((0,) + image.shape[:2], bool), s)
            fg = saliency_foreground(self.extractor, img[None], self.config.saliency_threshold,
                                     self.config.saliency_min_component)
        else:
            img, fg = resize_crop(image, obj[None].astype(bool), s)
        return encode_targets(self.extractor, img[None], fg, self.config, self.key)

    def transfer(self, ref_image, ref_obj, ref_part, tgt_image, tgt_obj=None,
                 rotation_search: bool = False, flip_search: bool = False,
                 clip: bool = False) -> np.ndarray:
        """One reference part onto one target: ``[H_t, W_t] bool`` (``clip``: and'ed with
        ``tgt_obj``, which AffCorrs does not do)."""
        poses = pose_hypotheses(rotation_search, flip_search, self.config.angles)
        ref = self.encode_reference(ref_image, ref_obj, ref_part, poses)
        tgt = self.encode_target(tgt_image, tgt_obj)
        a = int(select_pose(ref["embed"], tgt["embed"][0]))
        one = {k: v[a:a + 1] for k, v in ref.items() if k != "embed"}
        prob = transfer_onto_target(one, target_slice(tgt, 0), self.config)
        out = part_mask(np.asarray(prob[0]), tgt_image.shape[:2])
        return out & tgt_obj.astype(bool) if clip and tgt_obj is not None else out


def otsu_threshold(values: np.ndarray) -> float:
    """Otsu's threshold of values in [0, 1] (256 levels): the cut that maximises the
    between-class variance. ``[...] -> float``."""
    q = np.clip(np.round(np.asarray(values, np.float64).ravel() * 255), 0, 255).astype(np.uint8)
    t, _ = cv2.threshold(q[None], 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return float(t) / 255.0


def drop_small_components(mask: np.ndarray, min_fraction: float) -> np.ndarray:
    """``[H, W] bool`` without the 8-connected components smaller than ``min_fraction``
    of the largest one (0: unchanged)."""
    if min_fraction <= 0 or not mask.any():
        return mask
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = np.concatenate([[False], area >= min_fraction * area.max()])
    return keep[lab]


def saliency_foreground(extractor, images: np.ndarray, threshold: float | None,
                        min_component: float = 0.0) -> np.ndarray:
    """Foreground from the extractor's saliency alone (no mask): ``[B, S, S, 3]`` ->
    ``[B, S, S] bool``.

    The map (any square grid: DINO's patch cells, the classical extractor's pixels) is
    resized nearest to ``S`` (AffCorrs resizes nearest to its patch grid) and thresholded:
    ``map > threshold``, or ``> `` Otsu's threshold of each map when ``threshold`` is None;
    then components under ``min_component`` x the largest are dropped
    (:func:`drop_small_components`). An extractor with no saliency map gives every pixel.
    """
    images = np.asarray(images)
    s = images.shape[1]
    sal = extractor.saliency(images)
    if sal is None:
        return np.ones(images.shape[:3], bool)
    out = []
    for m in np.asarray(sal, np.float32):
        m = cv2.resize(m, (s, s), interpolation=cv2.INTER_NEAREST)
        fg = m > (otsu_threshold(m) if threshold is None else threshold)
        out.append(drop_small_components(fg, min_component))
    return np.stack(out)


def encode_references(extractor, images: np.ndarray, objs: np.ndarray, parts: np.ndarray,
                      config: AffCorrsConfig, key: jax.Array, flip: bool = False) -> dict:
    """Working-size reference crops -> the ``ref`` dict of :func:`transfer_onto_target`.

    ``images [B, S, S, 3]``, ``objs``/``parts [B, S, S] bool``; adds ``embed [B, E]``.
    """
    desc, embed = extractor.describe(images, objs, flip=flip)
    b, g, _, d = desc.shape
    objc = cell_masks(objs, g).reshape(b, -1)
    partc = cell_masks(parts, g).reshape(b, -1) & objc
    flat = prepare(desc, config)
    kp, kr = jax.random.split(key)
    pc, pv = part_clusters(kp, flat, partc, config.k_part, config.kmeans_iters, config.kmeans_tol, config.kmeans_init)
    out = {"desc": desc.reshape(b, g * g, d), "valid": jnp.ones((b, g * g), bool), "part": partc,
           "part_cents": pc, "part_cvalid": pv, "embed": embed}
    if config.contrast:
        rest = objc & ~partc
        rc, rv = part_clusters(kr, flat, rest, config.k_rest, config.kmeans_iters, config.kmeans_tol,
                               config.kmeans_init)
        out.update(rest=rest, rest_cents=rc, rest_cvalid=rv)
    return out


def encode_targets(extractor, images: np.ndarray, fg: np.ndarray, config: AffCorrsConfig,
                   key: jax.Array) -> dict:
    """Working-size target crops -> batched target dict (slice with :func:`target_slice`).

    Args:
      images: ``[B, S, S, 3]``.
      fg: ``[B, S, S] bool`` the foreground the protocol gives: a given object mask, the
        saliency foreground (:func:`saliency_foreground`) or a segmenter's mask. It splits
        the cells into foreground (``k_target`` clusters) and background (``k_target_bg``
        clusters of every 8th cell), and it is the mask the extractor's ``describe`` sees
        (the classical descriptors are object-relative), so no other mask reaches them.

    Returns:
      ``cents [B, Kt, D]``, ``cvalid [B, Kt]``, ``labels [B, P]``, ``image``, ``fg``
      ``[B, S, S]`` and ``embed [B, E]``.
    """
    fg = np.asarray(fg, bool)
    desc, embed = extractor.describe(images, fg)
    cents, cvalid, labels = target_cells(key, desc, fg, config)
    return {"cents": cents, "cvalid": cvalid, "labels": labels, "image": jnp.asarray(images),
            "fg": jnp.asarray(fg), "embed": embed}


def target_cells(key: jax.Array, desc: jnp.ndarray, fg: np.ndarray, config: AffCorrsConfig):
    """The target's clusters from its raw descriptor grid ``desc [B, g, g, D]`` and pixel
    foreground ``fg [B, S, S]``: :func:`target_clusters` on the unit descriptors and the
    foreground cells (``encode_targets`` after the extractor)."""
    b, g = desc.shape[:2]
    return target_clusters(key, prepare(desc, config), cell_masks(fg, g).reshape(b, -1), config.k_target,
                           config.k_target_bg, config.kmeans_iters, strict=config.strict_mask,
                           tol=config.kmeans_tol, init=config.kmeans_init)


def target_slice(tgt: dict, i: int) -> dict:
    """One target of a batched target dict (the form :func:`transfer_onto_target` takes)."""
    return {k: v[i] for k, v in tgt.items() if k != "embed"}
