"""GSMRPredictor: resizing in, coordinates and masks back out, checkpoint loading."""
from __future__ import annotations

import json

import cv2
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.models.gsmr import GSMRCNN, GSMRConfig
from jaxtog.predict import (GSMRPredictor, cast_params_for_inference, boxes_to_input, grasps_to_input, letterbox, map_detections,
                            paste_mask_probs, paste_masks, prepare_target, restore_variables,
                            unpack_masks)

STUB_CONFIG = GSMRConfig(backbone="resnet_tiny", image_size=(64, 96), target_size=32, max_detections=4)


# ----------------------------------------------------------------------- pure mapping
def test_letterbox_scales_up_and_pads_bottom_right():
    img = np.full((30, 48, 3), 200, np.uint8)               # aspect 1.6 into 64 x 96 (1.5)
    out, scale = letterbox(img, (64, 96))
    assert out.shape == (64, 96, 3) and scale == pytest.approx(2.0)
    assert (out[:60] == 200).all() and (out[60:] == 0).all()
    same, s1 = letterbox(img, (30, 48))
    assert s1 == 1.0 and np.array_equal(same, img)


def test_box_and_grasp_mapping_hand_values():
    # A 320 x 240 input scaled x2 into 640 x 480: model-frame values halve.
    boxes = np.array([[[10, 10, 20, 20], [600, 400, 700, 500]]], np.float32)
    got = boxes_to_input(boxes, np.array([2.0]), 240, 320)
    np.testing.assert_allclose(got[0, 0], [5, 5, 10, 10])
    np.testing.assert_allclose(got[0, 1], [300, 200, 320, 240])        # clipped to the input
    grasps = np.array([[[100, 50, 40, 20, 0.3]]], np.float32)
    np.testing.assert_allclose(grasps_to_input(grasps, np.array([2.0]))[0, 0], [50, 25, 20, 10, 0.3], rtol=1e-6)
    jgot = boxes_to_input(jnp.asarray(boxes), jnp.asarray([2.0]), 240, 320)
    np.testing.assert_allclose(np.asarray(jgot), got)


def test_paste_known_pattern_into_hand_boxes():
    pat = np.random.default_rng(0).random((28, 28)) > 0.5
    probs = pat[None].astype(np.float32)
    # A box of exactly 28 x 28 pixels: every pixel centre lands on one mask cell.
    m = paste_masks(probs, np.array([[10., 20., 38., 48.]]), 64, 80)[0]
    assert m.shape == (64, 80)
    assert np.array_equal(m[20:48, 10:38], pat) and m.sum() == pat.sum()
    # Twice the size: each cell becomes a 2 x 2 block (bilinear 0.75 / 0.25 mix).
    m2 = paste_masks(probs, np.array([[4., 6., 60., 62.]]), 70, 80)[0]
    assert np.array_equal(m2[6:62, 4:60], np.kron(pat, np.ones((2, 2), bool))) and m2.sum() == 4 * pat.sum()
    # numpy and jnp agree; a degenerate box pastes nothing.
    mj = paste_masks(jnp.asarray(np.stack([probs[0], probs[0]])),
                     jnp.asarray([[10., 20., 38., 48.], [5., 5., 5., 9.]]), 64, 80)
    assert np.array_equal(np.asarray(mj[0]), m) and not np.asarray(mj[1]).any()


def test_paste_interior_matches_cv2_bilinear_resize():
    p = np.random.default_rng(1).random((28, 28)).astype(np.float32)
    got = paste_mask_probs(p[None], np.array([[5., 7., 50., 40.]]), 60, 60)[0]      # box 45 x 33
    ref = cv2.resize(p, (45, 33), interpolation=cv2.INTER_LINEAR)
    # cv2 replicates the border, the paste fades to 0 outside the box: compare the interior.
    np.testing.assert_allclose(got[8:39, 6:49], ref[1:-1, 1:-1], atol=1e-5)
    assert got[:6].max() == 0 and got[:, :4].max() == 0


