"""Shared by the detector tests: a short training trace of any detector (GSMR-CNN, Mask
R-CNN) with every loss term and aux scalar per step."""
import jax
import optax

from jaxtog.models.gsmr import compile_once
from train.loop import _global_norm        # the trainer's own gradient norm


def train_trace(model, variables, batch, opt: optax.GradientTransformation, steps: int) -> list[dict]:
    """``steps`` optimiser steps of ``model``'s training loss on one fixed ``batch``; row i
    holds every loss term and aux scalar (floats) of step i, sampled with
    ``fold_in(key(3), i)`` (deterministic: the recorded traces in test_detector_core), and
    ``grad_norm/<module>``: the global norm of that step's gradient of each top-level
    parameter module."""
    params = variables["params"]
    state = opt.init(params)

    def step(params, state, key):
        def loss_fn(p):
            losses, aux = model.apply({"params": p}, batch, train=True, rngs={"sample": key})
            return losses["total"], (losses, aux)
        (_, (losses, aux)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, state = opt.update(grads, state, params)
        norms = {f"grad_norm/{name}": _global_norm(g) for name, g in grads.items()}
        return optax.apply_updates(params, updates), state, {**losses, **aux, **norms}

    fn = compile_once(step, params, state, jax.random.key(0))
    rows = []
    for i in range(steps):
        params, state, terms = fn(params, state, jax.random.fold_in(jax.random.key(3), i))
        rows.append({k: float(v) for k, v in terms.items()})
    return rows
