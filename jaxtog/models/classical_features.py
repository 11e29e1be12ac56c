"""The ``classical`` extractor: dense descriptors with no learned weights.

Local Lab colour histograms, gradient-orientation histograms (HOG-like, optionally
measured against the object's principal axis) and object-relative position/shape
channels; see :class:`ClassicalExtractor`. Its saliency map (for targets given no mask)
is :func:`border_contrast_saliency`. Registered with
:mod:`jaxtog.models.extractors` (which imports this module) as ``"classical"``.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxtog.models.extractor_base import register, resize_masks
from jaxtog.models.kmeans import l2_normalize


def rgb_to_lab(rgb: jnp.ndarray) -> jnp.ndarray:
    """sRGB (0-255) -> CIE Lab (D65): ``[..., 3] -> [..., 3]`` (L 0-100, a/b about +-100)."""
    c = rgb.astype(jnp.float32) / 255.0
    lin = jnp.where(c <= 0.04045, c / 12.92, jnp.power((c + 0.055) / 1.055, 2.4))
    m = jnp.array([[0.412453, 0.357580, 0.180423],
                   [0.212671, 0.715160, 0.072169],
                   [0.019334, 0.119193, 0.950227]], jnp.float32)
    xyz = lin @ m.T / jnp.array([0.950456, 1.0, 1.088754], jnp.float32)
    f = jnp.where(xyz > 0.008856, jnp.cbrt(xyz), 7.787 * xyz + 16.0 / 116.0)
    l = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    bb = 200.0 * (f[..., 1] - f[..., 2])
    return jnp.stack([l, a, bb], axis=-1)


def _triangle_bins(x: jnp.ndarray, lo: float, hi: float, n: int) -> jnp.ndarray:
    """Linear soft assignment of scalars to ``n`` evenly spaced centres: ``[...] -> [..., n]``."""
    centres = jnp.linspace(lo, hi, n)
    width = (hi - lo) / (n - 1)
    return jnp.clip(1.0 - jnp.abs(x[..., None] - centres) / width, 0.0, 1.0)


def _rbf_1d(x: jnp.ndarray, lo: float, hi: float, n: int) -> jnp.ndarray:
    """Gaussian code of scalars on ``n`` centres over lo..hi (width = spacing): ``[...] -> [..., n]``."""
    centres = jnp.linspace(lo, hi, n)
    return jnp.exp(-0.5 * jnp.square((x[..., None] - centres) / ((hi - lo) / (n - 1))))


def _blur(x: jnp.ndarray, sigma: float) -> jnp.ndarray:
    """Normalised separable Gaussian blur of ``[B, H, W, C]`` (edge cells renormalised)."""
    from jaxtog.models.crf import gaussian_filter
    ones = jnp.ones(x.shape[:3] + (1,), x.dtype)
    return gaussian_filter(x, sigma) / gaussian_filter(ones, sigma)


def _sample(x: jnp.ndarray, stride: int) -> jnp.ndarray:
    """Values at the cell centres of a stride-``stride`` grid: ``[B, S, S, C] -> [B, g, g, C]``."""
    o = stride // 2
    return x[:, o::stride, o::stride]


def object_frame(masks: jnp.ndarray, mode: str = "auto", elongation: float = 1.6) -> dict[str, jnp.ndarray]:
    """An object-attached frame for each mask, so positions transfer across instances.

    * ``"pca"``: principal axes (e1 = major). Axis signs follow the skew of the mask
      along each axis (the third moment is made positive), so one kind of object gets
      one frame whatever its pose; e.g. a hammer's +u points along its handle (the long
      thin tail), away from the head.
    * ``"box"``: image axes (e1 = down, e2 = right, mirrored so the mask's x-skew is
      positive, e.g. a mug's handle always on the same side), centred on the box. UMD_i's
      round objects (bowls, cups, mugs, pots) stand upright in the image, where the PCA
      axes of a near-round shape are arbitrary.
    * ``"auto"``: ``"pca"`` where the axis ratio exceeds ``elongation``, else ``"box"``.

    Args:
      masks: ``[B, H, W] bool``.

    Returns:
      dict of ``centre [B, 2]`` (x, y), ``e1``, ``e2`` ``[B, 2]`` unit axes and ``scale
      [B, 2]``, the half-extent along each axis (pca: sqrt(3) x the standard deviation,
      the half-length of a uniform bar), so object-relative coordinates run about -1..1
      over the object; ``elongated [B] bool`` (the pca frame was used) and ``skew [B]``,
      the standardised third moment along the axis whose sign was fixed by it (pca: e1,
      box: e2), >= 0: how sure that sign is.
    """
    if mode not in ("pca", "box", "auto"):
        raise ValueError(f"frame mode must be 'pca', 'box' or 'auto', got {mode!r}")
    b, h, w = masks.shape
    m = masks.astype(jnp.float32)
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32) + 0.5,
                          jnp.arange(w, dtype=jnp.float32) + 0.5, indexing="ij")
    area = jnp.maximum(m.sum((1, 2)), 1.0)
    empty = m.sum((1, 2)) == 0
    cx = (m * xs).sum((1, 2)) / area
    cy = (m * ys).sum((1, 2)) / area
    dx = xs - cx[:, None, None]
    dy = ys - cy[:, None, None]
    mxx = (m * dx * dx).sum((1, 2)) / area
    myy = (m * dy * dy).sum((1, 2)) / area
    mxy = (m * dx * dy).sum((1, 2)) / area
    phi = 0.5 * jnp.arctan2(2 * mxy, mxx - myy)
    e1 = jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
    e2 = jnp.stack([-jnp.sin(phi), jnp.cos(phi)], -1)
    u = dx * e1[:, 0, None, None] + dy * e1[:, 1, None, None]
    v = dx * e2[:, 0, None, None] + dy * e2[:, 1, None, None]
    s1 = jnp.where((m * u ** 3).sum((1, 2)) < 0, -1.0, 1.0)
    s2 = jnp.where((m * v ** 3).sum((1, 2)) < 0, -1.0, 1.0)
    su = jnp.sqrt(3.0 * jnp.maximum((m * u * u).sum((1, 2)) / area, 1.0))
    sv = jnp.sqrt(3.0 * jnp.maximum((m * v * v).sum((1, 2)) / area, 1.0))
    pca = {"centre": jnp.stack([cx, cy], -1), "e1": e1 * s1[:, None], "e2": e2 * s2[:, None],
           "scale": jnp.stack([su, sv], -1),
           "skew": jnp.abs((m * u ** 3).sum((1, 2)) / area) / jnp.maximum((m * u * u).sum((1, 2)) / area, 1.0) ** 1.5}

    big = 1e9
    rows, cols = masks.any(2), masks.any(1)
    yy = jnp.arange(h, dtype=jnp.float32)
    xx = jnp.arange(w, dtype=jnp.float32)
    y0 = jnp.min(jnp.where(rows, yy, big), 1); y1 = jnp.max(jnp.where(rows, yy + 1, -big), 1)
    x0 = jnp.min(jnp.where(cols, xx, big), 1); x1 = jnp.max(jnp.where(cols, xx + 1, -big), 1)
    bcx, bcy = (x0 + x1) / 2, (y0 + y1) / 2
    mirror = jnp.where((m * (xs - bcx[:, None, None]) ** 3).sum((1, 2)) < 0, -1.0, 1.0)
    zero, one = jnp.zeros_like(bcx), jnp.ones_like(bcx)
    bdx = xs - bcx[:, None, None]
    box = {"centre": jnp.stack([bcx, bcy], -1), "e1": jnp.stack([zero, one], -1),
           "e2": jnp.stack([mirror, zero], -1),
           "scale": jnp.maximum(jnp.stack([(y1 - y0) / 2, (x1 - x0) / 2], -1), 1.0),
           "skew": jnp.abs((m * bdx ** 3).sum((1, 2)) / area) / jnp.maximum((m * bdx * bdx).sum((1, 2)) / area, 1.0) ** 1.5}

    elongated = su > elongation * sv
    if mode == "pca":
        elongated = jnp.ones_like(elongated)
    elif mode == "box":
        elongated = jnp.zeros_like(elongated)
    frame = jax.tree.map(lambda a, bb: jnp.where(elongated.reshape((-1,) + (1,) * (a.ndim - 1)), a, bb),
                         pca, box)
    # An empty mask gets the whole image as its box.
    frame["centre"] = jnp.where(empty[:, None], jnp.array([w / 2, h / 2], jnp.float32), frame["centre"])
    frame["scale"] = jnp.where(empty[:, None], jnp.array([h / 2, w / 2], jnp.float32), frame["scale"])
    frame["elongated"] = elongated & ~empty
    return frame


def flip_frame(frame: dict) -> dict:
    """The frame's mirror hypothesis: the skew-signed axis reversed (pca: e1, the object's
    length; box: e2, left-right -- an upright object is never turned upside down).
    ``skew`` changes sign, so embeddings can tell how plausible the flip is."""
    el = frame["elongated"][:, None]
    out = dict(frame)
    out["e1"] = jnp.where(el, -frame["e1"], frame["e1"])
    out["e2"] = jnp.where(el, frame["e2"], -frame["e2"])
    out["skew"] = -frame["skew"]
    return out


def frame_coords(frame: dict, xs: jnp.ndarray, ys: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Image points ``xs, ys [H, W]`` -> object-frame ``u, v [B, H, W]`` (about -1..1 on the object)."""
    dx = xs - frame["centre"][:, 0, None, None]
    dy = ys - frame["centre"][:, 1, None, None]
    u = (dx * frame["e1"][:, 0, None, None] + dy * frame["e1"][:, 1, None, None]) / frame["scale"][:, 0, None, None]
    v = (dx * frame["e2"][:, 0, None, None] + dy * frame["e2"][:, 1, None, None]) / frame["scale"][:, 1, None, None]
    return u, v


