"""The shared training loop: state, optimizer, data-parallel step, checkpoints, logs.

Model-agnostic (GSMR-CNN, Mask R-CNN, the embedder ... all use it). A model brings

* ``init_fn(rng) -> variables``: a dict of collections, ``"params"`` trainable (float32
  master weights), any others (e.g. frozen norm statistics) carried unchanged;
* ``loss_fn(params, extra, batch, rng) -> (total, metrics)``: a scalar float32 loss and
  a flat dict of scalar metrics, computed on one device's share of the batch;
* a batch source with ``spec()`` and ``fill(k, out)`` (see :mod:`jaxtog.data.pipeline`),
  batch ``k`` a function of ``(seed, k)`` only.

The step (big_vision style) is one ``jax.jit`` of a ``shard_map`` over a 1-D mesh of all
devices, axis ``"data"``: the batch is split along it, parameters are replicated,
gradients are averaged with ``pmean``; the state is donated. One code path from one to N
devices and hosts (``jax.distributed.initialize()`` runs when the environment names a
multi-process job). A step whose loss or gradient norm is not finite leaves the state
untouched; the host sees it (one step later, so the device never waits) and stops
without saving. Checkpoints (orbax) hold ``step, params, opt_state, extra``; since data
and step randomness depend only on ``(seed, step)``, a rerun in the same workdir resumes
exactly where the last checkpoint left off. The workdir itself (``config.json``,
``checkpoints/``, ``metrics.jsonl``) is :mod:`jaxtog.workdir`'s: on resume the latest
*readable* checkpoint is restored (an unreadable newer one is reported and set aside)
and ``metrics.jsonl`` loses the rows logged after it, so each step is logged once.
Bad ``train`` / ``optim`` settings are a ConfigError naming the key (:func:`check_train_config`).

Each ``metrics.jsonl`` row (every ``log_every`` steps) holds the window's means of the loss
terms and metrics, ``images_per_s``, and three shares of its wall time:
``data_wait_fraction`` (in the prefetcher's ``next``: waiting for a finished batch),
``data_copy_fraction`` (the prefetcher's own thread copying batches out of their
shared-memory slots, beside the training thread since 2026-12-24; before, that copy ran
inside ``next`` and so inside ``data_wait_fraction``) and
``device_wait_fraction`` (blocked reading step metrics, i.e. the device was the slower
side). Input only costs the device when ``device_wait_fraction`` is near 0. The run's first
row also holds ``first_step_s``: seconds from the loop's start (where ``max_train_seconds``
starts counting) to its first step done: the compile, or a cached program's load, plus the
first batch (also ``TrainResult.first_step_s``), the share of the budget that trained nothing.

Config sections read here (plain dicts): ``train`` (steps, batch_size, seed, log_every,
checkpoint_every, keep_checkpoints, workers, prefetch, max_train_seconds, decode_cache) and ``optim``
(name, lr, momentum, weight_decay, clip_norm, warmup_steps, decay_at, decay_factor).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxtog import workdir as workdirs
from jaxtog.configs import ConfigError, apply_override  # noqa: F401 -- apply_override re-exported
from jaxtog.data.pipeline import Prefetcher, merge_skips
from jaxtog.data.sample_cache import decoded_samples
from jaxtog.workdir import read_metrics  # noqa: F401 -- re-exported (train.loop.read_metrics)


DATA_AXIS = "data"
LossFn = Callable[[Any, Any, Mapping[str, jax.Array], jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


class NonFiniteLoss(RuntimeError):
    """The loss or gradient went NaN/inf; the message names the step and last checkpoint."""


@flax.struct.dataclass
class TrainState:
    step: jax.Array        # int32 scalar: number of updates applied
    params: Any            # float32 trainable parameters
    opt_state: Any
    extra: Any             # non-trainable variable collections ({} if none)

    def variables(self) -> dict[str, Any]:
        return {"params": self.params, **self.extra}


# --------------------------------------------------------------------------- optimizer
def lr_schedule(lr: float, total_steps: int, warmup_steps: int = 0, decay_at: float = 0.8,
                decay_factor: float = 0.1) -> optax.Schedule:
    """Linear warm-up to ``lr``, then ``lr`` until ``decay_at * total_steps``, then
    ``lr * decay_factor`` (GSMR-CNN: 0.02, then 0.002 for the last fifth)."""
    boundary = max(int(round(decay_at * total_steps)), 1)
    warmup = max(min(int(warmup_steps), boundary), 0)
    const = optax.piecewise_constant_schedule(lr, {boundary - warmup: decay_factor})
    if warmup == 0:
        return const
    ramp = optax.linear_schedule(lr * 1e-3, lr, warmup)   # Detectron's warm-up factor
    return optax.join_schedules([ramp, const], [warmup])


def _decay_mask(params: Any) -> Any:
    """Weight decay on kernels only (ndim > 1), not on biases and norm scales."""
    return jax.tree.map(lambda p: p.ndim > 1, params)


def make_optimizer(optim: Mapping[str, Any], total_steps: int
                   ) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Global-norm clipping, weight decay on kernels, then the update rule.

    ``optim.name``: "sgd" (default; GSMR-CNN's SGD with ``momentum``, weight decay added
    to the gradient as torch/Keras do), "adam" (decay added to the gradient) or "adamw"
    (decoupled decay), e.g. for OS-TOG's Adam-trained Mask R-CNN."""
    known = {"name", "lr", "momentum", "weight_decay", "clip_norm", "warmup_steps", "decay_at",
             "decay_factor", "nesterov", "decay_all", "b1", "b2", "eps"}
    unknown = sorted(set(optim) - known)
    if unknown:
        raise ConfigError(f"unknown optim settings {unknown}; known: {sorted(known)}")
    name = optim.get("name", "sgd")
    if name not in ("sgd", "adam", "adamw"):
        raise ConfigError(f"optim.name must be 'sgd', 'adam' or 'adamw', got {name!r}")
    for key in ("lr", "momentum", "weight_decay", "clip_norm", "warmup_steps", "decay_at", "decay_factor",
                "b1", "b2", "eps"):
        v = optim.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float, np.number))):
            raise ConfigError(f"optim.{key} must be a number, got {v!r}")
    sched = lr_schedule(float(optim.get("lr", 0.02)), total_steps, int(optim.get("warmup_steps", 0)),
                        float(optim.get("decay_at", 0.8)), float(optim.get("decay_factor", 0.1)))
    wd = float(optim.get("weight_decay") or 0.0)
    mask = None if optim.get("decay_all") else _decay_mask
    parts = []
    if optim.get("clip_norm"):
        parts.append(optax.clip_by_global_norm(float(optim["clip_norm"])))
    if wd and name != "adamw":
        parts.append(optax.add_decayed_weights(wd, mask=mask))
    if name == "sgd":
        parts.append(optax.sgd(sched, momentum=float(optim.get("momentum", 0.9)) or None,
                               nesterov=bool(optim.get("nesterov", False))))
    else:
        kw = dict(b1=float(optim.get("b1", 0.9)), b2=float(optim.get("b2", 0.999)), eps=float(optim.get("eps", 1e-8)))
        parts.append(optax.adamw(sched, weight_decay=wd, mask=mask, **kw) if name == "adamw"
                     else optax.adam(sched, **kw))
    return optax.chain(*parts), sched


