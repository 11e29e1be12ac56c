"""Dense descriptor extractors for one-shot affordance transfer (a registry).

An extractor maps a batch of square crops (resized to one fixed side) and their object
masks to a grid of L2-normalised descriptors::

    ext = make_extractor("classical")
    desc = ext(images [B, S, S, 3] uint8, masks [B, S, S] bool)   # [B, g, g, D], g = S // stride

Registered names:

* ``classical`` -- no weights: local Lab colour histograms, gradient-orientation
  histograms (HOG-like, optionally measured against the object's principal axis) and
  object-relative position/shape channels
  (:mod:`jaxtog.models.classical_features`).
* ``backbone`` -- the object matcher's trained trunk (``jaxtog.models.embedder``),
  loaded from a matcher work directory.
* ``dino_vits8`` -- DINO ViT-S/8 layer-11 keys (:mod:`jaxtog.models.vit`), AffCorrs' features,
  from a user's official checkpoint file.

``describe(images, masks, flip)`` also returns ``[B, E]`` pooled, layout-sensitive
embeddings that the reference pose search compares (``flip`` = the pose's mirror
hypothesis: the classical extractor reverses its object frame's first axis, the others
mirror the image), and ``saliency(images)`` gives a ``[B, g, g]`` saliency map or None.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxtog.models.extractor_base import _REGISTRY, Extractor, extractor_names, register, resize_masks  # noqa: F401
from jaxtog.models.kmeans import l2_normalize
# Imported for its @register("classical") side effect: every extractor is known once this
# module is.
from jaxtog.models import classical_features  # noqa: F401


def make_extractor(name: str, **kwargs) -> Extractor:
    """Build a registered extractor; unknown names raise naming the known ones."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown extractor {name!r}; known: {', '.join(extractor_names())}")
    return _REGISTRY[name](**kwargs)


# ----------------------------------------------------------------------------- helpers

def log_bin(desc: jnp.ndarray, hierarchy: int = 2) -> jnp.ndarray:
    """AffCorrs' log-binned descriptor (``ViTExtractor._log_bin``).

    For level k the map is mean-pooled over ``3^k x 3^k`` windows (in-image cells only)
    and sampled at the 3x3 offsets ``{-3^k, 0, 3^k}^2`` (the centre only at k = 0);
    out-of-grid samples take the nearest in-grid cell. ``[B, h, w, D] -> [B, h, w, (1 +
    8 hierarchy) D]``.
    """
    b, h, w, d = desc.shape
    bins = []
    for k in range(hierarchy):
        s = 3 ** k
        if s == 1:
            pooled = desc
        else:
            r = s // 2
            pad = ((0, 0), (r, r), (r, r), (0, 0))
            ones = jnp.pad(jnp.ones((1, h, w, 1), desc.dtype), pad)
            xp = jnp.pad(desc, pad)
            tot = jnp.zeros_like(desc)
            cnt = jnp.zeros((1, h, w, 1), desc.dtype)
            for dy in range(s):
                for dx in range(s):
                    tot = tot + xp[:, dy:dy + h, dx:dx + w]
                    cnt = cnt + ones[:, dy:dy + h, dx:dx + w]
            pooled = tot / cnt
        for oy in (-s, 0, s):
            for ox in (-s, 0, s):
                if oy == 0 and ox == 0 and k != 0:
                    continue
                iy = jnp.clip(jnp.arange(h) + oy, 0, h - 1)
                ix = jnp.clip(jnp.arange(w) + ox, 0, w - 1)
                bins.append(pooled[:, iy][:, :, ix])
    return jnp.concatenate(bins, axis=-1)


