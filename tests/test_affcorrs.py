"""AffCorrs in JAX: cycle scores, the classical extractor's frame and a whole transfer."""
import dataclasses
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.models import affcorrs as ac
from jaxtog.models.classical_features import flip_frame, object_frame
from jaxtog.models.extractors import log_bin, make_extractor

UMD_I = Path(__file__).resolve().parents[1] / ".." / "shared" / "datasets" / "UMD_i"


def test_cycle_scores_pick_the_part_cluster():
    """Reference: part cells look like a, the rest of the object like b, background c.
    Target clusters a', b', c' (noisy copies): only a' scores high."""
    rng = np.random.default_rng(0)
    d = 16
    a, b, c = np.eye(d, dtype=np.float32)[:3]
    noisy = lambda v, n: (v + 0.1 * rng.standard_normal((n, d))).astype(np.float32)
    ref = np.concatenate([noisy(a, 20), noisy(b, 30), noisy(c, 50)])[None]
    ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
    part = np.zeros((1, 100), bool)
    part[0, :20] = True
    key = jax.random.PRNGKey(0)
    pc, pv = ac.part_clusters(key, jnp.asarray(ref), jnp.asarray(part), k=4)
    tgt = np.stack([noisy(a, 1)[0], noisy(b, 1)[0], noisy(c, 1)[0]])[None]
    tgt /= np.linalg.norm(tgt, axis=-1, keepdims=True)
    s = np.asarray(ac.cycle_scores(jnp.asarray(ref), jnp.ones((1, 100), bool), jnp.asarray(part), pc, pv,
                                   jnp.asarray(tgt), jnp.ones((1, 3), bool)))[0]
    assert s.argmax() == 0
    assert s[0] > 10 * max(s[1], s[2])
    # An invalid target cluster scores 0 and takes no probability mass.
    s2 = np.asarray(ac.cycle_scores(jnp.asarray(ref), jnp.ones((1, 100), bool), jnp.asarray(part), pc, pv,
                                    jnp.asarray(tgt), jnp.asarray([[True, True, False]])))[0]
    assert s2[2] == 0 and s2.argmax() == 0


def test_paint_puts_scores_on_cells_and_zero_on_background():
    scores = jnp.asarray([[0.5, 2.0]])
    labels = jnp.asarray([[0, 1, 2, 1]])                  # 2 = background
    np.testing.assert_allclose(np.asarray(ac.paint(scores, labels)), [[0.5, 2.0, 0.0, 2.0]])


def test_log_bin_matches_affcorrs_loops():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 7, 8, 3)).astype(np.float32)
    ours = np.asarray(log_bin(jnp.asarray(x)))
    h, w, d = 7, 8, 3
    # ViTExtractor._log_bin, transcribed (avg pools with count_include_pad=False).
    pools = [x[0]]
    p3 = np.zeros_like(x[0])
    for i in range(h):
        for j in range(w):
            p3[i, j] = x[0, max(0, i - 1):i + 2, max(0, j - 1):j + 2].mean((0, 1))
    pools.append(p3)
    ref = np.zeros((h, w, 17 * d), np.float32)
    for y in range(h):
        for xx in range(w):
            part = 0
            for k in range(2):
                ks = 3 ** k
                for i in range(y - ks, y + ks + 1, ks):
                    for j in range(xx - ks, xx + ks + 1, ks):
                        if i == y and j == xx and k != 0:
                            continue
                        ti, tj = min(max(i, 0), h - 1), min(max(j, 0), w - 1)
                        ref[y, xx, part * d:(part + 1) * d] = pools[k][ti, tj]
                        part += 1
    np.testing.assert_allclose(ours[0], ref, atol=1e-6)


def _tool(size, angle, length, head, centre=(32, 32)):
    """A hammer-like tool: a thin red handle and a wide grey head, rotated by ``angle``.
    Returns image [S, S, 3] uint8, object mask, head (part) mask."""
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = (40, 50, 150)                                  # blue table
    obj = np.zeros((size, size), np.uint8)
    hd = np.zeros((size, size), np.uint8)
    c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
    def box(u0, u1, half_w):
        pts = [(u0, -half_w), (u1, -half_w), (u1, half_w), (u0, half_w)]
        return np.array([[centre[0] + u * c - v * s, centre[1] + u * s + v * c] for u, v in pts], np.int32)
    handle, headp = box(-length / 2, length / 4, 2.5), box(length / 4, length / 2, head)
    cv2.fillPoly(img, [handle], (200, 40, 40)); cv2.fillPoly(obj, [handle], 1)
    cv2.fillPoly(img, [headp], (150, 150, 150)); cv2.fillPoly(obj, [headp], 1); cv2.fillPoly(hd, [headp], 1)
    return img, obj.astype(bool), hd.astype(bool)


