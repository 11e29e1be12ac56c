"""Detection losses. All return float32 scalars and are safe (finite, zero) when a
term has nothing to average over; every mean divides by ``max(count, 1)``.

Box-type losses are smooth-L1 (beta = 1, Matterport / GSMR-CNN) averaged over the
elements of the contributing rows.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from jaxtog.geometry import wrap_angle


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    """Elementwise smooth-L1 (Huber / beta)."""
    a = jnp.abs(x)
    return jnp.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


def _masked_mean(values: jax.Array, weight: jax.Array) -> jax.Array:
    """Sum of ``values * weight`` over everything / max(sum(weight), 1)."""
    w = weight.astype(jnp.float32)
    return jnp.sum(values * w) / jnp.maximum(jnp.sum(w), 1.0)


def binary_logistic_loss(logits: jax.Array, labels: jax.Array, weight: jax.Array) -> jax.Array:
    """Mean BCE over rows with ``weight``: ``logits [...]``, ``labels [...]`` in {0, 1}."""
    l = optax.sigmoid_binary_cross_entropy(logits.astype(jnp.float32), labels.astype(jnp.float32))
    return _masked_mean(l, weight)


def softmax_loss(logits: jax.Array, labels: jax.Array, weight: jax.Array) -> jax.Array:
    """Mean softmax cross-entropy: ``logits [..., K]``, integer ``labels [...]``."""
    l = optax.softmax_cross_entropy_with_integer_labels(logits.astype(jnp.float32), labels)
    return _masked_mean(l, weight)


def box_regression_loss(pred: jax.Array, target: jax.Array, weight: jax.Array) -> jax.Array:
    """Smooth-L1 of ``pred [..., 4]`` vs ``target [..., 4]``, mean over the elements of
    rows with ``weight [...]`` (positives)."""
    w = weight.astype(jnp.float32)
    diff = jnp.where(w[..., None] > 0, pred.astype(jnp.float32) - target, 0.0)
    l = jnp.sum(smooth_l1(diff), axis=-1)
    return jnp.sum(l * w) / jnp.maximum(jnp.sum(w) * pred.shape[-1], 1.0)


@jax.named_scope("mask_loss")   # names its ops in profiles (eval.profile_summary)
def mask_loss(logits: jax.Array, targets: jax.Array, weight: jax.Array) -> jax.Array:
    """Per-pixel BCE, mean over pixels of rows with ``weight``:
    ``logits [P, M, M]``, ``targets [P, M, M]``, ``weight [P]``."""
    l = optax.sigmoid_binary_cross_entropy(logits.astype(jnp.float32), targets)
    l = jnp.mean(l, axis=(-2, -1))
    return _masked_mean(l, weight)


def grasp_distance(pred: jax.Array, gt: jax.Array) -> jax.Array:
    """GSMR-CNN's closeness of RoI-normalised grasps:
    ``|dx| + |dy| + |((dtheta + pi/2) mod pi) - pi/2|``; ``pred [..., 5]`` broadcast
    against ``gt [..., 5]`` -> ``[...]``."""
    d = pred - gt
    return jnp.abs(d[..., 0]) + jnp.abs(d[..., 1]) + jnp.abs(wrap_angle(d[..., 4]))


def closest_grasp(pred: jax.Array, gt: jax.Array, gt_valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The GT grasp closest to each prediction; padded slots can never be chosen.

    ``pred [P, 5]``, ``gt [P, G, 5]``, ``gt_valid [P, G]`` -> ``chosen [P, 5]`` and
    ``index [P] int32`` (0 where a row has no valid grasp; mask those rows out).
    """
    d = grasp_distance(jax.lax.stop_gradient(pred)[:, None, :], gt)
    d = jnp.where(gt_valid, d, jnp.inf)
    idx = jnp.argmin(d, axis=1).astype(jnp.int32)
    chosen = jnp.take_along_axis(gt, idx[:, None, None], axis=1)[:, 0]
    return chosen, idx


@jax.named_scope("grasp_loss")   # names its ops in profiles (eval.profile_summary)
def grasp_loss(pred: jax.Array, gt: jax.Array, gt_valid: jax.Array, weight: jax.Array) -> jax.Array:
    """Smooth-L1 against the closest GT grasp, theta error wrapped onto [-pi/2, pi/2).

    ``pred [P, 5]`` RoI-normalised codes, ``gt [P, G, 5]`` encoded GT, ``gt_valid [P, G]``,
    ``weight [P]`` (positives). Rows without a valid grasp never contribute. Mean over
    the 5 elements of contributing rows.
    """
    chosen, _ = closest_grasp(pred, gt, gt_valid)
    w = weight.astype(jnp.float32) * jnp.any(gt_valid, axis=1)
    d = pred.astype(jnp.float32) - chosen
    d = jnp.concatenate([d[:, :4], wrap_angle(d[:, 4:5])], axis=1)
    d = jnp.where(w[:, None] > 0, d, 0.0)
    l = jnp.sum(smooth_l1(d), axis=1)
    return jnp.sum(l * w) / jnp.maximum(jnp.sum(w) * 5.0, 1.0)

