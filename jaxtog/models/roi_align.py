"""Gather-based RoIAlign matching torchvision's ``roi_align(aligned=True)``.

Every sample point is bilinearly interpolated from its four neighbours, fetched with
integer gathers from a ``[N, C]`` flattening of the feature map(s), so the cost is
``R x out^2 x ratio^2 x 4`` row reads and never scales with the image size. The
bilinear weights are separable (a y factor times an x factor), so they are computed
per row / per column of the sampling grid.

torchvision's rules (``roi_align_kernel.cpp``), kept exactly: box corners scaled by the
level's ``spatial_scale`` then shifted by -0.5; ``ratio x ratio`` regular samples per
bin, averaged; a sample outside ``[-1, H] x [-1, W]`` contributes 0; coordinates below
0 are clamped to 0; at the last row / column both neighbours are that row / column.

Three implementations of the same function (``impl``; values and gradients equal to
rounding, ``tests/test_roi_align.py``):

* ``"gather"``: the four neighbours gathered and weighted in the compute dtype. Its
  backward (JAX's transpose of the gathers) is a scatter-add in that dtype into the
  whole ``[B, N, C]`` map, which XLA lowers to compare-and-swap loops for bf16.
* ``"gather_f32"``: one gather of the ``4 ratio^2`` taps of each bin with a custom VJP
  whose scatter-add accumulates in float32 (native atomics) and is cast once.
* ``"dense"``: no gather and no scatter: per level, the separable bilinear weights of
  each RoI are two small dense matrices ``Wy [out, H]``, ``Wx [out, W]`` and the pooled
  map is ``Wy @ F @ Wx^T`` per channel (two matrix products, backward too). Its cost
  scales with every level's ``H x W`` for every RoI (the RoIs not on a level get zero
  weights there), so it does far more arithmetic than the gathers.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

ROI_ALIGN_IMPLS = ("gather", "gather_f32", "dense")
F32 = jnp.float32


def _axis_samples(lo: jax.Array, hi: jax.Array, size: jax.Array, out: int, ratio: int):
    """Neighbours and weights along one axis.

    ``lo, hi, size [R]`` (box edges in feature pixels, already minus 0.5; map extent)
    -> ``low, high [R, out * ratio] int32`` and ``w_low, w_high [R, out * ratio]`` (zero
    for samples outside ``[-1, size]``).
    """
    bin_size = (hi - lo) / out
    k = jnp.arange(out * ratio, dtype=jnp.float32)
    # Sample t of bin p sits at lo + p * bin + (t + 0.5) * bin / ratio = lo + (k + 0.5) bin / ratio.
    pos = lo[:, None] + (k[None, :] + 0.5) * (bin_size[:, None] / ratio)
    size_f = size.astype(jnp.float32)[:, None]
    inside = (pos >= -1.0) & (pos <= size_f)
    pos = jnp.maximum(pos, 0.0)
    low = jnp.floor(pos)
    last = low >= size_f - 1
    low = jnp.where(last, size_f - 1, low)
    high = jnp.where(last, low, low + 1)
    pos = jnp.where(last, low, pos)
    frac = pos - low
    w_high = jnp.where(inside, frac, 0.0)
    w_low = jnp.where(inside, 1.0 - frac, 0.0)
    return low.astype(jnp.int32), high.astype(jnp.int32), w_low, w_high


@jax.custom_vjp
def weighted_rows(flat: jax.Array, idx: jax.Array, w: jax.Array) -> jax.Array:
    """``sum_k w[..., k] * flat[idx[..., k]]`` in float32: ``flat [N, C]``, ``idx [..., K]
    int32``, ``w [..., K] float32`` -> ``[..., C] float32``.

    Backward: the ``flat`` gradient is one scatter-add of float32 updates into a float32
    zero map, cast to ``flat.dtype`` once (float32 atomics instead of bf16 CAS loops);
    the ``w`` gradient re-gathers (XLA drops it where nothing uses it)."""
    return jnp.sum(flat[idx].astype(F32) * w[..., None], axis=-2)


def _weighted_rows_fwd(flat, idx, w):
    return weighted_rows(flat, idx, w), (flat, idx, w)


def _weighted_rows_bwd(res, g):
    flat, idx, w = res
    g = g.astype(F32)
    c = flat.shape[-1]
    upd = (w[..., None] * g[..., None, :]).reshape(-1, c)
    dflat = jnp.zeros(flat.shape, F32).at[idx.reshape(-1)].add(upd).astype(flat.dtype)
    dw = jnp.sum(flat[idx].astype(F32) * g[..., None, :], axis=-1)
    return dflat, None, dw


weighted_rows.defvjp(_weighted_rows_fwd, _weighted_rows_bwd)


def _bin_taps(base, width, yl, yh, wyl, wyh, xl, xh, wxl, wxh, out: int, ratio: int):
    """Flat row index and weight (the ``1 / ratio^2`` mean included) of the ``K = 4
    ratio^2`` taps of each bin: ``[R, out, out, K] int32`` and ``float32``."""
    r = yl.shape[0]
    rows = jnp.stack([yl, yh], -1) * width[:, None, None] + base[:, None, None]     # [R, S, 2]
    cols = jnp.stack([xl, xh], -1)
    wy, wx = jnp.stack([wyl, wyh], -1), jnp.stack([wxl, wxh], -1)
    idx = rows[:, :, None, :, None] + cols[:, None, :, None, :]                     # [R, S, S, 2, 2]
    w = wy[:, :, None, :, None] * wx[:, None, :, None, :]
    bins = lambda a: (a.reshape(r, out, ratio, out, ratio, 2, 2).transpose(0, 1, 3, 2, 4, 5, 6)
                      .reshape(r, out, out, 4 * ratio * ratio))
    return bins(idx), bins(w) / (ratio * ratio)


@jax.named_scope("roi_align")   # names its ops in profiles (eval.profile_summary)
def roi_align_flat(flat: jax.Array, base: jax.Array, height: jax.Array, width: jax.Array,
                   boxes: jax.Array, scale: jax.Array, output_size: int,
                   sampling_ratio: int = 2, dtype=None, impl: str = "gather") -> jax.Array:
    """RoIAlign of ``R`` boxes, each read from its own map inside one flat array.

    Args:
      flat: ``[N, C]`` rows of all maps; box r's map starts at row ``base[r]`` and is
        ``height[r] x width[r]`` in row-major order.
      base, height, width: ``[R] int32``.
      boxes: ``[R, 4]`` (x1, y1, x2, y2) in image pixels; scale: ``[R]`` spatial scale.
      output_size: static bins per side; sampling_ratio: static samples per bin side.
      dtype: compute / output dtype (default ``flat.dtype``); gathered values are cast
        after the gather, so e.g. boolean masks are read as bytes.
      impl: ``"gather"`` | ``"gather_f32"`` (the gather forms of the module docstring;
        ``"dense"`` needs the level maps: :func:`pyramid_roi_align`).
    Returns:
      ``[R, output_size, output_size, C]`` in ``dtype``.
    """
    if impl not in ("gather", "gather_f32"):
        raise ValueError(f"roi_align_flat: impl must be 'gather' or 'gather_f32', got {impl!r}")
    out, ratio = output_size, sampling_ratio
    b = boxes.astype(jnp.float32) * scale[:, None].astype(jnp.float32) - 0.5
    yl, yh, wyl, wyh = _axis_samples(b[:, 1], b[:, 3], height, out, ratio)
    xl, xh, wxl, wxh = _axis_samples(b[:, 0], b[:, 2], width, out, ratio)
    dt = flat.dtype if dtype is None else jnp.dtype(dtype)
    if impl == "gather_f32":
        idx, w = _bin_taps(base, width, yl, yh, wyl, wyh, xl, xh, wxl, wxh, out, ratio)
        return weighted_rows(flat, idx, w).astype(dt)
    row_l = base[:, None] + yl * width[:, None]            # [R, S]
    row_h = base[:, None] + yh * width[:, None]

    def fetch(rows, cols):                                 # [R, S], [R, S] -> [R, S, S, C]
        return flat[rows[:, :, None] + cols[:, None, :]].astype(dt)

    w = lambda a, b_: (a[:, :, None] * b_[:, None, :]).astype(dt)[..., None]
    val = (fetch(row_l, xl) * w(wyl, wxl) + fetch(row_l, xh) * w(wyl, wxh)
           + fetch(row_h, xl) * w(wyh, wxl) + fetch(row_h, xh) * w(wyh, wxh))
    r, c = boxes.shape[0], flat.shape[-1]
    val = val.reshape(r, out, ratio, out, ratio, c)
    return jnp.mean(val.astype(jnp.float32), axis=(2, 4)).astype(dt)


def roi_align(features: jax.Array, boxes: jax.Array, output_size: int, spatial_scale: float = 1.0,
              sampling_ratio: int = 2) -> jax.Array:
    """Single-level RoIAlign: ``features [B, H, W, C]``, ``boxes [B, R, 4]`` image pixels
    -> ``[B, R, output_size, output_size, C]``. Batched by vmap, so the gathers keep an
    explicit batch axis (which data-parallel sharding can split)."""
    _, h, w, c = features.shape
    r = boxes.shape[1]
    full = lambda v: jnp.full((r,), v, jnp.int32)
    scale = jnp.full((r,), spatial_scale, jnp.float32)

    def one(f, b):
        return roi_align_flat(f.reshape(h * w, c), full(0), full(h), full(w), b, scale, output_size,
                              sampling_ratio)

    return jax.vmap(one)(features, boxes)


def fpn_levels(boxes: jax.Array, num_levels: int = 4, k_min: int = 2, canonical_size: float = 224.0,
               canonical_level: int = 4) -> jax.Array:
    """FPN paper's level rule ``floor(k0 + log2(sqrt(wh) / 224))`` clamped to the
    available levels, returned as 0-based indices ``[...] int32`` (0 = P2)."""
    w = jnp.maximum(boxes[..., 2] - boxes[..., 0], 0.0)
    h = jnp.maximum(boxes[..., 3] - boxes[..., 1], 0.0)
    s = jnp.sqrt(w * h)
    k = jnp.floor(canonical_level + jnp.log2(jnp.maximum(s, 1e-6) / canonical_size) + 1e-6)
    k = jnp.clip(k, k_min, k_min + num_levels - 1)
    return (k - k_min).astype(jnp.int32)


class FlatPyramid(NamedTuple):
    """Pyramid levels flattened once into ``flat [B, sum(H_l W_l), C]`` (level-major,
    then row-major pixels) so several RoIAligns share one copy."""

    flat: jax.Array
    offsets: tuple[int, ...]
    heights: tuple[int, ...]
    widths: tuple[int, ...]
    strides: tuple[int, ...]


def flatten_levels(features: Sequence[jax.Array], strides: Sequence[int] = (4, 8, 16, 32)) -> FlatPyramid:
    """``[B, H_l, W_l, C]`` per level (finest first) -> :class:`FlatPyramid`."""
    bsz, c = features[0].shape[0], features[0].shape[-1]
    sizes = [f.shape[1] * f.shape[2] for f in features]
    flat = jnp.concatenate([f.reshape(bsz, -1, c) for f in features], axis=1)
    return FlatPyramid(flat, tuple(sum(sizes[:i]) for i in range(len(sizes))),
                       tuple(f.shape[1] for f in features), tuple(f.shape[2] for f in features),
                       tuple(int(s) for s in strides))


def pyramid_roi_align(pyr: FlatPyramid, boxes: jax.Array, output_size: int, sampling_ratio: int = 2,
                      canonical_size: float = 224.0, canonical_level: int = 4, impl: str = "gather") -> jax.Array:
    """Multi-level RoIAlign (torchvision ``MultiScaleRoIAlign``): each box is pooled from
    the one level its size selects (:func:`fpn_levels`).

    ``boxes [B, R, 4]`` image pixels -> ``[B, R, output_size, output_size, C]``;
    ``impl`` one of :data:`ROI_ALIGN_IMPLS` (module docstring).
    """
    if impl not in ROI_ALIGN_IMPLS:
        raise ValueError(f"roi_align_impl must be one of {ROI_ALIGN_IMPLS}, got {impl!r}")
    k_min = int(round(math.log2(pyr.strides[0])))
    if impl == "dense":
        return _dense_pyramid_roi_align(pyr, boxes, output_size, sampling_ratio, k_min, canonical_size,
                                        canonical_level)
    offsets = jnp.asarray(pyr.offsets, jnp.int32)
    heights = jnp.asarray(pyr.heights, jnp.int32)
    widths = jnp.asarray(pyr.widths, jnp.int32)
    scales = jnp.asarray([1.0 / s for s in pyr.strides], jnp.float32)

    def one(flat, b):
        lvl = fpn_levels(b, len(pyr.offsets), k_min, canonical_size, canonical_level)
        return roi_align_flat(flat, offsets[lvl], heights[lvl], widths[lvl], b, scales[lvl],
                              output_size, sampling_ratio, impl=impl)

    return jax.vmap(one)(pyr.flat, boxes)


def _axis_matrix(lo: jax.Array, hi: jax.Array, size: int, out: int, ratio: int) -> jax.Array:
    """Dense interpolation matrix of one axis: ``[R, out, size] float32`` whose row p
    holds the bilinear weights of bin p's ``ratio`` samples, averaged (``1 / ratio``)."""
    r = lo.shape[0]
    low, high, w_low, w_high = _axis_samples(lo, hi, jnp.full((r,), size, jnp.int32), out, ratio)
    pos = jnp.arange(size, dtype=jnp.int32)
    m = ((low[..., None] == pos) * w_low[..., None] + (high[..., None] == pos) * w_high[..., None])
    return m.reshape(r, out, ratio, size).sum(axis=2) / ratio


