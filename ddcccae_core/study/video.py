"""What a rendered video holds, as ffprobe reports it, and a contact sheet of it (no bpy;
ffprobe and ffmpeg from Debian's ffmpeg).

Used to check stimuli and previews: a video counts as complete only when its streams and
duration are what was planned (checked, not assumed from the file's existence). A contact
sheet (:func:`contact_sheet`) shows a video at a glance, one frame a second, in one PNG.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

from ..common.errors import GestureError
from ..common.files import atomic_path, check_output_path


#: Tiles a contact sheet may hold at most (a 10-minute video at one frame a second): bounds
#: the image ffmpeg assembles in memory.
MAX_TILES = 600


class VideoError(GestureError):
    """A video that cannot be probed (missing ffprobe, unreadable file)."""


def probe(path) -> dict[str, dict]:
    """Streams of ``path`` by type: ``{"video": {...}, "audio": {...}}`` with ffprobe's
    ``codec_name``, ``duration`` (s, float), ``nb_frames`` (int), ``width``, ``height``,
    ``r_frame_rate``. Empty dict for a file ffprobe cannot read."""
    exe = shutil.which("ffprobe")
    if exe is None:
        raise VideoError("ffprobe is not installed (Debian package ffmpeg)")
    path = Path(path)
    if not path.is_file():
        return {}
    done = subprocess.run([exe, "-v", "error", "-show_entries",
                           "stream=codec_name,codec_type,duration,nb_frames,width,height,r_frame_rate",
                           "-of", "json", str(path)], capture_output=True, text=True)
    if done.returncode != 0:
        return {}
    streams = {}
    for s in json.loads(done.stdout or "{}").get("streams", []):
        for key, cast in (("duration", float), ("nb_frames", int)):
            if key in s:
                try:
                    s[key] = cast(s[key])
                except ValueError:
                    del s[key]
        streams.setdefault(s.get("codec_type"), s)
    return streams


def is_complete(path, *, duration_s: float, with_audio: bool, fps: float,
                codec: str = "h264") -> bool:
    """True if ``path`` is a whole render: an H.264 video of ``duration_s`` (± one frame at
    ``fps``), with an audio stream exactly when ``with_audio``."""
    streams = probe(path)
    video = streams.get("video")
    if video is None or video.get("codec_name") != codec:
        return False
    if abs(video.get("duration", -1.0) - duration_s) > 1.0 / fps + 1e-3:
        return False
    return ("audio" in streams) == bool(with_audio)


def contact_sheet(video, png, *, every_s: float = 1.0, columns: int = 4, tile_width: int = 320) -> Path:
    """Write a PNG of ``video``'s frames, one every ``every_s`` seconds from its start (0 s,
    1 s, ...), ``tile_width`` pixels wide each (height by the video's aspect), in rows of
    ``columns`` (left to right, top to bottom; unused cells of the last row stay black).

    Written atomically through :func:`files.atomic_path`: on any failure ``png`` is as it
    was. Returns the path. Raises VideoError for a bad option, a file without a video
    stream, or more than :data:`MAX_TILES` tiles; OutputError for an unusable ``png`` path.
    """
    if not (isinstance(every_s, (int, float)) and math.isfinite(every_s) and 0.04 <= every_s <= 3600):
        raise VideoError(f"every_s must be between 0.04 and 3600 seconds, got {every_s!r}")
    if not (isinstance(columns, int) and 1 <= columns <= 32):
        raise VideoError(f"columns must be an integer from 1 to 32, got {columns!r}")
    if not (isinstance(tile_width, int) and 16 <= tile_width <= 1920 and tile_width % 2 == 0):
        raise VideoError(f"tile_width must be an even number of pixels from 16 to 1920, got {tile_width!r}")
    video = Path(video)
    png = check_output_path(png, what="contact sheet", suffixes=(".png",), inputs=(video,))
    stream = probe(video).get("video")
    if stream is None or not stream.get("duration"):
        raise VideoError(f"{video}: no video stream with a duration to make a contact sheet of")
    # The fps filter picks the frame nearest each multiple of every_s from 0 on.
    n = max(1, math.floor(stream["duration"] / every_s + 0.5))
    if n > MAX_TILES:
        raise VideoError(f"{video}: {n} tiles at one every {every_s:g} s; at most {MAX_TILES} "
                         "(choose a larger every_s)")
    cols = min(columns, n)
    rows = math.ceil(n / cols)
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise VideoError("ffmpeg is not installed (Debian package ffmpeg)")
    with atomic_path(png) as tmp:
        done = subprocess.run(
            [exe, "-v", "error", "-nostdin", "-y", "-i", str(video), "-an",
             "-vf", f"fps={1.0 / every_s:.6f},scale={tile_width}:-2,tile={cols}x{rows}",
             "-frames:v", "1", "-update", "1", str(tmp)],
            capture_output=True, text=True)
        if done.returncode != 0:
            reason = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.returncode}"
            raise VideoError(f"ffmpeg could not make a contact sheet of {video}: {reason}")
    return png