def grid_pool(desc: jnp.ndarray, masks: jnp.ndarray, cells: int = 4) -> jnp.ndarray:
    """Mean descriptor per cell of a ``cells x cells`` grid over each object's box.

    The box is made square about its centre so the layout of an elongated object keeps
    its orientation. ``desc [B, g, g, D]``, ``masks [B, g, g] bool`` -> ``[B, cells^2 D]``
    (L2-normalised); the rotation search compares these.
    """
    b, g, _, d = desc.shape
    m = masks.astype(jnp.float32)
    ys, xs = jnp.meshgrid(jnp.arange(g, dtype=jnp.float32), jnp.arange(g, dtype=jnp.float32),
                          indexing="ij")
    big = 1e9
    y0 = jnp.min(jnp.where(m > 0, ys, big), axis=(1, 2))
    y1 = jnp.max(jnp.where(m > 0, ys, -big), axis=(1, 2))
    x0 = jnp.min(jnp.where(m > 0, xs, big), axis=(1, 2))
    x1 = jnp.max(jnp.where(m > 0, xs, -big), axis=(1, 2))
    empty = jnp.sum(m, axis=(1, 2)) == 0
    cy = jnp.where(empty, g / 2, (y0 + y1) / 2)
    cx = jnp.where(empty, g / 2, (x0 + x1) / 2)
    half = jnp.where(empty, g / 2, jnp.maximum(y1 - y0, x1 - x0) / 2 + 0.5)
    cy_, cx_, half_ = (v[:, None, None] for v in (cy, cx, half))
    iy = jnp.clip(jnp.floor((ys - cy_ + half_) / (2 * half_) * cells), 0, cells - 1)
    ix = jnp.clip(jnp.floor((xs - cx_ + half_) / (2 * half_) * cells), 0, cells - 1)
    cell = (iy * cells + ix).astype(jnp.int32)
    onehot = jax.nn.one_hot(cell, cells * cells) * m[..., None]       # [B, g, g, C]
    sums = jnp.einsum("bhwc,bhwd->bcd", onehot, desc)
    cnt = onehot.sum((1, 2))[..., None]
    pooled = sums / jnp.maximum(cnt, 1.0)
    return l2_normalize(pooled.reshape(b, -1))


# ----------------------------------------------------------------------------- dino_vits8

class DinoExtractor:
    """DINO ViT-S/8 descriptors as AffCorrs takes them: layer-11 "key" facet, heads
    concatenated (384-d, feature index ``d * heads + h`` as its ``permute(0, 2, 3, 1)``),
    patch stride 4; saliency = last-layer CLS attention averaged over heads {0, 2, 4, 5},
    min-max scaled. Log-binning (AffCorrs' 6528-d descriptors) is applied by the caller
    (``AffCorrsConfig.log_bin``) so that raw 384-d grids can be cached.

    The crop side ``size`` (AffCorrs: short side 256) gives a ``1 + (size - 8) // 4`` grid.
    """

    name = "dino_vits8"

    def __init__(self, checkpoint: str | None = None, size: int = 256, stride: int = 4,
                 layer: int = 11, facet: str = "key", batch: int = 8, params=None):
        from jaxtog.models import vit
        if params is None:
            if not checkpoint:
                raise ValueError("dino_vits8 needs checkpoint=PATH (the official dino_deitsmall8_pretrain.pth, "
                                 "or an .npz converted with python -m jaxtog.models.vit)")
            params = vit.load_dino_checkpoint(checkpoint)
        if facet not in ("key", "query", "value"):
            raise ValueError(f"facet must be key, query or value, got {facet!r}")
        self.model = vit.DinoViT(stride=stride, keep=tuple(sorted({layer, 11})))
        self.params = params
        self.size, self.layer, self.facet, self.batch = size, layer, facet, batch
        self.grid = self.model.grid(size, size)[0]
        self.stride = size / self.grid

        def forward(params, images):
            _, facets = self.model.apply({"params": params}, vit.normalise(images))
            f = facets[layer][facet]                                   # [B, h, T, d]
            b, h, t, d = f.shape
            desc = f[:, :, 1:].transpose(0, 2, 3, 1).reshape(b, self.grid, self.grid, d * h)
            attn = facets[11]["attn"][:, jnp.array([0, 2, 4, 5]), 0, 1:].mean(1)
            lo, hi = attn.min(-1, keepdims=True), attn.max(-1, keepdims=True)
            sal = ((attn - lo) / jnp.maximum(hi - lo, 1e-12)).reshape(b, self.grid, self.grid)
            return desc, sal

        self._fn = jax.jit(forward)

    def _run(self, images: np.ndarray):
        outs = [self._fn(self.params, jnp.asarray(images[i:i + self.batch]))
                for i in range(0, len(images), self.batch)]
        return tuple(jnp.concatenate(x) for x in zip(*outs))

    def describe(self, images: np.ndarray, masks: np.ndarray, flip: bool = False):
        if flip:
            raise ValueError("dino_vits8 has no object frame to flip; use --flip-search off")
        desc, _ = self._run(images)
        return desc, grid_pool(l2_normalize(desc), cell_grid_masks(masks, self.grid))

    def __call__(self, images, masks):
        return self.describe(images, masks)[0]

    def saliency(self, images: np.ndarray) -> jnp.ndarray:
        return self._run(images)[1]


