"""The allowed range of every number a user or a file header gives, in one place.

A number outside its range is a mistake (``--fps 1e9``, ``Frame Time: 1e300``, a 1 Hz WAV
header, ``count = 100000000`` participants), and without a bound it decides how much the
program allocates or how long it loops. Each limit here is checked before any work starts
and refused with one line that names the option (or file field) and the range. The table
of limits is ``docs/limits.md``; the command line, ``addon/batch.py``, the BVH and audio
readers and the study planner all import them from here. Standard library only (this
module runs inside Blender).
"""

from __future__ import annotations

import math
import numbers
import re

from .errors import RangeError

# The model's frame rate (fps): features, motion, libraries and model files all run at it
# (the paper's 20 fps); every other rate is resampled to it.
MODEL_FPS = 20.0
# Seeds (--seed, a scene character's seed, matching): any unsigned 32-bit integer.
SEED_MAX = 2**32 - 1
# Frame rates, frames per second: BVH headers, --fps options, render settings.
FPS_MIN, FPS_MAX = 1.0, 1000.0
# Frames in one motion, read or produced (1,000,000 = 13.9 h at 20 fps, 2.3 h at 120 fps;
# (T, 45, 3) float32 positions of that length take 540 MB).
MAX_FRAMES = 1_000_000
# Audio sample rates, Hz (4 kHz, the waveform features' own rate, .. 384 kHz studio files).
SAMPLE_RATE_MIN, SAMPLE_RATE_MAX = 4000, 384_000
# Largest |sample| accepted, full scale = 1 (16 = +24 dBFS): floating-point files may
# exceed full scale a little; integer PCM stored unscaled as float (peaks near 32768) or
# garbage like 1e30 is refused rather than turned into meaningless features.
AUDIO_MAX_PEAK = 16.0
# Study plans.
MAX_PARTICIPANTS = 10_000
MAX_SEGMENTS = 1000  # after split_s expansion
MIN_SEGMENT_S = 0.5  # split_s and end_s - start_s
MAX_ATTENTION_POOL = 1000
MIN_RESOLUTION, MAX_RESOLUTION = 16, 7680  # width or height in pixels (8K UHD width); a preview's even too
MAX_LEAD_IN_S = 60.0
MAX_CONTEXT_S = 60.0
# Networks (model.json, training presets).
MAX_LAYER_WIDTH = 65_536
MAX_CONTEXT_FRAMES = 50  # window t±50 (the paper: t±3)
MAX_POSTFILTER_WINDOW = 1000  # frames
MAX_EPOCHS = 100_000
MAX_BATCH = 1_000_000
MAX_THREADS = 256
# Distributed training (train --nproc-per-node, [train] timeout_s): ranks per node as torchrun
# takes them (1..1024), nodes (1..4096), and the seconds a collective or the rendezvous waits
# for the other ranks before the run stops with an error (10 s .. 1 day).
MAX_RANKS_PER_NODE = 1024
MAX_NODES = 4096
TIMEOUT_S_MIN, TIMEOUT_S_MAX = 10.0, 86400.0
MAX_FEATURE_JOBS = 256  # train --jobs: processes computing a corpus's features
# FGD (evaluate): windows of 8 frames (0.4 s) to 30 s at 20 fps, even (stride N/2); encoder
# seeds 1..20 (the spread needs at least 2; more than 20 costs minutes for nothing); epochs <= 2000.
FGD_WINDOW_MIN, FGD_WINDOW_MAX = 8, 600
FGD_SEEDS_MIN, FGD_SEEDS_MAX = 1, 20
FGD_EPOCHS_MAX = 2000
# Ratings analysis.
ALPHA_MIN, ALPHA_MAX = 1e-6, 0.5
# Gesture cues per take (--cue, timeline markers, a scene character's cues).
MAX_CUES = 200
# A labelled clip of a gesture vocabulary (library build --label, Action as Gesture), seconds.
LABELLED_CLIP_MIN_S, LABELLED_CLIP_MAX_S = 0.3, 30.0
# Blender-side options (addon/batch.py generate / stimuli).
AMPLITUDE_MIN, AMPLITUDE_MAX = 0.0, 10.0  # motion scale around the mean pose (the panel's soft max is 2)
START_FRAME_MIN, START_FRAME_MAX = -1_048_574, 1_048_574  # Blender's MINAFRAME..MAXFRAME (the last keyed frame too)
MAX_JOBS = 64  # renderer processes in parallel (each a Blender of ~0.3-1 GB)
# Simplify (--simplify, the panel's tolerance): degrees of rotation a bone may deviate from the
# dense motion at any frame (0 = a key every frame); past 45 degrees the curves no longer show
# the motion they were made from (docs/blender.md, "Simplify").
SIMPLIFY_MIN_DEG, SIMPLIFY_MAX_DEG = 0.0, 45.0
# JSON files read (keys, job lists, HEMVIP sessions and exports, results; common/files.py
# read_json / parse_json): at most 256 MiB of text, nested at most 64 deep (the project's
# files nest 5 deep, HEMVIP's export 6; Python's own parser recurses and fails near 1000),
# integers of at most 16 digits within +-2**53 (exact as float64: every number read may be
# averaged; a 4,301-digit integer stops Python's int()), no NaN / Infinity, no float that
# overflows (1e400).
JSON_MAX_BYTES = 256 * 1024 * 1024
JSON_MAX_DEPTH = 64
JSON_MAX_INT = 2 ** 53
# SLURM array jobs (batch.py stimuli --slurm N): Slurm's default MaxArraySize (1001) allows
# task ids up to 1000; --cpus-per-task as Slurm's own nodes go (1024 CPUs); --time from one
# minute (a task starts Blender at least) to 365 days; --mem from 1 MB to 16 TB per task.
MAX_SLURM_TASKS = 1000
MAX_CPUS_PER_TASK = 1024
SLURM_TIME_MIN_S, SLURM_TIME_MAX_S = 60, 365 * 86400
SLURM_MEM_MIN_MB, SLURM_MEM_MAX_MB = 1, 16 * 1024 * 1024
# The shortest pause (s) in which matched motion settles to rest (--pause-seconds): shorter
# than 0.3 s is a breath inside a phrase, longer than 10 s no longer a pause to wait out.
PAUSE_SECONDS_MIN, PAUSE_SECONDS_MAX = 0.3, 10.0
# Render quality: a name, or one of Blender's own Workbench sample counts (the same
# ``scene.display.render_aa`` enum in the 4.2, 4.5 and 5.0 wheels). Each name is
# (render_aa, SMAA in the compositor afterwards); measured in docs/blender.md ("Render quality"):
# Workbench's own FXAA and sample modes cost 3-8x a frame without them on software OpenGL,
# the compositor's CPU SMAA about 2x, for the same SSIM.
QUALITIES = {"draft": ("OFF", False), "standard": ("OFF", True), "high": ("8", False)}
DEFAULT_QUALITY = "standard"
RENDER_SAMPLES = (5, 8, 11, 16, 32)


