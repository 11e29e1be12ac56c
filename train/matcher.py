"""Train the object matcher (OS-TOG's N-net) and report its Table IV-style accuracies.

    python -m train.matcher [--config resnet50|resnet50_paper|resnet18|tiny] [--data DIR] [--arc DIR]
        [--steps N] [--workdir DIR] [--umd DIR|none] [--database JSON] [--set key=value ...]

Data (``data.source``):

* ``"ocid"`` (``--data DIR``): scenes in the OCID-grasp layout -- the synthetic world's
  output (``python -m sim.make_dataset``) or real OCID -- read with
  :class:`jaxtog.data.ocid.OCIDGrasp`; every instance becomes a magnified segment
  (:mod:`jaxtog.data.segments`). Split and references: :func:`jaxtog.matcher_protocol.split_scenes`
  (held-out categories are the novel ones: the dataset's ``objectwise_categories.json``,
  :func:`jaxtog.splits.read_objectwise_categories`). A database JSON (``--database``, or
  ``DIR/database.json`` when present) gives each category's first reference image.
* ``"shapes"``: coloured OpenCV shapes, one category per shape (random colour, size,
  aspect, rotation, texture per instance): no files, for tests and the CPU ``tiny`` run.
* ``"arc"`` (``--arc DIR``): the ARC 2017 image-matching data (:mod:`jaxtog.data.arc`):
  observed training images train, product images are the references, the test split
  (with its candidate lists) is evaluated.

UMD_i crops are evaluated too when ``eval.umd`` points at them (default
``../shared/datasets/UMD_i`` when it exists; ``--umd none`` turns it off); see
:func:`jaxtog.matcher_protocol.split_umd` for the protocol, including the UMD objects that join
training.

Model and loss (``model``, ``loss``): :class:`jaxtog.models.embedder.Embedder` with a ResNet
trunk; triplets with margin ``loss.margin`` over ``sampler.classes_per_batch`` x
``sampler.samples_per_class`` balanced batches. ``loss.anchors = "batch"``: batch-all
triplets among the batch; ``"references"``: N-net's triplets, the anchor of a query the
nearest of ``sampler.refs_per_class`` reference segments of its class in the batch,
embedded by the trained network (``loss.reference_stream = "shared"``) or by a frozen
copy of the initial parameters (``"frozen"``, the two-stream option). ``loss.semi_hard``
mines one negative per pair. Augmentation on device: flips, quarter turns, colour
scaling. Training goes through :func:`train.loop.train` (checkpoints, metrics.jsonl,
time limit ``train.max_train_seconds``). The end of training prints the accuracy table
and writes ``WORKDIR/matcher_results.json`` (plus the untrained network's row when
``eval.at_start``). A bad flag, ``--set`` item, dataset or workdir file ends the run with
one line naming it and exit status 2; a non-finite loss with status 1.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import re
import sys
import time
from concurrent import futures
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxtog import configs
from jaxtog.cli import USER_ERRORS, report_user_error
from jaxtog import matcher_protocol as em
from jaxtog import workdir as workdirs
from jaxtog.data import io
from jaxtog.data.balanced import BalancedBatchSampler
from jaxtog.data.schema import Sample, SkipCounter, masks_to_boxes
from jaxtog.data.segments import SegmentSet, magnified_segment, segments_from_samples
from jaxtog.data.shapes import SHAPES, shape_segments
from jaxtog.splits import check_root, read_objectwise_categories
from jaxtog.models.embedder import (REFERENCE_COLLECTION, Embedder, batch_all_triplet_loss,
                                    embedder_from_config, reference_triplet_loss)
from train import loop

CONFIG_NAMES = ("resnet50", "resnet50_paper", "resnet18", "tiny")
CONFIG_DIR = Path(__file__).parent / "configs"
DEFAULT_UMD = Path(__file__).resolve().parents[1] / ".." / "shared" / "datasets" / "UMD_i"
REFERENCE = REFERENCE_COLLECTION      # the extra collection holding the frozen reference stream
# What a command-line user can get wrong; main() prints these as one line and exits 2.


# ============================================================================ config
def load_config(name: str) -> dict[str, Any]:
    """``train/configs/matcher_<name>.py`` for a name of :data:`CONFIG_NAMES`, or a ``.py``
    file defining ``get_config()`` (:func:`jaxtog.configs.load_config_file`)."""
    return configs.load_config_file(name, CONFIG_DIR, "matcher_", CONFIG_NAMES)


def apply_override(config: dict[str, Any], item: str) -> None:
    """``"a.b=value"`` into ``config`` (:func:`jaxtog.configs.apply_override`); ConfigError
    names a bad key or value."""
    configs.apply_override(config, item)


# ============================================================================ data
def ocid_segments(root: str | Path, split: str | None, size: int, min_pixels: int = 400,
                  max_images: int | None = None, workers: int = 8,
                  skips: SkipCounter | None = None) -> tuple[SegmentSet, str]:
    """Every instance of an OCID-layout dataset as a segment; returns (segments, reader report)."""
    from jaxtog.data.ocid import OCIDGrasp

    reader = OCIDGrasp(root, split=split, load_depth=False)
    n = len(reader) if max_images is None else min(len(reader), int(max_images))
    if n == 0:
        raise io.DatasetError(f"{root}: no images (split {split!r})")
    skips = skips if skips is not None else SkipCounter()

    def one(i: int) -> tuple[SegmentSet, SkipCounter]:
        inst, ids, classes = reader.instances(i)
        rgb_path = reader.paths(i)["rgb"]
        image = io.read_rgb(rgb_path)
        io.check_size(inst, image.shape[:2], reader.paths(i)["instances"], "instance mask")
        local = SkipCounter()
        masks = inst[None] == ids[:, None, None]
        sample = Sample(image=image, masks=masks, boxes=masks_to_boxes(masks),
                        category_ids=np.asarray(classes, np.int32),
                        category_names=[reader.class_names[c] for c in classes],
                        grasps=np.zeros((len(ids), 0, 5), np.float32),
                        grasp_valid=np.zeros((len(ids), 0), bool), meta={"path": str(rgb_path)})
        segs = segments_from_samples([sample], size, min_pixels, skips=local)
        return segs, local

    with futures.ThreadPoolExecutor(max(1, workers)) as pool:
        parts = list(pool.map(one, range(n)))
    for _, local in parts:
        for r, c in local.counts.items():
            skips.counts[r] = skips.counts.get(r, 0) + c
            skips.examples.setdefault(r, local.examples[r])
    segs = [p for p, _ in parts if len(p)]
    if not segs:
        raise io.DatasetError(f"{root}: no instance with >= {min_pixels} mask pixels in {n} images")
    return SegmentSet.concat(segs), f"{n} images; {skips.report()}"


def database_segments(path: str | Path, categories: Sequence[str], size: int) -> tuple[SegmentSet, list[str]]:
    """One reference segment per database object whose name is a category (or a category
    followed by ``_<digits>``); returns (segments, names of objects left out)."""
    from jaxtog.database import load_database

    db = load_database(path)
    cats = set(categories)
    imgs, masks, names, sources, unused = [], [], [], [], []
    for name, obj in db.objects.items():
        cat = name if name in cats else re.sub(r"_\d+$", "", name)
        if cat not in cats:
            unused.append(name)
            continue
        seg, m, _ = magnified_segment(obj.image, obj.mask, size)
        imgs.append(seg)
        masks.append(m)
        names.append(cat)
        sources.append(f"{obj.img_path}#database")
    if not imgs:
        return SegmentSet(np.zeros((0, size, size, 3), np.uint8), np.zeros((0, size, size), bool), [], []), unused
    return SegmentSet(np.stack(imgs), np.stack(masks), names, sources), unused


def umd_segments(root: str | Path, size: int) -> SegmentSet:
    from jaxtog.data.umd_i import load_umd_i
    return segments_from_samples(load_umd_i(root), size, min_pixels=1)


@dataclasses.dataclass
class Data:
    """Everything a run needs: evaluation splits, the training pool and its vocabulary.

    ``train_refs`` is a separate reference pool for ``loss.anchors = "references"`` (ARC
    product images); None means references are drawn from ``train`` itself.
    """

    splits: list[em.MatchingSplit]
    train: SegmentSet
    train_refs: SegmentSet | None
    vocab: list[str]
    notes: dict[str, Any]


def _default_database(root: str | Path) -> Path | None:
    """The synthetic world's ``reference/database.json`` (or ``database.json``) if present."""
    for rel in ("reference/database.json", "database.json"):
        if (Path(root) / rel).is_file():
            return Path(root) / rel
    return None


