"""MUSHRA-style perceptual studies: a plan (TOML) -> render jobs, blinded key, participant pages.

A study compares gesture conditions on the same speech. The plan file (see
``presets/stimuli/example.toml`` and ``docs/stimuli.md``) names the speech segments, the
conditions, the character and render settings, the participants and a seed. From it:

- :func:`plan_jobs` makes one render job per (segment, condition), plus the attention-check
  stimuli. Jobs are plain JSON-able dicts (the data contract with ``addon/batch.py
  stimuli``, documented in :data:`JOB_FIELDS`); they say *what* to render (audio range,
  motion source, overlay text, render settings, output name) and never which condition a
  video shows.
- :func:`study_key` is the key (video id -> segment, condition, attention check), written
  to a separate file that participants never see.
- :func:`participant_pages` gives every participant their pages (one page per segment with
  all its conditions, page and video order randomised per participant, attention checks
  inserted); :func:`hemvip_config` turns them into HEMVIP's per-participant JSON.
- :func:`shard` splits the job list for parallel machines (the union of all shards is the
  plan, each job in exactly one shard).

Everything is deterministic given the plan and its seed: video ids are HMAC-SHA256 of the
stimulus's content keyed with the seed (stable when other segments or conditions are
added), and every random choice draws from a ``random.Random`` seeded the same way. Keep the
seed private: with it, ids can be recomputed from the plan.

Times are seconds on the audio file's timeline; a segment's video shows
``[start_s - lead_in_s, end_s]`` of both speech and motion, so the character is already
moving when the rated speech starts. This module runs inside Blender (the batch renderer
expands plans there): numpy and the standard library only (numpy for :func:`job_positions`); ``soundfile`` is imported lazily
and a RIFF/WAV header reader is the fallback.
"""

from __future__ import annotations

import base64
import csv
import hashlib
import hmac
import io
import json
import math
import random
import struct
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import hemvip, limits, rating_page, rig_files
from .errors import GestureError, RangeError, StudyError
from .files import check_output_dir, check_output_path, write_text
from .matching import DEFAULT_STYLE, STYLES  # a model condition's style; the product's default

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


# ----------------------------------------------------------------------------- reading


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


def audio_duration(path: Path) -> float:
    """Length of an audio file in seconds (soundfile if installed, else the WAV header)."""
    try:
        import soundfile
    except ImportError:  # inside Blender: read the RIFF header with the standard library
        return _wav_duration(path)
    try:
        info = soundfile.info(str(path))
    except (RuntimeError, soundfile.LibsndfileError, TypeError, ValueError) as err:
        raise StudyError(f"{path}: not a readable audio file ({err})") from None
    if info.frames <= 0 or info.samplerate <= 0:
        raise StudyError(f"{path}: audio file has no samples")
    return info.frames / info.samplerate


def _wav_duration(path: Path) -> float:
    data = path.read_bytes()
    if len(data) < 12 or data[:4] != b"RIFF" or data[8:12] != b"WAVE":
        raise StudyError(f"{path}: not a WAV file (install soundfile to read other formats)")
    pos, byte_rate, n_data = 12, None, None
    while pos + 8 <= len(data):
        chunk, size = data[pos:pos + 4], struct.unpack_from("<I", data, pos + 4)[0]
        if chunk == b"fmt " and size >= 16:
            byte_rate = struct.unpack_from("<I", data, pos + 16)[0]
        elif chunk == b"data":
            n_data = min(size, len(data) - pos - 8)
        pos += 8 + size + (size & 1)
    if not byte_rate or not n_data:
        raise StudyError(f"{path}: WAV file without a format or data chunk")
    return n_data / byte_rate


