"""The pieces issue 15's recipe runs rely on (eval/gpu/gsmr_recipe.sh): AdamW with
decoupled weight decay, a run stopped by ``train.max_train_seconds`` and resumed in a later
call, and a short A/B run whose schedule is exactly that of the longer run it continues."""
from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import loop

sys.path.insert(0, str(Path(__file__).parent))
from test_train_loop import OneBatch, batches, config, run  # noqa: E402


def test_adamw_decays_kernels_decoupled_from_the_gradient():
    lr, wd = 0.1, 0.5
    tx, sched = loop.make_optimizer({"name": "adamw", "lr": lr, "weight_decay": wd}, 10)
    params = {"kernel": jnp.full((2, 2), 2.0), "bias": jnp.full((2,), 2.0)}
    zero = jax.tree.map(jnp.zeros_like, params)
    up, _ = tx.update(zero, tx.init(params), params)
    # no gradient: Adam's step is 0, the decay is lr * wd * param, on kernels only
    np.testing.assert_allclose(up["kernel"], -lr * wd * 2.0, rtol=1e-6)
    np.testing.assert_allclose(up["bias"], 0.0)
    # a gradient: Adam's first step is lr * sign(g) (bias-corrected), plus the decay
    g = {"kernel": jnp.full((2, 2), 3.0), "bias": jnp.full((2,), -7.0)}
    up, _ = tx.update(g, tx.init(params), params)
    np.testing.assert_allclose(up["kernel"], -lr * 1.0 - lr * wd * 2.0, rtol=1e-4)
    np.testing.assert_allclose(up["bias"], lr * 1.0, rtol=1e-4)


def test_adamw_loss_falls_on_one_batch(tmp_path):
    cfg = config(30)
    cfg["train"].update(log_every=1, checkpoint_every=30)
    cfg["optim"] = {"name": "adamw", "lr": 3e-3, "weight_decay": 0.05, "clip_norm": 5.0, "warmup_steps": 2}
    run(tmp_path / "w", 30, cfg=cfg, make_batches=lambda pi, pc: OneBatch(batches(pi, pc)))
    rows = loop.read_metrics(tmp_path / "w")
    assert rows[-1]["loss"] < 0.5 * rows[0]["loss"]


def test_a_time_limited_run_resumes_to_the_same_parameters(tmp_path):
    full = run(tmp_path / "full", 6)
    cfg = config(6, max_train_seconds=1e-9)          # stops after its first step, saving it
    first = run(tmp_path / "w", 6, cfg=cfg)
    assert first.status == "time_limit" and first.step == 1
    assert loop.checkpoint_manager(tmp_path / "w", read_only=True).latest_step() == 1
    rest = run(tmp_path / "w", 6)
    assert rest.status == "done" and rest.step == 6
    for a, b in zip(jax.tree.leaves(rest.state.params), jax.tree.leaves(full.state.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert [r["step"] for r in loop.read_metrics(tmp_path / "w")] == [2, 4, 6]


@pytest.mark.parametrize("warmup", [0, 200])
def test_scaled_decay_gives_a_short_run_the_long_runs_schedule(warmup):
    """gsmr_recipe.sh's A/B trains AB steps with decay_at = 0.8 * TOTAL / AB, so the winner
    continues the exact schedule of a TOTAL-step run (decay_at 0.8)."""
    ab, total = 1200, 5500
    short = loop.lr_schedule(2e-4, ab, warmup, decay_at=0.8 * total / ab)
    long = loop.lr_schedule(2e-4, total, warmup, decay_at=0.8)
    steps = np.arange(0, total, 7)
    np.testing.assert_allclose([float(short(s)) for s in steps[steps < ab]],
                               [float(long(s)) for s in steps[steps < ab]], rtol=1e-6)
    assert float(long(4399)) == pytest.approx(2e-4) and float(long(4400)) == pytest.approx(2e-5)


@pytest.mark.parametrize("args,env", [(["continue", "adamx", "1"], {}),
                                      (["ab", "4"], {"RECIPES": "adamw bogus"})])
def test_gsmr_recipe_sh_stops_on_an_unknown_recipe(tmp_path, args, env):
    """A misspelt recipe is a clear error before anything renders or trains (inside
    ``$(recipe_args ...)`` it would only end a subshell and train the bare config)."""
    import os
    import subprocess
    script = Path(__file__).resolve().parents[1] / "eval" / "gpu" / "gsmr_recipe.sh"
    r = subprocess.run(["bash", str(script), *args], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "OUT": str(tmp_path / "out"), **env})
    assert r.returncode == 2 and "unknown recipe" in r.stderr and "[data" not in r.stdout
