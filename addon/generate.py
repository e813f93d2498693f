# SPDX-License-Identifier: GPL-3.0-or-later
"""Generate Gestures: speech -> model (-> motion matching) -> retarget -> keys in a new Action.

The operator, the batch command line and the tests all call this module (docs/architecture.md: thin
operators, the work in functions with keyword options and ``report=`` / ``progress=``).

Everything that can fail is checked before the scene is touched (options, armature, bone
map, motion library, audio, model); the only change to the scene is the final :func:`keyframes.write_rotation_keys`
call, so a cancelled or failed generation leaves the scene exactly as it was.

Timing: the model's frame ``t`` (20 fps) is the motion at ``t / 20`` s after the first
audible sample (docs/features.md); it is resampled to the scene rate (``fps / fps_base``)
and keyed from the strip's first audible frame (or the start-frame override) on.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from ..ddcccae_core.motion import bonemap, bvh, skeleton
from ..ddcccae_core.common import limits
from ..ddcccae_core import matching
from ..ddcccae_core.model import runtime
from ..ddcccae_core.speech import vad
from ..ddcccae_core.common.errors import AudioError, BoneMapError, GestureError
from ..ddcccae_core.motion.retarget import model_to_armature, solve
from ..ddcccae_core.motion.rotations import quat_mul
from . import armature as rig_io
from . import keyframes, library_files, strip_audio
from . import poses as pose_keys

#: Frames the retarget solver handles at once (bounded memory for long audio).
SOLVE_CHUNK = 4096

#: Joints keyed for each choice of the "Bones" option.
BONE_SETS = {
    "ALL": tuple(skeleton.JOINTS),
    "ARMS": tuple(j for j in skeleton.JOINTS if j.startswith(("Left", "Right"))),
    "NO_HEAD": tuple(j for j in skeleton.JOINTS if j not in ("Neck", "Neck1", "Head")),
}


#: Choices of ``GenerateOptions.keep_previous`` (what keyframes.write_rotation_keys accepts).
KEEP_PREVIOUS = ("NLA", "FAKE_USER")


@dataclass(frozen=True)
class GenerateOptions:
    """What a user can choose (the panel's settings, the batch command's flags).

    style: 'matched' (default: the model's output rendered from captured motion of a
    library, ``ddcccae_core.matching``) or 'model' (the paper's D-DCCCAE output as it is).
    library: the motion library 'matched' draws from: '' = the bundled BEAT library, else a
    ``.npz`` path (``//`` = next to the .blend) or the name of one of the user's libraries
    (``library_files.user_library_dir()``). variety: 0..1, 0 favours long continuous clips,
    1 frequent cuts ('matched' only). amplitude: scale of the motion around the
    generation's mean pose (the model's mean for 'model', the library's for 'matched'; 1 = as
    generated). smoothing: 'model': run the model's post-filter autoencoder; 'matched': the
    post-filtered output is the search's query (docs/matching.md). start_frame: first keyed
    frame (None: the strip's first audible frame). bones: 'ALL', 'ARMS' or 'NO_HEAD'.
    bone_map: a preset name ('' = auto-detect). model_dir: a model folder ('' = bundled).
    keep_previous: 'NLA' or 'FAKE_USER'. seed: 0..2**32-1, makes the library search
    deterministic (and seeds stochastic models; the bundled model is deterministic).
    rest: 'matched': rest in pauses of at least ``pause_seconds`` (0.3..10 s; the voice
    activity of the audio, ``ddcccae_core.speech.vad``); 'model' is the paper's output untouched.
    keep_poses: keep the poses keyed in the armature's action (``addon/poses.py``): None (the
    default) when there are any, True (a no-op, reported, when there are none) or False.
    simplify: degrees, 0..45 (``limits.SIMPLIFY_*``): 0 keys every frame (LINEAR, as always);
    above, fewer Bézier keys per bone that play back within that many degrees of the dense
    motion at every frame (``keyframes.write_rotation_keys``, ``ddcccae_core.motion.keyreduce``).
    """

    amplitude: float = 1.0
    smoothing: bool = True
    start_frame: float | None = None
    bones: str = "ALL"
    bone_map: str = ""
    model_dir: str = ""
    keep_previous: str = "NLA"
    seed: int = 0
    action_name: str = ""
    style: str = matching.DEFAULT_STYLE
    library: str = ""
    variety: float = 0.5
    rest: bool = True
    pause_seconds: float = 0.7
    keep_poses: bool | None = None
    simplify: float = 0.0

    def check(self) -> None:
        """GestureError naming the first option of the wrong type or out of range (called
        before anything is read or changed)."""
        def number(name, lo, hi, *, integer=False):
            limits.check_number(getattr(self, name), name, lo, hi, integer=integer)

        def text(name):
            if not isinstance(getattr(self, name), str):
                raise GestureError(f"{name} must be a string, got {getattr(self, name)!r}")

        if self.style not in matching.STYLES:
            raise GestureError(f"style must be one of {', '.join(matching.STYLES)}, not {self.style!r}")
        number("amplitude", limits.AMPLITUDE_MIN, limits.AMPLITUDE_MAX)
        number("variety", 0.0, 1.0)
        number("pause_seconds", limits.PAUSE_SECONDS_MIN, limits.PAUSE_SECONDS_MAX)
        number("simplify", limits.SIMPLIFY_MIN_DEG, limits.SIMPLIFY_MAX_DEG)
        if not isinstance(self.rest, bool):
            raise GestureError(f"rest must be true or false, got {self.rest!r}")
        if self.start_frame is not None:
            number("start_frame", limits.START_FRAME_MIN, limits.START_FRAME_MAX)
        if self.keep_poses is not None and not isinstance(self.keep_poses, bool):
            raise GestureError(f"keep_poses must be true, false or None (when poses exist), got {self.keep_poses!r}")
        if not isinstance(self.smoothing, bool):
            raise GestureError(f"smoothing must be true or false, got {self.smoothing!r}")
        number("seed", 0, limits.SEED_MAX, integer=True)
        if self.bones not in BONE_SETS:
            raise GestureError(f"bones must be one of {', '.join(BONE_SETS)}, not {self.bones!r}")
        if self.keep_previous not in KEEP_PREVIOUS:
            raise GestureError(f"keep_previous must be one of {', '.join(KEEP_PREVIOUS)}, "
                               f"not {self.keep_previous!r}")
        for name in ("bone_map", "model_dir", "action_name", "library"):
            text(name)
        if self.library and self.style != "matched":
            raise GestureError(f"a library is used by style 'matched' only, not by {self.style!r}")


#: The last model loaded, kept while its files are unchanged (Regenerate Range right after
#: Generate reads it once): {(folder, (mtime, size) of model.json and weights.npz): model}.
_MODEL_CACHE: dict = {}


def load_model(model_dir: str = "") -> runtime.GestureModel:
    """``runtime.load_model`` of a model folder ('' = bundled), the last one kept in memory
    while its files are unchanged (the model is read-only)."""
    folder = Path(model_dir) if model_dir else runtime.DEFAULT_MODEL_DIR
    try:
        key = (str(folder.resolve()), tuple((f.stat().st_mtime_ns, f.stat().st_size)
                                            for f in (folder / runtime.MODEL_JSON, folder / runtime.WEIGHTS_NPZ)))
    except OSError:  # missing files: load_model names them
        return runtime.load_model(model_dir or None)
    if key not in _MODEL_CACHE:
        model = runtime.load_model(model_dir or None)
        _MODEL_CACHE.clear()
        _MODEL_CACHE[key] = model
    return _MODEL_CACHE[key]


def read_audio_file(path: str, rate: int = strip_audio.READ_RATE) -> tuple[np.ndarray, int]:
    """Mono float32 samples of an audio file, for scripts without a sound strip.

    Uses Blender's decoder where the build has the ``aud`` module, else soundfile if
    installed, else the standard library's WAV reader (PCM WAV only).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise AudioError(f"audio file not found: {path}")
    if os.path.getsize(path) == 0:
        raise AudioError(f"audio file is empty: {path}")
    aud = strip_audio.aud_module()  # None on Debian's Blender (and the 4.2 wheel)
    if aud is not None:
        try:
            data = aud.Sound(path).rechannel(1).resample(rate, 3).data()
        except Exception as err:
            raise AudioError(f"Blender cannot decode {path}: {err}") from None
        samples = np.ascontiguousarray(data[:, 0], dtype=np.float32)
        sr = rate
    else:
        try:
            import soundfile
        except ImportError:
            soundfile = None
        if soundfile is not None:
            try:
                data, sr = soundfile.read(path, dtype="float32", always_2d=True)
            except Exception as err:
                raise AudioError(f"cannot read {path} as audio: {err}") from None
            samples = data.mean(axis=1)
        else:
            samples, sr = _read_wav_stdlib(path)
    if samples.size == 0:
        raise AudioError(f"audio file has no samples: {path}")
    if not np.isfinite(samples).all():
        raise AudioError(f"audio file contains NaN or Inf samples: {path}")
    return samples, int(sr)


def audio_file_seconds(path: str) -> float:
    """Duration of an audio file (s), from its header where soundfile reads it."""
    if not Path(path).is_file():
        raise AudioError(f"audio file not found: {path}")
    try:
        import soundfile
        return float(soundfile.info(str(path)).duration)
    except ImportError:
        samples, sr = read_audio_file(path)
        return len(samples) / sr
    except Exception as err:  # soundfile's own errors: the file is not audio
        raise AudioError(f"{path}: not a readable audio file ({err})") from None


def _read_wav_stdlib(path: str) -> tuple[np.ndarray, int]:
    import wave

    try:
        with wave.open(path, "rb") as w:
            sr, ch, width, n = w.getframerate(), w.getnchannels(), w.getsampwidth(), w.getnframes()
            raw = w.readframes(n)
    except (wave.Error, EOFError) as err:
        raise AudioError(f"cannot read {path} as a PCM WAV file: {err}") from None
    if width not in (1, 2, 4):
        raise AudioError(f"{path}: {8 * width}-bit WAV is not supported without Blender's audio system")
    dtype = {1: np.uint8, 2: np.int16, 4: np.int32}[width]
    x = np.frombuffer(raw, dtype=dtype).astype(np.float32)
    x = (x - 128) / 128 if width == 1 else x / float(np.iinfo(dtype).max)
    return x.reshape(-1, ch).mean(axis=1), sr


@dataclass
class RigTarget:
    """An armature made ready for keys: checked, bone map resolved, rest pose read.

    Build it with :meth:`prepare` (every check happens there, nothing is changed);
    :meth:`key` then retargets 20 fps positions and writes them into a new Action.
    """

    armature: object
    resolution: bonemap.Resolution
    bone_map: dict
    rig: object
    model_axes: np.ndarray

    @classmethod
    def prepare(cls, armature, *, bone_map: str = "", bones: str = "ALL") -> "RigTarget":
        rig_io.check_armature(armature)
        if bones not in BONE_SETS:
            raise GestureError(f"bones must be one of {', '.join(BONE_SETS)}, not {bones!r}")
        resolution = rig_io.resolve_bone_map(armature, bone_map)
        keep = set(BONE_SETS[bones])
        chosen = {j: b for j, b in resolution.mapping.items() if j in keep}
        if not chosen:
            raise BoneMapError(f"the bone map '{resolution.preset}' maps none of the chosen bones "
                               f"({bones.lower().replace('_', ' ')}) on '{armature.name}'")
        rig = rig_io.read_rig(armature)
        # The axes come from the whole map (both arms, the spine), also when only some
        # bones are keyed.
        return cls(armature, resolution, chosen, rig, model_to_armature(rig, resolution.mapping))

    def solve_keys(self, positions20: np.ndarray, *, start_frame: float, fps: float,
                   head_yaw20: np.ndarray | None = None) -> tuple:
        """Positions ``(T, 45, 3)`` at 20 fps (model space) -> ``(bone names (B), scene
        frames (T',) from start_frame on at the rate fps, quaternions (T', B, 4))``; nothing
        is changed (the solver reads the rest pose taken in :meth:`prepare`). head_yaw20:
        ``(T,)`` radians at 20 fps, a turn of the head bone about its own axis (Y, along the
        bone) on top of the retargeted motion (a listener looking at the speaker; ``addon/scene.py``)."""
        pos = positions20 if abs(fps - 20.0) < 1e-9 else bvh.resample_positions(positions20, 20.0, fps)
        driven = set(self.bone_map.values())
        companions = {b: c for b, c in self.resolution.companions.items() if b in driven}
        # Solved in chunks: the solver's per-frame matrices for every bone of the rig would
        # take gigabytes for an hour of motion; only the keyed bones' quaternions are kept.
        parts, bones = [], None
        for a in range(0, len(pos), SOLVE_CHUNK):
            result = solve(pos[a:a + SOLVE_CHUNK], self.rig, self.bone_map, model_axes=self.model_axes,
                           mapped_parents=self.resolution.mapped_parents, companions=companions)
            bones = result.driven_names()
            index = [result.names.index(b) for b in bones]
            parts.append(result.quaternions[:, index])
        quats = np.concatenate(parts, axis=0)
        head = self.bone_map.get("Head")
        if head_yaw20 is not None and head in bones:
            yaw = np.interp(np.arange(len(pos)) * 20.0 / fps, np.arange(len(head_yaw20)), head_yaw20)
            turn = np.zeros((len(yaw), 4))
            turn[:, 0], turn[:, 2] = np.cos(yaw / 2), np.sin(yaw / 2)  # about the bone's local Y
            i = bones.index(head)
            quats[:, i] = quat_mul(quats[:, i].astype(np.float64), turn)
        frames = float(start_frame) + np.arange(len(pos), dtype=np.float64)
        return bones, frames, quats

    def write_keys(self, keys: tuple, *, action_name: str, keep_previous: str = "NLA",
                   simplify: float = 0.0, keep_frames=None) -> bpy.types.Action:
        """Write :meth:`solve_keys`' answer into a new Action called ``action_name``
        (``simplify``, ``keep_frames``: as :func:`keyframes.write_rotation_keys`)."""
        bones, frames, quats = keys
        if rig_io.prepare_rig(self.armature, self.resolution):  # e.g. Rigify's limbs to FK
            bpy.context.view_layer.update()
        return keyframes.write_rotation_keys(self.armature, action_name, bones, frames, quats,
                                             keep_previous=keep_previous, simplify=simplify,
                                             keep_frames=keep_frames)

    def key(self, positions20: np.ndarray, *, start_frame: float, fps: float, action_name: str,
            keep_previous: str = "NLA") -> bpy.types.Action:
        """Positions ``(T, 45, 3)`` at 20 fps (model space) -> keys at the scene rate ``fps``
        from ``start_frame`` on, in a new Action called ``action_name``."""
        return self.write_keys(self.solve_keys(positions20, start_frame=start_frame, fps=fps),
                               action_name=action_name, keep_previous=keep_previous)


class GestureJob:
    """One generation, run step by step (the modal operator) or at once (:func:`generate_gestures`).

    Construction does every check and reads the audio and model; :meth:`step` runs the model
    chunk by chunk; :meth:`finish` retargets and writes the keys (the only scene change).
    """

    def __init__(self, context, *, armature, strip=None, audio_path=None, options=GenerateOptions(),
                 report=print, chunk_frames: int = 2048, span: tuple[float, float] | None = None,
                 clip: tuple[float, float] | None = None):
        if not isinstance(options, GenerateOptions):
            raise GestureError(f"options must be GenerateOptions, got {type(options).__name__}")
        options.check()
        self.scene = context.scene
        self.options = options
        self.report = report
        self.target = RigTarget.prepare(armature, bone_map=options.bone_map, bones=options.bones)
        self.armature = armature
        self.poses = pose_keys.poses_to_keep(armature, set(self.target.bone_map.values()),
                                             keep=options.keep_poses, report=report)
        # The library file is read (and checked) before the audio and the model: a missing
        # or corrupt library is refused before anything else is done.
        self.library = (library_files.load_library(options.library)
                        if options.style == "matched" else None)
        self.fps = strip_audio.scene_fps(self.scene)

        if strip is not None:
            audio = strip_audio.read_strip(self.scene, strip)
            samples, sr, start = audio.samples, audio.rate, audio.start_frame
            self.name = strip.name
        elif audio_path is not None:
            samples, sr = read_audio_file(audio_path)
            start = float(self.scene.frame_start)
            self.name = Path(audio_path).stem
        else:
            raise AudioError("no sound strip: add one in the Video Sequencer or choose it in the panel")
        self.start_frame = float(options.start_frame) if options.start_frame is not None else start
        if span is not None:  # a scene: silence before and after this voice, so the motion
            # covers the whole scene and the character rests while the others speak
            lead = max(0, int(round((self.start_frame - span[0]) / self.fps * sr)))
            trail = max(0, int(round((span[1] - self.start_frame) / self.fps * sr)) - lead - len(samples))
            samples = np.concatenate([np.zeros(lead, np.float32), np.asarray(samples, np.float32),
                                      np.zeros(trail, np.float32)])
            self.start_frame -= lead / sr * self.fps
        if clip is not None:  # Regenerate Range: only scene frames clip[0]..clip[1] of the audio
            skip = max(0, int(np.floor(clip[0] - self.start_frame)))  # whole frames, so keys stay on them
            a = int(round(skip / self.fps * sr))
            b = min(len(samples), int(np.ceil((clip[1] - self.start_frame) / self.fps * sr)) + 1)
            if b - a < sr // 20:
                raise AudioError(f"frames {clip[0]:g}-{clip[1]:g} hold no audio of '{self.name}'")
            samples = samples[a:b]
            self.start_frame += skip

        model = load_model(options.model_dir)
        if not options.smoothing:
            model = dataclasses.replace(model, postfilter_window=0)
        self.model = model
        self.speech = model.speech_features(samples, sr)
        # who speaks when: the pauses the matched style rests in, and a scene's look at the speaker
        self.voice = vad.fit_frames(vad.voice_activity(samples, sr).speech, len(self.speech))
        voice = self.voice if options.style == "matched" else None
        targets = None
        if self.poses is not None and self.library is not None:  # the search prefers the keyed poses
            targets = self.poses.targets(context, start_frame=self.start_frame, fps=self.fps,
                                         n_frames=len(self.speech), library=self.library,
                                         bone_map=options.bone_map,
                                         joint_of_bone={b: j for j, b in self.target.bone_map.items()})
            if self.poses.unsampled:
                report(f"the keyed poses do not guide the library search ({self.poses.unsampled}); "
                       "they are still kept")
        self.generation = matching.make_generation(
            model, self.speech, style=options.style, library=self.library,
            options=matching.MatchOptions(variety=float(options.variety), seed=int(options.seed),
                                          rest=options.rest, pause_seconds=float(options.pause_seconds)),
            chunk_frames=chunk_frames, voice=voice, poses=targets)
        self.duration = len(samples) / sr
        self._keys = None  # (bones, frames, quaternions) once solved

    @property
    def progress(self) -> float:
        return self.generation.progress

    def step(self) -> bool:
        """Run one model chunk; True when the motion is ready."""
        return self.generation.step()

    def positions(self) -> np.ndarray:
        """Generated positions ``(T, 45, 3)`` at 20 fps, model space, amplitude applied
        about the generation's mean pose (``matching.apply_amplitude``, the one rule)."""
        pos = self.generation.result
        if pos is None:
            raise GestureError("the generation has not finished")
        pos = matching.apply_amplitude(pos, self.generation.mean_pose, self.options.amplitude)
        if self.poses is not None and self.options.style == "matched":  # capture speed near poses
            pos = self.poses.limit(pos, start_frame=self.start_frame, fps=self.fps, library=self.library)
        return pos

    def solve(self, head_yaw20: np.ndarray | None = None) -> tuple:
        """Retarget the finished motion onto the armature and check the keys (every check of
        :func:`keyframes.write_rotation_keys`), changing nothing; :meth:`finish` writes them.
        A scene solves every character before it keys any (all or nothing). head_yaw20: see
        :meth:`RigTarget.solve_keys` (given on the first call; later calls return its keys)."""
        if self._keys is None:
            keys = self.target.solve_keys(self.positions(), start_frame=self.start_frame, fps=self.fps,
                                          head_yaw20=head_yaw20)
            if self.poses is not None:
                keys = self.poses.apply(keys, target=self.target, library=self._speed_library(),
                                        fps=self.fps, report=self.report)
            keyframes.check_rotation_keys(self.armature, *keys, keep_previous=self.options.keep_previous,
                                          simplify=self.options.simplify)
            self._keys = keys
        return self._keys

    def _speed_library(self):
        """The library whose joint speeds bound the blends into poses (the bundled one for 'model')."""
        return self.library if self.library is not None else library_files.load_library("")

    def finish(self, head_yaw20: np.ndarray | None = None) -> bpy.types.Action:
        """Retarget onto the armature and write the keys into a new Action."""
        action = self.target.write_keys(self.solve(head_yaw20), action_name=self.options.action_name or self.name,
                                        keep_previous=self.options.keep_previous,
                                        simplify=self.options.simplify,
                                        keep_frames=self.poses.keep_frames(self._keys[1]) if self.poses is not None else None)
        kept = self.poses.write(action, self.armature) if self.poses is not None else 0
        if self.poses is not None and self.poses.spans:
            self.report(f"kept {self.poses.count - len(self.poses.ignored)} keyed pose(s) "
                        f"({kept} keys) on {len(self.poses.spans)} bone(s)")
        bones = self.target.bone_map
        frames = action.frame_range
        resolution = self.target.resolution
        style = (f"matched from {library_files.library_label(self.options.library)}"
                 if self.options.style == "matched" else "model output")
        self.report(f"keyed {len(bones)} bones, frames {frames[0]:g}–{frames[1]:g} of "
                    f"'{self.armature.name}' into action '{action.name}' ({style}; bone map "
                    f"{resolution.preset}, {len(resolution.unmapped)} joints unmapped)")
        if self.options.simplify:
            curves = keyframes.compat.action_fcurves(action, keyframes.compat.active_slot(self.armature))
            written = sum(len(fc.keyframe_points) for fc in curves)
            dense = len(self._keys[1]) * len(curves)
            self.report(f"simplified to {written} keys, {100 * written / max(dense, 1):.0f}% of a key every "
                        f"frame, within {self.options.simplify:g}° of the dense motion")
        self.action = action
        return action


def generate_gestures(context, *, armature, strip=None, audio_path=None, options=GenerateOptions(),
                      report=print, progress=None):
    """Run a whole generation synchronously (background mode, scripts, tests).

    progress(fraction) is called after every model chunk. Returns the finished
    :class:`GestureJob` (``.action``: the new Action; ``.positions()``: the 20 fps motion).
    Raises GestureError subclasses with a message for the user; the scene is then unchanged.
    """
    return run_job(GestureJob(context, armature=armature, strip=strip, audio_path=audio_path,
                              options=options, report=report), progress)


def run_job(job, progress=None):
    """Step a job (``step() -> bool``, ``progress``, ``finish()``: a :class:`GestureJob` or a
    scene's) to its end synchronously, calling ``progress(fraction)`` after every step and
    with 1.0 at the end; returns the finished job."""
    while not job.step():
        if progress is not None:
            progress(job.progress)
    if progress is not None:
        progress(1.0)
    job.finish()
    return job
