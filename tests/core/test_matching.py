"""Motion matching on real files: the bundled model and library, the BEAT take, real speech."""

import dataclasses

import numpy as np
import pytest

from ddcccae_core.speech import audio, vad
from ddcccae_core import cli, matching
from ddcccae_core.research import dataset, evaluate, metrics
from ddcccae_core.matching import blend, generation, library, query
from ddcccae_core.model import runtime
from ddcccae_core.common.errors import GestureError, LibraryError
from ddcccae_core.motion.skeleton import JOINT_INDEX, N_JOINTS
from tests.support import FIXTURES, ROOT

BEAT = FIXTURES / "beat_scott"
UNSEEN = FIXTURES / "speech" / "arctic_a0007.wav"  # 4 s of speech the model never heard
KITTENS = ROOT / "examples" / "speech_librivox_kittens.ogg"


@pytest.fixture(scope="module")
def model():
    return runtime.load_model()


@pytest.fixture(scope="module")
def bundled():
    return library.load()


@pytest.fixture(scope="module")
def split():
    takes = dataset.load_corpus(BEAT, kind="wave")
    return dataset.split_validation(takes, dataset.VALID_SECONDS)


@pytest.fixture(scope="module")
def kittens(model):
    samples, sr = audio.load_audio(KITTENS)
    return model.speech_features(samples, sr)  # 12 s


def _speeds(pos):
    return np.linalg.norm(np.diff(pos.astype(np.float64), axis=0), axis=-1)  # (T-1, 45) cm/frame


def _library_vmax(lib):
    step = np.linalg.norm(np.diff(lib.positions.astype(np.float64), axis=0), axis=-1)
    step[lib.clip_starts[1:-1] - 1] = 0.0  # no speed across a clip boundary
    return step.max(axis=0)


def test_matched_motion_is_real_capture_amplitude_and_deterministic_per_seed(model, bundled, kittens):
    a = matching.run(matching.make_generation(model, kittens, options=matching.MatchOptions(seed=3)))
    b = matching.run(matching.make_generation(model, kittens, library=bundled,
                                              options=matching.MatchOptions(seed=3)))
    c = matching.run(matching.make_generation(model, kittens, library=bundled,
                                              options=matching.MatchOptions(seed=4)))
    assert a.shape == (len(kittens), N_JOINTS, 3) and a.dtype == np.float32 and np.isfinite(a).all()
    assert np.array_equal(a, b)                  # library=None is the bundled library; same seed, same motion
    assert np.abs(a - c).max() > 5.0             # another seed plays other capture (cm)
    plain = runtime.generate_from_features(model, kittens)
    assert metrics.wrist_amplitude(a) > 4 * metrics.wrist_amplitude(plain)


def test_chunked_matching_equals_one_pass(model, bundled, kittens, monkeypatch):
    ref = matching.make_generation(model, kittens, library=bundled, chunk_frames=100_000)
    one = matching.run(ref)
    # The model stage is chunked too and is equal only up to float32 rounding (a chunk's row
    # count picks the BLAS kernel; docs/model.md): a decision whose two best costs lie within
    # that rounding could go the other way on some machine. Measured: no decision changes,
    # here or with the query moved by 1e-4 of its spread (1e-3: 1 % of them do).
    for chunk in (16, 333):
        job = matching.make_generation(model, kittens, library=bundled, chunk_frames=chunk)
        matching.run(job)
        assert (job.path == ref.path).mean() >= 0.9, chunk
    # Given the same model output, the search works in fixed blocks of decisions whatever the
    # chunk (jitter from default_rng([seed, block])): bit-identical on every machine.
    whole, embedding = runtime.Generation, query._predicted_embedding
    monkeypatch.setattr(runtime, "Generation", lambda m, speech, chunk_frames: whole(m, speech, chunk_frames=100_000))
    monkeypatch.setattr(generation, "_predicted_embedding", lambda m, speech, chunk: embedding(m, speech, 100_000))
    for chunk in (16, 333):
        job = matching.make_generation(model, kittens, library=bundled, chunk_frames=chunk)
        assert np.array_equal(matching.run(job), one)


