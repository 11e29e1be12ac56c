"""jaxtog.data.io's JSON and number readers, and the library readers built on read_json."""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from jaxtog import splits
from jaxtog import workdir as workdirs
from jaxtog.data import io
from jaxtog.data.schema import SkipCounter

DEEP = "[" * 50_000 + "]" * 50_000


# --------------------------------------------------------------------------- read_json
def test_read_json_parses_plain_json(tmp_path):
    path = tmp_path / "a.json"
    value = {"n": [1, -2, 3.5, 1e-300], "s": "caf\u00e9 \U0001F600", "b": [True, None], "big": 10 ** 99}
    path.write_text(json.dumps(value))
    assert io.read_json(path, "scene JSON") == value
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(value).encode())          # a UTF-8 byte-order mark
    assert io.read_json(path) == value
    path.write_text('["\\ud83d\\ude00", "\\\\ud800"]')       # a surrogate *pair*; an escaped backslash
    assert io.read_json(path) == ["\U0001F600", "\\ud800"]


@pytest.mark.parametrize("content, problem", [
    (b'{"a": 1,', "not valid JSON (Expecting property name enclosed in double quotes at line 1 column 9)"),
    (b'{"a":\n [1, 2,]}', "not valid JSON (Expecting value at line 2 column 8)"),
    (b"", "not valid JSON (Expecting value at line 1 column 1)"),
    (b'{"a": "\xff"}', "not UTF-8 text (byte 7: invalid start byte)"),
    ('{"a": "x"}'.encode("utf-16"), "not UTF-8 text (byte 0: invalid start byte)"),
    (DEEP.encode(), "nested too deeply to parse"),
    (b'{"a": ' + b"9" * 5000 + b"}", "not valid JSON (an integer of 5000 digits)"),
    (b'{"a": -' + b"9" * 101 + b"}", "not valid JSON (an integer of 101 digits)"),
    (b'{"a": NaN}', "not valid JSON (NaN is not a JSON number)"),
    (b'[-Infinity]', "not valid JSON (-Infinity is not a JSON number)"),
    (b'[1e999]', "not valid JSON (number '1e999' overflows a 64-bit float)"),
    (b'{"a": "\\ud800.png"}', "not valid JSON (a string holds an unpaired \\uD800-\\uDFFF escape)"),
    (b'{"\\udfff": 1}', "not valid JSON (a string holds an unpaired \\uD800-\\uDFFF escape)"),
])
def test_read_json_errors_name_the_file_and_the_problem(tmp_path, content, problem):
    path = tmp_path / "bad.json"
    path.write_bytes(content)
    with pytest.raises(io.DatasetError) as err:
        io.read_json(path, "scene JSON")
    assert str(err.value) == f"{path}: scene JSON is {problem}"
    with pytest.raises(io.DatasetError) as err:             # no role: the file name says it
        io.read_json(path)
    assert str(err.value) == f"{path}: {problem}"


def test_read_json_missing_or_unreadable(tmp_path):
    with pytest.raises(io.MissingFileError, match=re.escape(f"{tmp_path / 'none.json'}: missing scene JSON")):
        io.read_json(tmp_path / "none.json", "scene JSON")
    with pytest.raises(io.MissingFileError, match="missing JSON file"):
        io.read_json(tmp_path)                               # a folder is not a file


def test_sim_reads_json_with_the_library_reader():
    from sim import json_values
    assert json_values.read_json is io.read_json           # the logic exists once


