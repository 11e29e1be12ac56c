"""Cosine (spherical) k-means, jitted and batched over padded point sets.

AffCorrs clusters L2-normalised descriptors (faiss / fast-pytorch-kmeans on unit
vectors); here the same objective -- maximise the summed cosine similarity of points to
their centroid -- runs in JAX with at most ``iters`` Lloyd iterations (stopping early once
the summed squared centroid shift is at most ``tol``, as fast-pytorch-kmeans, AffCorrs'
k-means, does) so that a batch of point sets of one padded size compiles once. Point sets have different sizes: ``valid``
marks the real points, and a cluster that ends with no member is reported invalid.

Both loops take several steps a round (:data:`SEED_UNROLL`, :data:`LLOYD_STEPS_PER_ROUND`):
on a GPU a loop round costs launches and, for the Lloyd loop, a read-back of its
condition, and OS-TOG's transfer runs two k-means with 79 seeding steps each per scene.
The results are the same bits as one step a round (``tests/test_kmeans.py``).
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

_TINY = 1e-12
# Loop steps per round of the two loops: k-means++'s k - 1 seeding steps and the Lloyd
# iterations (those stop early, so extra steps in a round are gated off and change nothing).
SEED_UNROLL = 4
LLOYD_STEPS_PER_ROUND = 4


def l2_normalize(x: jnp.ndarray, axis: int = -1) -> jnp.ndarray:
    """``x / |x|`` along ``axis`` (zero vectors stay zero)."""
    return x / jnp.maximum(jnp.linalg.norm(x, axis=axis, keepdims=True), _TINY)


def _plus_plus_init(key: jax.Array, x: jnp.ndarray, valid: jnp.ndarray, k: int) -> jnp.ndarray:
    """k-means++ seeding on the cosine distance ``1 - cos``: ``[N, D] -> [K, D]``.

    Once every remaining valid point coincides with a chosen seed (fewer distinct points
    than ``k``), seeds repeat; repeated centroids win no points and end invalid.
    """
    keys = jax.random.split(key, k)
    uniform = jnp.where(valid, 0.0, -jnp.inf)
    first = jax.random.categorical(keys[0], uniform)
    cents = jnp.zeros((k, x.shape[1]), x.dtype).at[0].set(x[first])
    best = x @ x[first]                                    # [N] best cosine to a seed so far

    def body(i, carry):
        cents, best = carry
        d2 = jnp.square(jnp.clip(1.0 - best, 0.0, 2.0)) * valid
        logits = jnp.where(d2 > 0, jnp.log(jnp.maximum(d2, _TINY)), -jnp.inf)
        # No distance left (all points seeded): fall back to a uniform valid pick.
        logits = jnp.where(jnp.any(d2 > 0), logits, uniform)
        j = jax.random.categorical(keys[i], logits)
        cents = cents.at[i].set(x[j])
        return cents, jnp.maximum(best, x @ x[j])

    # Unrolled by SEED_UNROLL: the same steps in the same order (same bits), but on a GPU
    # each loop round costs a launch and a condition read-back, and there are k - 1 rounds.
    cents, _ = jax.lax.fori_loop(1, k, body, (cents, best), unroll=SEED_UNROLL)
    return cents


def _compact(x: jnp.ndarray, valid: jnp.ndarray, n: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The first ``n`` valid points (stable order) and their validity: ``[N, D] -> [n, D]``."""
    order = jnp.argsort(~valid, stable=True)[:n]
    return x[order], valid[order]


def _random_init(key: jax.Array, x: jnp.ndarray, valid: jnp.ndarray, k: int) -> jnp.ndarray:
    """``k`` distinct valid points drawn uniformly: ``[N, D] -> [K, D]``. Random data points
    are fast-pytorch-kmeans' default seeding (``init_method="random"``), the k-means AffCorrs
    calls; here they are drawn without replacement.

    One Gumbel top-k, no loop: k-means++ takes ``k`` sequential steps, and each is a kernel
    launch on a GPU. With fewer than ``k`` valid points the draw repeats them; a repeated
    centroid loses every tie to its first copy, wins no points and ends invalid (as in
    :func:`_plus_plus_init`).
    """
    scores = jnp.where(valid, jax.random.gumbel(key, valid.shape), -jnp.inf)
    order = jnp.argsort(-scores)[:k]                      # valid points first, in draw order
    n = jnp.maximum(jnp.sum(valid), 1)
    return x[order[jnp.arange(k) % n]]


