"""Running AffCorrs over a set of annotated crops: the protocol pieces of a one-shot
affordance-transfer benchmark (shared by :mod:`eval.umd_i` and :mod:`eval.tune_affcorrs`).

* pairs: :func:`benchmark_pairs` (UMD_i's intra/inter-class pairs), the empty-part rule
  (:func:`part_presence`, :func:`apply_empty_part_rule`), :func:`subsample`;
* the target's foreground under each mask protocol (:data:`MASK_PROTOCOLS`,
  :func:`target_foregrounds`; the segmenter hook :data:`SegmentFn`,
  :func:`segmenter_masks`) and the floor under the same protocol (:func:`floor_scores`);
* the transfers (:func:`encode_references_all`, :func:`run_transfers`, :func:`run_rows`)
  and their summaries (:func:`summarise` per seed, :func:`over_seeds` across seeds).

Crops are :class:`~jaxtog.data.schema.Sample` objects with one instance (``masks[0]``,
the object) and ``affordance_masks`` over the UMD affordances (channels 0-6). The
protocols are stated in :mod:`eval.umd_i`'s docstring.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import numpy as np

from jaxtog.affordances import UMD_AFFORDANCES
from jaxtog.metrics.affordance import mask_iou, weighted_f_measure
from jaxtog.models import affcorrs as ac

CHUNK = 32          # references per jitted call (padded) ...
SMALL_CHUNK = 8     # ... or this many for a target's last few: two compiled shapes
PART_CHUNK = 64     # reference parts per k-means call (padded)

MASK_PROTOCOLS = {
    "gt": "GT object mask given: seeds the fg/bg split only (AffCorrs), not clipped",
    "none": "no mask: saliency foreground (classical: border contrast + Otsu), not clipped",
    "segmenter": "the class-agnostic segmenter's mask seeds the fg/bg split, not clipped",
    "gt-clip": "variant: GT mask decides fg/bg cells and clips the prediction (old protocol)",
}


# ----------------------------------------------------------------------------- pairs

def benchmark_pairs(categories: list[str], aff_classes: dict[str, tuple[str, ...]]) -> dict:
    """``{"intra"|"inter": {affordance: [(ref, tgt), ...]}}`` over object indices."""
    out = {"intra": {}, "inter": {}}
    for aff, classes in aff_classes.items():
        members = {c: [i for i, cat in enumerate(categories) if cat == c] for c in classes}
        intra, inter = [], []
        for a in classes:
            for i in members[a]:
                intra += [(i, j) for j in members[a] if j != i]
                for b in classes:
                    if b != a:
                        inter += [(i, j) for j in members[b]]
        out["intra"][aff], out["inter"][aff] = intra, inter
    return out


def part_presence(samples) -> tuple[np.ndarray, np.ndarray]:
    """Which objects have which UMD affordance, as the empty-part rule reads it:
    ``ref [N, 7]`` (part AND object mask has a pixel: what a reference can show) and
    ``tgt [N, 7]`` (the part mask has a pixel: what a target is scored against)."""
    k = len(UMD_AFFORDANCES)
    tgt = np.array([s.affordance_masks[:k].reshape(k, -1).any(1) for s in samples])
    ref = np.array([(s.affordance_masks[:k] & s.masks[:1]).reshape(k, -1).any(1) for s in samples])
    return ref, tgt


def apply_empty_part_rule(pairs: dict, ref_has: np.ndarray, tgt_has: np.ndarray,
                          rule: str = "skip") -> tuple[dict, dict]:
    """The empty-part rule (module doc), applied once for every row.

    Args:
      pairs: :func:`benchmark_pairs`' dict; ref_has, tgt_has: ``[N, 7] bool`` from
        :func:`part_presence`.
      rule: "skip" (pairs with an empty reference or target part are dropped) or "score"
        (kept and scored as they come).

    Returns:
      the kept pairs and counts ``{proto: {aff: {"pairs", "reference_empty",
      "target_empty", "kept"}}}``; ``target_empty`` counts pairs whose reference part is
      present and target part empty, so the three parts add up to ``pairs``.
    """
    if rule not in ("skip", "score"):
        raise ValueError(f"empty-part rule must be 'skip' or 'score', got {rule!r}")
    kept, counts = {}, {}
    for proto, per_aff in pairs.items():
        kept[proto], counts[proto] = {}, {}
        for aff, lst in per_aff.items():
            k = UMD_AFFORDANCES.index(aff)
            ref_empty = [(i, j) for i, j in lst if not ref_has[i, k]]
            tgt_empty = [(i, j) for i, j in lst if ref_has[i, k] and not tgt_has[j, k]]
            keep = lst if rule == "score" else [(i, j) for i, j in lst if ref_has[i, k] and tgt_has[j, k]]
            kept[proto][aff] = keep
            counts[proto][aff] = {"pairs": len(lst), "reference_empty": len(ref_empty),
                                  "target_empty": len(tgt_empty), "kept": len(keep)}
    return kept, counts


def subsample(pairs: dict, max_pairs: int | None, seed: int) -> dict:
    """At most ``max_pairs`` pairs per (protocol, affordance), drawn with ``seed``."""
    if not max_pairs:
        return pairs
    rng = np.random.default_rng(seed)
    out = {}
    for proto, per_aff in pairs.items():
        out[proto] = {}
        for aff, lst in per_aff.items():
            if len(lst) > max_pairs:
                idx = np.sort(rng.choice(len(lst), max_pairs, replace=False))
                lst = [lst[k] for k in idx]
            out[proto][aff] = lst
    return out


def summarise(scores: dict, pairs: dict) -> dict:
    """Per-pair ``scores[(i, j, aff)] = (iou, fw)`` -> per-affordance and mean IoU/F^w
    (an affordance with no pairs left is not in the mean; with none left at all the means
    are None, never NaN, so a JSON reader and a table both see "no score")."""
    out = {}
    for proto, per_aff in pairs.items():
        rows = {}
        for aff, lst in per_aff.items():
            if not lst:
                continue
            v = np.array([scores[(i, j, aff)] for i, j in lst])
            rows[aff] = {"iou": float(v[:, 0].mean()), "fw": float(v[:, 1].mean()), "pairs": len(lst)}
        out[proto] = {"per_affordance": rows,
                      "mean_iou": float(np.mean([r["iou"] for r in rows.values()])) if rows else None,
                      "mean_fw": float(np.mean([r["fw"] for r in rows.values()])) if rows else None}
    return out


def over_seeds(per_seed: list[dict]) -> dict:
    """Seed-wise :func:`summarise` results -> their mean, with ``*_std`` (standard
    deviation over seeds, 0 for one seed) and ``seeds`` = the per-seed means."""
    out = {}
    for proto in per_seed[0]:
        rows = {}
        for aff, r in per_seed[0][proto]["per_affordance"].items():
            rs = [s[proto]["per_affordance"][aff] for s in per_seed]
            rows[aff] = {m: float(np.mean([x[m] for x in rs])) for m in ("iou", "fw")} | {"pairs": r["pairs"]}
        mi = [s[proto]["mean_iou"] for s in per_seed]
        mf = [s[proto]["mean_fw"] for s in per_seed]
        # the pair set is the same for every seed, so a None mean is None in all of them
        scored = None not in mi and None not in mf
        out[proto] = {"per_affordance": rows,
                      "mean_iou": float(np.mean(mi)) if scored else None,
                      "mean_fw": float(np.mean(mf)) if scored else None,
                      "mean_iou_std": float(np.std(mi)) if scored else None,
                      "mean_fw_std": float(np.std(mf)) if scored else None,
                      "seeds": {"mean_iou": mi, "mean_fw": mf}}
    return out


# ----------------------------------------------------------------------------- target foreground

SegmentFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""A class-agnostic segmenter: crop ``[H, W, 3] uint8`` -> (instance masks ``[N, H, W]
bool``, scores ``[N] float``) in the crop's own pixels; N may be 0."""


