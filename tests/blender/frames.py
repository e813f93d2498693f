"""What a rendered video shows, read back with ffmpeg: which rows of a frame hold something
other than the background (shared by the preview and batch tests)."""

import subprocess

import numpy as np

from ddcccae_core.study import video


def content_rows(video_path, at_s, tmp_path):
    """(first, last) rows of the frame at ``at_s`` seconds that differ from the background
    (the top-left pixel's colour) by more than 24 levels, as fractions of the height from
    the top; (None, None) for a blank frame. The frame is also left as ``tmp_path/frame.png``."""
    png = tmp_path / "frame.png"
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-ss", str(at_s), "-i", str(video_path),
                    "-frames:v", "1", str(png)], check=True)
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(png), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
                         check=True, capture_output=True).stdout
    info = video.probe(png)["video"]
    img = np.frombuffer(raw, np.uint8).reshape(info["height"], info["width"], 3).astype(int)
    rows = np.nonzero((np.abs(img - img[0, 0]).max(axis=2) > 24).any(axis=1))[0]
    h = info["height"]
    return (rows.min() / h, (rows.max() + 1) / h) if len(rows) else (None, None)
