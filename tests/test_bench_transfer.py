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
