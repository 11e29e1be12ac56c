"""Dense CRF: exact against a brute-force mean field, its bilateral weights equal to the
per-tap loop they replaced, and it sharpens a blurred mask."""
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.models.crf import CRFParams, bilateral_filter, bilateral_weights, dense_crf


def _brute_mean_field(unary, image, p: CRFParams):
    """pydensecrf's mean field with exact (untruncated) kernels, symmetric normalisation."""
    h, w, l = unary.shape
    ys, xs = np.mgrid[0:h, 0:w]
    pos = np.stack([ys.ravel(), xs.ravel()], 1).astype(np.float64)
    col = image.reshape(-1, 3).astype(np.float64)
    d2 = ((pos[:, None] - pos[None]) ** 2).sum(-1)
    c2 = ((col[:, None] - col[None]) ** 2).sum(-1)
    kg = np.exp(-d2 / (2 * p.gauss_sxy ** 2))
    kb = np.exp(-d2 / (2 * p.bilateral_sxy ** 2) - c2 / (2 * p.bilateral_srgb ** 2))
    kernels = []
    for k, wgt in ((kg, p.gauss_compat), (kb, p.bilateral_compat)):
        n = 1 / np.sqrt(k.sum(1))
        kernels.append(wgt * n[:, None] * k * n[None])
    u = unary.reshape(-1, l).astype(np.float64)
    q = np.exp(-u - (-u).max(1, keepdims=True)); q /= q.sum(1, keepdims=True)
    for _ in range(p.iters):
        logits = -u + sum(k @ q for k in kernels)
        q = np.exp(logits - logits.max(1, keepdims=True)); q /= q.sum(1, keepdims=True)
    return q.reshape(h, w, l)


@pytest.mark.parametrize("labels", [2, 3])
def test_matches_brute_force_when_window_covers_image(labels):
    rng = np.random.default_rng(0)
    h, w = 9, 11
    image = rng.integers(0, 255, (h, w, 3)).astype(np.float32)
    unary = rng.normal(0, 1, (h, w, labels)).astype(np.float32)
    # Window (radius 12) covers the image, so the bilateral term is exact; the Gaussian
    # is truncated at 4 sigma.
    p = CRFParams(gauss_sxy=1.0, gauss_compat=3.0, bilateral_sxy=4.0, bilateral_srgb=60.0,
                  bilateral_compat=2.0, iters=5, radius=12)
    ours = np.asarray(dense_crf(unary[None], image[None], p))[0]
    ref = _brute_mean_field(unary, image, p)
    np.testing.assert_allclose(ours, ref, atol=1e-4)


def _offsets(radius: int, dilation: int) -> list[tuple[int, int]]:
    return [(dy * dilation, dx * dilation)
            for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]


def _bilateral_weights_loop(image: jnp.ndarray, sxy: float, srgb: float, radius: int,
                           dilation: int = 1) -> jnp.ndarray:
    """The library's form before 2026-12-24: one loop step per tap (the oracle)."""
    b, h, w, _ = image.shape
    m = radius * dilation
    padded = jnp.pad(image, ((0, 0), (m, m), (m, m), (0, 0)))
    inside = jnp.pad(jnp.ones((b, h, w), image.dtype), ((0, 0), (m, m), (m, m)))
    offs = jnp.asarray(_offsets(radius, dilation), jnp.int32)

    def body(t, out):
        oy, ox = offs[t, 0], offs[t, 1]
        nb = jax.lax.dynamic_slice(padded, (0, m + oy, m + ox, 0), (b, h, w, 3))
        ok = jax.lax.dynamic_slice(inside, (0, m + oy, m + ox), (b, h, w))
        d2 = jnp.sum(jnp.square(image - nb), axis=-1) / (2.0 * srgb * srgb)
        s2 = (oy * oy + ox * ox).astype(jnp.float32) / (2.0 * sxy * sxy)
        return jax.lax.dynamic_update_index_in_dim(out, jnp.exp(-d2 - s2) * ok, t, axis=1)

    return jax.lax.fori_loop(0, offs.shape[0], body, jnp.zeros((b, offs.shape[0], h, w), jnp.float32))


@pytest.mark.parametrize("radius,dilation", [(3, 1), (5, 1), (2, 2)])
def test_bilateral_weights_equal_the_per_tap_loop_bit_for_bit(radius, dilation):
    rng = np.random.default_rng(4)
    image = jnp.asarray(rng.integers(0, 255, (2, 20, 24, 3)).astype(np.float32))
    fast = jax.jit(bilateral_weights, static_argnums=(1, 2, 3, 4))(image, 2.5, 13.0, radius, dilation)
    loop = jax.jit(_bilateral_weights_loop, static_argnums=(1, 2, 3, 4))(image, 2.5, 13.0, radius, dilation)
    assert fast.shape == (2, (2 * radius + 1) ** 2, 20, 24)
    np.testing.assert_array_equal(np.asarray(fast), np.asarray(loop))


def test_bilateral_filter_of_constant_is_kernel_sum():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, (1, 12, 14, 3)).astype(np.float32)
    wts = bilateral_weights(image, 2.0, 20.0, radius=3)
    out = np.asarray(bilateral_filter(np.ones((1, 12, 14, 1), np.float32), wts, radius=3))[0, ..., 0]
    np.testing.assert_allclose(out, np.asarray(wts)[0].sum(0), rtol=1e-5)
    assert out.max() <= 49 and out.min() >= 1.0 - 1e-6         # centre weight is exp(0) = 1


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_sharpens_blurred_mask_toward_image_edges():
    h, w = 64, 80
    truth = np.zeros((h, w), np.uint8)
    cv2.ellipse(truth, (44, 30), (22, 14), 20, 0, 360, 1, -1)
    cv2.rectangle(truth, (8, 44), (30, 58), 1, -1)
    truth = truth.astype(bool)
    rng = np.random.default_rng(2)
    image = np.where(truth[..., None], [200, 60, 40], [40, 60, 170]).astype(np.float32)
    image = np.clip(image + rng.normal(0, 8, image.shape), 0, 255)
    # A coarse, shifted guess (like upsampled patch scores): blurred and offset by 3 px.
    prob = cv2.GaussianBlur(np.roll(truth.astype(np.float32), (3, -3), (0, 1)), (0, 0), 5.0)
    prob = np.clip(prob, 0.02, 0.98)
    unary = np.stack([-np.log(1 - prob), -np.log(prob)], -1).astype(np.float32)
    before = _iou(prob > 0.5, truth)
    params = CRFParams(gauss_sxy=1.5, gauss_compat=3.0, bilateral_sxy=5.0, bilateral_srgb=13.0,
                       bilateral_compat=10.0, iters=10)
    q = np.asarray(dense_crf(unary[None], image[None], params))[0]
    after = _iou(q[..., 1] > 0.5, truth)
    assert before < 0.7
    assert after > before + 0.2 and after > 0.9, (before, after)
