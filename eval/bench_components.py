"""Each speed lever of the detector alone, at the shapes of one ``paper`` training step,
every implementation side by side (issue 14). Compiles in seconds, so one GPU call can
afford it next to the whole-model variants of ``eval.bench_gsmr``.

    python -m eval.bench_components [--batch-size 32] [--iters 20] [--only roi,gn,proposals]

* ``roi``: RoIAlign forward + backward of one step's pools -- box 7x7 of 100 RoIs and
  mask 14x14 of the 33 positive slots per image on the fused P2..P5 maps (480x640:
  25,500 rows x 384 channels, bf16) -- per ``roi_align_impl``; and the forward alone.
* ``gn``: every GroupNorm of the ResNet-50 trunk at 480x640 (shapes recorded from the
  model itself), forward + backward with the ReLUs that follow, per ``norm_impl``.
* ``proposals``: top-k of 76,740 anchors + NMS at batch B (training: 2,000 -> 500) and
  batch 1 (detect: 1,000 -> 500) per ``nms_impl`` x ``proposal_topk``, on logits that
  cluster around a few objects (as a trained RPN's do), with the fixed-point rounds used.

Every timing is the median (p10, p90) of ``iters`` calls, each synchronised, after a
warm-up; XLA's FLOP count of the lowered function goes with it. Prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Callable, Sequence

import numpy as np

H, W, C = 480, 640, 384          # paper image, fused channels
STRIDES = (4, 8, 16, 32)


# ============================================================================ timing
def spread(times_s: Sequence[float]) -> dict[str, float]:
    """Median, p10, p90 (milliseconds) and count of step times given in seconds."""
    t = 1000.0 * np.asarray(times_s, np.float64)
    return {"median_ms": float(np.median(t)), "p10_ms": float(np.percentile(t, 10)),
            "p90_ms": float(np.percentile(t, 90)), "n": int(t.size)}


def _flops(cost: Any) -> float | None:
    """``flops`` of a cost analysis (a dict, or a list of one dict in older JAX)."""
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return float(cost["flops"]) if cost and "flops" in cost else None


def time_fn(fn: Callable, args: tuple, iters: int = 20, warmup: int = 2) -> dict[str, Any]:
    """Compile ``jax.jit(fn)`` for ``args`` (timed), then time ``iters`` synchronised calls."""
    import jax
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    compiled = lowered.compile()
    res: dict[str, Any] = {"compile_s": time.perf_counter() - t0, "flops": _flops(lowered.cost_analysis())}
    out = None
    for _ in range(warmup):
        out = compiled(*args)
    jax.block_until_ready(out)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    res.update(spread(times))
    return res


def _boxes(rng, bsz: int, r: int, lo: float = 24.0, hi: float = 320.0) -> np.ndarray:
    """``[B, R, 4]`` boxes inside a 480x640 image, sqrt-area log-uniform in [lo, hi]."""
    side = np.exp(rng.uniform(np.log(lo), np.log(hi), (bsz, r)))
    asp = np.exp(rng.uniform(-0.7, 0.7, (bsz, r)))
    bw, bh = np.minimum(side * np.sqrt(asp), W - 1), np.minimum(side / np.sqrt(asp), H - 1)
    x1, y1 = rng.uniform(0, W - bw), rng.uniform(0, H - bh)
    return np.stack([x1, y1, x1 + bw, y1 + bh], -1).astype(np.float32)


# ============================================================================ levers
def bench_roi(bsz: int, iters: int, box_rois: int = 100, mask_rois: int = 33) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp
    from jaxtog.models.roi_align import ROI_ALIGN_IMPLS, flatten_levels, fpn_levels, pyramid_roi_align

    rng = np.random.default_rng(0)
    key = jax.random.key(0)
    levels = [jax.random.normal(jax.random.fold_in(key, i), (bsz, H // s, W // s, C), jnp.bfloat16)
              for i, s in enumerate(STRIDES)]
    rb, rm = jnp.asarray(_boxes(rng, bsz, box_rois)), jnp.asarray(_boxes(rng, bsz, mask_rois))
    wb = jax.random.normal(key, (bsz, box_rois, 7, 7, C), jnp.bfloat16)
    wm = jax.random.normal(key, (bsz, mask_rois, 14, 14, C), jnp.bfloat16)
    hist = np.bincount(np.asarray(fpn_levels(jnp.concatenate([rb, rm], 1))).ravel(), minlength=4)
    out: dict[str, Any] = {"rois_per_level_P2_P5": hist.tolist(), "shape": [bsz, sum((H // s) * (W // s) for s in STRIDES), C]}
    for impl in ROI_ALIGN_IMPLS:    # boxes and weights are arguments: nothing to constant-fold
        def pooled(lv, rb, rm, impl=impl):
            pyr = flatten_levels(lv, STRIDES)
            return (pyramid_roi_align(pyr, rb, 7, 2, impl=impl), pyramid_roi_align(pyr, rm, 14, 2, impl=impl))

        def loss(lv, rb, rm, wb, wm, impl=impl):
            a, b = pooled(lv, rb, rm, impl)
            return jnp.sum(a.astype(jnp.float32) * wb) + jnp.sum(b.astype(jnp.float32) * wm)

        out[impl] = {"fwd_bwd": time_fn(jax.grad(loss), (levels, rb, rm, wb, wm), iters),
                     "fwd": time_fn(pooled, (levels, rb, rm), iters)}
        print(f"  roi_align {impl}: fwd+bwd {out[impl]['fwd_bwd']['median_ms']:.2f} ms, "
              f"fwd {out[impl]['fwd']['median_ms']:.2f} ms", file=sys.stderr)
    return out


def group_norm_shapes(backbone: str = "resnet50", bsz: int = 32) -> list[tuple[tuple[int, ...], bool]]:
    """``(input shape, relu follows)`` of every GroupNorm of the trunk on a 480x640 batch,
    recorded from the model (``flax.linen.intercept_methods`` under ``eval_shape``)."""
    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    from jaxtog.models.resnet import _GroupNorm, build_resnet

    seen = []

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, _GroupNorm) and context.method_name == "__call__":
            seen.append((tuple(args[0].shape), bool(context.module.relu)))
        return next_fun(*args, **kwargs)

    model = build_resnet(backbone, dtype=jnp.bfloat16, module_name=None)
    with nn.intercept_methods(record):
        jax.eval_shape(model.init, jax.random.key(0), jax.ShapeDtypeStruct((bsz, H, W, 3), jnp.bfloat16))
    return seen


def bench_gn(bsz: int, iters: int) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp
    from jaxtog.models.resnet import group_count
    from jaxtog.models.norm import group_norm

    shapes = group_norm_shapes(bsz=bsz)
    key = jax.random.key(1)
    xs = [jax.random.normal(jax.random.fold_in(key, i), s, jnp.bfloat16) for i, (s, _) in enumerate(shapes)]
    gs = [jax.random.normal(jax.random.fold_in(key, 1000 + i), s, jnp.bfloat16) for i, (s, _) in enumerate(shapes)]
    ps = [(jnp.ones(s[-1]), jnp.zeros(s[-1])) for s, _ in shapes]
    elems = sum(int(np.prod(s)) for s, _ in shapes)
    out: dict[str, Any] = {"layers": len(shapes), "elements": elems}

    def flax_gn(x, p, relu):
        import flax.linen as nn
        m = nn.GroupNorm(num_groups=group_count(x.shape[-1]), epsilon=1e-5, dtype=x.dtype)
        y = m.apply({"params": {"scale": p[0], "bias": p[1]}}, x)
        return jax.nn.relu(y) if relu else y

    def fused_gn(x, p, relu):
        return group_norm(x, p[0], p[1], group_count(x.shape[-1]), 1e-5, relu, x.dtype)

    for name, fn in (("flax", flax_gn), ("fused", fused_gn)):
        def fwd_bwd(xs, ps, gs, fn=fn):
            res = []
            for (x, p, g, (_, relu)) in zip(xs, ps, gs, shapes):
                y, vjp = jax.vjp(lambda x, p: fn(x, p, relu), x, p)
                res.append((y, vjp(g)))        # y kept, so the forward is not dropped
            return res

        out[name] = time_fn(fwd_bwd, (xs, ps, gs), iters)
        # One read of x, g and one write of y, dx per layer: the least traffic there can be.
        out[name]["floor_gb"] = 4 * 2 * elems / 1e9
        print(f"  group_norm x{len(shapes)} {name}: fwd+bwd {out[name]['median_ms']:.2f} ms", file=sys.stderr)
    return out


def _rpn_inputs(rng, bsz: int):
    """Anchors of a 480x640 pyramid and logits that peak around 5 objects per image."""
    from jaxtog.geometry import box_iou
    from jaxtog.models.anchors import pyramid_anchors
    shapes = [(-(-H // s), -(-W // s)) for s in (4, 8, 16, 32, 64)]
    anchors, _ = pyramid_anchors(shapes, (4, 8, 16, 32, 64), (32, 64, 128, 256, 512), (0.5, 1.0, 2.0))
    logits = np.empty((bsz, anchors.shape[0]), np.float32)
    for b in range(bsz):
        iou = np.asarray(box_iou(anchors, _boxes(rng, 1, 5, 40, 250)[0])).max(1)
        logits[b] = 6.0 * iou + rng.normal(0, 0.7, anchors.shape[0])
    deltas = rng.normal(0, 0.1, (bsz, anchors.shape[0], 4)).astype(np.float32)
    return anchors, logits, deltas


def bench_proposals(bsz: int, iters: int) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp
    from jaxtog.geometry import clip_boxes, decode_boxes
    from jaxtog.models.nms import NMS_IMPLS, greedy_keep
    from jaxtog.models.rpn import PROPOSAL_TOPK, level_sizes, propose, top_k_per_level

    rng = np.random.default_rng(2)
    anchors, logits, deltas = _rpn_inputs(rng, bsz)
    anchors = jnp.asarray(anchors)      # a constant of the model (as in the detector)
    out: dict[str, Any] = {"anchors": int(anchors.shape[0])}
    for tag, b, pre in ((f"batch{bsz}", bsz, 2000), ("batch1", 1, 1000)):
        lg, dl = jnp.asarray(logits[:b]), jnp.asarray(deltas[:b])

        def rounds(lg, dl, pre=pre):
            def one(l, d):
                s, i = jax.lax.top_k(l, pre)
                bx = clip_boxes(decode_boxes(d[i], anchors[i], (10.0, 10.0, 5.0, 5.0)), H, W)
                return greedy_keep(bx, jnp.ones(pre, bool), 0.7, return_rounds=True)[1]
            return jax.vmap(one)(lg, dl)

        r = np.asarray(jax.jit(rounds)(lg, dl))
        out[tag] = {"fixed_point_rounds_max": int(r.max()), "fixed_point_rounds_median": float(np.median(r))}
        for topk in PROPOSAL_TOPK:
            for impl in NMS_IMPLS:
                fn = lambda lg, dl, impl=impl, topk=topk, pre=pre: propose(lg, dl, anchors, (H, W), pre, 500, 0.7,
                                                                           nms_impl=impl, topk=topk)
                out[tag][f"{impl}/{topk}"] = time_fn(fn, (lg, dl), iters)
                print(f"  proposals {tag} {impl}/{topk}: {out[tag][f'{impl}/{topk}']['median_ms']:.2f} ms",
                      file=sys.stderr)
            sizes = level_sizes((H, W), int(anchors.shape[0]))
            one = ((lambda l, pre=pre: jax.lax.top_k(l, pre)) if topk == "global"
                   else (lambda l, pre=pre: top_k_per_level(l, pre, sizes)))
            out[tag][f"topk_only/{topk}"] = time_fn(jax.vmap(one), (lg,), iters)
    return out


LEVERS = {"roi": bench_roi, "gn": bench_gn, "proposals": bench_proposals}


LEVER_PRIOR_S = {"roi": 25.0, "gn": 30.0, "proposals": 30.0}   # an H100's wall time, with compilation


def run(only: Sequence[str] = tuple(LEVERS), batch_size: int = 32, iters: int = 20,
        deadline: float | None = None) -> dict[str, Any]:
    """The named lever benchmarks; a failing one is reported, the others still run; one
    that would not end by ``deadline`` (a Unix time) is skipped with a message."""
    res: dict[str, Any] = {}
    for name in only:
        if deadline is not None and time.time() + LEVER_PRIOR_S[name] > deadline:
            res[name] = {"error": f"skipped: ~{LEVER_PRIOR_S[name]:.0f} s needed, "
                                  f"{max(deadline - time.time(), 0):.0f} s left"}
            continue
        t0 = time.perf_counter()
        try:
            res[name] = LEVERS[name](batch_size, iters)
        except Exception as e:  # noqa: BLE001 -- one lever's failure must not hide the others
            res[name] = {"error": f"{type(e).__name__}: {str(e)[:400]}"}
        res[name]["wall_s"] = time.perf_counter() - t0
    return res


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.bench_components", description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--only", default=",".join(LEVERS), help=f"comma list of {sorted(LEVERS)}")
    args = ap.parse_args(list(argv) if argv is not None else None)
    only = [s for s in args.only.split(",") if s]
    bad = sorted(set(only) - set(LEVERS))
    if bad:
        print(f"error: --only {bad}: known levers {sorted(LEVERS)}", file=sys.stderr)
        return 2
    print(json.dumps(run(only, args.batch_size, args.iters)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
