"""Matcher data protocols (no training): scene and UMD_i splits, batches, ARC wiring, table."""
from pathlib import Path

import numpy as np
import pytest

from jaxtog import matcher_protocol as em
from jaxtog.data.segments import SegmentSet
from train import matcher as tm

UMD_I = Path(__file__).resolve().parents[1] / ".." / "shared" / "datasets" / "UMD_i"


def _scene_segments(n_images=20, cats=("a", "b", "c", "d", "e", "f"), per_image=3, size=8):
    cats_list, sources = [], []
    for i in range(n_images):
        for k in range(per_image):
            cats_list.append(cats[(i + k) % len(cats)])
            sources.append(f"img{i:02d}.png#{k}")
    n = len(cats_list)
    return SegmentSet(np.zeros((n, size, size, 3), np.uint8), np.ones((n, size, size), bool), cats_list, sources)


def test_scene_split_is_disjoint_and_holds_novel_categories_out():
    segs = _scene_segments()
    s = em.split_scenes(segs, novel_fraction=0.3, seed=0, test_image_fraction=0.25, refs_per_category=2)
    novel = s.info["novel_categories"]
    assert len(novel) == 2 and sorted(s.known + novel) == list("abcdef")
    assert not set(s.train.categories) & set(novel)                       # novel never trained
    train_imgs = {x.split("#")[0] for x in s.train.sources}
    query_known_imgs = {x.split("#")[0] for x, c in zip(s.queries.sources, s.queries.categories) if c in s.known}
    assert not train_imgs & query_known_imgs                              # known queries: unseen images
    assert not set(s.refs.sources) & set(s.queries.sources)               # refs are not queries
    assert not set(s.refs.sources) & set(s.train.sources)
    assert all(s.refs.categories.count(c) == 2 for c in "abcdef")
    assert s.info["test_groups"] == 5 and s.info["categories_without_reference"] == []
    again = em.split_scenes(segs, novel_fraction=0.3, seed=0, test_image_fraction=0.25, refs_per_category=2)
    assert again.queries.sources == s.queries.sources                     # seeded


def test_scene_split_keeps_the_views_of_a_scene_together():
    cats = ["a", "b", "c", "d"] * 10
    sources = [f"root/scenes/{i // 4:03d}/rgb/{i // 4:03d}_{'top' if i % 2 else 'oblique'}.png#{i % 4}"
               for i in range(40)]
    segs = SegmentSet(np.zeros((40, 4, 4, 3), np.uint8), np.ones((40, 4, 4), bool), cats, sources)
    s = em.split_scenes(segs, novel=["d"], test_image_fraction=0.3, group_of=em.ocid_sequence)
    scene = lambda src: src.split("/")[2]
    train_scenes = {scene(x) for x in s.train.sources}
    test_scenes = {scene(x) for x, c in zip(s.queries.sources + s.refs.sources,
                                            s.queries.categories + s.refs.categories) if c != "d"}
    assert s.info["groups"] == 10 and s.info["test_groups"] == 3
    assert not train_scenes & test_scenes and len(train_scenes) == 7


def test_database_reference_comes_first_and_counts_toward_refs_per_category():
    segs = _scene_segments()
    db = SegmentSet(np.zeros((2, 8, 8, 3), np.uint8), np.ones((2, 8, 8), bool), ["a", "z"], ["db_a#database", "db_z#database"])
    s = em.split_scenes(segs, 0.3, 0, 0.25, refs_per_category=2, db_refs=db)
    assert s.refs.sources[0] == "db_a#database" and "db_z#database" not in s.refs.sources
    assert s.refs.categories.count("a") == 2 and s.info["database_refs"] == ["a", "z"]


def test_umd_protocol_on_fixture_categories():
    cats = ["mug"] * 4 + ["knife"] * 2 + ["pot"] * 2 + ["bowl"] * 3
    n = len(cats)
    segs = SegmentSet(np.zeros((n, 4, 4, 3), np.uint8), np.ones((n, 4, 4), bool), cats,
                      [f"obj{i}#0" for i in range(n)])
    s = em.split_umd(segs, seed=0, known_fraction=0.5, train_fraction=0.5)
    assert len(s.known) == 2 and len(s.info["novel_categories"]) == 2
    train_names = {t.split("#")[0] for t in s.info["train_objects"]}
    for c in s.known:                      # half of each known category trains, >= 1 stays a query
        members = [i for i, x in enumerate(cats) if x == c]
        assert len([i for i in members if f"obj{i}" in train_names]) == len(members) // 2
        assert c in s.queries.categories
    assert all(t.startswith("umd/") for t in s.train.categories)
    assert len(s.queries) == n - len(train_names) and len(s.refs) == n
    q_index = [int(x[3:].split("#")[0]) for x in s.queries.sources]
    assert not s.candidates[np.arange(len(q_index)), q_index].any()        # never matches itself
    assert s.candidates.sum() == len(q_index) * (n - 1)
    plain = em.split_umd(segs, seed=0, train_fraction=0.0)
    assert len(plain.queries) == n and len(plain.train) == 0
    given = em.split_umd(segs, known=["mug", "pot", "hammer"])     # e.g. the synthetic training categories
    assert given.known == ["mug", "pot"] and len(given.queries) == n and len(given.train) == 0


