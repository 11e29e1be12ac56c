"""The two-stage detector core (jaxtog.models.detector) and what its refactor kept.

The expected values below were recorded from the code BEFORE the core existed
(jaxtog/models/gsmr.py and mask_rcnn.py at commit 0f31b2c, run from a copy outside the
repository, float32 on the CPU): the parameter tree of each assembly and a fixed-seed
trace of every loss term over 5 SGD steps. The refactored assemblies reproduce them
(bit for bit on the machine they were recorded on), so existing checkpoints load and
GSMR-CNN learns what it learned before.

Across CPUs the comparison cannot be bitwise: XLA's CPU code differs between CPUs, so
the first forward pass moves by float rounding (~5e-7 relative, the AVX2 CPU of
2026-12-23 against the CPU of the recording), and training on one batch amplifies it
through the discrete choices (top-k proposals, sampled RoIs): up to 1.1 % apart within
the 5 steps on the 2-core AVX2 machine of 2026-12-23, where the original code (commit 0f31b2c, run beside this one) and
the refactored code still agree bit for bit. So step 0 (the function and, for GSMR-CNN,
its gradient per module) is held to rounding and the later steps to a few percent.
"""
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxtog.models import detector as D
from detector_helpers import train_trace
from jaxtog.models.gsmr import GSMRCNN, GSMRConfig, compile_once, dummy_batch, init_variables, tiny_config
from jaxtog.models.mask_rcnn import (MaskRCNN, MaskRCNNConfig, dummy_mask_rcnn_batch, init_mask_rcnn_variables,
                                     tiny_mask_rcnn_config)

# ------------------------------------------------------------------ recorded (original code)
GSMR_TREE = {"count": 102, "size": 475117, "abs_sum": 17424.89871927032,
             "sha256": "9d76694122007484cddb3af4e9b890cdd3dd60aa5912ff213946ce38c959ea04"}
MASK_TREE = {"count": 86, "size": 247027, "abs_sum": 12145.15099341929,
             "sha256": "e5eb2354bf46f16fd7dd516484c68b9e07ac2aaa913b52a9d96f1f18872135e0"}
GSMR_TERMS = ("box", "class", "grasp", "mask", "rpn_box", "rpn_class", "total", "num_pos_anchors",
              "num_pos_rois", "num_valid_proposals", "proposal_recall", "roi_class_accuracy")
GSMR_TRACE = [
    (0.17140236496925354, 0.6619758009910583, 0.04242973029613495, 0.7915115356445312, 0.6563649773597717, 0.6972349882125854, 3.6952147483825684, 24.5, 6.5, 100.0, 0.20000000298023224, 0.71875),
    (0.1683996319770813, 0.5680158734321594, 0.025888528674840927, 0.7621549367904663, 0.6468086242675781, 0.6912119388580322, 3.450202226638794, 24.5, 6.5, 100.0, 0.20000000298023224, 0.796875),
    (0.2902417778968811, 0.5640101432800293, 0.032789599150419235, 0.7425708770751953, 0.6336637735366821, 0.6923028826713562, 3.4899160861968994, 24.5, 7.5, 100.0, 0.30000001192092896, 0.765625),
    (0.3916926681995392, 0.5897856950759888, 0.03333226591348648, 0.7193125486373901, 0.6582607626914978, 0.6917476654052734, 3.5707175731658936, 24.5, 9.0, 100.0, 0.5, 0.71875),
    (0.4235549867153168, 0.5889536738395691, 0.02749621495604515, 0.7066448330879211, 0.6513906717300415, 0.6897076368331909, 3.5628809928894043, 24.5, 9.5, 100.0, 0.5, 0.703125),
]
MASK_TERMS = ("box", "class", "mask", "rpn_box", "rpn_class", "total", "num_pos_anchors", "num_pos_rois")
MASK_TRACE = [
    (8.861533569870517e-05, 0.6129237413406372, 0.8268401026725769, 1.0896399021148682, 0.6906316876411438, 3.2201240062713623, 15.5, 3.0),
    (7.410490798065439e-05, 0.39258939027786255, 0.7808806300163269, 1.0871669054031372, 0.6863308548927307, 2.9470419883728027, 15.5, 3.0),
    (0.09174086153507233, 0.3618526756763458, 0.74568110704422, 1.0846221446990967, 0.6822994351387024, 2.966196060180664, 15.5, 3.5),
    (0.08528326451778412, 0.3604687750339508, 0.7163075804710388, 1.0818662643432617, 0.6777240633964539, 2.9216501712799072, 15.5, 3.5),
    (0.08252935111522675, 0.3509523868560791, 0.6893840432167053, 1.0788335800170898, 0.6730558276176453, 2.8747551441192627, 15.5, 3.5),
]
# Sums of detect(score_threshold=0) outputs at the initial parameters (original code).
GSMR_DETECT = {"boxes": 16329.762934684753, "grasps": 8413.562333866954, "masks": 24329.82246590039,
               "num_valid": 60.0, "scores": 29.618257462978363}


