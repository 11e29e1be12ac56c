"""What :mod:`train.segmenter` and :mod:`train.grasp_detector` share: one trainer of a
two-stage detector (:mod:`jaxtog.models.detector`) through :func:`train.loop.train`.

A :class:`Detector` names the model family (config file prefix, model and config
classes, batch source, data format); :func:`main` is the whole command line:

    python -m train.<family> [--config default|tiny|FILE.py] [--data DIR] [--workdir DIR]
        [--steps N] [--batch-size B] [--init-from WORKDIR] [--set section.key=value ...]

Config sections: ``model`` (the model config's fields), ``data``
(:class:`jaxtog.data.detection_batches.DetectionExampleConfig`; the image size comes
from the model), ``dataset`` (``root``: None = ``sim.default_data.default_dataset()``,
the synthetic default, made on first use; ``train_split``: a ``data_split`` file;
``format``: auto | ocid | cornell; ``folds`` / ``test_fold``: Cornell's image-wise
split), ``train`` and ``optim`` (:mod:`train.loop`). Without ``--config`` a machine
without a GPU runs the family's tiny config with its ``DEMO`` overrides.

Rerunning with the same ``--workdir`` resumes; a non-finite loss stops the run (exit 1);
a bad flag, ``--set`` item, config, dataset or workdir file is one line ``error: ...``
and exit status 2. ``WORKDIR/config.json``'s ``model`` section is what
:mod:`jaxtog.ostog_models` rebuilds the model from.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax

from jaxtog import configs
from jaxtog.cli import USER_ERRORS, report_user_error
from jaxtog import workdir as workdirs
from jaxtog.data.detection_batches import DetectionExampleConfig, detect_format, model_inputs, open_dataset
from jaxtog.data.io import DatasetError
from jaxtog.predict import model_config_from
from train import loop

CONFIG_DIR = Path(__file__).parent / "configs"
CONFIG_NAMES = ("default", "tiny")
# What a command-line user can get wrong (train.gsmr's too): one line `error: ...`, exit status 2.


@dataclasses.dataclass(frozen=True)
class Detector:
    """One trainable detector family.

    ``family``: config prefix and command (``train/configs/<family>_<name>.py``,
    ``python -m train.<family>``); ``config_cls`` / ``model_cls``: the model config and
    module; ``init``: ``(config, rng) -> variables``; ``batches``: the batch source class
    (``(reader, batch_size, DetectionExampleConfig, seed=, process_index=, process_count=)``);
    ``keys``: the batch keys the model reads; ``formats``: dataset formats it trains on.
    """

    family: str
    title: str
    config_cls: type
    model_cls: type
    init: Callable[[Any, jax.Array], Mapping[str, Any]]
    batches: type
    keys: tuple[str, ...]
    formats: tuple[str, ...] = ("ocid",)


# ============================================================================ config
def model_section(mcfg) -> dict[str, Any]:
    """The fields of model config ``mcfg`` that differ from its class defaults, as a
    config ``model`` section (so a config file can take a model from code, e.g.
    :func:`jaxtog.models.mask_rcnn.tiny_mask_rcnn_config`, without repeating it)."""
    base = type(mcfg)()
    out = {}
    for f in dataclasses.fields(mcfg):
        v = getattr(mcfg, f.name)
        if v != getattr(base, f.name):
            out[f.name] = dict(v) if f.name == "loss_weights" else v
    return out


def load_config(det: Detector, name: str) -> dict[str, Any]:
    """``default`` | ``tiny`` or a ``.py`` file with ``get_config()`` (:func:`jaxtog.configs.load_config_file`)."""
    return configs.load_config_file(name, CONFIG_DIR, f"{det.family}_", CONFIG_NAMES)


def apply_override(det: Detector, config: dict[str, Any], item: str) -> None:
    """``section.key=value`` into ``config``; model keys not listed are checked against
    the model config's defaults, then by the model config itself."""
    defaults = {f.name: f.default for f in dataclasses.fields(det.config_cls) if f.default is not dataclasses.MISSING}
    configs.apply_override(config, item, open_sections=("model",), defaults={"model": defaults})


def model_config(det: Detector, config: Mapping[str, Any]):
    """The model config of ``config["model"]`` (the reading the predictors use:
    :func:`jaxtog.predict.model_config_from`; errors are ConfigErrors)."""
    return model_config_from(config, "config", det.config_cls)


