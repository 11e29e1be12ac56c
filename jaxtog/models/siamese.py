"""Siamese fusion of scene and target pyramids (Michaelis et al., Siamese Mask R-CNN).

The target image runs through the same backbone and FPN as the scene (the caller calls
one module twice). Per level: ``T = mean_{h,w}(target P_l)``, then
``concat[P_l, |P_l - T|]`` -> that level's own 1x1 conv (bias, no activation).
"""
from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxtog.models.fpn import LEVELS


def target_code(target: jax.Array) -> jax.Array:
    """``target [B, h, w, C]`` -> ``GAP(target) [B, 1, 1, C]`` float32: all that fusion
    uses of a target level, so a target can be embedded once and reused across scenes."""
    return jnp.mean(target.astype(jnp.float32), axis=(1, 2), keepdims=True)


def fuse_code(scene: jax.Array, code: jax.Array) -> jax.Array:
    """``scene [B, H, W, C]``, ``code [B or 1, 1, 1, C]`` (:func:`target_code`) ->
    ``[B, H, W, 2C]`` = ``concat[P, |P - code|]``."""
    t = code.astype(scene.dtype)
    return jnp.concatenate([scene, jnp.abs(scene - t)], axis=-1)


class SiameseFusion(nn.Module):
    """Fuses every level of ``levels``: ``{P_l}`` x ``{P_l}`` -> ``{P_l}`` of ``channels``."""

    channels: int = 384
    levels: Sequence[str] = LEVELS
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, scene: dict[str, jax.Array], target: dict[str, jax.Array] | None = None,
                 codes: dict[str, jax.Array] | None = None) -> dict[str, jax.Array]:
        """Either the target's pyramid (``target``) or its per-level :func:`target_code`
        (``codes``, e.g. embedded once for many scenes); the same result either way."""
        if (target is None) == (codes is None):
            raise ValueError("SiameseFusion needs exactly one of target (a pyramid) or codes")
        out = {}
        for l in self.levels:
            code = target_code(target[l]) if codes is None else codes[l]
            out[l] = nn.Conv(self.channels, (1, 1), dtype=self.dtype, param_dtype=jnp.float32,
                             name=f"fuse_{l}")(fuse_code(scene[l], code))
        return out
