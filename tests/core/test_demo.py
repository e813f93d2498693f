"""The README's first command, `python3 build.py demo`, run as a new user runs it (into a
temporary folder: the user's own demo/ is never touched by the tests)."""

import hashlib
import json
import re
import shutil
import subprocess

import pytest

from ddcccae_core.motion import bvh
from tests.support import ROOT


def _streams(path):
    out = subprocess.run([shutil.which("ffprobe"), "-v", "error", "-show_entries",
                          "stream=codec_type,codec_name,duration,width,height,r_frame_rate", "-of", "json", str(path)],
                         capture_output=True, text=True, check=True)
    return {s["codec_type"]: s for s in json.loads(out.stdout)["streams"]}


FBX = ROOT / "examples" / "genea2020_gesturer.fbx"


def _sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _state(folder):
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} if folder.is_dir() else None


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demo") / "out"  # made by the demo itself
    fbx_before, user_demo = _sha256(FBX), _state(ROOT / "demo")
    done = subprocess.run(["python3", "build.py", "demo", "--out", str(folder)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert _sha256(FBX) == fbx_before  # the character's file is only read
    assert _state(ROOT / "demo") == user_demo  # the user's demo/ is left alone
    return folder, done.stdout


def test_demo_writes_the_blend_the_video_the_bvh_and_a_contact_sheet(demo):
    folder, stdout = demo
    for name in ("demo.blend", "demo.mp4", "demo.bvh", "contact_sheet.png"):
        assert (folder / name).stat().st_size > 0
        assert str(folder / name) in stdout  # it says where they are


def test_contact_sheet_shows_one_frame_a_second(demo):
    from ddcccae_core.study import video

    folder, _ = demo
    sheet = video.probe(folder / "contact_sheet.png")["video"]
    # 12 s at one frame a second, four 320-pixel tiles a row: 3 rows of 16:9 tiles.
    assert (sheet["width"], sheet["height"]) == (4 * 320, 3 * 180)


def test_demo_out_refuses_a_file(tmp_path):
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("mine")
    done = subprocess.run(["python3", "build.py", "demo", "--out", str(not_a_folder)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "error:" in done.stdout + done.stderr
    assert not_a_folder.read_text() == "mine"


def test_demo_video_has_h264_and_aac_of_the_speech_length(demo):
    import soundfile as sf

    folder, _ = demo
    speech = sf.info(str(ROOT / "examples" / "speech_librivox_kittens.ogg")).duration  # 12 s
    streams = _streams(folder / "demo.mp4")
    assert streams["video"]["codec_name"] == "h264"
    assert (streams["video"]["width"], streams["video"]["height"]) == (640, 360)
    assert streams["video"]["r_frame_rate"] == "25/1"  # the demo's --fps, not the FBX file's 24
    assert float(streams["video"]["duration"]) == pytest.approx(speech, abs=0.2)
    assert streams["audio"]["codec_name"] == "aac"
    assert float(streams["audio"]["duration"]) == pytest.approx(speech, abs=0.2)


def test_demo_bvh_is_genea_compatible(demo):
    folder, _ = demo
    motion = bvh.read_bvh(folder / "demo.bvh")
    assert motion.fps == 20.0 and motion.names == bvh.trinity_rest().names
    assert motion.n_frames == pytest.approx(12.0 * 20, abs=3)
    pos = bvh.upper_body_positions(motion)
    assert pos.std(axis=0).max() > 0.5  # it moves (cm)


def test_demo_output_is_a_few_progress_lines_and_blenders_messages_go_to_a_log(demo):
    """What a user sees while waiting: a line per stage, none of Blender's per-frame lines,
    the FBX importer's warnings or Mesa's EGL errors (those are in demo.log, which it names)."""
    folder, stdout = demo
    lines = stdout.splitlines()
    # A stage's progress line comes at its start and then at most every 10 s (a slow or busy
    # machine shows more of them): those are counted against the stage's own duration.
    progress = re.compile(r"^(\w[\w ]*?)(?: \d+x\d+ \w+)?: (\d+/\d+ \w+|\s*\d+ %)")
    done = {m.group(1): float(m.group(2)) for m in
            (re.match(r"^(\w[\w ]*?)(?: \d+x\d+ \w+)?: done in ([\d.]+) s", line) for line in lines) if m}
    updates = {}
    for line in lines:
        m = progress.match(line)
        if m:
            updates[m.group(1)] = updates.get(m.group(1), 0) + 1
    for stage, n in updates.items():
        assert stage in done and n <= 2 + done[stage] / 10.0, (stage, n, stdout)
    assert len(lines) - sum(updates.values()) <= 13, stdout
    for noise in ("Video append frame", "User property type", "EGL Error", "%generating"):
        assert noise not in stdout, noise
    assert any(ln.startswith("rendering 640x360 standard: done in") for ln in lines), stdout
    assert f"Blender's messages: {folder / 'demo.log'}" in stdout
    assert "Video append frame" in (folder / "demo.log").read_text()
