"""A training workdir: its ``config.json``, its orbax checkpoints and its ``metrics.jsonl``.

The one place that reads and writes a workdir; :mod:`train.loop` writes it,
:class:`jaxtog.predict.GSMRPredictor`, :mod:`train.matcher`, :mod:`eval` and the
``backbone`` extractor read it. Layout::

    WORKDIR/config.json                   the run's whole config (a JSON object)
    WORKDIR/checkpoints/<step>/           orbax checkpoints of {step, params, opt_state, extra}
    WORKDIR/checkpoints_unreadable/<step> steps set aside after they failed to restore
    WORKDIR/metrics.jsonl                 one JSON object per logged step ({"step": k, ...})

API:

Errors name the file: FileNotFoundError when it is missing, :class:`WorkdirError` (a
ValueError) when it cannot be used (JSON is read by :func:`jaxtog.data.io.read_json`).

* :func:`read_config` ``(workdir) -> dict``.
* :func:`write_config` ``(workdir, config) -> Path``: atomic (a kill leaves the old file or
  the new one, never half of one).
* :func:`config_differences` ``(old, new) -> [dotted keys]``.
* :func:`checkpoint_manager` ``(workdir, keep=3, create=True)``: an orbax
  ``CheckpointManager`` over ``WORKDIR/checkpoints`` (the standard item handler is
  registered up front, which keeps orbax from warning about metadata it cannot read).
* :func:`checkpoint_steps` ``(workdir) -> [int]``: finished steps, ascending (orbax
  finalises a step by renaming its temporary folder, so a kill mid-save leaves no step).
* :func:`save_checkpoint` ``(mngr, step, tree)``.
* :func:`restore_checkpoint` ``(workdir, target=None, step=None, mngr=None, set_aside=False)
  -> (tree, step)``: the latest *readable* step. When the newest steps fail to restore
  (a corrupt file, an empty folder) it says so on stderr and falls back to the newest
  step that restores; ``set_aside=True`` (training) also moves the unreadable steps to
  ``checkpoints_unreadable/`` so the run can save those steps again. A step asked for
  explicitly, or no readable step at all, is an error naming the folder and the reasons.
  ``target`` None restores every array onto this process's first device, whatever mesh
  it was saved from (8 GPUs -> 1 GPU or CPU).
* :func:`restore_variables` ``(workdir, step=None) -> (variables, step)``:
  ``{"params": ..., **extra}`` of a checkpoint, for inference.
* :func:`read_metrics` ``(workdir) -> [dict]`` and :func:`truncate_metrics`
  ``(workdir, step) -> int``: on resume, drop rows logged after the restored step (they
  will be logged again), so every step appears once.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
from pathlib import Path
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp

from jaxtog.data import io

CONFIG_NAME = "config.json"
CHECKPOINT_DIR = "checkpoints"
UNREADABLE_DIR = "checkpoints_unreadable"
METRICS_NAME = "metrics.jsonl"


class WorkdirError(ValueError):
    """A workdir file that cannot be used (broken config.json, no readable checkpoint);
    the message names it."""


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


# --------------------------------------------------------------------------- config.json
def config_path(workdir: str | Path) -> Path:
    return Path(workdir) / CONFIG_NAME


def read_config(workdir: str | Path) -> dict[str, Any]:
    """``WORKDIR/config.json`` as a dict; errors name the file."""
    path = config_path(workdir)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (is {workdir} a training workdir?)")
    try:
        config = io.read_json(path)
    except io.DatasetError as e:                 # the same message, as a workdir error
        raise WorkdirError(str(e)) from None
    if not isinstance(config, dict):
        raise WorkdirError(f"{path}: expected a JSON object, got {type(config).__name__}")
    return config


def write_config(workdir: str | Path, config: Mapping[str, Any]) -> Path:
    """Write ``config`` as ``WORKDIR/config.json`` atomically (temporary file + rename).

    A NaN or infinite value is refused (WorkdirError naming the key): JSON cannot hold it,
    and :func:`read_config` would reject the file on resume.
    """
    path = config_path(workdir)
    try:
        text = json.dumps(config, indent=2, sort_keys=True, default=str, allow_nan=False)
    except ValueError:
        keys = [k for k, v in _flat(config).items() if isinstance(v, float) and not math.isfinite(v)]
        raise WorkdirError(f"{path}: cannot store the non-finite value of {', '.join(keys) or 'a list item'} "
                           "(JSON has no NaN or inf)") from None
    tmp = path.with_name(f".{CONFIG_NAME}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """Dotted keys of ``new`` whose value differs from (or is missing in) ``old``;
    ``new`` is compared as its JSON round trip (tuples are lists there)."""
    fo, fn = _flat(old), _flat(json.loads(json.dumps(new, default=str)))
    return [k for k in fn if fo.get(k, object()) != fn[k]]


# --------------------------------------------------------------------------- checkpoints
def checkpoint_dir(workdir: str | Path) -> Path:
    return Path(workdir).absolute() / CHECKPOINT_DIR


def checkpoint_manager(workdir: str | Path, keep: int | None = 3, create: bool = True):
    """An orbax CheckpointManager over ``WORKDIR/checkpoints`` (``keep`` newest steps;
    ``create=False`` to read a folder that must already exist). A writer (``create``)
    removes the temporary folders of saves that a kill interrupted."""
    import orbax.checkpoint as ocp
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create, cleanup_tmp_directories=create)
    return ocp.CheckpointManager(checkpoint_dir(workdir), options=opts,
                                 item_handlers=ocp.StandardCheckpointHandler())


def checkpoint_steps(workdir: str | Path) -> list[int]:
    """Finished checkpoint steps of ``workdir``, ascending ([] when there are none)."""
    if not checkpoint_dir(workdir).is_dir():
        return []
    mngr = checkpoint_manager(workdir, keep=None, create=False)
    try:
        return sorted(mngr.all_steps())
    finally:
        mngr.close()


def save_checkpoint(mngr, step: int, tree: Any) -> int:
    """Save ``tree`` as step ``step`` (asynchronously; ``mngr.wait_until_finished()``)."""
    import orbax.checkpoint as ocp
    mngr.save(int(step), args=ocp.args.StandardSave(tree), force=True)
    return int(step)


def _single_device_target(mngr, step: int) -> Any:
    """Abstract restore target putting every saved array on this process's first device."""
    meta = mngr.item_metadata(step)
    meta = getattr(meta, "tree", meta)
    if meta is None:
        raise ValueError("no array metadata")
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def as_struct(m):
        if getattr(m, "shape", None) is not None and getattr(m, "dtype", None) is not None:
            return jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=sharding)
        return m
    return jax.tree.map(as_struct, meta)