def _bvh_duration(path: Path, cache: dict | None = None) -> float:
    from . import bvh  # the parser checks the file; its errors name the line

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
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StudyError(f"{path}: no such plan file") from None
    except IsADirectoryError:
        raise StudyError(f"{path} is a folder, not a plan file (TOML)") from None
    except OSError as err:
        raise StudyError(f"{path}: cannot read the plan ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise StudyError(f"{path}: not a UTF-8 text file ({err})") from None
    except tomllib.TOMLDecodeError as err:
        raise StudyError(f"{path}: not valid TOML ({err})") from None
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
        from .matching import PAUSE_SECONDS_MAX, PAUSE_SECONDS_MIN
        pause_seconds = _bounded(c, "pause_seconds", source, where, 0.7, PAUSE_SECONDS_MIN, PAUSE_SECONDS_MAX)
        cond = Condition(name=name, kind=kind, bvh=_path(c, "bvh", base, source, where),
                         model=_path(c, "model", base, source, where, directory=True),
                         context_s=_bounded(c, "context_s", source, where, 2.0, 0.0, limits.MAX_CONTEXT_S),
                         style=style, library=_path(c, "library", base, source, where),
                         rest=rest, pause_seconds=pause_seconds, allow_overlap=allow_overlap)
        if cond.library is not None:
            from . import library  # checks the library file now, not at render time

            try:
                library.load(cond.library)
            except StudyError:
                raise
            except GestureError as err:
                raise _fail(source, f"{where} ({name})", f"library: {err}") from None
        if kind == "model" and cond.model is None:
            raise _fail(source, f"{where} ({name})", "a model condition needs model = <model folder>")
        if cond.model is not None:  # every check of the model's files now, not at render time
            from . import runtime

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
            from .runtime import read_model_json  # checks model.json now, not at render time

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


# ----------------------------------------------------------------------------- ids, randomness


def _digest(seed: int, text: str) -> bytes:
    return hmac.new(str(seed).encode("ascii"), text.encode("utf-8"), hashlib.sha256).digest()


def blinded_id(seed: int, text: str) -> str:
    """12 lowercase base32 characters (60 bits) of HMAC-SHA256(seed, text): unguessable without
    the seed, reproducible with it."""
    return base64.b32encode(_digest(seed, text)).decode("ascii")[:12].lower()


def rng(seed: int, purpose: str) -> random.Random:
    """A ``random.Random`` for one purpose, seeded from the plan seed (independent streams)."""
    return random.Random(int.from_bytes(_digest(seed, "rng|" + purpose)[:8], "big"))


def _segment_text(seg: Segment) -> str:
    return f"{seg.audio.name}|{seg.start_s:.3f}|{seg.end_s:.3f}"


# ----------------------------------------------------------------------------- leakage

#: A library frame within this distance of one of a segment's natural poses (cm, mean over
#: the library's carried joints of the joint distance) is taken for the segment's own capture.
LEAK_TOLERANCE_CM = 1.0
LIBRARY_FPS = 20.0  # a library's frame rate (library.FPS, fixed by the format; numbers frames here)


def _natural(plan: Plan, path: Path) -> np.ndarray:
    """``(T, 45, 3)`` float32 upper-body positions of a BVH at 20 fps (read once per plan)."""
    from . import bvh

    key = ("natural", path)
    if key not in plan.cache:
        motion = plan.cache.get(("bvh", path))
        motion = bvh.read_bvh(path) if motion is None else motion
        plan.cache[key] = bvh.upper_body_positions(motion, fps=LIBRARY_FPS)
    return plan.cache[key]


def _plan_library(plan: Plan, path: Path | None):
    from . import library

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
    from . import library as library_module, skeleton
    from .matching import MatchOptions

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
    from . import library as library_module
    from .matching import MatchOptions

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
    from . import library as library_module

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
    from . import runtime
    from .errors import LibraryError
    from .matching import MatchOptions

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


# ----------------------------------------------------------------------------- expansion


def _mismatch(plan: Plan) -> list[int]:
    """donor[i]: the segment whose natural motion plays over segment i's speech (a seeded
    derangement; the donor's motion range never overlaps segment i's own range)."""
    n, lead = len(plan.segments), plan.render["lead_in_s"]
    r = rng(plan.seed, "mismatch")

    def ok(i: int, j: int) -> bool:
        a, b = plan.segments[i], plan.segments[j]
        if i == j:
            return False
        lo, hi = _donor_range(plan, a, b)
        own_lo, own_hi = a.start_s - lead + a.bvh_offset_s, a.end_s + a.bvh_offset_s
        return not (a.bvh == b.bvh and lo < own_hi and own_lo < hi)

    order = list(range(n))
    for _ in range(2000):
        r.shuffle(order)
        if all(ok(i, order[i]) for i in range(n)):
            return list(order)
    raise StudyError(f"{plan.source}: mismatched condition: no way to give every segment the motion of "
                     "another, non-overlapping segment (add segments or spread them out)")


def _donor_range(plan: Plan, seg: Segment, donor: Segment) -> tuple[float, float]:
    """The donor's motion for ``seg``'s video length, from the donor's own video start,
    moved earlier if it would run past the end of the donor's BVH."""
    length = seg.duration_s + plan.render["lead_in_s"]
    lo = donor.start_s - plan.render["lead_in_s"] + donor.bvh_offset_s
    total = plan.durations[donor.bvh]
    if lo + length > total:
        lo = max(0.0, total - length)
    return lo, lo + length


def _motion(plan: Plan, seg: Segment, cond: Condition, donor: Segment | None) -> dict:
    lead = plan.render["lead_in_s"]
    if cond.kind == "natural":
        return {"kind": "bvh", "bvh": str(seg.bvh), "start_s": round(seg.start_s - lead + seg.bvh_offset_s, 6),
                "end_s": round(seg.end_s + seg.bvh_offset_s, 6)}
    if cond.kind == "mismatched":
        lo, hi = _donor_range(plan, seg, donor)
        return {"kind": "bvh", "bvh": str(donor.bvh), "start_s": round(lo, 6), "end_s": round(hi, 6)}
    if cond.kind == "model":
        out = {"kind": "model", "model": str(cond.model), "context_s": cond.context_s, "style": cond.style,
               "library": str(cond.library) if cond.library else None}
        if cond.style == "matched":
            out.update(rest=cond.rest, pause_seconds=cond.pause_seconds)
        return out
    if cond.model:
        return {"kind": "mean_pose", "model": str(cond.model)}
    return {"kind": "mean_pose", "bvh": str(cond.bvh or seg.bvh)}


def _job(plan: Plan, vid: str, seg: Segment, motion: dict, overlay: dict | None,
         framing: list[dict]) -> dict:
    start = seg.start_s - plan.render["lead_in_s"]
    return {
        "id": vid, "output": f"videos/{vid}.mp4", "duration_s": round(seg.end_s - start, 6),
        "audio": {"path": str(seg.audio), "start_s": round(start, 6), "end_s": round(seg.end_s, 6)},
        "with_audio": plan.with_audio, "motion": motion, "overlay": overlay, "render": dict(plan.render),
        "framing": [dict(m) for m in framing],
    }


def _framing(plan: Plan, seg: Segment, donor: Segment | None) -> list[dict]:
    """The motions the camera of ``seg``'s videos is framed on: every captured motion its
    conditions show (natural, the mismatched donor's, the mean pose), plus the segment's
    natural motion when it has a BVH, each once. Model output is left out: it is computed
    only in its own job, and its range is that of the capture it learnt from (or, matched,
    is drawn from); the camera's margin covers the rest (docs/stimuli.md)."""
    found: list[dict] = []
    conds = list(plan.conditions)
    if seg.bvh is not None:
        conds.append(Condition(name="", kind="natural"))
    for cond in conds:
        if cond.kind == "model" or (cond.kind == "mismatched" and donor is None):
            continue
        if cond.kind in ("natural", "mean_pose") and seg.bvh is None and not (cond.bvh or cond.model):
            continue
        motion = _motion(plan, seg, cond, donor)
        if motion not in found:
            found.append(motion)
    return found


@dataclass
class Study:
    """A plan expanded: ``jobs`` (render list), ``key`` (id -> meaning) and ``pages``."""

    plan: Plan
    jobs: list[dict]
    key: dict
    pages: dict  # participant id -> [{"id": "page-01", "videos": [ids in viewing order]}, ...]
    warnings: list = field(default_factory=list)  # "warning: ..." lines (leakage) for plan to print


def expand(plan: Plan) -> Study:
    """Expand a plan into its jobs, key and participant pages (deterministic given the seed)."""
    donors = _mismatch(plan) if any(c.kind == "mismatched" for c in plan.conditions) else None
    leaks, warnings = leakage(plan)
    jobs, stimuli, ids_by_segment = [], {}, []
    framings = []
    for si, seg in enumerate(plan.segments):
        ids = []
        framing = _framing(plan, seg, plan.segments[donors[si]] if donors else None)
        framings.append(framing)
        for ci, cond in enumerate(plan.conditions):
            vid = blinded_id(plan.seed, f"stimulus|{_segment_text(seg)}|{cond.name}")
            donor = plan.segments[donors[si]] if donors and cond.kind == "mismatched" else None
            motion = _motion(plan, seg, cond, donor)
            leak = leaks.get((si, ci))
            if leak is not None and leak["exclude"]:
                motion["exclude"] = leak["exclude"]  # the search goes without the segment's own capture
            jobs.append(_job(plan, vid, seg, motion, None, framing))
            stimuli[vid] = {"segment": si + 1, "audio": seg.audio.name, "start_s": seg.start_s,
                            "end_s": seg.end_s, "condition": cond.name, "attention_check": None}
            if leak is not None:
                stimuli[vid]["leakage"] = {k: v for k, v in leak.items() if k != "exclude"}
            if donor is not None:
                stimuli[vid]["motion_from_segment"] = donors[si] + 1
            ids.append(vid)
        ids_by_segment.append(ids)

    # Attention checks: a pool of extra videos, each one of the plan's stimuli with a text
    # overlay asking for a given score; participants who miss it by more than the tolerance
    # are dropped in the analysis (as in GENEA 2020).
    pool = []
    if plan.attention_per_participant:
        r = rng(plan.seed, "attention")
        n_pool = plan.attention_pool or len(plan.segments)
        for k in range(n_pool):
            si = k % len(plan.segments)
            seg, cond = plan.segments[si], r.choice(plan.conditions)
            score = r.randrange(10, 91)
            base = jobs[si * len(plan.conditions) + plan.conditions.index(cond)]
            vid = blinded_id(plan.seed, f"attention|{k}|{_segment_text(seg)}|{cond.name}|{score}")
            dur = base["duration_s"]
            overlay = {"text": plan.attention_text.format(score=score),
                       "start_s": round(0.25 * dur, 3), "end_s": round(dur, 6)}
            jobs.append(_job(plan, vid, seg, dict(base["motion"]), overlay, framings[si]))
            stimuli[vid] = {"segment": si + 1, "audio": seg.audio.name, "start_s": seg.start_s,
                            "end_s": seg.end_s, "condition": cond.name,
                            "attention_check": {"expected": score, "tolerance": plan.attention_tolerance}}
            if "leakage" in stimuli[base["id"]]:
                stimuli[vid]["leakage"] = stimuli[base["id"]]["leakage"]
            pool.append((si, vid))

    pages = _pages(plan, ids_by_segment, pool)
    # The pages are in the key too: a HEMVIP session names a master attention check only "at",
    # and its page id (hemvip.page_id) with these pages tells which check it was.
    key = {"format": KEY_FORMAT, "version": FORMAT_VERSION, "study": plan.name,
           "conditions": [c.name for c in plan.conditions], "stimuli": stimuli,
           "leakage_warnings": warnings, "pages": pages}
    return Study(plan=plan, jobs=jobs, key=key, pages=pages, warnings=warnings)


def plan_jobs(plan: Plan) -> list[dict]:
    """The render jobs of a plan (see :data:`JOB_FIELDS`); shortcut for ``expand(plan).jobs``."""
    return expand(plan).jobs


def study_key(plan: Plan) -> dict:
    """The key: ``{"conditions": [...], "stimuli": {id: {"segment", "condition", ...}}}``."""
    return expand(plan).key


def _pages(plan: Plan, ids_by_segment: list[list[str]], pool: list[tuple[int, str]]) -> dict:
    """participant id -> pages ``[{"id": "page-01", "videos": [ids]}]`` in viewing order."""
    n_seg = len(plan.segments)
    per = plan.pages_per_participant or n_seg
    width = max(2, len(str(plan.participants)))
    base_order = list(range(n_seg))
    rng(plan.seed, "segment-order").shuffle(base_order)
    out = {}
    for p in range(plan.participants):
        pid = f"{plan.participant_prefix}{p + 1:0{width}d}"
        r = rng(plan.seed, f"participant|{pid}")
        # Rotating one seeded order spreads segments evenly over participants when a
        # participant sees only some of them.
        segments = [base_order[(p * per + j) % n_seg] for j in range(per)]
        r.shuffle(segments)
        pages = [r.sample(ids_by_segment[si], len(ids_by_segment[si])) for si in segments]
        if pool:
            for k in r.sample(range(len(pages)), min(plan.attention_per_participant, len(pages))):
                # Prefer a check made from this page's segment, so it does not stand out.
                same = [vid for si, vid in pool if si == segments[k]] or [vid for _, vid in pool]
                pages[k].insert(r.randrange(len(pages[k]) + 1), r.choice(same))
        out[pid] = [{"id": f"page-{i:02d}", "videos": videos} for i, videos in enumerate(pages, 1)]
    return out


# ----------------------------------------------------------------------------- a job's motion


def job_positions(job: dict, *, samples=None, sr: int | None = None, fps: float = 20.0):
    """The upper-body motion of one job: ``(T, 45, 3)`` float32 joint positions relative to
    the Hips, BVH axes (Y up), the corpus's units, at ``fps``, ``T = round(duration_s · fps)``;
    frame 0 is the video's first frame (``audio.start_s``).

    Every condition comes out the same way (natural motion too goes through positions), so
    the renderer drives the character through the same retargeting for all of them.
    ``samples``/``sr``: the job's whole audio file, mono float32 (inside Blender, read with
    ``aud``); if omitted, model jobs read it with :func:`audio.load_audio` (needs soundfile).
    """
    from . import bvh, runtime

    motion, n = job["motion"], int(round(job["duration_s"] * fps))
    kind = motion.get("kind")
    if kind == "bvh":
        pos = bvh.upper_body_positions(bvh.read_bvh(motion["bvh"]), fps=fps)
        out = pos[int(round(motion["start_s"] * fps)):][:n]
    elif kind == "mean_pose":
        if "model" in motion:
            mean = runtime.load_model(motion["model"]).motion_norm.mean
        else:
            mean = bvh.upper_body_positions(bvh.read_bvh(motion["bvh"]), fps=fps).mean(axis=0)
        out = np.repeat(np.asarray(mean, np.float32).reshape(1, -1, 3), n, axis=0)
    elif kind == "model":
        if samples is None:
            from .audio import load_audio

            samples, sr = load_audio(job["audio"]["path"])
        model = runtime.load_model(motion["model"])
        start, end = job["audio"]["start_s"], job["audio"]["end_s"]
        lo = max(0.0, start - motion.get("context_s", 0.0))  # context: no edge effects at the cut
        hi = min(len(samples) / sr, end + motion.get("context_s", 0.0))
        from . import matching

        options = matching.MatchOptions(rest=bool(motion.get("rest", True)),
                                        pause_seconds=float(motion.get("pause_seconds", 0.7)))
        lib = motion.get("library") or None
        if motion.get("exclude") and motion.get("style") == "matched":
            from . import library as library_module

            lib = apply_exclusion(library_module.load(lib), motion["exclude"], f"job {job.get('id')}")
        pos = matching.generate(model, np.asarray(samples[int(round(lo * sr)):int(round(hi * sr))]), sr,
                                style=motion.get("style", "model"), library=lib, options=options)
        if fps != runtime.FPS:
            pos = bvh.resample_positions(pos, runtime.FPS, fps)
        out = pos[int(round((start - lo) * fps)):][:n]
    else:
        raise StudyError(f"job {job.get('id')}: unknown motion kind {kind!r} (one of {', '.join(MOTION_KINDS)})")
    if len(out) == 0:
        raise StudyError(f"job {job.get('id')}: the motion source has no frames in the job's range")
    if len(out) < n:  # the last frame or two lost to rounding at a file's end
        out = np.concatenate([out, np.repeat(out[-1:], n - len(out), axis=0)])
    return np.ascontiguousarray(out, dtype=np.float32)


# ----------------------------------------------------------------------------- sharding


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` (1 <= I <= N, e.g. ``$SLURM_ARRAY_TASK_ID/4`` with ``--array=1-4``) -> (I, N)."""
    try:
        i, n = (int(v) for v in str(text).split("/"))
    except ValueError:
        raise StudyError(f"--shard must be I/N with integers, e.g. 2/4, got {text!r}") from None
    if n < 1 or not 1 <= i <= n:
        raise StudyError(f"--shard {text}: need 1 <= I <= N")
    return i, n


def video_complete(job: dict, out_dir, path=None) -> bool:
    """Whether ``job``'s video (``out_dir / job['output']``, or ``path``) is a whole render:
    :func:`video.is_complete` with the job's planned length (its whole frames at the plan's
    rate, seconds), streams and rate. The one check of the renderer, of resume (a video
    that passes is not rendered again) and of ``batch.py stimuli --status``."""
    from . import video  # ffprobe; here, so that planning needs no ffmpeg

    fps = job["render"]["fps"]
    return video.is_complete(Path(path) if path is not None else Path(out_dir) / job["output"],
                             duration_s=round(job["duration_s"] * fps) / fps,
                             with_audio=job["with_audio"], fps=fps)


def shard(jobs: list[dict], i: int, n: int) -> list[dict]:
    """Shard ``i`` of ``n`` (1-based): every n-th job starting at job i, so shards get similar
    mixes of segments; the union of shards 1..n is ``jobs``, each job in exactly one."""
    if n < 1 or not 1 <= i <= n:
        raise StudyError(f"shard {i}/{n}: need 1 <= i <= n")
    return jobs[i - 1::n]


# ----------------------------------------------------------------------------- export


def hemvip_config(study: Study, participant: str, urls: dict, settings: hemvip.Settings | None = None) -> dict:
    """One participant's HEMVIP test configuration: :func:`hemvip.config` (``urls``: id -> Vimeo
    link; ``settings``: the plan's ``[hemvip]`` table unless given)."""
    return hemvip.config(study, participant, urls, settings or study.plan.hemvip)


def check_video_url(video_url: str) -> None:
    """A page video URL template must contain ``{id}`` and nothing else to fill in."""
    try:
        ok = "{id}" in video_url and video_url.format(id="x") != video_url.format(id="y")
    except (KeyError, IndexError, ValueError):
        ok = False
    if not ok:
        raise StudyError(f"video URL {video_url!r} must contain {{id}} and no other {{...}} fields, "
                         "e.g. videos/{id}.mp4")


def key_csv(key: dict) -> str:
    """The key as CSV: ``id, segment, audio, start_s, end_s, condition, attention_expected``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "segment", "audio", "start_s", "end_s", "condition", "attention_expected"])
    for vid, s in key["stimuli"].items():
        check = s["attention_check"]
        w.writerow([vid, s["segment"], s["audio"], f"{s['start_s']:g}", f"{s['end_s']:g}", s["condition"],
                    "" if check is None else check["expected"]])
    return buf.getvalue()


def _write_json(path: Path, data) -> None:
    # Atomic (files.write_text): shards of one study on several machines all write the same
    # study files into one shared folder, and no reader may see half a file.
    write_text(path, json.dumps(data, indent=2, ensure_ascii=False) + "\n")


def write_study(plan_path, out_dir, *, video_url: str = "videos/{id}.mp4", video_urls=None, report=print,
                warn=None, before_writing=None) -> Study:
    """``python -m ddcccae_core plan``: write a study's files into ``out_dir``.

    ``jobs.json`` (render list), ``key.json`` + ``key.csv`` (keep these from participants),
    ``hemvip/<participant>.json`` and ``rating_page.html`` (offline page; the renderer puts the
    videos in ``videos/`` beside it). Participants get only ``rating_page.html`` + ``videos/``.
    The HEMVIP configs are written once the videos have links: ``video_urls`` (a CSV map, see
    :func:`hemvip.read_video_map`; default the plan's ``[hemvip] video_urls``).
    warn(line): each leakage warning (default: printed to stderr), before anything is written.
    before_writing(): called once the study is planned and its paths checked, before the first
    file is written; what it raises stops the run with nothing written (batch.py's import check).
    """
    check_video_url(video_url)
    plan = load_plan(plan_path)
    study = expand(plan)
    for line in study.warnings:
        (warn or _stderr)(line)
    out = check_output_dir(out_dir)
    check_output_dir(out / "hemvip", what="--out")
    map_path = video_urls or plan.hemvip.video_urls
    seen = [v for pages in study.pages.values() for page in pages for v in page["videos"]]
    urls = hemvip.read_video_map(map_path, study.key["stimuli"], flavour=plan.hemvip.flavour,
                                 required=seen) if map_path else None
    configs = {pid: hemvip_config(study, pid, urls) for pid in study.pages} if urls else {}
    for name in ("jobs.json", "key.json", "key.csv", "rating_page.json", "rating_page.html"):
        check_output_path(out / name, what="--out", inputs=[plan_path], create_parent=True)
    check_same_quality(out, plan.render["quality"])
    if before_writing is not None:
        before_writing()
    _write_json(out / "jobs.json", {"format": JOBS_FORMAT, "version": FORMAT_VERSION, "study": plan.name,
                                    "jobs": study.jobs})
    _write_json(out / "key.json", study.key)
    for pid, cfg in configs.items():
        _write_json(out / "hemvip" / f"{pid}.json", cfg)
    write_text(out / "key.csv", key_csv(study.key))
    page_config = rating_page.page_config(plan.name, question=plan.question, instructions=plan.instructions,
                                          with_audio=plan.with_audio, pages=study.pages, video_url=video_url)
    _write_json(out / "rating_page.json", page_config)
    rating_page.write_page(out / "rating_page.html", page_config)
    n_att = sum(1 for s in study.key["stimuli"].values() if s["attention_check"])
    n_excl = sum(1 for j in study.jobs if j["motion"].get("exclude") and j["overlay"] is None)
    report(f"wrote {out}: {len(study.jobs)} jobs ({len(plan.segments)} segments × {len(plan.conditions)} "
           f"conditions + {n_att} attention checks), key, {len(study.pages)} participant pages, rating_page.html"
           + (f", HEMVIP {plan.hemvip.flavour} configs" if configs else
              "; no HEMVIP configs until the videos have links (--video-urls MAP.csv, docs/stimuli.md)")
           + (f"; {n_excl} matched stimuli search their library without the segment's own capture "
              "(key: leakage)" if n_excl else ""))
    return study


def _stderr(line: str) -> None:
    import sys

    print(line, file=sys.stderr)


#: The quality of a study whose jobs.json predates the setting: Blender's default 8 samples.
LEGACY_QUALITY = "high"


def check_same_quality(out_dir, quality: str) -> None:
    """Refuse to (re)write a study folder whose ``jobs.json`` records another render quality
    than ``quality``: every stimulus of one study must look alike, and a resumed or sharded
    run renders only the videos still missing. StudyError naming both; nothing if the folder
    holds no readable job list yet."""
    path = Path(out_dir) / "jobs.json"
    if not path.is_file():
        return
    try:
        jobs = read_jobs(path)
    except StudyError:
        return  # not a job list of ours: write_study's own checks and overwrite apply
    before = {str(j.get("render", {}).get("quality", LEGACY_QUALITY)) for j in jobs if isinstance(j, dict)}
    if before and before != {quality}:
        old = ", ".join(sorted(before))
        raise StudyError(f"{path}: this study was started with render quality {old!r}, the plan now says "
                         f"{quality!r}; set [render] quality = \"{old}\" to resume it, or use a new --out folder")


def read_json(path: Path, what: str):
    """A study file's JSON data; StudyError naming the file (and ``what`` it should be)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StudyError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise StudyError(f"{path} is a folder; expected a {what}") from None
    except OSError as err:
        raise StudyError(f"{path}: cannot read the {what} ({err.strerror or err})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StudyError(f"{path}: not valid JSON ({err})") from None


def read_jobs(path) -> list[dict]:
    """The job list of a ``jobs.json`` written by :func:`write_study`."""
    path = Path(path)
    data = read_json(path, "job list")
    if not isinstance(data, dict) or data.get("format") != JOBS_FORMAT or not isinstance(data.get("jobs"), list):
        raise StudyError(f"{path}: not a stimulus job list (format {JOBS_FORMAT!r} expected)")
    if data.get("version") != FORMAT_VERSION:
        raise StudyError(f"{path}: job list version {data.get('version')!r} is not supported")
    return data["jobs"]