# --------------------------------------------------------------------------- its callers
def test_workdir_config_json(tmp_path):
    path = workdirs.write_config(tmp_path, {"optim": {"lr": 0.5}, "model": {"n": 3}})
    assert workdirs.read_config(tmp_path) == {"optim": {"lr": 0.5}, "model": {"n": 3}}
    for content, problem in ((DEEP, "nested too deeply to parse"),
                             ('{"optim": {"lr": NaN}}', "not valid JSON (NaN is not a JSON number)"),
                             (b'{"a": "\xfe"}', "not UTF-8 text (byte 7: invalid start byte)")):
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        with pytest.raises(workdirs.WorkdirError) as err:   # the CLIs catch WorkdirError
            workdirs.read_config(tmp_path)
        assert str(err.value) == f"{path}: {problem}"
    # A non-finite value is refused when written: the file could not be read back on resume.
    with pytest.raises(workdirs.WorkdirError, match=re.escape(f"{path}: cannot store the non-finite "
                                                               "value of optim.clip")):
        workdirs.write_config(tmp_path, {"optim": {"clip": math.inf, "lr": 0.5}})
    with pytest.raises(workdirs.WorkdirError, match="non-finite value of a list item"):
        workdirs.write_config(tmp_path, {"optim": {"betas": [0.9, math.nan]}})
    assert path.read_bytes() == b'{"a": "\xfe"}'           # the old file is left as it was