def test_prepare_target_squares_with_mean_fill():
    t = np.full((10, 20, 3), 255, np.uint8)
    out = prepare_target(t, 32)
    assert out.shape == (32, 32, 3)
    assert (out[16, :] == 255).all() and tuple(out[0, 0]) == (124, 117, 104)
    assert prepare_target(out, 32) is out


# ----------------------------------------------------------------------- stand-in model
class StubDetector(nn.Module):
    """Fixed model-frame detections (the contract's detect output), one learnable bias."""

    config: GSMRConfig

    @nn.compact
    def detect(self, scene, target):
        b = scene.shape[0]
        d = self.config.max_detections
        bias = self.param("bias", nn.initializers.zeros, ())
        boxes = jnp.zeros((b, d, 4)).at[:, 0].set(jnp.array([20., 20., 40., 40.]))
        boxes = boxes.at[:, 1].set(jnp.array([90., 50., 96., 64.]))
        grasps = jnp.zeros((b, d, 5)).at[:, 0].set(jnp.array([30., 30., 10., 4., 0.5]))
        scores = jnp.zeros((b, d)).at[:, 0].set(0.9 + bias).at[:, 1].set(0.8)
        masks = jnp.zeros((b, d, 28, 28)).at[:, :2].set(1.0)
        # Record what reached the model: the target's mean in slot 2's score.
        scores = scores.at[:, 2].set(jnp.mean(target.astype(jnp.float32)) / 255.0)
        return {"boxes": boxes, "scores": scores, "masks": masks, "grasps": grasps,
                "num_valid": jnp.full((b,), 2, jnp.int32)}


@pytest.fixture(scope="module")
def stub_predictor():
    model = StubDetector(STUB_CONFIG)
    variables = {"params": {"bias": jnp.zeros(())}}
    return GSMRPredictor(STUB_CONFIG, variables, model=model)


def test_stub_predictions_map_back_to_a_half_size_input(stub_predictor):
    scene = np.zeros((32, 48, 3), np.uint8)                 # model frame is 2x this
    out = stub_predictor.predict(scene, np.zeros((12, 7, 3), np.uint8), return_logits=True)
    assert out["num_valid"] == 2
    np.testing.assert_allclose(out["boxes"][0], [10, 10, 20, 20])
    np.testing.assert_allclose(out["boxes"][1], [45, 25, 48, 32])       # clipped to 48 x 32
    np.testing.assert_allclose(out["grasps"][0], [15, 15, 5, 2, 0.5], rtol=1e-6)
    assert out["masks"].shape == (4, 32, 48) and out["masks"].dtype == bool
    assert out["masks"][0].sum() == 100 and out["masks"][0, 10:20, 10:20].all()
    assert not out["masks"][2:].any() and not out["boxes"][2:].any()    # invalid slots zero
    assert out["scores"][2] == 0                                        # past num_valid
    assert out["mask_logits"].shape == (4, 28, 28) and out["mask_logits"][0].min() > 10