# --------------------------------------------------------------------------- devices
def maybe_initialize_distributed() -> bool:
    """``jax.distributed.initialize()`` when the environment describes several processes
    (explicit coordinator, SLURM or Open MPI); returns whether it ran."""
    env = os.environ
    multi = (env.get("JAX_COORDINATOR_ADDRESS") or env.get("COORDINATOR_ADDRESS")
             or int(env.get("SLURM_NTASKS", "1")) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1)
    if multi and not getattr(maybe_initialize_distributed, "_done", False):
        jax.distributed.initialize()
        maybe_initialize_distributed._done = True
        return True
    return False


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh over all (global) devices, axis ``"data"``."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), (DATA_AXIS,))


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """This process's numpy batch -> global arrays split along the leading axis."""
    sharding = NamedSharding(mesh, P(DATA_AXIS))
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in batch.items()}


def replicate(tree: Any, mesh: Mesh) -> Any:
    return jax.device_put(tree, NamedSharding(mesh, P()))


# --------------------------------------------------------------------------- state + step
def create_state(init_fn: Callable[[jax.Array], Mapping[str, Any]], tx: optax.GradientTransformation,
                 rng: jax.Array, mesh: Mesh) -> TrainState:
    """Initialise variables and optimizer state, replicated over ``mesh``."""
    def init(rng):
        variables = dict(init_fn(rng))
        params = variables.pop("params")
        return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                          opt_state=tx.init(params), extra=variables)
    jitted = jax.jit(init, out_shardings=NamedSharding(mesh, P()))
    if mesh.devices.flat[0].platform == "cpu":
        # Runs once: LLVM's optimisation costs more than it saves (tiny GSMR-CNN's init
        # compiles in 8.5 s of CPU instead of ~30 s, to the same values).
        return jitted.lower(rng).compile({"xla_backend_optimization_level": 0})(rng)
    return jitted(rng)


