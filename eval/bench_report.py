"""The figures of an ``eval.bench_gsmr`` run as one plain-text table, and the comparisons
(ratio to the config's ``base``, loss-trace agreement, ratio to torchvision, fraction of
the bf16 peak) it shows. ``python -m eval.bench_gsmr --table RESULT.json [TORCH.json]``
prints it again from saved results.
"""
from __future__ import annotations

import sys
from typing import Any, Sequence

import numpy as np

from jaxtog.data.io import DatasetError, read_json


EARLY_STEPS = 5       # steps of the loss-trace equality check (see add_comparisons)


def add_comparisons(result: dict[str, Any]) -> None:
    """Per config: each variant's ratio to its ``base`` (else the first variant) in
    images/s, and the largest relative difference of their loss traces over the first
    :data:`EARLY_STEPS` steps and over all of them; each variant's ratio to every
    torchvision setting.

    Both traces start from the same state and batch, but a two-stage detector is chaotic
    when it overfits one batch: float rounding that differs between two equal functions
    flips a proposal or a sampled RoI, and the traces drift apart after ~6 steps (tiny
    config on a CPU: equal to 1e-3 for 6 steps, 0.5 apart by step 21). The early figure
    is the equality check; the full one shows the drift."""
    runs = [r for r in result.get("variants", []) if "images_per_s" in r]
    torch_ips = {s: t["images_per_s"] for s, t in result.get("torchvision", {}).items() if "images_per_s" in t}
    for r in runs:
        same = [x for x in runs if x["config"] == r["config"]]
        base = next((x for x in same if x["variant"] == "base"), same[0])
        r["vs_base"] = r["images_per_s"] / base["images_per_s"]
        n = min(len(r["loss_trace"]), len(base["loss_trace"]))
        a, b = np.asarray(r["loss_trace"][:n]), np.asarray(base["loss_trace"][:n])
        rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-6)
        r["loss_max_rel_diff_vs_base"] = float(rel[:EARLY_STEPS].max()) if n else None
        r["loss_max_rel_diff_vs_base_all_steps"] = float(rel.max()) if n else None
        r["vs_torchvision"] = {s: r["images_per_s"] / v for s, v in torch_ips.items()}
        c = result.get("ceilings", {})
        if c and r.get("flops_per_image"):
            tf = r["flops_per_image"] * r["images_per_s"] / 1e12
            r["tflops_per_s"] = tf
            r["fraction_of_measured_peak"] = tf / c["matmul_bf16_tflops"]
            if c.get("datasheet_bf16_tflops"):
                r["fraction_of_datasheet_peak"] = tf / c["datasheet_bf16_tflops"]



def merge_results(paths: Sequence[str]) -> dict[str, Any]:
    """Saved results merged into one (eval.bench_torch results go under ``torchvision``)."""
    result: dict[str, Any] = {}
    for p in paths:
        try:
            data = read_json(p, "benchmark result")
        except DatasetError as e:
            print(f"--table: {e}", file=sys.stderr)
            continue
        if "setting" in data:                  # an eval.bench_torch result
            result.setdefault("torchvision", {})[data["setting"]] = data
        else:
            torch_before = result.get("torchvision", {})
            result.update(data)
            result.setdefault("torchvision", {}).update(torch_before)
    add_comparisons(result)
    return result


# ============================================================================ table
def _f(v, fmt: str = "{:.1f}", none: str = "-") -> str:
    return none if v is None else fmt.format(v)


