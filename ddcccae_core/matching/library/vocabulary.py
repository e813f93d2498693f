"""The gesture vocabulary: labelled clips of captured motion (a wave, a bow, a pointing hand),
each one gesture with its stroke, for cues (``matching/cues.py``). numpy only.

A vocabulary is a :class:`MotionLibrary` (the same ``.npz`` file, model space ``(N, 45, 3)``
float32 cm at 20 fps, Hips-relative, BVH axes) whose manifest has a ``"gestures"`` block and,
per source, a ``"gesture"`` entry: label (``wave-right``), gesture (``wave``), side
(``right`` / ``left`` / ``both`` / ``""``), style (``normal``), stroke frame (detected and the
one used), trim of the take (source seconds), the driven chains with their shares, and the
licence and attribution. ``docs/matching.md`` ("Gesture vocabulary") has the decisions:

* **Facing.** Each clip is turned about the vertical so that its body faces +Z (the model's
  forward) over its first frames; cues turn it again to face where the speech motion faces.
* **Trimming.** A take holds one gesture between standing still: the clip is the stretch in
  which the gesture's chains move away from the take's first pose (more than
  :data:`ACTIVE_FRACTION` of their largest excursion), with :data:`PAD_S` either side, at
  most :data:`MAX_CLIP_S` centred on the stroke and at least :data:`MIN_CLIP_S`.
* **Stroke.** Where the gesture means most (:func:`detect_stroke`): a wave's middle (the
  middle of the stretch in which the waving hand is raised, snapped to the nearest turning
  point of its side-to-side motion), a bow's lowest point (the head lowest), otherwise the
  hand's furthest reach from its place in the first frame. An override replaces it.
* **Driven chains** (:func:`chain_shares`): from the clip's motion, per chain. An arm is
  driven (share 1) when its hand moves further from where it starts, relative to its
  shoulder, than :data:`ARM_DRIVEN` arm lengths and than :data:`ARM_RELATIVE` of the other
  hand's largest excursion (the free hand of an energetic wave sways too); the spine and the head get a share of their
  largest turn over :data:`FULL_TURN_DEG` (a bow's spine: 1), never below
  :data:`LIGHT_SHARE` (a wave moves the chest a little too).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from ...common import limits
from ...common.errors import LibraryError
from ...motion import skeleton
from ...motion.skeleton import JOINT_INDEX, N_JOINTS
from .data import FPS, MotionLibrary

#: The gestures a cue may name: gesture -> the sides it comes in ("" = no side).
GESTURES = {
    "wave": ("right", "left", "both"),
    "raise": ("right", "left", "both"),
    "bow": ("",),
    "bye": ("",),
    "guide": ("",),
}
#: Gestures whose stroke is an oscillation's middle (the hand waves side to side).
OSCILLATING = ("wave", "bye")
#: Format of the ``"gestures"`` block a vocabulary's manifest carries; newer is refused.
GESTURES_FORMAT_VERSION = 1
#: The bundled vocabulary (Bandai Namco Research Motion Dataset, CC BY-NC 4.0).
BUNDLED_VOCABULARY = Path(__file__).resolve().parents[2] / "data" / "gestures" / "vocabulary.npz"

MIN_CLIP_S, MAX_CLIP_S = 1.5, 4.0
#: A labelled clip must lie in this range (seconds; ``limits.LABELLED_CLIP_*_S``).
USER_CLIP_S = (limits.LABELLED_CLIP_MIN_S, limits.LABELLED_CLIP_MAX_S)
PAD_S = 0.3
ACTIVE_FRACTION = 0.1
ARM_DRIVEN = 0.25
ARM_RELATIVE = 0.5
FULL_TURN_DEG = 25.0
LIGHT_SHARE = 0.25
#: The chains a gesture can drive, joint names in skeleton order (fingers follow the hand).
CHAINS = {
    "spine": ("Spine", "Spine1", "Spine2", "Spine3"),
    "head": ("Neck", "Neck1", "Head"),
    "right_arm": ("RightShoulder", "RightArm", "RightForeArm", "RightHand"),
    "left_arm": ("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand"),
}
_LABEL = re.compile(r"^[a-z][a-z0-9]*(-[a-z0-9]+)*$")
BANDAI_ATTRIBUTION = ("Bandai Namco Research Motion Dataset (Kobayashi et al. 2023, \"Motion Capture "
                      "Dataset for Practical Use of AI-based Motion Editing and Stylization\", "
                      "https://github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset), "
                      "CC BY-NC 4.0; trimmed, turned and mapped onto the Trinity skeleton")


def parse_label(label: str) -> tuple[str, str]:
    """``"wave-right"`` -> ``("wave", "right")``, ``"bow"`` -> ``("bow", "")``; a user's own
    label (lower-case words joined by ``-``) is its own gesture. LibraryError otherwise."""
    if not isinstance(label, str) or not _LABEL.match(label):
        raise LibraryError(f"gesture label {label!r}: use lower-case letters and digits joined by '-' "
                           "(e.g. wave-right, bow, my-shrug)")
    head, _, side = label.partition("-")
    if head in GESTURES and side in GESTURES[head]:
        return head, side
    return label, ""


# --------------------------------------------------------------------------- geometry

def _dirs(p: np.ndarray, a: str, b: str) -> np.ndarray:
    v = p[:, JOINT_INDEX[b]] - p[:, JOINT_INDEX[a]]
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def facing(p: np.ndarray) -> np.ndarray:
    """``(T,)`` yaw (radians about +Y) of the body's forward, from the shoulder line
    (left arm - right arm) crossed with up; 0 = facing +Z. p ``(T, 45, 3)``."""
    across = p[:, JOINT_INDEX["LeftArm"]] - p[:, JOINT_INDEX["RightArm"]]
    fwd = np.stack([-across[:, 2], np.zeros(len(p)), across[:, 0]], axis=-1)  # across x up
    return np.arctan2(fwd[:, 0], fwd[:, 2])


def turn(p: np.ndarray, yaw) -> np.ndarray:
    """Positions ``(T, 45, 3)`` turned about +Y by ``yaw`` (radians, scalar or ``(T,)``)."""
    yaw = np.broadcast_to(np.asarray(yaw, np.float64), (len(p),))
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    out = np.array(p, np.float64)
    x, z = out[..., 0].copy(), out[..., 2].copy()
    out[..., 0] = c * x + s * z
    out[..., 2] = -s * x + c * z
    return out


def _mean_angle(a: np.ndarray) -> float:
    return float(np.arctan2(np.sin(a).mean(), np.cos(a).mean()))


def arm_length(p: np.ndarray) -> float:
    from ..poses import arm_length as _arm
    return _arm(p)


def _hand_excursion(p: np.ndarray, side: str) -> np.ndarray:
    """``(T,)`` distance (arm lengths) of a hand from its place in frame 0, relative to its
    shoulder: how far the arm has moved away from where it started."""
    s = "Right" if side == "right" else "Left"
    rel = p[:, JOINT_INDEX[f"{s}Hand"]] - p[:, JOINT_INDEX[f"{s}Arm"]]
    return np.linalg.norm(rel - rel[:1], axis=-1) / arm_length(p)


def _turn_deg(p: np.ndarray, a: str, b: str) -> np.ndarray:
    """``(T,)`` angle (degrees) between bone direction a->b and its direction in frame 0."""
    d = _dirs(p, a, b)
    return np.degrees(np.arccos(np.clip(d @ d[0], -1.0, 1.0)))


def chain_shares(p: np.ndarray) -> dict[str, float]:
    """What a clip ``(T, 45, 3)`` drives (module docstring, "Driven chains"):
    chain -> share in [0, 1] (0 = the speech motion keeps the chain)."""
    out = {}
    reach = {side: float(_hand_excursion(p, side).max()) for side in ("right", "left")}
    need = max(ARM_DRIVEN, ARM_RELATIVE * max(reach.values()))
    for side in ("right", "left"):
        out[f"{side}_arm"] = 1.0 if reach[side] >= need else 0.0
    for chain, (a, b) in (("spine", ("Spine", "Neck")), ("head", ("Neck", "Head"))):
        turn_ = float(_turn_deg(p, a, b).max())
        out[chain] = round(min(1.0, max(LIGHT_SHARE, turn_ / FULL_TURN_DEG)), 3)
    return out


def _activity(p: np.ndarray, gesture: str, side: str) -> np.ndarray:
    """``(T,)`` the gesture's motion away from the first pose, in [0, 1] of its largest."""
    if gesture == "bow":
        a = _turn_deg(p, "Spine", "Neck")
    else:
        sides = ("right", "left") if side in ("both", "") else (side,)
        a = np.max([_hand_excursion(p, s) for s in sides], axis=0)
    top = a.max()
    return a / top if top > 0 else a