def example_config(config: Mapping[str, Any], mcfg) -> DetectionExampleConfig:
    """The ``data`` section; the image size always comes from the model."""
    data = dict(config.get("data", {}))
    if "image_size" in data and tuple(data["image_size"]) != tuple(mcfg.image_size):
        raise configs.ConfigError(f"config data.image_size={data['image_size']} disagrees with "
                                  f"model.image_size={mcfg.image_size}; set model.image_size only")
    data.pop("image_size", None)
    try:
        return DetectionExampleConfig.from_dict({**data, "image_size": mcfg.image_size})
    except (TypeError, ValueError) as e:
        raise configs.ConfigError(f"config data section: {e}") from None


# ============================================================================ data + model
def data_root(config: Mapping[str, Any]) -> Path:
    """``dataset.root`` (``--data``) or the synthetic default (made on first use)."""
    root = config["dataset"].get("root")
    if root:
        return Path(root)
    try:
        from sim.default_data import default_dataset
    except ImportError as e:
        raise DatasetError(f"no --data given and the synthetic default is unavailable ({e})") from None
    return Path(default_dataset())


def dataset(det: Detector, ds: Mapping[str, Any], root: Path, role: str, split_name: str | None = None):
    """``(reader, description)`` of the ``role`` images of ``root`` under a ``dataset``
    config section (``format``, ``folds``, ``test_fold``); a format the family cannot
    train on is a ConfigError."""
    fmt = ds.get("format", "auto")
    if fmt not in ("auto",) + det.formats:
        raise configs.ConfigError(f"dataset.format must be one of {('auto',) + det.formats} for the "
                                  f"{det.family}, got {fmt!r}")
    if fmt == "auto":
        fmt = detect_format(root)
        if fmt not in det.formats:
            raise DatasetError(f"--data {root}: a {fmt} folder, but the {det.family} needs "
                               f"{' or '.join(det.formats)} (instance masks)")
    try:
        return open_dataset(root, role, format=fmt, split_name=split_name, folds=ds.get("folds", 5),
                            test_fold=ds.get("test_fold", 0))
    except (DatasetError, configs.ConfigError):
        raise
    except ValueError as e:
        raise configs.ConfigError(f"config dataset section: {e}") from None


def model_fns(model: Any, init: Callable[[Any, jax.Array], Mapping[str, Any]], mcfg):
    """``(init_fn, loss_fn)`` for :func:`train.loop.train` of any two-stage detector
    (``model.apply(variables, batch, train=True, rngs={"sample": rng}) -> (losses, aux)``;
    ``init(mcfg, rng)`` its variables): the loss is ``losses["total"]``, every other term
    and the model's aux scalars are logged. GSMR-CNN's trainer uses it too."""

    def init_fn(rng):
        return init(mcfg, rng)

    def loss_fn(params, extra, batch, rng):
        losses, aux = model.apply({"params": params, **extra}, batch, train=True, rngs={"sample": rng})
        return losses["total"], {**{k: v for k, v in losses.items() if k != "total"}, **aux}

    return init_fn, loss_fn


def make_model_fns(det: Detector, mcfg):
    """:func:`model_fns` of ``det``'s model."""
    return model_fns(det.model_cls(mcfg), det.init, mcfg)


def train(det: Detector, config: Mapping[str, Any], workdir: str | Path, init_from: str | Path | None = None,
          progress: bool = True) -> loop.TrainResult:
    """Train (or resume) ``det`` with ``config`` in ``workdir``."""
    config = copy.deepcopy(dict(config))
    loop.check_train_config(config)
    if workdirs.config_path(workdir).exists():           # a broken one fails before the data is read
        workdirs.read_config(workdir)
    mcfg = model_config(det, config)
    ecfg = example_config(config, mcfg)
    root = data_root(config)
    reader, desc = dataset(det, config["dataset"], root, "training", config["dataset"].get("train_split"))
    config["dataset"] = {**config["dataset"], "root": str(root), "num_images": len(reader)}
    tc = config["train"]
    print(f"{det.title}: {mcfg.backbone} {mcfg.image_size[0]}x{mcfg.image_size[1]} ({mcfg.dtype}); {desc}; "
          f"batch {tc['batch_size']} over {jax.device_count()} {jax.default_backend()} device(s); "
          f"{tc['steps']} steps; workdir {workdir}")
    init_fn, loss_fn = make_model_fns(det, mcfg)
    seed = int(tc.get("seed", 0))

    with loop.training_source(reader, workdir, tc) as source:
        def make_batches(pi: int, pc: int):
            return det.batches(source, int(tc["batch_size"]), ecfg, seed=seed, process_index=pi, process_count=pc)

        return loop.train(workdir=workdir, config=config, init_fn=init_fn, loss_fn=loss_fn,
                          make_batches=make_batches, input_fn=model_inputs(det.keys), init_from=init_from,
                          progress=progress)