def make_train_step(loss_fn: LossFn, tx: optax.GradientTransformation, schedule: optax.Schedule,
                    mesh: Mesh, seed: int) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """The jitted, donated, data-parallel update ``(state, batch) -> (state, metrics)``.

    Metrics: the model's metrics averaged over devices, plus ``loss``, ``grad_norm``,
    ``lr`` and ``finite`` (1.0 when the update was applied)."""
    base = jax.random.key(seed)

    def per_device(state: TrainState, batch: dict):
        # Per-step, per-device randomness from (seed, step, device): reproducible on resume.
        rng = jax.random.fold_in(jax.random.fold_in(base, state.step), jax.lax.axis_index(DATA_AXIS))
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.extra, batch, rng)
        grads = jax.lax.pmean(grads, DATA_AXIS)
        loss = jax.lax.pmean(loss, DATA_AXIS)
        metrics = jax.lax.pmean(metrics, DATA_AXIS)
        gnorm = _global_norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)
        new = state.replace(step=state.step + finite.astype(jnp.int32),
                            params=keep(params, state.params), opt_state=keep(opt_state, state.opt_state))
        out = {**metrics, "loss": loss, "grad_norm": gnorm, "lr": schedule(state.step),
               "finite": finite.astype(jnp.float32)}
        return new, out

    step = jax.shard_map(per_device, mesh=mesh, in_specs=(P(), P(DATA_AXIS)), out_specs=(P(), P()),
                         check_vma=False)
    return jax.jit(step, donate_argnums=(0,))


def _global_norm(tree: Any) -> jax.Array:
    tree_mod = getattr(optax, "tree", None)          # optax.tree.norm replaces global_norm
    return tree_mod.norm(tree) if tree_mod is not None and hasattr(tree_mod, "norm") else optax.global_norm(tree)


# --------------------------------------------------------------------------- checkpoints
# The workdir layout, orbax calls and the fallback over unreadable steps live in
# jaxtog.workdir (the predictor reads the same checkpoints); these adapt it to TrainState.
def checkpoint_manager(workdir: str | Path, keep: int = 3, read_only: bool = False):
    """The orbax manager of ``workdir/checkpoints`` (:func:`jaxtog.workdir.checkpoint_manager`);
    ``read_only`` opens an existing folder and deletes nothing."""
    return workdirs.checkpoint_manager(workdir, keep=None if read_only else keep, create=not read_only)


def _as_tree(state: TrainState) -> dict[str, Any]:
    return {"step": state.step, "params": state.params, "opt_state": state.opt_state, "extra": state.extra}


def save_checkpoint(mngr, state: TrainState) -> int:
    return workdirs.save_checkpoint(mngr, int(jax.device_get(state.step)), _as_tree(state))


def _abstract(like: TrainState) -> dict[str, Any]:
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding), _as_tree(like))


def restore_checkpoint(mngr, like: TrainState, step: int | None = None, set_aside: bool = False) -> TrainState:
    """Restore into the structure, dtypes and shardings of ``like``: checkpoint ``step``,
    or the latest readable one (an unreadable newer step is reported, and with
    ``set_aside`` moved out of the way; see :func:`jaxtog.workdir.restore_checkpoint`)."""
    workdir = Path(str(mngr.directory)).parent
    tree, _ = workdirs.restore_checkpoint(workdir, _abstract(like), step, mngr=mngr, set_aside=set_aside)
    return TrainState(**tree)


def restore_latest_raw(workdir: str | Path) -> dict[str, Any]:
    """The latest readable checkpoint of ``workdir`` as saved (``step``, ``params``,
    ``opt_state``, ``extra``) on this process's first device; FileNotFoundError names the folder."""
    return workdirs.restore_checkpoint(workdir)[0]


