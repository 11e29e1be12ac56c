"""GSMR-CNN data: target crops, label-preserving augmentation, batches and prefetch."""
from __future__ import annotations

import dataclasses

from pathlib import Path

import numpy as np
import pytest

from jaxtog.data.augment import (AugmentConfig, augment_scene, color_jitter, move_matrix,
                                 move_sample)
from jaxtog.data.pipeline import (MODEL_KEYS, SKIP_NO_GRASPS, ExampleConfig, GSMRBatches, unpack_mask_bits,
                                  Prefetcher, fit_to_size, model_inputs)
from jaxtog.data.schema import Sample, masks_to_boxes, pad_grasps
from jaxtog.data.targets import MEAN_PIXEL, TargetIndex, cut_target, make_target
from jaxtog.geometry import grasp_to_corners


class ToyScenes:
    """In-memory OCID-like scenes: K coloured rectangles (categories 1..3) on a grey
    table, each with grasps across its vertical side (opening along y).

    ``no_grasp_every = m`` leaves every m-th image without grasps."""

    def __init__(self, n: int = 8, h: int = 120, w: int = 160, seed: int = 0,
                 no_grasp_every: int = 0, k: int = 3):
        self.n, self.h, self.w, self.seed, self.no_grasp_every, self.k = n, h, w, seed, no_grasp_every, k

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Sample:
        rng = np.random.default_rng((self.seed, i))
        img = np.full((self.h, self.w, 3), 90, np.uint8)
        masks = np.zeros((self.k, self.h, self.w), bool)
        cats = rng.integers(1, 4, self.k).astype(np.int32)
        grasps = []
        for j in range(self.k):
            bw, bh = int(rng.integers(16, 40)), int(rng.integers(12, 30))
            x1, y1 = int(rng.integers(0, self.w - bw)), int(rng.integers(0, self.h - bh))
            masks[:, y1:y1 + bh, x1:x1 + bw] = False        # later objects occlude earlier
            masks[j, y1:y1 + bh, x1:x1 + bw] = True
            img[y1:y1 + bh, x1:x1 + bw] = (60 * int(cats[j]), 200 - 50 * int(cats[j]), 30 * j + 40)
            ng = 0 if (self.no_grasp_every and i % self.no_grasp_every == 0) else int(rng.integers(3, 15))
            gx = x1 + bw * rng.uniform(0.35, 0.65, ng)
            gy = y1 + bh * rng.uniform(0.35, 0.65, ng)
            grasps.append(np.stack([gx, gy, np.full(ng, bh + 4.0), np.full(ng, 6.0),
                                    np.full(ng, -np.pi / 2)], -1))
        # grasp centres must stay on the visible mask: drop those an occluder covers
        grasps = [g[masks[j][g[:, 1].astype(int), g[:, 0].astype(int)]] for j, g in enumerate(grasps)]
        g, v, _ = pad_grasps(grasps, 20)
        return Sample(image=img, boxes=masks_to_boxes(masks), category_ids=cats,
                      category_names=[f"c{c}" for c in cats], grasps=g, grasp_valid=v, masks=masks,
                      meta={"path": f"toy/{i}", "sequence": f"seq{i // 4}"})


class ListScenes:
    def __init__(self, samples):
        self.samples = list(samples)

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


CFG = ExampleConfig(image_size=(128, 160), target_size=32,
                    augment=AugmentConfig(flip_lr=0.5, rot180=0.5, brightness=0.2, contrast=0.2,
                                          saturation=0.2, hue=0.05))