#: What a command line reads as a negative number, not an option (argparse's own pattern
#: misses -1e30 and -inf): -3, -1.5, -.5, -1e30, -inf. Its range check then refuses it.
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


def _fmt(v: float, *, whole: bool = False) -> str:
    """A limit or value as a message writes it: %g for floats; with ``whole`` (batch.py's
    wording) a whole number as an integer (``1000000000``, not ``1e+09``)."""
    if whole:
        return str(int(v)) if math.isfinite(v) and float(v).is_integer() and abs(v) < 1e15 else f"{v:g}"
    return f"{v:g}" if isinstance(v, float) else str(v)


def check_number(value, what: str, lo: float, hi: float, *, integer: bool = False,
                 lo_open: bool = False) -> float | int:
    """``value`` as a float (or an int with ``integer``) in ``[lo, hi]`` (``(lo, hi]`` with
    ``lo_open``); RangeError ``"<what> must be a number from lo to hi, got value"`` otherwise.
    Booleans, strings, NaN and infinities are refused; numpy scalars are accepted."""
    kind = "an integer" if integer else "a number"
    if math.isinf(hi):
        span = f"above {_fmt(lo)}" if lo_open else f"at least {_fmt(lo)}"
    else:
        span = f"above {_fmt(lo)} up to {_fmt(hi)}" if lo_open else f"from {_fmt(lo)} to {_fmt(hi)}"
    if integer and isinstance(value, float) and value.is_integer():
        value = int(value)  # TOML/JSON 30.0 for 30
    if not isinstance(value, bool) and isinstance(value, numbers.Integral if integer else numbers.Real):
        v = int(value) if integer else float(value)
        if math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi:
            return v
    raise RangeError(f"{what} must be {kind} {span}, got {value!r}")


def option(what: str, lo: float, hi: float, *, integer: bool = False, lo_open: bool = False,
           wording: str = "cli", unit: str = ""):
    """An argparse ``type=`` that parses and range-checks one option value. Its RangeError is
    not one argparse catches: it reaches the command's error handler as one ``error:`` line
    naming the option and the range.

    ``wording``: ``"cli"`` (``python -m ddcccae_core``): ``<what> must be a number from lo to
    hi, got value``, text that is no number included. ``"batch"`` (``addon/batch.py``, whose
    messages users and scripts already know, kept as they were): ``<what> must be from lo to
    hi<unit>, got value`` (whole numbers written whole), and text that is no number is
    argparse's own ``invalid float value: 'x'`` (``invalid int value``)."""
    if wording not in ("cli", "batch") or (wording == "batch" and lo_open):
        raise ValueError(f"option {what}: wording {wording!r}" + (" with lo_open" if lo_open else ""))

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:  # cli: the same one line as an out-of-range number: what and the range
            if wording == "batch":
                import argparse

                raise argparse.ArgumentTypeError(f"invalid {'int' if integer else 'float'} value: {text!r}") from None
            value = text
        if wording == "cli":
            return check_number(value, what, lo, hi, integer=integer, lo_open=lo_open)
        try:
            return check_number(value, what, lo, hi, integer=integer)
        except RangeError:
            got = str(value) if integer else _fmt(value, whole=True)
            raise RangeError(f"{what} must be from {_fmt(lo, whole=True)} to {_fmt(hi, whole=True)}{unit}, "
                             f"got {got}") from None
    return parse


