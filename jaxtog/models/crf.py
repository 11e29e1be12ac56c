"""Fully connected CRF mean-field inference (Kraehenbuehl & Koltun 2011) in JAX.

AffCorrs refines its cluster scores with ``pydensecrf``: a Potts model with a Gaussian
(position) kernel and a bilateral (position + colour) kernel, both symmetrically
normalised (``NORMALIZE_SYMMETRIC``), updated by mean field. pydensecrf evaluates the
kernels with a permutohedral lattice. Here:

* the Gaussian kernel is a separable blur, exact to 4 sigma;
* the bilateral kernel is evaluated exactly inside a window of ``+-radius`` taps spaced
  ``dilation`` pixels apart (default radius = 2 sxy). Its spatial factor has fallen to
  ``exp(-2) = 0.14`` at the window's edge and the colour factor usually cuts the kernel
  off much earlier, so the truncation changes little (see ``tests/test_crf.py``), and
  on a fixed image size the cost is a fixed ``T = (2 radius + 1)^2`` multiply-adds per
  pixel, label and iteration -- fast, jittable and batched.

Mean field, as pydensecrf's ``inference``: ``Q = softmax(-U)``, then ``iters`` times
``Q = softmax(-U + sum_m w_m * n_m K_m(n_m Q))`` with ``n_m = 1 / sqrt(K_m 1)``.
(pydensecrf's Potts compatibility subtracts ``-w K Q``, i.e. rewards agreeing labels.)
Energies are unaries in pydensecrf's sense: lower is more likely.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class CRFParams:
    """Potts dense-CRF settings, in pixels of the image the CRF runs on.

    Defaults are AffCorrs' (``models/crf.py``): Gaussian sxy 3 compat 40; bilateral sxy 5,
    srgb 13, compat 25; 10 iterations (its images have a short side of 256).
    """

    gauss_sxy: float = 3.0
    gauss_compat: float = 40.0
    bilateral_sxy: float = 5.0
    bilateral_srgb: float = 13.0
    bilateral_compat: float = 25.0
    iters: int = 10
    radius: int = 0          # window half-size in taps; 0 = ceil(2 * bilateral_sxy / dilation)
    dilation: int = 1

    def window(self) -> tuple[int, int]:
        r = self.radius or max(1, math.ceil(2.0 * self.bilateral_sxy / self.dilation))
        return r, self.dilation


def _conv1d(x: jnp.ndarray, weights1d: jnp.ndarray, axis: int) -> jnp.ndarray:
    """Correlate every channel of ``[B, H, W, C]`` with a centred 1-D kernel along
    spatial ``axis`` (1 or 2), zero padding. Unrolled static slices (XLA fuses them into
    one pass; on CPU a depthwise convolution of this size is several times slower)."""
    k = weights1d.shape[0]
    r = (k - 1) // 2
    pad = [(0, 0)] * 4
    pad[axis] = (r, r)
    xp = jnp.pad(x, pad)
    n = x.shape[axis]
    acc = None
    for t in range(k):
        term = weights1d[t] * jax.lax.slice_in_dim(xp, t, t + n, axis=axis)
        acc = term if acc is None else acc + term
    return acc


def gaussian_filter(x: jnp.ndarray, sigma: float) -> jnp.ndarray:
    """Unnormalised Gaussian blur ``sum_j exp(-|p_i - p_j|^2 / 2 sigma^2) x_j``.

    Args:
      x: ``[B, H, W, C]``.
      sigma: pixels (static).
    """
    r = max(1, math.ceil(4.0 * sigma))          # the tail beyond 4 sigma is < 3e-4
    t = jnp.arange(-r, r + 1, dtype=jnp.float32)
    k = jnp.exp(-0.5 * jnp.square(t / sigma))
    return _conv1d(_conv1d(x, k, 1), k, 2)


def bilateral_weights(image: jnp.ndarray, sxy: float, srgb: float, radius: int,
                      dilation: int = 1) -> jnp.ndarray:
    """Windowed bilateral kernel of each image.

    Args:
      image: ``[B, H, W, 3] float32`` (0-255 like pydensecrf's ``rgbim``).

    Returns:
      ``[B, T, H, W]`` weights ``exp(-|o|^2 / 2 sxy^2 - |I(p) - I(p+o)|^2 / 2 srgb^2)`` for
      each window offset ``o`` (``T = (2 radius + 1)^2``); 0 where ``p + o`` is outside.
    """
    b, h, w, _ = image.shape
    m = radius * dilation
    padded = jnp.pad(image, ((0, 0), (m, m), (m, m), (0, 0)))
    inside = jnp.pad(jnp.ones((b, h, w), image.dtype), ((0, 0), (m, m), (m, m)))
    n = 2 * radius + 1

    # One loop step per window row, its n taps from static slices (as bilateral_filter does):
    # a step per tap is T = n^2 sequential steps (121 at radius 5), each a kernel launch on a
    # GPU, and all T taps unrolled compile ~5x slower on the CPU (8-10 s more per shape).
    def row(i, out):
        oy = (i - radius) * dilation
        rows = jax.lax.dynamic_slice_in_dim(padded, m + oy, h, axis=1)        # [B, H, W + 2m, 3]
        ok_rows = jax.lax.dynamic_slice_in_dim(inside, m + oy, h, axis=1)     # [B, H, W + 2m]
        taps = []
        for j in range(n):
            ox = (j - radius) * dilation
            nb = rows[:, :, m + ox:m + ox + w]
            d2 = jnp.sum(jnp.square(image - nb), axis=-1) / (2.0 * srgb * srgb)
            s2 = (oy * oy + ox * ox).astype(jnp.float32) / (2.0 * sxy * sxy)
            taps.append(jnp.exp(-d2 - s2) * ok_rows[:, :, m + ox:m + ox + w])
        return jax.lax.dynamic_update_slice_in_dim(out, jnp.stack(taps, axis=1), i * n, axis=1)

    return jax.lax.fori_loop(0, n, row, jnp.zeros((b, n * n, h, w), jnp.float32))


def bilateral_filter(x: jnp.ndarray, weights: jnp.ndarray, radius: int,
                     dilation: int = 1) -> jnp.ndarray:
    """``sum_o weights[o](p) x(p + o)``.

    Args:
      x: ``[B, H, W, C]``.
      weights: ``[B or 1, T, H, W]`` from :func:`bilateral_weights`.

    One loop step per window row, its ``2 radius + 1`` taps unrolled (static slices that
    XLA fuses into one pass): a loop over every tap re-reads and re-writes the
    accumulator at each, and unrolling all ``T`` taps makes compilation explode.
    """
    b, h, w, c = x.shape
    m = radius * dilation
    n = 2 * radius + 1
    xp = jnp.pad(x, ((0, 0), (m, m), (m, m), (0, 0)))

    def row(i, acc):
        rows = jax.lax.dynamic_slice_in_dim(xp, i * dilation, h, axis=1)       # [B, H, W + 2m, C]
        wts = jax.lax.dynamic_slice_in_dim(weights, i * n, n, axis=1)          # [B or 1, n, H, W]
        for j in range(n):
            acc = acc + wts[:, j, :, :, None] * rows[:, :, j * dilation:j * dilation + w]
        return acc

    return jax.lax.fori_loop(0, n, row, jnp.zeros((max(b, weights.shape[0]), h, w, c), x.dtype))


@partial(jax.jit, static_argnames=("params",))
def dense_crf(unary: jnp.ndarray, image: jnp.ndarray, params: CRFParams = CRFParams()) -> jnp.ndarray:
    """Mean-field marginals of a Potts dense CRF.

    Args:
      unary: ``[B, H, W, L] float32`` energies (lower = more likely).
      image: ``[B or 1, H, W, 3]`` RGB, uint8 or float in 0-255; one image may serve a
        batch of unaries (e.g. many references transferred onto one target).
      params: kernel settings (static).

    Returns:
      ``[B, H, W, L]`` marginals Q.
    """
    image = image.astype(jnp.float32)
    radius, dilation = params.window()
    ones = jnp.ones(image.shape[:3] + (1,), jnp.float32)
    wts = bilateral_weights(image, params.bilateral_sxy, params.bilateral_srgb, radius, dilation)
    norm_g = jax.lax.rsqrt(gaussian_filter(ones, params.gauss_sxy) + 1e-20)
    norm_b = jax.lax.rsqrt(bilateral_filter(ones, wts, radius, dilation) + 1e-20)

    def message(q):
        g = norm_g * gaussian_filter(norm_g * q, params.gauss_sxy)
        bl = norm_b * bilateral_filter(norm_b * q, wts, radius, dilation)
        return params.gauss_compat * g + params.bilateral_compat * bl

    if unary.shape[-1] == 2:
        # Two labels: filter q1 only; by linearity K(q0) = K(1) - K(q1). Many unaries on
        # one image travel as channels ([1, H, W, B]): the filters vectorise over them.
        du = unary[..., 1] - unary[..., 0]                               # [B, H, W]
        shared = image.shape[0] == 1 and du.shape[0] > 1
        du = jnp.moveaxis(du, 0, -1)[None] if shared else du[..., None]
        m_one = message(jnp.ones_like(du[..., :1]))

        def step(_, q1):
            m1 = message(q1)
            return jax.nn.sigmoid(-du + 2.0 * m1 - m_one)

        q1 = jax.lax.fori_loop(0, params.iters, step, jax.nn.sigmoid(-du))
        q1 = jnp.moveaxis(q1[0], -1, 0)[..., None] if shared else q1
        return jnp.concatenate([1.0 - q1, q1], axis=-1)
    q = jax.nn.softmax(-unary, axis=-1)
    q = jax.lax.fori_loop(0, params.iters,
                          lambda _, q: jax.nn.softmax(-unary + message(q), axis=-1), q)
    return q