def _equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------- targets
def test_cut_target_masks_crops_and_keeps_aspect():
    img = np.zeros((100, 120, 3), np.uint8)
    img[20:40, 30:70] = (255, 0, 0)                          # 40 wide x 20 high object
    img[20:40, 60:70] = (0, 255, 0)                          # right quarter: not in the mask
    mask = np.zeros((100, 120), bool)
    mask[20:40, 30:60] = True
    t = cut_target(img, mask, np.array([30, 20, 70, 40.0]), size=96, background="mean")
    assert t.shape == (96, 96, 3) and t.dtype == np.uint8
    # 40x20 -> 96x48, centred vertically: rows 24..71 content, the rest background
    np.testing.assert_array_equal(t[:24].reshape(-1, 3), np.tile(MEAN_PIXEL, (24 * 96, 1)))
    np.testing.assert_array_equal(t[72:].reshape(-1, 3), np.tile(MEAN_PIXEL, (24 * 96, 1)))
    assert (t[30:66, 5:65] == (255, 0, 0)).all()             # masked object kept
    assert (t[30:66, 75:] == MEAN_PIXEL).all()               # unmasked part of the box replaced
    z = cut_target(img, mask, np.array([30, 20, 70, 40.0]), size=96, background="zero")
    assert (z[:24] == 0).all()
    empty = cut_target(img, mask, np.array([200, 200, 210, 210.0]), size=16)
    assert (empty == MEAN_PIXEL).all()


def test_target_flip_and_rotation_probabilities():
    img = np.random.default_rng(0).integers(0, 255, (50, 50, 3), dtype=np.uint8)
    box = np.array([0, 0, 50, 50.0])
    base = cut_target(img, None, box, 50)
    both = make_target(img, None, box, np.random.default_rng(3), 50, flip_prob=1.0, rotate_prob=1.0)
    assert any(np.array_equal(both, np.rot90(base[:, ::-1], k)) for k in (1, -1))
    none = make_target(img, None, box, np.random.default_rng(3), 50, flip_prob=0.0, rotate_prob=0.0)
    np.testing.assert_array_equal(none, base)
    kinds = set()
    for s in range(200):
        t = make_target(img, None, box, np.random.default_rng(s), 50)
        kinds.add(next(i for i, ref in enumerate(
            [np.rot90(f, k) for f in (base, base[:, ::-1]) for k in (0, 1, -1)]) if np.array_equal(t, ref)))
    assert kinds == {0, 1, 2, 3, 4, 5}                       # every flip x turn combination occurs


def test_target_index_finds_other_images():
    ds = ToyScenes(8)
    index = TargetIndex.build(len(ds), ds.__getitem__, needs_grasps=True)
    s = ds[0]
    cat = int(s.category_ids[0])
    cands = index.candidates("category", 0, cat, None)
    assert cands and all(si != 0 for si, _ in cands)
    assert all(int(ds[si].category_ids[ii]) == cat for si, ii in cands)
    inst = index.candidates("instance", 0, cat, ("seq0", cat))
    assert all(si < 4 for si, _ in inst)                     # same sequence only
    b = GSMRBatches(ds, 2, dataclasses.replace(CFG, target_mode="category"), seed=0, target_index=index)
    out, _ = b.batch(0)
    assert out["target"].std() > 0
    with pytest.raises(ValueError, match="TargetIndex"):
        GSMRBatches(ds, 2, dataclasses.replace(CFG, target_mode="instance"))


@pytest.mark.parametrize("mode", ["instance", "category"])
def test_target_other_prob_mixes_same_image_and_other_image_targets(mode):
    """target_other_prob p: a share p of targets from another image, the rest the same-image
    cut; 0 is exactly "same" (same batches), and out of [0, 1] is a clear error."""
    ds = ToyScenes(8)
    index = TargetIndex.build(len(ds), ds.__getitem__, needs_grasps=True)
    sample, inst = ds[0], 0
    mask, box = sample.masks[inst], sample.boxes[inst]

    def same_cut_share(p: float) -> float:
        b = GSMRBatches(ds, 2, dataclasses.replace(CFG, target_mode=mode, target_other_prob=p),
                        seed=0, target_index=index)
        hits = 0
        for s in range(200):
            t = b._target_image(sample, 0, inst, np.random.default_rng(s))
            ref_rng = np.random.default_rng(s)
            if 0.0 < p < 1.0:
                ref_rng.random()                      # the mix's own draw comes first
            ref = make_target(sample.image, mask, box, ref_rng, CFG.target_size, CFG.target_background,
                              CFG.target_flip_prob, CFG.target_rotate_prob)
            hits += np.array_equal(t, ref)
        return hits / 200

    assert same_cut_share(0.0) == 1.0
    assert 0.35 < same_cut_share(0.5) < 0.65
    assert same_cut_share(1.0) < 0.1                 # another image's object: another crop
    same = GSMRBatches(ds, 2, CFG, seed=3)
    never = GSMRBatches(ds, 2, dataclasses.replace(CFG, target_mode=mode, target_other_prob=0.0),
                        seed=3, target_index=index)
    assert _equal(same.batch(1)[0], never.batch(1)[0])
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="target_other_prob"):
            dataclasses.replace(CFG, target_other_prob=bad)