def tree_fingerprint(variables) -> dict:
    """Sorted ``path:shape`` rows hashed, leaf count, parameter count, sum of |values|."""
    rows = sorted("/".join(str(getattr(k, "key", k)) for k in path) + ":" + "x".join(map(str, leaf.shape))
                  for path, leaf in jax.tree_util.tree_flatten_with_path(variables)[0])
    leaves = jax.tree.leaves(variables)
    return {"count": len(rows), "size": int(sum(np.prod(l.shape) for l in leaves)),
            "abs_sum": float(sum(np.abs(np.asarray(l, np.float64)).sum() for l in leaves)),
            "sha256": hashlib.sha256("\n".join(rows).encode()).hexdigest()}


# Step-0 gradient norm of each module of the tiny GSMR-CNN (original code, commit 0f31b2c,
# recorded 2026-12-23 on the AVX2 CPU; the refactored code gives the same bits there).
GSMR_GRAD_NORMS = {"backbone": 0.7047827243804932, "box_head": 10.345104217529297, "fpn": 0.7770798802375793,
                   "fusion": 0.676002562046051, "grasp_head": 1.3383015394210815,
                   "mask_head": 1.6198559999465942, "rpn_head": 0.6890920400619507}


def assert_trace(rows, names, expected, later_rtol: float = 5e-2):
    """Step 0 to float rounding; steps 1.. within ``later_rtol`` (see the module docstring)."""
    got = np.asarray([[r[n] for n in names] for r in rows])
    expected = np.asarray(expected)
    np.testing.assert_allclose(got[0], expected[0], rtol=1e-5, atol=1e-7,
                               err_msg=f"first step's losses changed; columns {names}")
    np.testing.assert_allclose(got[1:], expected[1:], rtol=later_rtol, atol=1e-3,
                               err_msg=f"loss trace changed beyond rounding growth; columns {names}")


# ------------------------------------------------------------------ refactor kept behaviour
def test_gsmr_tree_and_loss_trace_are_the_original_ones():
    cfg = tiny_config()
    variables = init_variables(cfg, jax.random.key(0))
    fp = tree_fingerprint(variables)
    assert {k: fp[k] for k in ("count", "size", "sha256")} == {k: GSMR_TREE[k] for k in ("count", "size", "sha256")}
    assert fp["abs_sum"] == pytest.approx(GSMR_TREE["abs_sum"], rel=1e-9)          # same initial values
    assert sorted(variables["params"]) == ["backbone", "box_head", "fpn", "fusion", "grasp_head", "mask_head",
                                           "rpn_head"]
    rows = train_trace(GSMRCNN(cfg), variables, dummy_batch(cfg, 2, 0), optax.sgd(0.01), 5)
    assert_trace(rows, GSMR_TERMS, GSMR_TRACE)
    assert {k: rows[0][f"grad_norm/{k}"] for k in GSMR_GRAD_NORMS} == pytest.approx(GSMR_GRAD_NORMS, rel=1e-4)


@pytest.mark.slow
def test_gsmr_detect_is_the_original_one():
    cfg = tiny_config()
    variables = init_variables(cfg, jax.random.key(0))
    b = dummy_batch(cfg, 2, 0)
    model = GSMRCNN(cfg)
    fn = compile_once(lambda v, s, t: model.apply(v, s, t, method=GSMRCNN.detect, score_threshold=0.0),
                      variables, b["scene"], b["target"])
    out = fn(variables, b["scene"], b["target"])
    got = {k: float(np.asarray(v, np.float64).sum()) for k, v in out.items()}
    assert got == pytest.approx(GSMR_DETECT, rel=1e-6)


@pytest.mark.slow
def test_mask_rcnn_tree_and_loss_trace_are_the_original_ones():
    cfg = tiny_mask_rcnn_config()
    variables = init_mask_rcnn_variables(cfg, jax.random.key(0))
    fp = tree_fingerprint(variables)
    assert {k: fp[k] for k in ("count", "size", "sha256")} == {k: MASK_TREE[k] for k in ("count", "size", "sha256")}
    assert fp["abs_sum"] == pytest.approx(MASK_TREE["abs_sum"], rel=1e-9)
    assert_trace(train_trace(MaskRCNN(cfg), variables, dummy_mask_rcnn_batch(cfg, 2), optax.sgd(0.01), 5), MASK_TERMS, MASK_TRACE)