def test_evaluate_split_wires_labels_and_candidates():
    cats = ["a", "a", "b", "b"]
    segs = SegmentSet(np.zeros((4, 2, 2, 3), np.uint8), np.ones((4, 2, 2), bool), cats, [f"o{i}#0" for i in range(4)])
    split = em.split_umd(segs, seed=0, known_fraction=0.5, train_fraction=0.0)
    emb = np.array([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.95, 0.3]])    # object 3 ("b") sits near "a"
    r = em.evaluate_split(split, emb, emb)
    # nearest other object: 0->1 (a, ok), 1->0 (a, ok), 2->3 (b, ok), 3->1 (a, wrong)
    assert r["mixed"] == pytest.approx(0.75) and r["queries"] == 4
    k = split.known[0]
    assert r["known"] == pytest.approx(1.0 if k == "a" else 0.5)
    table = em.format_table({"UMD_i": r})
    assert "UMD_i" in table and "75.0" in table


def test_shape_segments_are_deterministic_and_distinct():
    a = tm.shape_segments(("star", "ring"), per_category=3, size=32, seed=1)
    b = tm.shape_segments(("star", "ring"), per_category=3, size=32, seed=1)
    assert a.images.shape == (6, 32, 32, 3) and (a.images == b.images).all()
    assert a.categories == ["star"] * 3 + ["ring"] * 3
    assert not (a.images[0] == a.images[1]).all()
    assert (a.images[~a.masks] == 0).all() and a.masks.mean() > 0.2
    ring = a.masks[3]
    assert not ring[14:18, 14:18].any()            # the ring's hole


def test_batches_layout_with_references_from_the_pool():
    segs = _scene_segments(size=4)
    segs.images[:] = np.arange(len(segs))[:, None, None, None] % 250
    pool = SegmentSet(np.full((6, 4, 4, 3), 255, np.uint8), np.ones((6, 4, 4), bool), list("abcdef"),
                      [f"p{i}" for i in range(6)])
    data = tm.Data([], segs, pool, sorted(set(segs.categories)), {})
    b = tm.MatcherBatches(data, classes_per_batch=3, samples_per_class=2, refs_per_class=1, seed=0)
    spec = b.spec()
    out = {k: np.zeros(s, d) for k, (s, d) in spec.items()}
    b.fill(5, out)
    assert out["images"].shape == (9, 4, 4, 3)
    assert out["is_ref"].tolist() == [False, False, True] * 3
    groups = out["labels"].reshape(3, 3)
    assert (groups == groups[:, :1]).all() and len(set(groups[:, 0])) == 3
    assert (out["images"][out["is_ref"]] == 255).all()          # references from the pool
    again = {k: np.zeros(s, d) for k, (s, d) in spec.items()}
    b.fill(5, again)
    assert all((out[k] == again[k]).all() for k in out)         # batch k depends on k only


def test_arc_source_prepares_train_refs_and_candidates(tmp_path):
    from tests.test_data_arc import _tree
    root = _tree(tmp_path)
    config = tm.load_config("tiny")
    config["data"].update(source="arc", root=str(root), segment_size=16)
    config["eval"]["umd"] = "none"
    data = tm.prepare_data(config)
    (arc,) = data.splits
    assert arc.name == "ARC" and len(arc.queries) == 3 and len(arc.refs) == 6
    assert arc.known == ["Bottle", "cup"] and arc.candidates.shape == (3, 6)
    assert arc.candidates[0].tolist() == [True, True, True, True, False, False]   # bin 1: objects 1, 2
    assert len(data.train) == 4 and len(data.train_refs) == 2 and data.vocab == ["1", "2"]


@pytest.mark.parametrize("name", tm.CONFIG_NAMES)
def test_every_config_builds_its_model_and_loss(name):
    c = tm.load_config(name)
    model = tm.build_model(c)
    assert model.trunk in ("resnet50", "resnet18", "resnet_tiny")
    assert c["optim"]["name"] in ("sgd", "adam") and c["loss"]["margin"] == 0.2
    segs = tm.shape_segments(("star", "ring"), per_category=3, size=8, seed=0)
    b = tm.MatcherBatches(tm.Data([], segs, None, ["ring", "star"], {}), 2, 2, 0, 0)
    tm.make_loss_fn(model, c, b)            # validates loss.* against the batch layout


def test_config_overrides():
    c = tm.load_config("tiny")
    tm.apply_override(c, "loss.semi_hard=True")
    tm.apply_override(c, "loss.anchors=references")
    assert c["loss"]["semi_hard"] is True and c["loss"]["anchors"] == "references"
    with pytest.raises(ValueError, match="unknown key 'bogus'"):
        tm.apply_override(c, "loss.bogus=1")
    with pytest.raises(ValueError, match="'margin' is not a section of loss"):
        tm.apply_override(c, "loss.margin.x=1")
    with pytest.raises(ValueError, match=r"loss.margin must be a number \(now 0.2\), got 'abc'"):
        tm.apply_override(c, "loss.margin=abc")


@pytest.mark.skipif(not (UMD_I / "dataset").is_dir(), reason=f"UMD_i not found at {UMD_I.resolve()}")
def test_umd_split_on_the_real_crops():
    segs = tm.umd_segments(UMD_I, size=16)
    assert len(segs) == 94 and len(set(segs.categories)) == 16
    s = em.split_umd(segs, seed=0)
    assert len(s.known) == 8 and len(s.queries) + len(s.train) == 94