# --------------------------------------------------------------------------- augmentation
@pytest.mark.parametrize("move", ["flip_lr", "flip_ud", "rot180", "rot90", "rot270"])
def test_moved_grasps_stay_on_moved_masks(move):
    ds = ToyScenes(4, h=96, w=96) if move in ("rot90", "rot270") else ToyScenes(4)
    for i in range(len(ds)):
        s = ds[i]
        m = move_sample(s, move)
        np.testing.assert_array_equal(m.boxes, masks_to_boxes(m.masks))
        for j in range(m.num_instances):
            g = m.grasps[j][m.grasp_valid[j]]
            assert len(g) == s.grasp_valid[j].sum()
            assert m.masks[j][g[:, 1].astype(int), g[:, 0].astype(int)].all()
            # rectangle corners moved as points = corners of the moved grasps (as sets)
            mat = move_matrix(move, s.height, s.width)
            want = grasp_to_corners(s.grasps[j][s.grasp_valid[j]]) @ mat[:, :2].T + mat[:, 2]
            got = grasp_to_corners(g)
            for a, b in zip(want, got):
                d = np.abs(a[:, None] - b[None]).sum(-1)
                assert d.min(1).max() < 1e-3
        assert not m.grasps[~m.grasp_valid].any()            # padded slots stay zero
        # pixels moved like the masks: the colour under each mask is unchanged
        for j in range(m.num_instances):
            if m.masks[j].any():
                np.testing.assert_array_equal(np.unique(m.image[m.masks[j]], axis=0),
                                              np.unique(s.image[s.masks[j]], axis=0))


def test_quarter_turn_needs_square_and_random_moves_skip_it():
    s = ToyScenes(1)[0]
    with pytest.raises(ValueError, match="square"):
        move_sample(s, "rot90")
    cfg = AugmentConfig(flip_lr=0, rot90=1.0)
    out = augment_scene(s, np.random.default_rng(0), cfg)    # non-square: turn not drawn
    assert out.image.shape == s.image.shape and np.array_equal(out.image, s.image)


def test_color_jitter_changes_colours_only():
    img = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    out = color_jitter(img, np.random.default_rng(1), 0.3, 0.3, 0.3, 0.1)
    assert out.shape == img.shape and out.dtype == np.uint8 and not np.array_equal(out, img)
    np.testing.assert_array_equal(out, color_jitter(img, np.random.default_rng(1), 0.3, 0.3, 0.3, 0.1))
    f = np.random.default_rng(0).uniform(0.5, 1.5)             # the factor drawn below
    bright = color_jitter(img, np.random.default_rng(0), brightness=0.5)
    np.testing.assert_allclose(bright, np.clip(np.round(img * f), 0, 255), atol=1)
    grey = np.full((4, 4, 3), 77, np.uint8)                      # hue and saturation keep greys grey
    np.testing.assert_allclose(color_jitter(grey, np.random.default_rng(2), saturation=0.5, hue=0.3), 77, atol=1)


# --------------------------------------------------------------------------- examples
def test_fit_to_size_scales_labels_with_pixels():
    s = ToyScenes(1, h=240, w=320)[0]
    f, scale = fit_to_size(s, (128, 160))
    assert scale == 0.5 and f.image.shape == (128, 160, 3) and f.masks.shape == (3, 128, 160)
    assert not f.image[120:].any()                           # bottom rows padded
    np.testing.assert_allclose(f.boxes, s.boxes * 0.5)
    np.testing.assert_allclose(masks_to_boxes(f.masks), f.boxes, atol=1.0)
    np.testing.assert_allclose(f.grasps[..., :4], s.grasps[..., :4] * 0.5, rtol=1e-6)
    np.testing.assert_array_equal(f.grasps[..., 4], s.grasps[..., 4])


