"""ResNet trunks (NHWC) returning the C2..C5 feature maps for an FPN.

Layout and names follow torchvision's ResNet v1.5 (stride on the 3x3 conv of a
bottleneck, explicit symmetric padding) so :mod:`jaxtog.weights` can map a torchvision
``state_dict`` one to one: ``conv1``/``bn1`` stem, ``layer1``..``layer4`` stages of
``block{i}`` with ``conv{1,2,3}``/``bn{1,2,3}`` and ``downsample_conv``/``downsample_bn``.

Two norms:

* ``"group"``: GroupNorm (32 groups, fewer for narrow layers), trains from scratch with
  any batch size; the last norm of each residual branch starts at zero scale so every
  block starts as the identity.
* ``"frozen_bn"``: batch norm with fixed statistics and affine parameters, all four kept
  in the non-trainable ``"frozen_stats"`` collection (torchvision's FrozenBatchNorm2d,
  Matterport's ``TRAIN_BN=False``); the form imported ImageNet weights use.

``norm_impl`` picks how GroupNorm is computed (same parameters, same function to
rounding): ``"flax"`` (``flax.linen.GroupNorm``, differentiated by JAX) or ``"fused"``
(:mod:`jaxtog.models.norm`: hand-written VJP, fewer passes over the activations, the
ReLU that follows a norm applied inside it).
"""
from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxtog.models import norm as fused_norm

Dtype = Any
FROZEN_STATS = "frozen_stats"
NORM_IMPLS = ("flax", "fused")


