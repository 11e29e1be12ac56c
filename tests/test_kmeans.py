"""Cosine k-means: recovers separable clusters in padded, batched point sets."""
import jax
import numpy as np
import pytest

from jaxtog.models.kmeans import cosine_kmeans

N, D, K = 96, 8, 3


@pytest.fixture(scope="module")
def toy():
    """Two padded sets of unit points around 3 orthogonal directions (set 1 has 60 valid)."""
    rng = np.random.default_rng(0)
    dirs = np.eye(D, dtype=np.float32)[[0, 3, 5]]
    true = rng.integers(0, K, (2, N))
    x = dirs[true] + 0.15 * rng.standard_normal((2, N, D)).astype(np.float32)
    valid = np.ones((2, N), bool)
    valid[1, 60:] = False
    x[1, 60:] = 100.0 * rng.standard_normal((N - 60, D))         # padding: garbage
    return x, valid, true, dirs


@pytest.mark.parametrize("max_points", [None, 64])
def test_recovers_separable_clusters(toy, max_points):
    x, valid, true, dirs = toy
    cents, labels, cvalid = map(np.asarray, cosine_kmeans(jax.random.PRNGKey(1), x, valid, k=K,
                                                          max_points=max_points))
    assert cents.shape == (2, K, D) and labels.shape == (2, N)
    np.testing.assert_allclose(np.linalg.norm(cents, axis=-1), 1.0, atol=1e-5)
    assert cvalid.all()
    for b in range(2):
        v = valid[b]
        # Each true cluster is one predicted label and vice versa (a permutation).
        pairs = {(t, p) for t, p in zip(true[b][v], labels[b][v])}
        assert len(pairs) == K
        # Every centroid is within a few degrees of one true direction.
        cos = cents[b] @ dirs.T
        assert np.all(cos.max(1) > 0.98)
        assert sorted(cos.argmax(1)) == [0, 1, 2]
    assert np.all(labels[1, 60:] == -1)                        # padding is unlabelled


def test_fewer_distinct_points_than_k_marks_clusters_invalid():
    x = np.zeros((1, 10, 4), np.float32)
    x[0, :5, 0] = 1.0
    x[0, 5:, 1] = 1.0                                          # only 2 distinct points
    cents, labels, cvalid = cosine_kmeans(jax.random.PRNGKey(0), x, np.ones((1, 10), bool), k=4)
    assert int(np.asarray(cvalid).sum()) == 2
    lab = np.asarray(labels)[0]
    assert len(set(lab[:5])) == 1 and len(set(lab[5:])) == 1 and lab[0] != lab[5]


def test_tolerance_stops_at_the_same_fixed_point(toy):
    """With tol > 0 the loop stops once centroids no longer move; on separable data that
    is Lloyd's fixed point, the same as running every iteration."""
    x, valid, _, _ = toy
    key = jax.random.PRNGKey(3)
    full = [np.asarray(a) for a in cosine_kmeans(key, x, valid, k=K, iters=300)]
    early = [np.asarray(a) for a in cosine_kmeans(key, x, valid, k=K, iters=300, tol=1e-4)]
    np.testing.assert_allclose(early[0], full[0], atol=1e-3)
    np.testing.assert_array_equal(early[1], full[1])
    # One iteration is not yet converged from k-means++ seeds: tol does not stop before it moves.
    one = np.asarray(cosine_kmeans(key, x, valid, k=K, iters=1, tol=1e-4)[0])
    zero = np.asarray(cosine_kmeans(key, x, valid, k=K, iters=0)[0])
    assert np.abs(one - zero).max() > 1e-3


def test_random_init_draws_distinct_valid_points_in_one_step(toy):
    """AffCorrs' seeding (random data points) draws k distinct valid points: never padding,
    never one point twice while enough valid points exist."""
    from jaxtog.models.kmeans import _random_init
    x, valid, _, _ = toy
    for seed in range(5):
        for b in range(2):
            seeds = np.asarray(_random_init(jax.random.PRNGKey(seed), x[b], valid[b], 8))
            rows = [int(np.flatnonzero((x[b] == s).all(1))[0]) for s in seeds]
            assert all(valid[b][r] for r in rows) and len(set(rows)) == 8
    # Sets with fewer valid points than k repeat them; the repeats end invalid clusters.
    few = np.zeros((1, 10, 4), np.float32)
    few[0, :, 0] = 1.0
    few[0, 1, :2] = (0.0, 1.0)
    v = np.zeros((1, 10), bool)
    v[0, :2] = True
    cents, labels, cvalid = map(np.asarray, cosine_kmeans(jax.random.PRNGKey(0), few, v, k=4, init="random"))
    assert int(cvalid.sum()) == 2 and labels[0, 0] != labels[0, 1] and (labels[0, 2:] == -1).all()


def test_random_init_converges_and_unknown_init_is_refused(toy):
    x, valid, _, _ = toy
    cents, labels, cvalid = map(np.asarray, cosine_kmeans(jax.random.PRNGKey(1), x, valid, k=K, iters=50,
                                                          init="random"))
    np.testing.assert_allclose(np.linalg.norm(cents[cvalid], axis=-1), 1.0, atol=1e-5)
    assert (labels[valid] >= 0).all() and (labels[~valid] == -1).all()
    # A fixed point of Lloyd's step: one more step moves no centroid.
    again = np.asarray(cosine_kmeans(jax.random.PRNGKey(1), x, valid, k=K, iters=51, init="random")[0])
    np.testing.assert_allclose(again, cents, atol=1e-5)
    with pytest.raises(ValueError, match="init"):
        cosine_kmeans(jax.random.PRNGKey(1), x, valid, k=K, init="kmeans++")


@pytest.mark.parametrize("iters", [1, 2, 5, 300])
def test_loop_rounds_of_several_steps_change_no_bit(monkeypatch, iters):
    """The seeding loop unrolled and the Lloyd loop run several gated steps a round (fewer
    GPU loop rounds): the same centroids and labels, bit for bit, as one step a round, also
    where the iteration budget ends inside a round and on data that needs many iterations."""
    from jaxtog.models import kmeans as km
    rng = np.random.default_rng(1)
    x = rng.standard_normal((200, 16)).astype(np.float32)
    valid = rng.random(200) < 0.7
    key = jax.random.PRNGKey(5)

    def run():
        return [np.asarray(a) for a in km._kmeans_one(key, x, valid, 12, iters, 128, 1e-6)]

    rounds = run()
    monkeypatch.setattr(km, "SEED_UNROLL", 1)
    monkeypatch.setattr(km, "LLOYD_STEPS_PER_ROUND", 1)
    single = run()
    assert km.SEED_UNROLL == 1
    for a, b in zip(rounds, single):
        np.testing.assert_array_equal(a, b)
