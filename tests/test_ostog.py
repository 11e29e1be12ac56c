"""OS-TOG's reasoning with fake sub-models, on a hand-written database of odd-sized images.

The scene holds exact copies of the reference objects (one turned 90 degrees), so the
right answers are known: the matched segment, the kept rotation and the task region
(the reference's part, turned and moved into the scene).
"""
import json

import cv2
import numpy as np
import pytest

from jaxtog.models import affcorrs as ac
from jaxtog.ostog import OSTOG, ROTATIONS
from jaxtog.data.segments import magnified_segment

BLUE, RED, GREEN, DARK = (40, 60, 220), (220, 40, 40), (40, 200, 60), (20, 90, 30)
H, W = 170, 210


def _hammer_reference():
    """97 x 133 photo: blue handle (grasp), red head (pound) on a light background."""
    img = np.full((97, 133, 3), 230, np.uint8)
    handle = np.zeros((97, 133), bool)
    handle[44:55, 10:100] = True
    head = np.zeros((97, 133), bool)
    head[20:79, 100:126] = True
    img[handle], img[head] = BLUE, RED
    return img, handle | head, {"grasp": handle, "pound": head}


def _cup_reference():
    """61 x 75 photo: a green disc whose dark centre is the 'contain' part."""
    img = np.full((61, 75, 3), 230, np.uint8)
    obj = np.zeros((61, 75), np.uint8)
    inner = np.zeros((61, 75), np.uint8)
    cv2.circle(obj, (37, 30), 25, 1, -1)
    cv2.circle(inner, (37, 30), 14, 1, -1)
    obj, inner = obj > 0, inner > 0
    img[obj], img[inner] = GREEN, DARK
    return img, obj, {"contain": inner, "wrap-grasp": obj & ~inner}


def _write_png(path, arr):
    a = np.asarray(arr)
    cv2.imwrite(str(path), a[..., ::-1] if a.ndim == 3 else a.astype(np.uint8) * 255)


TASKS = [("transport", ""), ("hammering", "grasp"), ("handover", "NOT grasp"), ("pounding", "pound"),
         ("pouring", "NOT contain"), ("cutting", "cut")]


@pytest.fixture(scope="module")
def database(tmp_path_factory):
    """A user's own database: photos of any size, object and part masks, their tasks."""
    root = tmp_path_factory.mktemp("userdb")
    objects = []
    ball = np.zeros((40, 44), np.uint8)
    cv2.circle(ball, (22, 20), 15, 1, -1)
    ball_img = np.full((40, 44, 3), 230, np.uint8)
    ball_img[ball > 0] = (200, 200, 40)
    refs = {"hammer": _hammer_reference(), "cup": _cup_reference(),
            "ball": (ball_img, ball > 0, {"grasp": ball > 0})}      # all grasp: "NOT grasp" is empty
    for name, (img, obj, parts) in refs.items():
        _write_png(root / f"{name}.jpg" if name == "cup" else root / f"{name}.png", img)
        _write_png(root / f"{name}_mask.png", obj)
        affs = []
        for a, m in parts.items():
            _write_png(root / f"{name}_{a}.png", m)
            affs.append({"name": a, "mask_path": f"{name}_{a}.png"})
        objects.append({"name": name, "img_path": f"{name}.jpg" if name == "cup" else f"{name}.png",
                        "mask_path": f"{name}_mask.png", "affordances": affs})
    path = root / "database.json"
    path.write_text(json.dumps({"objects": objects, "tasks": [{"name": n, "constraints": c} for n, c in TASKS]}))
    return path


