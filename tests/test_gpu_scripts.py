"""The GPU scripts (eval/gpu/*.sh) keep their output when a call is cut off at its limit.

A device call that runs past its limit returns only what reached the terminal. Piping through
a plain ``grep`` block-buffers the output, so on 2026-12-24 a 540 s benchmark came back
with no line at all. Every grep that filters a pipe must flush each line.
"""
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

GPU = Path(__file__).resolve().parents[1] / "eval" / "gpu"


def _filtering_greps(text: str):
    for line in text.splitlines():
        code = line.split("#", 1)[0]
        for m in re.finditer(r"\bgrep\b[^|;&)]*", code):
            cmd = m.group(0)
            if re.search(r"\s-[a-zA-Z]*q|--quiet|\s-c\b", cmd):     # a test, not a filter
                continue
            yield cmd


@pytest.mark.parametrize("script", sorted(GPU.glob("*.sh")), ids=lambda p: p.name)
def test_every_output_filter_is_line_buffered(script):
    bad = [g for g in _filtering_greps(script.read_text()) if "--line-buffered" not in g]
    assert not bad, f"{script.name}: grep without --line-buffered loses a cut call's output: {bad}"


def test_xla_flags_summary_prints_skipped_and_failed_rows(tmp_path):
    """xla_flags_ab.sh's summary: a row bench_gsmr skipped (or a process that died) prints
    "(no result)" instead of ending the summary with a KeyError (it did on 2026-12-24)."""
    text = (GPU / "xla_flags_ab.sh").read_text()
    summary = text.split("<<'PY'\n", 1)[1].split("\nPY\n", 1)[0]
    ok = {"variants": [{"images_per_s": 300.0, "step": {"median_ms": 110.0, "p10_ms": 109.0, "p90_ms": 111.0},
                        "compile_s": 27.0}], "xla_flags": ""}
    (tmp_path / "xla_1_default.json").write_text(json.dumps(ok))
    (tmp_path / "xla_2_lhs.json").write_text('{"variants": [{"skipped": "needs ~190 s"}], "xla_flags": "--x"}')
    (tmp_path / "xla_3_dead.json").write_text('{"variants": [], "xla_flags": "--y"}')
    out = subprocess.run([sys.executable, "-", str(tmp_path)], input=summary, text=True,
                         capture_output=True, check=True).stdout
    lines = out.splitlines()
    assert "300.0" in lines[1] and "1.00" in lines[1]
    assert "(no result)" in lines[2] and "(no result)" in lines[3]
