"""Reading a sound strip's audible samples through Blender's audio module (addon.strip_audio)."""

import shutil
import subprocess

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
    scene = _scene(24000, 1001.0)  # 23.976 fps
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    strip.sound_offset = 1.0
    got = sa.read_strip(scene, strip)
    assert got.fps == pytest.approx(24000 / 1001)
    ref, _ = sf.read(SPEECH, dtype="float32")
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


@needs_audio
def test_bad_strips_get_clear_errors(sa, compat, tmp_path):
    from_core = sa.AudioError
    scene = _scene(24)
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    strip.mute = True
    with pytest.raises(from_core, match="muted"):
        sa.read_strip(scene, strip)
    strip.mute = False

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
