"""A study plan (TOML) read and checked: segments, conditions, render settings, participants
and attention checks (``docs/stimuli.md`` has the format; ``presets/stimuli/example.toml``
an example). Every problem raises one :class:`StudyError` naming the plan file, the entry
(``[[segments]] 2``) and the value. Times are seconds on the audio file's timeline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path


from ..common import limits
from ..speech.audio import audio_duration
from ..common.errors import GestureError, RangeError, StudyError
from ..common.files import read_toml
from ..matching import DEFAULT_STYLE, STYLES  # a model condition's style; the product's default
from ..motion import rig_files
from . import hemvip, rating_page
from .ids import _segment_text


JOBS_FORMAT = "ddcccae-stimulus-jobs"


KEY_FORMAT = "ddcccae-stimulus-key"


FORMAT_VERSION = 1


#: Condition kinds a plan may use (paper §4: N, M, systems, simple anchors).
KINDS = ("natural", "mismatched", "model", "mean_pose")


ENGINES = ("WORKBENCH", "EEVEE", "CYCLES")


LABELS = rating_page.LABELS  # the rating scale's bands, shown by the page


HEMVIP_MAX_VIDEOS = hemvip.MAX_VIDEOS  # HEMVIP's video page refuses more stimuli than this


#: The fields of one job in ``jobs.json`` (the renderer's contract), for docs and tests.
JOB_FIELDS = {
    "id": "blinded stimulus id (lowercase base32, 12 characters); also the video's file stem",
    "output": "video path relative to the render output folder: 'videos/<id>.mp4'",
    "duration_s": "video length in seconds = audio.end_s - audio.start_s",
    "audio": "{'path': absolute audio file, 'start_s', 'end_s'}: the speech range the video shows",
    "with_audio": "true: mux the speech (AAC) into the MP4; false: silent video (human-likeness)",
    "motion": "{'kind': 'bvh' | 'model' | 'mean_pose', ...}: see MOTION_KINDS",
    "overlay": "null, or {'text', 'start_s', 'end_s'} (seconds from the video's start): attention checks",
    "render": "{'character', 'bonemap', 'camera', 'resolution', 'fps', 'engine', 'lead_in_s', 'quality'}, same "
              "for every job; quality: 'draft', 'standard', 'high' or a sample count (limits.check_quality)",
    "framing": "[motion, ...]: the captured motions (natural, mismatched donor, mean pose) of the job's "
               "segment, the same list for every condition of it; the camera frames the character over "
               "all of them, so each condition of a segment is seen through the identical camera",
}


MOTION_KINDS = {
    "bvh": "{'bvh': absolute path, 'start_s', 'end_s'}: natural motion from the BVH's own timeline "
           "(used for both N and the mismatched anchor M, so the job list does not reveal which)",
    "model": "{'model': absolute model folder, 'context_s', 'style', 'library'}: generate from the "
             "job's audio; run on up to context_s extra seconds either side, then cut to the audio "
             "range. style: 'matched' (motion matching on 'library', an absolute .npz path or null "
             "for the bundled one) or 'model' (the model's output; also what a job without style is). "
             "Matched jobs whose library holds the segment's own capture carry 'exclude': "
             "[{'clip', 'name', 'mirrored', 'frames': [first, end)}], library frames the search goes "
             "without (docs/stimuli.md, Leakage)",
    "mean_pose": "{'bvh': path} or {'model': folder}: one static pose held for the whole video, the "
                 "mean upper-body joint positions of that BVH or the model's training motion mean",
}


_PLAN_KEYS = {"study", "render", "segments", "conditions", "participants", "attention", "hemvip"}


_STUDY_KEYS = {"name", "seed", "with_audio", "question", "instructions"}


#: What the renderers import as a character (``addon/stimuli_render.py``).
CHARACTER_SUFFIXES = (".fbx", ".glb", ".gltf", ".blend")


_RENDER_KEYS = {"character", "bonemap", "camera", "resolution", "fps", "engine", "lead_in_s", "quality"}


_CAMERA_KEYS = {"framing", "margin", "location", "look_at", "lens_mm"}


_SEGMENT_KEYS = {"audio", "bvh", "bvh_offset_s", "start_s", "end_s", "split_s", "first_s", "max_segments"}


_CONDITION_KEYS = {"name", "kind", "bvh", "model", "context_s", "style", "library", "rest", "pause_seconds",
                   "allow_overlap"}


_PARTICIPANT_KEYS = {"count", "pages", "prefix"}


_ATTENTION_KEYS = {"per_participant", "pool", "tolerance", "text"}


DEFAULT_QUESTIONS = {
    True: "How appropriate are the character's gestures for the speech?",
    False: "How human-like does the character's motion look?",
}


DEFAULT_ATTENTION_TEXT = "Attention! Please rate this video {score}."


@dataclass(frozen=True)
class Segment:
    """One speech segment: seconds on ``audio``'s timeline; ``bvh`` time = audio time + offset."""

    audio: Path
    start_s: float
    end_s: float
    bvh: Path | None = None
    bvh_offset_s: float = 0.0
    label: str = ""  # "segment 2 (take.wav 10.00-18.00 s)" for messages

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True)
class Condition:
    name: str
    kind: str
    bvh: Path | None = None
    model: Path | None = None
    context_s: float = 2.0
    style: str | None = None  # model conditions: "matched" | "model"
    library: Path | None = None  # matched conditions: a library .npz (None: the bundled one)
    rest: bool = True  # matched conditions: rest in pauses (matching.MatchOptions.rest)
    pause_seconds: float = 0.7  # matched conditions: the shortest pause the hands settle in
    allow_overlap: bool = False  # matched conditions: keep the segment's own capture in the library


