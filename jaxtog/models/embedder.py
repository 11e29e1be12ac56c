"""The object matcher's embedding network and triplet losses (N-net as OS-TOG uses it).

Embedder: a ResNet trunk (ResNet-50 as in OS-TOG; ResNet-18 / tiny for quick runs) ->
global average pool of C5 -> optional linear projection -> L2-normalised embedding
(2048-d for ResNet-50 without projection, as the reference). Inputs are magnified segments
(:mod:`jaxtog.data.segments`) as RGB in [0, 255] (uint8 or float), normalised inside with
ImageNet statistics, like the reference's torchvision transforms.

Losses, all on L2 (not squared) distances as OS-TOG's ``F.pairwise_distance`` +
``MarginRankingLoss``: ``max(0, d(a, p) - d(a, n) + margin)``:

* :func:`batch_all_triplet_loss`: every valid (anchor, positive, negative) of a p x k
  batch (:mod:`jaxtog.data.balanced`), or with ``semi_hard=True`` one mined negative per
  (anchor, positive) pair (:func:`semi_hard_negatives`).
* :func:`reference_triplet_loss`: N-net's form -- the anchor of a query is the nearest
  reference image of its class ("multi-product" anchors: several references per
  object, the nearest used), positives the query, negatives the other-class queries.
  With a frozen reference stream (N-net's two-stream option) the references are embedded
  by a fixed copy of the parameters.

Everything here is jittable: fixed shapes, validity masks, no Python control flow on
values.

A trained matcher (a ``python -m train.matcher`` workdir) is loaded with
:func:`load_embedder` ``(workdir, level="C5") -> (Embedder, variables)``; its ``model``
config section becomes an Embedder with :func:`embedder_from_config`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_EPS = 1e-12


def normalise_rgb(x: jax.Array, dtype: Dtype = jnp.float32) -> jax.Array:
    """``[..., 3]`` RGB in [0, 255] -> ImageNet-normalised ``dtype``."""
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32) * 255.0
    std = jnp.asarray(IMAGENET_STD, jnp.float32) * 255.0
    return ((x.astype(jnp.float32) - mean) / std).astype(dtype)


def l2_normalise(x: jax.Array, axis: int = -1) -> jax.Array:
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, axis=axis, keepdims=True), _EPS))


class Embedder(nn.Module):
    """Segments -> L2-normalised embeddings.

    Attributes:
      trunk: a name of :data:`jaxtog.models.resnet.BACKBONES` ("resnet50", "resnet18",
        "resnet_tiny").
      embed_dim: width of a linear projection after pooling; None keeps the trunk's
        channels (2048 for ResNet-50).
      norm: the trunk's norm ("group" trains from scratch; "frozen_bn" for imported weights).
      level: the trunk feature map that is pooled and that :meth:`features` returns.
      dtype: compute dtype of the trunk (bfloat16 on GPUs); embeddings are float32.
      trunk_module: a custom trunk (``x -> {level: [B, h, w, C]}``), overriding ``trunk``.
    """

    trunk: str = "resnet50"
    embed_dim: int | None = None
    norm: str = "group"
    level: str = "C5"
    dtype: Dtype = jnp.float32
    trunk_module: nn.Module | None = None

    def setup(self):
        if self.trunk_module is None:
            from jaxtog.models.resnet import build_resnet
            self.backbone = build_resnet(self.trunk, norm=self.norm, dtype=self.dtype, module_name=None)
        # LeCun scale with a plain (not truncated) normal: same variance, cheaper to compile
        init = nn.initializers.variance_scaling(1.0, "fan_in", "normal")
        self.project = (nn.Dense(self.embed_dim, dtype=jnp.float32, kernel_init=init, name="project")
                        if self.embed_dim else None)

    def features(self, x: jax.Array) -> jax.Array:
        """``[B, H, W, 3]`` RGB in [0, 255] -> ``[B, h, w, C]`` float32 dense feature map."""
        trunk = self.trunk_module if self.trunk_module is not None else self.backbone
        feats = trunk(normalise_rgb(x, self.dtype))
        if self.level not in feats:
            raise ValueError(f"trunk gives {sorted(feats)}, not level {self.level!r}")
        return feats[self.level].astype(jnp.float32)

    def __call__(self, x: jax.Array) -> jax.Array:
        """``[B, H, W, 3]`` RGB in [0, 255] -> ``[B, D]`` float32, unit L2 norm."""
        z = jnp.mean(self.features(x), axis=(1, 2))
        if self.project is not None:
            z = self.project(z)
        return l2_normalise(z)


# ----------------------------------------------------------------------------- configs, workdirs
# The variable collection of the frozen reference stream (train.matcher's two-stream
# option): training state only, never part of the model's own variables.
REFERENCE_COLLECTION = "reference"
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def embedder_from_config(model: Mapping[str, Any], level: str = "C5") -> Embedder:
    """An Embedder from a matcher config's ``model`` section (``trunk``, ``embed_dim``,
    ``norm``, ``dtype`` "float32" | "bfloat16"), pooling / returning ``level``."""
    dtype = model.get("dtype", "float32")
    if dtype not in DTYPES:
        raise ValueError(f"model.dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    if "trunk" not in model:
        raise ValueError(f"model section needs 'trunk', got keys {sorted(model)}")
    return Embedder(trunk=model["trunk"], embed_dim=model.get("embed_dim"), norm=model.get("norm", "group"),
                    level=level, dtype=DTYPES[dtype])


def load_embedder(workdir: str | Path, level: str = "C5") -> tuple[Embedder, dict[str, Any]]:
    """``(Embedder at level, variables)`` of a ``python -m train.matcher`` workdir: its
    ``config.json`` model section and its latest readable checkpoint, the frozen
    reference stream left out. Errors name the file (:mod:`jaxtog.workdir`)."""
    from jaxtog import workdir as workdirs
    config = workdirs.read_config(workdir)
    section = config.get("model")
    if not isinstance(section, Mapping):
        raise workdirs.WorkdirError(f"{workdirs.config_path(workdir)}: no 'model' section; is {workdir} "
                                    "a python -m train.matcher workdir?")
    try:
        model = embedder_from_config(section, level)
    except ValueError as e:
        raise workdirs.WorkdirError(f"{workdirs.config_path(workdir)}: {e}") from None
    variables, _ = workdirs.restore_variables(workdir)
    return model, {k: v for k, v in variables.items() if k != REFERENCE_COLLECTION}


# ----------------------------------------------------------------------------- distances
def pairwise_distances(a: jax.Array, b: jax.Array) -> jax.Array:
    """``[N, D]``, ``[M, D]`` -> ``[N, M]`` L2 distances (gradient-safe at 0)."""
    d2 = (jnp.sum(a * a, -1)[:, None] + jnp.sum(b * b, -1)[None, :] - 2.0 * a @ b.T)
    d2 = jnp.maximum(d2, 0.0)
    # sqrt'(0) is infinite: route zero distances through a constant so their gradient is 0
    safe = jnp.where(d2 > _EPS, d2, 1.0)
    return jnp.where(d2 > _EPS, jnp.sqrt(safe), 0.0)


def _label_masks(labels: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Same-label-different-index and different-label masks over valid pairs: ``[B, B]``."""
    same = labels[:, None] == labels[None, :]
    both = valid[:, None] & valid[None, :]
    eye = jnp.eye(labels.shape[0], dtype=bool)
    return same & ~eye & both, ~same & both


