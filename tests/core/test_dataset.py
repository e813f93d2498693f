"""Corpus pairing, take loading, the paper's validation split and mirroring, on the real BEAT take."""

import os
import shutil
import warnings

import numpy as np
import pytest

from ddcccae_core.research import dataset
from ddcccae_core.motion import skeleton
from ddcccae_core.common.errors import DatasetError, GestureError
from tests.support import FIXTURES

BEAT = FIXTURES / "beat_scott"
WAV = BEAT / "2_scott_0_1_1.wav"
BVH = BEAT / "2_scott_0_1_1.bvh"


def _link(src, dst):
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(src, dst)


@pytest.fixture(scope="module")
def beat_take():
    return dataset.load_take(dataset.Pair("2_scott_0_1_1", WAV, BVH), kind="mfcc")


# --------------------------------------------------------------------------- pairing

def test_genea_2020_release_layout(tmp_path):
    root = tmp_path / "GENEA_Challenge_2020_data_release"
    for i in (1, 2):
        _link(WAV, root / "Training_data" / "Audio" / f"Recording_00{i}.wav")
        _link(BVH, root / "Training_data" / "Motion" / f"Recording_00{i}.bvh")
    (root / "Training_data" / "Transcripts").mkdir()
    (root / "Training_data" / "Transcripts" / "Recording_001.json").write_text("{}")
    _link(WAV, root / "Test_data" / "Audio" / "TestSeq001.wav")        # test audio has no motion
    notes = []
    pairs = dataset.find_pairs(root, report=notes.append)
    assert [p.name for p in pairs] == ["Recording_001", "Recording_002"]
    assert pairs[0].audio == root / "Training_data" / "Audio" / "Recording_001.wav"
    assert pairs[0].motion == root / "Training_data" / "Motion" / "Recording_001.bvh"
    assert len(notes) == 1 and "1 file(s) without a partner" in notes[0]
    assert "TestSeq001.wav" in notes[0]


def test_audio_and_motion_folders_at_the_top_and_flat_beat_folders(tmp_path):
    _link(WAV, tmp_path / "top" / "Audio" / "take.wav")
    _link(BVH, tmp_path / "top" / "Motion" / "take.bvh")
    assert [p.name for p in dataset.find_pairs(tmp_path / "top")] == ["take"]
    # BEAT / ZEGGS: WAV beside BVH, one folder per speaker, any depth
    _link(WAV, tmp_path / "beat" / "english" / "2" / "2_scott_0_1_1.wav")
    _link(BVH, tmp_path / "beat" / "english" / "2" / "2_scott_0_1_1.bvh")
    _link(WAV, tmp_path / "beat" / "english" / "4" / "4_lawrence_0_1_1.wav")
    _link(BVH, tmp_path / "beat" / "english" / "4" / "4_lawrence_0_1_1.bvh")
    (tmp_path / "beat" / "english" / "2" / "2_scott_0_1_1.TextGrid").write_text("")
    assert [p.name for p in dataset.find_pairs(tmp_path / "beat")] == ["2_scott_0_1_1", "4_lawrence_0_1_1"]
    # the fixture folder itself is a corpus
    assert [p.name for p in dataset.find_pairs(BEAT)] == ["2_scott_0_1_1"]


def test_symlinked_folders_are_followed_once(tmp_path):
    store = tmp_path / "store" / "Training_data"
    _link(WAV, store / "Audio" / "Recording_001.wav")
    _link(BVH, store / "Motion" / "Recording_001.bvh")
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    os.symlink(store, corpus / "Training_data")              # the data lives on another disk
    os.symlink(corpus, store / "Audio" / "back")              # and a cycle must not loop
    pairs = dataset.find_pairs(corpus)
    assert [p.name for p in pairs] == ["Recording_001"]
    assert pairs[0].audio == corpus / "Training_data" / "Audio" / "Recording_001.wav"


def test_same_stem_in_different_folders_stays_apart(tmp_path):
    for speaker in ("a", "b"):
        _link(WAV, tmp_path / speaker / "take.wav")
        _link(BVH, tmp_path / speaker / "take.bvh")
    pairs = dataset.find_pairs(tmp_path)
    assert [p.name for p in pairs] == ["a/take", "b/take"]
    assert all(p.audio.parent == p.motion.parent for p in pairs)


def test_no_pairs_is_one_dataset_error_naming_the_folder(tmp_path):
    with pytest.raises(DatasetError) as err:
        dataset.find_pairs(tmp_path)
    assert str(tmp_path) in str(err.value) and "no audio" in str(err.value)
    _link(WAV, tmp_path / "Audio" / "x.wav")
    _link(BVH, tmp_path / "Motion" / "y.bvh")
    with pytest.raises(DatasetError, match="1 audio and 1 BVH files, none with a partner"):
        dataset.find_pairs(tmp_path)
    with pytest.raises(DatasetError, match="not found"):
        dataset.find_pairs(tmp_path / "missing")


def test_two_files_for_one_take_is_an_error(tmp_path):
    _link(WAV, tmp_path / "take.wav")
    shutil.copy(WAV, tmp_path / "take.flac")   # content does not matter: pairing only
    _link(BVH, tmp_path / "take.bvh")
    with pytest.raises(DatasetError, match="two files for take 'take'"):
        dataset.find_pairs(tmp_path)