def _reason(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text[:200]}" + ("..." if len(text) > 200 else "")


def _set_aside(root: Path, step: int) -> Path:
    dest_dir = root.parent / UNREADABLE_DIR
    dest_dir.mkdir(exist_ok=True)
    dest, n = dest_dir / str(step), 1
    while dest.exists():
        dest, n = dest_dir / f"{step}.{n}", n + 1
    shutil.move(str(root / str(step)), dest)
    return dest


def restore_checkpoint(workdir: str | Path, target: Any = None, step: int | None = None, *,
                       mngr=None, set_aside: bool = False,
                       warn: Callable[[str], None] = _warn) -> tuple[Any, int]:
    """``(tree, step)`` of the latest readable checkpoint (or of ``step``).

    Args:
      target: an abstract tree (``jax.ShapeDtypeStruct`` leaves with shardings) to restore
        into; None puts every saved array on this process's first device.
      step: this step only (an unreadable one is then an error, no fallback).
      mngr: an open manager of ``workdir`` (else one is opened and closed here).
      set_aside: move unreadable steps newer than the one restored to
        ``WORKDIR/checkpoints_unreadable/`` (only once an older step has restored, so a
        config change that no step fits moves nothing).
    Raises:
      FileNotFoundError: no checkpoint (or not ``step``); WorkdirError: none readable.
    """
    import orbax.checkpoint as ocp
    root = checkpoint_dir(workdir)
    own = mngr is None
    if own:
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: no checkpoints (train first, or check the workdir)")
        mngr = checkpoint_manager(workdir, keep=None, create=False)
    try:
        steps = sorted(mngr.all_steps())
        if not steps:
            raise FileNotFoundError(f"{root}: no finished checkpoint")
        if step is not None and int(step) not in steps:
            raise FileNotFoundError(f"{root}: no checkpoint for step {step}; have {steps}")
        failed: list[tuple[int, str]] = []
        for s in ([int(step)] if step is not None else steps[::-1]):
            try:
                tgt = _single_device_target(mngr, s) if target is None else target
                tree = mngr.restore(s, args=ocp.args.StandardRestore(tgt))
            except Exception as e:  # noqa: BLE001 -- any failure to read a step: try an older one
                failed.append((s, _reason(e)))
                continue
            if failed:
                moved = ""
                if set_aside:
                    dests = [_set_aside(root, f) for f, _ in failed]
                    moved = f"; moved to {dests[0].parent}"
                    mngr.reload()
                warn(f"checkpoint step{'s' if len(failed) > 1 else ''} "
                     f"{', '.join(str(f) for f, _ in failed)} in {root} unreadable "
                     f"({failed[0][1]}); using step {s}{moved}")
            return tree, s
        raise WorkdirError(f"{root}: no readable checkpoint: "
                         + "; ".join(f"step {f}: {r}" for f, r in failed))
    finally:
        if own:
            mngr.close()