def test_workdir_metrics_skip_torn_and_absurd_lines(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(
        '{"step": 1, "loss": NaN}\n'                        # a diverged run logs NaN: kept
        '{"step": 2, "n": ' + "9" * 5000 + "}\n"            # ValueError inside json.loads
        + DEEP + "\n"                                        # RecursionError
        '{"step": 3, "lo\n'                                  # torn by a kill
        '{"step": 4, "loss": 0.5}\n')
    rows = workdirs.read_metrics(tmp_path)
    assert [r["step"] for r in rows] == [1, 4] and math.isnan(rows[0]["loss"])
    assert workdirs.truncate_metrics(tmp_path, 1) == 4      # step 4 and the three bad lines
    assert [r["step"] for r in workdirs.read_metrics(tmp_path)] == [1]


def test_objectwise_categories_json(tmp_path):
    path = tmp_path / "data_split" / splits.OBJECTWISE_FILE
    path.parent.mkdir()
    path.write_text(json.dumps({"held_out_ids": [3, 1]}))
    assert splits.read_objectwise_categories(tmp_path).held_out_ids == (1, 3)
    path.write_text('{"held_out_ids": [1e999]}')
    with pytest.raises(io.DatasetError, match=re.escape(f"{path}: not valid JSON (number '1e999' overflows")):
        splits.read_objectwise_categories(tmp_path)
    path.write_text('{"held_out": ' + DEEP + "}")
    with pytest.raises(io.DatasetError, match=re.escape(f"{path}: nested too deeply to parse")):
        splits.read_objectwise_categories(tmp_path)


# --------------------------------------------------------------------------- numbers
@pytest.mark.parametrize("token, value", [
    ("1", 1.0), ("-1.5", -1.5), ("+2e-3", 0.002), (".5", 0.5), ("7.", 7.0), ("1E3", 1000.0),
    ("nan", math.nan), ("-inf", -math.inf), ("Infinity", math.inf),
    # float() takes all of these; none is an ASCII decimal number
    ("\u0663", None), ("\uff13", None), ("1_000", None), ("\u00b2", None), ("\u0661.\u0665", None),
    ("e5", None), (".", None), ("-", None), ("0x10", None), ("1e", None), ("", None),
])
def test_parse_float_is_ascii_only(token, value):
    got = io.parse_float(token)
    assert got == value or (value is not None and math.isnan(value) and math.isnan(got))


def test_number_lines_rejects_non_ascii_digits(tmp_path):
    path = tmp_path / "grasps.txt"
    path.write_text("1 2.5\n\n-3e1 nan\n")
    assert [(n, v[0]) for n, v in io.number_lines(path, columns=2)] == [(1, 1.0), (3, -30.0)]
    for line in ("1 \u0663", "\uff11 2", "1_0 2"):             # Arabic-Indic 3, full-width 1, 1_0
        path.write_text(f"1 2\n{line}\n", encoding="utf-8")
        with pytest.raises(io.DatasetError, match=re.escape(f"{path}:2: non-numeric field in {line!r}")):
            list(io.number_lines(path, columns=2))


def _rectangles_line_by_line(path, skips):
    """The reader before its one-pass parse (2026-12-23): the oracle for read_rectangles."""
    rows = list(io.number_lines(path, columns=2))
    if len(rows) % 4:
        raise io.DatasetError(f"{path}:{rows[len(rows) - len(rows) % 4][0]}: truncated rectangle")
    corners, starts = [], []
    for i in range(0, len(rows), 4):
        pts = [v for _, v in rows[i:i + 4]]
        if any(math.isnan(x) or math.isinf(x) for p in pts for x in p):
            skips.skip("rectangle with NaN/inf", f"{path}:{rows[i][0]}")
            continue
        corners.append(pts)
        starts.append(rows[i][0])
    return np.asarray(corners, np.float64).reshape(-1, 4, 2), starts


RECT = "10 20\n30 20\n30 40\n10 40\n"


@pytest.mark.parametrize("text", [
    RECT * 3,                                              # the usual file
    RECT + "nan nan\n1 2\n3 4\n5 6\n" + RECT,              # a NaN rectangle between two (skipped, counted)
    "\n  " + RECT.replace("\n", " \r\n") + "\n\n" + RECT,  # blank lines, CRLF, padding: line numbers kept
    "1e1\t2.5E+0\n-.5 +3.\n7 inf\n0 0\n",                  # tabs, exponents, signs, inf
    "",                                                    # no rectangles
    RECT.replace("30 40", "٣0 40"),                        # an Arabic-Indic digit: line by line, error
    RECT.replace("30 40", "30 40 50"),                     # three numbers: line by line, error
    RECT + "1 2\n3 4\n",                                   # truncated: error naming the line
    RECT.replace("30 20\n", "30\u300020\n"),               # an ideographic space (str.split splits it)
])
def test_read_rectangles_one_pass_equals_line_by_line(tmp_path, text):
    path = tmp_path / "r.txt"
    path.write_text(text, encoding="utf-8")
    got_skips, ref_skips = SkipCounter(), SkipCounter()
    try:
        ref = _rectangles_line_by_line(path, ref_skips)
    except io.DatasetError as e:
        with pytest.raises(io.DatasetError, match=re.escape(str(e).split(":")[0] + ":" + str(e).split(":")[1])):
            io.read_rectangles(path, got_skips)
        return
    corners, starts = io.read_rectangles(path, got_skips)
    assert corners.dtype == ref[0].dtype and corners.shape == ref[0].shape and np.array_equal(corners, ref[0])
    assert starts == ref[1] and all(type(s) is int for s in starts)
    assert got_skips.counts == ref_skips.counts and got_skips.examples == ref_skips.examples


@pytest.mark.parametrize("labels", [
    np.array([[0, 3, 3], [7, 0, 1]], np.int32), np.array([[5, 5]], np.uint8),
    np.array([[65535, 2]], np.uint16), np.array([[-1, 4, 4]], np.int16),
    np.array([[70000, 1]], np.int32), np.zeros((0, 4), np.int32),
])
def test_label_ids_is_np_unique(labels):
    got, ref = io.label_ids(labels), np.unique(labels)
    assert got.dtype == ref.dtype and np.array_equal(got, ref)


def test_read_rectangles_parses_the_usual_file_in_one_pass(tmp_path, monkeypatch):
    path = tmp_path / "r.txt"
    path.write_text(RECT * 2 + "nan 1\n2 3\n4 5\n6 7\n")
    monkeypatch.setattr(io, "number_lines", lambda *a, **k: pytest.fail("parsed line by line"))
    skips = SkipCounter()
    corners, starts = io.read_rectangles(path, skips)
    assert corners.shape == (2, 4, 2) and starts == [1, 5] and corners[1, 2].tolist() == [30.0, 40.0]
    assert skips.counts == {"rectangle with NaN/inf": 1} and skips.examples["rectangle with NaN/inf"] == f"{path}:9"
