# SPDX-License-Identifier: GPL-3.0-or-later
"""Read the audible samples of a Video Sequencer sound strip through Blender's audio module.

Blender's own decoder (``aud``, Audaspace + FFmpeg) reads every format Blender plays, so a
strip that plays in Blender can be turned into gestures. Packed sounds are written to a
temporary file first (Audaspace reads files, not memory); relative (``//``) and library
paths are resolved with ``bpy.path.abspath``.

Timing (timeline frames at the scene rate ``fps / fps_base``):
    the strip's content starts at ``frame_start`` (sound time 0 + ``sound_offset`` seconds);
    the audible part is ``[frame_final_start, frame_final_end)`` after the trims
    (``frame_offset_start`` / ``frame_offset_end``). :func:`read_strip` returns exactly the
    samples heard in that range and the timeline frame (a float) where the first one plays.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from ..ddcccae_core.common.errors import AudioError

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


def has_audio_support() -> bool:
    """False on Blender builds without Audaspace (the PyPI bpy 4.2 wheel is one)."""
    return bool(getattr(bpy.app.build_options, "audaspace", False))


def _sound_path(sound) -> tuple[str, str | None]:
    """(path to read, temporary file to delete afterwards or None)."""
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


def read_strip(scene, strip, *, rate: int = READ_RATE) -> StripAudio:
    """Audible samples of ``strip`` (a sound strip of ``scene``), mono, resampled to ``rate``.

    Raises AudioError (with the strip's name) for a movie or other non-sound strip, a muted
    strip, a missing/empty/corrupt file, an unsupported container, or a build of Blender
    without audio support.
    """
    if getattr(strip, "type", None) != "SOUND":
        raise AudioError(f"strip '{strip.name}' is a {strip.type.lower()} strip, not a sound strip")
    if strip.mute:
        raise AudioError(f"sound strip '{strip.name}' is muted")
    if strip.sound is None:
        raise AudioError(f"sound strip '{strip.name}' has no sound")
    if not has_audio_support():
        raise AudioError("this Blender build has no audio support (Audaspace); "
                         "pass the audio file instead")
    import aud  # only inside Blender with Audaspace

    fps = scene_fps(scene)
    # Sound time (s) at the first audible frame, and the audible length (s).
    t0 = (strip.frame_final_start - strip.frame_start) / fps + getattr(strip, "sound_offset", 0.0)
    length = (strip.frame_final_end - strip.frame_final_start) / fps
    path, tmp = _sound_path(strip.sound)
    try:
        try:
            sound = aud.Sound(path)
            n_channels = sound.specs[1]
            sound = sound.limit(max(t0, 0.0), max(t0, 0.0) + length)
            if n_channels != 1:
                sound = sound.rechannel(1)
            data = sound.resample(rate, 3).data()
        except Exception as err:  # aud raises its own 'aud.error' type
            raise AudioError(f"Blender cannot decode the sound of strip '{strip.name}' "
                             f"({Path(path).name}): {err}") from None
    finally:
        if tmp:
            os.unlink(tmp)
    samples = np.ascontiguousarray(data[:, 0] if data.ndim == 2 else data, dtype=np.float32)
    if samples.size == 0:
        raise AudioError(f"sound strip '{strip.name}' has no audible samples")
    if not np.isfinite(samples).all():
        raise AudioError(f"the sound of strip '{strip.name}' contains NaN or Inf samples")
    # A negative sound time (content before the file starts) plays silence first.
    start_frame = strip.frame_final_start + max(-t0, 0.0) * fps
    return StripAudio(samples=samples, rate=rate, start_frame=float(start_frame), fps=fps,
                      name=strip.name)