def _novel_categories(dc: dict[str, Any], present: list[str]) -> tuple[list[str] | None, str]:
    """Held-out categories: ``data.novel_categories`` if set, else the dataset's own
    object-wise split (its ``held_out`` names, :func:`jaxtog.splits.read_objectwise_categories`),
    else None (a seeded split of the categories present)."""
    if dc.get("novel_categories"):
        return list(dc["novel_categories"]), "config"
    listed = read_objectwise_categories(dc["root"])
    if listed is not None:
        if listed.held_out is None:
            raise io.DatasetError(f"{listed.path}: expected 'held_out' (a list of category names)")
        novel = [c for c in listed.held_out if c in present]
        if novel and len(novel) < len(present):
            return novel, str(listed.path)
    return None, "seeded split (data.split_seed, data.novel_fraction)"


def _resolve_umd(config: dict[str, Any]) -> Path | None:
    umd = config["eval"].get("umd", "default")
    if umd in (None, "", "none"):
        return None
    if umd == "default":
        return DEFAULT_UMD if (DEFAULT_UMD / "dataset").is_dir() else None
    return Path(umd)


def prepare_data(config: dict[str, Any]) -> Data:
    """Read the configured data, split it, and add the UMD_i split when available."""
    dc = config["data"]
    size = int(dc["segment_size"])
    notes: dict[str, Any] = {"source": dc["source"]}
    splits: list[em.MatchingSplit] = []
    train_refs = None
    if dc["source"] == "shapes":
        cats = SHAPES[:int(dc["shape_categories"])]
        segs = shape_segments(cats, int(dc["shapes_per_category"]), size, int(dc["split_seed"]))
        splits.append(em.split_scenes(segs, dc["novel_fraction"], int(dc["split_seed"]),
                                      dc["test_image_fraction"], int(dc["refs_per_category"]),
                                      int(dc["max_queries_per_category"]), name="shapes"))
    elif dc["source"] == "ocid":
        if not dc.get("root"):
            from sim.default_data import default_dataset
            dc["root"] = str(default_dataset(scenes=dc.get("default_scenes")))
        check_root(dc["root"], "--data")
        skips = SkipCounter()
        segs, report = ocid_segments(dc["root"], dc.get("split"), size, int(dc["min_pixels"]),
                                     dc.get("max_images"), int(dc.get("workers", 8)), skips)
        notes["reader"] = report
        db_path = dc.get("database") or _default_database(dc["root"])
        db_refs = None
        if db_path is not None:
            db_refs, unused = database_segments(db_path, sorted(set(segs.categories)), size)
            notes["database"] = {"path": str(db_path), "objects_not_categories": unused}
        novel, notes["novel_from"] = _novel_categories(dc, sorted(set(segs.categories)))
        splits.append(em.split_scenes(segs, dc["novel_fraction"], int(dc["split_seed"]),
                                      dc["test_image_fraction"], int(dc["refs_per_category"]),
                                      int(dc["max_queries_per_category"]), db_refs=db_refs,
                                      novel=novel, name="synthetic", group_of=em.ocid_sequence))
    elif dc["source"] == "arc":
        from jaxtog.data.arc import arc_segments, load_arc
        from jaxtog.metrics.oneshot import candidates_from_labels
        train_split, test_split = load_arc(dc["root"], "train"), load_arc(dc["root"], "test")
        train = arc_segments(train_split, size)
        train_refs = arc_segments(train_split, size, products=True)
        queries = arc_segments(test_split, size)
        refs = arc_segments(test_split, size, products=True)
        known = [n for n, k in zip(test_split.class_names, test_split.known) if k]
        cand = (candidates_from_labels(test_split.candidates, test_split.product_labels)
                if test_split.candidates is not None else None)
        splits.append(em.MatchingSplit("ARC", queries, refs, known, cand, train,
                                       {"known_categories": known}))
    else:
        raise ValueError(f"data.source must be 'shapes', 'ocid' or 'arc', got {dc['source']!r}")
    umd_root = _resolve_umd(config)
    if umd_root is not None:
        ec = config["eval"]
        if ec["umd_known"] not in ("synthetic", "seed"):
            raise ValueError(f"eval.umd_known must be 'synthetic' or 'seed', got {ec['umd_known']!r}")
        known = splits[0].known if ec["umd_known"] == "synthetic" else None
        splits.append(em.split_umd(umd_segments(umd_root, size), int(ec["umd_seed"]),
                                   float(ec["umd_known_fraction"]), float(ec["umd_train_fraction"]), known))
        notes["umd"] = str(umd_root)
    train = SegmentSet.concat([s.train for s in splits if s.train is not None and len(s.train)])
    vocab = sorted(set(train.categories) | (set(train_refs.categories) if train_refs is not None else set()))
    notes["train_segments"] = len(train)
    notes["train_categories"] = len(set(train.categories))
    return Data(splits, train, train_refs, vocab, notes)


