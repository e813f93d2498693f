"""Reading a sound strip's audible samples through Blender's audio module (addon.strip_audio)."""

import shutil
import subprocess
import sys
import types

import bpy
import numpy as np
import pytest
import soundfile as sf
from scipy.signal import resample_poly

from tests.blender.build_options import AUDASPACE, needs_audio
from tests.support import FIXTURES, ROOT

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"  # 16 kHz mono, 4.0 s
OGG = ROOT / "examples" / "speech_librivox_kittens.ogg"  # 44.1 kHz mono, 12 s


@pytest.fixture
def sa(extension):
    return extension.module("addon.strip_audio")


def _scene(fps=24, fps_base=1.0):
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = fps, fps_base
    return scene


def _corr(a, b):
    n = min(len(a), len(b))
    return float(np.corrcoef(a[:n], b[:n])[0, 1])


def test_audio_support_flag_matches_the_build(sa):
    assert sa.has_audio_support() == AUDASPACE


@needs_audio
def test_reads_the_trimmed_part_at_the_strip_start(sa, compat):
    scene = _scene(24)
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=10)
    strip.frame_offset_start = 12  # 0.5 s trimmed at the start
    strip.frame_offset_end = 24  # 1.0 s trimmed at the end
    got = sa.read_strip(scene, strip)
    ref, sr = sf.read(SPEECH, dtype="float32")
    assert sr == 16000 and got.rate == 16000
    assert got.start_frame == pytest.approx(22.0)
    want = ref[8000:len(ref) - 16000]
    assert abs(len(got.samples) - len(want)) <= 16  # within a millisecond
    assert _corr(got.samples, want) > 0.999


@needs_audio
def test_sound_offset_and_ntsc_frame_rate(sa, compat):
    # Blender plays a positive Sound Offset as the sound moved later within the strip (its
    # own mixdown starts with that much silence), a negative one as the sound started further in.
    scene = _scene(24000, 1001.0)  # 23.976 fps
    fps = 24000 / 1001
    ref, _ = sf.read(SPEECH, dtype="float32")  # 4.0 s at 16 kHz
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    strip.sound_offset = 1.0
    got = sa.read_strip(scene, strip)
    assert got.fps == pytest.approx(fps)
    assert got.start_frame == pytest.approx(1 + fps)  # the sound begins 1 s into the strip
    heard = (strip.frame_final_end - strip.frame_final_start) / fps - 1.0  # the rest of the strip
    assert abs(len(got.samples) - heard * 16000) <= 2
    assert _corr(got.samples, ref) > 0.999
    strip.sound_offset = -1.0
    got = sa.read_strip(scene, strip)
    assert got.start_frame == pytest.approx(1.0)
    assert _corr(got.samples, ref[16000:]) > 0.999


@needs_audio
def test_ogg_at_44k_is_resampled(sa, compat):
    scene = _scene(30)
    strip = compat.new_sound_strip(scene, "ogg", str(OGG), frame_start=1)
    got = sa.read_strip(scene, strip)
    ref, sr = sf.read(OGG, dtype="float32")
    want = resample_poly(ref, 160, 441).astype(np.float32)
    assert got.duration == pytest.approx(len(ref) / sr, abs=0.05)
    assert _corr(got.samples, want) > 0.99


@needs_audio
def test_relative_non_ascii_and_packed_paths(sa, compat, tmp_path):
    folder = tmp_path / "Sprache äöü 日本"
    folder.mkdir()
    wav = folder / "rede ß.wav"
    shutil.copy(SPEECH, wav)
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    scene = _scene(25)
    strip = compat.new_sound_strip(scene, "rel", str(wav), frame_start=1)
    strip.sound.filepath = bpy.path.relpath(str(wav))
    assert strip.sound.filepath.startswith("//")
    ref, _ = sf.read(SPEECH, dtype="float32")
    assert _corr(sa.read_strip(scene, strip).samples, ref) > 0.999
    strip.sound.pack()
    wav.unlink()  # only the packed copy is left
    assert _corr(sa.read_strip(scene, strip).samples, ref) > 0.999
    # Blender's mixdown plays the packed sound itself (no temporary copy of it is written)
    mixed = sa.read_strip(scene, strip, backend="mixdown").samples
    assert within_one_sample(mixed, ref) <= paths_tolerance(sa, 16000)