def check_quality(value, what: str = "--quality") -> str:
    """A render quality as stored in study files and passed to the renderer: one of
    :data:`QUALITIES` (``draft``, ``standard``, ``high``) or a sample count of Blender's
    (:data:`RENDER_SAMPLES`) as its decimal string ("16"). RangeError with one line otherwise.
    Also an argparse ``type=`` (a string in, the same string out)."""
    text = str(value).strip().lower() if isinstance(value, (str, int)) and not isinstance(value, bool) else None
    if text in QUALITIES or (text is not None and text.isdigit() and int(text) in RENDER_SAMPLES):
        return str(int(text)) if text.isdigit() else text
    counts = ", ".join(str(n) for n in RENDER_SAMPLES[:-1]) + f" or {RENDER_SAMPLES[-1]}"
    raise RangeError(f"{what} must be draft, standard, high or a sample count of {counts}, got {value!r}")


def render_settings(quality: str) -> tuple[str, bool]:
    """(Blender's ``scene.display.render_aa``, whether the compositor's SMAA runs after the
    render) for a quality; RangeError for an unknown one."""
    quality = check_quality(quality)
    return QUALITIES.get(quality, (quality, False))


def check_frames(n: int, what: str) -> int:
    """``n`` frames, refused above :data:`MAX_FRAMES` (before anything that size is allocated)."""
    if n > MAX_FRAMES:
        raise RangeError(f"{what}: {n} frames is more than the {MAX_FRAMES} this program handles "
                         "(docs/limits.md)")
    return n


def check_fields(config, ranges: dict[str, tuple[float, float]], where: str) -> None:
    """Type and range of every field of a config dataclass, from the type of its default:
    bools stay bools, ints are integers and floats are finite numbers in ``ranges[name]``
    (both ends included), tuples are layer widths from 1 to :data:`MAX_LAYER_WIDTH`.
    RangeError naming ``where.name`` (e.g. ``[train] batch_size``)."""
    import dataclasses

    for f in dataclasses.fields(config):
        value, default = getattr(config, f.name), f.default
        what = f"{where} {f.name}"
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise RangeError(f"{what} must be true or false, got {value!r}")
        elif isinstance(default, (int, float)):
            lo, hi = ranges.get(f.name, (0, math.inf))
            check_number(value, what, lo, hi, integer=isinstance(default, int))
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise RangeError(f"{what} must be a string, got {value!r}")
        elif isinstance(default, tuple):
            if not isinstance(value, tuple) or not all(
                    not isinstance(v, bool) and isinstance(v, int) and 1 <= v <= MAX_LAYER_WIDTH for v in value):
                raise RangeError(f"{what} must be a list of layer widths, integers from 1 to "
                                 f"{MAX_LAYER_WIDTH}, got {list(value) if isinstance(value, tuple) else value!r}")


# Regenerate Range (--frames A-B): whole scene frames, at least this many.
MIN_RANGE_FRAMES = 3
_FRAME_RANGE = re.compile(r"^\s*(-?\d+)\s*-\s*(-?\d+)\s*$")


def frame_range(text, what: str = "--frames") -> tuple[int, int]:
    """``"A-B"`` -> ``(A, B)``: whole scene frames, A before B, at least
    :data:`MIN_RANGE_FRAMES` of them, inside Blender's frame range."""
    if not isinstance(text, str) or not text.strip():
        raise RangeError(f"{what} is empty: give the scene frames to redo as A-B, e.g. 100-190")
    m = _FRAME_RANGE.match(text)
    if not m:
        shown = text if len(text) <= 40 else f"{text[:30]}… ({len(text)} characters)"
        raise RangeError(f"{what} must be two whole frames A-B (e.g. 100-190), got {shown!r}")
    for digits in (m.group(1), m.group(2)):  # before int(): Python refuses 4,301 digits with its own words
        if len(digits.lstrip("-")) > len(str(START_FRAME_MAX)):
            raise RangeError(f"{what}: a frame of {len(digits.lstrip('-'))} digits; Blender's frames run from "
                             f"{START_FRAME_MIN} to {START_FRAME_MAX}")
    a, b = int(m.group(1)), int(m.group(2))
    check_frame_order(a, b, what)
    return a, b


def check_frame_order(a: int, b: int, what: str = "frames") -> None:
    """RangeError for a reversed range, one shorter than MIN_RANGE_FRAMES or outside
    Blender's frames (-1048574..1048574)."""
    if b < a:
        raise RangeError(f"{what} {a}-{b} is reversed: the first frame must come before the last")
    if b - a + 1 < MIN_RANGE_FRAMES:
        raise RangeError(f"{what} {a}-{b} holds {b - a + 1} frame(s): a range to regenerate needs at "
                         f"least {MIN_RANGE_FRAMES}")
    for f in (a, b):
        check_number(f, what, START_FRAME_MIN, START_FRAME_MAX, integer=True)
