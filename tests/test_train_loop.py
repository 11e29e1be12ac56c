"""The shared training loop (train/loop.py) on a tiny stand-in model and toy scenes:
schedule, loss falls, save -> kill -> resume, NaN stop, fine-tune start, 1 vs 4 devices."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtog.data.augment import AugmentConfig
from jaxtog.data.pipeline import ExampleConfig, GSMRBatches, model_inputs
from train import loop

sys.path.insert(0, str(Path(__file__).parent))
from test_data_pipeline import ToyScenes  # noqa: E402

DATA = ExampleConfig(image_size=(64, 80), target_size=16, max_instances=2, max_grasps=4,
                     augment=AugmentConfig(flip_lr=0.5))


class StandIn(nn.Module):
    """Follows the GSMR contract's training interface: ``apply(variables, batch,
    train=True, rngs={"sample": k}) -> (losses, aux)``; regresses the first target
    box and grasp from pooled scene and target features. A non-trainable
    "frozen_stats" collection stands in for frozen norm statistics."""

    @nn.compact
    def __call__(self, batch, train: bool = True):
        mean = self.variable("frozen_stats", "mean", lambda: jnp.full((3,), 110.0))
        scene = (batch["scene"].astype(jnp.float32) - mean.value) / 64.0
        target = (batch["target"].astype(jnp.float32) - mean.value) / 64.0
        # 8x8-pixel block means instead of convolutions: learnable and quick to compile
        pool = lambda x: x.reshape(x.shape[0], x.shape[1] // 8, 8, x.shape[2] // 8, 8, 3).mean((2, 4))
        s = pool(scene).reshape(scene.shape[0], -1)
        t = pool(target).reshape(target.shape[0], -1)
        h = nn.relu(nn.Dense(32, name="fc")(jnp.concatenate([s, t], -1)))
        out = nn.Dense(9, name="out")(h)
        size = jnp.array([80.0, 64.0, 80.0, 64.0])
        box = batch["gt_boxes"][:, 0] / size
        grasp = batch["gt_grasps"][:, 0, 0, :4] / size
        losses = {"box": jnp.abs(out[:, :4] - box).mean(), "grasp": jnp.abs(out[:, 4:8] - grasp).mean()}
        if "poison" in batch:
            losses["box"] = losses["box"] + batch["poison"].mean()
        losses["total"] = losses["box"] + losses["grasp"]
        return losses, {"mean_pred": out.mean()}


MODEL = StandIn()


def init_fn(rng):
    src = GSMRBatches(ToyScenes(2, 64, 80), 2, DATA)
    return MODEL.init({"params": rng, "sample": rng}, model_inputs(src.batch(0)[0]))


def loss_fn(params, extra, batch, rng):
    losses, aux = MODEL.apply({"params": params, **extra}, batch, train=True, rngs={"sample": rng})
    return losses["total"], {**losses, **aux}


def config(steps, **train):
    return {"train": {"steps": steps, "batch_size": 4, "seed": 0, "log_every": 2, "checkpoint_every": 2,
                      "workers": 0, **train},
            "optim": {"lr": 0.05, "momentum": 0.9, "weight_decay": 1e-4, "clip_norm": 5.0,
                      "warmup_steps": 2}}


def batches(pi=0, pc=1):
    return GSMRBatches(ToyScenes(12, 64, 80), 4, DATA, seed=1, process_index=pi, process_count=pc)


def run(workdir, steps, **kw):
    return loop.train(workdir=workdir, config=kw.pop("cfg", config(steps)), init_fn=init_fn,
                      loss_fn=loss_fn, make_batches=kw.pop("make_batches", batches),
                      input_fn=kw.pop("input_fn", model_inputs), progress=False, **kw)


def test_paper_schedule():
    s = loop.lr_schedule(0.02, total_steps=100, warmup_steps=10)
    assert float(s(0)) == pytest.approx(2e-5, rel=1e-4)
    assert float(s(5)) == pytest.approx(0.02 * (1e-3 + 0.5 * (1 - 1e-3)), rel=1e-5)
    assert float(s(10)) == pytest.approx(0.02) and float(s(79)) == pytest.approx(0.02)
    assert float(s(80)) == pytest.approx(0.002) and float(s(99)) == pytest.approx(0.002)
    with pytest.raises(ValueError, match="unknown optim"):
        loop.make_optimizer({"learning_rate": 1}, 10)


def test_weight_decay_spares_biases_and_clipping_caps_the_step():
    tx, _ = loop.make_optimizer({"lr": 1.0, "momentum": 0.0, "weight_decay": 0.5, "clip_norm": 1.0}, 10)
    params = {"kernel": jnp.ones((2, 2)), "bias": jnp.ones((2,))}
    zero = jax.tree.map(jnp.zeros_like, params)
    up, _ = tx.update(zero, tx.init(params), params)
    np.testing.assert_allclose(up["kernel"], -0.5)           # decay only
    np.testing.assert_allclose(up["bias"], 0.0)
    big = {"kernel": jnp.full((2, 2), 30.0), "bias": jnp.full((2,), 40.0)}
    up, _ = tx.update(big, tx.init(params), zero)
    assert float(jnp.sqrt(sum((u ** 2).sum() for u in jax.tree.leaves(up)))) == pytest.approx(1.0, rel=1e-5)


class OneBatch:
    """Always batch 0 of ``batches()``: the overfit test."""

    def __init__(self, src):
        self.src = src

    def spec(self):
        return self.src.spec()

    def fill(self, k, out):
        return self.src.fill(0, out)


def test_loss_falls_on_one_batch(tmp_path):
    cfg = config(40)
    cfg["train"].update(log_every=1, checkpoint_every=40)
    res = run(tmp_path / "w", 40, cfg=cfg, make_batches=lambda pi, pc: OneBatch(batches(pi, pc)))
    rows = loop.read_metrics(tmp_path / "w")
    assert res.step == 40 and res.status == "done" and [r["step"] for r in rows] == list(range(1, 41))
    assert rows[-1]["loss"] < 0.5 * rows[0]["loss"]
    assert rows[-1]["images_per_s"] > 0 and rows[0]["lr"] < rows[-1]["lr"]    # warm-up
    assert all(0 <= r["data_wait_fraction"] <= 1 for r in rows)
    # workers=0: nothing is copied out of a slot; the host blocks on the device between steps
    assert all(r["data_copy_fraction"] == 0 and 0 <= r["device_wait_fraction"] <= 1 for r in rows)
    assert sum(r["device_wait_fraction"] for r in rows[1:]) > 0
    # the first row carries the start-up (compile + first batch), and only the first
    assert 0 < rows[0]["first_step_s"] == res.first_step_s and not any("first_step_s" in r for r in rows[1:])
    # the non-trainable collection is carried unchanged
    np.testing.assert_array_equal(res.state.extra["frozen_stats"]["mean"], 110.0)


class Kill(Exception):
    pass


def _kill_at(step):
    def hook(s, m):
        if s == step:
            raise Kill
    return hook


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return run(tmp_path_factory.mktemp("full") / "w", 6)


def test_save_kill_resume_matches_an_uninterrupted_run(tmp_path, uninterrupted, capsys):
    wd = tmp_path / "w"
    with pytest.raises(Kill):
        run(wd, 6, hooks=[_kill_at(5)])          # dies after the step-4 checkpoint
    assert sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4]
    capsys.readouterr()
    res = run(wd, 6)
    assert "at step 4" in capsys.readouterr().out
    assert res.step == 6
    for a, b in zip(jax.tree.leaves(res.state.params), jax.tree.leaves(uninterrupted.state.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    steps = [r["step"] for r in loop.read_metrics(wd)]
    assert steps == [2, 4, 6]                    # step 6 logged once, by the resumed run
    # each run's first row holds its own start-up: the killed run's (step 2) and the resumed one's (6)
    assert [("first_step_s" in r) for r in loop.read_metrics(wd)] == [True, False, True]
    assert res.first_step_s > 0
    again = run(wd, 6)                           # nothing left to do
    assert again.step == 6


class Poisoned:
    """Batches with a ``poison`` field that turns NaN at batch ``bad``."""

    def __init__(self, src, bad):
        self.src, self.bad = src, bad

    def spec(self):
        return {**self.src.spec(), "poison": ((self.src.local_batch,), np.dtype(np.float32))}

    def fill(self, k, out):
        out["poison"][:] = np.nan if k == self.bad else 0.0
        return self.src.fill(k, out)


def test_nan_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    wd = tmp_path / "w"
    with pytest.raises(loop.NonFiniteLoss, match=r"step 6 .*Last good checkpoint: step 4"):
        run(wd, 10, make_batches=lambda pi, pc: Poisoned(batches(pi, pc), bad=5),
            input_fn=lambda b: {**model_inputs(b), "poison": b["poison"]})
    mngr = loop.checkpoint_manager(wd, read_only=True)
    assert mngr.latest_step() == 4
    raw = mngr.restore(4)
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(raw))


def test_init_from_loads_params_only(tmp_path, uninterrupted):
    src = tmp_path / "src"
    a = run(src, 2)
    cfg = config(1)
    cfg["optim"]["lr"] = 0.0
    cfg["optim"]["weight_decay"] = 0.0
    b = run(tmp_path / "ft", 1, cfg=cfg, init_from=src)
    assert b.step == 1                            # fresh step counter
    for x, y in zip(jax.tree.leaves(a.state.params), jax.tree.leaves(b.state.params)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        run(tmp_path / "ft2", 1, init_from=tmp_path / "nowhere")


_SHARDED = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {tests!r})
    import jax
    assert jax.device_count() == 4, jax.devices()
    import test_train_loop as t
    res = t.run({wd!r}, 3)
    print("RESULT", json.dumps({{"loss": res.last_metrics["loss"],
          "params": [float(abs(x).sum()) for x in jax.tree.leaves(res.state.params)]}}))
""")


def test_four_devices_give_the_same_training_as_one(tmp_path):
    one = run(tmp_path / "one", 3)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    code = _SHARDED.format(tests=str(Path(__file__).parent), wd=str(tmp_path / "four"))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         cwd=Path(__file__).parents[1], timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.split("RESULT", 1)[1])
    assert got["loss"] == pytest.approx(one.last_metrics["loss"], rel=1e-4)
    np.testing.assert_allclose(got["params"], [float(abs(x).sum()) for x in jax.tree.leaves(one.state.params)],
                               rtol=1e-4)