# ============================================================================ command line
# The pieces every trainer's command line shares (this module's main and train.gsmr's).
def add_common_flags(ap: argparse.ArgumentParser, config_help: str, workdir_help: str, data_help: str) -> None:
    """``--config --workdir --steps --batch-size --data --init-from --set --no-progress``."""
    ap.add_argument("--config", help=config_help)
    ap.add_argument("--workdir", help=workdir_help)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--data", help=data_help)
    ap.add_argument("--init-from", help="workdir whose latest params start this run (fine-tuning)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. --set optim.lr=0.01 (repeatable)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")


def apply_common_flags(config: dict[str, Any], args, override: Callable[[dict[str, Any], str], None]) -> None:
    """``--set`` items (through ``override``), then ``--steps``, ``--batch-size``, ``--data``."""
    for item in args.set:
        override(config, item)
    if args.steps is not None:
        config["train"]["steps"] = args.steps
    if args.batch_size is not None:
        config["train"]["batch_size"] = args.batch_size
    if args.data is not None:
        config["dataset"]["root"] = args.data


def run_and_report(run: Callable[[], loop.TrainResult], workdir: Path, evaluate: str) -> int:
    """Run the training; print how it ended and the command that evaluates it. Exit
    status 0, 1 for a non-finite loss, 2 for a user error (one line ``error: ...``)."""
    try:
        res = run()
    except loop.NonFiniteLoss as e:
        print(f"\nERROR: {e}", file=sys.stderr)
        return 1
    except USER_ERRORS as e:
        return report_user_error(e)
    m = res.last_metrics
    loss = f"loss {m['loss']:.4f}" if "loss" in m else "no loss logged"
    rate = f"; {res.images_per_s:.1f} images/s" if res.images_per_s else ""      # none when nothing trained
    print(f"finished: step {res.step} ({res.status}); {loss}{rate}; workdir {workdir}")
    print(f"evaluate:  {evaluate}")
    return 0


def parse_args(det: Detector, argv: Sequence[str] | None):
    ap = argparse.ArgumentParser(prog=f"python -m train.{det.family}", description=f"Train the {det.title}.")
    formats = "an OCID-grasp layout folder" + (" or a Cornell folder" if "cornell" in det.formats else "")
    add_common_flags(ap, f"one of {CONFIG_NAMES} or a config .py file (default: 'default' on a GPU, a tiny "
                     "demonstration on a CPU)", f"checkpoints + metrics (default runs/{det.family}_<config>)",
                     f"{formats} (default: the synthetic default)")
    return ap.parse_args(argv)


def build_config(det: Detector, args) -> tuple[dict[str, Any], str, bool]:
    """The run's config from the flags: ``(config, name, is_demo)``."""
    demo = args.config is None and jax.default_backend() == "cpu"
    name = args.config or ("tiny" if demo else "default")
    config = load_config(det, name)
    if demo:
        tiny = importlib.import_module(f"train.configs.{det.family}_tiny")
        for k, v in tiny.DEMO.items():
            apply_override(det, config, f"{k}={v!r}")
    apply_common_flags(config, args, lambda c, item: apply_override(det, c, item))
    return config, name, demo


def main(det: Detector, argv: Sequence[str] | None = None) -> int:
    args = parse_args(det, argv)
    loop.maybe_initialize_distributed()
    try:
        config, name, demo = build_config(det, args)
        loop.check_train_config(config)
    except USER_ERRORS as e:
        return report_user_error(e)
    workdir = Path(args.workdir or f"runs/{det.family}_{'demo' if demo else Path(name).stem}")
    if demo:
        print(f"No GPU found: running a short DEMONSTRATION (tiny {det.title}, {config['train']['steps']} "
              f"steps). For the full configuration run on a GPU:  python -m train.{det.family} --config default")
    return run_and_report(lambda: train(det, config, workdir, init_from=args.init_from, progress=not args.no_progress),
                          workdir, f"python -m eval.{det.family} --workdir {workdir}")
