"""Training on the real BEAT pair with the tiny preset: outputs, reproducibility, resuming, export."""

import dataclasses
import json
import tomllib

import numpy as np
import pytest
import torch

from ddcccae_core.speech import audio, features
from ddcccae_core.research import export, train
from ddcccae_core.model import runtime
from ddcccae_core.common.errors import ModelFileError
from tests.support import FIXTURES, ROOT

DATA = FIXTURES / "beat_scott"
TINY = ROOT / "presets" / "train" / "tiny.toml"
UNSEEN = FIXTURES / "speech" / "2_scott_0_2_2.wav"


def _configs(**train_overrides):
    model_cfg, train_cfg = train.load_config(TINY)
    return model_cfg, dataclasses.replace(train_cfg, **train_overrides)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    ckpt = train.train(TINY, DATA, out, progress=False, log=lambda m: None)
    return out, ckpt


def test_tiny_preset_trains_all_three_stages_and_writes_its_outputs(tiny_run):
    out, ckpt = tiny_run
    for stage in train.STAGES:
        png = out / f"loss_{stage}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    log = json.loads((out / "train_log.json").read_text())
    assert log["epochs"] == {"dcccae": 3, "regression": 3, "postfilter": 3}
    assert log["train_frames"] + log["valid_frames"] == 1275  # 63.8 s at 20 fps, 25 s held out
    assert log["valid_frames"] == 500
    for stage, losses in log["final_losses"].items():
        assert np.isfinite(losses["train"]) and np.isfinite(losses["valid"]), stage
    state = torch.load(ckpt, weights_only=True)  # plain tensors and types only
    assert state["progress"]["stage"] == "done"


def test_exported_tiny_model_moves_for_speech_it_never_saw(tiny_run, tmp_path):
    _, ckpt = tiny_run
    folder = export.export_model(ckpt, tmp_path / "model")
    model = runtime.load_model(folder)
    samples, sr = audio.load_audio(UNSEEN)
    motion = runtime.generate(model, samples[: 10 * sr], sr)
    assert motion.shape == (features.n_frames(10 * sr, sr), 45, 3) and np.isfinite(motion).all()
    assert motion.std(axis=0).max() > 0.1  # cm: not a frozen pose
    assert model.meta["training"]["data"]["takes"] == ["2_scott_0_1_1"]
    # the training manifest: the seconds trained on, recorded by train (the middle 25 s held out)
    manifest = model.meta["training"]["manifest"]
    assert manifest["takes"] == [{"name": "2_scott_0_1_1", "frames": 1275, "train_s": [[0.0, 19.35], [44.35, 63.75]],
                                  "valid_s": [[19.35, 44.35]]}]
    assert manifest["source"] == "training.data.trained_on"
    assert runtime.trained_seconds(manifest, "2_scott_0_1_1", 9.5, 18.0) == 8.5
    assert runtime.trained_seconds(manifest, "2_scott_0_1_1", 20.0, 30.0) == 0.0


