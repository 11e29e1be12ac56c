"""Train GSMR-CNN.

    python -m train.gsmr                     # GPU: the r18_adamw recipe on the synthetic default
                                             # CPU only: a short demonstration (tiny config)
    python -m train.gsmr [--config r18_adamw|paper|quick|tiny|FILE.py] [--workdir DIR] [--steps N]
        [--split image|object] [--data DIR] [--init-from WORKDIR] [--batch-size B]
        [--set section.key=value ...]

Data: ``--data DIR`` reads any OCID-grasp layout (real OCID-grasp or a synthetic dataset)
with :class:`jaxtog.data.ocid.OCIDGrasp`; without it, ``sim.default_data.default_dataset()``
(the embedded synthetic default, made on first use). Training images come from the
``data_split`` training file (``training_0``; object-wise ``objectwise_training_0`` where it
exists; or the only ``training*.txt``: :func:`jaxtog.splits.resolve_split_file`). Categories
are :func:`jaxtog.splits.training_categories`: image-wise every evaluated category,
object-wise only those NOT held out (the held-out ones are what ``eval.gsmr --split
object`` tests).

Rerunning with the same ``--workdir`` resumes (same step, same data order);
``--init-from WORKDIR`` starts from another run's parameters (fine-tuning, e.g. synthetic
-> real OCID). Metrics go to ``WORKDIR/metrics.jsonl``; the config to
``WORKDIR/config.json`` (its ``model`` section is what :class:`jaxtog.predict.GSMRPredictor`
rebuilds the model from).

A bad flag, ``--set`` item, config, dataset folder or workdir file ends the run with one
line naming it (``error: ...``) and exit status 2; a non-finite loss with status 1.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import numpy as np

from jaxtog import configs, splits
from jaxtog import workdir as workdirs
from jaxtog.data.io import DatasetError
from jaxtog.data.pipeline import ExampleConfig, GSMRBatches, model_inputs
from jaxtog.data.targets import TargetIndex
from jaxtog.predict import model_config_from
from train import loop
from jaxtog.cli import USER_ERRORS, report_user_error
from train.detection import add_common_flags, apply_common_flags, model_fns, run_and_report

CONFIG_NAMES = ("r18_adamw", "paper", "quick", "tiny")
# The no-flag GPU run: the recipe issue 15's A/B chose (train/configs/gsmr_r18_adamw.py).
GPU_DEFAULT = "r18_adamw"
CONFIG_DIR = Path(__file__).parent / "configs"


# ============================================================================ config
def load_config(name: str) -> dict[str, Any]:
    """``paper`` | ``quick`` | ``tiny`` (``train/configs/gsmr_<name>.py``) or a path to a
    ``.py`` file defining ``get_config() -> dict`` (:func:`jaxtog.configs.load_config_file`)."""
    return configs.load_config_file(name, CONFIG_DIR, "gsmr_", CONFIG_NAMES)


def _model_defaults() -> dict[str, Any]:
    from jaxtog.models.gsmr import GSMRConfig
    return {f.name: f.default for f in dataclasses.fields(GSMRConfig)
            if f.default is not dataclasses.MISSING}


def apply_override(config: dict[str, Any], item: str) -> None:
    """``"section.key=value"`` into ``config`` (:func:`jaxtog.configs.apply_override`); model
    keys the config does not list are checked against GSMRConfig's defaults, then by
    GSMRConfig itself. Raises ConfigError naming the key."""
    configs.apply_override(config, item, open_sections=("model",), defaults={"model": _model_defaults()})


def model_config(config: Mapping[str, Any]):
    """The :class:`~jaxtog.models.gsmr.GSMRConfig` of ``config["model"]`` (the same
    reading as the predictor's, so training and inference agree)."""
    return model_config_from(config, "config")          # errors are ConfigErrors


def example_config(config: Mapping[str, Any], mcfg) -> ExampleConfig:
    """Pipeline settings; image and target sizes always come from the model."""
    data = dict(config.get("data", {}))
    for k in ("image_size", "target_size"):
        if k in data and tuple(np.atleast_1d(data[k])) != tuple(np.atleast_1d(getattr(mcfg, k))):
            raise configs.ConfigError(f"config data.{k}={data[k]} disagrees with model.{k}={getattr(mcfg, k)}; "
                                      f"set model.{k} only")
        data.pop(k, None)
    try:
        return ExampleConfig.from_dict({**data, "image_size": mcfg.image_size, "target_size": mcfg.target_size})
    except (TypeError, ValueError) as e:
        raise configs.ConfigError(f"config data section: {e}") from None


# ============================================================================ data
def data_root(config: Mapping[str, Any]) -> Path:
    """``dataset.root`` (``--data``), checked to be an OCID-layout folder, else the
    synthetic default dataset (made on first use)."""
    root = config["dataset"].get("root")
    if root:
        return splits.check_root(root, "--data")
    try:
        from sim.default_data import default_dataset
    except ImportError as e:
        raise DatasetError(f"no --data given and the synthetic default is unavailable ({e})") from None
    return Path(default_dataset())


def resolve_train_split(root: Path, name: str | None, split: str = "image") -> str:
    """The training split file (:func:`jaxtog.splits.resolve_split_file`)."""
    return splits.resolve_split_file(root, name, "training", split)


training_categories = splits.training_categories


def training_reader(root: Path, split: str, train_split: str | None):
    """``(reader, categories)``: the OCIDGrasp reader of the training images, keeping
    only instances of the training categories (others are background)."""
    from jaxtog.data.ocid import OCIDGrasp
    name = resolve_train_split(root, train_split, split)
    probe = OCIDGrasp(root, name, load_depth=False)
    cats = training_categories(probe.class_names, split, root)
    reader = OCIDGrasp(root, name, classes=cats, load_depth=False)
    if len(reader) == 0:
        raise DatasetError(f"{reader.split_file}: no training images")
    return reader, cats


# ============================================================================ model
def make_model_fns(mcfg):
    """``(init_fn, loss_fn)`` for :func:`train.loop.train` (:func:`train.detection.model_fns`)."""
    from jaxtog.models.gsmr import GSMRCNN, init_variables
    return model_fns(GSMRCNN(mcfg), init_variables, mcfg)


# ============================================================================ run
def train(config: Mapping[str, Any], workdir: str | Path, init_from: str | Path | None = None,
          progress: bool = True, hooks=()) -> loop.TrainResult:
    """Train GSMR-CNN with ``config`` in ``workdir`` (resuming if it holds checkpoints)."""
    config = copy.deepcopy(dict(config))
    loop.check_train_config(config)
    if workdirs.config_path(workdir).exists():          # a broken one fails before the data is read
        workdirs.read_config(workdir)
    mcfg = model_config(config)
    ecfg = example_config(config, mcfg)
    root = data_root(config)
    ds = config["dataset"]
    reader, cats = training_reader(root, ds.get("split", "image"), ds.get("train_split"))
    config["dataset"] = {**ds, "root": str(root), "train_split": str(reader.split_file),
                         "categories": list(cats), "num_images": len(reader)}
    tc = config["train"]
    print(f"GSMR-CNN {mcfg.backbone} {mcfg.image_size[0]}x{mcfg.image_size[1]} ({mcfg.dtype}); "
          f"{len(reader)} training images from {root} ({ds.get('split', 'image')}-wise, {len(cats)} categories); "
          f"batch {tc['batch_size']} over {jax.device_count()} {jax.default_backend()} device(s); "
          f"{tc['steps']} steps; workdir {workdir}")
    init_fn, loss_fn = make_model_fns(mcfg)
    seed = int(tc.get("seed", 0))
    with loop.training_source(reader, workdir, tc) as source:
        index = None
        if ecfg.target_mode != "same":
            print(f"indexing {len(source)} images for target_mode={ecfg.target_mode!r} ...")
            index = TargetIndex.build(len(source), source.__getitem__, needs_grasps=True)

        def make_batches(pi: int, pc: int) -> GSMRBatches:
            return GSMRBatches(source, int(tc["batch_size"]), ecfg, seed=seed, target_index=index,
                               process_index=pi, process_count=pc)

        return loop.train(workdir=workdir, config=config, init_fn=init_fn, loss_fn=loss_fn,
                          make_batches=make_batches, input_fn=model_inputs, init_from=init_from,
                          hooks=hooks, progress=progress)


def parse_args(argv: Sequence[str] | None):
    ap = argparse.ArgumentParser(prog="python -m train.gsmr", description=__doc__.split("\n\n")[0])
    add_common_flags(ap, f"one of {CONFIG_NAMES} or a config .py file (default: r18_adamw on a GPU, a tiny "
                     "demonstration on a CPU)", "checkpoints + metrics (default runs/gsmr_<config>_<split>)",
                     "an OCID-grasp layout folder (default: the synthetic default)")
    ap.add_argument("--split", choices=("image", "object"))
    return ap.parse_args(argv)


def build_config(args) -> tuple[dict[str, Any], str, bool]:
    """The run's config from the flags; returns ``(config, name, is_demo)``."""
    demo = args.config is None and jax.default_backend() == "cpu"
    name = args.config or ("tiny" if demo else GPU_DEFAULT)
    config = load_config(name)
    if demo:
        from train.configs.gsmr_tiny import DEMO
        for k, v in DEMO.items():
            apply_override(config, f"{k}={v!r}")
    apply_common_flags(config, args, apply_override)
    if args.split is not None:
        config["dataset"]["split"] = args.split
    return config, name, demo


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    loop.maybe_initialize_distributed()       # before anything asks JAX for its backend
    try:
        config, name, demo = build_config(args)
        loop.check_train_config(config)
    except USER_ERRORS as e:
        return report_user_error(e)
    split = config["dataset"].get("split", "image")
    workdir = Path(args.workdir or f"runs/gsmr_{'demo' if demo else Path(name).stem}_{split}")
    if demo:
        print("No GPU found: running a short DEMONSTRATION (tiny model, 128x160, "
              f"{config['train']['steps']} steps; a few minutes on 2 cores). It shows the pipeline "
              "end to end; it is not the paper's configuration.\n"
              f"For the full recipe run on a GPU:  python -m train.gsmr --config {GPU_DEFAULT}")
    evaluate = (f"python -m eval.gsmr --workdir {workdir} --split {split}"
                + (f" --data {config['dataset']['root']}" if config['dataset'].get('root') else ""))
    rc = run_and_report(lambda: train(config, workdir, init_from=args.init_from, progress=not args.no_progress),
                        workdir, evaluate)
    if rc == 0 and demo:
        print(f"(demonstration only; full recipe:  python -m train.gsmr --config {GPU_DEFAULT})")
    return rc


if __name__ == "__main__":
    sys.exit(main())