def _waving_side(p: np.ndarray, side: str) -> str:
    if side in ("right", "left"):
        return side
    e = {s: _hand_excursion(p, s).max() for s in ("right", "left")}
    return max(e, key=e.get)


def detect_stroke(p: np.ndarray, gesture: str, side: str = "") -> int:
    """The stroke frame of a clip ``(T, 45, 3)`` (module docstring, "Stroke")."""
    T = len(p)
    if gesture == "bow":
        return int(np.argmin(p[:, JOINT_INDEX["Head"], 1]))
    s = _waving_side(p, side)
    if gesture in OSCILLATING:
        S = "Right" if s == "right" else "Left"
        hand = p[:, JOINT_INDEX[f"{S}Hand"]]
        h = hand[:, 1]
        raised = np.flatnonzero(h >= h.min() + 0.5 * (h.max() - h.min()))
        if len(raised) == 0:
            return T // 2
        middle = 0.5 * (raised[0] + raised[-1])
        # the side-to-side motion in the body's frame (x after facing +Z): its turning points
        x = hand[:, 0] - p[:, JOINT_INDEX[f"{S}Arm"], 0]
        v = np.diff(x)
        turns = np.flatnonzero(np.sign(v[1:]) != np.sign(v[:-1])) + 1
        turns = turns[(turns >= raised[0]) & (turns <= raised[-1])]
        return int(turns[np.argmin(np.abs(turns - middle))]) if len(turns) else int(round(middle))
    sides = ("right", "left") if side == "both" else (s,)
    reach = np.max([_hand_excursion(p, x) for x in sides], axis=0)
    return int(np.argmax(reach))


