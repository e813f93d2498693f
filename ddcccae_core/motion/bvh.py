"""BVH motion files: reading, writing, forward kinematics and resampling to the model rate.

Runs inside Blender too, so it uses numpy and the standard library only.

Conventions (see ``docs/motion.md``):

* Spaces and units are the file's own: BVH axes (Y up for Trinity, BEAT, ZEGGS), offsets
  and position channels in the corpus's units (centimetres for Trinity and BEAT), angles
  in degrees.
* A joint's rotation channels are applied in the order they are written, as intrinsic
  rotations: ``CHANNELS 3 Zrotation Xrotation Yrotation`` means ``R = Rz @ Rx @ Ry`` acting
  on column vectors. Any order, any subset of axes.
* Position channels *replace* the matching component of the joint's OFFSET (root or not),
  as Blender's importer and the Holden/ZEGGS loaders do; a file that gives every joint six
  channels with positions equal to its offsets therefore poses exactly like the same file
  with three rotation channels per joint.
* Resampling: output frame ``k`` is at time ``k / fps_out`` seconds (frame 0 of the input
  is time 0), so ``F' = floor((F - 1) * fps_out / fps_in) + 1`` frames: no output frame lies
  past the last input frame. Positions are linearly interpolated in time; when
  downsampling they are first low-passed at the output Nyquist rate with a Kaiser-windowed
  (beta 6) sinc FIR (±10 output frames long, unit DC gain, odd-reflection padding at both
  ends so that constant and linear motion pass unchanged).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common import limits
from . import skeleton
from ..common.errors import BVHError, FeatureError, SkeletonError
from ..common.files import writing
from ..common.limits import MODEL_FPS

#: Channel names as written by the standard (matched case-insensitively when reading).
CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CANONICAL = {name.lower(): name for name in CHANNEL_NAMES}

#: Frame rates a BVH frame time is snapped to when it is that rate rounded to a few digits
#: (``Frame Time: 0.008333`` is 120 fps, not 120.0048): integers and NTSC ``n * 1000/1001``.
_SNAP_RELATIVE = 2e-4

#: Anti-aliasing FIR: half-length in output frames (±0.5 s at 20 fps) and Kaiser window beta.
#: Measured: gain >= 0.9995 up to 0.8x the output Nyquist rate, <= 8e-4 from 1.2x up.
_FILTER_HALF_OUTPUT_FRAMES = 10
_FILTER_KAISER_BETA = 6.0


@dataclass(eq=False)  # arrays inside: compare fields explicitly
class BVH:
    """A parsed BVH file: one hierarchy (one root) and its motion.

    names: ``J`` joint names in file order (depth first; a parent precedes its children).
    parents: ``(J,)`` int64 index of each joint's parent, -1 for the root.
    offsets: ``(J, 3)`` float64 rest offset of each joint from its parent (file units).
    channels: per joint, its channel names in file order (canonical spelling, e.g.
        ``["Zrotation", "Xrotation", "Yrotation"]``); 0, 3, 6 or any other count.
    end_sites: joint index -> ``(3,)`` float64 offset of that joint's End Site.
    frame_time: seconds per frame (> 0).
    motion: ``(F, C)`` float64 channel values, ``C = sum(len(c) for c in channels)``,
        columns in joint order then channel order; degrees and file units.
    source: the file name (or a label) used in error messages.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    end_sites: dict[int, np.ndarray]
    frame_time: float
    motion: np.ndarray
    source: str = "<bvh>"

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    @property
    def fps(self) -> float:
        """Frames per second, ``1 / frame_time`` snapped to an integer or NTSC rate when the
        frame time is that rate written with few digits (relative difference < 2e-4)."""
        return snap_frame_rate(1.0 / self.frame_time)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return max(self.n_frames - 1, 0) * self.frame_time

    def channel_start(self) -> np.ndarray:
        """``(J,)`` int64: the first motion column of each joint."""
        counts = np.array([len(c) for c in self.channels], dtype=np.int64)
        return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)

    def index(self, name: str) -> int:
        """Index of the joint called ``name``; SkeletonError naming the file if absent."""
        try:
            return self.names.index(name)
        except ValueError:
            raise SkeletonError(f"{self.source}: no joint named {name!r}") from None

    def root_index(self) -> int:
        """Index of the Hips joint if there is one, else of the root joint."""
        if "Hips" in self.names:
            return self.names.index("Hips")
        return int(np.flatnonzero(self.parents < 0)[0])