class MatcherBatches:
    """Balanced batches for :func:`train.loop.train`: batch ``k`` depends on ``(seed, k)`` only.

    Layout: ``classes_per_batch`` groups, each ``samples_per_class`` queries followed by
    ``refs_per_class`` references of the same class (``is_ref`` marks them). Keys:
    ``images [B, S, S, 3] uint8``, ``labels [B] int32``, ``is_ref [B] bool``.
    """

    def __init__(self, data: Data, classes_per_batch: int, samples_per_class: int,
                 refs_per_class: int = 0, seed: int = 0):
        self.images = data.train.images
        self.labels, _ = data.train.label_ids(data.vocab)
        self.k, self.p, self.r = int(classes_per_batch), int(samples_per_class), int(refs_per_class)
        self.seed = int(seed)
        self.pool = data.train_refs if self.r else None
        take = self.p + (self.r if self.pool is None else 0)
        self.sampler = BalancedBatchSampler(self.labels, self.k, take, seed, min_samples=2)
        if self.pool is not None:
            self.pool_labels, _ = self.pool.label_ids(data.vocab)
            have = set(self.pool_labels.tolist())
            lacking = [data.vocab[c] for c in self.sampler.classes if c not in have]
            if lacking:
                raise ValueError(f"classes without reference images: {lacking[:10]}")

    @property
    def batch_size(self) -> int:
        return self.k * (self.p + self.r)

    def spec(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        s = self.images.shape[1:]
        b = self.batch_size
        return {"images": ((b, *s), np.dtype(np.uint8)), "labels": ((b,), np.dtype(np.int32)),
                "is_ref": ((b,), np.dtype(bool))}

    def fill(self, k: int, out: dict[str, np.ndarray]) -> dict[str, int]:
        idx = self.sampler.batch_at(k)
        group = self.p + self.r
        is_ref = np.tile(np.arange(group) >= self.p, self.k)
        if self.pool is None:
            out["images"][:] = self.images[idx]
            out["labels"][:] = self.labels[idx]
        else:
            rng = np.random.default_rng((self.seed, int(k), 1))
            q = idx.reshape(self.k, self.p)
            for g in range(self.k):
                c = self.labels[q[g, 0]]
                members = np.flatnonzero(self.pool_labels == c)
                refs = rng.choice(members, self.r, replace=len(members) < self.r)
                sl = slice(g * group, (g + 1) * group)
                out["images"][sl] = np.concatenate([self.images[q[g]], self.pool.images[refs]])
                out["labels"][sl] = c
        out["is_ref"][:] = is_ref
        return {}


# ============================================================================ model
def build_model(config: dict[str, Any]) -> Embedder:
    """The Embedder of ``config["model"]`` (:func:`jaxtog.models.embedder.embedder_from_config`)."""
    return embedder_from_config(config["model"])


def _model_variables(params: Any, extra: dict[str, Any]) -> dict[str, Any]:
    return {"params": params, **{k: v for k, v in extra.items() if k != REFERENCE}}


def make_init_fn(model: Embedder, config: dict[str, Any], size: int):
    frozen = config["loss"]["reference_stream"] == "frozen"

    def init_fn(rng):
        variables = dict(model.init(rng, jnp.zeros((1, size, size, 3), jnp.uint8)))
        if frozen:
            variables[REFERENCE] = variables["params"]
        return variables

    return init_fn


def augment(images: jax.Array, rng: jax.Array, cfg: dict[str, Any]) -> jax.Array:
    """Per-image random flip, quarter turn and colour scale (background stays 0)."""
    x = images.astype(jnp.float32)
    b = x.shape[0]
    k_flip, k_rot, k_col = jax.random.split(rng, 3)
    if cfg.get("flip", True):
        flip = jax.random.bernoulli(k_flip, 0.5, (b,))
        x = jnp.where(flip[:, None, None, None], x[:, :, ::-1], x)
    if cfg.get("rot90", True):
        turns = jax.random.randint(k_rot, (b,), 0, 4)
        rots = jnp.stack([jnp.rot90(x, t, axes=(1, 2)) for t in range(4)])      # [4, B, S, S, 3]
        x = jnp.take_along_axis(rots, turns[None, :, None, None, None], axis=0)[0]
    if cfg.get("channel_shuffle", False):
        # a random permutation of RGB per image: colour is not the category's cue
        perms = jnp.array([[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]])
        pick = perms[jax.random.randint(jax.random.fold_in(k_col, 1), (b,), 0, 6)]
        x = jnp.take_along_axis(x, pick[:, None, None, :], axis=-1)
    c = float(cfg.get("colour", 0.0))
    if c > 0:
        x = x * jax.random.uniform(k_col, (b, 1, 1, 3), minval=1 - c, maxval=1 + c)
    return jnp.clip(x, 0, 255)


def make_loss_fn(model: Embedder, config: dict[str, Any], batches: MatcherBatches):
    check_config(config)
    lc = config["loss"]
    if lc["anchors"] == "references" and batches.r < 1:
        raise configs.ConfigError("loss.anchors='references' needs batches with references (refs_per_class >= 1)")
    group = batches.p + batches.r
    is_ref = np.tile(np.arange(group) >= batches.p, batches.k)
    q_pos, r_pos = np.flatnonzero(~is_ref), np.flatnonzero(is_ref)   # static positions
    kw = dict(margin=float(lc["margin"]), semi_hard=bool(lc["semi_hard"]), reduction=lc["reduction"])
    aug = config["augment"]

    def loss_fn(params, extra, batch, rng):
        images = augment(batch["images"], rng, aug)
        labels = batch["labels"]
        variables = _model_variables(params, extra)
        if lc["anchors"] == "batch":
            return batch_all_triplet_loss(model.apply(variables, images), labels, **kw)
        if lc["reference_stream"] == "frozen":
            q = model.apply(variables, images[q_pos])
            r = jax.lax.stop_gradient(model.apply(_model_variables(extra[REFERENCE], extra), images[r_pos]))
        else:
            emb = model.apply(variables, images)
            q, r = emb[q_pos], emb[r_pos]
        return reference_triplet_loss(q, labels[q_pos], r, labels[r_pos], **kw)

    return loss_fn


# ============================================================================ evaluation
def make_embed(config: dict[str, Any]):
    """``(variables, images) -> embeddings``, jitted once per run (:func:`jaxtog.matcher_protocol.make_embed_fn`)."""
    model = build_model(config)
    return em.make_embed_fn(lambda v, x: model.apply(v, x), int(config["eval"]["batch_size"]))


def evaluate_variables(config: dict[str, Any], data: Data, variables: dict[str, Any],
                       embed=None) -> dict[str, Any]:
    """Table IV-style accuracies of every split for trained (or initial) variables."""
    embed = embed or make_embed(config)
    params = variables["params"]
    extra = {k: v for k, v in variables.items() if k != "params"}
    q_vars = _model_variables(params, extra)
    r_vars = (_model_variables(extra[REFERENCE], extra) if config["loss"]["reference_stream"] == "frozen"
              else q_vars)
    return em.evaluate(data.splits, lambda x: embed(q_vars, x), lambda x: embed(r_vars, x))


def restore_variables(workdir: str | Path) -> dict[str, Any]:
    """``{"params", **extra}`` of a workdir's latest readable checkpoint (:mod:`jaxtog.workdir`)."""
    return workdirs.restore_variables(workdir)[0]


# ============================================================================ run
def _batch_size(config: dict[str, Any]) -> int:
    sc = config["sampler"]
    refs = sc["refs_per_class"] if config["loss"]["anchors"] == "references" else 0
    return sc["classes_per_batch"] * (sc["samples_per_class"] + refs)


def check_config(config: dict[str, Any]) -> None:
    """ConfigError naming the first bad setting, before any data is read: the ``train``
    section (:func:`train.loop.check_train_config`, batch size from the sampler),
    ``sampler`` counts, ``loss.anchors`` / ``loss.reference_stream``, ``data.source``."""
    sc, lc = config.get("sampler", {}), config.get("loss", {})
    for key, low in (("classes_per_batch", 2), ("samples_per_class", 1), ("refs_per_class", 0)):
        v = sc.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise configs.ConfigError(f"sampler.{key} must be an integer >= {low}, got {v!r}")
    if lc.get("anchors") not in ("batch", "references"):
        raise configs.ConfigError(f"loss.anchors must be 'batch' or 'references', got {lc.get('anchors')!r}")
    if lc.get("reference_stream") not in ("shared", "frozen"):
        raise configs.ConfigError(f"loss.reference_stream must be 'shared' or 'frozen', "
                                  f"got {lc.get('reference_stream')!r}")
    if lc["anchors"] == "references" and sc["refs_per_class"] < 1:
        raise configs.ConfigError("loss.anchors='references' needs sampler.refs_per_class >= 1")
    if config.get("data", {}).get("source") not in ("shapes", "ocid", "arc"):
        raise configs.ConfigError(f"data.source must be 'shapes', 'ocid' or 'arc', "
                                  f"got {config.get('data', {}).get('source')!r}")
    loop.check_train_config({**config, "train": {**config["train"], "batch_size": _batch_size(config)}})


def run(config: dict[str, Any], workdir: str | Path, progress: bool = True) -> dict[str, Any]:
    """Prepare data, train, evaluate; returns (and writes) the results dict."""

    workdir = Path(workdir)
    check_config(config)
    if workdirs.config_path(workdir).exists():          # a broken one fails before the data is read
        workdirs.read_config(workdir)
    t0 = time.perf_counter()
    data = prepare_data(config)
    sc = config["sampler"]
    try:
        batches = MatcherBatches(data, sc["classes_per_batch"], sc["samples_per_class"],
                                 sc["refs_per_class"] if config["loss"]["anchors"] == "references" else 0,
                                 int(config["train"]["seed"]))
    except ValueError as e:      # e.g. fewer trainable classes than sampler.classes_per_batch
        raise configs.ConfigError(f"sampler: {e}") from None
    if len(batches.sampler.dropped_classes):
        print("not trained (fewer than 2 training segments): "
              + ", ".join(data.vocab[c] for c in batches.sampler.dropped_classes))
    config = copy.deepcopy(config)
    config["train"]["batch_size"] = batches.batch_size
    size = int(config["data"]["segment_size"])
    print(f"data: {data.notes['train_segments']} training segments of {data.notes['train_categories']} "
          f"categories; eval splits: " + ", ".join(f"{s.name} ({len(s.queries)} queries, {len(s.refs)} refs)"
                                                    for s in data.splits)
          + f"; prepared in {time.perf_counter() - t0:.1f} s")
    if data.notes.get("reader"):
        print(f"reader: {data.notes['reader']}")
    model = build_model(config)
    init_fn = make_init_fn(model, config, size)
    results: dict[str, Any] = {"config": config, "data": data.notes}
    embed = make_embed(config)
    if config["eval"].get("at_start"):
        # the loop's init key: this row is the network that training starts from
        init_vars = jax.jit(init_fn)(jax.random.key(int(config["train"]["seed"]) + 1))
        results["initial"] = evaluate_variables(config, data, dict(init_vars), embed)
        print(em.format_table(results["initial"], "untrained network (initial parameters):"))
    t_train = time.perf_counter()
    out = loop.train(workdir=workdir, config=config, init_fn=init_fn,
                     loss_fn=make_loss_fn(model, config, batches),
                     make_batches=lambda pi, pc: batches, progress=progress)
    train_s = time.perf_counter() - t_train
    variables = {"params": out.state.params, **out.state.extra}
    results["final"] = evaluate_variables(config, data, variables, embed)
    history = loop.read_metrics(workdir)
    results.update(step=out.step, status=out.status, train_seconds=train_s,
                   images_per_s=out.images_per_s, total_seconds=time.perf_counter() - t0,
                   loss_history=[(r["step"], r["loss"]) for r in history if "loss" in r],
                   last_metrics=out.last_metrics)
    print(em.format_table(results["final"], f"after {out.step} steps ({out.status}, {train_s:.0f} s training): "
                                            "one-shot matching accuracy (%)"))
    em.write_results(workdir / "matcher_results.json", results)
    print(f"results: {workdir / 'matcher_results.json'} (total {results['total_seconds']:.0f} s)")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m train.matcher",
                                 description="Train the OS-TOG object matcher (N-net) and report "
                                             "Table IV-style accuracies.")
    ap.add_argument("--config", default="resnet50", help=f"one of {CONFIG_NAMES} or a config .py file")
    ap.add_argument("--data", default=None, help="OCID-layout dataset folder (synthetic scenes)")
    ap.add_argument("--arc", default=None, help="ARC 2017 image-matching data folder instead")
    ap.add_argument("--database", default=None, help="database JSON with reference images")
    ap.add_argument("--umd", default=None, help="UMD_i root for the UMD_i row, or 'none'")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--workdir", default=None, help="default workdirs/matcher_<config>")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. --set loss.semi_hard=True")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.data and args.arc:
        ap.error("give --data or --arc, not both")
    try:
        config = load_config(args.config)
        if args.data:
            config["data"].update(source="ocid", root=args.data)
        if args.arc:
            config["data"].update(source="arc", root=args.arc)
        if args.database:
            config["data"]["database"] = args.database
        if args.umd is not None:
            config["eval"]["umd"] = args.umd
        if args.steps is not None:
            config["train"]["steps"] = args.steps
        for item in args.set:
            apply_override(config, item)
        check_config(config)
        workdir = args.workdir or f"workdirs/matcher_{Path(args.config).stem}"
        run(config, workdir, progress=not args.no_progress)
    except loop.NonFiniteLoss as e:
        print(f"\nERROR: {e}", file=sys.stderr)
        return 1
    except USER_ERRORS as e:
        return report_user_error(e)
    return 0


if __name__ == "__main__":
    sys.exit(main())