INITS = ("++", "random")


def _kmeans_one(key: jax.Array, x: jnp.ndarray, valid: jnp.ndarray, k: int, iters: int,
                max_points: int | None, tol: float, init: str = "++"):
    x = l2_normalize(x) * valid[:, None]
    full_x, full_valid = x, valid
    if max_points is not None and max_points < x.shape[0]:
        x, valid = _compact(x, valid, max_points)
    cents = (_plus_plus_init if init == "++" else _random_init)(key, x, valid, k)

    def assign(cents):
        sim = x @ cents.T                                  # [N, K]
        return jnp.argmax(sim, axis=1)

    def step(cents):
        labels = assign(cents)
        onehot = jax.nn.one_hot(labels, k, dtype=x.dtype) * valid[:, None]
        sums = onehot.T @ x                                # [K, D]
        counts = onehot.sum(0)
        # An emptied cluster keeps its previous centroid (it may win points back).
        return jnp.where(counts[:, None] > 0, l2_normalize(sums), cents)

    if tol <= 0:
        cents = jax.lax.fori_loop(0, iters, lambda _, c: step(c), cents)
    else:
        # Under vmap the loop runs until every set has converged; each step is gated on
        # its own set's condition, so a converged set's centroids are left alone.
        def going(i, shift):
            return (i < iters) & (shift > tol)

        def one(carry):
            # A step taken only while the loop would still run, so a round of several
            # steps ends where one step a round would (same iterations, same bits).
            i, c, shift = carry
            on = going(i, shift)
            new = step(c)
            return (i + on.astype(i.dtype), jnp.where(on, new, c),
                    jnp.where(on, jnp.sum(jnp.square(new - c)), shift))

        def body(carry):
            for _ in range(LLOYD_STEPS_PER_ROUND):
                carry = one(carry)
            return carry

        _, cents, _ = jax.lax.while_loop(lambda c: going(c[0], c[2]), body,
                                         (jnp.asarray(0, jnp.int32), cents, jnp.asarray(jnp.inf, x.dtype)))
    labels = jnp.argmax(full_x @ cents.T, axis=1)
    counts = (jax.nn.one_hot(labels, k, dtype=jnp.int32) * full_valid[:, None]).sum(0)
    return cents, jnp.where(full_valid, labels, -1), counts > 0


@partial(jax.jit, static_argnames=("k", "iters", "max_points", "tol", "init"))
def cosine_kmeans(key: jax.Array, x: jnp.ndarray, valid: jnp.ndarray, k: int,
                  iters: int = 20, max_points: int | None = None, tol: float = 0.0, init: str = "++"
                  ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Spherical k-means of a batch of padded point sets.

    Args:
      key: PRNG key (split per set).
      x: ``[B, N, D] float32`` points (normalised here).
      valid: ``[B, N] bool`` which points are real.
      k: number of clusters (static).
      iters: Lloyd iterations (static); the most run when ``tol > 0``.
      tol: stop once the summed squared shift of the centroids in one step is at most
        ``tol`` (fast-pytorch-kmeans' rule; its default 1e-4); 0 = always ``iters`` steps.
      max_points: if set, cluster only the first ``max_points`` valid points of each set
        (all of them when no set has more): padded sets of mostly invalid points cost
        ``max_points`` instead of ``N`` per iteration. Labels still cover all points.
      init: the seeding, ``"++"`` (k-means++ on the cosine distance, ``k`` sequential
        steps) or ``"random"`` (``k`` distinct valid points, one draw: AffCorrs').

    Returns:
      centroids ``[B, K, D]`` unit vectors, labels ``[B, N] int32`` (-1 on padding) and
      cluster_valid ``[B, K] bool`` (the cluster has at least one point).
    """
    if init not in INITS:
        raise ValueError(f"k-means init must be one of {INITS}, got {init!r}")
    keys = jax.random.split(key, x.shape[0])
    valid = valid.astype(bool)
    return jax.vmap(lambda kk, xx, vv: _kmeans_one(kk, xx, vv, k, iters, max_points, tol, init))(keys, x, valid)