@dataclass
class Plan:
    """A parsed, checked study plan. Paths are absolute (resolved against the plan's folder)."""

    name: str
    seed: int
    with_audio: bool
    question: str
    instructions: str
    render: dict
    segments: list[Segment]
    conditions: list[Condition]
    participants: int = 1
    pages_per_participant: int = 0  # 0: every segment
    participant_prefix: str = "P"
    attention_per_participant: int = 1
    attention_pool: int = 0  # 0: one per segment
    attention_tolerance: float = 3.0
    attention_text: str = DEFAULT_ATTENTION_TEXT
    hemvip: hemvip.Settings = field(default_factory=hemvip.Settings)  # the [hemvip] table
    source: str = "<plan>"
    durations: dict = field(default_factory=dict)  # path -> seconds, measured once
    cache: dict = field(default_factory=dict, repr=False, compare=False)  # natural motion, libraries: read once


def _fail(source: str, where: str, msg: str) -> StudyError:
    return StudyError(f"{source}: {where}: {msg}" if where else f"{source}: {msg}")


def _table(value, source: str, where: str, allowed: set[str]) -> dict:
    if not isinstance(value, dict):
        raise _fail(source, where, f"expected a table, got {type(value).__name__}")
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise _fail(source, where, f"unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")
    return value