def restore_variables(workdir: str | Path, step: int | None = None) -> tuple[dict[str, Any], int]:
    """``({"params": ..., **extra}, step)`` of a checkpoint (default the latest readable),
    every array on this process's first device."""
    tree, step = restore_checkpoint(workdir, step=step)
    if "params" not in tree:
        raise WorkdirError(f"{checkpoint_dir(workdir) / str(step)}: checkpoint has no 'params' "
                         f"(keys {sorted(tree)})")
    variables = {"params": tree["params"], **dict(tree.get("extra") or {})}
    return jax.tree.map(jnp.asarray, variables), step


# --------------------------------------------------------------------------- metrics.jsonl
def metrics_path(workdir: str | Path) -> Path:
    return Path(workdir) / METRICS_NAME


def _rows(path: Path) -> tuple[list[dict], int]:
    """Parsed rows and the number of lines that are not a JSON object with a step (a
    line torn by a kill mid-write)."""
    rows, bad = [], 0
    for line in path.read_text(errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)               # NaN allowed: a diverged run logs loss NaN
        except (ValueError, RecursionError):     # torn line; a 5000-digit int or deep nesting
            bad += 1
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), int):
            rows.append(row)
        else:
            bad += 1
    return rows, bad


def read_metrics(workdir: str | Path) -> list[dict]:
    """The rows of ``WORKDIR/metrics.jsonl`` ([] when absent; torn lines left out)."""
    path = metrics_path(workdir)
    return _rows(path)[0] if path.exists() else []


def truncate_metrics(workdir: str | Path, step: int) -> int:
    """Keep only rows with ``step <= step`` (and whole lines), rewriting the file
    atomically; returns how many lines were dropped."""
    path = metrics_path(workdir)
    if not path.exists():
        return 0
    rows, bad = _rows(path)
    keep = [r for r in rows if r["step"] <= step]
    dropped = len(rows) - len(keep) + bad
    if dropped:
        tmp = path.with_name(f".{METRICS_NAME}.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in keep))
        os.replace(tmp, path)
    return dropped