def format_table(result: dict[str, Any]) -> str:
    """The run's figures in one plain-text table (what ran; skips named)."""
    L = []
    c = result.get("ceilings", {})
    L.append(f"== GSMR-CNN speed: {result.get('device', '?')}, commit {result.get('commit', '?')}, "
             f"{result.get('date', '?')}, batch {result.get('batch_size')}, {result.get('image_size')}")
    if c:
        L.append(f"   ceilings measured here: bf16 matmul 8192^3 {c['matmul_bf16_tflops']:.0f} TFLOP/s "
                 f"(datasheet {_f(c.get('datasheet_bf16_tflops'), '{:.0f}')}), copy {c['copy_gb_s']:.0f} GB/s "
                 f"(datasheet {_f(c.get('datasheet_gb_s'), '{:.0f}')})")
    L.append(f"{'training':<22s}{'img/s':>8s} {'synced step ms med [p10-p90]':>29s} {'GFLOP/im':>9s} "
             f"{'%peak m/ds':>11s} {'init s':>7s} {'compile s':>10s} {'1st step s':>10s} {'loss@end':>9s} "
             f"{'dloss@5':>7s} {'x base':>7s}")
    for s, t in result.get("torchvision", {}).items():
        name = f"torchvision {s}"
        if "images_per_s" not in t:
            L.append(f"{name:<22s} {t.get('skipped', 'n/a')[:110]}")
            continue
        st = t["step"]
        L.append(f"{name:<22s}{t['images_per_s']:8.1f} {st['median_ms']:11.1f} [{st['p10_ms']:.1f}-{st['p90_ms']:.1f}]"
                 f"{'':>9s} {'':>9s} {'':>11s} {'':>7s} {'':>10s} {t['warmup_s'][0]:10.1f} {t['loss']:9.4f}")
    for r in result.get("variants", []):
        name = f"{r['config']}:{r['variant']}"
        if "images_per_s" not in r:
            L.append(f"{name:<22s} {r.get('skipped', r.get('error', 'n/a'))[:110]}")
            continue
        st = r["step"]
        pk = (f"{100 * r['fraction_of_measured_peak']:.0f}/{100 * r.get('fraction_of_datasheet_peak', 0):.0f}%"
              if "fraction_of_measured_peak" in r else "-")
        L.append(f"{name:<22s}{r['images_per_s']:8.1f} {st['median_ms']:11.1f} [{st['p10_ms']:.1f}-{st['p90_ms']:.1f}]"
                 f"{'':>3s}{r['flops_per_image'] / 1e9:9.0f} {pk:>11s} {_f(r.get('init_s')):>7s} "
                 f"{r['compile_s']:10.1f} {r['warmup_s'][0]:10.1f} {r['loss_trace'][-1]:9.4f} "
                 f"{_f(r.get('loss_max_rel_diff_vs_base'), '{:.1e}'):>7s} {r.get('vs_base', 0):7.2f}")
    for r in result.get("variants", []):
        if "images_per_s" in r:
            vs = ", ".join(f"{v:.1f}x {s}" for s, v in r.get("vs_torchvision", {}).items())
            cache = r.get("persistent_cache", "no persistent cache")
            L.append(f"   {r['config']}:{r['variant']}: {vs or 'no torchvision figure'}; cache {cache}; "
                     f"{r['params_m']:.1f} M params; overrides {' '.join(r['overrides']) or '-'}")
        if r.get("warm_cache"):
            w = r["warm_cache"]
            L.append(f"   warm persistent cache, {r['config']}:{r['variant']} again after jax.clear_caches(): init "
                     f"{w['init_s']:.1f} s + trace/compile {w['trace_and_compile_s']:.1f} s + first step "
                     f"{w['first_step_s']:.1f} s = {w['total_s']:.1f} s ({w['new_cache_entries']} new entries)")
    det = result.get("detect_b1", [])
    if det:
        L.append(f"{'detect, batch 1':<30s}{'ms med [p10-p90]':>24s} {'compile s':>10s}  max |diff| vs float32 params")
        for d in det:
            name = f"{d['config']}:{d['variant']} {d.get('params', '')}"
            if "latency" not in d:
                L.append(f"{name:<30s} {d.get('skipped', d.get('error', 'n/a'))[:100]}")
                continue
            lt = d["latency"]
            L.append(f"{name:<30s}{lt['median_ms']:10.2f} [{lt['p10_ms']:.2f}-{lt['p90_ms']:.2f}]{'':>4s}"
                     f"{d['compile_s']:10.1f}  {_f(d.get('max_abs_diff_vs_float32'), '{:.2e}')}")
            if "cached_target" in d:
                ct = d["cached_target"]
                lt = ct["latency"]
                L.append(f"{'  target embedded once':<30s}{lt['median_ms']:10.2f} [{lt['p10_ms']:.2f}-{lt['p90_ms']:.2f}]"
                         f"{'':>4s}{ct['compile_s']:10.1f}")
    comp = result.get("components", {})
    if comp:
        L.append("levers alone (paper shapes; ms, median of synced calls)")
        roi = comp.get("roi", {})
        if "gather" in roi:
            L.append("   roi_align fwd+bwd: " + " | ".join(f"{k} {roi[k]['fwd_bwd']['median_ms']:.2f}"
                                                       for k in ("gather", "gather_f32", "dense") if k in roi)
                     + "   fwd: " + " | ".join(f"{k} {roi[k]['fwd']['median_ms']:.2f}"
                                              for k in ("gather", "gather_f32", "dense") if k in roi)
                     + f"   (RoIs on P2..P5 {roi.get('rois_per_level_P2_P5')})")
        gn = comp.get("gn", {})
        if "flax" in gn:
            L.append(f"   group_norm x{gn['layers']} fwd+bwd: flax {gn['flax']['median_ms']:.2f} | fused "
                     f"{gn['fused']['median_ms']:.2f}   (one pass over x, g, y, dx each: {gn['flax']['floor_gb']:.1f} GB)")
        pr = comp.get("proposals", {})
        for tag in [k for k in pr if k.startswith("batch")]:
            p = pr[tag]
            L.append(f"   proposals {tag}: " + " | ".join(f"{k} {v['median_ms']:.2f}" for k, v in p.items()
                                                          if isinstance(v, dict))
                     + f"   (fixed-point rounds max {p.get('fixed_point_rounds_max')})")
        for k, v in comp.items():
            if isinstance(v, dict) and "error" in v:
                L.append(f"   {k}: {v['error'][:120]}")
    prof = [r for r in result.get("variants", []) if r.get("profile")]
    for r in prof:
        p = r["profile"]
        if "span_ms_per_step" in p:
            L.append(f"profile {r['config']}:{r['variant']} device timeline per step: ops {p['device_ms_per_step']:.1f} ms, "
                     f"busy {p['busy_ms_per_step']:.1f}, span {p['span_ms_per_step']:.1f}, idle {p['idle_ms_per_step']:.1f} "
                     f"(synced step {r['step']['median_ms']:.1f} ms)")
    if len(prof) >= 2:
        from eval.profile_summary import compare
        a, b = prof[0], prof[1]
        L.append(f"profile, device ms per step by lever: {a['config']}:{a['variant']} -> {b['config']}:{b['variant']}")
        for name, x, y in compare(a["profile"], b["profile"], top=14):
            L.append(f"   {name:<34s}{x:9.2f} -> {y:9.2f}")
    elif prof:
        r = prof[0]
        L.append(f"profile {r['config']}:{r['variant']}: {r['profile']['device_ms_per_step']:.1f} ms per step; "
                 + ", ".join(f"{k} {v:.1f}" for k, v in list(r["profile"]["by_scope_ms"].items())[:10]))
    for msg in result.get("skipped", []):
        L.append(f"   {msg}")
    if result.get("pipeline"):
        L.append(f"   host pipeline: {result['pipeline']}")
    L.append(f"   wall {result.get('wall_s', 0):.0f} s")
    return "\n".join(L)