def _scene(cats, grasp_counts, h=64, w=80):
    n = len(cats)
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        masks[i, 5:15, 5 + 12 * i:15 + 12 * i] = True
    grasps = [np.tile([[10 + 12 * i, 10, 8, 3, 0.0]], (c, 1)) + np.arange(c)[:, None] * [0, 0, 0, 0, 0.01]
              for i, c in enumerate(grasp_counts)]
    g, v, _ = pad_grasps(grasps, max(max(grasp_counts), 1))
    return Sample(image=np.zeros((h, w, 3), np.uint8), boxes=masks_to_boxes(masks),
                  category_ids=np.asarray(cats, np.int32), category_names=[str(c) for c in cats],
                  grasps=g, grasp_valid=v, masks=masks)


def test_ground_truth_is_every_instance_of_the_target_category():
    # cat 7 twice (one without grasps), cat 2 once; only the graspable instances can be targets
    s = _scene([7, 2, 7, 7, 7, 7, 7, 7], [20, 0, 0, 0, 0, 0, 0, 0])
    cfg = ExampleConfig(image_size=(64, 80), target_size=16, max_instances=5, max_grasps=10,
                        augment=AugmentConfig(flip_lr=0.0))
    out, skips = GSMRBatches(ListScenes([s]), 3, cfg).batch(0)
    assert not skips
    assert (out["target_category"] == 7).all()
    assert out["gt_valid"].sum(1).tolist() == [5, 5, 5]      # 7 of cat 7, capped at I = 5
    # the target (the one with grasps) is always kept: slot 0, 10 of its 20 grasps
    np.testing.assert_array_equal(out["gt_boxes"][:, 0], np.tile(s.boxes[0], (3, 1)))
    assert out["gt_grasp_valid"][:, 0].sum(1).tolist() == [10, 10, 10]
    assert out["gt_grasp_valid"][:, 1:].sum() == 0
    got = out["gt_grasps"][0, 0][:, 4]
    assert len(np.unique(got)) == 10 and np.isin(got, s.grasps[0, :, 4]).all()
    assert not np.array_equal(out["gt_grasps"][0, 0], out["gt_grasps"][1, 0])  # random subsets
    assert unpack_mask_bits(out["gt_mask_bits"][0, 0], out["scene"].shape[2]).sum() == 100


def test_images_without_grasps_are_skipped_and_counted():
    ds = ListScenes([_scene([1], [0]), _scene([1], [0]), _scene([3], [2])])
    cfg = ExampleConfig(image_size=(64, 80), target_size=16)
    out, skips = GSMRBatches(ds, 4, cfg).batch(0)
    assert (out["sample_index"] == 2).all() and (out["target_category"] == 3).all()
    assert skips[SKIP_NO_GRASPS] >= 2                        # positions 0..2 include both bad ones
    with pytest.raises(RuntimeError, match="no usable image"):
        GSMRBatches(ListScenes([_scene([1], [0])]), 1, dataclasses.replace(cfg, max_tries=5)).batch(0)


# --------------------------------------------------------------------------- batches
@pytest.fixture(scope="module")
def batches():
    return GSMRBatches(ToyScenes(10, no_grasp_every=4), 4, CFG, seed=3)