def _scene(hammer_turn: int = 1):
    """The hammer turned ``hammer_turn`` quarter turns counter-clockwise and the cup,
    pasted on a grey table; returns the image, instance masks and the parts' masks."""
    img = np.full((H, W, 3), 70, np.uint8)
    masks, parts = [], []
    himg, hobj, hparts = _hammer_reference()
    cimg, cobj, cparts = _cup_reference()
    for (ref_img, obj, ps), (y0, x0), turns in (((himg, hobj, hparts), (12, 14), hammer_turn),
                                                ((cimg, cobj, cparts), (95, 140), 0)):
        ys, xs = np.nonzero(obj)
        sl = np.s_[ys.min():ys.max() + 1, xs.min():xs.max() + 1]
        crop, m = np.rot90(ref_img[sl], turns), np.rot90(obj[sl], turns)
        full = np.zeros((H, W), bool)
        full[y0:y0 + m.shape[0], x0:x0 + m.shape[1]] = m
        img[full] = crop[m]
        masks.append(full)
        pm = {}
        for a, p in ps.items():
            q = np.zeros((H, W), bool)
            q[y0:y0 + m.shape[0], x0:x0 + m.shape[1]] = np.rot90(p[sl], turns)
            pm[a] = q
        parts.append(pm)
    return img, masks, parts


class FakeSegmenter:
    """Returns given masks (plus one low-score detection the threshold must drop)."""

    def __init__(self, masks, scores):
        self.masks, self.scores, self.calls = list(masks), list(scores), 0

    def __call__(self, image):
        self.calls += 1
        d = 6
        n = len(self.masks)
        out = {"boxes": np.zeros((d, 4), np.float32), "scores": np.zeros(d, np.float32),
               "masks": np.zeros((d,) + image.shape[:2], bool), "num_valid": n}
        for i, (m, s) in enumerate(zip(self.masks, self.scores)):
            ys, xs = np.nonzero(m)
            out["boxes"][i] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) if len(ys) else 0
            out["scores"][i], out["masks"][i] = s, m
        return out


def _unit(x):
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)