def test_map_detections_without_grasps():
    """A segmenter's detections (no grasp head) map like GSMR-CNN's, with no grasps out."""
    det = {"boxes": jnp.array([[[20., 10., 60., 50.], [0., 0., 0., 0.]]]), "scores": jnp.array([[0.8, 0.3]]),
           "masks": jnp.ones((1, 2, 28, 28)), "num_valid": jnp.array([1]),
           "grasps": jnp.array([[[40., 30., 10., 4., 0.2], [1., 1., 1., 1., 1.]]])}
    mapped = jax.jit(map_detections, static_argnames=("height", "width"))    # one compile each, not per op
    full = mapped(det, jnp.array([2.0]), height=30, width=40)
    bare = mapped({k: v for k, v in det.items() if k != "grasps"}, jnp.array([2.0]), height=30, width=40)
    assert "grasps" not in bare and set(full) == set(bare) | {"grasps"}
    for k in bare:
        np.testing.assert_array_equal(np.asarray(bare[k]), np.asarray(full[k]))
    np.testing.assert_allclose(np.asarray(full["grasps"][0]), [[20, 15, 5, 2, 0.2], [0, 0, 0, 0, 0]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(bare["boxes"][0, 0]), [10, 5, 30, 25])
    assert int(np.asarray(bare["masks"][0, 0]).sum()) == 20 * 20 and not np.asarray(bare["masks"][0, 1]).any()


def test_stub_batch_equals_single_and_packing(stub_predictor):
    rng = np.random.default_rng(0)
    scenes = rng.integers(0, 256, (3, 40, 90, 3), dtype=np.uint8)        # scale 96/90, padded
    targets = [rng.integers(0, 256, (s, 20, 3), dtype=np.uint8) for s in (10, 20, 40)]
    batch = stub_predictor.predict_batch(scenes, targets)
    packed = stub_predictor.predict_batch(scenes, targets, packed_masks=True)
    assert np.array_equal(unpack_masks(packed["masks_packed"], 90), batch["masks"])
    one = stub_predictor.predict(scenes[1], targets[1])
    for k in ("boxes", "scores", "grasps", "masks"):
        np.testing.assert_allclose(batch[k][1], one[k], rtol=1e-6)
    np.testing.assert_allclose(batch["boxes"][0, 0], np.array([20, 20, 40, 40]) * 90 / 96, rtol=1e-5)
    with pytest.raises(ValueError, match="same-size"):
        stub_predictor.predict_batch([scenes[0], scenes[0][:20]], targets[:2])
    with pytest.raises(ValueError, match=r"\[H, W, 3\] uint8"):
        stub_predictor.predict(scenes[0].astype(np.float32), targets[0])


# ----------------------------------------------------------------------- real tiny model
TINY = GSMRConfig(backbone="resnet_tiny", image_size=(64, 96), target_size=32, fpn_channels=16,
                  fused_channels=16, rpn_channels=16, fc_dim=32, mask_head_channels=16,
                  mask_head_convs=1, rpn_pre_nms_topk_test=200, rpn_post_nms_topk=50,
                  max_detections=5, detection_score_threshold=0.0, dtype="float32",
                  anchor_scales=(8, 16, 32, 64, 128))


def random_variables(config: GSMRConfig, seed: int = 0):
    """Random He-normal params from shapes only (a real init compiles the whole train step)."""
    model = GSMRCNN(config)
    h, w = config.image_size
    t = config.target_size
    shapes = jax.eval_shape(lambda: model.init({"params": jax.random.key(0)}, np.zeros((1, h, w, 3), np.uint8),
                                               np.zeros((1, t, t, 3), np.uint8), method=GSMRCNN.detect))
    rng = np.random.default_rng(seed)

    def fill(path, s):
        name = jax.tree_util.keystr(path)
        if "scale" in name:
            return jnp.ones(s.shape, s.dtype)
        if "bias" in name:
            return jnp.zeros(s.shape, s.dtype)
        fan_in = max(int(np.prod(s.shape[:-1])), 1)
        return jnp.asarray(rng.normal(0, np.sqrt(2 / fan_in), s.shape), s.dtype)

    return jax.tree_util.tree_map_with_path(fill, shapes)


@pytest.fixture(scope="module")
def tiny_predictor():
    return GSMRPredictor(TINY, random_variables(TINY))


def test_tiny_model_outputs_map_back_from_model_frame(tiny_predictor):
    rng = np.random.default_rng(3)
    scene = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    target = rng.integers(0, 256, (20, 14, 3), dtype=np.uint8)
    out = tiny_predictor.predict(scene, target)
    s_in, t_in, scales = tiny_predictor.prepare([scene], [target])
    assert s_in.shape == (1, 64, 96, 3) and t_in.shape == (1, 32, 32, 3) and scales[0] == 2.0
    raw = jax.device_get(tiny_predictor._detect(tiny_predictor.variables, s_in, t_in))
    n = out["num_valid"]
    assert n == int(raw["num_valid"][0]) and n > 0
    np.testing.assert_allclose(out["boxes"][:n], np.clip(raw["boxes"][0, :n] / 2, 0, [48, 32, 48, 32]), rtol=1e-5)
    np.testing.assert_allclose(out["grasps"][:n, :4], raw["grasps"][0, :n, :4] / 2, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["grasps"][:n, 4], raw["grasps"][0, :n, 4], atol=1e-6)
    want = paste_masks(raw["masks"][0, :n], raw["boxes"][0, :n] / 2, 32, 48)
    assert out["masks"].shape == (5, 32, 48) and np.array_equal(out["masks"][:n], want)


def test_restore_variables_from_train_loop_checkpoint(tmp_path):
    from train.loop import TrainState, checkpoint_manager, save_checkpoint
    params = {"bias": jnp.asarray(0.25), "w": jnp.arange(6.0).reshape(2, 3)}
    state = TrainState(step=jnp.asarray(7, jnp.int32), params=params, opt_state={},
                       extra={"frozen_stats": {"mean": jnp.ones(3)}})
    mngr = checkpoint_manager(tmp_path)
    save_checkpoint(mngr, state)
    mngr.wait_until_finished()
    mngr.close()
    variables, step = restore_variables(tmp_path)
    assert step == 7
    np.testing.assert_allclose(variables["params"]["w"], params["w"])
    np.testing.assert_allclose(variables["frozen_stats"]["mean"], np.ones(3))
    with pytest.raises(FileNotFoundError, match="step 3"):
        restore_variables(tmp_path, step=3)
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        restore_variables(tmp_path / "nowhere")
    (tmp_path / "config.json").write_text(json.dumps({"model": {"image_size": [64, 96], "target_size": 32,
                                                                "max_detections": 4}}))
    pred = GSMRPredictor.from_workdir(tmp_path, model=StubDetector(STUB_CONFIG))
    assert pred.config.backbone == "resnet50"                         # defaults fill the rest
    from jaxtog.predict import model_config_from
    with pytest.raises(ValueError, match="unknown model settings"):
        model_config_from({"model": {"backbone": "resnet_tiny", "widht": 3}}, "x.json")
    with pytest.raises(ValueError, match="x.json: needs a 'model' section"):
        model_config_from({"train": {}}, "x.json")
    with pytest.raises(ValueError, match="x.json: model section: GSMRConfig: backbone"):
        model_config_from({"model": {"backbone": "vgg"}}, "x.json")
    assert pred.step == 7 and pred.config.image_size == (64, 96) and pred.config.max_detections == 4
    out = pred.predict(np.zeros((64, 96, 3), np.uint8), np.zeros((32, 32, 3), np.uint8))
    assert out["scores"][0] == pytest.approx(0.9 + 0.25)                # the restored bias


def test_cast_params_casts_what_the_layers_cast_and_keep_the_rest():
    from jaxtog.models.gsmr import init_variables, tiny_config
    shapes = jax.eval_shape(lambda k: init_variables(tiny_config(dtype="bfloat16"), k), jax.random.key(0))
    params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes["params"])
    cast = cast_params_for_inference(params, jnp.bfloat16)
    flat = {"/".join(getattr(k, "key", str(k)) for k in path): a.dtype
            for path, a in jax.tree_util.tree_flatten_with_path(cast)[0]}
    assert flat["backbone/conv1/kernel"] == jnp.bfloat16
    assert flat["fpn/output2/kernel"] == jnp.bfloat16 and flat["fpn/output2/bias"] == jnp.bfloat16
    assert flat["box_head/fc1/kernel"] == jnp.bfloat16
    assert flat["backbone/bn1/gn/scale"] == np.float32 and flat["mask_head/norm1/bias"] == np.float32
    assert flat["box_head/cls/kernel"] == np.float32 and flat["grasp_head/grasp/bias"] == np.float32