def segmenter_masks(segment: SegmentFn, images: list[np.ndarray]) -> tuple[list[np.ndarray], int]:
    """Each crop's foreground from the segmenter: its highest-scoring instance (ties: the
    larger). Returns masks ``[H, W] bool`` at each crop's size and how many crops had no
    instance (their foreground is empty, so their transfers predict nothing)."""
    out, none = [], 0
    for img in images:
        masks, scores = segment(img)
        masks, scores = np.asarray(masks, bool), np.asarray(scores, np.float64)
        if masks.ndim != 3 or masks.shape[1:] != img.shape[:2] or len(scores) != len(masks):
            raise ValueError(f"segmenter returned masks {masks.shape} / scores {scores.shape} "
                             f"for a crop of {img.shape[:2]}; expected [N, H, W] and [N]")
        if len(masks) == 0:
            out.append(np.zeros(img.shape[:2], bool))
            none += 1
            continue
        area = masks.reshape(len(masks), -1).sum(1)
        out.append(masks[np.lexsort((-area, -scores))[0]])
    return out, none


def target_foregrounds(protocol: str, samples, ws: dict, extractor, config: ac.AffCorrsConfig,
                       segment: SegmentFn | None = None) -> dict:
    """The foreground each target gets under ``protocol`` (module doc).

    Returns ``{"ws": [N, S, S] bool`` (working size: seeds the split, feeds descriptors),
    ``"full": [masks at each crop's size]`` (the floor's prediction), ``"clip"``: bool,
    ``"empty"``: targets with no foreground pixel}.
    """
    if protocol in ("gt", "gt-clip"):
        fg_ws, full = ws["obj"], [s.masks[0] for s in samples]
    elif protocol == "none":
        fg_ws = ac.saliency_foreground(extractor, ws["image"], config.saliency_threshold,
                                       config.saliency_min_component)
        full = [ac.paste_back(m.astype(np.float32), s.image.shape[:2]) >= 0.5 for m, s in zip(fg_ws, samples)]
    elif protocol == "segmenter":
        if segment is None:
            raise ValueError("protocol 'segmenter' needs a segmenter (--segmenter-workdir)")
        full, _ = segmenter_masks(segment, [s.image for s in samples])
        fg_ws = np.stack([ac.resize_crop(s.image, m[None], extractor.size)[1][0] for m, s in zip(full, samples)])
    else:
        raise ValueError(f"unknown target-mask protocol {protocol!r}; known: {', '.join(MASK_PROTOCOLS)}")
    empty = int(sum(not m.any() for m in fg_ws))
    return {"ws": np.asarray(fg_ws, bool), "full": full, "clip": protocol == "gt-clip", "empty": empty}


