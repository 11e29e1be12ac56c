"""GroupNorm with a hand-written VJP: fewer passes over the activations than autodiff.

``flax.linen.GroupNorm`` is differentiated by JAX: its forward keeps float32
intermediates (``x - mean``, the normalised map) alive for the backward and its backward
runs separate reductions for the per-group statistics and the per-channel scale / bias
gradients. Here the forward is one fused reduction (sum and sum of squares, float32) and
one elementwise pass ``y = x * a + b`` (``a, b`` per sample and channel); the backward
keeps only ``x`` and the ``[B, G]`` statistics, recomputes ``xhat`` inside its two passes
(one reduction giving per-(sample, channel) sums of ``g`` and ``g * xhat``, from which
the group means and the scale / bias gradients all follow, and one elementwise pass for
``dx``). An optional ReLU is applied inside (its mask recomputed from ``x``), so a
following ``nn.relu`` needs no saved output either.

Same function as ``flax.linen.GroupNorm(num_groups, epsilon)`` with its defaults (fast
variance ``E[x^2] - E[x]^2`` in float32, clipped at 0), values and gradients equal to
rounding (``tests/test_models_components.py``). Same parameters: ``scale`` and ``bias``
of shape ``[C]``.
"""
from __future__ import annotations

from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

F32 = jnp.float32


def _grouped(x: jax.Array, groups: int) -> jax.Array:
    """``[B, ..., C]`` -> ``[B, S, G, C / G]`` float32 (S = the spatial positions)."""
    return x.reshape(x.shape[0], -1, groups, x.shape[-1] // groups).astype(F32)


def _stats(x: jax.Array, groups: int, epsilon: float) -> tuple[jax.Array, jax.Array]:
    """Per-(sample, group) ``mean`` and ``rstd = 1 / sqrt(var + eps)``, ``[B, G]`` float32;
    sum and sum of squares in one fusion."""
    xg = _grouped(x, groups)
    n = xg.shape[1] * xg.shape[3]
    mean = jnp.sum(xg, axis=(1, 3)) / n
    var = jnp.maximum(jnp.sum(xg * xg, axis=(1, 3)) / n - mean * mean, 0.0)
    return mean, jax.lax.rsqrt(var + epsilon)


def _per_channel(v: jax.Array, channels: int) -> jax.Array:
    """``[B, G]`` -> ``[B, C]`` (each group's value on its channels)."""
    return jnp.repeat(v, channels // v.shape[1], axis=1)


def _affine(mean, rstd, scale, bias, channels):
    """``y = x * a + b`` coefficients, ``[B, C]`` float32."""
    a = _per_channel(rstd, channels) * scale.astype(F32)[None]
    b = bias.astype(F32)[None] - _per_channel(mean, channels) * a
    return a, b


def _bcast(v: jax.Array, ndim: int) -> jax.Array:
    """``[B, C]`` -> ``[B, 1, ..., 1, C]`` against an ``ndim`` input."""
    return v.reshape((v.shape[0],) + (1,) * (ndim - 2) + (v.shape[1],))


@partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def group_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, groups: int, epsilon: float = 1e-5,
               relu: bool = False, dtype: Any = None) -> jax.Array:
    """GroupNorm (then ReLU if ``relu``) of ``x [B, ..., C]`` with ``scale, bias [C]``.

    Statistics over all non-batch positions and the ``C / groups`` channels of a group,
    in float32; the result in ``dtype`` (default ``x.dtype``).
    """
    return _forward(x, scale, bias, groups, epsilon, relu, dtype)[0]


def _forward(x, scale, bias, groups, epsilon, relu, dtype):
    c = x.shape[-1]
    if c % groups:
        raise ValueError(f"group_norm: {c} channels are not divisible into {groups} groups")
    mean, rstd = _stats(x, groups, epsilon)
    a, b = _affine(mean, rstd, scale, bias, c)
    y = x.astype(F32) * _bcast(a, x.ndim) + _bcast(b, x.ndim)
    if relu:
        y = jnp.maximum(y, 0.0)
    return y.astype(dtype or x.dtype), (x, mean, rstd, scale, bias)


def _fwd(x, scale, bias, groups, epsilon, relu, dtype):
    return _forward(x, scale, bias, groups, epsilon, relu, dtype)


def _bwd(groups, epsilon, relu, dtype, res, gy):
    del epsilon, dtype
    x, mean, rstd, scale, bias = res
    bsz, c = x.shape[0], x.shape[-1]
    xf = x.reshape(bsz, -1, c).astype(F32)                         # [B, S, C]
    g = gy.reshape(bsz, -1, c).astype(F32)
    mean_c, rstd_c = _per_channel(mean, c)[:, None], _per_channel(rstd, c)[:, None]
    xhat = (xf - mean_c) * rstd_c
    if relu:   # the forward's own expression, so the mask is the forward's
        a, b = _affine(mean, rstd, scale, bias, c)
        g = jnp.where(xf * a[:, None] + b[:, None] > 0, g, 0.0)
    # One reduction pass: per-(sample, channel) sums; everything else is [B, C]-sized.
    sum_g = jnp.sum(g, axis=1)                                     # [B, C]
    sum_gx = jnp.sum(g * xhat, axis=1)
    s = scale.astype(F32)
    n = xf.shape[1] * (c // groups)
    m1 = jnp.sum((sum_g * s).reshape(bsz, groups, -1), axis=-1) / n      # mean of g * scale, [B, G]
    m2 = jnp.sum((sum_gx * s).reshape(bsz, groups, -1), axis=-1) / n     # mean of g * scale * xhat
    dx = rstd_c * (g * s - _per_channel(m1, c)[:, None] - xhat * _per_channel(m2, c)[:, None])
    return (dx.reshape(x.shape).astype(x.dtype), jnp.sum(sum_gx, axis=0).astype(scale.dtype),
            jnp.sum(sum_g, axis=0).astype(bias.dtype))


group_norm.defvjp(_fwd, _bwd)


class GroupNorm(nn.Module):
    """:func:`group_norm` as a Flax layer with ``flax.linen.GroupNorm``'s parameters
    (``scale``, ``bias`` ``[C]``), so either can load the other's checkpoints."""

    num_groups: int = 32
    epsilon: float = 1e-5
    relu: bool = False
    dtype: Any = None
    param_dtype: Any = jnp.float32
    scale_init: Any = nn.initializers.ones
    bias_init: Any = nn.initializers.zeros

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        scale = self.param("scale", self.scale_init, (c,), self.param_dtype)
        bias = self.param("bias", self.bias_init, (c,), self.param_dtype)
        return group_norm(x, scale, bias, self.num_groups, self.epsilon, self.relu, self.dtype)