def load_params_from(workdir: str | Path, like: TrainState, mesh: Mesh) -> TrainState:
    """Fine-tuning start: ``params`` and ``extra`` from another workdir's latest checkpoint,
    a fresh optimizer state and step 0. Shapes must match; mismatches are listed."""
    raw = restore_latest_raw(workdir)
    step = int(np.asarray(raw["step"])) if "step" in raw else "latest"
    want = {"params": like.params, "extra": like.extra}
    got = {"params": raw["params"], "extra": raw.get("extra", {}) or {}}
    wf = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(want)}
    gf = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(got)}
    problems = [f"missing {k}" for k in wf if k not in gf]
    problems += [f"{k}: shape {np.shape(gf[k])} != {tuple(v.shape)}" for k, v in wf.items()
                 if k in gf and tuple(np.shape(gf[k])) != tuple(v.shape)]
    if problems:
        raise workdirs.WorkdirError(f"--init-from {workdir} (step {step}) does not fit this model: "
                         + "; ".join(problems[:8]) + (" ..." if len(problems) > 8 else ""))
    leaves = [jnp.asarray(gf[jax.tree_util.keystr(k)], v.dtype)
              for k, v in jax.tree_util.tree_leaves_with_path(want)]
    loaded = replicate(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(want), leaves), mesh)
    print(f"initialised params from {workdir} step {step}")
    return like.replace(params=loaded["params"], extra=loaded["extra"])


