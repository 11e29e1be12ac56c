"""The matcher learns: on coloured shapes the triplet loss falls and known accuracy rises."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.models.embedder import Embedder, reference_triplet_loss
from train import matcher as tm


@pytest.fixture(scope="module")
def shapes_run(tmp_path_factory):
    c = tm.load_config("tiny")
    c["data"].update(shape_categories=6, shapes_per_category=40)
    c["train"].update(steps=150, log_every=25)
    c["eval"].update(umd="none", at_start=True)
    wd = tmp_path_factory.mktemp("matcher")
    return {**tm.run(c, wd, progress=False), "workdir": wd}


def test_triplet_loss_falls(shapes_run):
    losses = [loss for _, loss in shapes_run["loss_history"]]
    assert len(losses) == 6 and all(np.isfinite(losses))
    assert np.mean(losses[-2:]) < 0.7 * losses[0], losses
    assert shapes_run["step"] == 150 and shapes_run["status"] == "done"


def test_known_accuracy_rises_above_chance(shapes_run):
    before, after = shapes_run["initial"]["shapes"], shapes_run["final"]["shapes"]
    chance = 1 / 6                                     # 6 categories, nearest of 12 references
    assert after["known"] > before["known"] + 0.15, (before["known"], after["known"])
    assert after["known"] > chance + 0.15
    assert after["mixed"] > before["mixed"]
    assert set(after["known_categories"]) | set(after["novel_categories"]) == set(tm.SHAPES[:6])
    assert after["queries"] == after["known_queries"] + after["novel_queries"] > 0


def test_eval_matcher_on_the_saved_workdir_repeats_the_final_table(shapes_run, capsys):
    """eval.matcher rebuilds the split from config.json and restores the checkpoint
    (jaxtog.workdir): the same numbers as training's own final evaluation."""
    from eval import matcher as em
    wd = shapes_run["workdir"]
    assert em.main(["--workdir", str(wd), "--out", str(wd / "again.json")]) == 0
    import json
    again = json.loads((wd / "again.json").read_text())["shapes"]
    final = shapes_run["final"]["shapes"]
    for k in ("known", "novel", "mixed", "known_vs_novel", "queries"):
        assert again[k] == pytest.approx(final[k], abs=1e-6), k
    assert "one-shot matching accuracy" in capsys.readouterr().out


def test_backbone_extractor_loads_the_matcher_workdir(shapes_run):
    """jaxtog.models.embedder.load_embedder (the library reads the workdir itself)."""
    from jaxtog.models.extractors import make_extractor
    ext = make_extractor("backbone", workdir=str(shapes_run["workdir"]), size=32, input_size=64, level="C4")
    images = np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    masks = np.ones((2, 32, 32), bool)
    desc = np.asarray(ext(images, masks))
    assert desc.shape[0] == 2 and desc.ndim == 4 and np.all(np.isfinite(desc))
    norms = np.linalg.norm(desc, axis=-1)
    assert np.all((np.abs(norms - 1) < 1e-4) | (norms == 0)) and (norms > 0).mean() > 0.5


class _Tiny(nn.Module):
    @nn.compact
    def __call__(self, x):
        return {"C5": nn.relu(nn.Conv(8, (3, 3), (4, 4), kernel_init=nn.initializers.normal(0.1))(x))}


def test_frozen_reference_stream_is_not_trained():
    """loss.anchors='references' with a frozen stream: references come from the frozen
    copy (the loss equals the one computed by hand from it) and get no gradient."""
    config = tm.load_config("tiny")
    config["loss"].update(anchors="references", reference_stream="frozen")
    config["augment"] = {"flip": False, "rot90": False, "colour": 0.0}
    model = Embedder(trunk_module=_Tiny())
    segs = tm.shape_segments(("star", "ring", "cross"), per_category=4, size=16, seed=0)
    data = tm.Data([], segs, None, ["cross", "ring", "star"], {})
    batches = tm.MatcherBatches(data, classes_per_batch=3, samples_per_class=2, refs_per_class=1, seed=0)
    out = {k: np.zeros(s, d) for k, (s, d) in batches.spec().items()}
    batches.fill(0, out)
    batch = {k: jnp.asarray(v) for k, v in out.items()}
    variables = jax.jit(tm.make_init_fn(model, config, 16))(jax.random.PRNGKey(0))
    params = variables.pop("params")
    extra = dict(variables)
    # a trained copy that differs from the frozen one
    params = jax.tree.map(lambda p: p * 1.5, params)
    loss_fn = tm.make_loss_fn(model, config, batches)
    rng = jax.random.PRNGKey(1)
    loss, (g_params, g_ref) = jax.jit(jax.value_and_grad(lambda p, e: loss_fn(p, e, batch, rng)[0],
                                                         argnums=(0, 1)))(params, extra)

    @jax.jit
    def by_hand(params, extra):
        q = model.apply({"params": params}, batch["images"][~out["is_ref"]])
        r = model.apply({"params": extra[tm.REFERENCE]}, batch["images"][out["is_ref"]])
        return reference_triplet_loss(q, batch["labels"][~out["is_ref"]], r, batch["labels"][out["is_ref"]],
                                      margin=0.2)[0]

    np.testing.assert_allclose(float(loss), float(by_hand(params, extra)), rtol=1e-5)
    assert any(float(jnp.abs(g).max()) > 0 for g in jax.tree.leaves(g_params))
    assert all(float(jnp.abs(g).max()) == 0 for g in jax.tree.leaves(g_ref))