def fake_embed(crops):
    """Mostly a colour histogram (what the object is, whatever its pose), plus a weak
    4 x 4 layout of mean colours (how it is turned), L2-normalised."""
    x = np.asarray(crops, np.float32) / 255.0
    n, s = x.shape[:2]
    layout = _unit(x.reshape(n, 4, s // 4, 4, s // 4, 3).mean((2, 4)).reshape(n, -1))
    q = np.minimum((x * 4).astype(np.int64), 3)
    code = (q[..., 0] * 16 + q[..., 1] * 4 + q[..., 2]).reshape(n, -1)
    on = x.reshape(n, -1, 3).sum(-1) > 0
    hist = _unit(np.stack([np.bincount(c[m], minlength=64) for c, m in zip(code, on)]).astype(np.float32))
    return _unit(np.concatenate([3 * hist, layout], axis=1))


class CountingEmbed:
    def __init__(self):
        self.shapes = []

    def __call__(self, crops):
        self.shapes.append(np.shape(crops))
        return fake_embed(crops)


class FakeGrasps:
    def __init__(self, grasps, scores):
        self.grasps, self.scores = np.asarray(grasps, np.float32).reshape(-1, 5), np.asarray(scores, np.float32)

    def __call__(self, image):
        d = 10
        n = len(self.scores)
        out = {"grasps": np.zeros((d, 5), np.float32), "scores": np.zeros(d, np.float32),
               "classes": np.zeros(d, np.int32), "boxes": np.zeros((d, 4), np.float32), "num_valid": n}
        out["grasps"][:n], out["scores"][:n], out["classes"][:n] = self.grasps, self.scores, 1
        return out


class GeometricTransfer:
    """A perfect transfer for exact copies: the reference part turned by the angle is
    the target's part (both crops are magnified the same way). Records its inputs."""

    def __init__(self):
        self.calls = []

    def __call__(self, key, ref_image, ref_obj, ref_part, angle, tgt_image, tgt_mask):
        self.calls.append({"key": key, "part": ref_part.copy(), "obj": ref_obj.copy(), "angle": angle})
        _, ms = ac.rotate(ref_image, np.stack([ref_obj, ref_part]), angle)
        return cv2.resize(ms[1].astype(np.float32), tgt_mask.shape[::-1], interpolation=cv2.INTER_LINEAR)


def _centre(mask):
    """The centre of the mask pixel nearest the mask's centroid."""
    ys, xs = np.nonzero(mask)
    k = np.argmin((ys - ys.mean()) ** 2 + (xs - xs.mean()) ** 2)
    return float(xs[k]) + 0.5, float(ys[k]) + 0.5


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _pipeline(database, turn=1, grasps=None, scores=None, transfer=None, **kw):
    img, masks, parts = _scene(turn)
    # order: cup first, then the hammer, then a weak detection on the hammer's head
    seg = FakeSegmenter([masks[1], masks[0], parts[0]["pound"]], [0.97, 0.95, 0.4])
    if grasps is None:
        hc, cc = _centre(parts[0]["grasp"]), _centre(parts[0]["pound"])
        grasps = [(*hc, 20, 8, 0.0), (*cc, 20, 8, 0.0), (5.5, 5.5, 10, 5, 0.0), (*_centre(parts[1]["contain"]), 9, 4, 0.)]
        scores = [0.8, 0.9, 0.99, 0.7]
    ostog = OSTOG(seg, CountingEmbed(), FakeGrasps(grasps, scores), database, transfer=transfer or GeometricTransfer(),
                  **kw)
    return ostog, img, masks, parts, seg


@pytest.mark.parametrize("task,want", [("hammering", "grasp"), ("handover", "NOT grasp"), ("transport", "all"),
                                       ("pounding", "pound"), ("pouring", "all")])
def test_every_relation_kind_gives_the_right_region(database, task, want):
    ostog, img, masks, parts, _ = _pipeline(database)
    res = ostog.predict(img, "hammer", task)
    assert res.status == "ok", res.summary()
    assert res.chosen_segment == 1 and res.rotation == 90          # the hammer, turned a quarter (CCW)
    gt = {"grasp": parts[0]["grasp"], "pound": parts[0]["pound"], "NOT grasp": masks[0] & ~parts[0]["grasp"],
          "all": masks[0]}[want]
    assert _iou(res.task_region, gt) > 0.9, _iou(res.task_region, gt)
    assert not (res.task_region & ~masks[0]).any()
    # the most confident candidate whose centre is in the region (the 0.99 one is on the table)
    best = {"grasp": 0, "pound": 1, "NOT grasp": 1, "all": 1}[want]
    np.testing.assert_allclose(res.grasp, ostog.detect_grasps.grasps[best])
    assert res.grasp_score == pytest.approx(ostog.detect_grasps.scores[best])
    # the reference region handed over follows the constraint
    db = ostog.database.objects["hammer"]
    want_ref = {"grasp": db.parts["grasp"], "pound": db.parts["pound"], "NOT grasp": db.mask & ~db.parts["grasp"],
                "all": db.mask}[want]
    np.testing.assert_array_equal(res.reference_region, want_ref)
    calls = ostog.transfer.calls
    if want == "all":      # whole object: the matched segment itself, nothing transferred
        assert not calls
        np.testing.assert_array_equal(res.task_region, masks[0])
    else:
        ref = ostog.reference("hammer")
        np.testing.assert_array_equal(calls[0]["part"], ref.transform.to_segment(want_ref))
        assert calls[0]["angle"] == 90


def test_in_region_flags_and_the_threshold(database):
    ostog, img, masks, parts, _ = _pipeline(database)
    res = ostog.predict(img, "hammer", "hammering")
    # candidates come sorted by score: 0.99 (table), 0.9 (head), 0.8 (handle), 0.7 (cup)
    np.testing.assert_allclose(res.candidates.scores, [0.99, 0.9, 0.8, 0.7], rtol=1e-6)
    assert res.in_region.tolist() == [False, False, True, False]
    np.testing.assert_allclose(res.in_region_candidates.scores, [0.8], rtol=1e-6)
    # a candidate at exactly 0.5 is not one (> 0.5), even inside the region
    hc = _centre(parts[0]["grasp"])
    ostog2, *_ = _pipeline(database, grasps=[(*hc, 20, 8, 0.0)], scores=[0.5])
    res2 = ostog2.predict(img, "hammer", "hammering")
    assert len(res2.candidates) == 0 and res2.status == "no_grasp_in_region"


def test_rotation_choice_includes_zero_and_follows_the_scene(database):
    for turn, want in ((0, 0), (1, 90), (2, 180), (3, 270)):
        ostog, img, masks, parts, _ = _pipeline(database, turn=turn)
        res = ostog.predict(img, "hammer", "hammering")
        assert res.rotation == want, (turn, res.rotation_distances)
        assert int(np.argmin(res.rotation_distances)) == ROTATIONS.index(want)
        assert _iou(res.task_region, parts[0]["grasp"]) > 0.85


def test_rotation_choice_with_a_fake_embedder_preferring_135(database):
    ostog, img, *_ = _pipeline(database)
    scene = ostog.analyse(img)
    e = np.eye(8, dtype=np.float32)
    ostog.embed_reference = lambda x: np.concatenate([e, np.zeros((len(x) - 8, 8), np.float32)])
    ostog._references.clear()
    scene.embeddings = np.tile(e[ROTATIONS.index(135)], (len(scene.segments), 1))
    angle, d = ostog.choose_rotation(scene, 0, "hammer")
    assert angle == 135 and d[ROTATIONS.index(135)] == pytest.approx(0.0)


def test_matching_over_the_reference_turns_is_an_option(database):
    """The stored reference is nearer the cup's segment; the hammer's segment is its 90 degree
    turn exactly. OS-TOG's rule picks the cup, ``match_rotations`` the hammer."""
    ostog, img, *_ = _pipeline(database)
    scene = ostog.analyse(img)                  # segments: cup, hammer
    e = np.eye(9, dtype=np.float32)
    ostog.embed_reference = lambda x: np.concatenate([e[:8], np.zeros((len(x) - 8, 9), np.float32)])
    ostog._references.clear()
    scene.embeddings = np.stack([_unit(e[0] + e[8]), e[ROTATIONS.index(90)]])
    d, chosen, status = ostog.match(scene, "hammer")
    assert chosen == 0 and status == "ok" and d[1] == pytest.approx(np.sqrt(2))
    d, chosen, _ = ostog.match(scene, "hammer", rotations=True)
    assert chosen == 1 and d[1] == pytest.approx(0.0) and d[0] == pytest.approx(np.sqrt(2 - np.sqrt(2)))
    ostog.match_rotations = True                # the pipeline's own setting is the default
    assert ostog.match(scene, "hammer")[1] == 1 and ostog.match(scene, "hammer", rotations=False)[1] == 0


def test_segments_are_embedded_in_one_padded_call_and_threshold_drops(database):
    ostog, img, masks, parts, seg = _pipeline(database, max_segments=4)
    scene = ostog.analyse(img)
    assert len(scene.segments) == 2 and scene.dropped["below segment threshold"] == 1
    assert ostog.embed.shapes == [(4, 256, 256, 3)]
    # the matcher's crops are the training segments' crops
    crop, _, _ = magnified_segment(img, masks[0], 256)
    np.testing.assert_array_equal(scene.crops[1], crop)
    ostog.reason(scene, "hammer", "hammering")
    ostog.reason(scene, "cup", "transport")
    # + the 8 turned references of each object (2 calls of 4: one shape), then cached
    assert ostog.embed.shapes == [(4, 256, 256, 3)] * 5
    ostog.reason(scene, "hammer", "handover")
    assert len(ostog.embed.shapes) == 5 and seg.calls == 1
    res = ostog.reason(scene, "cup", "pouring")               # NOT contain on the cup: the ring
    assert res.chosen_segment == 0
    assert _iou(res.task_region, masks[1] & ~parts[1]["contain"]) > 0.85
    assert set(res.timings_ms) >= {"segment", "magnify", "embed", "grasps", "reference", "match", "transfer",
                                   "select", "total"}


class PackedSegmenter(FakeSegmenter):
    """FakeSegmenter's answer with its masks bit-packed along W (SegmenterPredictor(pack_masks=True))."""

    def __call__(self, image):
        out = super().__call__(image)
        out["masks_packed"] = np.packbits(out.pop("masks"), axis=-1)
        return out


def test_bit_packed_segments_give_the_same_scene_and_answer(database):
    img, masks, parts = _scene()
    # an empty mask above the threshold too: it must be dropped from the packed bytes alone
    ms, sc = [masks[1], np.zeros_like(masks[0]), masks[0], parts[0]["pound"]], [0.97, 0.96, 0.95, 0.4]
    hc = _centre(parts[0]["grasp"])
    answers = []
    for seg in (FakeSegmenter(ms, sc), PackedSegmenter(ms, sc)):
        ostog = OSTOG(seg, CountingEmbed(), FakeGrasps([(*hc, 20, 8, 0.0)], [0.8]), database,
                      transfer=GeometricTransfer())
        scene = ostog.analyse(img)
        answers.append((scene, ostog.reason(scene, "hammer", "hammering")))
    (a, ra), (b, rb) = answers
    assert b.dropped == a.dropped and a.dropped["empty mask"] == 1
    np.testing.assert_array_equal(b.segments.masks, a.segments.masks)
    assert b.segments.masks.dtype == bool and b.segments.masks.shape[1:] == img.shape[:2]
    np.testing.assert_array_equal(b.crops, a.crops)
    assert rb.status == ra.status == "ok"
    np.testing.assert_array_equal(rb.grasp, ra.grasp)
    np.testing.assert_array_equal(rb.task_region, ra.task_region)

    class Narrow(PackedSegmenter):                  # packed for another width: a clear error
        def __call__(self, image):
            out = super().__call__(image)
            out["masks_packed"] = out["masks_packed"][..., :-1]
            return out
    with pytest.raises(ValueError, match="packed masks"):
        OSTOG(Narrow(ms, sc), CountingEmbed(), FakeGrasps([], []), database,
              transfer=GeometricTransfer()).analyse(img)


def test_a_grasp_detector_that_dispatches_runs_while_the_host_magnifies(database):
    """A detector with dispatch / fetch (jaxtog.ostog_models' predictors) is started right after
    the segments come back and collected after the embedding; the scene and answer are those
    of the plain call."""
    img, masks, parts = _scene()
    order = []

    class Logged(CountingEmbed):
        def __call__(self, crops):
            order.append("embed")
            return super().__call__(crops)

    class Dispatching(FakeGrasps):
        def dispatch(self, image):
            order.append("dispatch")
            return {"image": image}

        def fetch(self, pending):
            order.append("fetch")
            return FakeGrasps.__call__(self, pending["image"])

        def __call__(self, image):
            raise AssertionError("the pipeline should dispatch and fetch")

    hc, cc = _centre(parts[0]["grasp"]), _centre(parts[0]["pound"])
    g, sc = [(*hc, 20, 8, 0.0), (*cc, 20, 8, 0.0)], [0.8, 0.9]
    seg = [masks[1], masks[0]], [0.97, 0.95]
    answers = []
    for grasps in (FakeGrasps(g, sc), Dispatching(g, sc)):
        ostog = OSTOG(FakeSegmenter(*seg), Logged(), grasps, database, transfer=GeometricTransfer())
        order.clear()
        scene = ostog.analyse(img)
        seen = list(order)
        answers.append((scene, ostog.reason(scene, "hammer", "hammering"), seen))
    (a, ra, oa), (b, rb, ob) = answers
    assert oa == ["embed"] and ob == ["dispatch", "embed", "fetch"]
    np.testing.assert_array_equal(b.candidates.grasps, a.candidates.grasps)
    np.testing.assert_array_equal(b.candidates.scores, a.candidates.scores)
    assert rb.status == ra.status == "ok"
    np.testing.assert_array_equal(rb.grasp, ra.grasp)
    assert b.timings_ms["grasps"] >= 0 and set(b.timings_ms) == set(a.timings_ms)


def test_magnify_bench_times_both_contracts(database):
    """eval/bench_ostog_magnify.py on the test scene: bool and packed give the same crops
    (it checks) and every setting is timed."""
    from eval import bench_ostog_magnify as bm
    img, masks, _ = _scene()
    res = bm.measure(img, masks, database, repeats=1, rounds=1)
    assert set(res) == {"bool", "packed", "1 thread", "pool"} and all(v[0] > 0 for v in res.values())


def test_no_segment_no_match_and_no_grasp_are_outcomes(database):
    img, masks, parts = _scene()
    empty = OSTOG(FakeSegmenter([], []), fake_embed, FakeGrasps([], []), database, transfer=GeometricTransfer())
    res = empty.predict(img, "hammer", "hammering")
    assert res.status == "no_segment" and res.grasp is None and res.chosen_segment == -1 and res.message
    weak = OSTOG(FakeSegmenter([masks[0]], [0.5]), fake_embed, FakeGrasps([], []), database,
                 transfer=GeometricTransfer())
    assert weak.predict(img, "hammer", "hammering").status == "no_segment"
    ostog, *_ = _pipeline(database, max_match_distance=1e-6)
    res = ostog.predict(img, "hammer", "hammering")
    assert res.status == "no_match" and res.chosen_segment == -1 and len(res.match_distances) == 2
    ostog, *_ = _pipeline(database, grasps=[(5.5, 5.5, 10, 5, 0.0)], scores=[0.99])
    res = ostog.predict(img, "hammer", "hammering")
    assert res.status == "no_grasp_in_region" and res.grasp is None and res.task_region.any()
    assert "ok" not in res.summary().split(":")[2]
    # "NOT grasp" of an object that is all grasp: an empty region, said so
    ostog, *_ = _pipeline(database)
    res = ostog.predict(img, "ball", "handover")
    assert res.status == "no_grasp_in_region" and not res.task_region.any()
    assert "task region is empty" in res.message and not ostog.transfer.calls


def test_non_finite_embeddings_are_an_error(database):
    img, masks, _ = _scene()
    bad = OSTOG(FakeSegmenter([masks[0]], [0.95]), lambda x: np.full((len(x), 4), np.nan, np.float32),
                FakeGrasps([], []), database, transfer=GeometricTransfer())
    with pytest.raises(FloatingPointError, match="non-finite embeddings for 1 of 1 segments"):
        bad.predict(img, "hammer", "hammering")


def test_bad_names_list_the_known_ones_before_any_compute(database):
    ostog, img, masks, parts, seg = _pipeline(database)
    with pytest.raises(ValueError, match=r"unknown object 'spoon'.*known objects: hammer, cup, ball"):
        ostog.predict(img, "spoon", "hammering")
    with pytest.raises(ValueError, match=r"unknown task 'sawing'.*known tasks: transport, hammering"):
        ostog.predict(img, "hammer", "sawing")
    with pytest.raises(ValueError, match=r"'cutting' needs affordance 'cut'.*'hammer' lacks \(it has: grasp, pound\)"):
        ostog.predict(img, "hammer", "cutting")
    assert seg.calls == 0 and not ostog.embed.shapes
    with pytest.raises(ValueError, match=r"\[H, W, 3\] uint8"):
        ostog.predict(img.astype(np.float32), "hammer", "hammering")


@pytest.mark.slow
def test_real_affcorrs_transfers_the_part_onto_the_matched_object(database):
    """The default transfer (AffCorrs, classical extractor) on the turned hammer."""
    from jaxtog.models.extractors import make_extractor
    cfg = ac.AffCorrsConfig(kmeans_iters=30, k_target=16, k_target_bg=8)
    img, masks, parts = _scene(1)
    ostog = OSTOG(FakeSegmenter([masks[1], masks[0]], [0.97, 0.95]), fake_embed,
                  FakeGrasps([(*_centre(parts[0]["grasp"]), 20, 8, 0.0)], [0.8]), database,
                  make_extractor("classical"), affcorrs_config=cfg)
    scene = ostog.analyse(img)
    res = ostog.reason(scene, "hammer", "hammering")
    assert res.rotation == 90 and res.status == "ok", res.summary()
    assert _iou(res.task_region, parts[0]["grasp"]) > 0.6, _iou(res.task_region, parts[0]["grasp"])
    res = ostog.reason(scene, "hammer", "handover")
    assert _iou(res.task_region, parts[0]["pound"]) > 0.6, _iou(res.task_region, parts[0]["pound"])
    # two reference regions encoded, the one target segment encoded once
    assert len(ostog.transfer._refs) == 2 and len(ostog.transfer._targets) == 1


def test_segment_round_trip_is_exact_where_nearest_is_not():
    """A small disc magnified to 256 and mapped back: bilinear (SegmentTransform.to_source's
    default, what the pipeline uses) gives it back; the nearest resize shifts it."""
    img = np.zeros((60, 80, 3), np.uint8)
    m = np.zeros((60, 80), np.uint8)
    cv2.ellipse(m, (37, 29), (9, 5), 30, 0, 360, 1, -1)
    m = m > 0
    img[m] = 200
    _, crop_mask, t = magnified_segment(img, m, 256)
    assert _iou(t.to_source(crop_mask.astype(np.float32)), m) == 1.0
    assert _iou(t.to_source(crop_mask), m) == 1.0
    assert _iou(t.to_source(crop_mask, method="nearest"), m) < 0.95
    back = t.to_segment(m)
    assert _iou(back, crop_mask) > 0.97


@pytest.mark.parametrize("flip", [False, True])
def test_flip_search_transfers_from_the_pose_nearest_the_target(monkeypatch, flip):
    """With ``flip_search`` both the reference and its mirror are encoded and the one whose
    pooled embedding is nearer the target's is transferred; without it, only the reference."""
    import jax.numpy as jnp
    from jaxtog.models.extractors import make_extractor
    from jaxtog.ostog import PartTransfer
    pt = PartTransfer(make_extractor("classical"), flip_search=flip)
    seen = {}

    def encode_reference(image, obj, part, poses):
        seen["poses"] = poses
        return {"embed": jnp.eye(2)[:len(poses)], "part": jnp.array([[1.0], [2.0]])[:len(poses)]}

    monkeypatch.setattr(pt.affcorrs, "encode_reference", encode_reference)
    monkeypatch.setattr(pt.affcorrs, "encode_target", lambda image, mask: {"embed": jnp.eye(2)[1:],
                                                                          "labels": jnp.zeros((1, 3))})
    monkeypatch.setattr(ac, "transfer_onto_target", lambda ref, tgt, cfg: ref["part"][:, :, None] * jnp.ones((1, 4, 4)))
    monkeypatch.setattr(ac, "paste_back", lambda prob, shape: prob)
    blank = np.zeros((4, 4, 3), np.uint8)
    out = pt("key", blank, np.ones((4, 4), bool), np.ones((4, 4), bool), 90, blank, np.ones((4, 4), bool))
    assert seen["poses"] == (((90, False), (90, True)) if flip else ((90, False),))
    np.testing.assert_array_equal(out, np.full((4, 4), 2.0 if flip else 1.0))   # the mirror is nearer


def test_transfer_rotation_search_ignores_the_pipeline_angle_and_encodes_once(monkeypatch):
    """``rotation_search``: every AffCorrs turn is encoded once per reference region, whatever
    angle the pipeline passes, and the turn nearest the target (pooled embedding) is used."""
    import jax.numpy as jnp
    from jaxtog.models.extractors import make_extractor
    from jaxtog.ostog import PartTransfer
    pt = PartTransfer(make_extractor("classical"), rotation_search=True)
    calls = []

    def encode_reference(image, obj, part, poses):
        calls.append(poses)
        n = len(poses)
        return {"embed": jnp.eye(n), "part": jnp.arange(n, dtype=jnp.float32)[:, None]}

    monkeypatch.setattr(pt.affcorrs, "encode_reference", encode_reference)
    monkeypatch.setattr(pt.affcorrs, "encode_target", lambda image, mask: {"embed": jnp.eye(8)[3:4],
                                                                          "labels": jnp.zeros((1, 3))})
    monkeypatch.setattr(ac, "transfer_onto_target", lambda ref, tgt, cfg: ref["part"][:, :, None] * jnp.ones((1, 4, 4)))
    monkeypatch.setattr(ac, "paste_back", lambda prob, shape: prob)
    blank, full = np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), bool)
    for angle in (0, 90):
        out = pt("key", blank, full, full, angle, blank, full)
        np.testing.assert_array_equal(out, np.full((4, 4), 3.0))        # turn 3 (135 degrees) is nearest
    assert len(calls) == 1 and calls[0] == ac.pose_hypotheses(True, False, pt.affcorrs.config.angles)