@needs_audio
def test_bad_strips_get_clear_errors(sa, compat, tmp_path):
    from_core = sa.AudioError
    scene = _scene(24)
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    strip.mute = True
    with pytest.raises(from_core, match="muted"):
        sa.read_strip(scene, strip)
    strip.mute = False
    scene.sequence_editor.channels[strip.channel].mute = True
    with pytest.raises(from_core, match="channel 1 of sound strip 'speech' is muted"):
        sa.read_strip(scene, strip)
    scene.sequence_editor.channels[strip.channel].mute = False

    gone = tmp_path / "gone.wav"
    shutil.copy(SPEECH, gone)
    missing = compat.new_sound_strip(scene, "gone", str(gone), channel=2, frame_start=1)
    gone.unlink()
    with pytest.raises(from_core, match="missing"):
        sa.read_strip(scene, missing)

    empty = tmp_path / "empty.wav"
    shutil.copy(SPEECH, empty)
    zero = compat.new_sound_strip(scene, "empty", str(empty), channel=3, frame_start=1)
    empty.write_bytes(b"")
    with pytest.raises(from_core, match="empty"):
        sa.read_strip(scene, zero)

    corrupt = tmp_path / "corrupt.wav"
    shutil.copy(SPEECH, corrupt)
    bad = compat.new_sound_strip(scene, "corrupt", str(corrupt), channel=4, frame_start=1)
    corrupt.write_bytes(b"RIFF not really a wave file" * 100)
    with pytest.raises(from_core, match="cannot decode"):
        sa.read_strip(scene, bad)


def test_a_non_sound_strip_is_refused(sa, tmp_path):
    scene = _scene(24)
    editor = scene.sequence_editor_create()
    strips = editor.strips if hasattr(editor, "strips") else editor.sequences
    params = strips.bl_rna.functions["new_effect"].parameters.keys()
    color = strips.new_effect("color", "COLOR", channel=1, frame_start=1,
                              **({"length": 10} if "length" in params else {"frame_end": 11}))
    with pytest.raises(sa.AudioError, match="not a sound strip"):
        sa.read_strip(scene, color)
    movie_file = tmp_path / "clip.mp4"
    subprocess.run([shutil.which("ffmpeg"), "-v", "error", "-f", "lavfi", "-i", "testsrc=size=64x64:rate=24",
                    "-t", "1", "-pix_fmt", "yuv420p", str(movie_file)], check=True)
    movie = strips.new_movie("clip", str(movie_file), channel=2, frame_start=1)
    with pytest.raises(sa.AudioError, match="movie strip, not a sound strip"):
        sa.read_strip(scene, movie)


# ---------------------------------------------------------------------------------------------
# The two ways of reading a strip: Blender's aud module, and Blender's mixdown without it.

#: (scene fps, fps_base, file, frame_start, (trim start, trim end) frames, sound_offset s):
#: trims, both signs of Sound Offset, a 16 kHz WAV (no resampling) and a 44.1 kHz OGG. Each
#: puts the strip's first sound on the file's sample grid (frame * rate / fps whole).
ON_GRID = {
    "wav 24 fps": (24, 1.0, SPEECH, 7, (0, 0), 0.0),
    "wav trims, sound later": (24, 1.0, SPEECH, 9, (12, 24), 0.3),
    "ogg 60 fps trims": (60, 1.0, OGG, 7, (30, 60), 0.0),
    "ogg sound earlier": (25, 1.0, OGG, 7, (0, 0), -0.5),
    "wav 23.976 fps": (24000, 1001.0, SPEECH, 4, (0, 0), 0.0),
}
#: Off the grid: Blender's mixer puts the sound on the nearest sample (one either way).
OFF_GRID = {
    "wav 23.976 fps trims": (24000, 1001.0, SPEECH, 9, (12, 24), 0.5),
    "wav 60 fps, sound later": (60, 1.0, SPEECH, 13, (7, 5), 0.2),
    "wav 25 fps, sound later": (25, 1.0, SPEECH, 9, (0, 0), 0.3),
}


