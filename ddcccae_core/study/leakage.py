"""Leakage: the captured motion a matched condition may play must not contain the natural
motion it is compared with. Found by source name and by content (positions within
``LEAK_TOLERANCE_CM``), then excluded from the library per job (``docs/stimuli.md``).

Frames are 20 fps library frames; positions model space ``(T, 45, 3)`` cm.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..common.errors import StudyError
from .plan import Condition, Plan, Segment
from ..common.limits import MODEL_FPS


#: A library frame within this distance of one of a segment's natural poses (cm, mean over
#: the library's carried joints of the joint distance) is taken for the segment's own capture.
LEAK_TOLERANCE_CM = 1.0


LIBRARY_FPS = MODEL_FPS  # a library's frame rate (library.FPS, fixed by the format; numbers frames here)


def _natural(plan: Plan, path: Path) -> np.ndarray:
    """``(T, 45, 3)`` float32 upper-body positions of a BVH at 20 fps (read once per plan)."""
    from ..motion import bvh

    key = ("natural", path)
    if key not in plan.cache:
        motion = plan.cache.get(("bvh", path))
        motion = bvh.read_bvh(path) if motion is None else motion
        plan.cache[key] = bvh.upper_body_positions(motion, fps=LIBRARY_FPS)
    return plan.cache[key]


def _plan_library(plan: Plan, path: Path | None):
    from ..matching import library

    key = ("library", path)
    if key not in plan.cache:
        plan.cache[key] = library.load(path)
    return plan.cache[key]


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[list[int]] = []
    for a, b in sorted(ranges):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def _generation_frames(plan: Plan, seg: Segment, cond: Condition, n_natural: int) -> tuple[int, int]:
    """Frames ``[n0, n1)`` of the segment's BVH (20 fps) the model condition runs on: the
    video plus ``context_s`` on each side."""
    offset = seg.bvh_offset_s
    lo = math.floor((seg.start_s - plan.render["lead_in_s"] - cond.context_s + offset) * LIBRARY_FPS)
    return max(0, lo), min(n_natural, math.ceil((seg.end_s + cond.context_s + offset) * LIBRARY_FPS))


def _content_pairs(plan: Plan, library_path: Path | None, bvh_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(library frames, take frames)``: every pair within :data:`LEAK_TOLERANCE_CM` of a
    library and the natural motion (or its mirror image) of one BVH, for the frames any
    matched condition on that library runs on in any segment of that BVH. One search per
    (library, BVH), however many segments and conditions share them.

    Every hop-th take frame is compared: the search plays at least ``hop`` frames in a row,
    so any copy it could play holds one of them (and the product is hop times smaller)."""
    from ..matching import MatchOptions
    from ..matching import library as library_module
    from ..motion import skeleton

    key = ("pairs", library_path, bvh_path)
    if key not in plan.cache:
        natural = _natural(plan, bvh_path)
        need = np.zeros(len(natural), bool)
        for seg in plan.segments:
            if seg.bvh != bvh_path:
                continue
            for cond in plan.conditions:
                if cond.kind == "model" and cond.style == "matched" and cond.library == library_path:
                    n0, n1 = _generation_frames(plan, seg, cond, len(natural))
                    need[n0:n1] = True
        step = MatchOptions().hop
        grid = np.flatnonzero(need[::step]) * step
        if len(grid) == 0:
            plan.cache[key] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        else:
            part = natural[grid]
            query = np.concatenate([part, skeleton.mirror_positions(part).astype(np.float32)])
            lf, qi = library_module.frames_near(_plan_library(plan, library_path), query,
                                                tolerance_cm=LEAK_TOLERANCE_CM)
            plan.cache[key] = (lf, grid[qi % len(grid)])
    return plan.cache[key]


