"""The corpus's features once: a cache keyed by content, filled in parallel, read memory-mapped."""

import shutil

import numpy as np
import pytest
import torch

from ddcccae_core.research import dataset, feature_cache, train
from ddcccae_core.common.errors import DatasetError
from tests.support import FIXTURES, ROOT

DATA = FIXTURES / "beat_scott"
TINY = ROOT / "presets" / "train" / "tiny.toml"


def _corpus(folder, names):
    folder.mkdir()
    for name in names:
        for ext in (".wav", ".bvh"):
            shutil.copy(DATA / f"2_scott_0_1_1{ext}", folder / f"{name}{ext}")
    return folder


def test_the_cache_holds_what_load_corpus_computes_and_is_read_back_mapped(tmp_path, monkeypatch):
    corpus = _corpus(tmp_path / "c", ["a", "b"])
    direct = dataset.load_corpus(corpus, kind="wave")
    cached = feature_cache.load_corpus(corpus, kind="wave", cache=tmp_path / "cache", jobs=2)
    assert [t.name for t in cached] == [t.name for t in direct] == ["a", "b"]
    for a, b in zip(direct, cached):
        for field in ("speech", "motion", "voice", "energy"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), field
            assert getattr(a, field).dtype == getattr(b, field).dtype
        assert isinstance(b.speech, np.memmap) and not b.speech.flags.writeable
    # the same bytes under two names: one entry
    entries = [p for p in (tmp_path / "cache").iterdir()]
    assert len(entries) == 1 and not any(p.name.startswith(".tmp") for p in entries)

    # a second run reads, never computes
    def no_compute(*a, **k):
        raise AssertionError("computed again")

    monkeypatch.setattr(dataset, "load_take", no_compute)
    again = feature_cache.load_corpus(corpus, kind="wave", cache=tmp_path / "cache")
    assert np.array_equal(again[0].speech, direct[0].speech)


def test_mirror_images_come_mapped_from_the_cache_and_equal_the_computed_ones(tmp_path):
    """Training with ``mirror = true`` on a cached corpus reads the mirror images from the cache
    (pages shared by the ranks of a node), bit for bit what mirror_positions computes."""
    corpus = _corpus(tmp_path / "c", ["a"])
    direct = dataset.split_validation(dataset.load_corpus(corpus, kind="wave"), mirror=True)
    cached = dataset.split_validation(feature_cache.load_corpus(corpus, kind="wave", cache=tmp_path / "cache"),
                                      mirror=True)
    names = [t.name for t in cached[0]]
    assert names == [t.name for t in direct[0]] and sum(n.endswith("~mirror") for n in names) == 2
    for a, b in zip(direct[0], cached[0]):
        assert np.array_equal(a.motion, b.motion) and a.motion.dtype == b.motion.dtype == np.float32, a.name
        assert np.array_equal(a.speech, b.speech), a.name
    for t in cached[0]:
        assert isinstance(t.motion.base if t.motion.base is not None else t.motion, np.memmap), t.name
    # the image of the image is the take itself
    image = dataset.mirror_take(cached[0][0])
    assert np.array_equal(dataset.mirror_take(image).motion, cached[0][0].motion)


def test_the_key_follows_the_content_not_the_name(tmp_path):
    corpus = _corpus(tmp_path / "c", ["a"])
    pair = dataset.find_pairs(corpus)[0]
    k = feature_cache.key(pair, "wave")
    moved = _corpus(tmp_path / "elsewhere", ["renamed"])
    assert feature_cache.key(dataset.find_pairs(moved)[0], "wave") == k
    assert feature_cache.key(pair, "mfcc") != k
    bvh = corpus / "a.bvh"
    text = bvh.read_text().splitlines()
    text[-1] = " ".join(f"{float(v) + 0.5:.6f}" for v in text[-1].split())  # one frame's values
    bvh.write_text("\n".join(text) + "\n")
    assert feature_cache.key(dataset.find_pairs(corpus)[0], "wave") != k


def test_training_through_the_cache_trains_the_same_model(tmp_path):
    plain = torch.load(train.train(TINY, DATA, tmp_path / "plain", progress=False, log=lambda m: None),
                       weights_only=True)
    cached = torch.load(train.train(TINY, DATA, tmp_path / "cached", progress=False, log=lambda m: None,
                                    cache=tmp_path / "cache"), weights_only=True)
    for k in plain["state"]:
        assert torch.equal(plain["state"][k], cached["state"][k]), k


def test_a_cache_that_cannot_be_written_is_one_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(DatasetError, match="--cache .*cannot create the folder"):
        feature_cache.load_corpus(DATA, kind="wave", cache=blocker / "cache")


def _scratch(cache):
    return sorted(p.name for p in cache.glob("run-*"))


@pytest.mark.parametrize("fails", ["speech.npy", ".tmp-targets-speech.npy", ".tmp-predictions-train.npy"])
def test_a_full_disk_under_the_cache_is_one_error_and_leaves_nothing_half_written(tmp_path, monkeypatch, fails):
    """The standardised streams (written by rank 0 before training) or a stage's derived arrays
    (run scratch, at stage 1's or stage 3's start) meet a full disk: one DatasetError line, no
    partly written file under a name a later run reads, and the same command again trains the
    model of a run that never failed."""
    import errno
    import os

    cache = tmp_path / "cache"
    plain = torch.load(train.train(TINY, DATA, tmp_path / "plain", progress=False, log=lambda m: None),
                       weights_only=True)
    reserve = os.posix_fallocate

    def full(fd, offset, length):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(fails):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return reserve(fd, offset, length)

    monkeypatch.setattr(os, "posix_fallocate", full)
    out = tmp_path / "run"
    with pytest.raises(DatasetError) as err:
        train.train(TINY, DATA, out, progress=False, log=lambda m: None, cache=cache)
    message = str(err.value)
    assert "\n" not in message and f"cache folder {cache}" in message and "No space left on device" in message
    assert "--cache" in message
    # nothing partly written remains under a name that is read: no streams entry without its
    # "done" mark, no temporary streams folder, no scratch array
    assert not list(cache.glob(".tmp-*"))
    for entry in cache.glob("streams-*"):
        assert (entry / "done").is_file()
    assert not [p for p in cache.glob("run-*/*")]
    if fails.startswith(".tmp-predictions"):  # stage 3: the checkpoint after stage 2 is whole
        assert torch.load(out / train.CHECKPOINT, weights_only=True)["progress"]["stage"] == "postfilter"
    monkeypatch.setattr(os, "posix_fallocate", reserve)
    again = torch.load(train.train(TINY, DATA, out, progress=False, log=lambda m: None, cache=cache),
                       weights_only=True)
    for k in plain["state"]:
        assert torch.equal(plain["state"][k], again["state"][k]), k
    assert _scratch(cache) == []  # the run's scratch is removed when it ends


def test_a_cache_folder_that_cannot_hold_the_training_arrays_is_one_error(tmp_path):
    from ddcccae_core.research import dataset

    model_cfg, train_cfg = train.load_config(TINY)
    parts, valid = dataset.split_validation(dataset.load_corpus(DATA, kind="wave"), train_cfg.validation_seconds)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(DatasetError, match=f"cache folder {blocker}/cache: cannot write the training arrays "
                                           r"\(Not a directory\)"):
        train.Trainer(model_cfg, train_cfg, parts, valid, tmp_path / "o", progress=False, log=lambda m: None,
                      streams_dir=blocker / "cache")