def floor_scores(samples, pairs: dict, fg_full: list[np.ndarray]) -> dict:
    """The floor: predict the protocol's whole foreground ``fg_full[j]`` for target j.
    ``{(i, j, aff): (iou, fw)}``."""
    out = {}
    for proto in pairs.values():
        for aff, lst in proto.items():
            k = UMD_AFFORDANCES.index(aff)
            for i, j in lst:
                if (i, j, aff) not in out:
                    gt = samples[j].affordance_masks[k]
                    out[(i, j, aff)] = (mask_iou(fg_full[j], gt), weighted_f_measure(fg_full[j], gt))
    return out


# ----------------------------------------------------------------------------- data

def working_set(samples, size: int) -> dict:
    """Every object at the working size: images, object and affordance masks."""
    imgs, objs, affs = [], [], []
    for s in samples:
        masks = np.concatenate([s.masks[:1], s.affordance_masks[:len(UMD_AFFORDANCES)]])
        img, ms = ac.resize_crop(s.image, masks, size)
        imgs.append(img); objs.append(ms[0]); affs.append(ms[1:] & ms[:1])
    return {"image": np.stack(imgs), "obj": np.stack(objs), "aff": np.stack(affs)}


def score_pair(prob: np.ndarray, sample, aff_index: int, clip: bool = False) -> tuple[float, float]:
    """Working-size P(part) -> binary mask at the sample's size (``clip``: AND its GT
    object mask) -> (IoU, F^w) against the part."""
    pred = ac.part_mask(prob, sample.image.shape[:2])
    if clip:
        pred &= sample.masks[0]
    gt = sample.affordance_masks[aff_index]
    return mask_iou(pred, gt), weighted_f_measure(pred, gt)


