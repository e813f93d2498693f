"""A contact sheet of a video (ddcccae_core.study.video.contact_sheet): one tile a second, in order,
written atomically; bad options and inputs get one clear error and leave the PNG as it was."""

import shutil
import subprocess

import numpy as np
import pytest

from ddcccae_core.study import video
from ddcccae_core.common.errors import OutputError

FFMPEG = shutil.which("ffmpeg")


def _clip(path, seconds, *, size="160x90", fps=10):
    """A real H.264 clip whose frame n is a flat grey of level 20 + 30·(second of n)."""
    levels = ";".join(f"color=c=0x{v:02x}{v:02x}{v:02x}:s={size}:r={fps}:d=1[c{i}]"
                      for i, v in enumerate(20 + 30 * k for k in range(seconds)))
    inputs = "".join(f"[c{i}]" for i in range(seconds))
    subprocess.run([FFMPEG, "-v", "error", "-y", "-filter_complex",
                    f"{levels};{inputs}concat=n={seconds}:v=1:a=0[v]", "-map", "[v]",
                    "-c:v", "libx264", "-pix_fmt", "yuv420p", str(path)], check=True)
    return path


def _pixels(png):
    info = video.probe(png)["video"]
    raw = subprocess.run([FFMPEG, "-v", "error", "-i", str(png), "-f", "rawvideo", "-pix_fmt", "gray", "-"],
                         check=True, capture_output=True).stdout
    return np.frombuffer(raw, np.uint8).reshape(info["height"], info["width"])


def test_one_tile_a_second_in_reading_order(tmp_path):
    clip = _clip(tmp_path / "clip.mp4", 6)
    sheet = video.contact_sheet(clip, tmp_path / "sheet.png", columns=4, tile_width=80)
    assert sheet == tmp_path / "sheet.png"
    img = _pixels(sheet)
    assert img.shape == (2 * 46, 4 * 80) or img.shape == (2 * 44, 4 * 80)  # 80 wide, 16:9 rounded to even
    h = img.shape[0] // 2
    tiles = [img[r * h:(r + 1) * h, c * 80:(c + 1) * 80] for r in range(2) for c in range(4)]
    levels = [float(np.median(t)) for t in tiles]
    # Seconds 0..5 in order (each tile is its second's grey), then two empty (black) cells.
    assert np.allclose(levels[:6], [20 + 30 * k for k in range(6)], atol=6), levels
    assert levels[6] < 5 and levels[7] < 5
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left behind


def test_a_short_video_gets_a_single_row(tmp_path):
    clip = _clip(tmp_path / "clip.mp4", 2)
    img = _pixels(video.contact_sheet(clip, tmp_path / "s.png", columns=4, tile_width=64))
    assert img.shape[1] == 2 * 64


@pytest.mark.parametrize("kw, message", [
    ({"every_s": 0}, "every_s"), ({"every_s": float("nan")}, "every_s"),
    ({"columns": 0}, "columns"), ({"columns": 2.5}, "columns"),
    ({"tile_width": 15}, "tile_width"), ({"tile_width": 99999}, "tile_width"),
])
def test_bad_options_are_refused(tmp_path, kw, message):
    with pytest.raises(video.VideoError, match=message):
        video.contact_sheet(tmp_path / "none.mp4", tmp_path / "s.png", **kw)


def test_bad_inputs_leave_the_png_as_it_was(tmp_path, monkeypatch):
    sheet = tmp_path / "sheet.png"
    sheet.write_bytes(b"the previous sheet")
    not_a_video = tmp_path / "notes.mp4"
    not_a_video.write_text("no video here")
    with pytest.raises(video.VideoError, match="no video stream"):
        video.contact_sheet(not_a_video, sheet)
    with pytest.raises(video.VideoError, match="no video stream"):
        video.contact_sheet(tmp_path / "missing.mp4", sheet)
    clip = _clip(tmp_path / "clip.mp4", 2)
    with pytest.raises(OutputError, match=r"\.png"):
        video.contact_sheet(clip, tmp_path / "sheet.jpg")
    with pytest.raises(OutputError, match="does not exist"):
        video.contact_sheet(clip, tmp_path / "no" / "sheet.png")
    # 2 s at one tile every 0.04 s is 50 tiles: over a cap of 10, refused before ffmpeg runs.
    monkeypatch.setattr(video, "MAX_TILES", 10)
    with pytest.raises(video.VideoError, match="at most 10"):
        video.contact_sheet(clip, sheet, every_s=0.04)
    assert sheet.read_bytes() == b"the previous sheet"
