"""What every dense descriptor extractor shares: the protocol, the registry, mask cells.

:mod:`jaxtog.models.extractors` builds extractors by name (``make_extractor``) and
imports every implementation so that each registers itself; an implementation
(:mod:`jaxtog.models.classical_features`, ...) imports :func:`register` and the helpers
from here, never from ``extractors``, so no two files import each other.
"""
from __future__ import annotations

from typing import Callable, Protocol

import jax.numpy as jnp
import numpy as np

_REGISTRY: dict[str, Callable[..., "Extractor"]] = {}


class Extractor(Protocol):
    name: str
    size: int      # side S the crops are resized to
    stride: int    # pixels per descriptor cell at size S

    def describe(self, images: np.ndarray, masks: np.ndarray, flip: bool = False
                 ) -> tuple[jnp.ndarray, jnp.ndarray]: ...
    def __call__(self, images: np.ndarray, masks: np.ndarray) -> jnp.ndarray: ...
    def saliency(self, images: np.ndarray) -> jnp.ndarray | None: ...


def register(name: str):
    def deco(factory):
        _REGISTRY[name] = factory
        return factory
    return deco


def extractor_names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def resize_masks(masks: jnp.ndarray, g: int) -> jnp.ndarray:
    """``[B, S, S] bool -> [B, g, g] bool``: cell is object where most of it is."""
    b, s, _ = masks.shape
    f = s // g
    return masks.astype(jnp.float32).reshape(b, g, f, g, f).mean((2, 4)) >= 0.5