def snap_frame_rate(fps: float) -> float:
    """``fps`` snapped to the nearest integer or NTSC (``n * 1000/1001``) rate within 2e-4
    relative, else unchanged. Undoes the rounding of ``Frame Time`` to 6 decimals."""
    for candidate in (round(fps), round(fps * 1.001) / 1.001):
        if candidate > 0 and abs(fps - candidate) <= _SNAP_RELATIVE * candidate:
            return float(candidate)
    return float(fps)


# ---------------------------------------------------------------------------------------
# Reading


class _Lines:
    """Tokenised lines with 1-based line numbers, for a parser that reports where it failed."""

    def __init__(self, text: str, source: str):
        self.source = source
        # Normalise CRLF / CR so that line numbers match what an editor shows.
        self.lines = text.lstrip("\ufeff").replace("\r\n", "\n").replace("\r", "\n").split("\n")
        self.i = 0  # index of the next line to read

    def error(self, message: str, line: int | None = None) -> BVHError:
        line = self.i if line is None else line
        return BVHError(f"{self.source}:{line}: {message}")

    def next_tokens(self, what: str) -> list[str]:
        """The tokens of the next non-blank line; BVHError if the file ends first."""
        while self.i < len(self.lines):
            tokens = self.lines[self.i].split()
            self.i += 1
            if tokens:
                return tokens
        raise BVHError(f"{self.source}: file ends before {what}")


def _parse_floats(tokens: list[str], n: int, what: str, lines: _Lines) -> np.ndarray:
    if len(tokens) != n:
        raise lines.error(f"{what} needs {n} numbers, found {len(tokens)}: {' '.join(tokens)!r}")
    try:
        values = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise lines.error(f"{what} has a non-numeric value: {' '.join(tokens)!r}") from None
    if not np.all(np.isfinite(values)):
        raise lines.error(f"{what} has a NaN or infinite value: {' '.join(tokens)!r}")
    return values