@pytest.fixture(scope="module")
def model():
    ext = make_extractor("classical", size=64, stride=4)
    return ac.AffCorrs(ext, ac.AffCorrsConfig(k_target=24))


def test_object_frame_points_along_the_handle():
    _, obj, head = _tool(64, 30, 44, 8)
    f = jax.tree.map(np.asarray, object_frame(jnp.asarray(obj[None]), "auto"))
    assert f["elongated"][0]
    direction = np.array([np.cos(np.radians(30)), np.sin(np.radians(30))])
    ys, xs = np.nonzero(head)
    to_head = np.array([xs.mean() + 0.5, ys.mean() + 0.5]) - f["centre"][0]
    assert abs(f["e1"][0] @ direction) > 0.99               # major axis along the tool
    assert f["e1"][0] @ to_head < 0                         # +u towards the thin tail
    flipped = jax.tree.map(np.asarray, flip_frame(jax.tree.map(jnp.asarray, f)))
    np.testing.assert_allclose(flipped["e1"], -f["e1"])
    disc = np.zeros((1, 64, 64), np.uint8)
    cv2.circle(disc[0], (30, 34), 15, 1, -1)
    assert not np.asarray(object_frame(jnp.asarray(disc.astype(bool)), "auto")["elongated"])[0]


def test_transfers_a_part_across_pose_and_size(model):
    ref_img, ref_obj, ref_head = _tool(64, 20, 46, 8)
    tgt_img, tgt_obj, tgt_head = _tool(64, 115, 38, 7, centre=(30, 33))
    handle, tgt_h = ref_obj & ~ref_head, tgt_obj & ~tgt_head
    iou = lambda a, b: (a & b).sum() / (a | b).sum()
    # AffCorrs' protocol: the given mask seeds the fg/bg split and the prediction is not
    # clipped; clip=True only ANDs the same prediction with the mask.
    pred = model.transfer(ref_img, ref_obj, ref_head, tgt_img, tgt_obj)
    clipped = model.transfer(ref_img, ref_obj, ref_head, tgt_img, tgt_obj, clip=True)
    assert pred.shape == tgt_obj.shape and np.array_equal(clipped, pred & tgt_obj)
    assert iou(clipped, tgt_head) > 0.7
    assert iou(model.transfer(ref_img, ref_obj, handle, tgt_img, tgt_obj, clip=True), tgt_h) > 0.7
    # The strict split (the mask decides every cell) keeps the part on the object.
    strict = ac.AffCorrs(model.extractor, dataclasses.replace(model.config, strict_mask=True))
    assert iou(strict.transfer(ref_img, ref_obj, ref_head, tgt_img, tgt_obj), tgt_head) > 0.7
    # Without the strict split, background cells beside the object can take object
    # clusters: the classical descriptors' object-frame position code is what they share.
    assert (pred & ~tgt_obj).sum() > 0.5 * tgt_head.sum()
    no_pos = ac.AffCorrs(make_extractor("classical", size=64, stride=4, coord_weight=0.0), model.config)
    assert iou(no_pos.transfer(ref_img, ref_obj, ref_head, tgt_img, tgt_obj), tgt_head) > 0.7
    # No mask at all: the border-contrast saliency finds the tool on the plain table.
    assert iou(no_pos.transfer(ref_img, ref_obj, ref_head, tgt_img, None), tgt_head) > 0.6


def test_saliency_foreground_finds_the_object_without_its_mask():
    img, obj, _ = _tool(64, 30, 44, 8)
    ext = make_extractor("classical", size=64, stride=4)
    sal = ext.saliency(img[None])
    assert sal.shape == (1, 64, 64) and sal.min() == 0.0 and sal.max() == 1.0
    fg = ac.saliency_foreground(ext, img[None], threshold=None)[0]
    assert (fg & obj).sum() / (fg | obj).sum() > 0.8
    # A fixed cut: everything above it; min_component drops a far, small blob.
    img2 = img.copy()
    img2[2:5, 58:61] = (250, 250, 40)
    fg_all = ac.saliency_foreground(ext, img2[None], threshold=None)[0]
    fg_big = ac.saliency_foreground(ext, img2[None], threshold=None, min_component=0.3)[0]
    assert fg_all[3, 59] and not fg_big[3, 59] and (fg_big & obj).sum() == (fg_all & obj).sum()