@jax.named_scope("roi_align")
def _dense_pyramid_roi_align(pyr: FlatPyramid, boxes: jax.Array, out: int, ratio: int, k_min: int,
                             canonical_size: float, canonical_level: int) -> jax.Array:
    """``impl="dense"``: per level, ``Wy @ F @ Wx^T`` for every RoI (zero weights for the
    RoIs of other levels), the smaller spatial side kept in the intermediate."""
    c = pyr.flat.shape[-1]
    dt = pyr.flat.dtype

    def one(flat, b):
        lvl = fpn_levels(b, len(pyr.offsets), k_min, canonical_size, canonical_level)
        acc = jnp.zeros((b.shape[0], out, out, c), F32)
        for l, (off, h, w, s) in enumerate(zip(pyr.offsets, pyr.heights, pyr.widths, pyr.strides)):
            f = flat[off:off + h * w].reshape(h, w, c)
            bl = b.astype(F32) * (1.0 / s) - 0.5
            on = (lvl == l).astype(F32)[:, None, None]
            wy = (_axis_matrix(bl[:, 1], bl[:, 3], h, out, ratio) * on).astype(dt)    # [R, out, H]
            wx = _axis_matrix(bl[:, 0], bl[:, 2], w, out, ratio).astype(dt)           # [R, out, W]
            if h <= w:
                t = jnp.einsum("rqw,hwc->rhqc", wx, f, preferred_element_type=F32).astype(dt)
                acc += jnp.einsum("rph,rhqc->rpqc", wy, t, preferred_element_type=F32)
            else:
                t = jnp.einsum("rph,hwc->rpwc", wy, f, preferred_element_type=F32).astype(dt)
                acc += jnp.einsum("rqw,rpwc->rpqc", wx, t, preferred_element_type=F32)
        return acc.astype(dt)

    return jax.vmap(one)(pyr.flat, boxes)


def multilevel_roi_align(features: Sequence[jax.Array], boxes: jax.Array, output_size: int,
                         strides: Sequence[int] = (4, 8, 16, 32), sampling_ratio: int = 2,
                         canonical_size: float = 224.0, canonical_level: int = 4,
                         impl: str = "gather") -> jax.Array:
    """:func:`pyramid_roi_align` straight from the level maps (finest first, same B, C)."""
    return pyramid_roi_align(flatten_levels(features, strides), boxes, output_size, sampling_ratio,
                             canonical_size, canonical_level, impl)
