"""GSMR-CNN assembly on the tiny config (CPU): init tree, a few optimiser steps that
lower the loss, detect() outputs. One image shape (128x160, target 32) for every test,
so each function compiles once."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from detector_helpers import train_trace
from jaxtog.models.gsmr import GSMRCNN, compile_once, dummy_batch, init_variables, tiny_config

STEPS = 16


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_config(max_detections=100)
    variables = init_variables(cfg, jax.random.key(0))
    batch = dummy_batch(cfg, 2, 0)
    return cfg, GSMRCNN(cfg), variables, batch


def _shapes(tree):
    return jax.tree.map(lambda x: (x.shape, x.dtype), tree)


def test_init_variables_match_full_init(setup):
    cfg, model, variables, batch = setup
    full = jax.eval_shape(lambda k: model.init({"params": k, "sample": k}, batch, train=True), jax.random.key(1))
    assert _shapes(full) == _shapes(variables)
    assert set(variables) == {"params"}
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(variables))
    # frozen_bn keeps its statistics in their own, non-trainable collection; the conv
    # grasp tower builds and gives the same loss terms (traced only, not compiled).
    fcfg = cfg.replace(norm="frozen_bn", grasp_head="conv")
    fm = GSMRCNN(fcfg)
    fv = jax.eval_shape(lambda k: fm.init({"params": k, "sample": k}, batch), jax.random.key(1))
    assert set(fv) == {"params", "frozen_stats"}
    assert set(fv["frozen_stats"]["backbone"]["bn1"]) == {"scale", "bias", "mean", "var"}
    losses, _ = jax.eval_shape(lambda v: fm.apply(v, batch, rngs={"sample": jax.random.key(0)}), fv)
    assert set(losses) == {"rpn_class", "rpn_box", "class", "box", "mask", "grasp", "total"}


def test_training_steps_lower_the_loss(setup):
    cfg, model, variables, batch = setup
    history = train_trace(model, variables, batch, optax.adam(1e-3), STEPS)
    for row in history:
        assert all(np.isfinite(v) for v in row.values()), row
    first, last = history[0], history[-1]
    w = cfg.loss_weights
    np.testing.assert_allclose(first["total"], sum(w[k] * first[k] for k in w), rtol=1e-5)
    assert first["mask"] > 0 and first["grasp"] > 0 and first["rpn_class"] > 0
    assert last["num_pos_rois"] >= 1                   # GT boxes are always candidates
    assert last["total"] < 0.75 * first["total"], [h["total"] for h in history]
    for k in ("rpn_class", "rpn_box", "class", "mask", "grasp"):
        assert last[k] < first[k], (k, [h[k] for h in history])


def test_detect_outputs(setup):
    cfg, model, variables, batch = setup
    fn = compile_once(lambda v, s, t: model.apply(v, s, t, method=GSMRCNN.detect, score_threshold=0.0),
                      variables, batch["scene"], batch["target"])
    out = {k: np.asarray(v) for k, v in fn(variables, batch["scene"], batch["target"]).items()}
    b, d = 2, cfg.max_detections
    h, w = cfg.image_size
    assert out["boxes"].shape == (b, d, 4) and out["scores"].shape == (b, d)
    assert out["masks"].shape == (b, d, 28, 28) and out["grasps"].shape == (b, d, 5)
    assert out["num_valid"].shape == (b,) and out["num_valid"].dtype == np.int32
    for i in range(b):
        n = int(out["num_valid"][i])
        assert 0 < n < d                         # NMS at 0.5 leaves fewer than 100 of 100 proposals
        s = out["scores"][i]
        assert np.all(np.diff(s[:n]) <= 1e-6) and np.all(s[:n] > 0)
        bx = out["boxes"][i, :n]
        assert np.all(bx[:, 2] > bx[:, 0]) and np.all(bx[:, 3] > bx[:, 1])
        assert bx.min() >= 0 and np.all(bx[:, [0, 2]] <= w) and np.all(bx[:, [1, 3]] <= h)
        m = out["masks"][i, :n]
        assert m.min() >= 0 and m.max() <= 1
        assert np.all(out["grasps"][i, :n, 4] >= -np.pi / 2) and np.all(out["grasps"][i, :n, 4] < np.pi / 2)
        for k in ("boxes", "scores", "masks", "grasps"):
            assert not np.any(out[k][i, n:]), k   # padding slots are zero
