"""eval.bench_transfer on a rendered scene: the pieces it times chain into the stage's
region bit for bit, every piece is reported, and bad input is a clear exit."""
import json

import pytest

from eval import bench_transfer
from test_ostog_models import rendered_scene


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return rendered_scene(tmp_path_factory.mktemp("bench_transfer") / "data")


def test_the_pieces_are_the_stages_and_each_is_timed(data, capsys):
    assert bench_transfer.main(["--data", str(data), "--split", "all", "--cases", "1",
                                "--warmup", "0", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    row = json.loads(out.strip().splitlines()[-1])["rows"][0]
    assert row["pieces_give_the_stage"] is True
    assert set(row["median_ms"]) == set(bench_transfer.PIECES)
    assert all(v > 0 for v in row["median_ms"].values())
    assert row["foreground_cells"] > 0 and row["segment_pixels"] > 0
    assert "piece by piece" in out and row["object"] in out


def test_a_folder_without_a_database_is_a_clear_exit(tmp_path):
    with pytest.raises(SystemExit, match="database.json not found"):
        bench_transfer.main(["--data", str(tmp_path)])
    with pytest.raises(SystemExit):
        bench_transfer.main(["--data", str(tmp_path), "--repeats", "0"])


def test_device_summary_of_a_gpu_trace_by_hand(tmp_path):
    """A GPU trace of 2 calls: per call two kernels (3 + 2 us, one a memcpy) on the stream
    inside a 10 us span, and one run of each of two XLA modules on their line; host events
    are not device work."""
    import gzip
    ev = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "thread_name", "pid": 1, "tid": 2, "args": {"name": "Stream #14(Compute)"}},
          {"ph": "M", "name": "thread_name", "pid": 1, "tid": 3, "args": {"name": "XLA Modules"}},
          {"ph": "M", "name": "process_name", "pid": 9, "args": {"name": "/host:CPU"}},
          {"ph": "M", "name": "thread_name", "pid": 9, "tid": 4, "args": {"name": "python"}}]
    for t0 in (0.0, 10.0):
        ev += [{"ph": "X", "pid": 1, "tid": 2, "name": "loop_fusion", "ts": t0, "dur": 3.0, "args": {}},
               {"ph": "X", "pid": 1, "tid": 2, "name": "MemcpyDtoH", "ts": t0 + 8.0, "dur": 2.0, "args": {}},
               {"ph": "X", "pid": 1, "tid": 3, "name": "jit_cosine_kmeans(123)", "ts": t0, "dur": 6.0, "args": {}},
               {"ph": "X", "pid": 1, "tid": 3, "name": "jit_transfer", "ts": t0 + 6.0, "dur": 1.0,
                "args": {"long_name": "jit_transfer_onto_target(7)"}},
               {"ph": "X", "pid": 9, "tid": 4, "name": "python_work", "ts": t0, "dur": 9.0, "args": {}}]
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    (d / "perfetto_trace.json.gz").write_bytes(gzip.compress(json.dumps({"traceEvents": ev}).encode()))
    s = bench_transfer.device_summary(str(tmp_path), calls=2)
    assert s["kernels_per_call"] == 2 and s["copies_per_call"] == 1
    assert s["busy_ms_per_call"] == pytest.approx(0.005)       # 5 us a call
    assert s["span_ms_per_call"] == pytest.approx(0.010)       # 0 .. 20 us over 2 calls
    assert [(m["name"], m["runs_per_call"]) for m in s["modules"]] == [("jit_cosine_kmeans", 1), ("jit_transfer_onto_target", 1)]
    assert s["modules"][0]["ms_per_call"] == pytest.approx(0.006)
    assert "2 kernels (1 copies)" in bench_transfer.format_device_summary(s)