def _rbf_2d(u: jnp.ndarray, v: jnp.ndarray, nu: int, nv: int, sig_u: float, sig_v: float,
            extent: float = 1.2) -> jnp.ndarray:
    """Gaussian radial-basis encoding of 2-D coordinates: cosine of two codes falls like
    a Gaussian of their distance. ``[...] x2 -> [..., nu nv]``."""
    cu = jnp.linspace(-extent, extent, nu)
    cv = jnp.linspace(-extent, extent, nv)
    fu = jnp.exp(-0.5 * jnp.square((u[..., None] - cu) / sig_u))
    fv = jnp.exp(-0.5 * jnp.square((v[..., None] - cv) / sig_v))
    return (fu[..., :, None] * fv[..., None, :]).reshape(*u.shape, nu * nv)


@dataclasses.dataclass(frozen=True)
class ClassicalConfig:
    """Weights of the descriptor groups (0 drops a group) and their scales.

    A descriptor is the concatenation of L2-normalised groups scaled by their weights, so
    the cosine of two descriptors is the weight^2-averaged cosine of the groups.
    """

    size: int = 128
    stride: int = 4
    frame: str = "auto"                # object frame (:func:`object_frame`): auto, pca, box
    colour_weight: float = 0.5
    colour_sigma: float = 2.0          # pooling radius, pixels at `size`
    colour_bins: tuple[int, int, int] = (6, 5, 5)   # L, a, b RBF centres
    hog_weight: float = 0.5
    hog_sigmas: tuple[float, ...] = (2.0, 5.0)
    hog_bins: int = 9
    orient: str = "frame"              # gradient angle measured in the object frame, or "image"
    coord_weight: float = 1.0
    coord_sigma: float = 0.3           # RBF width of the position code (frame units)
    coord_centres: int = 7
    shape_weight: float = 0.5          # local thickness / width-profile channels
    embed_skew_weight: float = 0.5     # weight of the frame's signed skew in the pose embedding


