"""Building a library from clips and from motion files (BVH, with an optional speech file
beside each): joint maps, units, proportions, mirroring, idle clips, licences.

Clips are model space ``(T, 45, 3)`` at 20 fps; sources at any rate are resampled.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from ...common.errors import GestureError, LibraryError
from ...motion import skeleton
from ...motion.skeleton import JOINTS, N_JOINTS
from .data import (
    AUDIO_BESIDE,
    FORMAT,
    FORMAT_VERSION,
    FPS,
    MAX_FRAMES,
    MAX_LICENCE_CHARS,
    REQUIRED_JOINTS,
    SPEECH_DIMS,
    SPEECH_FEATURES,
    SPEECH_LENGTH_TOLERANCE_S,
    LibraryCancelled,
    MotionLibrary,
)
from ...motion.proportions import bone_lengths, fill_missing, reproportion, unit_scale


#: A carried joint whose bone is shorter than this fraction of the arm chain (upper arm +
#: forearm) sits on its parent: it is filled in and masked out like a joint the source lacks.
ON_PARENT_FRACTION = 0.01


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
