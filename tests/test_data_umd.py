"""UMD (full tools set) reader on fixture trees: label ids, splits, broken files."""
import numpy as np
import pytest
import scipy.io

from jaxtog.data import io
from jaxtog.data.umd import UMD, UMD_CATEGORIES, read_label_mat

from reader_fixtures import H, W, umd_label as _label, write_umd_frame as _frame


def test_frames_labels_and_splits(tmp_path):
    _frame(tmp_path)
    _frame(tmp_path, frame="00000002", label=False)          # unlabelled frame: counted, not read
    _frame(tmp_path, obj="mug_03")
    (tmp_path / "tools" / "README").write_text("ignored")
    ds = UMD(tmp_path)
    assert len(ds) == 2 and ds.notes.counts == {"frame without label.mat": 1}
    s = ds[0]
    assert s.category_names == ["knife"] and s.category_ids[0] == UMD_CATEGORIES.index("knife")
    assert s.affordance_masks.shape == (14, H, W)
    assert s.affordance_masks[0].sum() == 200 and s.affordance_masks[1].sum() == 200
    assert not s.affordance_masks[2:].any()
    assert s.boxes[0].tolist() == [10, 10, 30, 30] and s.masks[0].sum() == 400
    np.testing.assert_allclose(s.depth, 0.7)
    assert s.meta["frame"] == "00000001"
    (tmp_path / "novel_split.txt").write_text("1 knife\n2 mug\n")
    (tmp_path / "category_split.txt").write_text("1 knife_01\n")
    assert [x.meta["name"] for x in UMD(tmp_path, "novel", "test")] == ["mug_03"]
    cat = UMD(tmp_path, "category", "train")
    assert len(cat) == 1 and cat.skips.counts == {"object in no split line, left out": 1}


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(lab=np.full((H, W), 9, np.uint8)), io.DatasetError, r"label.mat: gt_label ids span 9..9"),
    (dict(lab=np.zeros((H, W - 1), np.uint8)), io.DatasetError, r"label.mat: gt_label is 48x63"),
    (dict(depth_size=(H - 8, W)), io.DatasetError, r"depth.png: depth is 40x64"),
])
def test_broken_frames(tmp_path, kwargs, exc, match):
    _frame(tmp_path, **kwargs)
    with pytest.raises(exc, match=match):
        UMD(tmp_path)[0]


def test_bad_mat_and_split(tmp_path):
    p = tmp_path / "x_label.mat"
    scipy.io.savemat(p, {"labels": _label()})
    with pytest.raises(io.DatasetError, match=r"x_label.mat: no 'gt_label' variable \(has \['labels'\]\)"):
        read_label_mat(p)
    p.write_bytes(b"not a mat file at all")
    with pytest.raises(io.DatasetError, match="x_label.mat: cannot read MATLAB file"):
        read_label_mat(p)
    _frame(tmp_path)
    (tmp_path / "novel_split.txt").write_text("1 knife\n3 mug\n")
    with pytest.raises(io.DatasetError, match=r"novel_split.txt:2: expected '<1\|2> <name>'"):
        UMD(tmp_path, "novel")


@pytest.mark.parametrize("lab, match", [
    (np.where(_label() > 0, np.nan, 0.0), r"gt_label has NaN/inf or fractional values"),   # was -2147483648
    (_label() + 0.5, r"gt_label has NaN/inf or fractional values"),
    (_label().astype(np.complex64), r"gt_label has dtype complex64"),
    ({"a": 1}, r"gt_label has dtype \["),
    (np.stack([_label()] * 2, -1), r"gt_label has shape \(48, 64, 2\)"),
])
def test_label_mat_must_hold_integer_ids(tmp_path, lab, match):
    _frame(tmp_path, lab=lab)
    with pytest.raises(io.DatasetError, match="label.mat: " + match):
        UMD(tmp_path)[0]


def test_empty_label_drops_the_instance(tmp_path):
    _frame(tmp_path, lab=np.zeros((H, W), np.uint8))
    ds = UMD(tmp_path)
    s = ds[0]
    assert s.num_instances == 0 and s.affordance_masks.shape == (14, H, W)
    assert ds.skips.counts == {"instance with an empty mask or box, dropped": 1}
    (tmp_path / "novel_split.txt").write_bytes(b"1 knife\n2 m\xe9g\n")
    with pytest.raises(io.DatasetError, match="novel_split.txt: split file is not UTF-8"):
        UMD(tmp_path, "novel")