# ------------------------------------------------------------------ the core's shape
def test_assemblies_extend_one_core():
    assert issubclass(GSMRCNN, D.MaskDetector) and issubclass(MaskRCNN, D.MaskDetector)
    assert issubclass(D.MaskDetector, D.TwoStageDetector)
    assert issubclass(GSMRConfig, D.MaskDetectorConfig) and issubclass(MaskRCNNConfig, D.MaskDetectorConfig)
    # Each config adds only its own fields to the shared ones.
    shared = {f.name for f in D.dataclasses.fields(D.MaskDetectorConfig)}
    assert {f.name for f in D.dataclasses.fields(MaskRCNNConfig)} == shared
    assert {f.name for f in D.dataclasses.fields(GSMRConfig)} - shared == {"target_size", "fused_channels", "grasp_head"}
    assert GSMRConfig().rpn_post_nms_topk == 500 and MaskRCNNConfig().rpn_post_nms_topk == 1000
    assert GSMRConfig().loss_weights["rpn_class"] == 2.0 and MaskRCNNConfig().loss_weights["rpn_class"] == 1.0
    assert tiny_config().feature_channels == 48 and tiny_mask_rcnn_config().feature_channels == 32


def test_config_errors_name_the_assembly():
    with pytest.raises(ValueError, match="GSMRConfig: backbone"):
        GSMRConfig(backbone="vgg")
    with pytest.raises(ValueError, match="MaskRCNNConfig: mask_size"):
        MaskRCNNConfig(mask_size=20)
    with pytest.raises(ValueError, match=r"MaskRCNNConfig.loss_weights: unknown terms \['grasp'\]"):
        MaskRCNNConfig(loss_weights={"grasp": 1.0})
    with pytest.raises(ValueError, match="GSMRConfig: grasp_head"):
        GSMRConfig(grasp_head="mlp")
    cfg = MaskRCNNConfig(loss_weights={"mask": 2}, image_size=[64, 96])
    assert cfg.loss_weights == {"rpn_class": 1.0, "rpn_box": 1.0, "class": 1.0, "box": 1.0, "mask": 2.0}
    assert cfg.image_size == (64, 96) and hash(cfg) == hash(MaskRCNNConfig(loss_weights={"mask": 2.0},
                                                                            image_size=(64, 96)))


def test_class_deltas_pick_each_rois_class():
    deltas = jnp.arange(2 * 3 * 4 * 4, dtype=jnp.float32).reshape(2, 3, 4, 4)
    labels = jnp.asarray([[0, 3, 1], [2, 2, 0]])
    got = np.asarray(D.class_deltas(deltas, labels))
    for b in range(2):
        for r in range(3):
            np.testing.assert_array_equal(got[b, r], np.asarray(deltas)[b, r, int(labels[b, r])])


def test_multiclass_detections_hand_case():
    """Three RoIs, classes {bg, 1, 2}; zero deltas so each candidate box is its RoI."""
    rois = jnp.asarray([[[10., 10., 50., 30.], [12., 10., 52., 30.], [100., 80., 140., 100.]]])
    # Softmax scores per RoI (bg, class 1, class 2); RoI1 overlaps RoI0 (IoU 0.9).
    probs = np.asarray([[[0.1, 0.8, 0.1], [0.05, 0.35, 0.6], [0.6, 0.1, 0.3]]], np.float32)
    logits = jnp.log(jnp.asarray(probs))
    deltas = jnp.zeros((1, 3, 3, 4))
    boxes, scores, classes, valid = D.multiclass_detections(
        logits, deltas, rois, jnp.ones((1, 3), bool), (128, 160), (10., 10., 5., 5.), 0.5, 0.25, 4, 100)
    boxes, scores, classes, valid = map(np.asarray, (boxes, scores, classes, valid))
    # Candidates >= 0.25: RoI0/c1 0.8, RoI1/c2 0.6, RoI1/c1 0.35 (suppressed by RoI0/c1),
    # RoI2/c2 0.3; RoI0/c2 0.1 and the rest are below the threshold.
    assert valid.tolist() == [[True, True, True, False]]
    np.testing.assert_allclose(scores[0], [0.8, 0.6, 0.3, 0.0], rtol=1e-5)
    assert classes[0].tolist() == [1, 2, 2, 0]
    np.testing.assert_allclose(boxes[0, :3], np.asarray(rois)[0, [0, 1, 2]], atol=1e-4)
    assert not boxes[0, 3].any()
