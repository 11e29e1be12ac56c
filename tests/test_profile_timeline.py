"""The profile summary's device timeline (busy, span, idle) and the bench's FLOPs fallback."""
import gzip
import json
import re

import pytest

from eval import bench_gsmr, profile_summary


def test_busy_and_span_by_hand():
    # [0, 10) and [5, 12) overlap -> 12 busy; [20, 25) -> 5 more; span 0 .. 25.
    busy, span = profile_summary.busy_and_span([(5, 7), (0, 10), (20, 5)])
    assert (busy, span) == (17.0, 25.0)
    assert profile_summary.busy_and_span([]) == (0.0, 0.0)
    # one op nested inside another counts once
    assert profile_summary.busy_and_span([(0, 10), (2, 3)]) == (10.0, 10.0)


def _compiled_hlo():
    import jax
    import jax.numpy as jnp
    f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum())
    return f.lower(jnp.ones((8, 8))).compile().as_text()


def test_summary_reports_idle_device_time_between_ops(tmp_path):
    hlo = _compiled_hlo()
    instrs = profile_summary.parse_hlo(hlo)
    leaf = [n for n, i in instrs.items() if i["opcode"] not in profile_summary.CONTROL_OPS
            and i["opcode"] not in ("parameter", "constant", "tuple", "get-tuple-element")][:2]
    assert len(leaf) == 2
    a, b = leaf
    # Two steps: per step the ops run 3 + 2 us of a 10 us span, with 5 us where none runs.
    ev = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "thread_name", "pid": 1, "tid": 2, "args": {"name": "XLA Ops"}}]
    for t0 in (0.0, 10.0):
        ev += [{"ph": "X", "pid": 1, "tid": 2, "name": a, "ts": t0, "dur": 3.0, "args": {"hlo_op": a}},
               {"ph": "X", "pid": 1, "tid": 2, "name": b, "ts": t0 + 8.0, "dur": 2.0, "args": {"hlo_op": b}}]
    # an event on the op line that names no instruction (e.g. a command buffer) is listed apart,
    # and the device was busy with it: 2 us of step 2's gap
    ev.append({"ph": "X", "pid": 1, "tid": 2, "name": "command_buffer.7", "ts": 13.0, "dur": 2.0, "args": {}})
    d = tmp_path / "trace" / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    (d / "perfetto_trace.json.gz").write_bytes(gzip.compress(json.dumps({"traceEvents": ev}).encode()))
    s = profile_summary.summarize(tmp_path / "trace", hlo, steps=2)
    assert s["device_ms_per_step"] == pytest.approx(0.005)
    assert s["busy_ms_per_step"] == pytest.approx(0.006)      # 5 + 5 + 2 us over 2 steps
    assert s["span_ms_per_step"] == pytest.approx(0.010)      # 0 .. 20 us over 2 steps
    assert s["idle_ms_per_step"] == pytest.approx(0.004)
    assert s["unmatched_ms_per_step"] == {"command_buffer.7": pytest.approx(0.001)}
    text = profile_summary.format_summary(s)
    assert "idle 0.00 ms" in text and "command_buffer.7" in text


def test_kernels_inside_a_command_buffer_count_as_their_instruction_not_as_idle(tmp_path):
    """What an H100 trace of the `paper` step showed (2026-12-24): inside a CUDA graph the
    event's hlo_op names the command buffer and its name is the kernel, `_N` for `.N`."""
    hlo = _compiled_hlo()
    instrs = profile_summary.parse_hlo(hlo)
    leaf = [n for n, i in instrs.items() if i["opcode"] not in profile_summary.CONTROL_OPS
            and i["opcode"] not in ("parameter", "constant", "tuple", "get-tuple-element")]
    dotted = [n for n in leaf if re.search(r"\.\d+$", n)]
    assert dotted, leaf
    a = dotted[0]
    kernel = re.sub(r"\.(\d+)$", r"_\1", a)
    assert kernel not in instrs
    ev = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "thread_name", "pid": 1, "tid": 3, "args": {"name": "Stream #14(Compute)"}},
          {"ph": "M", "name": "process_name", "pid": 9, "args": {"name": "/host:CPU"}},
          {"ph": "M", "name": "thread_name", "pid": 9, "tid": 4, "args": {"name": "python"}}]
    # one step on the GPU stream (no "XLA Ops" line): the op itself 0..3 us, the same op as a
    # graph kernel 3..7, a cuBLAS kernel of the graph 7..9, nothing 9..10, the op again 10..11
    ev += [{"ph": "X", "pid": 1, "tid": 3, "name": a, "ts": 0.0, "dur": 3.0, "args": {"hlo_op": a}},
           {"ph": "X", "pid": 1, "tid": 3, "name": kernel, "ts": 3.0, "dur": 4.0,
            "args": {"hlo_op": "command_buffer_12"}},
           {"ph": "X", "pid": 1, "tid": 3, "name": "nvjet_sm90_tst", "ts": 7.0, "dur": 2.0,
            "args": {"hlo_op": "command_buffer_12"}},
           {"ph": "X", "pid": 1, "tid": 3, "name": a, "ts": 10.0, "dur": 1.0, "args": {"hlo_op": a}},
           # Python's own events on the host line are not device work, never unmatched ops
           {"ph": "X", "pid": 9, "tid": 4, "name": "$builtins isinstance", "ts": 0.0, "dur": 50.0, "args": {}}]
    d = tmp_path / "trace" / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    (d / "perfetto_trace.json.gz").write_bytes(gzip.compress(json.dumps({"traceEvents": ev}).encode()))
    s = profile_summary.summarize(tmp_path / "trace", hlo, steps=1)
    assert s["op_events"] == 3
    assert s["device_ms_per_step"] == pytest.approx(0.008)          # 3 + 4 + 1 us, all op `a`
    assert s["top_ops"][0]["op"] == a and s["top_ops"][0]["ms"] == pytest.approx(0.008)
    assert s["unmatched_ms_per_step"] == {"command_buffer_12": pytest.approx(0.002)}
    assert s["unmatched_total_ms_per_step"] == pytest.approx(0.002)
    assert s["busy_ms_per_step"] == pytest.approx(0.010)            # 0..9 and 10..11
    assert s["span_ms_per_step"] == pytest.approx(0.011)
    assert s["idle_ms_per_step"] == pytest.approx(0.001)


class _Lowered:
    def __init__(self, cost, text):
        self._cost, self._text = cost, text

    def cost_analysis(self):
        return self._cost

    def as_text(self, **kw):
        return self._text


def test_step_flops_falls_back_to_the_hlo_when_xla_counts_none():
    import jax
    import jax.numpy as jnp
    lowered = jax.jit(lambda x, w: x @ w).lower(jnp.ones((4, 6)), jnp.ones((6, 5)))
    text = lowered.as_text(dialect="hlo", debug_info=True)
    flops, src = bench_gsmr.step_flops(_Lowered({"flops": 123.0}, text))
    assert (flops, src) == (123.0, "xla cost analysis")
    # what the GPU gave (2026-12-24): no flops -> the dot counted from the HLO, 2*4*6*5
    for empty in ({}, None, [{}]):
        flops, src = bench_gsmr.step_flops(_Lowered(empty, text))
        assert flops == 2 * 4 * 6 * 5 and "HLO" in src