def group_count(channels: int, max_groups: int = 32) -> int:
    """Largest power-of-two group count <= ``max_groups`` dividing ``channels`` with
    at least 2 channels per group (1 group for a single channel)."""
    g = max_groups
    while g > 1 and (channels % g or channels // g < 2):
        g //= 2
    return g


class FrozenBatchNorm(nn.Module):
    """``y = (x - mean) / sqrt(var + eps) * scale + bias`` with every statistic frozen."""

    epsilon: float = 1e-5
    dtype: Dtype = jnp.float32
    relu: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        stat = lambda name, fill: self.variable(FROZEN_STATS, name, lambda: jnp.full((c,), fill, jnp.float32)).value
        scale, bias, mean, var = stat("scale", 1.0), stat("bias", 0.0), stat("mean", 0.0), stat("var", 1.0)
        mul = scale * jax.lax.rsqrt(var + self.epsilon)
        add = bias - mean * mul
        y = x * mul.astype(self.dtype) + add.astype(self.dtype)
        return nn.relu(y) if self.relu else y


def make_norm(kind: str, dtype: Dtype, name: str, zero_init: bool = False, impl: str = "flax",
              relu: bool = False) -> nn.Module:
    """A norm layer of ``kind`` ("group" | "frozen_bn") named ``name``, followed by a ReLU
    if ``relu``; ``impl`` ("flax" | "fused") computes GroupNorm (see the module docstring)."""
    if impl not in NORM_IMPLS:
        raise ValueError(f"norm_impl must be one of {NORM_IMPLS}, got {impl!r}")
    if kind == "group":
        scale_init = nn.initializers.zeros if zero_init else nn.initializers.ones
        return _GroupNorm(dtype=dtype, scale_init=scale_init, impl=impl, relu=relu, name=name)
    if kind == "frozen_bn":
        return FrozenBatchNorm(dtype=dtype, relu=relu, name=name)
    raise ValueError(f"norm must be 'group' or 'frozen_bn', got {kind!r}")


class _GroupNorm(nn.Module):
    """GroupNorm whose group count adapts to the input width (see :func:`group_count`);
    its parameters live in the submodule ``gn`` whichever ``impl`` computes it."""

    dtype: Dtype = jnp.float32
    scale_init: Any = nn.initializers.ones
    impl: str = "flax"
    relu: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        groups = group_count(x.shape[-1])
        with jax.named_scope("group_norm"):      # one name in profiles (eval.profile_summary)
            if self.impl == "fused":
                return fused_norm.GroupNorm(groups, 1e-5, self.relu, self.dtype, jnp.float32,
                                            self.scale_init, name="gn")(x)
            y = nn.GroupNorm(num_groups=groups, epsilon=1e-5, dtype=self.dtype, param_dtype=jnp.float32,
                             scale_init=self.scale_init, name="gn")(x)
            return nn.relu(y) if self.relu else y


def conv(features: int, kernel: int, stride: int = 1, dtype: Dtype = jnp.float32,
         name: str | None = None, use_bias: bool = False) -> nn.Conv:
    """Conv with torchvision's symmetric padding ``kernel // 2`` and He (fan-out) init."""
    p = kernel // 2
    return nn.Conv(features, (kernel, kernel), (stride, stride), padding=((p, p), (p, p)),
                   use_bias=use_bias, dtype=dtype, param_dtype=jnp.float32,
                   kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
                   name=name)


class BasicBlock(nn.Module):
    """Two 3x3 convs (ResNet-18/34). Output channels = ``width``."""

    width: int
    stride: int = 1
    norm: str = "group"
    dtype: Dtype = jnp.float32
    norm_impl: str = "flax"
    expansion = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        norm = lambda name, **kw: make_norm(self.norm, self.dtype, name, impl=self.norm_impl, **kw)
        y = conv(self.width, 3, self.stride, self.dtype, "conv1")(x)
        y = norm("bn1", relu=True)(y)
        y = conv(self.width, 3, 1, self.dtype, "conv2")(y)
        y = norm("bn2", zero_init=True)(y)
        return nn.relu(y + _shortcut(x, self.width, self.stride, norm, self.dtype))


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride here, v1.5) -> 1x1 (ResNet-50+). Output = ``4 * width``."""

    width: int
    stride: int = 1
    norm: str = "group"
    dtype: Dtype = jnp.float32
    norm_impl: str = "flax"
    expansion = 4

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        norm = lambda name, **kw: make_norm(self.norm, self.dtype, name, impl=self.norm_impl, **kw)
        y = conv(self.width, 1, 1, self.dtype, "conv1")(x)
        y = norm("bn1", relu=True)(y)
        y = conv(self.width, 3, self.stride, self.dtype, "conv2")(y)
        y = norm("bn2", relu=True)(y)
        y = conv(self.width * 4, 1, 1, self.dtype, "conv3")(y)
        y = norm("bn3", zero_init=True)(y)
        return nn.relu(y + _shortcut(x, self.width * 4, self.stride, norm, self.dtype))


def _shortcut(x: jax.Array, out: int, stride: int, norm, dtype: Dtype) -> jax.Array:
    """Identity, or 1x1 conv + norm where the shape changes (a call inside a compact
    parent, so the layers are that block's ``downsample_conv``/``downsample_bn``);
    ``norm(name)`` makes the block's norm layer."""
    if x.shape[-1] == out and stride == 1:
        return x
    y = conv(out, 1, stride, dtype, "downsample_conv")(x)
    return norm("downsample_bn")(y)


class ResNet(nn.Module):
    """ResNet trunk: ``[B, H, W, 3]`` (already normalised) -> ``{"C2".."C5"}``.

    C_l has stride ``2**l``: with H, W divisible by 32, ``[B, H / 2**l, W / 2**l, c_l]``.
    """

    stage_sizes: Sequence[int]
    block: str = "bottleneck"          # "bottleneck" | "basic"
    widths: Sequence[int] = (64, 128, 256, 512)
    stem_width: int = 64
    norm: str = "group"
    dtype: Dtype = jnp.float32
    freeze_at: int = 0    # 0: all trainable; 1: stem frozen; k: stem + layer1..layer{k-1} frozen
    norm_impl: str = "flax"

    @nn.compact
    def __call__(self, x: jax.Array) -> dict[str, jax.Array]:
        block_cls = {"bottleneck": Bottleneck, "basic": BasicBlock}[self.block]
        x = conv(self.stem_width, 7, 2, self.dtype, "conv1")(x.astype(self.dtype))
        x = make_norm(self.norm, self.dtype, "bn1", impl=self.norm_impl, relu=True)(x)
        x = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        if self.freeze_at >= 1:
            x = jax.lax.stop_gradient(x)   # no gradient -> XLA drops the frozen backward
        feats = {}
        for s, (n, w) in enumerate(zip(self.stage_sizes, self.widths)):
            for i in range(n):
                stride = 2 if (s > 0 and i == 0) else 1
                x = block_cls(w, stride, self.norm, self.dtype, self.norm_impl, name=f"layer{s + 1}_block{i}")(x)
            if s + 2 <= self.freeze_at:
                x = jax.lax.stop_gradient(x)
            feats[f"C{s + 2}"] = x
        return feats


def out_channels(block: str, widths: Sequence[int]) -> tuple[int, ...]:
    """Channels of C2..C5 for a trunk."""
    return tuple(w * (4 if block == "bottleneck" else 1) for w in widths)


BACKBONES: dict[str, dict[str, Any]] = {
    "resnet50": dict(stage_sizes=(3, 4, 6, 3), block="bottleneck"),
    "resnet18": dict(stage_sizes=(2, 2, 2, 2), block="basic"),
    "resnet_tiny": dict(stage_sizes=(1, 1, 1, 1), block="basic", widths=(8, 16, 32, 64), stem_width=8),
}


def build_resnet(name: str, norm: str = "group", dtype: Dtype = jnp.float32,
                 module_name: str | None = "backbone", freeze_at: int = 0, norm_impl: str = "flax") -> ResNet:
    """One of :data:`BACKBONES` by ``name``. ``freeze_at`` as in :class:`ResNet`
    (torchvision's detection default with pretrained weights is 2: stem + layer1);
    ``norm_impl`` as in the module docstring."""
    if name not in BACKBONES:
        raise ValueError(f"backbone must be one of {sorted(BACKBONES)}, got {name!r}")
    if not 0 <= freeze_at <= 5:
        raise ValueError(f"freeze_at must be in 0..5, got {freeze_at}")
    if norm_impl not in NORM_IMPLS:
        raise ValueError(f"norm_impl must be one of {NORM_IMPLS}, got {norm_impl!r}")
    return ResNet(**BACKBONES[name], norm=norm, dtype=dtype, freeze_at=freeze_at, norm_impl=norm_impl,
                  name=module_name)


def backbone_channels(name: str) -> tuple[int, ...]:
    """C2..C5 channel counts of backbone ``name``."""
    spec = BACKBONES[name]
    return out_channels(spec["block"], spec.get("widths", (64, 128, 256, 512)))