def test_progress_is_monotone_and_cancel_stops_between_steps(model, bundled, kittens):
    seen = []
    matching.generate(model, *audio.load_audio(KITTENS), library=bundled, chunk_frames=64, progress=seen.append)
    assert len(seen) > 5 and seen == sorted(seen) and seen[-1] == 1.0 and seen[0] > 0
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(runtime.GenerationCancelled, match="cancelled after 3 of"):
        matching.generate(model, *audio.load_audio(KITTENS), library=bundled, chunk_frames=64, cancel=cancel)
    job = matching.make_generation(model, kittens, library=bundled, chunk_frames=64)
    steps = 0
    while not job.step():
        steps += 1
        assert not job.done and job.result is None and 0 < job.progress < 1
    assert job.done and job.steps_done == job.total_steps == steps + 1 and job.progress == 1.0


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_audio_shorter_than_one_window_works(model, bundled, kittens, n):
    out = matching.run(matching.make_generation(model, kittens[200:200 + n], library=bundled))
    assert out.shape == (n, N_JOINTS, 3) and np.isfinite(out).all()
    # from audio itself, too: 100 ms of speech is one feature frame
    samples, sr = audio.load_audio(UNSEEN)
    got = matching.generate(model, samples[sr: sr + sr // 10 + (n - 1) * sr // 20], sr, library=bundled)
    assert len(got) == n and np.isfinite(got).all()


@pytest.mark.parametrize("variety", [0.0, 1.0])
def test_no_joint_ever_moves_faster_than_in_the_library(model, bundled, kittens, variety):
    opts = matching.MatchOptions(variety=variety, blend_halflife=0.05, seed=1)
    vmax = _library_vmax(bundled)
    outs = [matching.run(matching.make_generation(model, kittens, library=bundled, options=opts)),
            matching.random_selection(bundled, 400, seed=2, segment_frames=3),
            matching.library_loop(bundled, 3 * bundled.n_frames // 2)]
    for out in outs:
        assert (_speeds(out) <= vmax[None, :] + 1e-4).all()


def test_the_limiter_catches_a_jump_without_lasting_drift():
    target = np.zeros((40, N_JOINTS, 3))
    target[20:] = 50.0                                        # a 50 cm pop
    vmax = np.full(N_JOINTS, 10.0)
    out = blend._limit_speed(target.copy(), vmax)
    assert (_speeds(out) <= 10.0 + 1e-9).all()
    assert np.allclose(out[30:], 50.0) and np.allclose(out[:20], 0.0)


def test_continuation_never_crosses_a_clip_boundary(model, kittens, split):
    # two clips that join seamlessly in the capture: the search must still treat the seam as a cut
    take = dataset.load_corpus(BEAT, kind="wave")[0].motion
    lib = library.from_clips([take[:300], take[300:600], take[600:]], names=["a", "b", "c"])
    job = matching.make_generation(model, kittens, library=lib, options=matching.MatchOptions(variety=0.0))
    out = matching.run(job)
    clip = lib.clip_index()
    hop = job.options.hop
    lengths = np.minimum(hop, len(out) - np.arange(len(job.path)) * hop)
    ends = job.path + lengths - 1
    assert (clip[job.path] == clip[ends]).all()              # no decision plays across a boundary
    runs = blend._cut_runs(job._lib, job.path, lengths)
    assert all(clip[s] == clip[s + n - 1] for s, n in runs)
    assert sum(n for _, n in runs) == len(out)
    # and the library loop blends at every seam instead of playing on
    loop = matching.library_loop(lib, 700)
    assert (_speeds(loop) <= _library_vmax(lib)[None, :] + 1e-4).all()


def test_masked_joints_take_no_part_in_the_search(model, kittens):
    take = dataset.load_corpus(BEAT, kind="wave")[0].motion
    mask = np.ones(N_JOINTS, bool)
    mask[JOINT_INDEX["Head"]] = False
    mask[JOINT_INDEX["LeftHandIndex1"]] = False
    wild = take.copy()
    rng = np.random.default_rng(0)
    wild[:, ~mask] += rng.normal(0, 30, (len(take), int((~mask).sum()), 3)).astype(np.float32)

    def run(positions, joint_mask):
        lib = library.MotionLibrary(positions=positions, clip_starts=np.array([0, len(positions)], np.int64),
                                    joint_mask=joint_mask, manifest={})
        job = matching.make_generation(model, kittens, library=lib)
        matching.run(job)
        return job.path

    assert np.array_equal(run(take, mask), run(wild, mask))        # what masked joints hold is ignored
    assert not np.array_equal(run(take, np.ones(N_JOINTS, bool)), run(wild, np.ones(N_JOINTS, bool)))


def test_the_training_library_holds_no_validation_frame(split):
    train, valid = split
    lib = evaluate.training_library(train)
    idle = [s.get("idle", False) for s in lib.manifest["sources"]]
    assert idle == [False, False] * len(train) + [True, True]       # + idle motion derived from part 0
    moving = lib.clip_starts[-3]
    assert moving == 2 * sum(p.n_frames for p in train)             # the training parts and their mirrors
    assert np.array_equal(lib.clip(0), train[0].motion)            # exactly the capture

    def nearest(lib, part):  # smallest squared distance (cm^2) of a validation pose to a library pose
        frames = lib.positions.reshape(lib.n_frames, -1).astype(np.float64)
        v = part.motion.reshape(part.n_frames, -1).astype(np.float64)
        return ((frames ** 2).sum(1)[:, None] + (v ** 2).sum(1)[None, :] - 2 * frames @ v.T).min()

    for part in valid:
        assert nearest(lib, part) > 1.0                            # not one validation pose in it
    # the check can fail: a library that did include the validation part
    leaky = library.from_clips([train[0].motion, valid[0].motion], names=["a", "v"])
    assert nearest(leaky, valid[0]) < 0.05                        # (re-proportioned: 0.04 cm off)


def test_amplitude_speed_and_jerk_of_the_default_on_the_validation_part(model, split):
    # the targets of docs/matching.md on the held-out 25 s, library from the training part only
    train, valid = split
    lib = evaluate.training_library(train)
    part = valid[0]
    natural = part.motion
    ratios, hs, jerks = [], [], []
    for seed in range(3):
        out = matching.run(matching.make_generation(model, part.speech, library=lib,
                                                    options=matching.MatchOptions(seed=seed)))
        ratios.append(metrics.wrist_amplitude(out) / metrics.wrist_amplitude(natural))
        g, n = metrics.speed_values(out).ravel(), metrics.speed_values(natural).ravel()
        edges = metrics.shared_edges(g, n)
        hs.append(metrics.hellinger(metrics.histogram(g, edges), metrics.histogram(n, edges)))
        jerks.append(metrics.average_jerk(out) / metrics.average_jerk(natural))
    assert 0.8 <= np.mean(ratios) <= 1.2, ratios
    assert np.mean(hs) <= 0.15, hs
    assert 0.7 <= np.mean(jerks) <= 1.3, jerks


def test_model_style_is_the_runtime_output_and_amplitude_has_one_rule(model, kittens, bundled):
    job = matching.make_generation(model, kittens, style="model")
    out = matching.run(job)
    assert np.array_equal(out, runtime.generate_from_features(model, kittens))
    assert np.allclose(job.mean_pose, model.motion_norm.mean.reshape(N_JOINTS, 3))
    matched = matching.make_generation(model, kittens, library=bundled)
    gestures = bundled.positions[:bundled.clip_starts[2]]             # the idle clips (2, 3) excluded
    assert np.allclose(matched.mean_pose, gestures.mean(axis=0), atol=1e-3)
    pos = matching.run(matched)
    assert np.array_equal(matching.apply_amplitude(pos, matched.mean_pose, 1.0), pos)
    assert np.allclose(matching.apply_amplitude(pos, matched.mean_pose, 0.0), matched.mean_pose[None], atol=1e-4)
    half = matching.apply_amplitude(pos, matched.mean_pose, 0.5)
    assert np.allclose(half - matched.mean_pose, 0.5 * (pos - matched.mean_pose), atol=1e-3)
    with pytest.raises(GestureError, match="amplitude"):
        matching.apply_amplitude(pos, matched.mean_pose, -1)


def test_library_controls_are_real_capture_and_seeded(bundled):
    a = matching.random_selection(bundled, 300, seed=0)
    assert np.array_equal(a, matching.random_selection(bundled, 300, seed=0))
    assert not np.array_equal(a, matching.random_selection(bundled, 300, seed=1))
    loop = matching.library_loop(bundled, 300)
    assert np.allclose(loop[:200], bundled.positions[:200])   # the library in order, untouched inside a clip
    assert a.shape == loop.shape == (300, N_JOINTS, 3)


def test_evaluation_reports_matched_and_library_controls_with_their_spread(model):
    takes = {"wave": dataset.load_corpus(BEAT, kind="wave")}
    results, _ = evaluate.evaluate([model], takes, seeds=3)
    rows = {r.label: r for r in results}
    assert list(rows) == ["M_D-DCCCAE", "matched (M_D-DCCCAE)", "random library", "library loop",
                          "mean pose", "natural motion"]
    matched, rnd, loop = rows["matched (M_D-DCCCAE)"], rows["random library"], rows["library loop"]
    assert matched.extra["seeds"] == rnd.extra["seeds"] == 3 and matched.extra["sd"]["wrist_amplitude"] > 0
    assert 0.8 <= matched.wrist_amplitude <= 1.2 and rows["M_D-DCCCAE"].wrist_amplitude < 0.3
    assert rows["natural motion"].wrist_amplitude == 1.0 and np.isnan(matched.train_cca)
    assert "sd" not in loop.extra and np.isfinite(loop.valid_cca)
    text = evaluate.format_tables(results, [])
    assert "| matched (M_D-DCCCAE) | - | n/a | n/a | " in text and " ± " in text and "Wrist amplitude" in text
    flat = evaluate.as_dict(results, [])["table2"]
    assert flat[1]["wrist_amplitude_sd"] == matched.extra["sd"]["wrist_amplitude"]
    # following the speech: the matched motion follows the voice's energy, the controls do not;
    # the validation speech has no pause of 1 s (measured: 0.40 against about 0)
    assert "Energy-speed r" in text and "Pause / speech speed" in text
    assert matched.energy_correlation > 0.25 and abs(rnd.energy_correlation) < 0.25
    assert np.isnan(matched.pause_ratio) and flat[1]["pause_ratio"] is None


def _duck(positions, starts, mask):
    return dataclasses.make_dataclass("Lib", ["positions", "clip_starts", "joint_mask"])(positions, starts, mask)


def test_bad_inputs_give_one_clear_error(model, kittens, bundled, tmp_path):
    empty = _duck(np.zeros((0, N_JOINTS, 3), np.float32), np.array([0]), np.ones(N_JOINTS, bool))
    with pytest.raises(LibraryError, match="empty"):
        matching.make_generation(model, kittens, library=empty)
    no_arms = np.ones(N_JOINTS, bool)
    no_arms[[JOINT_INDEX["RightHand"], JOINT_INDEX["LeftForeArm"]]] = False
    with pytest.raises(LibraryError, match="lacks the arm joints RightHand, LeftForeArm"):
        matching.make_generation(model, kittens, library=_duck(bundled.positions, bundled.clip_starts, no_arms))
    with pytest.raises(LibraryError, match="lacks the arm joints"):
        library.from_clips([bundled.positions[:50]], names=["x"], joint_mask=no_arms)
    with pytest.raises(GestureError, match="unknown style 'paper'"):
        matching.make_generation(model, kittens, style="paper")
    for bad in (-0.1, 1.5, float("nan"), "0.5", True):
        with pytest.raises(GestureError, match="variety must be a number from 0 to 1"):
            matching.make_generation(model, kittens, options=matching.MatchOptions(variety=bad))
    for bad in (1.5, "3", True, -1, 2**40):
        with pytest.raises(GestureError, match="seed must be an integer from 0 to 4294967295"):
            matching.make_generation(model, kittens, options=matching.MatchOptions(seed=bad))
    with pytest.raises(GestureError, match="seed"):
        matching.random_selection(bundled, 10, seed=0.5)
    with pytest.raises(LibraryError, match="shorter than 5 frames"):
        matching.make_generation(model, kittens, library=library.from_clips(
            [bundled.positions[:3], bundled.positions[10:14]], names=["a", "b"]))
    with pytest.raises(LibraryError, match=str(tmp_path / "none.npz")):
        matching.make_generation(model, kittens, library=tmp_path / "none.npz")
    with pytest.raises(GestureError, match="n_frames"):
        matching.library_loop(bundled, 0)


def _one_error_line(capsys, *words):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    for w in words:
        assert w in err[0], err


def test_cli_generate_styles_and_libraries(tmp_path, capsys, bundled):
    npy = tmp_path / "m.npy"
    assert cli.main(["generate", str(UNSEEN), "-o", str(npy)]) == 0               # matched is the default
    matched = np.load(npy)
    model = runtime.load_model()
    samples, sr = audio.load_audio(UNSEEN)
    assert np.array_equal(matched, matching.generate(model, samples, sr))
    assert cli.main(["generate", str(UNSEEN), "--style", "model", "-o", str(tmp_path / "p.npy")]) == 0
    assert np.array_equal(np.load(tmp_path / "p.npy"), runtime.generate(model, samples, sr))
    lib_path = library.save(library.from_clips([bundled.clip(1)], names=["mirror only"]), tmp_path / "lib.npz")
    bvh = tmp_path / "m.bvh"
    assert cli.main(["generate", str(UNSEEN), "--library", str(lib_path), "--variety", "1", "--seed", "7",
                     "-o", str(bvh)]) == 0
    assert bvh.read_text().startswith("HIERARCHY") and "Frames:\t" + str(len(matched)) in bvh.read_text() \
        or f"Frames: {len(matched)}" in bvh.read_text()
    assert not list(tmp_path.glob(".*.tmp*"))                                      # no temporary left behind


@pytest.mark.parametrize("args, words", [
    (["--style", "paper"], ["--style", "matched or model", "'paper'"]),
    (["--variety", "1.5"], ["--variety", "from 0 to 1"]),
    (["--variety", "lots"], ["--variety", "from 0 to 1"]),
    (["--seed", "2.5"], ["--seed", "an integer", "4294967295"]),
    (["--seed", "-3"], ["--seed", "from 0 to"]),
    (["--library", "{tmp}/missing.npz"], ["missing.npz"]),
    (["--library", "{tmp}/broken.npz"], ["broken.npz"]),
])
def test_cli_generate_bad_options_leave_the_output_alone(tmp_path, capsys, args, words):
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 truncated")
    out = tmp_path / "out.npy"
    out.write_bytes(b"previous")
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert cli.main(["generate", str(UNSEEN), *args, "-o", str(out)]) == 2
    _one_error_line(capsys, *words)
    assert out.read_bytes() == b"previous"


# --------------------------------------------------------------------------- pauses and activity

SR = 16000


def _speech_with_pauses():
    """arctic a0007 + 4 s of silence + a0009 + 4 s + a0007 (speech the model never heard)."""
    a7, sr = audio.load_audio(FIXTURES / "speech" / "arctic_a0007.wav")
    a9, _ = audio.load_audio(FIXTURES / "speech" / "arctic_a0009.wav")
    gap = np.zeros(4 * sr, np.float32)
    return np.concatenate([a7, gap, a9, gap, a7]), sr


@pytest.fixture(scope="module")
def capture_moving():
    """(45,) joints that move in the BEAT capture (median step > 0.001 cm: not the Spine)."""
    take = dataset.load_corpus(BEAT, kind="wave")[0].motion
    return np.median(_speeds(take), axis=0) > 1e-3


def test_silence_throughout_comes_to_rest_with_idle_motion(model, bundled, capture_moving):
    out = matching.generate(model, np.zeros(10 * SR, np.float32), SR, library=bundled)
    speed = metrics.wrist_speed(out).mean()  # both wrists added, cm per frame; the speaker talking: 5.5
    assert speed <= 0.6, speed
    assert metrics.longest_still(out, capture_moving) <= 40  # idle, not a frozen pose (2 s = 40 frames)
    busy = matching.generate(model, np.zeros(10 * SR, np.float32), SR, library=bundled,
                             options=matching.MatchOptions(rest=False))
    assert metrics.wrist_speed(busy).mean() > 4 * speed  # rest=False: gestures through the silence


def test_speech_with_pauses_rests_in_them_and_follows_the_voice(model, bundled):
    x, sr = _speech_with_pauses()
    out = matching.generate(model, x, sr, library=bundled)
    energy = metrics.log_energy(x, sr, len(out))
    follow = metrics.speech_following(out, energy)
    # measured 0.18 and 0.82 (docs/matching.md); without rest and activity 0.51 and 0.56
    assert follow["pause_ratio"] <= 0.6, follow
    assert follow["energy_correlation"] >= 0.45, follow
    vmax = _library_vmax(bundled)
    assert (_speeds(out) <= vmax[None, :] * (1 + 1e-6) + 1e-4).all()  # into and out of rest: no pops
    # it starts with the words: the hands leave rest before the voice returns
    act = vad.voice_activity(x, sr).speech
    onset = [b for a, b in vad.pauses(act, 2.0) if b < len(act)]
    speed = metrics.wrist_speed(out)
    for t in onset:
        assert speed[t - 2:t + 2].mean() > 2 * speed[t - 30:t - 10].mean()


def test_rest_frames_leave_room_for_preparation_and_retraction():
    voice = np.ones(200, bool)
    voice[50:110] = False          # a 3 s pause
    voice[150:160] = False         # 0.5 s: flows on
    rest = matching.rest_frames(voice, 0.7)
    assert np.flatnonzero(rest).tolist() == list(range(50 + 4, 110 - 4))  # 0.2 s after, 0.2 s before
    lead = np.zeros(60, bool)
    lead[40:] = True               # silence before the first word rests from the start
    assert matching.rest_frames(lead, 0.7)[:36].all() and not matching.rest_frames(lead, 0.7)[36:].any()


def test_model_style_ignores_the_voice_and_rest_options(model, kittens):
    plain = runtime.generate_from_features(model, kittens)
    job = matching.make_generation(model, kittens, style="model", voice=np.zeros(len(kittens), bool),
                                   options=matching.MatchOptions(rest=True, pause_seconds=0.3))
    assert np.array_equal(matching.run(job), plain)


@pytest.mark.parametrize("field,value,message", [
    ("pause_seconds", 0.1, "pause_seconds must be a number from 0.3 to 10"),
    ("pause_seconds", 11, "pause_seconds must be a number from 0.3 to 10"),
    ("pause_seconds", "1", "pause_seconds"),
    ("rest", "yes", "rest must be true or false"),
    ("activity_weight", -1.0, "activity_weight"),
])
def test_bad_pause_options_are_refused(model, kittens, field, value, message):
    with pytest.raises(GestureError, match=message):
        matching.make_generation(model, kittens, options=dataclasses.replace(matching.MatchOptions(), **{field: value}))


def test_voice_of_other_audio_is_refused(model, kittens):
    with pytest.raises(GestureError, match="not the same audio"):
        matching.make_generation(model, kittens, voice=np.ones(len(kittens) + 40, bool))
    with pytest.raises(GestureError, match="bool"):
        matching.make_generation(model, kittens, voice=np.ones(len(kittens)))


def test_cli_generate_pause_options(tmp_path, capsys):
    x, sr = _speech_with_pauses()
    wav = tmp_path / "gapped.wav"
    audio_file = soundfile_write(wav, x, sr)
    out = tmp_path / "m.npy"
    assert cli.main(["generate", str(audio_file), "--pause-seconds", "1.5", "-o", str(out)]) == 0
    assert np.load(out, allow_pickle=False).shape[1:] == (N_JOINTS, 3)
    for bad in (["--pause-seconds", "0.1"], ["--pause-seconds", "nan"], ["--pause-seconds", "x"]):
        out.write_bytes(b"old")
        assert cli.main(["generate", str(audio_file), *bad, "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--pause-seconds" in err[0] and err[0].startswith("error:")
        assert out.read_bytes() == b"old"


def soundfile_write(path, x, sr):
    import soundfile

    soundfile.write(str(path), x, sr)
    return path


def test_speech_weight_needs_a_library_with_speech_and_the_inputs_mfcc(model, kittens, split):
    from ddcccae_core.speech import features

    train, valid = split
    speechless = matching.MatchOptions(speech_weight=0.5)
    with pytest.raises(GestureError, match="library build --speech"):
        matching.make_generation(model, kittens, options=speechless)  # the bundled library has none
    parts = [p for p in train if not p.name.endswith("~mirror")]
    x, sr = audio.load_audio(BEAT / "2_scott_0_1_1.wav")
    mfcc = features.mfcc(x, sr)
    lib = library.from_clips([p.motion for p in parts], names=[p.name for p in parts],
                             speech=[mfcc[p.start:p.start + p.n_frames] for p in parts])
    v = valid[0]
    with pytest.raises(GestureError, match="MFCC"):
        matching.make_generation(model, v.speech, library=lib, options=speechless)
    q = mfcc[v.start:v.start + v.n_frames]
    a = matching.run(matching.make_generation(model, v.speech, library=lib, options=speechless, mfcc=q))
    b = matching.run(matching.make_generation(model, v.speech, library=lib, mfcc=q))
    assert a.shape == (v.n_frames, N_JOINTS, 3) and np.abs(a - b).max() > 1.0  # the speech changes the choice
