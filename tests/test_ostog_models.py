"""OS-TOG's sub-model predictors: workdirs in, input-image pixels out."""
import dataclasses
import json

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.models.grasp_rcnn import GraspRCNNConfig, tiny_grasp_rcnn_config
from jaxtog.models.mask_rcnn import tiny_mask_rcnn_config
from jaxtog.ostog_models import GraspDetectorPredictor, MatcherEmbedder, SegmenterPredictor
from jaxtog.predict import model_config_from
from jaxtog.workdir import checkpoint_manager, save_checkpoint, write_config


def rendered_scene(root):
    """One rendered synthetic 320x240 scene (seed 3: marker, two bowls, frying pan) at
    ``root``, for the OS-TOG tests that need a real scene; skips without offscreen OpenGL."""
    import os
    from sim import make_dataset as md
    try:
        from sim.render import SceneRenderer
        SceneRenderer(64, 48).close()
    except Exception as e:  # no EGL/OSMesa here
        pytest.skip(f"no offscreen OpenGL (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'egl')}): {e}")
    md.generate(root, md.DatasetConfig(scenes=1, seed=3, views=("top",), max_objects=4, width=320, height=240,
                                       instances=2), workers=1, progress=False)
    return root


def model_section(config) -> dict:
    return {f.name: (dict(getattr(config, f.name)) if f.name == "loss_weights" else getattr(config, f.name))
            for f in dataclasses.fields(config)}


def write_workdir(path, config: dict, variables: dict) -> str:
    """A workdir as train.loop leaves it: config.json + one checkpoint of {params, extra}."""
    path.mkdir(parents=True, exist_ok=True)
    write_config(path, json.loads(json.dumps(config, default=list)))
    mngr = checkpoint_manager(path)
    extra = {k: v for k, v in variables.items() if k != "params"}
    save_checkpoint(mngr, 0, {"step": 0, "params": variables["params"], "extra": extra})
    mngr.wait_until_finished()
    mngr.close()
    return str(path)