def encode_references_all(extractor, ws: dict, config: ac.AffCorrsConfig, poses: list[tuple[int, bool]],
                          key) -> dict:
    """Descriptors and part clusters of every (object, pose, affordance) reference:
    arrays ``[N, H, ...]`` (parts ``[N, H, 7, ...]``). The reference side always has its
    annotation (object and part masks), as in the one-shot setting."""
    n = len(ws["image"])
    refs = []
    for a, flip in poses:
        imgs, objs, parts = [], [], []
        for i in range(n):
            ri, rm = ac.rotate(ws["image"][i], np.concatenate([ws["obj"][i][None], ws["aff"][i]]), a)
            imgs.append(ri); objs.append(rm[0]); parts.append(rm[1:] & rm[:1])
        imgs, objs, parts = np.stack(imgs), np.stack(objs), np.stack(parts)
        desc, embed = extractor.describe(imgs, objs, flip=flip)
        b, g, _, d = desc.shape
        objc = ac.cell_masks(objs, g).reshape(b, -1)
        flat = ac.prepare(desc, config)                              # what the clusters see
        d = flat.shape[-1]
        k = len(UMD_AFFORDANCES)
        partc = np.array(ac.cell_masks(parts.reshape(b * k, *parts.shape[2:]), g)).reshape(b, k, -1)
        partc &= np.asarray(objc)[:, None]
        kp, kr = jax.random.split(jax.random.fold_in(key, a + 360 * flip))
        # Cluster only the parts an object has (the others stay invalid, scoring 0).
        present = np.argwhere(partc.any(-1))                        # [M, 2] (object, affordance)
        entry = {"desc": np.asarray(desc).reshape(b, g * g, -1), "part": partc, "embed": np.asarray(embed)}
        sets = [("part", partc, config.k_part, kp)]
        if config.contrast:
            rest = np.asarray(objc)[:, None] & ~partc
            entry["rest"] = rest
            sets.append(("rest", rest, config.k_rest, kr))
        for name, cells, kk, kkey in sets:
            cents = np.zeros((b, k, kk, d), np.float32)
            cvalid = np.zeros((b, k, kk), bool)
            for c0 in range(0, len(present), PART_CHUNK):
                sel = present[c0:c0 + PART_CHUNK]
                m = len(sel)
                sel = np.concatenate([sel, np.repeat(sel[:1], PART_CHUNK - m, 0)])   # one shape
                pc, pv = ac.part_clusters(jax.random.fold_in(kkey, c0), flat[sel[:, 0]],
                                          cells[sel[:, 0], sel[:, 1]], kk, config.kmeans_iters, config.kmeans_tol,
                                          config.kmeans_init)
                cents[sel[:m, 0], sel[:m, 1]] = np.asarray(pc)[:m]
                cvalid[sel[:m, 0], sel[:m, 1]] = np.asarray(pv)[:m]
            entry[name + "_cents"], entry[name + "_cvalid"] = cents, cvalid
        refs.append(entry)
    return {k: np.stack([r[k] for r in refs], axis=1) for k in refs[0]}   # [N, A, ...]


def run_transfers(refs: dict, tgt: dict, jobs: list[tuple[int, int, int, int]], config: ac.AffCorrsConfig,
                  samples, clip: bool = False, on_prob=None, progress: bool = True) -> dict:
    """``jobs`` = (ref i, target j, affordance index, pose index) -> {job: (iou, fw)}."""
    by_target: dict[int, list] = {}
    for job in jobs:
        by_target.setdefault(job[1], []).append(job)
    out = {}
    t0 = time.time()
    done = 0
    for j, lst in sorted(by_target.items()):
        t = {k: v[j] for k, v in tgt.items() if k in ("cents", "cvalid", "labels", "image")}
        c = 0
        while c < len(lst):
            size = CHUNK if len(lst) - c > CHUNK - SMALL_CHUNK else SMALL_CHUNK
            chunk = lst[c:c + size]
            c += size
            idx = np.array([(i, r, k) for i, _, k, r in chunk])
            pad = size - len(chunk)
            idx = np.concatenate([idx, np.repeat(idx[:1], pad, 0)]) if pad else idx
            i_, r_, k_ = idx.T
            ref = {"desc": refs["desc"][i_, r_], "valid": np.ones((size, refs["desc"].shape[2]), bool),
                   "part": refs["part"][i_, r_, k_],
                   "part_cents": refs["part_cents"][i_, r_, k_], "part_cvalid": refs["part_cvalid"][i_, r_, k_]}
            if config.contrast:
                ref.update(rest=refs["rest"][i_, r_, k_], rest_cents=refs["rest_cents"][i_, r_, k_],
                           rest_cvalid=refs["rest_cvalid"][i_, r_, k_])
            prob = np.asarray(ac.transfer_onto_target(ref, t, config))
            for b, job in enumerate(chunk):
                out[job] = score_pair(prob[b], samples[j], job[2], clip)
                if on_prob is not None:
                    on_prob(job, prob[b])
        done += len(lst)
        if progress:
            print(f"\r  {done}/{len(jobs)} transfers, {time.time() - t0:.0f}s", end="", flush=True)
    if progress:
        print(flush=True)
    return out


