"""The numpy runtime: equal to the torch forward, chunked, cancellable, and strict about its files."""

import copy
import json

import numpy as np
import pytest
import torch

from ddcccae_core.speech import audio, features
from ddcccae_core.research import export
from ddcccae_core.model import runtime
from ddcccae_core.common.errors import AudioError, FeatureError, GestureError, ModelFileError
from ddcccae_core.research.model import AutoencoderConfig, GestureModel, ModelConfig, PostFilterConfig, predict_sequence
from tests.rounding import U32, gamma
from tests.support import FIXTURES

WAV = FIXTURES / "beat_scott" / "2_scott_0_1_1.wav"
SMALL = dict(speech_ae=AutoencoderConfig(hidden=(64,), embed=16), motion_ae=AutoencoderConfig(hidden=(64,), embed=16),
             postfilter=PostFilterConfig(hidden=(96,), embed=24, hop=10))


@pytest.fixture(scope="module")
def speech():
    samples, sr = audio.load_audio(WAV)
    return samples[: 12 * sr], sr  # 12 s of real speech


def _export(tmp, system, speech, seed=0, residual=False):
    """A randomly initialised model of `system`, standardised with real statistics, exported."""
    kind = "mfcc" if system == "mfcc" else "wave"
    torch.manual_seed(seed)
    small = dict(SMALL, postfilter=PostFilterConfig(hidden=(96,), embed=24, hop=10, residual=residual))
    net = GestureModel(ModelConfig(system=system, speech_kind=kind, **small))
    if residual:  # a trained residual post-filter is not zero: perturb its last layer
        with torch.no_grad():
            net.postfilter.decoder.layers[-1].weight.normal_(0, 0.05)
    samples, sr = speech
    feats = features.mfcc(samples, sr) if kind == "mfcc" else features.waveform_frames(samples, sr)
    rng = np.random.default_rng(seed)
    s_norm = features.Standardiser.fit(feats)
    m_norm = features.Standardiser(mean=rng.uniform(-40, 40, 135), std=rng.uniform(0.5, 25, 135))  # cm-like
    ckpt = {"normalisation": {"speech": s_norm.to_dict(), "motion": m_norm.to_dict()},
            "config": {"model": net.config.to_dict()}}
    out = export.write_model(net, ckpt, tmp / system)
    return net, out, feats, s_norm, m_norm


def _rounding_tolerance(net, feats, s_norm, m_norm):
    """Per-element bound (cm, ``(T, 45, 3)``) on |a float32 run of the whole chain - exact|, any summation order.

    Every output passes at most n float32 roundings: the reductions of each layer of the
    chain (7·Dx wide first), the 7-window and post-filter overlap-adds, a few element-wise
    steps per layer. gamma(n) (tests/rounding.py) times the Σ|terms| of the two output
    layers (the frame stage's, whose error the residual post-filter passes on unchanged, and
    the post-filter's), in standardised units, times the motion std; then the float32
    x·std + mean (two roundings). Errors made inside a stage reach its output through tanh
    (slope <= 1) and weight rows of norm < 1, so they are no larger than what it rounds last.
    Measured on every BLAS path tried (MKL default, 1 thread, MKL_CBWR=COMPATIBLE/AVX,
    OpenBLAS SkylakeX/Haswell/Sandybridge kernels): 1 float32 ulp of the output, at most 3 %
    of the bound (docs/model.md).
    """
    c = net.config
    nets = net.networks()
    chain = [nets[name] for name in (*runtime.CHAINS[c.system], "postfilter_encoder", "postfilter_decoder")]
    n = sum(sum(m.sizes[:-1]) + 4 * len(m.sizes) for m in chain) + c.width + c.postfilter.window // c.postfilter.hop + 4
    net64 = copy.deepcopy(net).double().eval()
    nets64 = net64.networks()

    def output_terms(mlp, x):  # Σ|terms| of the last layer's sums, ``(N, out)``
        last = mlp.layers[-1]
        return mlp.hidden(x).abs() @ last.weight.abs().T + last.bias.abs()

    with torch.no_grad():
        windows = features.stack_context(s_norm.apply(feats).astype(np.float64), c.context)
        x = torch.from_numpy(windows.reshape(len(windows), -1))
        for name in runtime.CHAINS[c.system]:
            frame_terms, x = output_terms(nets64[name], x), nets64[name](x)
        frames = features.unstack_context(x.numpy().reshape(len(windows), c.width, 135))
        frame_terms = features.unstack_context(frame_terms.numpy().reshape(len(windows), c.width, 135))
        p = c.postfilter
        stretches = features.frame_windows(frames, p.window, p.hop)
        z = torch.from_numpy(stretches.reshape(len(stretches), -1))
        out = net64.filter_windows(z).numpy()
        terms = output_terms(net64.postfilter.decoder, net64.postfilter.encoder(z)).numpy()
        if p.residual:
            terms += np.abs(z.numpy())
    y = features.overlap_add(out.reshape(stretches.shape), p.hop, len(frames))
    terms = features.overlap_add(terms.reshape(stretches.shape), p.hop, len(frames)) + frame_terms
    std, mean = m_norm.std.astype(np.float64), m_norm.mean.astype(np.float64)
    tol = std * gamma(n) * terms + 2 * U32 * (std * np.abs(y) + np.abs(y * std + mean))
    return tol.reshape(-1, 45, 3)