def _parse_hierarchy(lines: _Lines):
    tokens = lines.next_tokens("HIERARCHY")
    if tokens[0].upper() != "HIERARCHY":
        raise lines.error(f"expected HIERARCHY at the start of a BVH file, found {' '.join(tokens)[:60]!r}")
    tokens = lines.next_tokens("the ROOT joint")
    if tokens[0].upper() != "ROOT":
        raise lines.error(f"expected ROOT after HIERARCHY, found {' '.join(tokens)[:60]!r}")

    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray | None] = []
    channels: list[list[str] | None] = []
    end_sites: dict[int, np.ndarray] = {}
    decl_line: list[int] = []
    # Stack of open blocks: joint index, or ("end", parent index) for an End Site block.
    stack: list = []
    pending = None  # a joint or End Site declared whose "{" has not been read yet
    pending_line = 0

    def open_block(item, rest: list[str]):
        nonlocal pending, pending_line
        if rest and rest[0] == "{":
            stack.append(item)
            if len(rest) > 1:
                raise lines.error(f"unexpected text after '{{': {' '.join(rest[1:])!r}")
        else:
            pending, pending_line = item, lines.i

    def declare_joint(rest: list[str]):
        name_tokens = rest[: rest.index("{")] if "{" in rest else rest
        if not name_tokens:
            raise lines.error("joint without a name")
        name = " ".join(name_tokens)
        if name in names:
            raise lines.error(f"joint {name!r} is declared twice")
        parent = stack[-1] if stack else -1
        if isinstance(parent, tuple):
            raise lines.error(f"joint {name!r} inside an End Site block")
        names.append(name)
        parents.append(parent)
        offsets.append(None)
        channels.append(None)
        decl_line.append(lines.i)
        open_block(len(names) - 1, rest[len(name_tokens):])

    declare_joint(tokens[1:])
    while True:
        tokens = lines.next_tokens("the end of the HIERARCHY block (missing '}')")
        key = tokens[0].upper()
        if pending is not None:
            if tokens[0] != "{":
                raise lines.error(f"expected '{{' after the declaration on line {pending_line}, "
                                  f"found {' '.join(tokens)[:60]!r}")
            stack.append(pending)
            pending = None
            if len(tokens) > 1:
                raise lines.error(f"unexpected text after '{{': {' '.join(tokens[1:])!r}")
            continue
        if not stack:
            raise lines.error("text outside any joint block")
        top = stack[-1]
        if key == "}":
            stack.pop()
            if isinstance(top, int):
                if offsets[top] is None:
                    raise lines.error(f"joint {names[top]!r} (line {decl_line[top]}) has no OFFSET line")
                if channels[top] is None:
                    raise lines.error(f"joint {names[top]!r} (line {decl_line[top]}) has no CHANNELS line")
            elif top[0] == "end" and top[1] not in end_sites:
                raise lines.error(f"the End Site of joint {names[top[1]]!r} has no OFFSET line")
            if not stack:
                break
        elif key == "OFFSET":
            values = _parse_floats(tokens[1:], 3, "OFFSET", lines)
            if isinstance(top, tuple):
                end_sites[top[1]] = values
            else:
                if offsets[top] is not None:
                    raise lines.error(f"joint {names[top]!r} has two OFFSET lines")
                offsets[top] = values
        elif key == "CHANNELS":
            if isinstance(top, tuple):
                raise lines.error("CHANNELS inside an End Site block")
            if channels[top] is not None:
                raise lines.error(f"joint {names[top]!r} has two CHANNELS lines")
            channels[top] = _parse_channels(tokens, names[top], lines)
        elif key in ("JOINT", "ROOT"):
            if key == "ROOT":
                raise lines.error("a second ROOT inside the hierarchy (only one root is supported)")
            if isinstance(top, int) and channels[top] is None:
                raise lines.error(f"joint {names[top]!r} (line {decl_line[top]}) has no CHANNELS line "
                                  f"before its child {' '.join(tokens[1:2])!r}")
            declare_joint(tokens[1:])
        elif key == "END" and len(tokens) >= 2 and tokens[1].upper() == "SITE":
            if isinstance(top, tuple):
                raise lines.error("End Site inside an End Site block")
            open_block(("end", top), tokens[2:])
        elif key == "MOTION":
            joint = names[top if isinstance(top, int) else top[1]]
            raise lines.error(f"MOTION before the hierarchy is closed (joint {joint!r} has no closing '}}')")
        else:
            raise lines.error(f"unexpected {' '.join(tokens)[:60]!r} in the hierarchy")
    return (names, np.array(parents, dtype=np.int64), np.stack(offsets).astype(np.float64),
            channels, end_sites)


def _parse_channels(tokens: list[str], joint: str, lines: _Lines) -> list[str]:
    where = f"CHANNELS of joint {joint!r}"
    if len(tokens) < 2:
        raise lines.error(f"{where}: missing channel count")
    try:
        count = int(tokens[1])
    except ValueError:
        raise lines.error(f"{where}: channel count {tokens[1]!r} is not an integer") from None
    names = tokens[2:]
    if count < 0 or count != len(names):
        raise lines.error(f"{where}: says {count} channels but lists {len(names)}: {' '.join(names)!r}")
    out = []
    for name in names:
        canonical = _CANONICAL.get(name.lower())
        if canonical is None:
            raise lines.error(f"{where}: unknown channel {name!r} "
                              f"(expected one of {', '.join(CHANNEL_NAMES)})")
        if canonical in out:
            raise lines.error(f"{where}: channel {canonical} appears twice")
        out.append(canonical)
    return out


