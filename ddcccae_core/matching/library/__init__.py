"""Motion libraries: real captured motion in the model's space, for motion matching.

Runs inside Blender too (the add-on builds libraries from BVH files and actions), so it uses
numpy and the standard library only.

A library is ``positions (N, 45, 3)`` float32 at 20 fps in model space (``skeleton.JOINTS``,
Hips-relative, BVH axes, Y up, centimetres) cut into clips (``clip_starts``), a joint mask
(joints the sources really carry; the others are filled in and the search ignores them),
the reference bone lengths every clip was re-proportioned to, and a JSON manifest (sources,
frame counts, licence per source, format version). Decisions (``docs/matching.md``,
"Motion library"):

* **Units.** A clip whose arm chain (upper arm + forearm, mean of both sides) is shorter
  than 5 units is taken to be in metres and scaled by 100; anything else is taken as
  centimetres (the BEAT, Trinity and ZEGGS captures are).
* **Filled joints.** Processed parent first. A joint the source lacks that lies between two
  joints it has along the primary chain (Spine1-3, Neck, Neck1 between Spine and Head; a
  Shoulder between Spine3 and Arm) takes its place on the Trinity rest chain between them,
  turned (smallest rotation) and scaled so that the chain's ends land on the two carried
  joints. A joint with nothing carried below it (fingers, a missing Head) takes its Trinity rest offset, turned by the smallest
  rotation that carries the Trinity rest direction of the nearest bone above it onto that
  bone's direction in the frame, and scaled by that bone's length ratio; "that bone" is the
  nearest one whose both ends are carried, so a filled hand keeps its rest shape. Twist is
  unknown from positions, so filled fingers only follow the forearm; they are masked out.
* **Joints on their parent.** A mapped joint whose bone is shorter than 1 % of the arm
  chain (PyMO's HandThumb1 sits exactly on the Hand) carries no direction: it is filled in
  and masked out as if the source lacked it (``joints_on_parent`` in the manifest).
* **Proportions.** Every clip is re-proportioned to one reference skeleton, the first
  clip's own bone lengths (median over its frames, after unit scaling and filling): each
  bone vector ``p[j] - p[parent]`` is scaled by ``reference / clip median`` and the chain
  rebuilt from the Hips outwards, so directions are kept and the lengths become the
  reference's. A clip whose lengths already are the reference's is stored unchanged, so a
  library of one source holds exactly that source's positions.
* **Mirroring.** A mirrored copy (``skeleton.mirror_positions`` of the re-proportioned clip)
  is its own clip, right after its original. Its left and right bone lengths are the
  reference's swapped.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from ...motion import skeleton
from ...common.errors import GestureError, LibraryError
from ...motion.skeleton import JOINTS, N_JOINTS, PARENTS
from ... import DEFAULT_MODEL_DIR

FORMAT = "ddcccae-gestures-library"
FORMAT_VERSION = 2            # written when the library holds speech; version 1 otherwise
READ_VERSIONS = (1, 2)
#: Speech a library may store per frame (``build(speech=True)``): MFCC12_E_D_A, 20 fps.
SPEECH_FEATURES, SPEECH_DIMS = "mfcc", 39
#: A source's audio may differ from its motion in length by at most this (s).
SPEECH_LENGTH_TOLERANCE_S = 0.5
AUDIO_BESIDE = (".wav", ".flac", ".ogg")
FPS = 20.0
#: The bundled library: the BEAT take 2_scott_0_1_1 and its mirror image (CC BY-NC 4.0).
BUNDLED_LIBRARY = DEFAULT_MODEL_DIR / "library.npz"

#: Joints every library source must carry: without both arm chains there is nothing to match.
REQUIRED_JOINTS = tuple(f"{s}{j}" for s in ("Right", "Left") for j in ("Arm", "ForeArm", "Hand"))
#: An arm chain (upper arm + forearm) shorter than this many units means the clip is in metres.
METRES_BELOW = 5.0
#: A carried joint whose bone is shorter than this fraction of the arm chain (upper arm +
#: forearm) sits on its parent: it is filled in and masked out like a joint the source lacks.
ON_PARENT_FRACTION = 0.01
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


def _bone_vectors(p: np.ndarray) -> np.ndarray:
    """``(..., 45, 3)`` vector of each joint from its parent (from the Hips origin for Spine)."""
    out = p - p[..., np.maximum(PARENTS, 0), :]
    out[..., PARENTS < 0, :] = p[..., PARENTS < 0, :]
    return out


def bone_lengths(positions: np.ndarray) -> np.ndarray:
    """``(45,)`` float64 median over frames of each joint's distance to its parent (Spine: to
    the Hips origin). positions: ``(T, 45, 3)`` model space."""
    bones = _bone_vectors(np.asarray(positions, dtype=np.float64))
    norms = np.sqrt(np.einsum("...i,...i->...", bones, bones))
    return np.median(np.ascontiguousarray(norms.T), axis=1)  # joint-major: ~3x faster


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


# ---------------------------------------------------------------------------------------
# Filling, units and proportions


def _children() -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in range(N_JOINTS)]
    for j, p in enumerate(PARENTS):
        if p >= 0:
            kids[int(p)].append(j)
    return kids


_CHILDREN = _children()


@lru_cache(maxsize=1)
def _rest() -> np.ndarray:
    """``(45, 3)`` float64 rest positions of the model joints on the Trinity skeleton
    (``bvh.trinity_rest()``, cm, Hips-relative); read-only, parsed once."""
    from ...motion import bvh

    rest = bvh.trinity_rest()
    pos = bvh.forward_kinematics(rest)[0]
    out = pos[skeleton.joint_indices(rest.names)] - pos[rest.root_index()]
    out.flags.writeable = False
    return out


def _swing(u: np.ndarray, v: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Rotate the fixed vector ``o (3,)`` by the smallest rotation taking the unit vector
    ``u (3,)`` onto each unit vector ``v (T, 3)``; returns ``(T, 3)``."""
    c = v @ u
    w = np.cross(np.broadcast_to(u, v.shape), v)
    out = o * c[:, None] + np.cross(w, o) + w * ((w @ o) / np.maximum(1.0 + c, 1e-12))[:, None]
    opposite = c < -1.0 + 1e-9
    if np.any(opposite):  # half a turn about any axis perpendicular to u
        a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        out[opposite] = 2.0 * (a @ o) * a - o
    return out