# --------------------------------------------------------------------------- logging
class MetricsWriter:
    """``workdir/metrics.jsonl`` (one JSON object per line), TensorBoard if available."""

    def __init__(self, workdir: Path, enabled: bool = True):
        self.enabled = enabled
        self.path = workdirs.metrics_path(workdir)
        self._tb = None
        if enabled:
            try:
                from tensorboardX import SummaryWriter
                self._tb = SummaryWriter(str(workdir / "tensorboard"))
            except ImportError:
                pass

    def write(self, step: int, values: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        row = {"step": int(step), **{k: (v if isinstance(v, (str, dict)) else float(v)) for k, v in values.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self._tb is not None:
            for k, v in values.items():
                if not isinstance(v, (str, dict)):
                    self._tb.add_scalar(k, float(v), step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


# --------------------------------------------------------------------------- the loop
@dataclasses.dataclass
class TrainResult:
    state: TrainState
    step: int
    status: str                     # "done" | "time_limit"
    last_metrics: dict[str, float]
    skipped: dict[str, int]
    images_per_s: float
    first_step_s: float | None = None   # the loop's start to its first step done (compile included)


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm
    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True,
                mininterval=0.5 if sys.stderr.isatty() else 30.0)


def train(*, workdir: str | Path, config: Mapping[str, Any], init_fn: Callable[[jax.Array], Mapping[str, Any]],
          loss_fn: LossFn, make_batches: Callable[[int, int], Any],
          input_fn: Callable[[Mapping[str, np.ndarray]], Mapping[str, np.ndarray]] = dict,
          init_from: str | Path | None = None, hooks: Sequence[Callable[[int, dict], None]] = (),
          progress: bool = True) -> TrainResult:
    """Train (or resume) in ``workdir``.

    Args:
      config: ``{"train": {...}, "optim": {...}, ...}`` (the whole config is saved as
        ``workdir/config.json`` on the first run).
      make_batches: ``(process_index, process_count) -> batch source`` for this process.
      input_fn: numpy batch -> what the model needs (drops bookkeeping before transfer).
      init_from: another workdir to take params from when starting fresh (fine-tuning).
      hooks: called as ``hook(step, metrics)`` after each step's metrics reach the host.
    Raises:
      NonFiniteLoss: the loss went NaN/inf; the last good checkpoint is kept, the bad
        state is not saved.
    """
    maybe_initialize_distributed()
    workdir = Path(workdir)
    check_train_config(config)
    tc = dict(config["train"])
    total = int(tc["steps"])
    seed = int(tc.get("seed", 0))
    log_every = int(tc.get("log_every", 50))
    ckpt_every = int(tc.get("checkpoint_every", 1000))
    max_seconds = tc.get("max_train_seconds")
    lead = jax.process_index() == 0
    if lead:
        workdir.mkdir(parents=True, exist_ok=True)
        _write_config(workdir, config)

    mesh = make_mesh()
    if int(tc["batch_size"]) % mesh.size:
        raise ConfigError(f"train.batch_size {tc['batch_size']} is not divisible by {mesh.size} devices")
    tx, schedule = make_optimizer(config.get("optim", {}), total)
    state = create_state(init_fn, tx, jax.random.key(seed + 1), mesh)
    mngr = checkpoint_manager(workdir, keep=int(tc.get("keep_checkpoints", 3)))
    if mngr.latest_step() is not None:
        state = restore_checkpoint(mngr, state, set_aside=lead)
        start = int(jax.device_get(state.step))
        if lead:
            dropped = workdirs.truncate_metrics(workdir, start)
            print(f"resuming from {workdir} at step {start}"
                  + (f" ({dropped} metrics.jsonl rows after it dropped; they are logged again)" if dropped else ""))
    elif init_from:
        state = load_params_from(init_from, state, mesh)
    start = int(jax.device_get(state.step))
    if start >= total:
        if lead:
            print(f"{workdir} is at step {start}, train.steps is {total}: nothing to train")
        mngr.close()
        logged = [r for r in read_metrics(workdir) if r["step"] <= start]
        last = {k: v for k, v in logged[-1].items() if isinstance(v, (int, float))} if logged else {}
        return TrainResult(state=state, step=start, status="done", last_metrics=last, skipped={},
                           images_per_s=0.0)
    step_fn = make_train_step(loss_fn, tx, schedule, mesh, seed)
    source = make_batches(jax.process_index(), jax.process_count())
    writer = MetricsWriter(workdir, enabled=lead)
    bar = _progress(total, start, progress and lead)
    last_saved = mngr.latest_step()
    skipped: dict[str, int] = {}
    window: dict[str, list[float]] = {}
    status, last, rate = "done", {}, 0.0
    pending: tuple[int, dict] | None = None       # the previous step's metrics, on device
    first_step_s: float | None = None
    logged_first = False
    t_window, n_window, t_start, data_wait = time.perf_counter(), 0, time.perf_counter(), 0.0
    copy_mark = 0.0
    device_wait = [0.0]      # seconds blocked in check(): the device was the slower side

    def check(step: int, metrics_dev: dict) -> dict:
        t_dev = time.perf_counter()
        m = {k: float(v) for k, v in jax.device_get(metrics_dev).items()}
        device_wait[0] += time.perf_counter() - t_dev
        if m["finite"] < 1:
            raise NonFiniteLoss(
                f"non-finite loss at step {step} (loss={m['loss']}, grad_norm={m['grad_norm']}); "
                f"stopped without saving. Last good checkpoint: "
                f"{'step ' + str(last_saved) if last_saved is not None else 'none'} in {workdir / 'checkpoints'}")
        for h in hooks:
            h(step, m)
        return m

    try:
        with Prefetcher(source, start=start, workers=int(tc.get("workers", 0)),
                        mode=tc.get("prefetch", "process")) as batches:
            it = iter(batches)
            while True:
                t_wait = time.perf_counter()
                got = next(it, None)
                data_wait += time.perf_counter() - t_wait
                if got is None:
                    break
                k, batch, skips = got
                if k >= total:
                    break
                merge_skips(skipped, skips)
                state, metrics = step_fn(state, shard_batch(input_fn(batch), mesh))
                if first_step_s is None:
                    # One wait, at this run's first step: its compile (or a cached program's load)
                    # plus the first batch, the part of a time budget that is not training.
                    jax.block_until_ready(metrics)
                    first_step_s = time.perf_counter() - t_start
                    if lead:
                        print(f"first step (step {k + 1}) ready after {first_step_s:.1f} s "
                              "(compile + first batch)", flush=True)
                if pending is not None:     # read step k-1 while step k runs
                    m = check(*pending)
                    _accumulate(window, m)
                pending = (k + 1, metrics)
                n_window += int(tc["batch_size"])
                done = k + 1
                if done % log_every == 0 or done % ckpt_every == 0 or done == total:
                    m = check(*pending)
                    pending = None
                    _accumulate(window, m)
                    last = m
                    if done % log_every == 0 or done == total:
                        now = time.perf_counter()
                        rate = n_window / max(now - t_window, 1e-9)
                        row = {k2: float(np.mean(v)) for k2, v in window.items()}
                        # Shares of the window's wall time: in next() (data_wait: waiting for a
                        # finished batch), the prefetcher's copy out of its slots (its own thread),
                        # and blocked reading step metrics (device_wait: the device was busy).
                        # A data_wait with device_wait well above 0 cost the device nothing.
                        span = max(now - t_window, 1e-9)
                        if not logged_first:    # the run's first row carries its start-up time
                            row["first_step_s"], logged_first = first_step_s, True
                        row.update(images_per_s=rate, data_wait_fraction=data_wait / span,
                                   data_copy_fraction=(batches.copy_s - copy_mark) / span,
                                   device_wait_fraction=device_wait[0] / span, skipped=dict(skipped))
                        copy_mark, device_wait[0] = batches.copy_s, 0.0
                        writer.write(done, row)
                        if bar is not None:
                            bar.set_postfix(loss=f"{row['loss']:.4f}", img_s=f"{rate:.1f}",
                                            data_wait=f"{row['data_wait_fraction']:.0%}", refresh=False)
                        window, t_window, n_window, data_wait = {}, now, 0, 0.0
                    if done % ckpt_every == 0 or done == total:
                        last_saved = save_checkpoint(mngr, state)
                if bar is not None:
                    bar.update(1)
                if max_seconds and time.perf_counter() - t_start > float(max_seconds) and done < total:
                    if pending is not None:
                        last = check(*pending)
                        pending = None
                    last_saved = save_checkpoint(mngr, state)
                    status = "time_limit"
                    if lead:
                        print(f"\nstopped at step {done} after train.max_train_seconds={max_seconds}; "
                              f"checkpoint saved (rerun to continue)")
                    break
    finally:
        if bar is not None:
            bar.close()
        writer.close()
        mngr.wait_until_finished()
        mngr.close()
    if lead and skipped:
        print("data: " + ", ".join(f"{n} x {r}" for r, n in sorted(skipped.items())))
    return TrainResult(state=state, step=int(jax.device_get(state.step)), status=status,
                       last_metrics=last, skipped=skipped, images_per_s=rate, first_step_s=first_step_s)


def _accumulate(window: dict[str, list[float]], m: Mapping[str, float]) -> None:
    for k, v in m.items():
        window.setdefault(k, []).append(v)


def _write_config(workdir: Path, config: Mapping[str, Any]) -> None:
    """Save the config; on resume, say which settings differ from the saved ones (a
    broken saved config is an error naming it: the run would not know what it resumes)."""
    if workdirs.config_path(workdir).exists():
        diffs = workdirs.config_differences(workdirs.read_config(workdir), config)
        if diffs:
            print(f"warning: {workdirs.config_path(workdir)} differs from this run's config in {diffs[:10]}; "
                  "resuming with the new values", file=sys.stderr)
        return
    workdirs.write_config(workdir, config)


@contextlib.contextmanager
def training_source(reader: Any, workdir: str | Path, tc: Mapping[str, Any]):
    """The samples a trainer's batches read: ``reader`` itself, or with
    ``train.decode_cache`` true its samples decoded once (``train.workers`` processes) into
    ``<workdir>/decoded-p<process index>`` and served memory-mapped
    (:mod:`jaxtog.data.sample_cache`; the same samples, so the same batches). The folder
    is removed when the block ends, however it ends; a resumed run decodes again."""
    if not tc.get("decode_cache", False):
        yield reader
        return
    folder = Path(workdir) / f"decoded-p{jax.process_index()}"
    try:
        yield decoded_samples(reader, folder, workers=int(tc.get("workers", 0)))
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# --------------------------------------------------------------------------- config checks
def _whole(tc: Mapping[str, Any], key: str, default: Any, low: int) -> None:
    v = tc.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
        raise ConfigError(f"train.{key} must be an integer >= {low}, got {v!r}")


def check_train_config(config: Mapping[str, Any]) -> None:
    """ConfigError (a ValueError) naming the first bad ``train`` setting: ``steps``, ``batch_size``,
    ``log_every``, ``checkpoint_every``, ``keep_checkpoints`` integers >= 1, ``workers``
    >= 0, ``decode_cache`` a bool, ``max_train_seconds`` None or a positive number. Called by :func:`train`;
    trainers call it before reading their data, so a bad flag fails at once."""
    tc = config.get("train")
    if not isinstance(tc, Mapping):
        raise ConfigError("config needs a 'train' section")
    for key in ("steps", "batch_size"):
        if key not in tc:
            raise ConfigError(f"config train.{key} is missing")
        _whole(tc, key, None, 1)
    for key, default in (("log_every", 50), ("checkpoint_every", 1000), ("keep_checkpoints", 3)):
        _whole(tc, key, default, 1)
    _whole(tc, "workers", 0, 0)
    if not isinstance(tc.get("decode_cache", False), bool):
        raise ConfigError(f"train.decode_cache must be true or false, got {tc['decode_cache']!r}")
    ms = tc.get("max_train_seconds")
    if ms is not None and (isinstance(ms, bool) or not isinstance(ms, (int, float)) or not ms > 0):
        raise ConfigError(f"train.max_train_seconds must be None or a positive number, got {ms!r}")
