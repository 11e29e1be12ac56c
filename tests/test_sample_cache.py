"""jaxtog.data.sample_cache: the decoded samples are the reader's, bit for bit; unreadable
samples stay counted skips; the reader's report is unchanged; train.loop's training_source
removes its folder however the block ends."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from jaxtog.configs import ConfigError
from jaxtog.data.io import DatasetError
from jaxtog.data.ocid import OCIDGrasp
from jaxtog.data.pipeline import ExampleConfig, GSMRBatches, Prefetcher
from jaxtog.data import sample_cache
from jaxtog.data.sample_cache import DecodedSamples, decoded_samples
from train import loop

sys.path.insert(0, str(Path(__file__).parent))
from test_data_pipeline import write_toy_ocid  # noqa: E402

FIELDS = ("image", "boxes", "category_ids", "grasps", "grasp_valid", "masks", "depth", "affordance_masks")


def _same_sample(a, b) -> None:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert (x is None) == (y is None), f
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), f
    assert a.category_names == b.category_names
    assert a.meta.keys() == b.meta.keys()
    for k in a.meta:
        assert np.array_equal(a.meta[k], b.meta[k]), k


@pytest.fixture()
def toy(tmp_path):
    root = write_toy_ocid(tmp_path / "ds", scenes=5, k=3)
    (root / "seq3" / "rgb" / "img3.png").write_bytes(b"not a png")        # one unreadable image
    return root


@pytest.mark.parametrize("workers", [0, 2])
def test_decoded_samples_are_the_readers_and_errors_stay_errors(toy, tmp_path, workers, monkeypatch):
    monkeypatch.setattr(sample_cache, "IMAGES_PER_PROCESS", 2)         # 5 images: 2 processes
    plain = OCIDGrasp(toy, "training_0", load_depth=False)
    cached_reader = OCIDGrasp(toy, "training_0", load_depth=False)
    cache = decoded_samples(cached_reader, tmp_path / "dec", workers=workers, log=None)
    assert cache.num_parts == max(1, workers)
    assert len(cache) == len(plain) == 5
    for i in range(len(plain)):
        if i == 3:
            with pytest.raises(DatasetError) as want:
                plain[i]
            with pytest.raises(DatasetError) as got:
                cache[i]
            assert str(got.value) == str(want.value) and "img3.png" in str(got.value)
            continue
        _same_sample(plain[i], cache[i])
        assert cache[i].masks.any(axis=(1, 2)).all()          # not vacuous: real masks came back
    _same_sample(plain[-1], cache[-1])
    with pytest.raises(IndexError, match="outside a decoded cache of 5"):
        cache[5]
    # the build read every item once, so the report is that of a reader that read them all
    assert cache.report() == plain.report().replace(str(plain.root), str(cached_reader.root))
    assert "4/5 items read" in cache.report()


def test_small_sets_are_read_in_this_process(toy, tmp_path):
    cache = decoded_samples(OCIDGrasp(toy, "training_0", load_depth=False), tmp_path / "dec", workers=14, log=None)
    assert cache.num_parts == 1                     # 5 images: no process would pay for its start


def test_batches_from_the_cache_are_identical_also_in_worker_processes(toy, tmp_path):
    cfg = ExampleConfig(image_size=(64, 80), target_size=16)
    cache = decoded_samples(OCIDGrasp(toy, "training_0", load_depth=False), tmp_path / "dec", log=None)
    a = GSMRBatches(OCIDGrasp(toy, "training_0", load_depth=False), 2, cfg, seed=1)
    b = GSMRBatches(cache, 2, cfg, seed=1)
    with Prefetcher(b, workers=2, mode="process", depth=2) as pf:      # the cache pickles, re-opens
        got = [next(pf) for _ in range(4)]
    for k, batch, skips in got:
        want, want_skips = a.batch(k)
        assert skips == want_skips
        for name in want:
            assert np.array_equal(batch[name], want[name]), (k, name)
    assert DecodedSamples(tmp_path / "dec").report().startswith("decoded cache")


def test_training_source_is_the_reader_or_a_cache_removed_afterwards(toy, tmp_path):
    reader = OCIDGrasp(toy, "training_0", load_depth=False)
    with loop.training_source(reader, tmp_path / "wd", {"decode_cache": False}) as src:
        assert src is reader
    with pytest.raises(RuntimeError, match="stop"):
        with loop.training_source(reader, tmp_path / "wd", {"decode_cache": True, "workers": 0}) as src:
            assert isinstance(src, DecodedSamples) and src.folder.is_dir()
            _same_sample(src[0], reader[0])
            raise RuntimeError("stop")
    assert not src.folder.exists() and (tmp_path / "wd").is_dir()
    with pytest.raises(ConfigError, match="train.decode_cache must be true or false"):
        loop.check_train_config({"train": {"steps": 1, "batch_size": 1, "decode_cache": "yes"}})


def test_a_stale_format_is_refused(toy, tmp_path):
    decoded_samples(OCIDGrasp(toy, "training_0", load_depth=False), tmp_path / "dec", log=None)
    table = dict(np.load(tmp_path / "dec" / "index.npz"))
    table["version"] = np.int64(99)
    np.savez(tmp_path / "dec" / "index.npz", **table)
    with pytest.raises(ValueError, match="format 99.*delete the folder"):
        DecodedSamples(tmp_path / "dec")


def test_records_keep_empty_mask_stacks_and_affordance_masks():
    from jaxtog.data.sample_cache import pack_sample, unpack_record
    from jaxtog.data.schema import Sample
    rng = np.random.default_rng(0)
    aff = rng.random((3, 7, 9)) < 0.5                       # 63 pixels: not a multiple of 8
    s = Sample(image=rng.integers(0, 255, (7, 9, 3), dtype=np.uint8), boxes=np.zeros((0, 4), np.float32),
               category_ids=np.zeros(0, np.int32), category_names=[], grasps=np.zeros((0, 0, 5), np.float32),
               grasp_valid=np.zeros((0, 0), bool), masks=np.zeros((0, 7, 9), bool), affordance_masks=aff,
               depth=rng.random((7, 9)).astype(np.float32), meta={"path": "x.png"})
    _same_sample(unpack_record(pack_sample(s), "here"), s)
