"""ARC 2017 image-matching reader on a fixture tree in the authors' layout."""

import pytest

from jaxtog.data import io
from jaxtog.data.arc import arc_segments, known_objects, load_arc, read_candidates, read_observed
from reader_fixtures import arc_image as _img, write_arc_tree as _tree


def test_train_split(tmp_path):
    root = _tree(tmp_path)
    tr = load_arc(root, "train")
    assert len(tr.images) == 4 and tr.labels.tolist() == [1, 1, 2, 2]
    assert tr.images[0] == root / "train-imgs" / "Bottle" / "0.png"
    assert tr.product_labels.tolist() == [1, 2] and tr.product_images[1].name == "p.png"
    assert tr.known is None and tr.candidates is None
    assert known_objects(root) == ["bottle", "cup"]


def test_test_split_known_novel_and_candidates(tmp_path):
    root = _tree(tmp_path)
    te = load_arc(root, "test")
    assert te.class_names == ["Bottle", "Duck", "cup"]
    assert te.known.tolist() == [True, False, True]          # case-insensitive, as evaluateModel.m
    assert te.candidates == [(1, 2), (2, 3, 1), (3, 1)]      # 0 padding dropped
    assert te.product_labels.tolist() == [1, 1, 2, 2, 3, 3]


def test_segments_crop_observed_and_keep_products_whole(tmp_path):
    te = load_arc(_tree(tmp_path), "test")
    obs = arc_segments(te, size=32)
    assert obs.images.shape == (3, 32, 32, 3) and obs.categories == ["Bottle", "Duck", "cup"]
    assert (obs.images[1] == 52).all() and obs.masks.all()  # 400x400 crop fills the square
    prod = arc_segments(te, size=32, products=True)
    assert prod.images.shape == (6, 32, 32, 3)
    assert not prod.masks[0, :6].any() and prod.masks[0, 16].all()   # 30x50 padded top/bottom
    assert read_observed(te.images[0]).shape == (400, 400, 3)


def test_errors_name_file_and_line(tmp_path):
    root = _tree(tmp_path)
    (root / "test-labels.txt").write_text("1\ntwo\n3\n")
    with pytest.raises(io.DatasetError, match=r"test-labels\.txt:2: label must be a positive integer"):
        load_arc(root, "test")
    (root / "test-labels.txt").write_text("1\n2\n")
    with pytest.raises(io.DatasetError, match="has 3 images but .* has 2 labels"):
        load_arc(root, "test")
    (root / "test-labels.txt").write_text("1\n2\n9\n")
    with pytest.raises(io.DatasetError, match="label 9 but test-item-data/ has only 3"):
        load_arc(root, "test")
    (root / "train-imgs.txt").write_text("data/train-imgs/Bottle/0.png\ndata/nope.png\n"
                                         "data/train-imgs/cup/0.png\ndata/train-imgs/cup/1.png\n")
    with pytest.raises(io.MissingFileError, match=r"train-imgs\.txt:2: image 'data/nope\.png' not found"):
        load_arc(root, "train")
    bad = tmp_path / "cands.txt"
    bad.write_text("1 2\n1 x\n")
    with pytest.raises(io.DatasetError, match=r"cands\.txt:2: candidate labels must be integers"):
        read_candidates(bad)
    small = tmp_path / "small.png"
    _img(small, 100, 100, 1)
    with pytest.raises(io.DatasetError, match="too small for the crop"):
        read_observed(small)
    with pytest.raises(FileNotFoundError, match="missing ARC image-matching data folder"):
        load_arc(tmp_path / "absent")


@pytest.mark.parametrize("file, content, match", [
    ("train-labels.txt", "1\n1\n123456789012345678901234567890\n2\n", r"train-labels\.txt:3: label must be a positive"),
    ("train-labels.txt", "1\n1\n4294967296\n2\n", r"train-labels\.txt:3: label must be a positive"),   # > int32
    ("train-labels.txt", "1\n1\n\u0662\n2\n", r"train-labels\.txt:3: label must be a positive"),       # Arabic 2
    ("test-other-objects-list.txt", "1,2,0\n2 3 " + "9" * 400 + "\n3,1,0\n", r"list\.txt:2: candidate labels"),
    ("test-other-objects-list.txt", "1,2,0\n2 3 4\n3,1,0\n", r"list\.txt:2: candidate label 4 above the 3"),
    ("test-imgs.txt", "data/test-imgs/" + "x" * 300 + ".png\n2\n3\n", r"test-imgs\.txt:1: image 'data/test-imgs/xxx"),
    ("test-labels.txt", b"1\n\xff2\n3\n", r"test-labels\.txt: ARC label list is not UTF-8"),
])
def test_bad_lines_are_errors_naming_file_and_line(tmp_path, file, content, match):
    root = _tree(tmp_path)
    (root / file).write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(io.DatasetError, match=match):
        load_arc(root, "train")
        load_arc(root, "test")