def library_overlap(plan: Plan, seg: Segment, cond: Condition) -> dict:
    """Does the library of matched condition ``cond`` hold ``seg``'s own capture, and which
    of its frames must the search then go without (docs/stimuli.md, "Leakage")?

    The range a job's search may not use is the segment's video range widened by the
    condition's context and one matching window on each side (seconds on the segment's BVH
    timeline: ``[start_s - lead_in_s - context_s - window, end_s + context_s + window]``
    + ``bvh_offset_s``). It is found two ways:

    - by source: a clip whose manifest ``name`` or ``path`` has the stem of the segment's
      BVH or audio file (idle motion *derived* from a take is not that take's moment and
      is left alone); its frames of that range, frame = 20 · seconds;
    - by content: library frames within :data:`LEAK_TOLERANCE_CM` of the segment's natural
      motion over the generation's range, or of its mirror image
      (``library.frames_near``); each such frame aligns the clip with the take, and the
      range is excluded at that alignment.

    The mirror image of every excluded range is excluded too (``library.mirror_partner``).
    Returns ``{"found_by": [...], "exclude": [{"clip", "name", "mirrored", "frames":
    [first, end)}]}`` (clip indices and frames of the library as loaded; empty when the
    library does not hold the segment).
    """
    from ..matching import MatchOptions
    from ..matching import library as library_module

    lib = _plan_library(plan, cond.library)
    fps, lead = LIBRARY_FPS, plan.render["lead_in_s"]
    offset = seg.bvh_offset_s if seg.bvh is not None else 0.0
    margin = cond.context_s + MatchOptions().window / fps
    lo_f = math.floor((seg.start_s - lead - margin + offset) * fps + 1e-9)
    hi_f = math.ceil((seg.end_s + margin + offset) * fps - 1e-9)
    sources = lib.manifest.get("sources") or []
    lengths = np.diff(lib.clip_starts)
    ranges: dict[int, list[tuple[int, int]]] = {}
    found: list[str] = []

    stems = {seg.audio.stem} | ({seg.bvh.stem} if seg.bvh is not None else set())
    for c, entry in enumerate(sources):
        if not isinstance(entry, dict) or entry.get("derived_from"):
            continue
        names = {Path(str(entry.get("name", ""))).stem} | ({Path(str(entry["path"])).stem} if entry.get("path") else set())
        if names & stems:
            first = int((entry.get("excerpt") or [0, 0])[0])  # an excerpt's frame 0 is the take's frame `first`
            a, b = max(0, lo_f - first), min(int(lengths[c]), hi_f - first)
            if a < b:
                ranges.setdefault(c, []).append((a, b))
                if "source" not in found:
                    found.append("source")

    if seg.bvh is not None:
        natural = _natural(plan, seg.bvh)
        n0, n1 = _generation_frames(plan, seg, cond, len(natural))
        lf, take = _content_pairs(plan, cond.library, seg.bvh)
        mine = (take >= n0) & (take < n1)
        lf, take = lf[mine], take[mine]
        if len(lf):
            found.append("content")
            clip = lib.clip_index()[lf]
            shift = (lf - lib.clip_starts[clip]) - take  # the clip's frame of the take's frame 0
            for c, d in set(zip(clip.tolist(), shift.tolist())):
                a, b = max(0, lo_f + d), min(int(lengths[c]), hi_f + d)
                if a < b:
                    ranges.setdefault(c, []).append((a, b))
    for c in list(ranges):  # the mirror image is the same moment
        partner = library_module.mirror_partner(lib, c)
        if partner is not None:
            ranges.setdefault(partner, []).extend(ranges[c])
    exclude = []
    for c in sorted(ranges):
        entry = sources[c] if c < len(sources) and isinstance(sources[c], dict) else {}
        for a, b in _merge(ranges[c]):
            exclude.append({"clip": c, "name": entry.get("name"), "mirrored": bool(entry.get("mirrored")),
                            "frames": [int(a), int(b)]})
    return {"found_by": found, "exclude": exclude}


def _where(exclude: list[dict]) -> str:
    """'2_scott_0_1_1.bvh 7.00-20.50 s (and its mirror)' for messages."""
    parts = []
    for e in exclude:
        if e["mirrored"] and any(not o["mirrored"] and o["name"] == e["name"] and o["frames"] == e["frames"]
                                 for o in exclude):
            continue
        mirror = any(o["mirrored"] != e["mirrored"] and o["name"] == e["name"] and o["frames"] == e["frames"]
                     for o in exclude)
        a, b = (f / LIBRARY_FPS for f in e["frames"])
        parts.append(f"{e['name']}{' (mirror)' if e['mirrored'] else ''} {a:.2f}-{b:.2f} s"
                     + (" and its mirror" if mirror else ""))
    return ", ".join(parts)


def apply_exclusion(lib, exclude: list[dict], where: str = "job"):
    """``lib`` without the frames a job's ``motion.exclude`` lists (:func:`library_overlap`);
    StudyError if the library no longer has the clips the plan saw (planned on another
    library file: plan again)."""
    from ..matching import library as library_module

    sources = lib.manifest.get("sources") or []
    for e in exclude:
        c = e.get("clip")
        if not isinstance(c, int) or not 0 <= c < len(sources) or sources[c].get("name") != e.get("name") \
                or bool(sources[c].get("mirrored")) != bool(e.get("mirrored")):
            raise StudyError(f"{where}: the motion library is not the one the study was planned with "
                             f"(its clip {c!r} is not {e.get('name')!r}); plan the study again")
    return library_module.without_frames(lib, [(e["clip"], *e["frames"]) for e in exclude], mirror=False,
                                         reason="the rated segment's own capture (docs/stimuli.md, Leakage)")