def cell_grid_masks(masks, grid: int) -> jnp.ndarray:
    """``[B, S, S]`` pixel masks -> ``[B, grid, grid] bool`` (area-averaged >= 0.5)."""
    m = jnp.asarray(masks, jnp.float32)
    b, s, _ = m.shape
    if s % grid == 0:
        cover = m.reshape(b, grid, s // grid, grid, s // grid).mean((2, 4))
    else:
        cover = jax.image.resize(m, (b, grid, grid), "linear", antialias=True)
    return cover >= 0.5


@register("dino_vits8")
def _make_dino(**kwargs) -> DinoExtractor:
    return DinoExtractor(**kwargs)


# ----------------------------------------------------------------------------- backbone

class BackboneExtractor:
    """Dense features of the object matcher's trained trunk (``jaxtog.models.embedder``).

    ``workdir`` is a ``python -m train.matcher`` work directory (its ``config.json`` and
    latest checkpoint). Crops are resized to ``input_size`` (the matcher's segment size)
    with the background zeroed, as the matcher saw its magnified segments; the feature map
    of ``level`` (C3: stride 8, a 32 x 32 grid at 256) is the descriptor.
    """

    name = "backbone"

    def __init__(self, workdir: str | None = None, size: int = 128, input_size: int = 256,
                 level: str = "C3", mask_background: bool = True, batch: int = 16,
                 model=None, variables=None):
        if model is None:
            if not workdir:
                raise ValueError("backbone needs workdir=DIR, a trained python -m train.matcher work "
                                 "directory (config.json + checkpoints/)")
            from jaxtog.models.embedder import load_embedder
            model, variables = load_embedder(workdir, level)
        self.model, self.variables = model, variables
        self.size, self.input_size, self.batch = size, input_size, batch
        self.mask_background = mask_background

        def forward(variables, images, masks):
            x = images.astype(jnp.float32)
            if mask_background:
                x = x * masks[..., None]
            x = jax.image.resize(x, (x.shape[0], input_size, input_size, 3), "linear")
            return l2_normalize(self.model.apply(variables, x, method=type(self.model).features))

        self._fn = jax.jit(forward)
        probe = jax.eval_shape(forward, variables, jnp.zeros((1, size, size, 3), jnp.uint8),
                               jnp.zeros((1, size, size), bool))
        self.grid = probe.shape[1]
        self.stride = size / self.grid

    def describe(self, images: np.ndarray, masks: np.ndarray, flip: bool = False):
        if flip:
            raise ValueError("backbone has no object frame to flip; use --flip-search off")
        outs = [self._fn(self.variables, jnp.asarray(images[i:i + self.batch]), jnp.asarray(masks[i:i + self.batch]))
                for i in range(0, len(images), self.batch)]
        desc = jnp.concatenate(outs)
        return desc, grid_pool(desc, cell_grid_masks(masks, self.grid))

    def __call__(self, images, masks):
        return self.describe(images, masks)[0]

    def saliency(self, images) -> None:
        return None


@register("backbone")
def _make_backbone(**kwargs) -> BackboneExtractor:
    return BackboneExtractor(**kwargs)
