"""The motion library itself: :class:`MotionLibrary` (positions ``(N, 45, 3)`` float32 cm at
20 fps in model space, clips, joint mask, bone lengths, manifest, optional speech features),
the format's constants and bounds, and :func:`describe`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ... import DEFAULT_MODEL_DIR
from ...common.errors import LibraryError
from ...motion import skeleton
from ...motion.skeleton import JOINTS, N_JOINTS
from ...motion.proportions import bone_lengths
from ...common.limits import MODEL_FPS


FORMAT = "ddcccae-gestures-library"


FORMAT_VERSION = 2            # written when the library holds speech; version 1 otherwise


READ_VERSIONS = (1, 2)


#: Speech a library may store per frame (``build(speech=True)``): MFCC12_E_D_A, 20 fps.
SPEECH_FEATURES, SPEECH_DIMS = "mfcc", 39


#: A source's audio may differ from its motion in length by at most this (s).
SPEECH_LENGTH_TOLERANCE_S = 0.5


AUDIO_BESIDE = (".wav", ".flac", ".ogg")


FPS = MODEL_FPS


#: The bundled library: the BEAT take 2_scott_0_1_1 and its mirror image (CC BY-NC 4.0).
BUNDLED_LIBRARY = DEFAULT_MODEL_DIR / "library.npz"


#: Joints every library source must carry: without both arm chains there is nothing to match.
REQUIRED_JOINTS = tuple(f"{s}{j}" for s in ("Right", "Left") for j in ("Arm", "ForeArm", "Hand"))


#: Upper arm + forearm lengths (cm) that ``describe`` accepts without a units warning.
PLAUSIBLE_ARM_CM = (30.0, 100.0)


#: Most frames a library may hold (12 h at 20 fps, 467 MB of float32 positions): bounds what
#: a file or a folder of sources can make the loader or builder allocate.
MAX_FRAMES = int(12 * 3600 * FPS)


#: Largest manifest member accepted (bytes of JSON).
MAX_MANIFEST_BYTES = 16 * 1024 * 1024


#: Longest licence text kept per source (characters).
MAX_LICENCE_CHARS = 4000


_ARRAYS = ("positions", "clip_starts", "joint_mask", "bone_lengths", "manifest", "speech")


class LibraryCancelled(LibraryError):
    """The build was cancelled (``cancel()`` returned True); nothing was written."""


@dataclass(frozen=True, eq=False)  # arrays inside: compare fields explicitly
class MotionLibrary:
    """Captured motion in model space, cut into clips.

    positions: ``(N, 45, 3)`` float32, 20 fps, Hips-relative, BVH axes (Y up), cm, one
        skeleton (every clip re-proportioned to ``bone_lengths``).
    clip_starts: ``(C+1,)`` int64 ascending, ``clip_starts[0] == 0``, ``clip_starts[-1] == N``;
        clip ``c`` is frames ``[clip_starts[c], clip_starts[c+1])``, at least one frame each.
        A mirrored copy is its own clip; continuation never crosses a boundary.
    joint_mask: ``(45,)`` bool, joints every clip really carries; the others are filled in
        and the search must ignore them.
    manifest: JSON-able dict (format, format_version, fps, joints, frames, clips, seconds,
        sources: one entry per clip ``{name, frames, seconds, mirrored, licence, ...}``).
    bone_lengths: ``(45,)`` float32 reference length (cm) of each joint's bone from its
        parent (Spine: from the Hips); None = measured from the first clip.
    speech: ``(N, 39)`` float32 MFCC12_E_D_A of each frame's speech (its source's audio,
        row t the 100 ms frame from t/20 s), zeros for clips without speech
        (``manifest["sources"][c]["speech"]`` is false); None for a motion-only library.
    """

    positions: np.ndarray
    clip_starts: np.ndarray
    joint_mask: np.ndarray
    manifest: dict
    bone_lengths: np.ndarray | None = field(default=None)
    speech: np.ndarray | None = field(default=None)

    def __post_init__(self):
        p = np.asarray(self.positions)
        if p.dtype != np.float32 or p.ndim != 3 or p.shape[1:] != (N_JOINTS, 3):
            raise LibraryError(f"library positions must be (N, {N_JOINTS}, 3) float32, "
                               f"got {p.shape} {p.dtype}")
        if p.shape[0] == 0:
            raise LibraryError("the library has no frames")
        if p.shape[0] > MAX_FRAMES:
            raise LibraryError(f"the library has {p.shape[0]} frames, more than the "
                               f"{MAX_FRAMES} ({MAX_FRAMES / FPS / 3600:.0f} h) a library may hold")
        if not np.all(np.isfinite(p)):
            raise LibraryError("library positions contain NaN or infinite values")
        starts = np.asarray(self.clip_starts)
        if starts.dtype != np.int64 or starts.ndim != 1 or len(starts) < 2 or starts[0] != 0 \
                or starts[-1] != p.shape[0] or np.any(np.diff(starts) < 1):
            raise LibraryError(f"clip_starts must be (C+1,) int64 from 0 to {p.shape[0]}, strictly "
                               f"ascending; got {starts.shape} {starts.dtype}")
        mask = np.asarray(self.joint_mask)
        if mask.dtype != np.bool_ or mask.shape != (N_JOINTS,):
            raise LibraryError(f"joint_mask must be ({N_JOINTS},) bool, got {mask.shape} {mask.dtype}")
        lacking = [j for j in REQUIRED_JOINTS if not mask[skeleton.JOINT_INDEX[j]]]
        if lacking:
            raise LibraryError(f"the library's skeleton lacks the arm joints {', '.join(lacking)}")
        if self.bone_lengths is None:
            lengths = bone_lengths(p[starts[0]:starts[1]]).astype(np.float32)
        else:
            lengths = np.asarray(self.bone_lengths)
            if lengths.dtype != np.float32 or lengths.shape != (N_JOINTS,) or \
                    not np.all(np.isfinite(lengths)) or np.any(lengths < 0):
                raise LibraryError(f"bone_lengths must be ({N_JOINTS},) finite float32 >= 0, "
                                   f"got {lengths.shape} {lengths.dtype}")
        if not isinstance(self.manifest, dict):
            raise LibraryError("the library manifest must be a dict")
        if self.speech is not None:
            sp = np.asarray(self.speech)
            if sp.dtype != np.float32 or sp.shape != (p.shape[0], SPEECH_DIMS) or not np.all(np.isfinite(sp)):
                raise LibraryError(f"library speech must be ({p.shape[0]}, {SPEECH_DIMS}) finite float32, "
                                   f"got {sp.shape} {sp.dtype}")
            value = np.ascontiguousarray(sp).view()
            value.flags.writeable = False
            object.__setattr__(self, "speech", value)
        for name, value in (("positions", p), ("clip_starts", starts), ("joint_mask", mask),
                            ("bone_lengths", lengths)):
            value = np.ascontiguousarray(value).view()  # a view: the caller's array keeps its flags
            value.flags.writeable = False  # frozen means frozen: clips handed out stay intact
            object.__setattr__(self, name, value)

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_clips(self) -> int:
        return int(len(self.clip_starts) - 1)

    @property
    def seconds(self) -> float:
        return self.n_frames / FPS

    def clip(self, c: int) -> np.ndarray:
        """``(T_c, 45, 3)`` positions of clip ``c`` (a read-only view)."""
        if not 0 <= c < self.n_clips:
            raise LibraryError(f"clip {c} out of range (the library has {self.n_clips})")
        return self.positions[self.clip_starts[c]:self.clip_starts[c + 1]]

    def speech_frames(self) -> np.ndarray:
        """``(N,)`` bool: frames whose speech the library holds (none for a motion-only one)."""
        if self.speech is None:
            return np.zeros(self.n_frames, bool)
        has = np.array([s.get("speech") is True for s in self.manifest.get("sources", [])], bool)
        return np.repeat(has, np.diff(self.clip_starts)) if len(has) == self.n_clips \
            else np.zeros(self.n_frames, bool)

    def clip_index(self) -> np.ndarray:
        """``(N,)`` int64: the clip each frame belongs to."""
        return np.repeat(np.arange(self.n_clips, dtype=np.int64), np.diff(self.clip_starts))


def describe(library: MotionLibrary) -> str:
    """What ``library info`` prints: size, clips, joints carried, reference, sources."""
    m = library.manifest
    carried = int(library.joint_mask.sum())
    missing = [j for j, c in zip(JOINTS, library.joint_mask) if not c]
    for side in ("Right", "Left"):  # "RightHand fingers" for all 15 of a hand
        fingers = [j for j in JOINTS if j.startswith(f"{side}Hand") and j != f"{side}Hand"]
        if all(f in missing for f in fingers):
            at = missing.index(fingers[0])
            missing = missing[:at] + [f"{side}Hand fingers (15)"] + [j for j in missing[at:] if j not in fingers]
    lengths = library.bone_lengths
    arm = float(sum(lengths[skeleton.JOINT_INDEX[f"Left{j}"]] for j in ("ForeArm", "Hand")))
    plausible = PLAUSIBLE_ARM_CM[0] <= arm <= PLAUSIBLE_ARM_CM[1]
    clips = library.n_clips
    n_idle = sum(s.get("idle") is True for s in m["sources"])
    lines = [
        f"motion library ({m.get('format')} version {m.get('format_version')})",
        f"  {library.n_frames} frames at {FPS:g} fps = {library.seconds:.1f} s in {clips} "
        f"clip{'s' if clips != 1 else ''} ({sum(bool(s.get('mirrored')) for s in m['sources'])} mirrored"
        + (f", {n_idle} idle)" if n_idle else ")"),
        f"  joints carried: {carried} of {N_JOINTS}"
        + (f" (filled in, ignored by the search: {', '.join(missing)})" if missing else ""),
        f"  reference skeleton: {m.get('reference', {}).get('source', '?')} "
        f"(left upper arm + forearm {arm:.1f} cm"
        + (")" if plausible else f"; an adult's is 45-70 cm: the first source is probably not in "
                                 f"centimetres or metres)"),
        "  sources:",
    ]
    if not any(s.get("idle") is True for s in m["sources"]):
        lines.insert(-1, "  no idle clips: in pauses the matched style plays the library's calmest motion "
                         "(library build --idle FILE or --derive-idle adds them)")
    for c, s in enumerate(m["sources"]):
        flag = (" (mirror)" if s.get("mirrored") else "") + (" [idle: played in pauses]" if s.get("idle") is True else "")
        lines.append(f"    {c:3d}  {s.get('name')}{flag}: {s.get('frames')} frames, "
                     f"{s.get('seconds')} s, joint map {s.get('joint_map', '-')}, "
                     f"licence: {s.get('licence') or 'not given'}")
        g = s.get("gesture")
        if isinstance(g, dict):  # a vocabulary's labelled clip (vocabulary.py)
            lines.append(f"           gesture {g.get('label')}:{g.get('style')}, stroke at "
                         f"{g.get('stroke', 0) / FPS:.2f} s, drives {g.get('chains')}")
    return "\n".join(lines)
