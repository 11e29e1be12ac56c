"""RoIAlign implementations (jaxtog.models.roi_align): the float32-accumulating custom VJP
("gather_f32") and the scatter-free dense form ("dense") compute the gather form's
function, values and gradients (features and boxes), on random pyramids and boxes that
reach every level, leave the map, and sit on its last row / column."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.models.roi_align import (ROI_ALIGN_IMPLS, flatten_levels, fpn_levels, multilevel_roi_align,
                                     pyramid_roi_align, roi_align_flat)

STRIDES = (4, 8, 16, 32)
CANON = 56.0    # level rule scaled to the small test images: P2 < 28 px <= P3 < 56 <= P4 < 112 <= P5


def _pyramid(rng, bsz=2, h=64, w=96, c=3, dtype=np.float32):
    return [jnp.asarray(rng.normal(size=(bsz, h // s, w // s, c)), dtype) for s in STRIDES]


def _boxes(rng, bsz, r, h=64, w=96):
    """Boxes of sqrt-areas 4..200 px (every level), some partly outside the image."""
    side = np.exp(rng.uniform(np.log(4), np.log(200), (bsz, r)))
    aspect = np.exp(rng.uniform(-1, 1, (bsz, r)))
    bw, bh = side * np.sqrt(aspect), side / np.sqrt(aspect)
    cx, cy = rng.uniform(-10, w + 10, (bsz, r)), rng.uniform(-10, h + 10, (bsz, r))
    b = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], -1)
    b[0, 0] = (w - 3, h - 3, w + 20, h + 20)       # on the last row / column of every level
    b[0, 1] = (10.0, 10.0, 10.5, 10.2)             # tiny
    for i, s in enumerate((20, 40, 80, 120)):       # one inside the image on each level P2..P5
        b[-1, i] = (w / 2 - s / 2 + 3, h / 2 - s / 2 + 2, w / 2 + s / 2, h / 2 + s / 2)
    return jnp.asarray(b, jnp.float32)


def _value_and_grads(impl, feats, boxes, out, ratio, weight):
    def loss(f, b):
        pooled = multilevel_roi_align(f, b, out, STRIDES, ratio, CANON, impl=impl)
        return jnp.sum(pooled.astype(jnp.float32) * weight)

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(feats, boxes)


@pytest.mark.parametrize("out,ratio", [(3, 2), (2, 1)])
def test_impls_equal_values_and_gradients(out, ratio):
    rng = np.random.default_rng(out * 10 + ratio)
    feats = _pyramid(rng)
    boxes = _boxes(rng, 2, 24)
    assert set(np.unique(np.asarray(fpn_levels(boxes, canonical_size=CANON)))) == {0, 1, 2, 3}
    weight = jnp.asarray(rng.normal(size=(2, 24, out, out, 3)), jnp.float32)
    ref_v, (ref_gf, ref_gb) = _value_and_grads("gather", feats, boxes, out, ratio, weight)
    assert all(float(jnp.abs(g).sum()) > 0 for g in ref_gf)                    # every level gets gradient
    for impl in ("gather_f32", "dense"):
        v, (gf, gb) = _value_and_grads(impl, feats, boxes, out, ratio, weight)
        np.testing.assert_allclose(float(v), float(ref_v), rtol=1e-5, err_msg=impl)
        for l, (a, b) in enumerate(zip(gf, ref_gf)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5, err_msg=f"{impl} level {l}")
        np.testing.assert_allclose(np.asarray(gb), np.asarray(ref_gb), rtol=1e-4, atol=1e-4, err_msg=impl)


def test_impls_agree_on_pooled_values_of_the_flat_pyramid():
    rng = np.random.default_rng(3)
    feats = _pyramid(rng, bsz=3, c=5)
    boxes = _boxes(rng, 3, 10)

    @jax.jit
    def pooled(f, b):
        pyr = flatten_levels(f, STRIDES)      # built under jit, as the detector core does
        return [pyramid_roi_align(pyr, b, 4, canonical_size=CANON, impl=i) for i in ROI_ALIGN_IMPLS]

    ref, *others = map(np.asarray, pooled(feats, boxes))
    assert ref.shape == (3, 10, 4, 4, 5) and np.abs(ref).sum() > 0
    for impl, got in zip(ROI_ALIGN_IMPLS[1:], others):
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5, err_msg=impl)


def test_gather_f32_accumulates_the_bf16_gradient_in_float32():
    # 64 RoIs over one small area of one bf16 map: each feature row receives many small
    # contributions. Reference: the float32 gradient of the same function.
    rng = np.random.default_rng(4)
    f32 = jnp.asarray(rng.normal(size=(1, 16, 16, 8)), jnp.float32)
    base = np.array([20.0, 20.0, 44.0, 44.0])
    boxes = jnp.asarray((base + rng.uniform(-4, 4, (1, 64, 4))), jnp.float32)
    weight = jnp.asarray(rng.uniform(0.5, 1.5, (1, 64, 7, 7, 8)), jnp.float32)

    def grad(impl, f):
        fn = lambda x: jnp.sum(multilevel_roi_align([x], boxes, 7, (4,), 2, impl=impl).astype(jnp.float32) * weight)
        return np.asarray(jax.jit(jax.grad(fn))(f).astype(jnp.float32))

    ref = grad("gather", f32)
    hit = np.abs(ref) > 0
    assert hit.sum() > 100
    err = {impl: np.linalg.norm((grad(impl, f32.astype(jnp.bfloat16)) - ref)[hit]) / np.linalg.norm(ref[hit])
           for impl in ("gather", "gather_f32")}
    # bf16 operands and one final bf16 rounding: ~1e-3; never worse than the bf16 scatter.
    assert err["gather_f32"] < 5e-3, err
    assert err["gather_f32"] <= err["gather"] * 1.01, err


def test_roi_align_flat_gather_f32_reads_boolean_masks_like_gather():
    m = np.zeros((2, 16, 16), bool)
    m[0, 4:12, 4:8] = True
    m[1, 2:14, 2:14] = True
    flat = jnp.asarray(m.reshape(-1, 1))
    rois = jnp.asarray([[4, 4, 12, 12], [0, 0, 16, 16], [3, 1, 9, 15]], jnp.float32)
    base = jnp.asarray([0, 256, 256], jnp.int32)
    full = lambda v: jnp.full((3,), v, jnp.int32)
    got = {impl: np.asarray(roi_align_flat(flat, base, full(16), full(16), rois, jnp.ones(3), 4, 2, jnp.float32,
                                           impl=impl)) for impl in ("gather", "gather_f32")}
    np.testing.assert_allclose(got["gather_f32"], got["gather"], atol=1e-6)
    assert 0 < got["gather"].mean() < 1


def test_dense_costs_more_arithmetic_than_the_gathers():
    # Its cost scales with every level's H x W for every RoI: why it is an option to
    # measure, not the default (XLA's own count of the lowered forward + backward).
    rng = np.random.default_rng(5)
    feats = _pyramid(rng, bsz=1, h=128, w=160, c=16)
    boxes = _boxes(rng, 1, 32, 128, 160)

    def flops(impl):
        fn = lambda f: jnp.sum(multilevel_roi_align(f, boxes, 7, STRIDES, 2, impl=impl).astype(jnp.float32))
        return jax.jit(jax.grad(fn)).lower(feats).cost_analysis()["flops"]

    assert flops("dense") > 5 * flops("gather_f32")


def test_unknown_impl_is_a_clear_error():
    rng = np.random.default_rng(6)
    with pytest.raises(ValueError, match="roi_align_impl must be one of"):
        multilevel_roi_align(_pyramid(rng), _boxes(rng, 2, 5), 2, impl="pallas")
    assert ROI_ALIGN_IMPLS == ("gather", "gather_f32", "dense")