def test_pose_search_order_and_selection():
    poses = ac.pose_hypotheses(True, True)
    assert poses[0] == (0, False) and len(poses) == 16 and (315, True) in poses
    assert ac.pose_hypotheses(False) == [(0, False)]
    emb = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    assert int(ac.select_pose(emb, jnp.asarray([0.5, 0.9]))) == 2
    assert int(ac.select_pose(jnp.ones((3, 2)), jnp.asarray([1.0, 0.0]))) == 0     # ties: 0 deg first


def test_rotate_keeps_masks_aligned():
    img, obj, head = _tool(64, 0, 40, 8)
    ri, rm = ac.rotate(img, np.stack([obj, head]), 90)
    np.testing.assert_array_equal(rm[0], np.rot90(obj))    # counter-clockwise on screen
    assert ri.shape == img.shape


@pytest.mark.skipif(not (UMD_I / "dataset").is_dir(), reason="../shared/datasets/UMD_i not present")
def test_floor_on_three_umd_objects_equals_hand_computation():
    from eval.affordance_transfer import benchmark_pairs, floor_scores, summarise
    from jaxtog.data.umd_i import load_umd_i_object
    from jaxtog.metrics.affordance import mask_iou

    names = ["hammer_01", "hammer_02", "mallet_01"]
    samples = [load_umd_i_object(UMD_I / "dataset" / n) for n in names]
    cats = [s.category_names[0] for s in samples]
    pairs = benchmark_pairs(cats, {"grasp": ("hammer", "mallet"), "pound": ("hammer", "mallet")})
    assert pairs["intra"]["grasp"] == [(0, 1), (1, 0)]
    assert sorted(pairs["inter"]["pound"]) == [(0, 2), (1, 2), (2, 0), (2, 1)]
    res = summarise(floor_scores(samples, pairs, [s.masks[0] for s in samples]), pairs)
    iou = lambda j, k: mask_iou(samples[j].masks[0], samples[j].affordance_masks[k])
    grasp, pound = 0, 4
    assert res["intra"]["per_affordance"]["grasp"]["iou"] == pytest.approx((iou(1, grasp) + iou(0, grasp)) / 2)
    inter_pound = (iou(2, pound) * 2 + iou(0, pound) + iou(1, pound)) / 4
    assert res["inter"]["per_affordance"]["pound"]["iou"] == pytest.approx(inter_pound)
    intra_mean = np.mean([(iou(1, k) + iou(0, k)) / 2 for k in (grasp, pound)])
    assert res["intra"]["mean_iou"] == pytest.approx(intra_mean)


def test_extractor_registry_errors_are_clear(tmp_path):
    with pytest.raises(ValueError, match="known: backbone, classical, dino_vits8"):
        make_extractor("sift")
    with pytest.raises(ValueError, match="workdir"):
        make_extractor("backbone")
    with pytest.raises(FileNotFoundError, match="config.json"):
        make_extractor("backbone", workdir=str(tmp_path))
    with pytest.raises(ValueError, match="checkpoint"):
        make_extractor("dino_vits8")
    with pytest.raises(FileNotFoundError, match="no DINO checkpoint"):
        make_extractor("dino_vits8", checkpoint=str(tmp_path / "missing.pth"))


def test_random_kmeans_seeding_transfers_the_part_too(model):
    """``kmeans_init="random"`` (AffCorrs' seeding) on the same tools: the part still lands."""
    ref_img, ref_obj, ref_head = _tool(64, 20, 46, 8)
    tgt_img, tgt_obj, tgt_head = _tool(64, 115, 38, 7, centre=(30, 33))
    rand = ac.AffCorrs(model.extractor, dataclasses.replace(model.config, kmeans_init="random"))
    pred = rand.transfer(ref_img, ref_obj, ref_head, tgt_img, tgt_obj, clip=True)
    assert (pred & tgt_head).sum() / (pred | tgt_head).sum() > 0.7
    with pytest.raises(ValueError, match="kmeans_init"):
        dataclasses.replace(model.config, kmeans_init="kmeans++")