# ----------------------------------------------------------------------------- mining
def semi_hard_negatives(d_ap: jax.Array, d_an: jax.Array, neg_mask: jax.Array) -> jax.Array:
    """FaceNet's semi-hard negative per (anchor, positive) pair: ``[A, P] int32``.

    For anchor a and positive p: the negative n (``neg_mask[a, n]``) with the smallest
    ``d(a, n)`` among those farther than the positive (``d(a, n) > d(a, p)``); if no
    negative is farther, the farthest negative (the tf-addons ``triplet_semihard_loss``
    rule). -1 where the anchor has no negative at all.

    Args:
      d_ap: ``[A, P]`` anchor-positive distances.
      d_an: ``[A, N]`` anchor-negative distances.
      neg_mask: ``[A, N]`` bool, valid negatives per anchor.
    """
    farther = neg_mask[:, None, :] & (d_an[:, None, :] > d_ap[:, :, None])        # [A, P, N]
    nearest_farther = jnp.argmin(jnp.where(farther, d_an[:, None, :], jnp.inf), axis=-1)
    farthest = jnp.argmax(jnp.where(neg_mask, d_an, -jnp.inf), axis=-1)          # [A]
    idx = jnp.where(farther.any(-1), nearest_farther, farthest[:, None])
    return jnp.where(neg_mask.any(-1)[:, None], idx, -1).astype(jnp.int32)