@pytest.mark.parametrize("system, residual", [("d-dcccae", False), ("d-dcccae", True), ("dcccae", False),
                                              ("mfcc", False)])
def test_numpy_runtime_equals_torch_forward(tmp_path, speech, system, residual):
    net, folder, feats, s_norm, m_norm = _export(tmp_path, system, speech, residual=residual)
    model = runtime.load_model(folder)
    got = runtime.generate(model, *speech)
    want = m_norm.invert(predict_sequence(net, s_norm.apply(feats))).reshape(-1, 45, 3)
    assert got.shape == (len(feats), 45, 3) and got.dtype == np.float32
    tol = _rounding_tolerance(net, feats, s_norm, m_norm)
    assert tol.max() < 0.01  # cm: a wrong kernel layout, bias or glue step is off by far more
    assert (np.abs(got - want) <= 2 * tol).all()  # two float32 runs, each within tol of the exact chain


def test_chunked_generation_is_the_same_as_one_pass_and_repeatable(tmp_path, speech):
    net, folder, feats, s_norm, m_norm = _export(tmp_path, "d-dcccae", speech)
    model = runtime.load_model(folder)
    whole = runtime.generate(model, *speech, chunk_frames=100_000)
    # Chunks change only the row count of each matrix product, and with it the BLAS kernel
    # (gemv for one row, OpenBLAS's small-matrix path): other summation orders, not other
    # terms. Measured: at most 1 float32 ulp of the output; bound: the chain's rounding bound.
    tol = 2 * _rounding_tolerance(net, feats, s_norm, m_norm)
    for chunk in (1, 7, 37):
        assert (np.abs(runtime.generate(model, *speech, chunk_frames=chunk) - whole) <= tol).all(), chunk
    again = runtime.generate(model, *speech, chunk_frames=37)
    assert np.array_equal(again, runtime.generate(model, *speech, chunk_frames=37))  # bit-identical
    assert whole.std(axis=0).mean() > 0  # not a constant pose


def test_progress_reaches_one_and_cancel_stops_between_chunks(tmp_path, speech):
    _, folder, _, _, _ = _export(tmp_path, "d-dcccae", speech)
    model = runtime.load_model(folder)
    seen = []
    runtime.generate(model, *speech, chunk_frames=50, progress=seen.append)
    assert len(seen) > 4 and seen == sorted(seen) and seen[-1] == 1.0

    asked = []

    def cancel():
        asked.append(1)
        return len(asked) > 2  # let two chunks run, then cancel

    with pytest.raises(runtime.GenerationCancelled, match="after 2 of"):
        runtime.generate(model, *speech, chunk_frames=50, cancel=cancel)


def test_step_api_for_modal_operators(tmp_path, speech):
    _, folder, feats, _, _ = _export(tmp_path, "dcccae", speech)
    model = runtime.load_model(folder)
    job = runtime.Generation(model, feats, chunk_frames=64)
    steps = 0
    while not job.step():
        steps += 1
        assert 0 < job.progress < 1 and job.result is None
    assert job.done and job.progress == 1.0 and job.result.shape == (len(feats), 45, 3)
    assert steps + 1 == job.total_steps


