"""The UMD_i protocol pieces: the empty-part rule, what each target-mask protocol gives the
target (foreground, descriptors, clipping), the floor under each protocol and the
segmenter hook (with a fake segmenter), on tiny hand-built crops."""
import json

import cv2
import numpy as np
import pytest

from eval import affordance_transfer as at
from eval import umd_i
from jaxtog.affordances import NUM_AFFORDANCES, UMD_AFFORDANCES
from jaxtog.data.schema import Sample, masks_to_boxes
from jaxtog.metrics.affordance import mask_iou
from jaxtog.models import affcorrs as ac
from jaxtog.models.extractors import make_extractor

GRASP, CUT = UMD_AFFORDANCES.index("grasp"), UMD_AFFORDANCES.index("cut")
SETS = ["k_target=8", "k_target_bg=8", "k_part=4"]       # few cells on 32-px crops


def _knife(h=32, w=32, cut=True, shift=0):
    """Blue table, red handle (grasp) and grey blade (cut, optional) along a row."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = (40, 50, 150)
    handle = np.zeros((h, w), bool)
    blade = np.zeros((h, w), bool)
    handle[13 + shift:19 + shift, 4:15] = True
    blade[12 + shift:20 + shift, 15:28] = True
    img[handle] = (200, 40, 40)
    img[blade] = (170, 170, 170)
    parts = {GRASP: handle, CUT: blade if cut else np.zeros_like(blade)}
    return img, handle | blade, parts


def _sample(img, obj, parts, name, category="knife"):
    aff = np.zeros((NUM_AFFORDANCES,) + obj.shape, bool)
    for k, m in parts.items():
        aff[k] = m
    return Sample(image=img, boxes=masks_to_boxes(obj[None]), category_ids=np.array([0], np.int32),
                  category_names=[category], grasps=np.zeros((1, 0, 5), np.float32),
                  grasp_valid=np.zeros((1, 0), bool), masks=obj[None], affordance_masks=aff,
                  meta={"name": name})


# ----------------------------------------------------------------------------- empty parts

def test_empty_part_rule_skips_and_counts_each_kind():
    """Three mugs; mug 1 has no grasp pixels. Intra grasp pairs: (1, *) have an empty
    reference, (*, 1) an empty target; only (0, 2) and (2, 0) are scored."""
    pairs = at.benchmark_pairs(["mug", "mug", "mug"], {"grasp": ("mug",)})
    assert len(pairs["intra"]["grasp"]) == 6 and pairs["inter"]["grasp"] == []
    has = np.ones((3, 7), bool)
    has[1, GRASP] = False
    kept, counts = at.apply_empty_part_rule(pairs, has, has, "skip")
    assert kept["intra"]["grasp"] == [(0, 2), (2, 0)]
    assert counts["intra"]["grasp"] == {"pairs": 6, "reference_empty": 2, "target_empty": 2, "kept": 2}
    scored, counts2 = at.apply_empty_part_rule(pairs, has, has, "score")
    assert scored["intra"]["grasp"] == pairs["intra"]["grasp"]
    assert counts2["intra"]["grasp"]["kept"] == 6 and counts2["intra"]["grasp"]["reference_empty"] == 2
    with pytest.raises(ValueError, match="skip"):
        at.apply_empty_part_rule(pairs, has, has, "zero")
    # An affordance with every pair skipped leaves the mean; the others stay.
    none_left = {"intra": {"grasp": [], "cut": [(0, 2)]}}
    res = at.summarise({(0, 2, "cut"): (0.5, 0.25)}, none_left)
    assert list(res["intra"]["per_affordance"]) == ["cut"] and res["intra"]["mean_iou"] == 0.5
    assert "empty-part rule: skip" in umd_i.format_counts(counts, "skip")


def test_part_presence_reads_the_reference_part_on_the_object():
    """A reference shows part AND object; a target is scored against the part itself."""
    img, obj, parts = _knife()
    off = np.zeros_like(obj)
    off[0:3, 0:3] = True                                   # a part label off the object
    s = _sample(img, obj, {GRASP: parts[GRASP], CUT: off}, "a")
    ref, tgt = at.part_presence([s])
    assert ref[0, GRASP] and tgt[0, GRASP]
    assert not ref[0, CUT] and tgt[0, CUT]
    assert not ref[0, UMD_AFFORDANCES.index("scoop")]


# ----------------------------------------------------------------------------- protocols

class _MapSaliency:
    """A classical extractor whose saliency is a fixed map and whose describe() calls are
    recorded (the masks it was given)."""

    def __init__(self, sal=None):
        self.inner = make_extractor("classical", size=32, stride=4)
        self.size, self.name, self.sal, self.seen = 32, "classical", sal, []

    def describe(self, images, masks, flip=False):
        self.seen.append(np.asarray(masks).copy())
        return self.inner.describe(images, masks, flip=flip)

    def saliency(self, images):
        return self.inner.saliency(images) if self.sal is None else np.repeat(self.sal[None], len(images), 0)


def _fake_segmenter(img):
    """Two instances: a low-scoring full-crop box and a higher-scoring box over the knife
    rows; a crop whose top-left pixel is black has none."""
    h, w = img.shape[:2]
    if not img[0, 0].any():
        return np.zeros((0, h, w), bool), np.zeros(0)
    a = np.ones((h, w), bool)
    b = np.zeros((h, w), bool)
    b[11:21, 3:29] = True
    return np.stack([a, b]), np.array([0.3, 0.9])


def test_target_foreground_of_each_protocol():
    img, obj, parts = _knife()
    samples = [_sample(img, obj, parts, "k0"), _sample(*_knife(shift=2), "k1")]
    ws = at.working_set(samples, 32)
    sal = np.full((32, 32), 0.1, np.float32)
    sal[0:10, 0:10] = 0.9                                  # saliency picks the wrong corner
    ext = _MapSaliency(sal)
    cfg = umd_i.build_config("classical", "affcorrs", 32, SETS)
    gt = at.target_foregrounds("gt", samples, ws, ext, cfg)
    assert np.array_equal(gt["ws"], ws["obj"]) and not gt["clip"]
    assert all(np.array_equal(f, s.masks[0]) for f, s in zip(gt["full"], samples))
    assert at.target_foregrounds("gt-clip", samples, ws, ext, cfg)["clip"]
    none = at.target_foregrounds("none", samples, ws, ext, cfg)
    want = np.zeros((32, 32), bool)
    want[0:10, 0:10] = True
    assert all(np.array_equal(f, want) for f in none["ws"]) and not none["clip"]
    assert all(np.array_equal(f, want) for f in none["full"])              # the floor's mask
    seg = at.target_foregrounds("segmenter", samples, ws, ext, cfg, _fake_segmenter)
    box = np.zeros((32, 32), bool)
    box[11:21, 3:29] = True
    assert all(np.array_equal(f, box) for f in seg["full"]) and seg["empty"] == 0
    with pytest.raises(ValueError, match="segmenter"):
        at.target_foregrounds("segmenter", samples, ws, ext, cfg)
    with pytest.raises(ValueError, match="known: gt, none"):
        at.target_foregrounds("oracle", samples, ws, ext, cfg)


def test_segmenter_masks_pick_the_best_instance_and_count_misses():
    img, _, _ = _knife()
    black = np.zeros_like(img)
    masks, missing = at.segmenter_masks(_fake_segmenter, [img, black])
    assert masks[0][15, 10] and not masks[0][0, 0] and not masks[1].any() and missing == 1
    # Equal scores: the larger instance.
    tie = lambda im: (np.stack([np.eye(32, dtype=bool), np.ones((32, 32), bool)]), np.array([0.5, 0.5]))
    assert at.segmenter_masks(tie, [img])[0][0].all()
    with pytest.raises(ValueError, match="expected"):
        at.segmenter_masks(lambda im: (np.ones((1, 5, 5), bool), np.ones(1)), [img])


def test_floor_predicts_the_protocols_own_foreground():
    """With no mask the floor is the predicted foreground, not the ground-truth object."""
    img, obj, parts = _knife()
    samples = [_sample(img, obj, parts, "k0"), _sample(img, obj, parts, "k1")]
    pairs = {"intra": {"grasp": [(0, 1), (1, 0)]}}
    guess = np.zeros_like(obj)
    guess[10:22, 2:16] = True
    gt_floor = at.summarise(at.floor_scores(samples, pairs, [s.masks[0] for s in samples]), pairs)
    sal_floor = at.summarise(at.floor_scores(samples, pairs, [guess, guess]), pairs)
    assert gt_floor["intra"]["mean_iou"] == pytest.approx(mask_iou(obj, parts[GRASP]))
    assert sal_floor["intra"]["mean_iou"] == pytest.approx(mask_iou(guess, parts[GRASP]))
    assert sal_floor["intra"]["mean_iou"] != gt_floor["intra"]["mean_iou"]


def test_descriptors_and_clipping_per_protocol():
    """run_rows: the references' descriptors see their annotation; the targets' see the
    protocol's foreground only (never the GT mask under none/segmenter); only gt-clip
    clips; the saliency row's floor is the saliency foreground's."""
    samples = [_sample(*_knife(shift=s), f"k{s}") for s in (0, 1, 3)]
    pairs = {"intra": {"grasp": [(0, 1), (1, 2), (2, 0)], "cut": [(0, 2), (2, 1)]}, "inter": {}}
    cfg = umd_i.build_config("classical", "affcorrs", 32, SETS)
    ws = at.working_set(samples, 32)
    corner = np.full((32, 32), 0.1, np.float32)
    corner[0:12, 0:12] = 0.9
    for protocol, segment in (("none", None), ("segmenter", _fake_segmenter)):
        ext = _MapSaliency(corner)
        res = at.run_rows(samples, pairs, ext, cfg, [protocol], [(False, False)], [0], segment, progress=False)
        fg = at.target_foregrounds(protocol, samples, ws, ext, cfg, segment)["ws"]
        assert np.array_equal(ext.seen[-2], ws["obj"])               # references: annotation
        assert np.array_equal(ext.seen[-1], fg)                      # targets: protocol foreground
        assert not np.array_equal(ext.seen[-1], ws["obj"])
        floor = res["floors"][protocol]["intra"]["per_affordance"]["grasp"]["iou"]
        full = at.target_foregrounds(protocol, samples, ws, ext, cfg, segment)["full"]
        want = np.mean([mask_iou(full[j], samples[j].affordance_masks[GRASP]) for _, j in pairs["intra"]["grasp"]])
        assert floor == pytest.approx(want)
    # gt vs gt-clip: the clipped row never predicts off the object, from the same scores.
    probs = {}
    res = at.run_rows(samples, pairs, _MapSaliency(), cfg, ["gt", "gt-clip"], [(False, False)], [0],
                      on_prob=lambda name, seed, job, prob: probs.setdefault((name, job[:3]), prob),
                      progress=False)
    for (name, (i, j, k)), prob in probs.items():
        got = res["scores"][(name, 0)][(i, j, UMD_AFFORDANCES[k])]
        clip = name.startswith("gt-clip")
        assert got == at.score_pair(prob, samples[j], k, clip)
    assert set(res["rows"]) == {"gt | classical", "gt-clip | classical"}


# ----------------------------------------------------------------------------- main + hook

def _write_umd_i(root):
    """Three knives (knife_03 with no cut pixels) and two scissors, 32 x 36 crops."""
    for name, shift, cut in (("knife_01", 0, True), ("knife_02", 1, True), ("knife_03", 2, False),
                             ("scissors_01", 0, True), ("scissors_02", 3, True)):
        img, obj, parts = _knife(32, 36, cut, shift)
        folder = root / "dataset" / name
        folder.mkdir(parents=True)
        stem = folder / f"{name}_00000001"
        rank = np.full(obj.shape + (7,), 9, np.uint8)
        for k, m in parts.items():
            rank[m, k] = 1
        cv2.imwrite(f"{stem}_rgb.jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
        cv2.imwrite(f"{stem}_mask.jpg", obj.astype(np.uint8) * 255)
        cv2.imwrite(f"{stem}_depth.png", np.full(obj.shape, 700, np.uint16))
        np.save(f"{stem}_label_rank.npy", rank)
    return root


def test_main_with_a_fake_segmenter_and_its_errors(tmp_path, monkeypatch, capsys):
    root = _write_umd_i(tmp_path / "umd")
    # A segmenter workdir that is not one: a clear error naming it, a non-zero exit.
    rc = umd_i.main(["--data", str(root), "--target-mask", "segmenter", "--segmenter-workdir",
                     str(tmp_path / "W")])
    assert rc == 2 and str(tmp_path / "W") in capsys.readouterr().err
    assert umd_i.main(["--data", str(tmp_path / "nowhere")]) == 2
    seen = []
    monkeypatch.setattr(umd_i, "load_segmenter", lambda w: seen.append(w) or _fake_segmenter)
    out = tmp_path / "out"
    rc = umd_i.main(["--data", str(root), "--target-mask", "segmenter", "--segmenter-workdir", "W",
                     "--extractor-arg", "size=32", "--set", *SETS, "--no-progress", "--out", str(out)])
    assert rc == 0 and seen == ["W"]
    res = json.loads((out / "results.json").read_text())
    assert res["preset"] == "affcorrs" and res["commit"] and res["target_masks"] == {
        "segmenter": at.MASK_PROTOCOLS["segmenter"]}
    # knife_03 has no cut: 2 intra pairs with it as reference, 2 as target; inter 2 + 2.
    cut = res["empty_part_counts"]["intra"]["cut"]
    assert cut == {"pairs": 8, "reference_empty": 2, "target_empty": 2, "kept": 4}
    assert res["pairs"] == {"intra": 8 + 4, "inter": 12 + 8}
    # The floor is the fake segmenter's box, scored at each crop's own size.
    floor = res["rows"]["segmenter | floor (its foreground)"]["intra"]["per_affordance"]["grasp"]["iou"]
    box = np.zeros((32, 36), bool)
    box[11:21, 3:29] = True
    want = np.mean([mask_iou(box, _knife(32, 36, True, s)[2][GRASP]) for s in (1, 0, 2, 0, 2, 1, 3, 0)])
    assert floor == pytest.approx(want)
    assert "segmenter | classical" in res["rows"]
    printed = capsys.readouterr().out
    assert "2 reference-empty, 2 target-empty" in printed and "targets with an empty foreground: 0" in printed


# ----------------------------------------------------------------------------- synthetic tuning data

def test_synthetic_crops_and_tuning_pairs(tmp_path):
    """eval.tune_affcorrs' crops of a rendered dataset: parts are the affordance image's
    bits on the object, crops are square, and no pair shows one physical instance twice
    (the two views of a scene hold the same objects)."""
    from eval import tune_affcorrs as tune
    from jaxtog.data.io import read_label_image
    from jaxtog.data.ocid import OCIDGrasp
    from sim.make_dataset import DatasetConfig, generate
    try:
        generate(tmp_path, DatasetConfig(scenes=2, seed=1, width=320, height=240), workers=1,
                 progress=False, reference=False)
    except Exception as e:  # noqa: BLE001 -- no GL context here
        pytest.skip(f"cannot render a scene on this machine: {e}")
    crops, skipped = tune.synthetic_crops(tmp_path, min_area=100)
    assert crops and sum(skipped.values()) >= 0
    for c in crops:
        h, w = c.image.shape[:2]
        assert h == w and c.masks.shape == (1, h, w) and c.masks[0].any()
        assert not (c.affordance_masks & ~c.masks[0]).any()
        assert not c.affordance_masks[len(UMD_AFFORDANCES):].any()
    # One crop against its scene: its part masks are the bits in the crop's window.
    reader = OCIDGrasp(tmp_path, None)
    name = crops[0].meta["name"]                                 # "<category>@<stem>#<instance>"
    stem, iid = name.split("@")[1].split("#")
    idx = next(i for i in range(len(reader)) if reader.paths(i)["rgb"].stem == stem)
    s, p = reader[idx], reader.paths(idx)
    inst = s.masks[list(s.meta["instance_ids"]).index(int(iid))]
    bits = read_label_image(p["sequence"] / "affordance" / p["rgb"].name)
    y, x, side = crops[0].meta["window"]
    win = (slice(y, y + side), slice(x, x + side))
    np.testing.assert_array_equal(crops[0].image, s.image[win])
    np.testing.assert_array_equal(crops[0].masks[0], inst[win])
    for k in range(len(UMD_AFFORDANCES)):
        np.testing.assert_array_equal(crops[0].affordance_masks[k], ((bits[win] >> k) & 1 > 0) & inst[win])
    pairs, counts = tune.tuning_pairs(crops, max_pairs=50)
    keys = [c.meta["instance"] for c in crops]
    assert counts["same_instance_dropped"] > 0
    assert all(keys[i] != keys[j] for per in pairs.values() for lst in per.values() for i, j in lst)
    assert tune.main(["--data", str(tmp_path / "UMD_i")]) == 2                     # never a test set
    assert tune.setting_objects({"config.crf": 0.25, "extractor.coord_weight": 0.5, "config.k_target": 40}) == (
        ["crf.gauss_compat=10.0", "crf.bilateral_compat=6.25", "k_target=40"], {"coord_weight": 0.5})


def test_a_protocol_with_no_scored_pair_is_none_not_nan():
    """No pair left anywhere: the means are None (JSON null, '-' in the table), never NaN."""
    import json
    res = at.summarise({}, {"intra": {"grasp": []}, "inter": {}})
    assert res["intra"]["mean_iou"] is None and res["inter"]["mean_fw"] is None
    seeds = at.over_seeds([res, res])
    assert seeds["intra"]["mean_iou"] is None and seeds["intra"]["mean_iou_std"] is None
    assert "NaN" not in json.dumps(seeds)
    table = umd_i.format_table({"affcorrs": seeds}, ["grasp"])
    assert "nan" not in table.lower() and "affcorrs" in table
    # one scored split, one empty: the scored mean stays a number
    mixed = at.over_seeds([at.summarise({(0, 1, "grasp"): (0.5, 0.4)}, {"intra": {"grasp": [(0, 1)]}, "inter": {}})])
    assert mixed["intra"]["mean_iou"] == 0.5 and mixed["inter"]["mean_iou"] is None
