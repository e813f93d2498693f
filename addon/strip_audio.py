# SPDX-License-Identifier: GPL-3.0-or-later
"""Read the audible samples of a Video Sequencer sound strip with Blender's own audio.

Two ways, both Blender's decoder (Audaspace + FFmpeg), so a strip that plays in Blender can be
turned into gestures:

* ``aud``, Blender's Python audio module, where the build ships it (blender.org builds and the
  PyPI wheels): the strip's file is decoded, cut to the audible part and mixed to mono in
  memory, then resampled with ``ddcccae_core.speech.audio.resample``. Packed sounds are written to a temporary file first (Audaspace reads
  files, not memory).
* ``mixdown`` where the build has Audaspace but no ``aud`` module (Debian's and Ubuntu's
  Blender): the strip alone is mixed down with ``bpy.ops.sound.mixdown`` over its audible
  frames to a temporary mono 16-bit PCM WAV at the sound's own rate, read with the standard
  library's ``wave`` and resampled with ``ddcccae_core.speech.audio.resample``. Every scene
  setting this touches (other strips' mute, the frame range, volumes, pan, the scene's
  audio mute) is put back, also on an error.

:func:`audio_backend` chooses: ``aud`` when both exist (it touches nothing of the scene and
writes no file for unpacked sounds; both give the same samples, docs/blender.md, "Audio from
a strip"), else ``mixdown``, else None (the PyPI 4.2 wheel has no Audaspace at all).

Relative (``//``) and library paths are resolved with ``bpy.path.abspath``.

Timing (timeline frames at the scene rate ``fps / fps_base``):
    the strip's content starts at ``frame_start``; ``sound_offset`` (seconds) moves the sound
    later within the strip (Blender plays sound time ``(frame - frame_start) / fps -
    sound_offset`` at a frame: measured with the mixdown on 4.5 and 5.0, a strip with offset
    0.3 s starts with 0.3 s of silence). The audible part is ``[frame_final_start,
    frame_final_end)`` after the trims (``frame_offset_start`` / ``frame_offset_end``).
    :func:`read_strip` returns the samples heard in that range, from the first one of the
    file heard, and the timeline frame (a float) where that one plays.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import wave
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from ..ddcccae_core.common import limits
from ..ddcccae_core.common.errors import AudioError
from ..ddcccae_core.speech import audio as core_audio
from . import compat

#: Samples per mixing block of the mixdown (Blender's default): Audaspace ramps a sound's
#: volume in and out over one block, and writes whole blocks.
MIXDOWN_ACCURACY = 1024

#: Sample rate the add-on reads strips at: enough for both feature streams
#: (MFCC's mel bank stops at 8 kHz; the waveform stream uses 4 kHz).
READ_RATE = 16000


@dataclass(frozen=True)
class StripAudio:
    """Samples of one sound strip: ``samples`` (n,) float32 mono at ``rate`` Hz; the first
    sample plays at timeline frame ``start_frame`` (float) of a scene running at ``fps``."""

    samples: np.ndarray
    rate: int
    start_frame: float
    fps: float
    name: str

    @property
    def duration(self) -> float:
        """Seconds."""
        return len(self.samples) / self.rate


def scene_fps(scene) -> float:
    """The scene frame rate as the user set it (23.976 = 24000/1001, 29.97, 25, 60 …)."""
    return scene.render.fps / scene.render.fps_base


def aud_module():
    """Blender's ``aud`` module, or None where the build ships none (Debian's and Ubuntu's
    Blender have Audaspace but no ``aud``; the PyPI 4.2 wheel has neither)."""
    try:
        import aud
    except ImportError:
        return None
    return aud


def _can_mix_down() -> bool:
    """``bpy.ops.sound.mixdown`` can write a WAV: Audaspace with a file writer (FFmpeg or
    libsndfile). Without Audaspace the operator exists but has no format options and fails."""
    options = bpy.app.build_options
    if not (getattr(options, "audaspace", False)
            and (getattr(options, "codec_ffmpeg", False) or getattr(options, "codec_sndfile", False))):
        return False
    return "container" in bpy.ops.sound.mixdown.get_rna_type().properties.keys()


def audio_backend() -> str | None:
    """How this Blender reads a strip: ``"aud"``, ``"mixdown"`` or None (no audio at all)."""
    if not getattr(bpy.app.build_options, "audaspace", False):
        return None
    if aud_module() is not None:
        return "aud"
    return "mixdown" if _can_mix_down() else None


def has_audio_support() -> bool:
    """True when this Blender can read a sound strip (:func:`audio_backend` is not None);
    False on builds without Audaspace (the PyPI bpy 4.2 wheel is one)."""
    return audio_backend() is not None


NO_AUDIO_MESSAGE = ("this Blender build has no audio support (Audaspace): it cannot read sound "
                    "strips; give the speech as an audio file instead (batch.py generate --audio)")


def _sound_path(sound, *, unpack: bool = True) -> tuple[str, str | None]:
    """(path to read, temporary file to delete afterwards or None). ``unpack``: a packed
    sound is written to a temporary file (aud reads files); else its stored name is given
    (the mixdown plays packed sounds itself)."""
    if sound.packed_file is not None and not unpack:
        if not sound.packed_file.size:
            raise AudioError(f"sound '{sound.name}' is packed but empty")
        return sound.filepath or sound.name, None
    if sound.packed_file is not None:
        data = sound.packed_file.data
        if not data:
            raise AudioError(f"sound '{sound.name}' is packed but empty")
        suffix = Path(sound.filepath).suffix or ".bin"
        fd, tmp = tempfile.mkstemp(prefix="ddcccae_", suffix=suffix, dir=bpy.app.tempdir or None)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return tmp, tmp
    path = bpy.path.abspath(sound.filepath, library=sound.library)
    if not path:
        raise AudioError(f"sound '{sound.name}' has no file path")
    if not os.path.isfile(path):
        raise AudioError(f"the file of sound '{sound.name}' is missing: {path}")
    if os.path.getsize(path) == 0:
        raise AudioError(f"the file of sound '{sound.name}' is empty: {path}")
    return path, None


def mute_reason(scene, strip) -> str | None:
    """Why ``strip`` plays no sound in ``scene`` (the strip or its channel muted), or None."""
    if strip.mute:
        return (f"sound strip '{strip.name}' is muted: unmute it (the speaker icon in the "
                f"Sequencer) or choose another strip")
    channels = getattr(scene.sequence_editor, "channels", None)  # top-level strips' channels
    if channels is not None and 0 <= strip.channel < len(channels) and channels[strip.channel].mute \
            and any(s.name == strip.name for s in compat.sequencer_strips(scene)):
        return (f"channel {strip.channel} of sound strip '{strip.name}' is muted: unmute the "
                f"channel in the Sequencer or choose another strip")
    return None


def _audible_span(scene, strip) -> tuple[float, float, float]:
    """``(fps, t0, length)``: the scene rate, the sound time (s) at the first audible frame
    (negative: the strip starts before its file does) and the audible length (s)."""
    fps = scene_fps(scene)
    t0 = (strip.frame_final_start - strip.frame_start) / fps - getattr(strip, "sound_offset", 0.0)
    length = (strip.frame_final_end - strip.frame_final_start) / fps
    max_seconds = limits.MAX_FRAMES / limits.MODEL_FPS  # the longest motion generated in one run
    if length > max_seconds:
        raise AudioError(f"sound strip '{strip.name}' is {length / 3600.0:.1f} h long, more than the "
                         f"{max_seconds / 3600.0:.1f} h generated in one run (docs/limits.md); split it")
    return fps, t0, length


def read_strip(scene, strip, *, rate: int = READ_RATE, backend: str | None = None) -> StripAudio:
    """Audible samples of ``strip`` (a sound strip of ``scene``), mono, resampled to ``rate``.

    ``backend``: ``"aud"`` or ``"mixdown"`` to force one (tests), else :func:`audio_backend`.
    Raises AudioError (with the strip's name) for a movie or other non-sound strip, a muted
    strip, a missing/empty/corrupt file, an unsupported container, or a build of Blender
    without audio support.
    """
    if getattr(strip, "type", None) != "SOUND":
        raise AudioError(f"strip '{strip.name}' is a {strip.type.lower()} strip, not a sound strip")
    backend = backend or audio_backend()
    if backend is None:
        raise AudioError(NO_AUDIO_MESSAGE)
    muted = mute_reason(scene, strip)
    if muted:
        raise AudioError(muted)
    if strip.sound is None:
        raise AudioError(f"sound strip '{strip.name}' has no sound")
    fps, t0, length = _audible_span(scene, strip)
    path, tmp = _sound_path(strip.sound, unpack=backend == "aud")
    try:
        if backend == "aud":
            samples = _read_with_aud(strip, path, t0, length, rate)
        else:
            samples = _read_with_mixdown(scene, strip, path, fps, t0, length, rate)
    finally:
        if tmp:
            os.unlink(tmp)
    if samples.size == 0:
        raise AudioError(f"sound strip '{strip.name}' has no audible samples")
    if not np.isfinite(samples).all():
        raise AudioError(f"the sound of strip '{strip.name}' contains NaN or Inf samples")
    # A negative sound time (content before the file starts) plays silence first.
    start_frame = strip.frame_final_start + max(-t0, 0.0) * fps
    return StripAudio(samples=samples, rate=rate, start_frame=float(start_frame), fps=fps,
                      name=strip.name)


def _read_with_aud(strip, path: str, t0: float, length: float, rate: int) -> np.ndarray:
    aud = aud_module()
    if aud is None:
        raise AudioError("Blender's 'aud' module is not in this build: " + NO_AUDIO_MESSAGE)
    try:
        sound = aud.Sound(path)
        n_channels = sound.specs[1]
        if t0 + length <= 0.0:
            raise AudioError(f"sound strip '{strip.name}' plays none of its sound: its Sound Offset "
                             f"moves the sound past the strip's end")
        native = int(sound.specs[0])
        sound = sound.limit(max(t0, 0.0), t0 + length)
        if n_channels != 1:
            sound = sound.rechannel(1)
        data = sound.data()
    except Exception as err:  # aud raises its own 'aud.error' type
        raise AudioError(f"Blender cannot decode the sound of strip '{strip.name}' "
                         f"({Path(path).name}): {err}") from None
    samples = np.ascontiguousarray(data[:, 0] if data.ndim == 2 else data, dtype=np.float32)
    # The core's resampler, as the mixdown path uses: both paths then differ by the mixdown's
    # 16-bit PCM only (docs/blender.md, "Audio from a strip").
    return core_audio.resample(samples, native, rate) if samples.size else samples


@contextlib.contextmanager
def _solo(scene, strip):
    """Only ``strip`` audible in ``scene``, at unit volume and centre pan, over its audible
    frames; everything changed is put back on leaving, also on an error."""
    saved = []  # (owner, attribute, value) in the order they were changed

    def put(owner, attr, value):
        saved.append((owner, attr, getattr(owner, attr)))
        setattr(owner, attr, value)

    try:
        strips = compat.sequencer_strips(scene, include_meta_children=True)
        holders = {m.name for m in strips if m.type == 'META'
                   and strip.name in {c.name for c in _meta_children(m)}}
        for other in strips:
            if other.name != strip.name and other.name not in holders and not other.mute:
                put(other, "mute", True)
        for meta in strips:
            if meta.name in holders and meta.mute:
                put(meta, "mute", False)
        put(scene, "use_audio", True)  # True: the sequencer plays audio
        put(scene, "audio_volume", 1.0)
        put(strip, "volume", 1.0)
        put(strip, "pan", 0.0)
        # Animated volume or pan would override the values above while mixing.
        anim = scene.animation_data
        if anim is not None and anim.action is not None:
            for fc in compat.action_fcurves(anim.action, compat.active_slot(scene)):
                if fc.data_path.endswith(("volume", "pan", ".mute")) and not fc.mute:
                    put(fc, "mute", True)
        put(scene, "frame_start", int(strip.frame_final_start))
        put(scene, "frame_end", int(strip.frame_final_end) - 1)  # inclusive
        yield
    finally:
        for owner, attr, value in reversed(saved):
            setattr(owner, attr, value)


def _meta_children(meta) -> list:
    out = []
    for child in getattr(meta, compat.sequencer_collection_names()[0]):
        out.append(child)
        if child.type == 'META':
            out.extend(_meta_children(child))
    return out


def _read_with_mixdown(scene, strip, path: str, fps: float, t0: float, length: float,
                       rate: int) -> np.ndarray:
    """The strip alone mixed down by Blender to a temporary mono 16-bit PCM WAV at the sound's
    own rate (so Blender's mixer does not resample), read with ``wave``, resampled to ``rate``.
    16-bit: wider PCM is written as WAVE_FORMAT_EXTENSIBLE, which ``wave`` reads only from
    Python 3.12 on; 16 bits quantise by at most 2^-16 of full scale, far below what the
    features can tell (docs/blender.md, "Audio from a strip")."""
    native = int(strip.sound.samplerate)
    if not limits.SAMPLE_RATE_MIN <= native <= limits.SAMPLE_RATE_MAX:
        raise AudioError(f"Blender cannot decode the sound of strip '{strip.name}' ({Path(path).name}): "
                         f"sample rate {native} Hz (a missing or unreadable file reads as 0)")
    fd, wav_path = tempfile.mkstemp(prefix="ddcccae_mix_", suffix=".wav", dir=bpy.app.tempdir or None)
    os.close(fd)
    try:
        if t0 + length <= 0.0:
            raise AudioError(f"sound strip '{strip.name}' plays none of its sound: its Sound Offset "
                             f"moves the sound past the strip's end")
        with _solo(scene, strip):
            try:
                with bpy.context.temp_override(scene=scene):
                    result = bpy.ops.sound.mixdown(
                        filepath=wav_path, check_existing=False, relative_path=False,
                        container='WAV', codec='PCM', format='S16', channels='MONO',
                        mixrate=native, accuracy=MIXDOWN_ACCURACY, split_channels=False)
            except RuntimeError as err:
                raise AudioError(f"Blender cannot mix down the sound of strip '{strip.name}' "
                                 f"({Path(path).name}): {str(err).strip()}") from None
        if result != {'FINISHED'}:
            raise AudioError(f"Blender did not mix down the sound of strip '{strip.name}' ({result})")
        try:
            with wave.open(wav_path, "rb") as w:
                if w.getsampwidth() != 2 or w.getnchannels() != 1:
                    raise AudioError(f"Blender's mixdown of strip '{strip.name}' is not mono 16-bit PCM")
                got_rate, data = w.getframerate(), w.readframes(w.getnframes())
        except (wave.Error, EOFError) as err:
            raise AudioError(f"Blender's mixdown of strip '{strip.name}' is not a readable WAV: {err}") from None
    finally:
        os.unlink(wav_path)
    # Audaspace writes a float f as the int16 (int)(32767 f) (clamped): undo that scale.
    samples = np.frombuffer(data, dtype="<i2").astype(np.float32) / np.float32(32767.0)
    # Blender's mixdown starts at sample trunc(frame_start * rate / fps) and places the strip's
    # sound on that grid to the nearest sample; what it renders past the last frame (it writes
    # whole blocks of `accuracy` samples) is cut. A sound that begins after the first audible
    # frame (Sound Offset) starts with silence, which is left out as the aud path leaves it out
    # (start_frame says where the sound begins).
    grid = int(strip.frame_final_start * got_rate / fps)
    first = int(round((strip.frame_final_start / fps + max(-t0, 0.0)) * got_rate)) - grid
    last = int(round((strip.frame_final_start / fps + length) * got_rate)) - grid
    samples = samples[max(first, 0):max(last, 0)]
    if samples.size == 0:
        return samples
    return core_audio.resample(samples, got_rate, rate).astype(np.float32, copy=False)