_FRAMES_RE = re.compile(r"^\s*frames\s*:\s*(.*?)\s*$", re.IGNORECASE)
_FRAME_TIME_RE = re.compile(r"^\s*frame\s*time\s*:\s*(.*?)\s*$", re.IGNORECASE)


def _parse_motion(lines: _Lines, names: list[str], channels: list[list[str]]):
    tokens = lines.next_tokens("the MOTION section (no MOTION line after the hierarchy)")
    if tokens[0].upper() != "MOTION":
        raise lines.error(f"expected MOTION after the hierarchy, found {' '.join(tokens)[:60]!r}")

    lines.next_tokens("the 'Frames:' line")
    text = lines.lines[lines.i - 1]
    match = _FRAMES_RE.match(text)
    if not match:
        raise lines.error(f"expected 'Frames: N' after MOTION, found {text.strip()[:60]!r}")
    try:
        n_frames = int(match.group(1))
    except ValueError:
        raise lines.error(f"frame count {match.group(1)!r} is not an integer") from None
    if n_frames < 0:
        raise lines.error(f"negative frame count {n_frames}")
    if n_frames > limits.MAX_FRAMES:
        raise lines.error(f"'Frames: {n_frames}' is more than the {limits.MAX_FRAMES} frames this program "
                          "reads (docs/limits.md)")

    lines.next_tokens("the 'Frame Time:' line")
    text = lines.lines[lines.i - 1]
    match = _FRAME_TIME_RE.match(text)
    if not match:
        raise lines.error(f"expected 'Frame Time: SECONDS' after Frames, found {text.strip()[:60]!r}")
    try:
        frame_time = float(match.group(1))
    except ValueError:
        raise lines.error(f"frame time {match.group(1)!r} is not a number") from None
    if not math.isfinite(frame_time) or frame_time <= 0:
        raise lines.error(f"frame time must be a positive number of seconds, found {match.group(1)}")
    # The rate decides how much resampling allocates: refuse what no capture system writes.
    if not limits.FPS_MIN <= snap_frame_rate(1.0 / frame_time) <= limits.FPS_MAX:
        raise lines.error(f"'Frame Time: {match.group(1)}' is {1.0 / frame_time:.6g} fps; the frame rate must be "
                          f"from {limits.FPS_MIN:g} to {limits.FPS_MAX:g} fps (docs/limits.md)")

    n_channels = sum(len(c) for c in channels)
    first = lines.i  # 0-based index of the first motion row
    motion = _motion_fast(lines.lines[first:], n_frames, n_channels)
    if motion is None:
        motion = _diagnose_motion(lines, first, n_frames, names, channels)
    return frame_time, motion


