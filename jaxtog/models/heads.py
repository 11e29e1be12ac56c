"""RoI heads: box (class + class-specific regression), mask, grasp.

All heads take pooled RoI features ``[B, R, S, S, C]`` and return float32 outputs with
``K = num_classes`` channels (2 for GSMR-CNN: background, target); the losses and the
decoding read channel 1 (the target class), as in Mask R-CNN with two classes.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxtog.models import norm as fused_norm
from jaxtog.models.resnet import group_count

Dtype = Any


def _dense(features: int, dtype: Dtype, name: str, std: float | None = None,
           bias_init=nn.initializers.zeros) -> nn.Dense:
    init = nn.initializers.normal(std) if std else nn.initializers.lecun_normal()
    return nn.Dense(features, dtype=dtype, param_dtype=jnp.float32, kernel_init=init,
                    bias_init=bias_init, name=name)


def _norm(kind: str, dtype: Dtype, name: str, impl: str = "flax"):
    """Head norm: GroupNorm ("group") or nothing ("none"). ``impl`` "fused" computes the
    GroupNorm with :mod:`jaxtog.models.norm` (same parameters, same function to rounding;
    the mask head's 4 norms see ~53 M elements a training step)."""
    if kind == "none":
        return lambda x: x
    if kind == "group" and impl == "fused":
        return lambda x: fused_norm.GroupNorm(group_count(x.shape[-1]), dtype=dtype, name=name)(x)
    if kind == "group":
        return lambda x: nn.GroupNorm(group_count(x.shape[-1]), dtype=dtype, param_dtype=jnp.float32,
                                      name=name)(x)
    raise ValueError(f"head_norm must be 'group' or 'none', got {kind!r}")


class BoxHead(nn.Module):
    """Two FC layers, then class logits ``[B, R, K]`` and deltas ``[B, R, K, 4]``."""

    fc_dim: int = 1024
    num_classes: int = 2
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        b, r = x.shape[:2]
        h = x.reshape(b, r, -1)
        h = nn.relu(_dense(self.fc_dim, self.dtype, "fc1")(h))
        h = nn.relu(_dense(self.fc_dim, self.dtype, "fc2")(h))
        # Tiny output layers in float32: box deltas and scores keep their precision.
        h = h.astype(jnp.float32)
        logits = _dense(self.num_classes, jnp.float32, "cls", 0.01)(h)
        deltas = _dense(self.num_classes * 4, jnp.float32, "box", 0.001)(h)
        return (logits.astype(jnp.float32),
                deltas.reshape(b, r, self.num_classes, 4).astype(jnp.float32))


class MaskHead(nn.Module):
    """Mask R-CNN's mask head: ``num_convs`` 3x3 convs, a 2x2 stride-2 deconv, a 1x1
    conv: ``[B, P, S, S, C]`` -> logits ``[B, P, 2S, 2S, K]`` float32."""

    channels: int = 256
    num_convs: int = 4
    num_classes: int = 2
    norm: str = "group"
    dtype: Dtype = jnp.float32
    norm_impl: str = "flax"                # flax | fused (DetectorConfig.norm_impl)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, p, s = x.shape[:3]
        h = x.reshape(b * p, s, s, x.shape[-1])
        kw = dict(dtype=self.dtype, param_dtype=jnp.float32,
                  kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"))
        for i in range(self.num_convs):
            h = nn.Conv(self.channels, (3, 3), padding=((1, 1), (1, 1)), name=f"conv{i + 1}", **kw)(h)
            h = nn.relu(_norm(self.norm, self.dtype, f"norm{i + 1}", self.norm_impl)(h))
        h = nn.relu(nn.ConvTranspose(self.channels, (2, 2), (2, 2), name="deconv", **kw)(h))
        h = nn.Conv(self.num_classes, (1, 1), name="logits", **kw)(h)
        return h.reshape(b, p, 2 * s, 2 * s, self.num_classes).astype(jnp.float32)


class GraspHead(nn.Module):
    """Grasp branch: ``[B, R, S, S, C]`` -> RoI-normalised codes ``[B, R, K, 5]``.

    ``kind="fc"`` (the paper): two FC layers of ``fc_dim``, then ``K x 5``.
    ``kind="conv"`` (the public code's tower): SxS valid conv -> norm -> ReLU -> 1x1 conv
    -> norm -> ReLU -> ``K x 5`` (the code had one class-agnostic grasp; K outputs here
    keep one decoding path).
    Codes are ``(x, y, w, h, theta)`` of :func:`jaxtog.geometry.encode_grasps`; the
    output bias starts at the RoI centre ``(0.5, 0.5)``.
    """

    kind: str = "fc"
    fc_dim: int = 1024
    num_classes: int = 2
    norm: str = "group"
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, r, s = x.shape[:3]
        if self.kind == "fc":
            h = x.reshape(b, r, -1)
            h = nn.relu(_dense(self.fc_dim, self.dtype, "fc1")(h))
            h = nn.relu(_dense(self.fc_dim, self.dtype, "fc2")(h))
        elif self.kind == "conv":
            h = x.reshape(b * r, s, s, x.shape[-1])
            kw = dict(dtype=self.dtype, param_dtype=jnp.float32)
            h = nn.Conv(self.fc_dim, (s, s), padding="VALID", name="conv1", **kw)(h)
            h = nn.relu(_norm(self.norm, self.dtype, "norm1")(h))
            h = nn.Conv(self.fc_dim, (1, 1), name="conv2", **kw)(h)
            h = nn.relu(_norm(self.norm, self.dtype, "norm2")(h))
            h = h.reshape(b, r, self.fc_dim)
        else:
            raise ValueError(f"grasp_head must be 'fc' or 'conv', got {self.kind!r}")
        k = self.num_classes

        def bias_init(key, shape, dtype=jnp.float32):
            return jnp.tile(jnp.asarray([0.5, 0.5, 0.0, 0.0, 0.0], dtype), k)

        out = _dense(k * 5, jnp.float32, "grasp", 0.001, bias_init)(h.astype(jnp.float32))
        return out.reshape(b, r, k, 5).astype(jnp.float32)
