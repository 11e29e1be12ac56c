"""The object matcher's evaluation protocol: splits, embeddings, Table IV-style accuracies.

``train.matcher`` (at the end of training) and ``eval.matcher`` (on a saved workdir) both
call these, so the numbers of both are the same computation.

Metrics are :func:`jaxtog.metrics.oneshot.one_shot_accuracies` (the ARC 2017
``evaluateModel.m`` rule): each query's prediction is the category of its nearest
reference embedding (L2); ``known`` / ``novel`` / ``mixed`` are top-1 accuracies over
queries of training categories, of held-out categories, and of all; ``known_vs_novel``
thresholds the nearest distance at the best of 0, 0.01 .. 1.2 (an oracle threshold, as
published); ``known_vs_novel_trivial`` is what calling every query known (or every one
novel) scores, the floor to read it against.

Protocols:

* **Synthetic (or any OCID-layout) scenes** -- :func:`split_scenes`. Categories are split
  into known / novel: the dataset's own object-wise held-out categories when it has
  them (``data_split/objectwise_categories.json``, as the synthetic world writes), else
  :func:`jaxtog.data.ocid.object_wise_split` (``novel_fraction``, ``split_seed``). Scenes
  (sequence folders: every view of a scene together) are split into train / test with
  the same seed; object instances recur across scenes, so a known-category test query
  may be an object seen in other training scenes (as ARC's known objects are). Training
  uses known-category segments of train images only. References: per category,
  ``refs_per_category`` segments (the database's reference image first, when one is
  given for that category) taken out of the query pool; queries: every remaining
  known-category segment of the test images and novel-category segment of any image
  (capped per category). Several references of one category: the nearest counts.
* **UMD_i crops** -- :func:`split_umd`; queries are UMD objects, references every other
  UMD object (a query never matches itself), correct when the nearest other object has
  the query's category. Which categories are *known* (``eval.umd_known``):

  - ``"synthetic"``: the UMD categories that are known (training) categories of the
    synthetic split -- 11 of UMD's 16 categories exist in the synthetic world (bowl, cup,
    hammer, knife, ladle, mallet, mug, scissors, scoop, spoon, trowel); those among its
    held-out categories, and pot, shears, shovel, tenderizer, turner, are novel. No UMD
    object is trained on; every one of the 94 objects is a query. A sim-to-real test:
    known means "this category was seen, in simulation only".
  - ``"seed"``: the 16 categories (sorted) are permuted with
    ``numpy.random.default_rng(umd_seed)`` and the first ``round(umd_known_fraction *
    16)`` are known. Of each known category ``floor(umd_train_fraction * n)`` objects
    (the first of a seeded permutation; at least one is always left) join training under
    the label ``umd/<category>`` (never merged with a synthetic category of the same
    name); queries are the objects not trained on. ``umd_train_fraction = 0``: no UMD
    training, every object a query, the split then only labels categories.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxtog.data.ocid import object_wise_split
from jaxtog.data.segments import SegmentSet
from jaxtog.metrics.oneshot import one_shot_accuracies

METRICS = ("known", "novel", "mixed", "known_vs_novel")
UMD_PREFIX = "umd/"


@dataclasses.dataclass
class MatchingSplit:
    """Queries against references, with known categories and optional candidate masks.

    Attributes:
      name: row name in the table.
      queries: query segments; refs: reference segments.
      known: categories seen in training (the rest of the queries' categories are novel).
      candidates: optional ``[Q, R] bool`` allowed references per query.
      train: segments that may be trained on (known categories only), or None.
      info: provenance written to the results (lists of categories, objects ...).
    """

    name: str
    queries: SegmentSet
    refs: SegmentSet
    known: list[str]
    candidates: np.ndarray | None = None
    train: SegmentSet | None = None
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


def _image_of(source: str) -> str:
    return source.rsplit("#", 1)[0]


def ocid_sequence(source: str) -> str:
    """``<seq>/rgb/<image>#k`` -> ``<seq>``: all views of one scene split together."""
    return str(Path(_image_of(source)).parent.parent)


def category_split(categories: Sequence[str], novel_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Sorted category names -> (known, novel) with :func:`object_wise_split`'s draw."""
    names = sorted(set(categories))
    if len(names) < 2:
        raise ValueError(f"need at least 2 categories to hold some out, got {names}")
    known_ids, novel_ids = object_wise_split(range(len(names)), novel_fraction, seed, ignore=())
    return [names[i] for i in known_ids], [names[i] for i in novel_ids]


def split_scenes(segs: SegmentSet, novel_fraction: float = 0.3, seed: int = 0,
                 test_image_fraction: float = 0.2, refs_per_category: int = 1,
                 max_queries_per_category: int = 200, db_refs: SegmentSet | None = None,
                 novel: Sequence[str] | None = None, name: str = "synthetic",
                 group_of: Callable[[str], str] = _image_of) -> MatchingSplit:
    """The synthetic-scene protocol (module docstring). ``segs.sources`` are ``image#k``.

    Args:
      novel: explicit held-out categories (overrides ``novel_fraction``).
      db_refs: reference segments from a database (one per category it covers).
      group_of: source -> the unit that goes wholly to train or test (default the image;
        :func:`ocid_sequence` keeps every view of a scene together).
    """
    if novel is None:
        known, novel = category_split(segs.categories, novel_fraction, seed)
    else:
        novel = sorted(set(novel))
        known = sorted(set(segs.categories) - set(novel))
    rng = np.random.default_rng(seed)
    images = sorted({group_of(s) for s in segs.sources})
    n_test = max(1, int(round(test_image_fraction * len(images))))
    test_images = set(np.asarray(images)[rng.permutation(len(images))[:n_test]].tolist())
    cats = np.asarray(segs.categories)
    in_test = np.array([group_of(s) in test_images for s in segs.sources], bool)
    is_known = np.isin(cats, known)
    train_idx = np.flatnonzero(is_known & ~in_test)
    pool = np.flatnonzero(~is_known | in_test)
    db_cats = set(db_refs.categories) if db_refs is not None else set()
    ref_idx, query_idx = [], []
    for c in known + list(novel):
        members = rng.permutation(pool[cats[pool] == c])
        n_ref = max(refs_per_category - (c in db_cats), 0)
        ref_idx += members[:n_ref].tolist()
        query_idx += members[n_ref:n_ref + max_queries_per_category].tolist()
    refs = segs.subset(sorted(ref_idx))
    if db_refs is not None and len(db_refs):
        use = [i for i, c in enumerate(db_refs.categories) if c in set(known) | set(novel)]
        refs = SegmentSet.concat([db_refs.subset(use), refs])
    missing = sorted((set(known) | set(novel)) - set(refs.categories))
    info = {"known_categories": known, "novel_categories": list(novel), "groups": len(images),
            "test_groups": len(test_images), "train_segments": int(len(train_idx)),
            "refs_per_category": refs_per_category, "database_refs": sorted(db_cats),
            "categories_without_reference": missing}
    return MatchingSplit(name, segs.subset(sorted(query_idx)), refs, known,
                         train=segs.subset(train_idx), info=info)


def split_umd(segs: SegmentSet, seed: int = 0, known_fraction: float = 0.5,
              train_fraction: float = 0.5, known: Sequence[str] | None = None) -> MatchingSplit:
    """The UMD_i protocol (module docstring); ``segs`` holds one segment per object.

    ``known`` given: those categories are known (e.g. the synthetic training categories),
    no UMD object is trained on and every object is a query; else the seeded split.
    """
    names = sorted(set(segs.categories))
    rng = np.random.default_rng(seed)
    if known is not None:
        known = sorted(set(known) & set(names))
        train_fraction = 0.0
    else:
        n_known = int(round(known_fraction * len(names)))
        known = sorted(np.asarray(names)[rng.permutation(len(names))[:n_known]].tolist())
    cats = np.asarray(segs.categories)
    train_idx = []
    for c in known:
        members = np.flatnonzero(cats == c)
        n_train = min(int(math.floor(train_fraction * len(members))), len(members) - 1)
        train_idx += rng.permutation(members)[:n_train].tolist()
    train_idx = sorted(train_idx)
    query_idx = [i for i in range(len(segs)) if i not in set(train_idx)]
    candidates = np.ones((len(query_idx), len(segs)), bool)
    candidates[np.arange(len(query_idx)), query_idx] = False       # never match yourself
    train = segs.subset(train_idx)
    train = dataclasses.replace(train, categories=[UMD_PREFIX + c for c in train.categories])
    info = {"known_categories": known, "novel_categories": sorted(set(names) - set(known)),
            "train_objects": [segs.sources[i] for i in train_idx], "queries": len(query_idx),
            "seed": seed, "known_fraction": known_fraction, "train_fraction": train_fraction}
    if train_fraction == 0.0 and known is not None:
        info["known_from"] = "given"
    return MatchingSplit("UMD_i", segs.subset(query_idx), segs, known, candidates, train, info)


# ----------------------------------------------------------------------------- embedding
def make_embed_fn(apply_fn: Callable[[Any, jax.Array], jax.Array], batch_size: int = 64
                  ) -> Callable[[Any, np.ndarray], np.ndarray]:
    """``(variables, images [N, S, S, 3] uint8) -> [N, D] float32`` in fixed-size jitted
    chunks (the last one padded), so every call compiles once per segment size."""
    jitted = jax.jit(apply_fn)

    def embed(variables: Any, images: np.ndarray) -> np.ndarray:
        n = len(images)
        out = []
        for start in range(0, n, batch_size):
            chunk = images[start:start + batch_size]
            pad = batch_size - len(chunk)
            if pad:
                chunk = np.concatenate([chunk, np.zeros((pad, *chunk.shape[1:]), chunk.dtype)])
            out.append(np.asarray(jitted(variables, jnp.asarray(chunk)))[:batch_size - pad])
        return np.concatenate(out) if out else np.zeros((0, 0), np.float32)

    return embed


def evaluate_split(split: MatchingSplit, query_emb: np.ndarray, ref_emb: np.ndarray) -> dict[str, Any]:
    """Accuracies of one split from its query and reference embeddings."""
    vocab = sorted(set(split.queries.categories) | set(split.refs.categories))
    index = {c: i for i, c in enumerate(vocab)}
    ql = np.array([index[c] for c in split.queries.categories], np.int64)
    rl = np.array([index[c] for c in split.refs.categories], np.int64)
    known_ids = [index[c] for c in split.known if c in index]
    acc = one_shot_accuracies(query_emb, ql, ref_emb, rl, known_ids, split.candidates)
    qk = np.isin(ql, known_ids)
    # what calling every query known (or every query novel) scores: read K-vs-N against it
    acc["known_vs_novel_trivial"] = float(max(qk.mean(), 1 - qk.mean())) if len(ql) else float("nan")
    return {**acc, "queries": int(len(ql)), "known_queries": int(qk.sum()),
            "novel_queries": int((~qk).sum()), "references": int(len(rl)), **split.info}


def evaluate(splits: Sequence[MatchingSplit], embed_query: Callable[[np.ndarray], np.ndarray],
             embed_ref: Callable[[np.ndarray], np.ndarray] | None = None) -> dict[str, dict[str, Any]]:
    """``{split.name: accuracies}``; ``embed_ref`` defaults to ``embed_query``."""
    embed_ref = embed_ref or embed_query
    return {s.name: evaluate_split(s, embed_query(s.queries.images), embed_ref(s.refs.images))
            for s in splits}


def format_table(results: dict[str, dict[str, Any]], title: str = "") -> str:
    """The Table IV-style rows: queries, references and the four accuracies in %."""
    head = (f"{'split':<12}{'queries':>8}{'refs':>6}{'known':>8}{'novel':>8}{'mixed':>8}{'K-vs-N':>8}"
            f"{'(trivial)':>10}")
    lines = ([title] if title else []) + [head, "-" * len(head)]
    pct = lambda v: "   n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:6.1f}"
    for name, r in results.items():
        lines.append(f"{name:<12}{r['queries']:>8}{r['references']:>6}  {pct(r['known'])}  {pct(r['novel'])}"
                     f"  {pct(r['mixed'])}  {pct(r['known_vs_novel'])}    {pct(r['known_vs_novel_trivial'])}")
    return "\n".join(lines)


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, (np.floating, np.integer)):
        return _json_safe(x.item())
    return x


def write_results(path: str | Path, results: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(_json_safe(results), indent=2))