def _strip_case(compat, case):
    fps, base, path, frame, (trim_a, trim_b), offset = case
    scene = _scene(fps, base)
    strip = compat.new_sound_strip(scene, "speech", str(path), frame_start=frame)
    strip.frame_offset_start, strip.frame_offset_end = trim_a, trim_b
    strip.sound_offset = offset
    compat.new_sound_strip(scene, "other", str(OGG), channel=2, frame_start=1)  # must not be heard
    return scene, strip


def paths_tolerance(sa, source_rate: int) -> float:
    """max |aud - mixdown| the computation allows, per sample (full scale 1):

    * the mixdown's 16-bit PCM: Audaspace writes (int)(32767 f), so a sample is off by at most
      one step, 1/32767, after reading it back as n / 32767;
    * the mixing gain is exactly 1 (one strip, volume 1, scene volume 1, a mono file, the
      other strips muted): no error;
    * resampling: both paths use the core's resampler, which is linear, so the PCM error
      passes through as at most (the largest L1 norm of one phase of its filter) x 1/32767;
      a 16 kHz file is not resampled (L1 = 1);
    * float32 rounding of samples at most 1 and of the filter's sums: under 100 ulp (2^-23
      each) for the 21-tap phases, far below one PCM step.
    """
    from math import gcd

    core = sa.core_audio
    l1 = 1.0
    if source_rate != sa.READ_RATE:
        g = gcd(source_rate, sa.READ_RATE)
        up, down = sa.READ_RATE // g, source_rate // g
        h, _half = core._design_filter(up, down)
        l1 = max(float(np.abs(h[p::up]).sum()) for p in range(up))
    return l1 / 32767 + 100 * 2.0 ** -23


#: The mixdown's mixing block (samples), as strip_audio.MIXDOWN_ACCURACY.
ACCURACY = 1024


def within_one_sample(got, want) -> float:
    """max |got - want| at the best shift of -1, 0 or +1 sample, the ends (one mixing block
    each: the mixer's volume ramps) left out."""
    n = min(len(got), len(want)) - 1
    return min(float(np.abs(got[ACCURACY + k:n - ACCURACY + k] - want[ACCURACY:n - ACCURACY]).max())
               for k in (-1, 0, 1))


def _both(sa, scene, strip):
    return sa.read_strip(scene, strip, backend="aud"), sa.read_strip(scene, strip, backend="mixdown")


@needs_audio
@pytest.mark.parametrize("name", list(ON_GRID))
def test_aud_and_mixdown_give_the_same_samples(sa, compat, name):
    if sa.aud_module() is None:
        pytest.skip("this build has no aud module to compare the mixdown with")
    scene, strip = _strip_case(compat, ON_GRID[name])
    a, m = _both(sa, scene, strip)
    assert a.start_frame == pytest.approx(m.start_frame) and a.rate == m.rate == 16000
    # The mixdown renders the strip's whole audible span; aud stops where the file ends.
    n = min(len(a.samples), len(m.samples))
    assert len(m.samples) >= len(a.samples) - 1
    tol = paths_tolerance(sa, strip.sound.samplerate)
    diff = np.abs(a.samples[:n] - m.samples[:n])
    assert sa.MIXDOWN_ACCURACY == ACCURACY
    print(f"{name}: max |aud - mixdown| = {diff[ACCURACY:n - ACCURACY].max():.3g} (tolerance {tol:.3g}) "
          f"over {n} samples; {diff.max():.3g} with the ramps at the ends")
    # Audaspace's mixer ramps a sound's volume in over its first mixing block and out over its
    # last (ACCURACY samples: it never clicks); those are not compared.
    assert diff[ACCURACY:n - ACCURACY].max() <= tol
    assert np.abs(m.samples[n:-ACCURACY]).max(initial=0.0) <= 2e-3  # past the file: silence


@needs_audio
@pytest.mark.parametrize("name", list(OFF_GRID))
def test_off_the_sample_grid_the_paths_differ_by_one_sample_at_most(sa, compat, name):
    if sa.aud_module() is None:
        pytest.skip("this build has no aud module to compare the mixdown with")
    scene, strip = _strip_case(compat, OFF_GRID[name])
    a, m = _both(sa, scene, strip)
    tol = paths_tolerance(sa, strip.sound.samplerate)
    best = within_one_sample(a.samples, m.samples)
    print(f"{name}: max |aud - mixdown| within one sample = {best:.3g} (tolerance {tol:.3g})")
    assert best <= tol