def _model_label(path: Path) -> str:
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def leakage(plan: Plan) -> tuple[dict, list[str]]:
    """Leakage of every model condition on every segment (docs/stimuli.md, "Leakage").

    Returns ``(records, warnings)``: ``records[(segment index, condition index)]`` for model
    conditions, ``{"library": None (style "model") or {"holds_segment", "found_by",
    "excluded", "allow_overlap", "ranges": [{"name", "mirrored", "frames", "seconds"}]},
    "model_trained_on_s": seconds of the video's range the model was trained on (None: the
    model does not say), "exclude": the job's motion.exclude list}``; ``warnings``: one
    ``warning:`` line per (model, segment) trained on and per segment a condition with
    ``allow_overlap = true`` keeps. StudyError (one line naming the plan, condition and
    segment) when excluding the segment leaves the library without a clip of one matching
    window.
    """
    from ..common.errors import LibraryError
    from ..matching import MatchOptions
    from ..model import runtime

    lead, window = plan.render["lead_in_s"], MatchOptions().window
    records, warnings = {}, []
    manifests = {}
    for cond in plan.conditions:
        if cond.kind == "model" and cond.model not in manifests:
            manifests[cond.model] = runtime.training_manifest(runtime.read_model_json(cond.model))
    for si, seg in enumerate(plan.segments):
        trained = {}
        for model, manifest in manifests.items():
            if manifest is None:
                trained[model] = None
                continue
            takes = [seg.bvh.stem] if seg.bvh is not None else []
            takes += [seg.audio.stem] if seg.audio.stem not in takes else []
            # Training pairs a take's speech and motion frame by frame from 0: its seconds are
            # the audio's, and the model hears the segment's audio range.
            trained[model] = max(runtime.trained_seconds(manifest, t, seg.start_s - lead, seg.end_s)
                                 for t in takes)
            if trained[model] > 0:
                names = ", ".join(c.name for c in plan.conditions if c.kind == "model" and c.model == model)
                warnings.append(f"warning: {plan.source}: model {_model_label(model)} (condition "
                                f"{names}) was trained on {seg.label}: {trained[model]:.2f} of the video's "
                                f"{seg.duration_s + lead:.2f} s are its training data (model.json "
                                "training.manifest); its ratings there are not a test on unseen speech")
        for ci, cond in enumerate(plan.conditions):
            if cond.kind != "model":
                continue
            rec = {"library": None, "model_trained_on_s": None if trained[cond.model] is None
                   else round(trained[cond.model], 3), "exclude": []}
            records[(si, ci)] = rec
            if cond.style != "matched":
                continue
            found = library_overlap(plan, seg, cond)
            holds = bool(found["exclude"])
            rec["library"] = {"holds_segment": holds, "found_by": found["found_by"],
                              "excluded": holds and not cond.allow_overlap, "allow_overlap": cond.allow_overlap,
                              "ranges": [dict(e, seconds=[round(f / LIBRARY_FPS, 3) for f in e["frames"]])
                                         for e in found["exclude"]]}
            if not holds:
                continue
            where = f"{plan.source}: condition {cond.name}, {seg.label}"
            if cond.allow_overlap:
                warnings.append(f"warning: {where}: the library holds the segment's own capture "
                                f"({_where(found['exclude'])}; found by {' and '.join(found['found_by'])}) and "
                                "allow_overlap = true: the matched motion may replay the natural motion")
                continue
            lib = _plan_library(plan, cond.library)
            try:
                left = apply_exclusion(lib, found["exclude"], where)
            except LibraryError:
                left = None
            lengths = [] if left is None else [
                n for n, e in zip(np.diff(left.clip_starts).tolist(), left.manifest["sources"]) if not e.get("idle")]
            if not lengths or max(lengths) < window:
                what = "empty" if not lengths else f"without a clip of {window} frames (one matching window)"
                raise StudyError(f"{where}: the library holds the segment's own capture "
                                 f"({_where(found['exclude'])}), and without it the library is {what}; "
                                 "use a library of other takes, or allow_overlap = true")
            rec["exclude"] = found["exclude"]
    return records, warnings