def test_unpaired_files_warn_by_default(tmp_path):
    _link(WAV, tmp_path / "take.wav")
    _link(BVH, tmp_path / "take.bvh")
    _link(BVH, tmp_path / "extra.bvh")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dataset.find_pairs(tmp_path)
    assert any("extra.bvh" in str(w.message) for w in caught)


# --------------------------------------------------------------------------- loading

def test_load_take_aligns_speech_and_motion_at_20_fps(beat_take):
    t = beat_take
    assert t.speech.dtype == np.float32 and t.motion.dtype == np.float32
    assert t.speech.shape[1] == 39 and t.motion.shape[1:] == (45, 3)
    assert t.speech.shape[0] == t.motion.shape[0] == t.n_frames
    # 63.8 s of capture (957 frames at 15 fps) and 64.1 s of audio: the capture is the shorter
    assert t.n_frames == 1275 and t.seconds == pytest.approx(63.75)
    assert np.isfinite(t.speech).all() and np.isfinite(t.motion).all()
    # the hands move (cm): a user would check the motion is not frozen
    hand = skeleton.JOINT_INDEX["RightHand"]
    assert np.ptp(t.motion[:, hand], axis=0).max() > 5.0


def test_load_take_waveform_kind():
    t = dataset.load_take(dataset.Pair("x", WAV, BVH), kind="wave")
    assert t.speech.shape == (1275, 500) and t.kind == "wave"
    with pytest.raises(DatasetError, match="unknown speech feature kind 'spectrogram'"):
        dataset.load_take(dataset.Pair("x", WAV, BVH), kind="spectrogram")


def test_load_take_names_the_bad_file(tmp_path):
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n")
    with pytest.raises(GestureError) as err:
        dataset.load_take(dataset.Pair("broken", WAV, bad))
    assert "broken.bvh" in str(err.value)
    with pytest.raises(GestureError) as err:
        dataset.load_take(dataset.Pair("gone", tmp_path / "gone.wav", BVH))
    assert "gone.wav" in str(err.value)


def test_audio_and_motion_of_different_lengths_are_trimmed_and_reported(tmp_path):
    # the capture cut to its first 30 s (450 frames at 15 fps) against the whole 64 s of audio
    from dataclasses import replace
    from ddcccae_core.motion import bvh
    full = bvh.read_bvh(BVH)
    short = tmp_path / "short.bvh"
    bvh.write_bvh(short, replace(full, motion=full.motion[:450]))
    notes = []
    take = dataset.load_take(dataset.Pair("short", WAV, short), report=notes.append)
    assert take.n_frames == 599                       # floor((450 - 1) * 20 / 15) + 1
    assert take.speech.shape == (599, 39)
    assert len(notes) == 1 and "speech is 64.0 s but motion 29.9 s" in notes[0]


def test_load_corpus_with_progress(tmp_path, capsys):
    for i in (1, 2):
        _link(WAV, tmp_path / "Audio" / f"Recording_00{i}.wav")
        _link(BVH, tmp_path / "Motion" / f"Recording_00{i}.bvh")
    takes = dataset.load_corpus(tmp_path, kind="mfcc", progress=True)
    assert [t.name for t in takes] == ["Recording_001", "Recording_002"]
    assert "loading mfcc" in capsys.readouterr().err


# --------------------------------------------------------------------------- split and mirror

def test_validation_is_25_s_from_the_middle(beat_take):
    train, valid = dataset.split_validation([beat_take])
    assert [t.name for t in valid] == ["2_scott_0_1_1/valid"]
    v = valid[0]
    assert v.n_frames == 500 and v.seconds == 25.0
    assert [t.name for t in train] == ["2_scott_0_1_1/train-a", "2_scott_0_1_1/train-b"]
    a, b = train
    # contiguous, disjoint, covering the whole take, the validation part centred
    assert (a.start, a.start + a.n_frames) == (0, v.start)
    assert (v.start + v.n_frames, b.start + b.n_frames) == (b.start, beat_take.n_frames)
    assert abs(a.n_frames - b.n_frames) <= 1
    np.testing.assert_array_equal(v.motion, beat_take.motion[v.start:v.start + 500])
    np.testing.assert_array_equal(b.speech, beat_take.speech[b.start:])


def test_takes_shorter_than_twice_the_validation_stay_in_training(beat_take):
    short = beat_take.part(0, 900, "first45s")       # 45 s < 2 x 25 s
    train, valid = dataset.split_validation([short, beat_take])
    assert valid[0].name == "2_scott_0_1_1/valid" and len(valid) == 1
    assert train[0] is short
    with pytest.raises(DatasetError, match="positive"):
        dataset.split_validation([beat_take], seconds=0)


def test_mirroring_swaps_sides_in_training_only(beat_take):
    train, valid = dataset.split_validation([beat_take], mirror=True)
    assert [t.name for t in train] == ["2_scott_0_1_1/train-a", "2_scott_0_1_1/train-b",
                                       "2_scott_0_1_1/train-a~mirror", "2_scott_0_1_1/train-b~mirror"]
    assert len(valid) == 1 and "mirror" not in valid[0].name
    orig, mirrored = train[0], train[2]
    r, l = skeleton.JOINT_INDEX["RightHand"], skeleton.JOINT_INDEX["LeftHand"]
    np.testing.assert_allclose(mirrored.motion[:, l, 0], -orig.motion[:, r, 0])
    np.testing.assert_allclose(mirrored.motion[:, l, 1:], orig.motion[:, r, 1:])
    assert mirrored.speech is orig.speech
    np.testing.assert_allclose(dataset.mirror_take(mirrored).motion, orig.motion)