def test_batch_shapes_follow_the_contract(batches):
    out, _ = batches.batch(0)
    H, W = CFG.image_size
    want = {"scene": ((4, H, W, 3), np.uint8), "target": ((4, 32, 32, 3), np.uint8),
            "gt_boxes": ((4, 5, 4), np.float32), "gt_mask_bits": ((4, 5, H, W // 8), np.uint8),
            "gt_valid": ((4, 5), np.bool_), "gt_grasps": ((4, 5, 10, 5), np.float32),
            "gt_grasp_valid": ((4, 5, 10), np.bool_)}
    ins = model_inputs(out)
    assert tuple(ins) == MODEL_KEYS
    for k, (shape, dtype) in want.items():
        assert ins[k].shape == shape and ins[k].dtype == dtype, k
    assert out["gt_valid"][:, 0].all()
    # every valid grasp centre sits on its own instance mask, after augmentation and resize
    for b in range(4):
        for i in np.flatnonzero(out["gt_valid"][b]):
            g = out["gt_grasps"][b, i][out["gt_grasp_valid"][b, i]]
            mask = unpack_mask_bits(out["gt_mask_bits"][b, i], W)
            assert mask[g[:, 1].astype(int), g[:, 0].astype(int)].all()


def test_batches_are_a_function_of_seed_and_step(batches):
    a, _ = batches.batch(5)
    b, _ = GSMRBatches(ToyScenes(10, no_grasp_every=4), 4, CFG, seed=3).batch(5)
    assert _equal(a, b)
    assert not np.array_equal(a["scene"], batches.batch(6)[0]["scene"])
    assert not np.array_equal(a["scene"], GSMRBatches(ToyScenes(10, no_grasp_every=4), 4, CFG, seed=4).batch(5)[0]["scene"])
    # each epoch visits every image once before repeating (skips aside)
    idx = np.concatenate([batches.batch(k)[0]["sample_index"] for k in range(5)])[:10]
    assert len(set(idx.tolist()) - {0, 4, 8}) >= 6


def test_process_shares_concatenate_to_the_global_batch(batches):
    full, _ = batches.batch(2)
    parts = [GSMRBatches(ToyScenes(10, no_grasp_every=4), 4, CFG, seed=3, process_index=p,
                         process_count=2).batch(2)[0] for p in range(2)]
    assert _equal(full, {k: np.concatenate([p[k] for p in parts]) for k in full})


@pytest.mark.parametrize("mode,transport", [("process", "auto"), ("process", "pickle"), ("thread", "auto")])
def test_prefetcher_yields_the_same_batches_in_order(batches, mode, transport):
    with Prefetcher(batches, start=3, workers=2, mode=mode, depth=3, transport=transport) as pf:
        got = [next(pf) for _ in range(4)]
    assert [k for k, _, _ in got] == [3, 4, 5, 6]
    for k, b, _ in got:
        assert _equal(b, batches.batch(k)[0])
    if mode == "process":
        assert pf.transport in (("shared_memory", "pickle") if transport == "auto" else (transport,))
    # the copy out of a shared-memory slot is timed; no slot, no copy
    assert (pf.copy_s > 0) == (pf.transport == "shared_memory")


class _Broken:
    def spec(self):
        return {"x": ((2,), np.dtype(np.float32))}

    def fill(self, k, out):
        if k == 1:
            raise KeyError("bad record 1")
        out["x"][:] = k
        return {}


def test_prefetcher_reports_worker_errors():
    with Prefetcher(_Broken(), workers=1, mode="process", depth=2) as pf:
        assert next(pf)[1]["x"].tolist() == [0, 0]
        with pytest.raises(RuntimeError, match="bad record 1"):
            next(pf)


def write_toy_ocid(root: Path, scenes: int = 4, k: int = 2, validation_from: int | None = None,
                   held_out: list[int] | None = None) -> Path:
    """:class:`ToyScenes` written in the OCID-grasp layout under ``root`` (64x80, classes
    red/green/blue): scenes ``>= validation_from`` go to ``validation_0``, the rest to
    ``training_0``; ``held_out`` writes ``objectwise_categories.json``. Returns ``root``."""
    import json
    from jaxtog.data.ocid import write_class_names, write_ocid_image
    ds = ToyScenes(scenes, h=64, w=80, k=k)
    write_class_names(root, ["background", "red", "green", "blue"])
    for i in range(len(ds)):
        s = ds[i]
        inst = np.zeros(s.image.shape[:2], np.int32)
        for j in range(s.num_instances):
            inst[s.masks[j]] = j + 1
        val = validation_from is not None and i >= validation_from
        write_ocid_image(root, f"seq{i}", f"img{i}.png", s.image, inst, [int(c) for c in s.category_ids],
                         grasps={j + 1: s.grasps[j][s.grasp_valid[j]] for j in range(s.num_instances)},
                         split="validation_0" if val else "training_0")
    if held_out is not None:
        (root / "data_split" / "objectwise_categories.json").write_text(json.dumps({"held_out_ids": held_out}))
    return root