def test_same_config_and_data_give_the_same_weights_and_resume_equals_one_run(tmp_path, monkeypatch):
    configs = _configs(epochs_dcccae=2, epochs_regression=2, epochs_postfilter=2, checkpoint_every=1, select_best=True)
    whole = train.train(configs, DATA, tmp_path / "a", progress=False, log=lambda m: None)
    again = train.train(configs, DATA, tmp_path / "b", progress=False, log=lambda m: None)

    saves = {"n": 0}
    real_save = train.Trainer.save

    def save_then_crash(self):
        path = real_save(self)
        saves["n"] += 1
        if saves["n"] == 3:  # mid-way through the regression stage
            raise KeyboardInterrupt
        return path

    monkeypatch.setattr(train.Trainer, "save", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        train.train(configs, DATA, tmp_path / "c", progress=False, log=lambda m: None)
    monkeypatch.setattr(train.Trainer, "save", real_save)
    assert torch.load(tmp_path / "c" / train.CHECKPOINT, weights_only=True)["progress"]["stage"] == "regression"
    resumed = train.train(configs, DATA, tmp_path / "c", progress=False, log=lambda m: None)

    done = torch.load(whole, weights_only=True)
    for stage in train.STAGES:  # select_best: each stage ends on its best validation epoch
        assert done["final_losses"][stage]["valid"] == min(row[2] for row in done["history"][stage])
    ref = done["state"]
    for other in (again, resumed):
        state = torch.load(other, weights_only=True)["state"]
        assert state.keys() == ref.keys()
        assert all(torch.equal(state[k], ref[k]) for k in ref)


def test_resume_refuses_a_checkpoint_of_another_config(tmp_path):
    configs = _configs(epochs_dcccae=1, epochs_regression=1, epochs_postfilter=1)
    train.train(configs, DATA, tmp_path, progress=False, log=lambda m: None)
    other = _configs(epochs_dcccae=1, epochs_regression=1, epochs_postfilter=1, lr=1e-3)
    with pytest.raises(ModelFileError, match="another configuration"):
        train.train(other, DATA, tmp_path, progress=False, log=lambda m: None)


@pytest.mark.parametrize("system", ["mfcc", "dcccae"])
def test_baseline_systems_train_with_the_same_code(tmp_path, system):
    configs = _configs(epochs_dcccae=1, epochs_regression=1, epochs_postfilter=1)
    ckpt = train.train(configs, DATA, tmp_path, system=system, progress=False, log=lambda m: None)
    model = runtime.load_model(export.export_model(ckpt, tmp_path / "model"))
    assert model.system == system
    assert model.speech_kind == ("mfcc" if system == "mfcc" else "wave")
    assert ("speech_encoder" in model.nets) == (system == "dcccae")


def test_bad_presets_raise_one_error_naming_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\nsystem = 'd-dcccae'\nwidth = 5\n")
    with pytest.raises(ModelFileError, match=r"bad\.toml.*unknown model setting 'width'"):
        train.load_config(bad)
    bad.write_text("[train]\nepochs = [")
    with pytest.raises(ModelFileError, match=r"bad\.toml: not valid TOML"):
        train.load_config(bad)
    bad.write_text("[train]\nlearning_rate = 0.1\n")
    with pytest.raises(ModelFileError, match="learning_rate"):
        train.load_config(bad)


def test_every_bundled_preset_parses():
    presets = sorted((ROOT / "presets" / "train").glob("*.toml"))
    assert TINY in presets
    for path in presets:
        tomllib.loads(path.read_text())
        model_cfg, _ = train.load_config(path)
        assert model_cfg.system in ("mfcc", "dcccae", "d-dcccae")


def test_command_line_export_generate_evaluate(tiny_run, tmp_path, capsys):
    from ddcccae_core import cli

    _, ckpt = tiny_run
    model_dir = tmp_path / "model"
    assert cli.main(["export", str(ckpt), "--out", str(model_dir)]) == 0
    npy = tmp_path / "out.npy"
    assert cli.main(["generate", str(UNSEEN), "--model", str(model_dir), "-o", str(npy)]) == 0
    motion = np.load(npy, allow_pickle=False)
    assert motion.ndim == 3 and motion.shape[1:] == (45, 3) and np.isfinite(motion).all()
    bvh_path = tmp_path / "out.bvh"
    assert cli.main(["generate", str(UNSEEN), "--model", str(model_dir), "-o", str(bvh_path)]) == 0
    text = bvh_path.read_text()
    assert text.startswith("HIERARCHY") and f"Frames: {len(motion)}" in text and "Frame Time: 0.05" in text

    # the FGD / BC path has its own tests (test_field_measures.py); L1div keeps this one quick
    assert cli.main(["evaluate", "--model", str(model_dir), "--data", str(DATA), "--out", str(tmp_path / "eval"),
                     "--quiet", "--measures", "l1div"]) == 0
    printed = capsys.readouterr().out
    assert "| M_D-DCCCAE | 7to7 |" in printed and "| mean pose |" in printed and "f(X) : g(Y)" in printed
    rows = (tmp_path / "eval" / "evaluation.csv").read_text().splitlines()
    assert rows[0].startswith("label,kind,train_mse,train_cca,valid_mse,valid_cca") and len(rows) == 7
    assert [r.split(",")[1] for r in rows[1:]] == ["model", "matched", "random", "loop", "mean", "natural"]
    assert [r.split(",")[0] for r in rows[1:]] == ["M_D-DCCCAE", "matched (M_D-DCCCAE)", "random library",
                                                   "library loop", "mean pose", "natural motion"]


def test_command_line_errors_are_one_line(tmp_path, capsys):
    from ddcccae_core import cli

    assert cli.main(["generate", str(UNSEEN), "--model", str(tmp_path), "-o", str(tmp_path / "x.npy")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "model.json" in err and err.count("\n") == 1
    assert cli.main(["export", str(tmp_path / "none.pt"), "--out", str(tmp_path / "m")]) == 2
    assert "checkpoint missing" in capsys.readouterr().err


def test_trained_embedding_becomes_a_table1_row(tiny_run, tmp_path):
    from ddcccae_core.research import analysis, dataset, evaluate

    _, ckpt = tiny_run
    model = runtime.load_model(export.export_model(ckpt, tmp_path / "model"))
    (stream,) = evaluate.analysis_streams(model)
    assert (stream.label, stream.width, stream.kind) == ("D-DCCCAE f(X)", 7, "wave")
    takes = dataset.load_corpus(DATA, kind="wave")
    train_parts, valid_parts = dataset.split_validation(takes)
    emb = stream.fn(valid_parts[0])
    assert emb.shape == (valid_parts[0].n_frames, 8) and np.isfinite(emb).all()
    motion_std = features.Standardiser.fit(np.concatenate([t.motion.reshape(t.n_frames, -1) for t in train_parts]))
    (row,) = analysis.correlation_table({"wave": train_parts}, {"wave": valid_parts}, [stream], motion_std)
    assert 0.0 < row.train <= 1.0 and 0.0 < row.valid <= 1.0


def test_a_corpus_too_short_for_a_validation_part_still_trains(tmp_path):
    from ddcccae_core.research import dataset

    take = dataset.load_corpus(DATA, kind="wave")[0]
    short = take.part(0, 600, "first-30s")  # < 2 x 25 s: stays whole in training, nothing held out
    train_parts, valid_parts = dataset.split_validation([short])
    assert valid_parts == []
    model_cfg, train_cfg = _configs(epochs_dcccae=1, epochs_regression=1, epochs_postfilter=1, select_best=True)
    trainer = train.Trainer(model_cfg, train_cfg, train_parts, valid_parts, tmp_path, progress=False,
                            log=lambda m: None)
    ckpt = torch.load(trainer.run(), weights_only=True)
    assert ckpt["progress"]["stage"] == "done"
    assert all(np.isnan(v["valid"]) and np.isfinite(v["train"]) for v in ckpt["final_losses"].values())


def test_paper_preset_trains_from_the_genea_2020_release_layout(tmp_path):
    """The paper's setup unchanged but for the epochs (1 per stage): batch 4096, 2 threads,
    the GENEA 2020 release's folders (two takes, test audio without motion alongside)."""
    import os

    root = tmp_path / "GENEA_Challenge_2020_data_release"
    for i in (1, 2):
        for kind, ext in (("Audio", "wav"), ("Motion", "bvh")):
            (root / "Training_data" / kind).mkdir(parents=True, exist_ok=True)
            os.symlink(DATA / f"2_scott_0_1_1.{ext}", root / "Training_data" / kind / f"Recording_00{i}.{ext}")
    (root / "Test_data" / "Audio").mkdir(parents=True)
    os.symlink(UNSEEN, root / "Test_data" / "Audio" / "TestSeq001.wav")
    model_cfg, train_cfg = train.load_config(ROOT / "presets" / "train" / "paper.toml")
    assert train_cfg.batch_size == 4096 and train_cfg.epochs_dcccae == 500 and not train_cfg.mirror
    configs = (model_cfg, dataclasses.replace(train_cfg, epochs_dcccae=1, epochs_regression=1, epochs_postfilter=1))
    with pytest.warns(UserWarning, match="TestSeq001.wav"):  # test audio: no motion to pair with
        ckpt = train.train(configs, root, tmp_path / "run", progress=False, log=lambda m: None)
    log = json.loads((tmp_path / "run" / "train_log.json").read_text())
    assert log["data"]["takes"] == ["Recording_001", "Recording_002"]
    assert log["valid_frames"] == 2 * 500 and log["train_frames"] == 2 * 775
    assert all(np.isfinite(v["train"]) for v in log["final_losses"].values())
    model = runtime.load_model(export.export_model(ckpt, tmp_path / "model"))
    samples, sr = audio.load_audio(UNSEEN)
    motion = runtime.generate(model, samples[: 3 * sr], sr)
    assert motion.shape[1:] == (45, 3) and np.isfinite(motion).all()


def test_the_training_manifest_of_a_model_exported_before_it_existed_is_derived_the_same():
    from ddcccae_core.research import dataset

    take = dataset.load_corpus(DATA, kind="mfcc")[0]
    parts, held_out = dataset.split_take(take, 25.0)
    train_ranges, valid_ranges = runtime.split_ranges(take.n_frames, 25.0)
    assert train_ranges == [[p.start, p.start + p.n_frames] for p in parts]     # the dataset's split
    assert valid_ranges == [[held_out.start, held_out.start + held_out.n_frames]]
    meta = runtime.read_model_json(ROOT / "ddcccae_core" / "models" / "default")
    recorded = meta["training"]["manifest"]                     # the bundled model: written at export
    old = json.loads(json.dumps(meta))
    del old["training"]["manifest"]
    derived = runtime.training_manifest(old)                    # from takes, frame counts, validation_seconds
    assert derived["takes"] == recorded["takes"] == [train._trained_on(take, 25.0)]
    # several takes without ranges: each counts as trained on whole
    old["training"]["data"]["takes"] = ["a", "b"]
    assert runtime.trained_seconds(runtime.training_manifest(old), "b", 3.0, 5.0) == 2.0


@pytest.mark.parametrize("size, offset, stride", [(7, 3, 1), (30, 0, 1), (30, 0, 5), (30, 0, 10)])
def test_window_index_gives_the_windows_of_each_take_for_any_rows(size, offset, stride):
    """WindowIndex computes the rows asked for; the reference holds them all: for the speech
    windows features.stack_context's edge padding, for the post-filter's stretches every
    ``stride`` frames (at least one per take, padded at the end) the rows written out."""
    takes, first = [], 0
    for i, n in enumerate([1, 12, 29, 30, 31, 200]):  # takes shorter and longer than a stretch
        takes.append((f"t{i}", first, n))
        first += n
    index = train.WindowIndex(takes, size, offset, stride)
    reference = []
    for _, a, n in takes:
        if offset:
            reference.append(features.stack_context(np.arange(n)[:, None], offset)[:, :, 0] + a)
        else:
            starts = np.arange(0, max(1, n - size + stride), stride)
            reference.append(np.minimum(starts[:, None] + np.arange(size), n - 1) + a)
    reference = np.concatenate(reference)
    assert len(index) == len(reference) and index.shape == reference.shape
    assert np.array_equal(index[torch.arange(len(index))].numpy(), reference)
    rows = torch.from_numpy(np.random.default_rng(0).permutation(len(index))[:50])
    got = index[rows]
    assert got.dtype == torch.int64 and np.array_equal(got.numpy(), reference[rows.numpy()])