class ClassicalExtractor:
    """Colour + gradient + object-relative position/shape descriptors (no weights).

    Groups (each L2-normalised, then weighted):

    * colour: the cell's mean Lab, Gaussian-pooled over object pixels only (background
      colour does not leak into border cells), coded on an RBF grid (``colour_bins``
      centres per channel) so the cosine falls like a Gaussian of the Lab distance;
    * hog: gradient-orientation histograms of L (unsigned, ``hog_bins`` bins, magnitude
      weighted, square-rooted), at each of ``hog_sigmas``; with ``orient="frame"`` the
      angle is measured in the object frame, so it does not change when the object turns;
    * coords: Gaussian RBF code of the cell's position in the object frame
      (:func:`object_frame`: principal axes for elongated objects, upright box otherwise);
      the cosine of two codes falls like a Gaussian of their frame distance;
    * shape: soft-binned local thickness (distance to the mask border over its maximum)
      and the object's width across its first axis at the cell's u (a handle is thin, a
      head wide).
    """

    name = "classical"

    def __init__(self, config: ClassicalConfig = ClassicalConfig()):
        if config.size % config.stride:
            raise ValueError(f"size {config.size} is not a multiple of stride {config.stride}")
        if config.orient not in ("frame", "image"):
            raise ValueError(f"orient must be 'frame' or 'image', got {config.orient!r}")
        if config.frame not in ("auto", "pca", "box"):
            raise ValueError(f"frame must be 'auto', 'pca' or 'box', got {config.frame!r}")
        self.config = config
        self.size = config.size
        self.stride = config.stride
        self._fn = jax.jit(partial(_classical_descriptors, config=config), static_argnames=("flip",))

    def describe(self, images: np.ndarray, masks: np.ndarray, flip: bool = False
                 ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """``[B, S, S, 3] uint8``, ``[B, S, S] bool`` -> descriptors ``[B, g, g, D]`` and
        embeddings ``[B, E]`` (appearance pooled over object-frame cells)."""
        return self._fn(jnp.asarray(images), jnp.asarray(masks), flip=flip)

    def __call__(self, images: np.ndarray, masks: np.ndarray) -> jnp.ndarray:
        return self.describe(images, masks)[0]

    def saliency(self, images: np.ndarray) -> np.ndarray:
        """No attention to read, so a weight-free stand-in: :func:`border_contrast_saliency`
        (``[B, S, S, 3] -> [B, S, S]`` in 0..1). It sees only the image."""
        return border_contrast_saliency(np.asarray(images))


def border_contrast_saliency(images: np.ndarray, ring: float = 1 / 32, samples: int = 256,
                             blur: float = 1 / 64) -> np.ndarray:
    """Colour distinctiveness from the crop's border: ``[B, S, S, 3] uint8`` -> ``[B, S, S]``.

    A crop centred on an object shows mostly background along its border (the usual
    boundary prior of salient-object detection). For each of the four sides, every
    pixel's Lab distance to the nearest of that side's ring pixels (``ring`` x S wide, at
    most ``samples`` of them) is taken; the four maps are averaged, so an object reaching
    one side still stands out against the other three. The mean is blurred (sigma
    ``blur`` x S) and min-max scaled per image. Uses no mask, label or learned weight.
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be [B, S, S, 3], got shape {images.shape}")
    b, h, w, _ = images.shape
    r = max(2, int(round(ring * min(h, w))))
    sigma = max(0.5, blur * min(h, w))
    out = np.zeros((b, h, w), np.float32)
    for i, img in enumerate(images):
        lab = np.asarray(rgb_to_lab(jnp.asarray(img)), np.float32)
        lab = cv2.GaussianBlur(lab, (0, 0), 1.0)
        flat = lab.reshape(-1, 3)
        sq = np.sum(flat * flat, -1)
        maps = []
        for side in (lab[:r], lab[-r:], lab[:, :r], lab[:, -r:]):
            ref = side.reshape(-1, 3)
            ref = ref[np.linspace(0, len(ref) - 1, min(samples, len(ref))).astype(int)]
            d2 = sq[:, None] + np.sum(ref * ref, -1)[None] - 2.0 * flat @ ref.T
            maps.append(np.sqrt(np.maximum(d2.min(1), 0.0)))
        m = cv2.GaussianBlur(np.mean(maps, 0).reshape(h, w).astype(np.float32), (0, 0), sigma)
        lo, hi = float(m.min()), float(m.max())
        out[i] = (m - lo) / max(hi - lo, 1e-6)
    return out


def _distance_to_border(masks: jnp.ndarray, iters: int) -> jnp.ndarray:
    """Chamfer (3x3, 8-connected) distance of object pixels to the background, in pixels,
    capped at ``iters``: ``[B, H, W] bool -> [B, H, W] float32``."""
    m = masks.astype(jnp.float32)
    d = m * iters

    def body(_, d):
        p = jnp.pad(d, ((0, 0), (1, 1), (1, 1)), constant_values=0.0)
        h, w = d.shape[1:]
        best = d
        for oy, ox, c in ((0, 1, 1.0), (2, 1, 1.0), (1, 0, 1.0), (1, 2, 1.0),
                          (0, 0, 1.414), (0, 2, 1.414), (2, 0, 1.414), (2, 2, 1.414)):
            best = jnp.minimum(best, p[:, oy:oy + h, ox:ox + w] + c)
        return best * m

    return jax.lax.fori_loop(0, iters, body, d)


def _classical_descriptors(images: jnp.ndarray, masks: jnp.ndarray, config: ClassicalConfig,
                           flip: bool = False) -> tuple[jnp.ndarray, jnp.ndarray]:
    c = config
    b, s, _, _ = images.shape
    fg = masks.astype(jnp.float32)[..., None]
    lab = rgb_to_lab(images)
    frame = object_frame(masks, c.frame)
    if flip:
        frame = flip_frame(frame)
    groups = []

    if c.colour_weight > 0:
        # Mean Lab of the cell's object pixels (plain mean off the object), Gaussian
        # pooled, then RBF-coded so cosine ~ a Gaussian of the Lab distance.
        num = _sample(_blur(lab * fg, c.colour_sigma), c.stride)
        den = _sample(_blur(fg, c.colour_sigma), c.stride)
        plain = _sample(_blur(lab, c.colour_sigma), c.stride)
        mean = jnp.where(den > 1e-3, num / jnp.maximum(den, 1e-6), plain)
        nl, na, nb = c.colour_bins
        code = (_rbf_1d(mean[..., 0], 0.0, 100.0, nl)[..., :, None, None]
                * _rbf_1d(mean[..., 1], -60.0, 60.0, na)[..., None, :, None]
                * _rbf_1d(mean[..., 2], -60.0, 60.0, nb)[..., None, None, :])
        groups.append(("colour", c.colour_weight, code.reshape(*mean.shape[:3], -1)))

    if c.hog_weight > 0:
        l = lab[..., 0]
        lp = jnp.pad(l, ((0, 0), (1, 1), (1, 1)), mode="edge")
        gx = (lp[:, 1:-1, 2:] - lp[:, 1:-1, :-2]) * 0.5
        gy = (lp[:, 2:, 1:-1] - lp[:, :-2, 1:-1]) * 0.5
        if c.orient == "frame":
            e1 = frame["e1"][:, None, None, :]
            e2 = frame["e2"][:, None, None, :]
            gu = gx * e1[..., 0] + gy * e1[..., 1]
            gv = gx * e2[..., 0] + gy * e2[..., 1]
        else:
            gu, gv = gx, gy
        mag = jnp.sqrt(gu * gu + gv * gv + 1e-6)
        ang = jnp.mod(jnp.arctan2(gv, gu), jnp.pi) / jnp.pi * c.hog_bins   # [0, bins)
        centres = jnp.arange(c.hog_bins, dtype=jnp.float32) + 0.5
        dist = jnp.abs(ang[..., None] - centres)
        dist = jnp.minimum(dist, c.hog_bins - dist)                         # circular
        hist = jnp.clip(1.0 - dist, 0.0, 1.0) * mag[..., None]
        for sig in c.hog_sigmas:
            h = jnp.sqrt(_sample(_blur(hist, sig), c.stride))
            groups.append(("hog", c.hog_weight / math.sqrt(len(c.hog_sigmas)), h))

    g = s // c.stride
    ctr = jnp.arange(g, dtype=jnp.float32) * c.stride + c.stride / 2
    ys, xs = jnp.meshgrid(ctr, ctr, indexing="ij")
    u, v = frame_coords(frame, xs, ys)
    if c.coord_weight > 0:
        groups.append(("coords", c.coord_weight, _rbf_2d(u, v, c.coord_centres, c.coord_centres,
                                               c.coord_sigma, c.coord_sigma)))

    if c.shape_weight > 0:
        dist = _distance_to_border(masks, iters=s // 4)
        dmax = jnp.maximum(dist.max((1, 2)), 1.0)[:, None, None]
        thick = _sample((dist / dmax)[..., None], c.stride)[..., 0]
        width = _width_profile(masks, frame, u)
        code = jnp.concatenate([_triangle_bins(thick, 0.0, 1.0, 5), _triangle_bins(width, 0.0, 1.0, 5)], -1)
        groups.append(("shape", c.shape_weight, code))

    desc = jnp.concatenate([w * l2_normalize(x) for _, w, x in groups], axis=-1)
    look = [w * l2_normalize(x) for name, w, x in groups if name != "coords"] or [desc]
    look = jnp.concatenate(look, -1)
    pooled = frame_pool(look, resize_masks(masks, g), u, v)
    skew = _rbf_1d(jnp.clip(frame["skew"], -1.0, 1.0), -1.0, 1.0, 9)
    embed = jnp.concatenate([pooled, c.embed_skew_weight * l2_normalize(skew)], -1)
    return l2_normalize(desc), l2_normalize(embed)


def frame_pool(desc: jnp.ndarray, masks: jnp.ndarray, u: jnp.ndarray, v: jnp.ndarray,
               nu: int = 4, nv: int = 2) -> jnp.ndarray:
    """Mean descriptor per object-frame cell (``nu`` bins of u over -1..1, ``nv`` of v):
    ``[B, g, g, D]`` -> ``[B, nu nv D]`` L2-normalised. Unlike
    :func:`~jaxtog.models.extractors.grid_pool` it does not change when the object turns
    in the image, only when its frame is flipped."""
    b, _, _, d = desc.shape
    iu = jnp.clip(jnp.floor((u + 1.0) / 2.0 * nu), 0, nu - 1)
    iv = jnp.clip(jnp.floor((v + 1.0) / 2.0 * nv), 0, nv - 1)
    onehot = jax.nn.one_hot((iu * nv + iv).astype(jnp.int32), nu * nv) * masks[..., None]
    sums = jnp.einsum("bhwc,bhwd->bcd", onehot, desc)
    pooled = sums / jnp.maximum(onehot.sum((1, 2))[..., None], 1.0)
    return l2_normalize(pooled.reshape(b, -1))


def _width_profile(masks: jnp.ndarray, frame: dict, u_cells: jnp.ndarray, bins: int = 24) -> jnp.ndarray:
    """Object width across the frame's first axis at each cell's u, over its maximum.

    The mask's pixels are histogrammed along u (``bins`` bins over -1.5..1.5); the count
    per bin is proportional to the width there. ``-> [B, g, g]`` in 0..1.
    """
    b, h, w = masks.shape
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32) + 0.5,
                          jnp.arange(w, dtype=jnp.float32) + 0.5, indexing="ij")
    u, _ = frame_coords(frame, xs, ys)
    soft = _triangle_bins(u, -1.5, 1.5, bins) * masks[..., None]       # [B, H, W, bins]
    prof = soft.sum((1, 2))
    prof = prof / jnp.maximum(prof.max(-1, keepdims=True), 1.0)
    at = _triangle_bins(u_cells, -1.5, 1.5, bins)                      # [B, g, g, bins]
    return jnp.einsum("bhwk,bk->bhw", at, prof) / jnp.maximum(at.sum(-1), 1e-6)


@register("classical")
def _make_classical(**kwargs) -> ClassicalExtractor:
    return ClassicalExtractor(ClassicalConfig(**kwargs))