def random_variables(model, *inputs, seed: int = 0, scale: float = 0.1) -> dict:
    """Random variables of the shapes ``model.init`` gives (no init compile: an init of
    even ResNet-tiny takes tens of seconds on this CPU)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), *inputs)
    return jax.tree.map(lambda s: jnp.asarray(rng.normal(0, scale, s.shape).astype(s.dtype)), shapes)


class StubSegmenter(nn.Module):
    """Fixed model-frame detections: one box (40, 20)-(80, 60) with a full mask."""

    config: object

    @nn.compact
    def detect(self, image):
        b, d = image.shape[0], self.config.max_detections
        bias = self.param("bias", nn.initializers.zeros, ())
        boxes = jnp.zeros((b, d, 4)).at[:, 0].set(jnp.array([40., 20., 80., 60.]))
        return {"boxes": boxes, "scores": jnp.zeros((b, d)).at[:, 0].set(0.95 + bias),
                "masks": jnp.zeros((b, d, 28, 28)).at[:, 0].set(1.0), "num_valid": jnp.full((b,), 1, jnp.int32)}


class StubGrasps(nn.Module):
    config: object

    @nn.compact
    def detect(self, image):
        b, d = image.shape[0], self.config.max_detections
        bias = self.param("bias", nn.initializers.zeros, ())
        g = jnp.zeros((b, d, 5)).at[:, 0].set(jnp.array([60., 40., 20., 10., 0.3]))
        return {"boxes": jnp.zeros((b, d, 4)).at[:, 0].set(jnp.array([50., 35., 70., 45.])),
                "scores": jnp.zeros((b, d)).at[:, 0].set(0.8 + bias), "classes": jnp.zeros((b, d), jnp.int32).at[:, 0].set(7),
                "grasps": g, "num_valid": jnp.full((b,), 1, jnp.int32)}


def test_predictors_map_model_frame_outputs_to_a_half_size_input():
    cfg = tiny_mask_rcnn_config()                            # model frame 128 x 160
    image = np.zeros((64, 80, 3), np.uint8)                  # scale 2 into the model
    seg = SegmenterPredictor(StubSegmenter(cfg), {"params": {"bias": jnp.zeros(())}})
    out = seg(image)
    assert out["num_valid"] == 1 and out["masks"].shape == (cfg.max_detections, 64, 80)
    np.testing.assert_allclose(out["boxes"][0], [20, 10, 40, 30])
    ys, xs = np.nonzero(out["masks"][0])
    assert (xs.min(), xs.max() + 1, ys.min(), ys.max() + 1) == (20, 40, 10, 30)
    assert not out["masks"][1:].any() and out["scores"][0] == pytest.approx(0.95)
    gcfg = tiny_grasp_rcnn_config()
    det = GraspDetectorPredictor(StubGrasps(gcfg), {"params": {"bias": jnp.zeros(())}})(image)
    np.testing.assert_allclose(det["grasps"][0], [30, 20, 10, 5, 0.3], rtol=1e-6)
    np.testing.assert_allclose(det["boxes"][0], [25, 17.5, 35, 22.5])
    assert det["classes"][0] == 7 and det["num_valid"] == 1 and not det["grasps"][1:].any()
    with pytest.raises(ValueError, match="uint8"):
        seg(image.astype(np.float32))


def test_packed_segment_masks_are_the_same_bits():
    cfg = tiny_mask_rcnn_config()
    image = np.zeros((64, 77, 3), np.uint8)                  # W not a multiple of 8
    variables = {"params": {"bias": jnp.zeros(())}}
    plain = SegmenterPredictor(StubSegmenter(cfg), variables)(image)
    packed = SegmenterPredictor(StubSegmenter(cfg), variables, pack_masks=True)(image)
    assert "masks" not in packed and packed["masks_packed"].shape == (cfg.max_detections, 64, 10)
    np.testing.assert_array_equal(np.unpackbits(packed["masks_packed"], axis=-1, count=77).astype(bool),
                                  plain["masks"])
    assert plain["masks"][0].any()
    np.testing.assert_array_equal(packed["scores"], plain["scores"])


def test_config_section_errors_name_the_file_and_field():
    with pytest.raises(ValueError, match=r"cfg.json: unknown model settings \['bogus'\]; GraspRCNNConfig has"):
        model_config_from({"model": {"bogus": 1}}, "cfg.json", GraspRCNNConfig)
    with pytest.raises(ValueError, match="cfg.json: needs a 'model' section of GraspRCNNConfig fields"):
        model_config_from({}, "cfg.json", GraspRCNNConfig)
    c = model_config_from({"model": {"image_size": [64, 96]}}, "x", GraspRCNNConfig)
    assert type(c) is GraspRCNNConfig and c.image_size == (64, 96)


def test_matcher_from_workdir_uses_the_frozen_reference_stream(tmp_path):
    from jaxtog.models.embedder import Embedder
    model = Embedder(trunk="resnet_tiny", embed_dim=8)
    x = jnp.zeros((1, 32, 32, 3), jnp.uint8)
    v0, v1 = random_variables(model, x, seed=0), random_variables(model, x, seed=1)
    cfg = {"model": {"trunk": "resnet_tiny", "embed_dim": 8, "norm": "group", "dtype": "float32"},
           "data": {"segment_size": 32}, "loss": {"reference_stream": "frozen"}}
    wd = write_workdir(tmp_path / "m", cfg, {"params": v1["params"], "reference": v0["params"]})
    emb = MatcherEmbedder.from_workdir(wd)
    imgs = np.random.default_rng(0).integers(0, 255, (3, 32, 32, 3)).astype(np.uint8)
    assert emb.segment_size == 32 and emb.step == 0
    # the restored streams are the saved parameters (same jitted function, so same numbers)
    want1, want0 = np.asarray(emb._apply(v1, imgs)), np.asarray(emb._apply(v0, imgs))
    np.testing.assert_array_equal(emb(imgs), want1)
    np.testing.assert_array_equal(emb.embed_references(imgs), want0)
    assert np.abs(want1 - want0).max() > 0.1
    np.testing.assert_allclose(np.linalg.norm(emb(imgs), axis=1), 1.0, atol=1e-5)
    cfg["data"] = {}
    write_config(tmp_path / "m", cfg)
    with pytest.raises(ValueError, match="data.segment_size"):
        MatcherEmbedder.from_workdir(wd)