@pytest.mark.parametrize("case", ["short", "silence", "clipped", "8k", "44k1_stereo_downmix"])
def test_awkward_audio_gives_finite_motion_of_the_right_length(tmp_path, speech, case):
    _, folder, _, _, _ = _export(tmp_path, "d-dcccae", speech)
    model = runtime.load_model(folder)
    samples, sr = speech
    if case == "short":  # 0.2 s: shorter than one 7-frame window and one 30-frame post-filter window
        x, rate = samples[: sr // 5], sr
    elif case == "silence":
        x, rate = np.zeros(3 * sr, np.float32), sr
    elif case == "clipped":
        x, rate = np.clip(samples[: 3 * sr] * 20, -1, 1).astype(np.float32), sr
    elif case == "8k":
        x, rate = audio.resample(samples[: 3 * sr], sr, 8000), 8000
    else:
        x44 = audio.resample(samples[: 3 * sr], sr, 44100)
        x, rate = audio.to_mono(np.stack([x44, 0.5 * x44], axis=1)), 44100
    out = runtime.generate(model, x, rate)
    assert out.shape == (features.n_frames(len(x), rate), 45, 3)
    assert np.isfinite(out).all()


def test_unusable_audio_raises_one_clear_error(tmp_path, speech):
    _, folder, _, _, _ = _export(tmp_path, "d-dcccae", speech)
    model = runtime.load_model(folder)
    bad = speech[0][:16000].copy()
    bad[100] = np.nan
    with pytest.raises((AudioError, FeatureError), match="NaN|finite"):
        runtime.generate(model, bad, 16000)
    with pytest.raises(GestureError):
        runtime.generate(model, np.zeros(0, np.float32), 16000)
    with pytest.raises(FeatureError, match="shorter than one"):  # 50 ms: less than one feature frame
        runtime.generate(model, speech[0][:800], 16000)
    assert runtime.generate(model, speech[0][:1600], 16000).shape == (1, 45, 3)  # 100 ms: one frame
    with pytest.raises(FeatureError, match=r"\(T, 500\)"):
        runtime.generate_from_features(model, np.zeros((10, 39), np.float32))


def _corrupt(folder, what):
    meta_path, npz_path = folder / "model.json", folder / "weights.npz"
    if what == "no_json":
        meta_path.unlink()
    elif what == "bad_json":
        meta_path.write_text("{ not json")
    elif what == "version":
        meta = json.loads(meta_path.read_text())
        meta["format_version"] = 99
        meta_path.write_text(json.dumps(meta))
    elif what == "short_std":
        meta = json.loads(meta_path.read_text())
        meta["motion"]["normalisation"]["std"] = meta["motion"]["normalisation"]["std"][:-1]
        meta_path.write_text(json.dumps(meta))
    else:
        arrays = dict(np.load(npz_path, allow_pickle=False))
        if what == "missing_array":
            del arrays["regression.1.bias"]
        elif what == "wrong_shape":
            arrays["speech_encoder.0.kernel"] = arrays["speech_encoder.0.kernel"][:, :-1]
        elif what == "nan_weight":
            arrays["motion_decoder.0.kernel"][0, 0] = np.nan
        if what == "garbage_npz":
            npz_path.write_bytes(b"PK\x03\x04 this is not a zip")
        else:
            np.savez(npz_path, **arrays)


@pytest.mark.parametrize("what, file, message", [
    ("no_json", "model.json", "missing"),
    ("bad_json", "model.json", "not valid JSON"),
    ("version", "model.json", "format_version 99"),
    ("short_std", "model.json", "must be 135"),
    ("missing_array", "weights.npz", "'regression.1.bias' missing"),
    ("wrong_shape", "weights.npz", "'speech_encoder.0.kernel' has shape"),
    ("nan_weight", "weights.npz", "NaN or Inf"),
    ("garbage_npz", "weights.npz", "not a readable .npz"),
])
def test_broken_model_files_name_the_file(tmp_path, speech, what, file, message):
    _, folder, _, _, _ = _export(tmp_path, "d-dcccae", speech)
    _corrupt(folder, what)
    with pytest.raises(ModelFileError) as err:
        runtime.load_model(folder)
    assert file in str(err.value) and message in str(err.value)


def test_missing_model_folder(tmp_path):
    with pytest.raises(ModelFileError, match="not a model folder"):
        runtime.load_model(tmp_path / "nowhere")


def test_bundled_default_model_moves_for_speech_it_never_saw():
    model = runtime.load_model()  # ddcccae_core/models/default
    assert model.system == "d-dcccae" and model.speech_kind == "wave"
    for wav in (FIXTURES / "speech" / "2_scott_0_2_2.wav", FIXTURES / "speech" / "arctic_a0007.wav"):
        samples, sr = audio.load_audio(wav)
        motion = runtime.generate(model, samples[: 15 * sr], sr)
        assert motion.shape == (features.n_frames(min(len(samples), 15 * sr), sr), 45, 3)
        assert np.isfinite(motion).all()
        assert motion.std(axis=0).max() > 0.5  # cm: some joint moves
        assert np.abs(np.diff(motion, axis=0)).max() > 0  # not a frozen pose


def test_bundled_default_model_has_its_card_and_held_out_metrics():
    folder = runtime.DEFAULT_MODEL_DIR
    assert (folder / "weights.npz").stat().st_size <= 10 * 2**20
    meta = json.loads((folder / "model.json").read_text())
    assert "CC BY-NC 4.0" in meta["card"]["licence"]
    labels = {row["label"] for row in meta["metrics"]["table2"]}
    assert {"M_MFCC", "M_DCCCAE", "M_D-DCCCAE", "mean pose"} <= labels
    card = (folder / "MODEL_CARD.md").read_text()
    assert "CC BY-NC 4.0" in card and "python -m ddcccae_core train" in card


def test_mean_pose_anchor_is_the_training_mean_for_every_frame():
    model = runtime.load_model()
    pose = runtime.mean_pose(model, 40)
    assert pose.shape == (40, 45, 3) and (pose == pose[0]).all()
    np.testing.assert_array_equal(pose[0].ravel(), model.motion_norm.mean)
    with pytest.raises(FeatureError):
        runtime.mean_pose(model, 0)