def run_rows(samples, pairs: dict, extractor, config: ac.AffCorrsConfig, protocols: list[str],
             modes: list[tuple[bool, bool]], seeds: list[int], segment: SegmentFn | None = None,
             on_prob=None, progress: bool = True) -> dict:
    """Every (protocol, search mode) row over every seed, plus each protocol's floor.

    Returns ``{"rows": {name: over_seeds(...)}, "floors": {protocol: summarise(...)},
    "foreground": {protocol: {"empty": n}}, "scores": {(name, seed): {(i, j, aff): (iou, fw)}},
    "seconds": {...}}``; row names are ``"<protocol> | <extractor>[ +rot][ +flip]"``.
    """
    ws = working_set(samples, extractor.size)
    poses = ac.pose_hypotheses(any(r for r, _ in modes), any(f for _, f in modes), config.angles)
    all_pairs = sorted({(i, j, aff) for proto in pairs.values() for aff, lst in proto.items() for i, j in lst})
    fgs = {p: target_foregrounds(p, samples, ws, extractor, config, segment) for p in protocols}
    out = {"rows": {}, "floors": {}, "foreground": {}, "scores": {}, "seconds": {}}
    for p in protocols:
        out["floors"][p] = summarise(floor_scores(samples, pairs, fgs[p]["full"]), pairs)
        out["foreground"][p] = {"empty": fgs[p]["empty"]}
    per_seed: dict[str, list] = {}
    for seed in seeds:
        key = jax.random.PRNGKey(seed)
        t0 = time.time()
        refs = encode_references_all(extractor, ws, config, poses, key)
        out["seconds"][f"encode_references_seed{seed}"] = time.time() - t0
        for p in protocols:
            cfg = dataclasses.replace(config, strict_mask=fgs[p]["clip"])
            t0 = time.time()
            tgt = jax.tree.map(np.asarray, ac.encode_targets(extractor, ws["image"], fgs[p]["ws"], cfg,
                                                             jax.random.fold_in(key, 7)))
            sims = np.einsum("ihe,je->ijh", refs["embed"], tgt["embed"])        # [N ref, N tgt, H]
            for rot, flip in modes:
                name = f"{p} | {extractor.name}" + (" +rot" if rot else "") + (" +flip" if flip else "")
                # The pose per pair: nearest pooled embedding among the allowed poses.
                allowed = np.array([(a == 0 or rot) and (not f or flip) for a, f in poses])
                pose = np.argmax(np.where(allowed, sims, -np.inf), axis=-1)
                jobs = [(i, j, UMD_AFFORDANCES.index(aff), int(pose[i, j])) for i, j, aff in all_pairs]
                if progress:
                    print(f"seed {seed}, {name}: {len(jobs)} transfers", flush=True)
                keep = None if on_prob is None else (lambda job, prob, n=name, s=seed: on_prob(n, s, job, prob))
                res = run_transfers(refs, tgt, jobs, cfg, samples, fgs[p]["clip"], keep, progress)
                scores = {(i, j, UMD_AFFORDANCES[k]): v for (i, j, k, _), v in res.items()}
                per_seed.setdefault(name, []).append(summarise(scores, pairs))
                out["scores"][(name, seed)] = scores
            out["seconds"][f"{p}_seed{seed}"] = time.time() - t0
    out["rows"] = {name: over_seeds(v) for name, v in per_seed.items()}
    return out