def trim(p: np.ndarray, gesture: str, side: str, stroke: int) -> list[tuple[int, int]]:
    """The stretches of a take ``(T, 45, 3)`` that make its one gesture (module docstring,
    "Trimming"): ``[(first, end)]`` frames (end exclusive), or for a wave longer than
    :data:`MAX_CLIP_S` two stretches, its preparation and first cycles and its last cycles
    and retraction, cut at two turning points of the same phase (:func:`join_stretches`)."""
    T = len(p)
    act = _activity(p, gesture, side)
    on = np.flatnonzero(act > ACTIVE_FRACTION)
    pad = int(round(PAD_S * FPS))
    a, b = (int(on[0]) - pad, int(on[-1]) + 1 + pad) if len(on) else (0, T)
    a, b = max(0, a), min(T, b)
    most, least = int(round(MAX_CLIP_S * FPS)), int(round(MIN_CLIP_S * FPS))
    if b - a > most and gesture in OSCILLATING:
        peaks = _same_phase_turns(p[a:b], side) + a
        best = None
        for i in range(len(peaks)):
            for k in range(i + 1, len(peaks)):
                kept = (peaks[i] - a) + (b - peaks[k])
                # the most cycles that fit, kept on both sides of the cut
                if kept <= most and (best is None or kept > best[0]) and i >= 1 and k <= len(peaks) - 2:
                    best = (kept, int(peaks[i]), int(peaks[k]))
        if best is not None:
            return [(a, best[1]), (best[2], b)]
    if b - a > most:  # a few cycles around the stroke
        a = max(0, min(stroke - most // 2, T - most))
        b = a + most
    if b - a < least:
        a = max(0, min(a - (least - (b - a)) // 2, T - least))
        b = min(T, a + least)
    return [(a, b)]


def _same_phase_turns(p: np.ndarray, side: str) -> np.ndarray:
    """Frames where the waving hand, raised, is furthest out to its side (the same phase of
    every cycle of a wave): the local maxima of its sideways offset from its shoulder."""
    s = _waving_side(p, side)
    S = "Right" if s == "right" else "Left"
    hand = p[:, JOINT_INDEX[f"{S}Hand"]]
    h = hand[:, 1]
    x = (hand[:, 0] - p[:, JOINT_INDEX[f"{S}Arm"], 0]) * (-1.0 if S == "Right" else 1.0)
    raised = h >= h.min() + 0.5 * (h.max() - h.min())
    k = np.arange(1, len(x) - 1)
    peak = (x[k] >= x[k - 1]) & (x[k] > x[k + 1]) & raised[k]
    return k[peak]


#: Frames over which the jump at a cut between two stretches decays (inertialisation-like).
SEAM_FRAMES = 6


def join_stretches(p: np.ndarray, stretches: list[tuple[int, int]]) -> np.ndarray:
    """The stretches of ``p`` one after the other; at each cut the offset between the last
    frame before it and the first after it (two turning points of the same phase, a few cm
    apart) fades out over :data:`SEAM_FRAMES` frames of the later stretch: no jump."""
    parts = [np.array(p[a:b], np.float64) for a, b in stretches]
    for i in range(1, len(parts)):
        prev_end = parts[i - 1][-1]
        prev_v = parts[i - 1][-1] - parts[i - 1][-2]
        expected = prev_end + prev_v  # what the earlier stretch would do next
        offset = expected - parts[i][0]
        n = min(SEAM_FRAMES, len(parts[i]))
        fade = (1.0 - np.arange(n) / n)[:, None, None]
        parts[i][:n] += offset[None] * fade
    return np.concatenate(parts)


# --------------------------------------------------------------------------- building

def clip_from_bvh(path, *, label: str, style: str = "normal", stroke_s: float | None = None,
                  trim_s: tuple[float, float] | None = None, joint_map=None, licence: str = "",
                  attribution: str = "", user: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
    """One labelled clip from a BVH take (:func:`clip_from_positions` of its model-space
    positions at 20 fps); the entry names the take."""
    from .sources import source_positions

    parse_label(label)  # before the file is read
    raw, mask, _info = source_positions(path, joint_map=joint_map)
    return clip_from_positions(raw, mask, label=label, style=style, stroke_s=stroke_s, trim_s=trim_s,
                               licence=licence, attribution=attribution, user=user, name=Path(path).name)


def _seconds(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not math.isfinite(value):
        raise LibraryError(f"{what} {value!r}: a number of seconds")
    return float(value)


def clip_from_positions(positions, mask, *, label: str, style: str = "normal", stroke_s=None, trim_s=None,
                        licence: str = "", attribution: str = "", user: bool = True,
                        name: str = "") -> tuple[np.ndarray, np.ndarray, dict]:
    """One labelled clip: ``(positions (T, 45, 3) float64 cm facing +Z, joint mask (45,),
    gesture entry)`` from model-space positions ``(T, 45, 3)`` at 20 fps (NaN or anything
    in joints outside ``mask``; any units). trim_s: (start, end) seconds to keep (None:
    detected, or with ``user`` the whole clip); stroke_s: the stroke in seconds of the input
    (None: detected). A clip must be 0.3-30 s long (:data:`USER_CLIP_S`)."""
    from ...motion.proportions import bone_lengths, fill_missing, unit_scale

    gesture, side = parse_label(label)
    if not isinstance(style, str) or not _LABEL.match(style):
        raise LibraryError(f"gesture style {style!r}: use lower-case letters and digits joined by '-'")
    where = f"{name}: " if name else ""
    mask = np.asarray(mask, bool)
    lacking = [j for j in ("RightArm", "RightForeArm", "RightHand", "LeftArm", "LeftForeArm", "LeftHand")
               if not mask[JOINT_INDEX[j]]]
    if lacking:
        raise LibraryError(f"{where}the skeleton lacks the arm joints {', '.join(lacking)}")
    raw = np.asarray(positions, np.float64)
    if not np.all(np.isfinite(raw[:, mask])):
        raise LibraryError(f"{where}positions contain NaN or infinite values")
    carried = np.where(mask[None, :, None], raw, 0.0)
    scale = unit_scale(bone_lengths(carried))
    p = fill_missing(carried * scale, mask)
    p = turn(p, -_mean_angle(facing(p[: max(1, int(0.5 * FPS))])))
    T = len(p)
    if trim_s is not None:
        if len(trim_s) != 2:
            raise LibraryError(f"{where}trim {trim_s!r}: give (start, end) in seconds")
        a, b = (int(round(_seconds(t, "trim") * FPS)) for t in trim_s)
        if not (0 <= a < b <= T):
            raise LibraryError(f"{where}trim {tuple(trim_s)} lies outside the take (0-{T / FPS:.2f} s)")
        stretches = [(a, b)]
    elif user:
        stretches = [(0, T)]
    else:
        stretches = trim(p, gesture, side, detect_stroke(p, gesture, side))
    clip = join_stretches(p, stretches)
    seconds = len(clip) / FPS
    lo, hi = USER_CLIP_S
    if not (lo <= seconds <= hi):
        raise LibraryError(f"{where}a labelled clip must be {lo:g}-{hi:g} s long, this one is {seconds:.2f} s")
    detected = detect_stroke(clip, gesture, side)
    stroke = detected
    if stroke_s is not None:
        stroke = _clip_frame(stretches, int(round(_seconds(stroke_s, "stroke") * FPS)))
        if stroke is None:
            raise LibraryError(f"{where}stroke {stroke_s:g} s lies outside the clip "
                               f"({stretches[0][0] / FPS:.2f}-{stretches[-1][1] / FPS:.2f} s of the take)")
    entry = {"label": label, "gesture": gesture, "side": side, "style": style,
             "stroke": int(stroke), "stroke_detected": int(detected),
             "trim_s": [[round(x / FPS, 3), round(y / FPS, 3)] for x, y in stretches],
             "seconds": round(seconds, 3), "take": name,
             "chains": chain_shares(clip), "attribution": attribution}
    if licence:
        entry["licence"] = licence
    return clip, mask, entry


def _clip_frame(stretches, frame: int) -> int | None:
    """The clip frame that plays take frame ``frame`` (None: cut out or outside)."""
    k = 0
    for a, b in stretches:
        if a <= frame < b:
            return k + frame - a
        k += b - a
    return None


def from_labelled(clips, masks, entries, *, names) -> MotionLibrary:
    """A vocabulary from :func:`clip_from_bvh` results (or clips of actions): a
    MotionLibrary whose manifest has the gestures block and one ``gesture`` entry per clip."""
    from .sources import from_clips

    labels = [(e["label"], e["style"]) for e in entries]
    dup = {x for x in labels if labels.count(x) > 1}
    if dup:
        raise LibraryError("two clips with the same label and style: "
                           + ", ".join(f"{a}:{b}" for a, b in sorted(dup)))
    lib = from_clips(clips, names=names, licences=[e.pop("licence", "") for e in entries],
                     joint_mask=np.stack(masks), details=[{"gesture": e} for e in entries])
    lib.manifest["gestures"] = {"format_version": GESTURES_FORMAT_VERSION,
                                "labels": sorted({e["label"] for e in entries}),
                                "note": "labelled clips for cues (docs/matching.md, 'Gesture vocabulary')"}
    return lib


def build(sources, *, labels, styles=None, joint_map=None, licence: str = "", strokes=None,
          trims=None, user: bool = True, attribution: str = "") -> MotionLibrary:
    """A vocabulary from BVH takes: one clip per file, labelled ``labels[i]`` (one label
    for all, or one per file) in ``styles[i]`` (default ``normal``); strokes / trims:
    per-file overrides in seconds of the take (None entries: detected)."""
    from .sources import _as_list, _licence_beside, find_sources

    files = find_sources(sources)
    n = len(files)
    labels = _as_list(labels, n, "labels")
    styles = _as_list(styles or "normal", n, "styles")
    strokes = [None] * n if strokes is None else _as_list(strokes, n, "strokes")
    trims = [None] * n if trims is None else _as_list(trims, n, "trims")
    clips, masks, entries, names = [], [], [], []
    for i, f in enumerate(files):
        text = licence or _licence_beside(f)[0]
        clip, mask, entry = clip_from_bvh(f, label=labels[i], style=styles[i], stroke_s=strokes[i],
                                          trim_s=trims[i], joint_map=joint_map, licence=text,
                                          attribution=attribution, user=user)
        clips.append(clip)
        masks.append(mask)
        entries.append(entry)
        names.append(f.name)
    return from_labelled(clips, masks, entries, names=names)


RECIPE = BUNDLED_VOCABULARY.with_name("recipe.json")


def build_recipe(recipe, root) -> MotionLibrary:
    """The bundled vocabulary from its recipe (``data/gestures/recipe.json``: the takes of the
    dataset, with label, style and optional ``trim_s`` / ``stroke_s`` overrides) and ``root``,
    a checkout of the Bandai Namco Research Motion Dataset. Every clip carries its licence
    and :data:`BANDAI_ATTRIBUTION`."""
    from ...common.files import read_json

    spec = read_json(recipe, "vocabulary recipe", LibraryError)
    if spec.get("format") != "ddcccae-gestures-vocabulary-recipe" or spec.get("format_version") != 1:
        raise LibraryError(f"{recipe}: not a vocabulary recipe of format version 1")
    clips, masks, entries, names = [], [], [], []
    for t in spec["takes"]:
        path = Path(root) / t["take"]
        clip, mask, entry = clip_from_bvh(path, label=t["label"], style=t["style"], user=False,
                                          stroke_s=t.get("stroke_s"), trim_s=t.get("trim_s"),
                                          licence=spec["licence"], attribution=BANDAI_ATTRIBUTION)
        clips.append(clip)
        masks.append(mask)
        entries.append(entry)
        names.append(path.name)
    return from_labelled(clips, masks, entries, names=names)


# --------------------------------------------------------------------------- reading

class Vocabulary:
    """A loaded vocabulary: its library and the clips by (label, style).

    ``clips``: list of dicts with ``label``, ``gesture``, ``side``, ``style``, ``stroke``,
    ``chains``, ``positions`` ``(T, 45, 3)`` float32 (model space, facing +Z), ``name``."""

    def __init__(self, library: MotionLibrary, where: str = "vocabulary"):
        block = library.manifest.get("gestures")
        if not isinstance(block, dict):
            raise LibraryError(f"{where}: a motion library without gesture labels, not a vocabulary")
        version = block.get("format_version")
        if not isinstance(version, int) or version > GESTURES_FORMAT_VERSION or version < 1:
            raise LibraryError(f"{where}: gestures format version {version!r}; this version reads up to "
                               f"{GESTURES_FORMAT_VERSION} (a newer extension wrote it)")
        self.library = library
        self.clips = []
        starts = library.clip_starts
        for c, src in enumerate(library.manifest["sources"]):
            g = src.get("gesture")
            if not isinstance(g, dict):
                raise LibraryError(f"{where}: clip {src.get('name')!r} has no gesture entry")
            n = int(starts[c + 1] - starts[c])
            if not (0 <= int(g.get("stroke", -1)) < n):
                raise LibraryError(f"{where}: clip {src.get('name')!r}: stroke outside the clip")
            self.clips.append(dict(g, name=src["name"], licence=src.get("licence", ""),
                                   positions=library.positions[starts[c]:starts[c + 1]]))

    def gestures(self) -> list[str]:
        """The names a cue may use: every label, and each gesture's bare name."""
        out = {c["label"] for c in self.clips} | {c["gesture"] for c in self.clips}
        return sorted(out)

    def styles(self, name: str) -> list[str]:
        return sorted({c["style"] for c in self._named(name)})

    def _named(self, name: str) -> list[dict]:
        exact = [c for c in self.clips if c["label"] == name]
        return exact or [c for c in self.clips if c["gesture"] == name]

    def find(self, name: str, style: str = "") -> dict:
        """The clip for a cue ``name`` (``wave``, ``wave-right``, ``bow``) in ``style``
        (empty: ``normal`` if there is one, else the first). A bare gesture with sides is
        its right-hand clip. LibraryError naming what exists for an unknown name or style."""
        found = self._named(name)
        if not found:
            raise LibraryError(f"unknown gesture {name!r}; the vocabulary has: {', '.join(self.gestures())}")
        if name in GESTURES and len({c['label'] for c in found}) > 1:
            right = [c for c in found if c["side"] == "right"]
            found = right or found
        if style:
            match = [c for c in found if c["style"] == style]
            if not match:
                raise LibraryError(f"gesture {name!r} has no style {style!r}; its styles: "
                                   f"{', '.join(sorted({c['style'] for c in found}))}")
            return match[0]
        normal = [c for c in found if c["style"] == "normal"]
        return (normal or found)[0]


def merged(first: Vocabulary, then: Vocabulary) -> Vocabulary:
    """One vocabulary of both: ``first``'s clips win a label and style both have (a user's
    own clips over the bundled ones)."""
    out = Vocabulary.__new__(Vocabulary)
    out.library = first.library
    have = {(c["label"], c["style"]) for c in first.clips}
    out.clips = list(first.clips) + [c for c in then.clips if (c["label"], c["style"]) not in have]
    return out


def load(path=None) -> Vocabulary:
    """The vocabulary at ``path`` (None: the bundled one); LibraryError for a file that is not
    one (another skeleton, a newer format, no gesture labels)."""
    from .npz import load as load_library

    p = BUNDLED_VOCABULARY if path is None or path == "" else Path(path)
    return Vocabulary(load_library(p), where=str(p))
