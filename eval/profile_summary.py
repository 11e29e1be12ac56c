"""Where the device time goes: a JAX profiler trace, attributed through the compiled HLO.

    python -m eval.profile_summary TRACE_DIR --hlo step.hlo.txt[.gz] [--steps N] [--top 30]

``TRACE_DIR`` is what ``jax.profiler.trace(dir, create_perfetto_trace=True)`` wrote (the
newest ``perfetto_trace.json.gz`` below it is read); ``--hlo`` is the compiled module's
text (``jitted.lower(...).compile().as_text()``). Every timed op event whose name is an
instruction of that module (XLA names its op events after the HLO instructions, on the
GPU in the "XLA Ops" line or the stream's line and on the CPU in the client thread; a kernel
inside a CUDA graph by its kernel name, see :func:`instruction_of`) is given

* a *kind*, from the instructions it runs (a fusion is "scatter" if it holds a scatter,
  else "conv", "matmul", "gather", "sort", "reduce" or "elementwise"; cuDNN / cuBLAS custom
  calls are "conv" / "matmul"; copies and transposes are "copy");
* a *component*: the first Flax module (or ``jax.named_scope``) of its ``op_name`` below
  the method wrappers (``GSMRCNN.pyramid/backbone/layer1_0/...`` -> ``backbone``), else its
  primitive (``gather``, ``scatter-add`` ...: code with no module or scope);
* a *pass*: "backward" when its ``op_name`` is under a ``transpose(...)`` (JAX's VJP).

* a *scope*: the innermost of :data:`SCOPES` (the ``jax.named_scope`` names of the speed
  levers: ``group_norm``, ``roi_align``, ``nms`` ...) on its ``op_name``, else its
  component; with the pass, so a lever's forward and backward time read directly.

and the time is summed per kind, per component, per pass, per scope and per op, divided
by ``--steps`` (the number of steps the trace covers). :func:`compare` sets two summaries
side by side (a baseline and a variant). :func:`matmul_costs` counts, from a module's
HLO alone (no device), the FLOPs and operand bytes of every convolution and dot by
component and pass. Used by ``eval.bench_gsmr --profile`` and the MJX profile in
``eval/gpu/``; also a command of its own.
"""
from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.+?)\s+([a-z][\w\-]*)\((.*)$")
_COMP = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s*(?:\(.*\))?\s*(?:->\s*.*)?\{\s*$")
_CALLS = re.compile(r"(?:calls|to_apply|body|condition|branch_computations)=\{?%?([\w.\-, %]+)\}?")
_META_OP = re.compile(r'op_name="([^"]*)"')
_META_FILE = re.compile(r'source_file="([^"]*)"')
_META_LINE = re.compile(r"source_line=(\d+)")
_TARGET = re.compile(r'custom_call_target="([^"]*)"')

CONTROL_OPS = ("while", "conditional", "call", "async-start", "async-done")
SCOPES = ("group_norm", "roi_align", "nms", "proposals", "select_detections", "rpn_loss", "label_anchors",
          "sample_rois", "mask_targets", "grasp_targets")
_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4,
                "f32": 4, "s64": 8, "u64": 8, "f64": 8}
_ARRAY = re.compile(r"([a-z]+\d*)\[([\d,]*)\]")
KIND_ORDER = ("scatter", "conv", "matmul", "gather", "sort", "reduce", "while", "copy", "elementwise", "other")


def _open_text(path: Path) -> str:
    data = Path(path).read_bytes()
    return gzip.decompress(data).decode() if data[:2] == b"\x1f\x8b" else data.decode()


def parse_hlo(text: str) -> dict[str, dict[str, Any]]:
    """Instruction name -> ``{opcode, computation, calls, op_name, file, line, target}``."""
    instrs: dict[str, dict[str, Any]] = {}
    comp = None
    for line in text.splitlines():
        m = _INSTR.match(line)
        if m is None:
            c = _COMP.match(line)
            if c is not None and "=" not in line.split("{")[0]:
                comp = c.group(1)
            continue
        name, shape, opcode, rest = m.groups()
        calls = []
        for cm in _CALLS.finditer(rest):
            calls += [s.strip().lstrip("%") for s in cm.group(1).split(",") if s.strip()]
        op = _META_OP.search(rest)
        f = _META_FILE.search(rest)
        ln = _META_LINE.search(rest)
        tg = _TARGET.search(rest)
        instrs[name] = {"opcode": opcode, "computation": comp, "calls": calls,
                        "op_name": op.group(1) if op else "", "file": f.group(1) if f else "",
                        "line": int(ln.group(1)) if ln else 0, "target": tg.group(1) if tg else "",
                        "shape": shape, "operands": [o.strip().split(" ")[-1].lstrip("%")
                                                     for o in rest.split(")")[0].split(",") if o.strip()],
                        "attrs": rest}
    return instrs


def _by_computation(instrs: dict[str, dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    comps: dict[str, list[dict[str, Any]]] = collections.defaultdict(list)
    for ins in instrs.values():
        comps[ins["computation"]].append(ins)
    return comps


def _inner(ins: dict[str, Any], comps, depth: int = 0) -> list[dict[str, Any]]:
    """The instruction and everything its called computations run (fusions nest)."""
    out = [ins]
    if depth > 6:
        return out
    for c in ins["calls"]:
        for sub in comps.get(c, ()):
            out += _inner(sub, comps, depth + 1)
    return out


def classify(ins: dict[str, Any], comps) -> str:
    """One kind per top-level op (see the module docstring)."""
    op = ins["opcode"]
    if op == "custom-call":
        t = ins["target"].lower()
        if "conv" in t:
            return "conv"
        if "gemm" in t or "matmul" in t or "cublas" in t:
            return "matmul"
        if "sort" in t:
            return "sort"
        return "other"
    if op == "while":
        return "while"
    if op in ("copy", "transpose", "copy-start", "copy-done", "bitcast", "reshape"):
        return "copy"
    ops = {i["opcode"] for i in _inner(ins, comps)}
    targets = " ".join(i["target"].lower() for i in _inner(ins, comps))
    for kind, names in (("scatter", ("scatter",)), ("conv", ("convolution",)), ("matmul", ("dot",)),
                        ("gather", ("gather", "dynamic-slice")), ("sort", ("sort",)),
                        ("reduce", ("reduce", "reduce-window", "select-and-scatter"))):
        if ops & set(names):
            return kind
    if "conv" in targets:
        return "conv"
    if "gemm" in targets:
        return "matmul"
    return "elementwise" if op in ("fusion",) or ops else "other"


def _source(ins: dict[str, Any], comps) -> str:
    files = collections.Counter()
    for i in _inner(ins, comps):
        if i["file"]:
            files[(_short(i["file"]), i["line"])] += 1
    if not files:
        return "?"
    (f, ln), _ = files.most_common(1)[0]
    return f"{f}:{ln}"


def _short(path: str) -> str:
    parts = path.replace("\\", "/").split("/")
    for root in ("jaxtog", "train", "eval", "sim"):
        if root in parts:
            return "/".join(parts[parts.index(root):])
    return "/".join(parts[-2:])


def scope(op_name: str) -> str:
    """The innermost :data:`SCOPES` name on ``op_name``, else :func:`component`."""
    for seg in reversed(op_name.split("/")):
        name = seg.split("(")[-1].rstrip(")")     # "transpose(jvp(roi_align))" -> "roi_align"
        if name in SCOPES:
            return name
    return component(op_name)


def component(op_name: str) -> str:
    """See the module docstring."""
    segs = [s for s in op_name.split("/") if s and "(" not in s and not s.startswith("jit")]
    mods = [s for s in segs[:-1] if "." not in s]
    if mods:
        return mods[0]
    return segs[-1] if segs else "?"


def _module_path(op_name: str) -> str:
    """Flax module path of an op (``jit(step)/.../transpose(jvp(GSMRCNN))/fpn/p2/...`` ->
    ``fpn/p2``), the wrappers and the primitive removed."""
    segs = [s for s in op_name.split("/") if s and "(" not in s and not s.startswith("jit")]
    return "/".join(segs[:-1][:3]) if len(segs) > 1 else (segs[0] if segs else "?")


def read_trace(trace_dir: Path) -> list[dict[str, Any]]:
    """The complete ('X') events of the newest perfetto trace below ``trace_dir``, each with
    its process and thread names."""
    files = sorted(Path(trace_dir).rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not files:
        raise FileNotFoundError(f"{trace_dir}: no perfetto_trace.json.gz below it "
                                "(jax.profiler.trace(..., create_perfetto_trace=True) writes one)")
    data = json.loads(gzip.decompress(files[-1].read_bytes()))
    events = data["traceEvents"] if isinstance(data, dict) else data
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            procs[e["pid"]] = e["args"].get("name", "")
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            threads[(e["pid"], e["tid"])] = e["args"].get("name", "")
    out = []
    for e in events:
        if e.get("ph") == "X" and e.get("dur") is not None:
            out.append({"name": e["name"], "dur_us": float(e["dur"]), "ts": float(e.get("ts", 0.0)),
                        "process": procs.get(e["pid"], ""), "thread": threads.get((e["pid"], e["tid"]), ""),
                        "args": e.get("args", {})})
    return out


_KERNEL_SUFFIX = re.compile(r"_(\d+)$")


def instruction_of(event: dict[str, Any], instrs: dict[str, dict[str, Any]]) -> str | None:
    """The module instruction an event ran, else None. Inside a command buffer (a CUDA
    graph) the GPU trace names the *buffer* in ``hlo_op`` (``command_buffer_1143``) and the
    kernel in the event name, with ``_`` for the instruction's ``.`` (``input_scatter_fusion_7``
    for ``input_scatter_fusion.7``): 11 ms of a 111 ms ``paper`` step ran there on an H100
    (2026-12-24) and were missed, so the summary called them idle. Kernel names are read on
    device lines only: on a host line such names mark launches nested in other events (the
    batch-1 ``detect`` trace's host line summed 30 % over its wall with them)."""
    args = event["args"] if isinstance(event["args"], dict) else {}
    keys = [args.get("hlo_op"), event["name"]]
    if event.get("process", "").startswith("/device:"):
        keys.append(_KERNEL_SUFFIX.sub(r".\1", event["name"]))
    for key in keys:
        if key in instrs:
            return key
    return None


def _op_lines(events: Sequence[dict[str, Any]], instrs: dict[str, dict[str, Any]]) -> set[tuple[str, str]]:
    """The trace lines whose events are the module's ops, one view of each op only (its
    kernels or its op event, never both): the GPU's "XLA Ops" lines where the trace has
    them, else the line whose events match the most time."""
    matched: collections.Counter = collections.Counter()
    for e in events:
        if instruction_of(e, instrs) is not None:
            matched[(e["process"], e["thread"])] += e["dur_us"]
    xla_ops = {k for k in matched if "XLA Ops" in k[1]}
    if xla_ops or not matched:
        return xla_ops
    return {max(matched, key=matched.get)}


def op_events(events: Sequence[dict[str, Any]], instrs: dict[str, dict[str, Any]],
              lines: set[tuple[str, str]] | None = None) -> list[tuple[str, float, float]]:
    """``(instruction, microseconds, start microseconds)`` of the op events of the module,
    from :func:`_op_lines` only (or ``lines``, already found), so an op is never counted twice."""
    lines = _op_lines(events, instrs) if lines is None else lines
    out = []
    for e in events:
        if (e["process"], e["thread"]) in lines:
            name = instruction_of(e, instrs)
            if name is not None:
                out.append((name, e["dur_us"], e["ts"]))
    return out


def unmatched_events(events: Sequence[dict[str, Any]], instrs: dict[str, dict[str, Any]],
                     lines: set[tuple[str, str]] | None = None) -> list[tuple[str, float, float]]:
    """``(label, microseconds, start)`` of the events on the op lines that name no
    instruction of the module (a cuBLAS kernel or a memset inside a command buffer, another
    module's op): device work in no table of :func:`summarize`, so listed apart (by
    ``hlo_op``, else the event name) and counted as busy. Device lines only: on the CPU the op
    line is the client thread, whose other events are Python's, not the device's."""
    lines = {k for k in (_op_lines(events, instrs) if lines is None else lines) if k[0].startswith("/device:")}
    if not lines:   # no op matched there: the GPU's op lines, if any, hold only unknown work
        lines = {(e["process"], e["thread"]) for e in events
                 if "XLA Ops" in e["thread"] and e["process"].startswith("/device:")}
    out = []
    for e in events:
        if (e["process"], e["thread"]) in lines and instruction_of(e, instrs) is None:
            args = e["args"] if isinstance(e["args"], dict) else {}
            out.append((str(args.get("hlo_op") or e["name"]), e["dur_us"], e["ts"]))
    return out


def busy_and_span(intervals: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """``(busy, span)`` of ``(start, duration)`` intervals: the length of their union (time
    when at least one op ran; overlapping streams counted once) and first start to last end.
    ``span - busy`` is time the device ran none of them: waits on the host (a while loop's
    condition, a launch)."""
    if not intervals:
        return 0.0, 0.0
    iv = sorted((float(t), float(t) + float(d)) for t, d in intervals)
    busy, (cur_s, cur_e) = 0.0, iv[0]
    for s0, e0 in iv[1:]:
        if s0 > cur_e:
            busy += cur_e - cur_s
            cur_s, cur_e = s0, e0
        else:
            cur_e = max(cur_e, e0)
    busy += cur_e - cur_s
    return busy, max(e for _, e in iv) - iv[0][0]


def summarize(trace_dir: Path, hlo_text: str, steps: int = 1, top: int = 30) -> dict[str, Any]:
    """Per-step device time by kind, source file, pass and op (microseconds -> ms)."""
    instrs = parse_hlo(hlo_text)
    comps = _by_computation(instrs)
    trace = read_trace(trace_dir)
    lines = _op_lines(trace, instrs)            # one scan of the trace for both
    evs = op_events(trace, instrs, lines)
    unmatched = unmatched_events(trace, instrs, lines)
    by_unmatched: collections.Counter = collections.Counter()
    for label, dur, _ in unmatched:
        by_unmatched[label] += dur
    steps = max(int(steps), 1)
    by_kind, by_file, by_pass, by_op, by_scope = (collections.Counter() for _ in range(5))
    meta: dict[str, tuple[str, str, str]] = {}
    nested = collections.Counter()
    leaf: list[tuple[float, float]] = []
    for name, dur, ts in evs:
        ins = instrs[name]
        if ins["opcode"] in CONTROL_OPS:
            # A loop's or call's event spans the op events of its body, which are counted.
            nested[name] += dur / 1000.0 / steps
            continue
        if name not in meta:
            src = _source(ins, comps)
            meta[name] = (classify(ins, comps), src, _module_path(ins["op_name"]))
        kind, src, mod = meta[name]
        leaf.append((ts, dur))
        ms = dur / 1000.0 / steps
        by_kind[kind] += ms
        by_file[component(ins["op_name"])] += ms
        backward = "transpose(" in ins["op_name"]
        by_pass["backward" if backward else "forward/other"] += ms
        by_scope[f"{scope(ins['op_name'])} ({'bwd' if backward else 'fwd'})"] += ms
        by_op[name] += ms
    total = sum(by_kind.values())
    busy, span = busy_and_span(leaf + [(ts, dur) for _, dur, ts in unmatched])
    ops = [{"op": n, "ms": round(t, 3), "share": t / total if total else 0.0, "kind": meta[n][0],
            "source": meta[n][1], "module": meta[n][2]} for n, t in by_op.most_common(top)]
    rnd = lambda c: {k: round(v, 3) for k, v in c.most_common()}
    return {"device_ms_per_step": round(total, 3), "op_events": len(evs), "steps": steps,
            # The op sum alone hid 32 of a 79 ms step (H200, 2026-12-24): busy vs span tells
            # idle device time from ops that overlap; busy includes the unmatched device work.
            "busy_ms_per_step": round(busy / 1000.0 / steps, 3), "span_ms_per_step": round(span / 1000.0 / steps, 3),
            "idle_ms_per_step": round((span - busy) / 1000.0 / steps, 3),
            "unmatched_ms_per_step": {k: round(v / 1000.0 / steps, 3) for k, v in by_unmatched.most_common(8)},
            "unmatched_total_ms_per_step": round(sum(by_unmatched.values()) / 1000.0 / steps, 3),
            "by_kind_ms": rnd(by_kind), "by_component_ms": rnd(by_file), "loops_ms": rnd(nested),
            "by_pass_ms": rnd(by_pass), "by_scope_ms": rnd(by_scope), "top_ops": ops}


def format_summary(s: dict[str, Any], title: str = "profile") -> str:
    """A plain-text table of :func:`summarize`'s result."""
    tot = s["device_ms_per_step"] or 1e-9
    lines = [f"== {title}: {s['device_ms_per_step']:.2f} ms of op time per step "
             f"({s['op_events']} op events over {s['steps']} steps)"]
    if "span_ms_per_step" in s:
        lines.append(f"   device timeline per step: span {s['span_ms_per_step']:.2f} ms (first op to last), "
                     f"busy {s['busy_ms_per_step']:.2f} ms, idle {s['idle_ms_per_step']:.2f} ms")
    if s.get("unmatched_ms_per_step"):
        lines.append("   on the op lines but naming no instruction: "
                     + ", ".join(f"{k} {v:.2f} ms" for k, v in s["unmatched_ms_per_step"].items()))
    for key, label in (("by_kind_ms", "kind"), ("by_pass_ms", "pass"), ("by_component_ms", "component"),
                       ("by_scope_ms", "scope")):
        lines.append(f"-- by {label}")
        for k, v in list(s.get(key, {}).items())[:14]:
            lines.append(f"   {k:<42s} {v:9.2f} ms  {100 * v / tot:5.1f} %")
    lines.append("-- top ops")
    for o in s["top_ops"]:
        lines.append(f"   {o['ms']:8.2f} ms {100 * o['share']:5.1f} %  {o['kind']:<11s} "
                     f"{o['module'][:48]:<48s} {o['op'][:40]}")
    return "\n".join(lines)


def compare(base: dict[str, Any], other: dict[str, Any], key: str = "by_scope_ms",
            top: int = 16) -> list[tuple[str, float, float]]:
    """``(name, base ms, other ms)`` of the entries of two summaries, largest change first."""
    a, b = base.get(key, {}), other.get(key, {})
    rows = [(k, float(a.get(k, 0.0)), float(b.get(k, 0.0))) for k in set(a) | set(b)]
    rows.sort(key=lambda r: -abs(r[1] - r[2]))
    total = ("total", float(base["device_ms_per_step"]), float(other["device_ms_per_step"]))
    return [total] + rows[:top]


# ============================================================================ arithmetic of a module
def _dims(shape: str) -> tuple[str, list[int]] | None:
    m = _ARRAY.search(shape)
    if m is None:
        return None
    return m.group(1), [int(d) for d in m.group(2).split(",") if d]


def _nbytes(shape: str) -> int:
    """Bytes of an HLO type string (tuples: every element)."""
    total = 0
    for dt, dims in _ARRAY.findall(shape):
        n = 1
        for d in (int(x) for x in dims.split(",") if x):
            n *= d
        total += n * _DTYPE_BYTES.get(dt, 4)
    return total


def _prod(xs) -> int:
    out = 1
    for x in xs:
        out *= x
    return out


def _op_flops(ins: dict[str, Any], instrs: dict[str, dict[str, Any]]) -> float | None:
    """2 x multiply-adds of a convolution (valid taps only, as XLA counts them) or a dot;
    None if its shapes cannot be read."""
    out = _dims(ins["shape"])
    if out is None or len(ins["operands"]) < 2:
        return None
    lhs, rhs = (instrs.get(o) for o in ins["operands"][:2])
    if lhs is None or rhs is None:
        return None
    if ins["opcode"] == "dot":
        m = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", ins["attrs"])
        ldims = _dims(lhs["shape"])
        if ldims is None:
            return None
        k = _prod(ldims[1][int(i)] for i in m.group(1).split(",") if i) if m else 1
        return 2.0 * _prod(out[1]) * k
    m = re.search(r"dim_labels=(\w+)_(\w+)->(\w+)", ins["attrs"])
    ldims, rdims = _dims(lhs["shape"]), _dims(rhs["shape"])
    if m is None or ldims is None or rdims is None:
        return None
    llab, rlab, olab = m.groups()
    win = _window(ins["attrs"])
    taps = 1
    for d in range(sum(ch.isdigit() for ch in rlab)):       # valid (input, tap) pairs, dim by dim
        taps *= _valid_taps(ldims[1][llab.index(str(d))], out[1][olab.index(str(d))], rdims[1][rlab.index(str(d))],
                            *(win[key][d] if d < len(win[key]) else dflt for key, dflt in
                              (("stride", 1), ("pad_lo", 0), ("lhs_dilate", 1), ("rhs_dilate", 1))))
    other = _prod(n for ch, n in zip(olab, out[1]) if not ch.isdigit())     # batch x output features
    return 2.0 * other * taps * rdims[1][rlab.index("i")]


def _window(attrs: str) -> dict[str, list[int]]:
    """``window={size=3x3 stride=2x2 pad=1_1x1_1 lhs_dilate=.. rhs_dilate=..}`` fields."""
    m = re.search(r"window=\{([^}]*)\}", attrs)
    out = {"stride": [], "pad_lo": [], "lhs_dilate": [], "rhs_dilate": []}
    for item in (m.group(1).split() if m else []):
        key, _, val = item.partition("=")
        if key == "pad":
            out["pad_lo"] = [int(p.split("_")[0]) for p in val.split("x")]
        elif key in out:
            out[key] = [int(v) for v in val.split("x")]
    return out


def _valid_taps(n: int, o: int, k: int, stride: int, pad_lo: int, lhs_dil: int, rhs_dil: int) -> int:
    """Output positions x window taps of one spatial dimension that land on an input
    element (not on padding, nor on a hole of a dilated input): what the conv multiplies."""
    i = np.arange(o)[:, None] * stride + np.arange(k)[None, :] * rhs_dil - pad_lo
    return int(np.sum((i >= 0) & (i <= (n - 1) * lhs_dil) & (i % lhs_dil == 0)))


def matmul_costs(hlo_text: str) -> dict[str, Any]:
    """FLOPs and bytes (operands + result, each once) of every convolution and dot of an
    HLO module, summed by component and pass, and in total. Read it from the module
    *before* optimisation (``lowered.as_text(dialect="hlo", debug_info=True)``), where each
    op still carries its ``op_name`` and nothing is fused or rewritten to a library call.
    The bytes are a floor for these ops alone: what they move if every other op were fused
    into them. Only taps that meet an input element count (padding and the holes of a
    strided conv's dilated gradient do not)."""
    instrs = parse_hlo(hlo_text)
    by = collections.defaultdict(lambda: [0.0, 0.0])
    total_f = total_b = 0.0
    for ins in instrs.values():
        if ins["opcode"] not in ("convolution", "dot"):
            continue
        f = _op_flops(ins, instrs)
        if f is None:
            continue
        b = _nbytes(ins["shape"]) + sum(_nbytes(instrs[o]["shape"]) for o in ins["operands"][:2] if o in instrs)
        key = f"{scope(ins['op_name'])} ({'bwd' if 'transpose(' in ins['op_name'] else 'fwd'})"
        by[key][0] += f
        by[key][1] += b
        total_f += f
        total_b += b
    rows = sorted(by.items(), key=lambda kv: -kv[1][0])
    return {"flops": total_f, "bytes": total_b,
            "by_scope": {k: {"flops": v[0], "bytes": v[1]} for k, v in rows}}


def profile_calls(jitted, args: tuple, out_dir: str, name: str, n: int, carry: int | None = None):
    """Trace ``n`` calls of the (already compiled) ``jitted(*args)`` into ``out_dir/name``,
    write its compiled HLO beside the trace, and return ``(args, summary)``:
    :func:`summarize` of the trace (its table goes to stderr). ``jitted`` is a jitted
    function or an already compiled one (``jax.stages.Compiled``).
    ``carry``: the index of a donated argument that each call's first output replaces
    (the train state)."""
    import jax

    d = Path(out_dir) / name
    d.mkdir(parents=True, exist_ok=True)
    # The HLO first (a compile-cache hit), before donation consumes the arguments.
    hlo = jitted.as_text() if hasattr(jitted, "cost_analysis") and not hasattr(jitted, "lower") \
        else jitted.lower(*args).compile().as_text()
    (d / "module.hlo.txt.gz").write_bytes(gzip.compress(hlo.encode()))
    args = list(args)
    with jax.profiler.trace(str(d), create_perfetto_trace=True):
        for _ in range(n):
            out = jitted(*args)
            if carry is not None:
                args[carry] = out[0]
        jax.block_until_ready(out)
    summary = summarize(d, hlo, n)
    print(format_summary(summary, name), file=sys.stderr)
    return tuple(args), summary


def main(argv: Iterable[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.profile_summary", description=__doc__.split("\n\n")[0])
    ap.add_argument("trace_dir")
    ap.add_argument("--hlo", required=True, help="compiled HLO text of the profiled module (.txt or .txt.gz)")
    ap.add_argument("--steps", type=int, default=1, help="steps the trace covers (times are divided by it)")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--json", help="also write the summary here")
    args = ap.parse_args(list(argv) if argv is not None else None)
    try:
        hlo = _open_text(Path(args.hlo))
        s = summarize(Path(args.trace_dir), hlo, args.steps, args.top)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_summary(s, Path(args.trace_dir).name))
    if args.json:
        Path(args.json).write_text(json.dumps(s, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