def _number(d: dict, key: str, source: str, where: str, default=None, *, positive=False,
            minimum: float | None = None) -> float:
    value = d.get(key, default)
    if value is None:
        raise _fail(source, where, f"{key} is required")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _fail(source, where, f"{key} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise _fail(source, where, f"{key} must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise _fail(source, where, f"{key} must be >= {minimum}, got {value!r}")
    return float(value)


def _integer(d: dict, key: str, source: str, where: str, default: int, minimum: int,
             maximum: int | None = None) -> int:
    value = d.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _fail(source, where, f"{key} must be an integer >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise _fail(source, where, f"{key} must be an integer from {minimum} to {maximum} "
                                   f"(docs/limits.md), got {value!r}")
    return value


def _bounded(d: dict, key: str, source: str, where: str, default, lo: float, hi: float, *,
             lo_open: bool = False) -> float:
    """A number in its allowed range (:mod:`limits`); the message names the plan entry."""
    value = d.get(key, default)
    if value is None:
        raise _fail(source, where, f"{key} is required")
    try:
        return float(limits.check_number(value, key, lo, hi, lo_open=lo_open))
    except RangeError as err:
        raise _fail(source, where, f"{err} (docs/limits.md)") from None


_PREFIX_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def _string(d: dict, key: str, source: str, where: str, default=None) -> str:
    value = d.get(key, default)
    if not isinstance(value, str) or not value.strip():
        raise _fail(source, where, f"{key} must be a non-empty string, got {value!r}")
    return value


def _path(d: dict, key: str, base: Path, source: str, where: str, *, directory=False) -> Path | None:
    if key not in d:
        return None
    path = (base / _string(d, key, source, where)).resolve()
    if directory:
        if not path.is_dir():
            raise _fail(source, where, f"{key}: folder not found: {path}")
    elif not path.is_file():
        raise _fail(source, where, f"{key}: file not found: {path}")
    return path


def _bvh_duration(path: Path, cache: dict | None = None) -> float:
    from ..motion import bvh  # the parser checks the file; its errors name the line

    motion = bvh.read_bvh(path)
    if cache is not None:  # the leakage check needs its motion: parse it once
        cache[("bvh", path)] = motion
    return motion.duration  # time of the last frame


def _duration(plan_durations: dict, path: Path, kind: str, cache: dict | None = None) -> float:
    if path not in plan_durations:
        plan_durations[path] = audio_duration(path) if kind == "audio" else _bvh_duration(path, cache)
    return plan_durations[path]


def load_plan(path) -> Plan:
    """Read and check a study plan (TOML); every problem raises one :class:`StudyError`
    naming the plan file, the entry (``[[segments]] 2``) and the value."""
    path = Path(path)
    source = str(path)
    data = read_toml(path, "plan file", StudyError)
    return parse_plan(data, base=path.resolve().parent, source=source)


def parse_plan(data: dict, *, base: Path, source: str = "<plan>") -> Plan:
    """Check a plan given as a dict (``tomllib`` output); relative paths resolve against ``base``."""
    _table(data, source, "", _PLAN_KEYS)
    study = _table(data.get("study", {}), source, "[study]", _STUDY_KEYS)
    if "seed" not in study:
        raise _fail(source, "[study]", "seed is required (an integer; keep it private)")
    seed = _integer(study, "seed", source, "[study]", 0, 0)
    with_audio = study.get("with_audio", True)
    if not isinstance(with_audio, bool):
        raise _fail(source, "[study]", f"with_audio must be true or false, got {with_audio!r}")
    render = _parse_render(_table(data.get("render", {}), source, "[render]", _RENDER_KEYS), base, source)
    plan = Plan(
        name=_string(study, "name", source, "[study]", "study"), seed=seed, with_audio=with_audio,
        question=_string(study, "question", source, "[study]", DEFAULT_QUESTIONS[with_audio]),
        instructions=_string(study, "instructions", source, "[study]",
                             "Watch each video to the end, then rate it on the scale from 0 to 100."),
        render=render, segments=[], conditions=[], source=source)
    plan.conditions = _parse_conditions(data.get("conditions"), base, source)
    plan.segments = _parse_segments(data.get("segments"), base, source, plan)
    _check_conditions_fit(plan)

    people = _table(data.get("participants", {}), source, "[participants]", _PARTICIPANT_KEYS)
    plan.participants = _integer(people, "count", source, "[participants]", 1, 1, limits.MAX_PARTICIPANTS)
    plan.pages_per_participant = _integer(people, "pages", source, "[participants]", 0, 0)
    if plan.pages_per_participant > len(plan.segments):
        raise _fail(source, "[participants]", f"pages = {plan.pages_per_participant} but the plan has "
                                              f"only {len(plan.segments)} segments")
    plan.participant_prefix = _string(people, "prefix", source, "[participants]", "P")
    if not set(plan.participant_prefix) <= _PREFIX_CHARS or len(plan.participant_prefix) > 32:
        # the prefix names files (hemvip/<prefix>01.json): no folders, no way out of --out
        raise _fail(source, "[participants]", f"prefix must be up to 32 letters, digits, '_' or '-', "
                                              f"got {plan.participant_prefix!r}")

    plan.hemvip = hemvip.parse_settings(data.get("hemvip", {}), base=base, source=source)
    att = _table(data.get("attention", {}), source, "[attention]", _ATTENTION_KEYS)
    plan.attention_per_participant = _integer(att, "per_participant", source, "[attention]", 1, 0)
    plan.attention_pool = _integer(att, "pool", source, "[attention]", 0, 0, limits.MAX_ATTENTION_POOL)
    plan.attention_tolerance = _number(att, "tolerance", source, "[attention]", 3.0, minimum=0.0)
    plan.attention_text = _string(att, "text", source, "[attention]", DEFAULT_ATTENTION_TEXT)
    if "{score}" not in plan.attention_text:
        raise _fail(source, "[attention]", "text must contain '{score}' (the score to enter)")
    n_pages = plan.pages_per_participant or len(plan.segments)
    if plan.attention_per_participant > n_pages:
        raise _fail(source, "[attention]", f"per_participant = {plan.attention_per_participant} is more "
                                           f"than the {n_pages} pages a participant sees")
    return plan


def _parse_render(r: dict, base: Path, source: str) -> dict:
    where = "[render]"
    character = _path(r, "character", base, source, where)
    if character is None:
        raise _fail(source, where, "character is required (the rig file every stimulus uses)")
    if character.suffix.lower() not in CHARACTER_SUFFIXES:
        raise _fail(source, where, f"character {character}: use an .fbx, .glb/.gltf or .blend file")
    try:  # a broken or hostile file never reaches Blender's importer in the renderers
        (rig_files.check_blend if character.suffix.lower() == ".blend" else rig_files.check_rig_file)(character)
    except rig_files.RigFileError as err:
        raise _fail(source, where, f"character {err}") from None
    bonemap = _path(r, "bonemap", base, source, where)
    res = r.get("resolution", [640, 360])
    if (not isinstance(res, list) or len(res) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and 16 <= v <= limits.MAX_RESOLUTION
                       and v % 2 == 0 for v in res)):
        raise _fail(source, where, f"resolution must be [width, height], even integers from 16 to "
                                   f"{limits.MAX_RESOLUTION}, got {res!r}")
    engine = r.get("engine", "WORKBENCH")
    if engine not in ENGINES:
        raise _fail(source, where, f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    try:
        quality = limits.check_quality(r.get("quality", limits.DEFAULT_QUALITY), "quality")
    except GestureError as err:
        raise _fail(source, where, str(err)) from None
    cam = _table(r.get("camera", {}), source, "[render.camera]", _CAMERA_KEYS)
    fixed = [k for k in ("location", "look_at", "lens_mm") if k in cam]
    if fixed:
        if len(fixed) != 3 or "framing" in cam or "margin" in cam:
            raise _fail(source, "[render.camera]", "a fixed camera needs location, look_at and lens_mm "
                                                   "(and no framing/margin)")
        for key in ("location", "look_at"):
            v = cam[key]
            if (not isinstance(v, list) or len(v) != 3
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
                raise _fail(source, "[render.camera]", f"{key} must be [x, y, z] in metres, got {v!r}")
        camera = {"mode": "fixed", "location": [float(x) for x in cam["location"]],
                  "look_at": [float(x) for x in cam["look_at"]],
                  "lens_mm": _number(cam, "lens_mm", source, "[render.camera]", positive=True)}
    else:
        framing = cam.get("framing", "upper_body")
        if framing != "upper_body":
            raise _fail(source, "[render.camera]", f"framing must be 'upper_body', got {framing!r}")
        camera = {"mode": "upper_body", "margin": _number(cam, "margin", source, "[render.camera]",
                                                               1.15, positive=True)}
    return {
        "character": str(character), "bonemap": str(bonemap) if bonemap else None, "camera": camera,
        "resolution": [int(res[0]), int(res[1])],
        "fps": _bounded(r, "fps", source, where, 20.0, limits.FPS_MIN, limits.FPS_MAX), "engine": engine,
        "lead_in_s": _bounded(r, "lead_in_s", source, where, 0.5, 0.0, limits.MAX_LEAD_IN_S),
        "quality": quality,
    }


def _parse_conditions(items, base: Path, source: str) -> list[Condition]:
    if not isinstance(items, list) or not items:
        raise _fail(source, "", "the plan needs at least one [[conditions]] entry")
    out, seen = [], {}
    for i, raw in enumerate(items, 1):
        where = f"[[conditions]] {i}"
        c = _table(raw, source, where, _CONDITION_KEYS)
        name = _string(c, "name", source, where)
        if name in seen:
            raise _fail(source, where, f"duplicate condition name {name!r} (also [[conditions]] {seen[name]})")
        seen[name] = i
        kind = c.get("kind")
        if kind not in KINDS:
            raise _fail(source, f"{where} ({name})", f"unknown condition kind {kind!r} "
                                                     f"(one of {', '.join(KINDS)})")
        style = c.get("style", DEFAULT_STYLE if kind == "model" else None)
        if "style" in c and kind != "model":
            raise _fail(source, f"{where} ({name})", f"style applies to model conditions only, not {kind}")
        if kind == "model" and style not in STYLES:
            raise _fail(source, f"{where} ({name})", f"unknown style {style!r} (one of {', '.join(STYLES)})")
        for key in ("library", "rest", "pause_seconds", "allow_overlap"):
            if key in c and style != "matched":
                raise _fail(source, f"{where} ({name})", f"{key} applies to style = \"matched\" only")
        rest = c.get("rest", True)
        if not isinstance(rest, bool):
            raise _fail(source, f"{where} ({name})", f"rest must be true or false, got {rest!r}")
        allow_overlap = c.get("allow_overlap", False)
        if not isinstance(allow_overlap, bool):
            raise _fail(source, f"{where} ({name})", f"allow_overlap must be true or false, got {allow_overlap!r}")
        pause_seconds = _bounded(c, "pause_seconds", source, where, 0.7, limits.PAUSE_SECONDS_MIN,
                                 limits.PAUSE_SECONDS_MAX)
        cond = Condition(name=name, kind=kind, bvh=_path(c, "bvh", base, source, where),
                         model=_path(c, "model", base, source, where, directory=True),
                         context_s=_bounded(c, "context_s", source, where, 2.0, 0.0, limits.MAX_CONTEXT_S),
                         style=style, library=_path(c, "library", base, source, where),
                         rest=rest, pause_seconds=pause_seconds, allow_overlap=allow_overlap)
        if cond.library is not None:
            from ..matching import library  # checks the library file now, not at render time

            try:
                library.load(cond.library)
            except StudyError:
                raise
            except GestureError as err:
                raise _fail(source, f"{where} ({name})", f"library: {err}") from None
        if kind == "model" and cond.model is None:
            raise _fail(source, f"{where} ({name})", "a model condition needs model = <model folder>")
        if cond.model is not None:  # every check of the model's files now, not at render time
            from ..model import runtime

            try:
                runtime.load_model(cond.model)
            except GestureError as err:
                raise _fail(source, f"{where} ({name})", f"model: {err}") from None
        if kind == "model" and cond.bvh:
            raise _fail(source, f"{where} ({name})", "a model condition takes model, not bvh")
        if kind == "mean_pose" and cond.bvh and cond.model:
            raise _fail(source, f"{where} ({name})", "mean_pose takes bvh or model, not both")
        if kind in ("natural", "mismatched") and (cond.bvh or cond.model):
            raise _fail(source, f"{where} ({name})", f"{kind} motion comes from each segment's bvh; "
                                                     "remove bvh/model here")
        if cond.model is not None:
            from ..model.runtime import read_model_json  # checks model.json now, not at render time

            read_model_json(cond.model)
        out.append(cond)
    return out


def _parse_segments(items, base: Path, source: str, plan: Plan) -> list[Segment]:
    if not isinstance(items, list) or not items:
        raise _fail(source, "", "the plan needs at least one [[segments]] entry")
    lead = plan.render["lead_in_s"]
    segments: list[Segment] = []
    for i, raw in enumerate(items, 1):
        where = f"[[segments]] {i}"
        s = _table(raw, source, where, _SEGMENT_KEYS)
        audio = _path(s, "audio", base, source, where)
        if audio is None:
            raise _fail(source, where, "audio is required")
        bvh_path = _path(s, "bvh", base, source, where)
        offset = _number(s, "bvh_offset_s", source, where, 0.0)
        audio_len = _duration(plan.durations, audio, "audio")
        bvh_len = _duration(plan.durations, bvh_path, "bvh", plan.cache) if bvh_path else None
        if "split_s" in s:
            if "start_s" in s or "end_s" in s:
                raise _fail(source, where, "give either start_s/end_s or split_s, not both")
            step = _bounded(s, "split_s", source, where, None, limits.MIN_SEGMENT_S, math.inf)
            t = _number(s, "first_s", source, where, lead, minimum=0.0)
            limit = _integer(s, "max_segments", source, where, 0, 0)
            end_limit = audio_len if bvh_len is None else min(audio_len, bvh_len - offset)
            ranges = []
            while t + step <= end_limit + 1e-9 and (limit == 0 or len(ranges) < limit):
                if len(segments) + len(ranges) >= limits.MAX_SEGMENTS:
                    raise _fail(source, where, f"split_s = {step:g} s makes more than {limits.MAX_SEGMENTS} "
                                               "segments (docs/limits.md)")
                ranges.append((t, t + step))
                t += step
            if not ranges:
                raise _fail(source, where, f"split_s = {step:g} s: {audio.name} is only {audio_len:.2f} s long, "
                                           "no segment fits")
        else:
            for key in ("first_s", "max_segments"):
                if key in s:
                    raise _fail(source, where, f"{key} only applies with split_s")
            ranges = [(_number(s, "start_s", source, where, minimum=0.0), _number(s, "end_s", source, where))]
        for start, end in ranges:
            label = f"segment {len(segments) + 1} ({audio.name} {start:.2f}-{end:.2f} s)"
            if end <= start:
                raise _fail(source, where, f"end_s ({end:g}) must be after start_s ({start:g})")
            if end - start < limits.MIN_SEGMENT_S - 1e-9:
                raise _fail(source, where, f"a segment must last at least {limits.MIN_SEGMENT_S:g} s, "
                                           f"got {end - start:g} s")
            if len(segments) >= limits.MAX_SEGMENTS:
                raise _fail(source, where, f"more than {limits.MAX_SEGMENTS} segments (docs/limits.md)")
            if start - lead < -1e-9:
                raise _fail(source, where, f"start_s = {start:g} s leaves no room for the {lead:g} s "
                                           f"lead-in (start_s must be >= lead_in_s)")
            if end > audio_len + 1e-6:
                raise _fail(source, where, f"end_s = {end:g} s is beyond the end of {audio} "
                                           f"({audio_len:.2f} s)")
            if bvh_path is not None:
                lo, hi = start - lead + offset, end + offset
                if lo < -1e-9 or hi > bvh_len + 1e-6:
                    raise _fail(source, where, f"motion range {lo:.2f}-{hi:.2f} s is outside {bvh_path} "
                                               f"(0-{bvh_len:.2f} s)")
            same = [x.label for x in segments if _segment_text(x) == f"{audio.name}|{start:.3f}|{end:.3f}"]
            if same:
                raise _fail(source, where, f"{label}: same audio file name and range as {same[0]} "
                                           "(stimulus ids are made from them)")
            segments.append(Segment(audio=audio, start_s=float(start), end_s=float(end), bvh=bvh_path,
                                    bvh_offset_s=offset, label=label))
    return segments


def _check_conditions_fit(plan: Plan) -> None:
    for cond in plan.conditions:
        if cond.kind in ("natural", "mismatched") or (cond.kind == "mean_pose" and not cond.bvh and not cond.model):
            missing = [s.label for s in plan.segments if s.bvh is None]
            if missing:
                raise _fail(plan.source, f"condition {cond.name} ({cond.kind})",
                            f"needs natural motion, but {missing[0]} has no bvh")
        if cond.kind == "mismatched" and len(plan.segments) < 2:
            raise _fail(plan.source, f"condition {cond.name} (mismatched)",
                        "needs at least two segments (motion of a different segment)")