# ----------------------------------------------------------------------------- losses
def triplet_loss_from_distances(d_ap: jax.Array, d_an: jax.Array, pos_mask: jax.Array,
                                neg_mask: jax.Array, margin: float = 0.2, semi_hard: bool = False,
                                reduction: str = "all") -> tuple[jax.Array, dict[str, jax.Array]]:
    """Margin-ranking triplet loss ``max(0, d_ap - d_an + margin)`` from distances.

    Args:
      d_ap: ``[A, P]`` anchor-positive distances; ``pos_mask [A, P]`` bool valid pairs.
      d_an: ``[A, N]`` anchor-negative distances; ``neg_mask [A, N]`` bool valid negatives.
      margin: alpha (0.2 in OS-TOG).
      semi_hard: one negative per (a, p) from :func:`semi_hard_negatives` instead of all.
      reduction: "all" = mean over every valid triplet (``MarginRankingLoss`` mean);
        "active" = mean over triplets with a positive loss (batch-all of Hermans et al.).

    Returns:
      ``(loss scalar, aux)`` with ``num_triplets``, ``active_fraction`` and
      ``triplet_accuracy`` (share of valid triplets with ``d_an > d_ap``).
    """
    if reduction not in ("all", "active"):
        raise ValueError(f"reduction must be 'all' or 'active', got {reduction!r}")
    if semi_hard:
        idx = semi_hard_negatives(d_ap, d_an, neg_mask)                           # [A, P]
        d_n = jnp.take_along_axis(d_an, jnp.maximum(idx, 0), axis=1)              # [A, P]
        per = jax.nn.relu(d_ap - d_n + margin)
        mask = pos_mask & (idx >= 0)
        correct = d_n > d_ap
    else:
        per = jax.nn.relu(d_ap[:, :, None] - d_an[:, None, :] + margin)           # [A, P, N]
        mask = pos_mask[:, :, None] & neg_mask[:, None, :]
        correct = d_an[:, None, :] > d_ap[:, :, None]
    maskf = mask.astype(jnp.float32)
    per = per * maskf
    n = maskf.sum()
    active = (per > 0).astype(jnp.float32)
    denom = n if reduction == "all" else active.sum()
    loss = per.sum() / jnp.maximum(denom, 1.0)
    aux = {"num_triplets": n, "active_fraction": active.sum() / jnp.maximum(n, 1.0),
           "triplet_accuracy": (correct & mask).sum() / jnp.maximum(n, 1.0)}
    return loss, aux


def batch_all_triplet_loss(emb: jax.Array, labels: jax.Array, valid: jax.Array | None = None,
                           margin: float = 0.2, semi_hard: bool = False,
                           reduction: str = "all") -> tuple[jax.Array, dict[str, jax.Array]]:
    """Triplet loss over a batch: anchors, positives and negatives all from ``emb``.

    Args:
      emb: ``[B, D]`` embeddings; ``labels [B]`` int; ``valid [B]`` bool (padding off).
      Others as :func:`triplet_loss_from_distances`.
    """
    valid = jnp.ones(labels.shape, bool) if valid is None else valid
    d = pairwise_distances(emb, emb)
    pos, neg = _label_masks(labels, valid)
    return triplet_loss_from_distances(d, d, pos, neg, margin, semi_hard, reduction)


def nearest_same_label(query: jax.Array, query_labels: jax.Array, refs: jax.Array, ref_labels: jax.Array,
                       ref_valid: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Index of each query's nearest valid reference of its own label: ``([Q] int32, [Q] bool found)``."""
    ref_valid = jnp.ones(ref_labels.shape, bool) if ref_valid is None else ref_valid
    d = pairwise_distances(query, refs)
    ok = (query_labels[:, None] == ref_labels[None, :]) & ref_valid[None, :]
    idx = jnp.argmin(jnp.where(ok, jax.lax.stop_gradient(d), jnp.inf), axis=1)
    return idx.astype(jnp.int32), ok.any(axis=1)


def reference_triplet_loss(query: jax.Array, query_labels: jax.Array, refs: jax.Array,
                           ref_labels: jax.Array, query_valid: jax.Array | None = None,
                           ref_valid: jax.Array | None = None, margin: float = 0.2,
                           semi_hard: bool = False,
                           reduction: str = "all") -> tuple[jax.Array, dict[str, jax.Array]]:
    """N-net's triplets: anchor = nearest same-class reference, positive = the query,
    negatives = queries of other classes.

    Args:
      query: ``[B, D]`` query embeddings, ``query_labels [B]``, ``query_valid [B]``.
      refs: ``[R, D]`` reference embeddings (several per class allowed),
        ``ref_labels [R]``, ``ref_valid [R]``. Pass frozen-stream embeddings through
        ``jax.lax.stop_gradient`` (or compute them from non-trained parameters).
    """
    query_valid = jnp.ones(query_labels.shape, bool) if query_valid is None else query_valid
    idx, found = nearest_same_label(query, query_labels, refs, ref_labels, ref_valid)
    anchors = refs[idx]                                                           # [B, D]
    d_ap = jnp.sqrt(jnp.maximum(jnp.sum((anchors - query) ** 2, -1), _EPS))[:, None]
    d_an = pairwise_distances(anchors, query)                                     # [B, B]
    pos = (query_valid & found)[:, None]
    neg = (query_labels[:, None] != query_labels[None, :]) & query_valid[None, :] & pos
    return triplet_loss_from_distances(d_ap, d_an, pos, neg, margin, semi_hard, reduction)