def test_predictor_casting_bf16_weights_once_agrees_to_bf16_rounding():
    """``cast_params=True`` casts conv/dense weights once; detections agree with those of
    the float32 masters to bf16 rounding (not bitwise: XLA may keep excess precision for
    weights cast inside the jit), the same instances in the same order."""
    cfg = TINY.replace(dtype="bfloat16")
    variables = random_variables(cfg, seed=1)
    cast, masters = GSMRPredictor(cfg, variables, cast_params=True), GSMRPredictor(cfg, variables)
    assert cast.variables["params"]["backbone"]["conv1"]["kernel"].dtype == jnp.bfloat16
    assert masters.variables["params"]["backbone"]["conv1"]["kernel"].dtype == jnp.float32
    rng = np.random.default_rng(4)
    scene = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    target = rng.integers(0, 256, (30, 24, 3), dtype=np.uint8)
    a, b = cast.predict(scene, target), masters.predict(scene, target)
    n = int(b["num_valid"])
    assert n > 0 and int(a["num_valid"]) == n
    np.testing.assert_allclose(a["boxes"][:n], b["boxes"][:n], rtol=0.02, atol=0.5)
    np.testing.assert_allclose(a["scores"][:n], b["scores"][:n], atol=0.02)
    # the random-weight grasp head's outputs reach hundreds of pixels and amplify rounding
    np.testing.assert_allclose(a["grasps"][:n, :4], b["grasps"][:n, :4], rtol=0.05, atol=3.0)
    assert (a["masks"][:n] == b["masks"][:n]).mean() > 0.97