@needs_audio
def test_the_mixdown_puts_back_every_setting_it_touched(sa, compat, monkeypatch):
    scene, strip = _strip_case(compat, ON_GRID["wav trims, sound later"])
    other = next(s for s in compat.sequencer_strips(scene) if s.name == "other")
    muted = compat.new_sound_strip(scene, "muted", str(SPEECH), channel=3, frame_start=5)
    muted.mute = True
    scene.frame_start, scene.frame_end = 3, 77
    scene.audio_volume, strip.volume, strip.pan = 0.5, 0.8, -0.4
    scene.use_audio = False
    scene.keyframe_insert(f'sequence_editor.{compat.sequencer_collection_names()[1]}["other"].volume', frame=1)

    def state():
        fcurves = [fc.mute for fc in compat.action_fcurves(scene.animation_data.action,
                                                           compat.active_slot(scene))]
        return (scene.frame_start, scene.frame_end, scene.audio_volume, scene.use_audio, strip.volume,
                strip.pan, strip.mute, other.mute, muted.mute, fcurves)

    before = state()
    got = sa.read_strip(scene, strip, backend="mixdown")
    assert got.samples.size and state() == before
    ref, _ = sf.read(SPEECH, dtype="float32")
    # Unit volume (not the strip's 0.8 or the scene's 0.5), the other strip not heard; the
    # sound begins 0.5 s (trim) - 0.3 s (offset) into the file.
    assert within_one_sample(got.samples, ref[3200:]) <= paths_tolerance(sa, 16000)

    # An error inside the mixdown puts everything back as well.
    def failing(**_kw):
        assert state() != before  # the strip is alone while it mixes
        raise RuntimeError("Error: simulated writer failure")

    fake = types.SimpleNamespace(ops=types.SimpleNamespace(sound=types.SimpleNamespace(mixdown=failing)),
                                 context=bpy.context, app=bpy.app, path=bpy.path)
    monkeypatch.setattr(sa, "bpy", fake)
    with pytest.raises(sa.AudioError, match="cannot mix down the sound of strip 'speech'"):
        sa.read_strip(scene, strip, backend="mixdown")
    assert state() == before


AUD_BLOCKED = """
import sys
sys.modules["aud"] = None  # `import aud` raises ImportError, as on Debian's and Ubuntu's Blender
"""


@needs_audio
def test_without_aud_the_mixdown_is_chosen_and_generate_works(extension, compat, genea2020_rig, monkeypatch):
    sa = extension.module("addon.strip_audio")
    gen = extension.module("addon.generate")
    monkeypatch.setitem(sys.modules, "aud", None)
    assert sa.aud_module() is None
    assert sa.audio_backend() == "mixdown" and sa.has_audio_support()
    scene = _scene(60)  # a 60 fps scene: the keys follow the scene's rate
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    got = sa.read_strip(scene, strip)
    ref, _ = sf.read(SPEECH, dtype="float32")
    assert within_one_sample(got.samples, ref) <= paths_tolerance(sa, 16000)
    job = gen.generate_gestures(bpy.context, armature=genea2020_rig, strip=strip, report=lambda *_: None)
    assert job.action is not None and genea2020_rig.animation_data.action == job.action
    first, last = job.action.frame_range
    # 4 s of speech at 60 fps; the motion ends within two 20 fps model frames (0.1 s, 6 frames)
    assert first == 1 and abs(last - (1 + 4.0 * 60)) <= 6
    # Reading a file without a strip: no aud, so soundfile (or the standard library's WAV reader).
    samples, rate = gen.read_audio_file(str(SPEECH))
    assert rate == 16000 and len(samples) == len(ref)


@pytest.mark.skipif(AUDASPACE, reason="a build without Audaspace (the PyPI 4.2 wheel) is the case")
def test_a_build_without_audaspace_says_so_in_one_clear_error(sa):
    assert sa.audio_backend() is None and not sa.has_audio_support()
    fake = types.SimpleNamespace(type="SOUND", mute=False, sound=object(), name="speech")
    with pytest.raises(sa.AudioError, match="no audio support.*audio file") as err:
        sa.read_strip(bpy.context.scene, fake)
    assert "\n" not in str(err.value)