def _motion_fast(rows: list[str], n_frames: int, n_channels: int) -> np.ndarray | None:
    """The ``(n_frames, n_channels)`` motion through numpy's C parser, or None if anything
    is off (the slow path then says what and where). ~4x faster than splitting in Python."""
    if n_frames == 0 or n_channels == 0:
        return None
    try:
        motion = np.loadtxt(rows, dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        return None
    if motion.shape != (n_frames, n_channels) or not np.all(np.isfinite(motion)):
        return None
    return motion


def _diagnose_motion(lines: _Lines, first: int, n_frames: int, names, channels) -> np.ndarray:
    """Parse the motion rows token by token; BVHError naming the line of the first problem."""
    n_channels = sum(len(c) for c in channels)
    rows: list[list[str]] = []
    row_lines: list[int] = []
    for i in range(first, len(lines.lines)):
        tokens = lines.lines[i].split()
        if not tokens:
            continue
        if len(rows) == n_frames:
            raise lines.error(f"more motion rows than 'Frames: {n_frames}'", line=i + 1)
        if len(tokens) != n_channels:
            raise lines.error(f"motion frame {len(rows)} has {len(tokens)} values, the hierarchy "
                              f"has {n_channels} channels", line=i + 1)
        rows.append(tokens)
        row_lines.append(i + 1)
    if len(rows) < n_frames:
        raise BVHError(f"{lines.source}: 'Frames: {n_frames}' but the file has only {len(rows)} "
                       f"motion rows (truncated file?)")
    for frame, tokens in enumerate(rows):
        for col, token in enumerate(tokens):
            try:
                value = float(token)
            except ValueError:
                raise lines.error(f"non-numeric value {token!r} in motion frame {frame} "
                                  f"({_column_name(col, names, channels)})", line=row_lines[frame]) from None
            if not math.isfinite(value):
                raise lines.error(f"{token!r} (not finite) in motion frame {frame} "
                                  f"({_column_name(col, names, channels)})", line=row_lines[frame])
    return np.array(rows, dtype=np.float64).reshape(n_frames, n_channels)


def _column_name(col: int, names: list[str], channels: list[list[str]]) -> str:
    for name, chans in zip(names, channels):
        if col < len(chans):
            return f"joint {name!r} {chans[col]}"
        col -= len(chans)
    return f"column {col}"


def parse_bvh(text: str, source: str = "<bvh>") -> BVH:
    """Parse BVH text. ``source`` names the file in error messages.

    Accepts LF/CRLF/CR line ends, tabs or spaces, any extra whitespace, scientific
    notation, ``End Site``/``End site`` and braces on the declaration line. Raises
    BVHError ``"<source>:<line>: <problem>"`` for anything it cannot use.
    """
    lines = _Lines(text, source)
    names, parents, offsets, channels, end_sites = _parse_hierarchy(lines)
    frame_time, motion = _parse_motion(lines, names, channels)
    return BVH(names=names, parents=parents, offsets=offsets, channels=channels,
               end_sites=end_sites, frame_time=frame_time, motion=motion, source=source)


def read_bvh(path) -> BVH:
    """Read a BVH file (any encoding that is ASCII-compatible; UTF-8, else Latin-1)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise BVHError(f"{path}: no such BVH file") from None
    except OSError as err:
        raise BVHError(f"{path}: cannot read the BVH file ({err.strerror or err})") from None
    if b"\0" in data[:4096]:
        raise BVHError(f"{path}: not a BVH file (binary data)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # joint names from old Windows tools
    return parse_bvh(text, source=str(path))


def trinity_rest() -> BVH:
    """The bundled Trinity (GENEA 2020) skeleton: 57 joints, cm, one rest frame of zeros, 20 fps."""
    return read_bvh(skeleton.trinity_skeleton_path())


# ---------------------------------------------------------------------------------------
# Writing


def _check(bvh: BVH) -> None:
    """BVHError if the fields of ``bvh`` do not fit together."""
    j = len(bvh.names)
    where = bvh.source
    if j == 0:
        raise BVHError(f"{where}: no joints")
    parents = np.asarray(bvh.parents)
    if parents.shape != (j,) or parents[0] != -1 or np.any(parents[1:] < 0) or \
            np.any(parents[1:] >= np.arange(1, j)):
        raise BVHError(f"{where}: parents must be ({j},) with -1 for the first joint and each "
                       f"parent before its child, got {parents.tolist()}")
    if np.shape(bvh.offsets) != (j, 3) or not np.all(np.isfinite(bvh.offsets)):
        raise BVHError(f"{where}: offsets must be finite ({j}, 3), got shape {np.shape(bvh.offsets)}")
    if len(bvh.channels) != j:
        raise BVHError(f"{where}: {len(bvh.channels)} channel lists for {j} joints")
    for name, chans in zip(bvh.names, bvh.channels):
        bad = [c for c in chans if c not in CHANNEL_NAMES]
        if bad or len(set(chans)) != len(chans):
            raise BVHError(f"{where}: joint {name!r} has bad channels {chans}")
    motion = np.asarray(bvh.motion)
    if motion.ndim != 2 or motion.shape[1] != bvh.n_channels:
        raise BVHError(f"{where}: motion must be (frames, {bvh.n_channels}), got {motion.shape}")
    if not np.all(np.isfinite(motion)):
        raise BVHError(f"{where}: motion has NaN or infinite values")
    if not (math.isfinite(bvh.frame_time) and bvh.frame_time > 0):
        raise BVHError(f"{where}: frame time must be positive seconds, got {bvh.frame_time}")


def write_bvh(path, bvh: BVH) -> Path:
    """Write ``bvh`` as a standard BVH file (LF, tab indents, ``%.6f`` values).

    Values round-trip through :func:`read_bvh` to 5e-7 absolute. Returns the path.
    """
    _check(bvh)
    path = Path(path)
    children: dict[int, list[int]] = {i: [] for i in range(bvh.n_joints)}
    for i, p in enumerate(bvh.parents[1:], start=1):
        children[int(p)].append(i)
    out = ["HIERARCHY"]

    def joint(i: int, depth: int) -> None:
        tab = "\t" * depth
        out.append(f"{tab}{'ROOT' if depth == 0 else 'JOINT'} {bvh.names[i]}")
        out.append(f"{tab}{{")
        out.append(f"{tab}\tOFFSET " + " ".join(f"{v:.6f}" for v in bvh.offsets[i]))
        out.append(f"{tab}\tCHANNELS {len(bvh.channels[i])}" + "".join(f" {c}" for c in bvh.channels[i]))
        for c in children[i]:
            joint(c, depth + 1)
        if i in bvh.end_sites:
            out.append(f"{tab}\tEnd Site")
            out.append(f"{tab}\t{{")
            out.append(f"{tab}\t\tOFFSET " + " ".join(f"{v:.6f}" for v in bvh.end_sites[i]))
            out.append(f"{tab}\t}}")
        out.append(f"{tab}}}")

    joint(0, 0)
    out += ["MOTION", f"Frames: {bvh.n_frames}", f"Frame Time: {bvh.frame_time:.8f}"]
    # Atomic (files.writing): a failed write (disk full, Ctrl-C) leaves an existing file intact.
    with writing(path) as tmp, open(tmp, "x", encoding="utf-8", newline="\n") as fh:
        fh.write("\n".join(out) + "\n")
        if bvh.n_frames:
            np.savetxt(fh, np.asarray(bvh.motion, dtype=np.float64), fmt="%.6f", delimiter=" ")
    return path


# ---------------------------------------------------------------------------------------
# Forward kinematics


def _axis_rotation(axis: str, degrees: np.ndarray) -> np.ndarray:
    """``(F, 3, 3)`` rotation matrices about one axis (column-vector convention)."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    i = "XYZ".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    m[:, i, i] = 1.0
    m[:, j, j] = c
    m[:, k, k] = c
    m[:, j, k] = -s
    m[:, k, j] = s
    return m


#: Frames per forward-kinematics block: bounds the working memory (~60 MB for 75 joints)
#: on long takes (10 min at 120 fps is 72000 frames) at no cost in speed.
_FK_BLOCK_FRAMES = 8192


def _local_transforms(bvh: BVH, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint-major ``(J, n, 3, 3)`` local rotations and ``(J, n, 3)`` local translations of
    the ``(n, C)`` frames ``motion`` of ``bvh``.

    Joint-major so that each joint's frames are contiguous: numpy's batched 3x3 matmul is
    ~5x slower on the strided slices of a frame-major array.
    """
    n, j = motion.shape[0], bvh.n_joints
    rot = np.empty((j, n, 3, 3))
    trans = np.empty((j, n, 3))
    starts = bvh.channel_start()
    for i, chans in enumerate(bvh.channels):
        r = None
        trans[i] = bvh.offsets[i]
        for c, name in enumerate(chans):
            column = motion[:, starts[i] + c]
            if name.endswith("rotation"):
                m = _axis_rotation(name[0], column)
                r = m if r is None else r @ m  # intrinsic: later channels act first on vectors
            else:
                trans[i, :, "XYZ".index(name[0])] = column  # position channels replace the offset
        rot[i] = np.eye(3) if r is None else r
    return rot, trans


def local_rotations(bvh: BVH) -> np.ndarray:
    """``(F, J, 3, 3)`` float64 rotation of each joint relative to its parent: the product of
    its rotation channels in file order (intrinsic Euler angles, degrees)."""
    _check(bvh)
    rot, _ = _local_transforms(bvh, np.asarray(bvh.motion, dtype=np.float64))
    return np.ascontiguousarray(rot.transpose(1, 0, 2, 3))


def local_translations(bvh: BVH) -> np.ndarray:
    """``(F, J, 3)`` float64 translation of each joint in its parent's frame: its OFFSET, with
    each component that has a position channel replaced by that channel (file units)."""
    _check(bvh)
    _, trans = _local_transforms(bvh, np.asarray(bvh.motion, dtype=np.float64))
    return np.ascontiguousarray(trans.transpose(1, 0, 2))


def forward_kinematics(bvh: BVH, *, rotations: bool = False):
    """Global joint positions of every frame, vectorised over frames.

    Returns ``positions (F, J, 3)`` float64 in the file's space and units (BVH: Y up), and,
    with ``rotations=True``, also the global rotations ``(F, J, 3, 3)`` (column vectors:
    ``world = R @ local``). Frames are processed in blocks of 8192 to bound memory.
    """
    _check(bvh)
    motion = np.asarray(bvh.motion, dtype=np.float64)
    n, j = bvh.n_frames, bvh.n_joints
    positions = np.empty((n, j, 3))
    glob_rotations = np.empty((n, j, 3, 3)) if rotations else None
    for b in range(0, n, _FK_BLOCK_FRAMES):
        block = slice(b, min(b + _FK_BLOCK_FRAMES, n))
        local_r, local_t = _local_transforms(bvh, motion[block])
        glob_r = np.empty_like(local_r)
        glob_p = np.empty_like(local_t)
        for i, p in enumerate(bvh.parents):  # file order is topological (parent first)
            if p < 0:
                glob_r[i] = local_r[i]
                glob_p[i] = local_t[i]
            else:
                glob_r[i] = glob_r[p] @ local_r[i]
                glob_p[i] = glob_p[p] + np.einsum("fab,fb->fa", glob_r[p], local_t[i])
        positions[block] = glob_p.transpose(1, 0, 2)
        if rotations:
            glob_rotations[block] = glob_r.transpose(1, 0, 2, 3)
    return (positions, glob_rotations) if rotations else positions


# ---------------------------------------------------------------------------------------
# Resampling


def resampled_length(n_frames: int, fps_in: float, fps_out: float) -> int:
    """``floor((n_frames - 1) * fps_out / fps_in) + 1``: output frames at ``k / fps_out`` s
    that lie within the input's span ``[0, (n_frames - 1) / fps_in]``."""
    # The tiny epsilon keeps exact ratios (e.g. 8.9 s at 120 fps) from losing a frame to rounding.
    return int(math.floor((n_frames - 1) * fps_out / fps_in + 1e-9)) + 1


def _lowpass_kernel(ratio: float) -> np.ndarray:
    """Kaiser-windowed sinc, cutoff at the output Nyquist rate (``0.5 / ratio`` cycles per
    input frame), ``2M+1`` taps with ``M = ceil(10 * ratio)``, normalised to unit DC gain."""
    half = int(math.ceil(_FILTER_HALF_OUTPUT_FRAMES * ratio))
    n = np.arange(-half, half + 1, dtype=np.float64)
    cutoff = 0.5 / ratio
    h = 2 * cutoff * np.sinc(2 * cutoff * n) * np.kaiser(2 * half + 1, _FILTER_KAISER_BETA)
    return h / h.sum()


def resample_positions(x: np.ndarray, fps_in: float, fps_out: float = MODEL_FPS) -> np.ndarray:
    """Resample motion along its first (time) axis.

    x: ``(F, ...)`` positions (any trailing shape, e.g. ``(F, 45, 3)``) at ``fps_in``.
    Returns ``(F', ...)`` at ``fps_out``, ``F' = floor((F - 1) * fps_out / fps_in) + 1``;
    output frame ``k`` is the input at time ``k / fps_out`` s, linearly interpolated, after
    an anti-aliasing low-pass when ``fps_out < fps_in`` (see the module docstring).
    Float input keeps its dtype; other input comes back float64. Meant for positions, not
    angles (interpolating Euler angles wraps badly).
    """
    x = np.asarray(x)
    for name, rate in (("fps_in", fps_in), ("fps_out", fps_out)):
        if not (isinstance(rate, (int, float, np.number)) and math.isfinite(rate) and rate > 0):
            raise FeatureError(f"resample_positions: {name} must be a positive frame rate, got {rate!r}")
    if x.ndim < 1 or x.shape[0] == 0:
        raise FeatureError(f"resample_positions: need at least one frame, got shape {x.shape}")
    if not np.issubdtype(x.dtype, np.number):
        raise FeatureError(f"resample_positions: positions must be numeric, got dtype {x.dtype}")
    out_dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64
    n_in = x.shape[0]
    flat = x.reshape(n_in, -1).astype(np.float64)
    if not np.all(np.isfinite(flat)):
        raise FeatureError("resample_positions: positions contain NaN or infinite values")
    if fps_in == fps_out:
        return x.astype(out_dtype, copy=True)

    ratio = fps_in / fps_out  # input frames per output frame
    n_out = resampled_length(n_in, fps_in, fps_out)
    t = np.arange(n_out, dtype=np.float64) * ratio  # output times in input frames
    t = np.minimum(t, n_in - 1)  # guard the last frame against rounding past the end
    i0 = np.floor(t).astype(np.int64)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w = (t - i0)[:, None]

    if ratio > 1.0 + 1e-9:
        # Filter only the input frames the interpolation touches.
        h = _lowpass_kernel(ratio)
        half = (len(h) - 1) // 2
        padded = np.pad(flat, ((half, half), (0, 0)), mode="reflect", reflect_type="odd") \
            if n_in > 1 else np.repeat(flat, 2 * half + 1, axis=0)
        need, inverse = np.unique(np.concatenate([i0, i1]), return_inverse=True)
        filtered = np.zeros((len(need), flat.shape[1]))
        for k, tap in enumerate(h):
            filtered += tap * padded[need + k]
        y0, y1 = filtered[inverse[:n_out]], filtered[inverse[n_out:]]
    else:
        y0, y1 = flat[i0], flat[i1]
    out = (1.0 - w) * y0 + w * y1
    return out.reshape((n_out,) + x.shape[1:]).astype(out_dtype)


# ---------------------------------------------------------------------------------------
# The model's motion stream


def upper_body_positions(bvh: BVH, fps: float = MODEL_FPS) -> np.ndarray:
    """The model's motion features from a BVH with the Trinity/BEAT/ZEGGS joint names.

    Returns ``(T, 45, 3)`` float32: global positions (forward kinematics) of
    ``skeleton.JOINTS`` minus the Hips position of the same frame, in BVH axes (Y up) and
    the file's units (cm for Trinity and BEAT), resampled from ``bvh.fps`` to ``fps``
    (``T = floor((F - 1) * fps / bvh.fps) + 1``). SkeletonError naming the file and every
    missing joint if the skeleton lacks some of the 45.
    """
    try:
        idx = skeleton.joint_indices(bvh.names)
    except SkeletonError as err:
        raise SkeletonError(f"{bvh.source}: {err}") from None
    if bvh.n_frames == 0:
        raise BVHError(f"{bvh.source}: no motion frames")
    limits.check_number(fps, "fps", limits.FPS_MIN, limits.FPS_MAX)
    limits.check_frames(resampled_length(bvh.n_frames, bvh.fps, fps), f"{bvh.source} at {fps:g} fps")
    positions = forward_kinematics(bvh)
    rel = positions[:, idx] - positions[:, bvh.root_index()][:, None, :]
    return resample_positions(rel, bvh.fps, fps).astype(np.float32)