def test_a_target_embedded_once_gives_the_same_detections(tiny_predictor):
    """issue 14: embed a target once, then detect it in many scenes without its pyramid.
    Embedded and direct give the same detections when the target batch has the same shape
    (on this CPU a batch-1 and a batch-2 conv of the same image differ by ~1e-4 relative,
    which the random-weight model amplifies, so only equal shapes are compared bit for bit).
    Three compiles of the tiny model: embed, detect_embedded, detect (each batch 2)."""
    from jaxtog.models.siamese import fuse_code
    from jaxtog.predict import TargetEmbedding
    rng = np.random.default_rng(5)
    scenes = [rng.integers(0, 256, (64, 96, 3), dtype=np.uint8) for _ in range(2)]
    targets = [rng.integers(0, 256, (20 + 3 * i, 14, 3), dtype=np.uint8) for i in range(2)]
    many = tiny_predictor.embed_targets(targets)
    assert isinstance(many, TargetEmbedding) and many.count == 2
    assert all(v.shape[:3] == (2, 1, 1) and v.dtype == jnp.float32 for v in many.codes.values())
    a, b = tiny_predictor.predict_batch(scenes, many), tiny_predictor.predict_batch(scenes, targets)
    assert b["num_valid"].min() > 0
    for k in ("boxes", "scores", "grasps", "num_valid", "masks"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # one embedding for all scenes: its code broadcast is the code given to each scene
    feats = jnp.asarray(rng.normal(size=(2, 5, 6, 8)), jnp.float32)
    code = jnp.asarray(rng.normal(size=(1, 1, 1, 8)), jnp.float32)
    np.testing.assert_array_equal(fuse_code(feats, code), fuse_code(feats, jnp.repeat(code, 2, axis=0)))
    with pytest.raises(ValueError, match="3 scenes but a TargetEmbedding of 2"):
        tiny_predictor.predict_batch(scenes + scenes[:1], many)
    with pytest.raises(ValueError, match="predict takes one target"):
        tiny_predictor.predict(scenes[0], many)