def fill_missing(positions: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Fill in the joints a source lacks (module docstring, "Filled joints").

    positions: ``(T, 45, 3)`` model space; rows of joints outside ``mask (45,) bool`` are
    ignored (may be NaN). Returns ``(T, 45, 3)`` float64 with every joint finite; carried
    joints are unchanged.
    """
    out = np.array(positions, dtype=np.float64)
    rest = _rest()
    rest_bone = _bone_vectors(rest)
    rest_len = np.linalg.norm(rest_bone, axis=-1)
    present = np.array(mask, dtype=bool)
    n = out.shape[0]
    for j in range(N_JOINTS):  # parents come before their children in JOINTS
        if present[j]:
            continue
        parent = int(PARENTS[j])
        # Down the primary chain (first child) to the nearest carried joint.
        k, target = j, None
        while _CHILDREN[k]:
            k = _CHILDREN[k][0]
            if present[k]:
                target = k
                break
        if target is not None:
            out[:, j] = _between(out, present, rest, j, target)
        else:
            start = out[:, parent] if parent >= 0 else np.zeros((n, 3))
            out[:, j] = start + _turned_rest_offset(out, present, rest_bone, rest_len, j)
    return out


def _between(out, present, rest, j, target) -> np.ndarray:
    """``(T, 3)``: joint ``j`` between its nearest carried ancestor A (or the Hips origin) and
    the carried joint ``target`` below it: the Trinity rest chain from A to ``target``, turned
    (smallest rotation) and scaled so that its ends land on A and ``target``."""
    a = int(PARENTS[j])
    while a >= 0 and not present[a]:
        a = int(PARENTS[a])
    start = out[:, a] if a >= 0 else np.zeros((out.shape[0], 3))
    rest_start = rest[a] if a >= 0 else np.zeros(3)
    rest_span = rest[target] - rest_start
    rest_norm = np.linalg.norm(rest_span)
    span = out[:, target] - start
    norm = np.linalg.norm(span, axis=-1)
    if rest_norm < 1e-9:  # degenerate rest chain: halfway
        return start + 0.5 * span
    v = span / np.maximum(norm, 1e-12)[:, None]
    turned = _swing(rest_span / rest_norm, v, rest[j] - rest_start)
    return start + turned * (norm / rest_norm)[:, None]


def _turned_rest_offset(out, present, rest_bone, rest_len, j) -> np.ndarray:
    """``(T, 3)``: joint ``j``'s Trinity rest offset turned and scaled like the nearest
    carried bone above it (both ends carried) that has a length in the rest pose and in the
    clip. One rotation for a whole filled subtree (a hand's fingers), so it keeps its shape."""
    a = int(PARENTS[j])
    while a >= 0:
        p = int(PARENTS[a])
        if not (present[a] and (p < 0 or present[p])):
            a = p
            continue
        bone = out[:, a] - (out[:, p] if p >= 0 else 0.0)
        length = np.linalg.norm(bone, axis=-1)
        if rest_len[a] > 1e-6 and np.median(length) > 1e-6:
            v = bone / np.maximum(length, 1e-12)[:, None]
            u = rest_bone[a] / rest_len[a]
            scale = (length / rest_len[a])[:, None]
            return _swing(u, v, rest_bone[j]) * scale
        a = p
    return np.broadcast_to(rest_bone[j], (out.shape[0], 3)).copy()


def unit_scale(lengths: np.ndarray) -> float:
    """100.0 if a clip's arm chain (upper arm + forearm, mean of both sides) is shorter than
    5 units (metres), else 1.0 (centimetres). lengths: ``(45,)`` its :func:`bone_lengths`."""
    chain = np.mean([lengths[skeleton.JOINT_INDEX[f"{s}{j}"]] for s in ("Right", "Left")
                     for j in ("ForeArm", "Hand")]) * 2.0
    if not chain > 0:
        raise LibraryError("the arm joints do not move apart (zero-length arms)")
    return 100.0 if chain < METRES_BELOW else 1.0


def reproportion(positions: np.ndarray, reference: np.ndarray, lengths: np.ndarray | None = None) -> np.ndarray:
    """Re-proportion ``(T, 45, 3)`` positions to the ``(45,)`` reference bone lengths: each
    bone vector is scaled by ``reference / clip median length`` (bones of zero length stay
    zero) and the chain rebuilt from the Hips outwards. Directions are kept. Returns
    float64; a clip whose lengths already equal the reference comes back unchanged.
    lengths: the clip's own :func:`bone_lengths` if already known."""
    p = np.asarray(positions, dtype=np.float64)
    src = bone_lengths(p) if lengths is None else lengths
    scale = np.where(src > 1e-9, np.asarray(reference, dtype=np.float64) / np.maximum(src, 1e-9), 1.0)
    if np.all(scale == 1.0):
        return p.copy()
    bones = _bone_vectors(p)
    out = np.empty_like(p)
    for j in range(N_JOINTS):
        parent = int(PARENTS[j])
        out[:, j] = (out[:, parent] if parent >= 0 else 0.0) + scale[j] * bones[:, j]
    return out


# ---------------------------------------------------------------------------------------
# Building


def _as_list(value, n: int, what: str) -> list:
    if isinstance(value, str) or value is None:
        return [value or ""] * n
    value = list(value)
    if len(value) != n:
        raise LibraryError(f"{what}: {len(value)} given for {n} clips")
    return value


def _licence_text(text) -> str:
    if not isinstance(text, str):
        raise LibraryError(f"a licence must be text, got {type(text).__name__}")
    if len(text) > MAX_LICENCE_CHARS:
        raise LibraryError(f"a licence text is {len(text)} characters long, more than the "
                           f"{MAX_LICENCE_CHARS} stored per source (give its name and a URL)")
    return text.strip()


def from_clips(clips: Sequence[np.ndarray], *, names: Sequence[str], licences="",
               joint_mask=None, mirror: bool = False, details: Sequence[dict] | None = None,
               idle=False, speech: Sequence | None = None,
               cancel: Callable[[], bool] | None = None) -> MotionLibrary:
    """A library from clips already in model space at 20 fps.

    clips: sequence of ``(T_i, 45, 3)`` positions (any float dtype, any units/proportions;
        Hips-relative, BVH axes). Joints outside the mask are ignored (may be NaN) and
        filled in (module docstring).
    names: one label per clip (file name, action name). licences: one text for all clips
        or one per clip. joint_mask: ``(45,)`` bool for all clips, or ``(C, 45)`` one per
        clip; None = every joint carried. mirror: add each clip's left/right mirror image as
        its own clip, right after it. details: optional extra manifest fields per clip
        (JSON-able dicts, e.g. the path, source frame rate, joint map). idle: one bool for
        all clips or one per clip: idle clips (a person standing, not gesturing) are what the
        matched style plays in pauses (``"idle": true`` in the manifest; their mirror too).
        speech: None, or one ``(T_i, 39)`` MFCC array (or None) per clip, the clip's own speech
        at 20 fps (a mirror image keeps its clip's speech).
    Raises LibraryError: no clips, an empty clip, a mask without the arm joints, NaN/Inf in
    carried joints, wrong shapes, more than MAX_FRAMES frames.
    """
    clips = list(clips)
    if not clips:
        raise LibraryError("no clips: a library needs at least one clip with frames")
    n = len(clips)
    names = _as_list(names, n, "names")
    licences = [_licence_text(t) for t in _as_list(licences, n, "licences")]
    details = [{}] * n if details is None else _as_list(details, n, "details")
    idle = [bool(idle)] * n if isinstance(idle, (bool, np.bool_)) else [bool(i) for i in _as_list(idle, n, "idle")]
    speech = [None] * n if speech is None else list(speech)
    if len(speech) != n:
        raise LibraryError(f"speech must give one entry per clip ({n}), got {len(speech)}")
    for c, sp in enumerate(speech):
        if sp is not None and (np.shape(sp) != (len(clips[c]), SPEECH_DIMS) or not np.all(np.isfinite(sp))):
            raise LibraryError(f"{names[c]}: speech must be ({len(clips[c])}, {SPEECH_DIMS}) finite, "
                               f"got {np.shape(sp)}")
    has_speech = any(sp is not None for sp in speech)
    if joint_mask is None:
        masks = np.ones((n, N_JOINTS), dtype=bool)
    else:
        masks = np.asarray(joint_mask)
        if masks.dtype != np.bool_ or masks.shape not in ((N_JOINTS,), (n, N_JOINTS)):
            raise LibraryError(f"joint_mask must be ({N_JOINTS},) or ({n}, {N_JOINTS}) bool, "
                               f"got {masks.shape} {masks.dtype}")
        masks = np.broadcast_to(masks, (n, N_JOINTS))
    total = 0
    for c, clip in enumerate(clips):
        shape = np.shape(clip)
        if len(shape) != 3 or shape[1:] != (N_JOINTS, 3):
            raise LibraryError(f"{names[c]}: clip must be (T, {N_JOINTS}, 3), got {shape}")
        if shape[0] < 1:
            raise LibraryError(f"{names[c]}: no frames at {FPS:g} fps")
        total += shape[0] * (2 if mirror else 1)
        lacking = [j for j in REQUIRED_JOINTS if not masks[c][skeleton.JOINT_INDEX[j]]]
        if lacking:
            raise LibraryError(f"{names[c]}: the skeleton lacks the arm joints {', '.join(lacking)}")
    if total > MAX_FRAMES:
        raise LibraryError(f"the sources give {total} frames, more than the {MAX_FRAMES} "
                           f"({MAX_FRAMES / FPS / 3600:.0f} h) a library may hold")

    positions = np.empty((total, N_JOINTS, 3), dtype=np.float32)
    speech_out = np.zeros((total, SPEECH_DIMS), np.float32) if has_speech else None
    starts = [0]
    sources = []
    reference = None
    library_mask = np.ones(N_JOINTS, dtype=bool)
    for c, clip in enumerate(clips):
        if cancel is not None and cancel():
            raise LibraryCancelled("cancelled")
        mask = np.array(masks[c], dtype=bool)
        clip = np.asarray(clip)
        if not np.issubdtype(clip.dtype, np.number):
            raise LibraryError(f"{names[c]}: positions must be numeric, got {clip.dtype}")
        if not np.all(np.isfinite(clip[:, mask])):
            raise LibraryError(f"{names[c]}: positions contain NaN or infinite values")
        carried = np.where(mask[None, :, None], clip, 0.0).astype(np.float64)
        lengths = bone_lengths(carried)
        scale = unit_scale(lengths)
        lengths *= scale
        # A mapped joint that sits on its parent (PyMO's HandThumb1 is the Hand) says nothing
        # about where that bone points: treat it as lacking, fill it in and mask it out.
        arm = lengths[[skeleton.JOINT_INDEX[j] for j in REQUIRED_JOINTS]].sum() / 2.0
        on_parent = mask & (lengths < ON_PARENT_FRACTION * arm)
        on_parent[[skeleton.JOINT_INDEX[j] for j in REQUIRED_JOINTS]] = False
        mask &= ~on_parent
        filled = fill_missing(carried * scale if scale != 1.0 else carried, mask) \
            if not mask.all() else (carried * scale if scale != 1.0 else carried)
        filled_lengths = bone_lengths(filled)
        if reference is None:
            reference = filled_lengths
        body = reproportion(filled, reference, filled_lengths)
        variants = [(body, mask, False)]
        if mirror:
            variants.append((skeleton.mirror_positions(body), mask[skeleton.MIRROR], True))
        for data, m, mirrored in variants:
            t0 = starts[-1]
            positions[t0:t0 + len(data)] = data
            if speech_out is not None and speech[c] is not None:
                speech_out[t0:t0 + len(data)] = speech[c]
            starts.append(t0 + len(data))
            library_mask &= m
            entry = {"name": str(names[c]), "frames": int(len(data)),
                     "seconds": round(len(data) / FPS, 3), "mirrored": mirrored,
                     "licence": licences[c], "joints_carried": int(m.sum()),
                     "unit_scale": scale}
            if idle[c]:
                entry["idle"] = True
            if has_speech:
                entry["speech"] = speech[c] is not None
            if on_parent.any():
                entry["joints_on_parent"] = [JOINTS[k] for k in np.flatnonzero(
                    on_parent[skeleton.MIRROR] if mirrored else on_parent)]
            entry.update({k: v for k, v in dict(details[c]).items() if k not in entry})
            sources.append(entry)
    if not np.all(np.isfinite(positions)):
        raise LibraryError("positions contain values too large for float32")
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION if has_speech else 1, "fps": FPS,
        "joints": list(JOINTS), "frames": int(total), "clips": len(sources),
        "seconds": round(total / FPS, 3),
        "joints_carried": [j for j, m in zip(JOINTS, library_mask) if m],
        "reference": {"source": sources[0]["name"], "units": "cm",
                      "note": "every clip re-proportioned to the first clip's bone lengths"},
        "sources": sources,
    }
    if has_speech:
        manifest["speech"] = {"features": SPEECH_FEATURES, "dims": SPEECH_DIMS,
                              "note": "MFCC12_E_D_A of each clip's source audio, 20 fps (features.mfcc)"}
    try:
        json.dumps(manifest)
    except (TypeError, ValueError) as err:
        raise LibraryError(f"library details are not JSON-able: {err}") from None
    return MotionLibrary(positions, np.asarray(starts, dtype=np.int64), library_mask, manifest,
                         reference.astype(np.float32), speech_out)


def find_sources(sources: Iterable) -> list[Path]:
    """The BVH files of ``sources`` (files and/or folders, folders searched recursively for
    ``*.bvh`` in any case, sorted), in the order given. LibraryError for a missing path, a
    file that is not ``.bvh``, a folder without BVH files, or no sources at all."""
    if isinstance(sources, (str, Path)):
        sources = [sources]
    files: list[Path] = []
    for source in sources:
        path = Path(source)
        if path.is_dir():
            found = sorted(p for p in path.rglob("*") if p.suffix.lower() == ".bvh" and p.is_file())
            if not found:
                raise LibraryError(f"{path}: no BVH files in this folder (searched recursively)")
            files += found
        elif path.is_file():
            if path.suffix.lower() != ".bvh":
                raise LibraryError(f"{path}: not a BVH file (a library source must end in .bvh)")
            files.append(path)
        elif path.exists():
            raise LibraryError(f"{path}: not a regular file or folder")
        else:
            raise LibraryError(f"{path}: no such BVH file or folder")
    if not files:
        raise LibraryError("no library sources given (BVH files or folders)")
    return files


def _preset(joint_map: str):
    from ...motion import bonemap

    try:
        if str(joint_map).lower().endswith(".json"):
            return bonemap.load_preset(joint_map, user=True)
        presets = bonemap.load_presets()
    except GestureError as err:
        raise LibraryError(f"joint map {joint_map!r}: {err}") from None
    for p in presets:
        if p.name.casefold() == str(joint_map).casefold() or \
                (p.source is not None and p.source.stem.casefold() == str(joint_map).casefold()):
            return p
    names = ", ".join(repr(p.name) for p in presets)
    raise LibraryError(f"no joint map named {joint_map!r} (bundled: {names}; or a .json bone map file)")


def map_joints(names: Sequence[str], joint_map=None, *, source: str = "") -> tuple[dict[str, str], str]:
    """Which joint of a BVH skeleton plays which model joint.

    names: the BVH's joint names. joint_map: a bone-map preset name (``presets/bonemaps``,
    e.g. ``"Mixamo"`` or its file stem ``"mixamo"``), a bone-map ``.json`` file, a parsed
    ``bonemap.BoneMapPreset``, or None to
    detect the preset that maps the most joints (Trinity names match BEAT, ZEGGS and many
    other captures directly). Returns (model joint -> BVH joint name, in model order; the
    preset's name). May cover only part of the 45 joints.
    """
    from ...motion import bonemap

    where = f"{source}: " if source else ""
    if isinstance(joint_map, bonemap.BoneMapPreset):
        return dict(bonemap.resolve(joint_map, names).mapping), joint_map.name
    if joint_map is None:
        try:
            best, _ = bonemap.detect(names, bonemap.load_presets())
        except GestureError as err:
            raise LibraryError(f"{where}{err} (for a BVH source: a joint map, i.e. a bone-map "
                               f"preset name or .json file)") from None
        return dict(best.mapping), best.preset
    preset = _preset(joint_map)
    return dict(bonemap.resolve(preset, names).mapping), preset.name


def _licence_beside(path: Path) -> tuple[str, str | None]:
    """(first line of a LICENSE/LICENCE/COPYING file in the BVH's folder, that file) or ("", None)."""
    for pattern in ("LICENSE*", "LICENCE*", "COPYING*"):
        for candidate in sorted(path.parent.glob(pattern)):
            if candidate.is_file():
                try:
                    with open(candidate, encoding="utf-8", errors="replace") as fh:
                        head = fh.read(4096)
                except OSError:
                    continue
                first = next((line.strip() for line in head.splitlines() if line.strip()), "")
                return first[:200], str(candidate)
    return "", None


def source_positions(path, *, joint_map=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """One BVH source in model space at 20 fps.

    Returns ``positions (T, 45, 3)`` float64 (Hips-relative, BVH axes, the file's units;
    NaN for joints the skeleton lacks), ``mask (45,)`` bool of the joints it carries, and
    manifest details (path, source fps and frames, joint map, mapped bones).
    LibraryError naming the file if it cannot be read or has no frames.
    """
    from ...motion import bvh

    path = Path(path)
    try:
        motion = bvh.read_bvh(path)
    except GestureError as err:
        raise LibraryError(str(err)) from None
    if motion.n_frames == 0:
        raise LibraryError(f"{path}: no motion frames (shorter than one frame at {FPS:g} fps)")
    mapping, preset = map_joints(motion.names, joint_map, source=str(path))
    mask = np.array([j in mapping for j in JOINTS], dtype=bool)
    lacking = [j for j in REQUIRED_JOINTS if j not in mapping]
    if lacking:
        raise LibraryError(f"{path}: the skeleton lacks the arm joints {', '.join(lacking)} "
                           f"(joint map {preset!r}; give another with --joint-map)")
    idx = np.array([motion.names.index(mapping[j]) for j in JOINTS if j in mapping], dtype=np.int64)
    try:
        glob = bvh.forward_kinematics(motion)
        rel = glob[:, idx] - glob[:, motion.root_index()][:, None, :]
        rel = bvh.resample_positions(rel, motion.fps, FPS)
    except GestureError as err:
        raise LibraryError(f"{path}: {err}") from None
    out = np.full((rel.shape[0], N_JOINTS, 3), np.nan)
    out[:, mask] = rel
    details = {"path": str(path), "source_fps": round(motion.fps, 6),
               "source_frames": motion.n_frames, "joint_map": preset,
               "bones": {j: mapping[j] for j in JOINTS if j in mapping}}
    return out, mask, details


#: Derived idle clips (:func:`derive_idle`): seconds, the share of the capture's slow motion
#: they keep, and the smoothing (s) that leaves only the slow part.
IDLE_SECONDS = 30.0
IDLE_SCALE = 0.15
IDLE_SMOOTH_S = 1.5


def derive_idle(positions: np.ndarray, *, seconds: float = IDLE_SECONDS) -> np.ndarray:
    """Idle motion derived from a gesturing capture ``(T, 45, 3)`` (20 fps, model space, cm):
    what a library without idle capture plays in pauses. Not captured idle motion.

    The rest pose is the capture's own: among its calmest tenth of frames (wrist speed over
    1 s), the one with the lowest hands. The motion is the capture's slow part (a moving mean
    over ``IDLE_SMOOTH_S``) around its mean, at ``IDLE_SCALE`` of its size, added to that
    pose: the hands and arms drift a few centimetres, as a standing person's do, and never
    freeze. Returns ``(min(T, seconds·20), 45, 3)`` float64.
    """
    p = np.asarray(positions, dtype=np.float64)
    T = len(p)
    if T < 2:
        raise LibraryError("a clip of one frame has no motion to derive idle motion from")
    hands = [skeleton.JOINT_INDEX["RightHand"], skeleton.JOINT_INDEX["LeftHand"]]
    speed = np.zeros(T)
    speed[1:] = np.sqrt(((np.diff(p[:, hands], axis=0)) ** 2).sum(axis=2)).mean(axis=1)
    k = max(1, int(FPS))
    calm = np.convolve(speed, np.ones(k) / k, mode="same")
    candidates = np.flatnonzero(calm <= np.percentile(calm, 10.0))
    rest = p[candidates[np.argmin(p[candidates][:, hands, 1].mean(axis=1))]]
    w = max(1, int(round(IDLE_SMOOTH_S * FPS)))
    pad = np.concatenate([np.repeat(p[:1], w // 2, 0), p, np.repeat(p[-1:], w - 1 - w // 2, 0)])
    c = np.cumsum(np.concatenate([np.zeros((1, N_JOINTS, 3)), pad]), axis=0)
    slow = (c[w:] - c[:-w]) / w
    n = int(min(T, max(2, round(seconds * FPS))))
    slow = slow[:n]
    return rest[None] + IDLE_SCALE * (slow - slow.mean(axis=0, keepdims=True))


def build(sources, *, mirror: bool = False, joint_map=None, licence: str = "",
          idle: Iterable = (), derive: bool = False, speech: bool = False,
          progress: Callable[[float], None] | None = None,
          cancel: Callable[[], bool] | None = None) -> MotionLibrary:
    """A library from BVH files and/or folders (searched recursively for ``*.bvh``).

    Each file: forward kinematics, the mapped joints relative to the Hips (or the root),
    resampled from the file's rate to 20 fps (``bvh.resample_positions``), then
    :func:`from_clips` (units, filled joints, re-proportioning to the first file, mirror).
    joint_map: see :func:`map_joints` (None = detect per file). licence: the text stored for
    every source; empty = the first line of a LICENSE/LICENCE/COPYING file beside the BVH,
    if any. progress(fraction in 0..1) after each file; cancel() -> True raises
    LibraryCancelled before anything is returned. LibraryError naming the file otherwise.
    idle: BVH files among the sources that are idle capture (standing, not gesturing;
    LibraryError for one that is not a source). derive: add idle motion derived from the
    first source (:func:`derive_idle`) as its own clip, for a library without idle capture.
    speech: store each source's speech when its audio lies beside it (same stem, .wav/.flac/
    .ogg; :func:`source_speech`): format version 2. A source without audio has none.
    """
    files = find_sources(sources)
    idle_files = set()
    for path in idle:
        found = [f for f in files if f.resolve() == Path(path).resolve()]
        if not found:
            raise LibraryError(f"--idle {path}: not one of the library's BVH sources")
        idle_files.add(found[0])
    licence = _licence_text(licence)
    if joint_map is not None:  # an unknown name fails before any file is read
        joint_map = _preset(joint_map)
    clips, masks, names, licences, details, voices = [], [], [], [], [], []
    total = 0
    for i, path in enumerate(files):
        if cancel is not None and cancel():
            raise LibraryCancelled("cancelled")
        positions, mask, info = source_positions(path, joint_map=joint_map)
        if speech:
            found = source_speech(path, len(positions), info)
            voices.append(found)
            if found is not None:
                info["audio"] = str(audio_beside(path))
        total += len(positions) * (2 if mirror else 1)
        if total > MAX_FRAMES:
            raise LibraryError(f"{path}: the sources exceed the {MAX_FRAMES} frames "
                               f"({MAX_FRAMES / FPS / 3600:.0f} h) a library may hold")
        text = licence
        if not text:
            text, licence_file = _licence_beside(path)
            if licence_file:
                info["licence_file"] = licence_file
        clips.append(positions)
        masks.append(mask)
        names.append(path.name)
        licences.append(text)
        details.append(info)
        if progress is not None:
            progress((i + 1) / len(files))
    if cancel is not None and cancel():
        raise LibraryCancelled("cancelled")
    flags = [f in idle_files for f in files]
    if derive:
        first = np.where(masks[0][None, :, None], clips[0], 0.0)
        clips.append(derive_idle(first))
        masks.append(masks[0])
        names.append(f"{names[0]} (idle, derived)")
        licences.append(licences[0])
        details.append({"derived_from": names[0], "derived": "idle motion derived from the capture: "
                        "its calmest low-hands pose plus its slow motion at "
                        f"{IDLE_SCALE:g} of its size (library.derive_idle)"})
        flags.append(True)
        voices.append(None)
    return from_clips(clips, names=names, licences=licences, joint_mask=np.stack(masks),
                      mirror=mirror, details=details, idle=flags,
                      speech=voices if speech and any(v is not None for v in voices) else None,
                      cancel=cancel)


def audio_beside(path) -> Path | None:
    """The audio file of a BVH source: the same stem with .wav, .flac or .ogg (any case)."""
    path = Path(path)
    for p in sorted(path.parent.glob(path.stem + ".*")):
        if p.suffix.lower() in AUDIO_BESIDE and p.is_file():
            return p
    return None


def source_speech(path, n_frames: int, info: dict | None = None) -> np.ndarray | None:
    """``(n_frames, 39)`` float32 MFCC of the audio beside BVH ``path`` (None without audio),
    row t paired with motion frame t; LibraryError naming the file when the audio cannot be
    read or its length differs from the motion's by more than 0.5 s."""
    from ...speech import audio, features

    found = audio_beside(path)
    if found is None:
        return None
    try:
        x, sr = audio.load_audio(found)
    except GestureError as err:
        raise LibraryError(str(err)) from None
    seconds = len(x) / sr
    if abs(seconds - n_frames / FPS) > SPEECH_LENGTH_TOLERANCE_S:
        raise LibraryError(f"{found}: its audio is {seconds:.2f} s, the motion of {Path(path).name} "
                           f"{n_frames / FPS:.2f} s (more than {SPEECH_LENGTH_TOLERANCE_S:g} s apart: "
                           "not the same take?)")
    m = features.mfcc(x, sr) if features.n_frames(len(x), sr) >= 1 else np.zeros((0, SPEECH_DIMS), np.float32)
    if len(m) == 0:
        return np.zeros((n_frames, SPEECH_DIMS), np.float32)
    if len(m) < n_frames:  # the motion runs a few frames past the last full speech frame
        m = np.concatenate([m, np.repeat(m[-1:], n_frames - len(m), axis=0)])
    return np.ascontiguousarray(m[:n_frames], dtype=np.float32)


# ---------------------------------------------------------------------------------------
# Excluding frames


def mirror_partner(library: MotionLibrary, c: int) -> int | None:
    """The clip holding clip ``c``'s mirror image (or, for a mirrored clip, its original), or
    None. :func:`from_clips` stores a mirror right after its original (same name, path and
    frames, ``mirrored`` flipped); after :func:`without_frames` an excerpt pairs with the
    excerpt of the same frames: the nearest such clip after an original, before a mirror."""
    sources = library.manifest.get("sources") or []
    if not 0 <= c < len(sources):
        return None
    me = sources[c]
    mirrored = bool(me.get("mirrored"))
    order = range(c + 1, len(sources)) if not mirrored else range(c - 1, -1, -1)
    for other in order:
        e = sources[other]
        if (bool(e.get("mirrored")) != mirrored and all(e.get(k) == me.get(k) for k in
                                                         ("name", "path", "frames", "excerpt"))):
            return other
    return None


def frames_near(library: MotionLibrary, positions: np.ndarray, *, tolerance_cm: float = 1.0,
                chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Which library frames hold (nearly) the poses of ``positions``: every pair (library
    frame, query frame) whose distance, the mean over the library's carried joints of the
    Euclidean joint distance (cm), is at most ``tolerance_cm``.

    positions: ``(T, 45, 3)`` model space (Hips-relative, BVH axes, cm) at any rate. Returns
    ``(library_frames, query_frames)``, two ``(K,)`` int64 arrays, sorted by library frame.
    A library holding the capture itself gives distance 0 (re-proportioned to another
    body, a few hundredths of a cm); the poses of another take are centimetres away.
    """
    joints = np.flatnonzero(library.joint_mask)
    every = len(joints) == N_JOINTS  # no copy of the library's positions to drop joints
    q = np.asarray(positions, dtype=np.float32)
    q = q if every else q[:, joints]
    J = len(joints)
    qf = q.reshape(len(q), -1)
    qn = np.einsum("ij,ij->i", qf, qf)
    # A mean distance <= tol needs sum(d_j^2) <= (sum d_j)^2 <= (J tol)^2: an exact necessary
    # condition that one matrix product tests for every pair; only those pairs are measured.
    # The product is float32 (its rounding, ~1e-7 of |p|^2, is covered by the 1 % slack).
    bound = 1.01 * (J * float(tolerance_cm)) ** 2 + 1.0
    out_l, out_q = [], []
    for a in range(0, library.n_frames, chunk):
        lib = library.positions[a:a + chunk]
        lib = lib if every else lib[:, joints]
        lf = lib.reshape(len(lib), -1)
        d2 = np.einsum("ij,ij->i", lf, lf)[:, None] + qn[None, :] - 2.0 * (lf @ qf.T)
        li, qi = np.nonzero(d2 <= bound)
        for b in range(0, len(li), 65536):
            l_, q_ = li[b:b + 65536], qi[b:b + 65536]
            diff = (lib[l_] - q[q_]).astype(np.float64)
            mean = np.sqrt(np.einsum("kjc,kjc->kj", diff, diff)).mean(axis=-1)
            ok = mean <= tolerance_cm
            out_l.append(l_[ok] + a)
            out_q.append(q_[ok])
    if not out_l:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_l).astype(np.int64), np.concatenate(out_q).astype(np.int64)


def without_frames(library: MotionLibrary, ranges: Iterable[tuple[int, int, int]], *,
                   mirror: bool = True, reason: str = "") -> MotionLibrary:
    """``library`` without frames ``[start, end)`` of clip ``clip`` for each ``(clip, start,
    end)`` in ``ranges`` (frames of that clip, 20 fps; clamped to it).

    A clip that loses frames in its middle becomes two clips (before and after), so the
    search never continues across the gap; a clip that loses all its frames is dropped.
    mirror: drop the same frames of each clip's mirror image too (:func:`mirror_partner`;
    it is the same moment, mirrored). Every kept clip keeps its manifest entry (name,
    licence, ``idle`` flag, ...), with its own ``frames``/``seconds`` and ``excerpt``: the
    ``[first, end)`` frames of the original clip it holds; the manifest's ``excluded`` lists
    what was removed (clip name, mirrored, frames of the original clip, ``reason``).
    The reference bone lengths and the joint mask are kept. LibraryError if nothing is left
    or a clip index is out of range.
    """
    n_clips = library.n_clips
    sources = library.manifest.get("sources")
    if not isinstance(sources, list) or len(sources) != n_clips:
        sources = [{"name": f"clip {c}", "frames": int(n)} for c, n in enumerate(np.diff(library.clip_starts))]
    keep = np.ones(library.n_frames, dtype=bool)
    removed: dict[int, list[tuple[int, int]]] = {}
    for clip, start, end in ranges:
        clip = int(clip)
        if not 0 <= clip < n_clips:
            raise LibraryError(f"clip {clip} out of range (the library has {n_clips})")
        for c in [clip] + ([mirror_partner(library, clip)] if mirror else []):
            if c is None:
                continue
            a, b = int(library.clip_starts[c]), int(library.clip_starts[c + 1])
            lo, hi = max(a, a + int(start)), min(b, a + int(end))
            if lo < hi:
                keep[lo:hi] = False
                removed.setdefault(c, []).append((lo - a, hi - a))
    if not removed:
        return library
    if not keep.any():
        raise LibraryError("excluding those frames leaves the library empty")
    starts, out_sources = [0], []
    for c in range(n_clips):
        a, b = int(library.clip_starts[c]), int(library.clip_starts[c + 1])
        kept = keep[a:b]
        if kept.all():
            out_sources.append(sources[c])
            starts.append(starts[-1] + (b - a))
            continue
        # runs of kept frames inside clip c
        edges = np.flatnonzero(np.diff(np.concatenate([[0], kept.view(np.int8), [0]])))
        offset = int((sources[c].get("excerpt") or [0, 0])[0])
        for lo, hi in zip(edges[0::2], edges[1::2]):
            entry = dict(sources[c])
            entry.update(frames=int(hi - lo), seconds=round((hi - lo) / FPS, 3),
                         excerpt=[offset + int(lo), offset + int(hi)])
            out_sources.append(entry)
            starts.append(starts[-1] + int(hi - lo))
    excluded = list(library.manifest.get("excluded") or [])
    for c in sorted(removed):
        offset = int((sources[c].get("excerpt") or [0, 0])[0])
        for lo, hi in sorted(removed[c]):
            excluded.append({"name": sources[c].get("name"), "mirrored": bool(sources[c].get("mirrored")),
                             "frames": [offset + lo, offset + hi], **({"reason": reason} if reason else {})})
    manifest = dict(library.manifest)
    total = int(keep.sum())
    manifest.update(frames=total, clips=len(out_sources), seconds=round(total / FPS, 3),
                    sources=out_sources, excluded=excluded)
    return MotionLibrary(np.ascontiguousarray(library.positions[keep]), np.asarray(starts, dtype=np.int64),
                         np.array(library.joint_mask), manifest, np.array(library.bone_lengths),
                         None if library.speech is None else np.ascontiguousarray(library.speech[keep]))


# ---------------------------------------------------------------------------------------
# Files


def _write_npy(fh, array: np.ndarray) -> None:
    np.lib.format.write_array(fh, np.ascontiguousarray(array), allow_pickle=False)


def _npy_bytes(array: np.ndarray) -> bytes:
    """One array as the bytes of a ``.npy`` file."""
    import io

    buf = io.BytesIO()
    _write_npy(buf, array)
    return buf.getvalue()


def save(library: MotionLibrary, path) -> Path:
    """Write ``library`` to ``path`` (``.npz``): plain arrays ``positions`` float32,
    ``clip_starts`` int64, ``joint_mask`` bool, ``bone_lengths`` float32 and ``manifest``
    (UTF-8 JSON as uint8). Atomic: a failed write leaves an existing file as it was.
    OutputError for a path that cannot be written."""
    from ...common.files import atomic_path, check_output_path
    from ...common.errors import OutputError

    path = check_output_path(path, what="library", suffixes=(".npz",))
    manifest = json.dumps(library.manifest, ensure_ascii=False, indent=1).encode("utf-8")
    members = {"manifest": np.frombuffer(manifest, dtype=np.uint8),
               "positions": library.positions, "clip_starts": library.clip_starts,
               "joint_mask": library.joint_mask, "bone_lengths": library.bone_lengths}
    if library.speech is not None:
        members["speech"] = library.speech
    try:
        with atomic_path(path) as tmp:
            # Stored, not deflated: the positions barely compress and loading stays a plain read.
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
                for name, array in members.items():
                    # A fixed time stamp: the same library gives the same bytes.
                    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                    # Streamed into the archive: no second copy of the positions in memory.
                    with zf.open(info, "w", force_zip64=array.nbytes > 2**31 - 2**24) as fh:
                        _write_npy(fh, array)
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err.strerror or err}") from None
    return path


def _member_header(zf: zipfile.ZipFile, name: str, where: str):
    """(shape, dtype) of ``name.npy`` from its header alone, without reading the data."""
    try:
        info = zf.getinfo(f"{name}.npy")
    except KeyError:
        raise LibraryError(f"{where}: not a motion library (no {name!r} array)") from None
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise LibraryError(f"{where}: array {name!r} has an unknown .npy version {version}")
        header_size = fh.tell()
    if fortran or dtype.hasobject:
        raise LibraryError(f"{where}: array {name!r} is not a plain C-ordered array")
    expected = header_size + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if info.file_size != expected:
        raise LibraryError(f"{where}: array {name!r} is truncated or padded "
                           f"({info.file_size} bytes for {shape} {dtype})")
    return tuple(shape), dtype


def _read_member(zf: zipfile.ZipFile, name: str) -> np.ndarray:
    with zf.open(f"{name}.npy") as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def load(path=None) -> MotionLibrary:
    """Read a library written by :func:`save`; None = the bundled library.

    Never unpickles. Checks the format name and version, the joint set, and every array's
    shape and dtype against the manifest before reading it (a file cannot make the loader
    allocate more than its manifest's frame count, itself at most MAX_FRAMES). LibraryError
    naming the file for anything missing, corrupt, truncated or mismatched.
    """
    path = BUNDLED_LIBRARY if path is None else Path(path)
    where = str(path)
    if path.is_dir():
        raise LibraryError(f"{where} is a folder, not a library file (.npz)")
    if not path.exists():
        raise LibraryError(f"{where}: no such library file")
    try:
        with zipfile.ZipFile(path) as zf:
            return _load_zip(zf, where)
    except LibraryError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError) as err:
        raise LibraryError(f"{where}: not a readable motion library (corrupt or truncated .npz: "
                           f"{err})") from None


def _load_zip(zf: zipfile.ZipFile, where: str) -> MotionLibrary:
    shape, dtype = _member_header(zf, "manifest", where)
    if dtype != np.uint8 or len(shape) != 1 or shape[0] > MAX_MANIFEST_BYTES:
        raise LibraryError(f"{where}: the manifest must be at most {MAX_MANIFEST_BYTES} bytes of "
                           f"uint8 JSON, got {shape} {dtype}")
    try:
        manifest = json.loads(_read_member(zf, "manifest").tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise LibraryError(f"{where}: the manifest is not valid JSON ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise LibraryError(f"{where}: not a motion library (format {found!r}, expected {FORMAT!r})")
    version = manifest.get("format_version")
    if version not in READ_VERSIONS:
        raise LibraryError(f"{where}: library format version {version!r}; this version of the "
                           f"add-on reads versions {', '.join(map(str, READ_VERSIONS))} (rebuild the library)")
    if manifest.get("joints") != list(JOINTS):
        joints = manifest.get("joints")
        count = len(joints) if isinstance(joints, list) else "?"
        raise LibraryError(f"{where}: built for another joint set ({count} joints); this model "
                           f"uses the {N_JOINTS} Trinity upper-body joints (rebuild the library)")
    if manifest.get("fps") != FPS:
        raise LibraryError(f"{where}: library at {manifest.get('fps')!r} fps, expected {FPS:g}")
    frames, clips, sources = manifest.get("frames"), manifest.get("clips"), manifest.get("sources")
    if not (isinstance(frames, int) and 0 < frames <= MAX_FRAMES and isinstance(clips, int)
            and 0 < clips <= frames and isinstance(sources, list) and len(sources) == clips):
        raise LibraryError(f"{where}: the manifest's frame/clip counts are missing or out of range "
                           f"(frames {frames!r}, clips {clips!r}, at most {MAX_FRAMES} frames)")
    expected = {"positions": ((frames, N_JOINTS, 3), np.float32),
                "clip_starts": ((clips + 1,), np.int64),
                "joint_mask": ((N_JOINTS,), np.bool_),
                "bone_lengths": ((N_JOINTS,), np.float32)}
    for name, (shape, dtype) in expected.items():
        got_shape, got_dtype = _member_header(zf, name, where)
        if got_shape != shape or got_dtype != np.dtype(dtype).newbyteorder("="):
            raise LibraryError(f"{where}: array {name!r} is {got_shape} {got_dtype}, the manifest "
                               f"says {shape} {np.dtype(dtype)}")
    if version >= 2 and "speech" in manifest:
        got_shape, got_dtype = _member_header(zf, "speech", where)
        if got_shape != (frames, SPEECH_DIMS) or got_dtype != np.dtype(np.float32).newbyteorder("="):
            raise LibraryError(f"{where}: array 'speech' is {got_shape} {got_dtype}, the manifest "
                               f"says ({frames}, {SPEECH_DIMS}) float32")
        expected["speech"] = ((frames, SPEECH_DIMS), np.float32)
    arrays = {name: _read_member(zf, name) for name in expected}
    try:
        library = MotionLibrary(arrays["positions"], arrays["clip_starts"], arrays["joint_mask"],
                                manifest, arrays["bone_lengths"], arrays.get("speech"))
    except LibraryError as err:
        raise LibraryError(f"{where}: {err}") from None
    lengths = np.diff(library.clip_starts)
    for c, source in enumerate(sources):
        if not isinstance(source, dict) or source.get("frames") != int(lengths[c]):
            raise LibraryError(f"{where}: manifest entry {c} does not match clip {c} "
                               f"({int(lengths[c])} frames)")
    return library


# ---------------------------------------------------------------------------------------
# Text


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
    return "\n".join(lines)
