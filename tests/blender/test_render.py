"""Render Preview (addon.render): an MP4 with H.264 video (+ AAC speech) of the right length,
rendered headless with Workbench, leaving the user's scene exactly as it was."""

import bpy
import pytest

from ddcccae_core import video
from tests.blender.build_options import AUDASPACE
from tests.support import FIXTURES

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"  # 4.0 s


@pytest.fixture
def render(extension):
    return extension.module("addon.render")


@pytest.fixture
def rig(genea2020_rig):
    return genea2020_rig


def _settings(scene):
    r = scene.render
    return (r.engine, r.resolution_x, r.resolution_y, r.fps, r.fps_base, r.filepath,
            r.image_settings.file_format, scene.frame_start, scene.frame_end, scene.frame_current,
            scene.camera.name if scene.camera else None, len(scene.objects))


def test_preview_has_video_and_audio_of_the_right_length(render, rig, extension, tmp_path):
    scene = bpy.context.scene
    scene.render.fps = 20
    scene.frame_start, scene.frame_end = 1, 40  # 2 s
    if AUDASPACE:
        extension.module("addon.compat").new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    before = _settings(scene)
    n_scenes, n_objects, n_cameras = len(bpy.data.scenes), len(bpy.data.objects), len(bpy.data.cameras)

    out = render.render_preview(bpy.context, tmp_path / "preview.mp4", armature=rig,
                                resolution=(320, 180), report=lambda *_: None)

    streams = video.probe(out)
    assert streams["video"]["codec_name"] == "h264"
    assert (streams["video"]["width"], streams["video"]["height"]) == (320, 180)
    assert streams["video"]["nb_frames"] == 40
    assert streams["video"]["duration"] == pytest.approx(2.0, abs=0.06)
    assert video.is_complete(out, duration_s=2.0, with_audio=AUDASPACE, fps=20)
    if AUDASPACE:
        assert streams["audio"]["codec_name"] == "aac"
        assert streams["audio"]["duration"] == pytest.approx(2.0, abs=0.1)
    else:  # the 4.2 wheel has no audio system, so there is nothing to mux
        assert "audio" not in streams
    # The user's scene is untouched and nothing made for the render is left behind.
    assert _settings(scene) == before
    assert (len(bpy.data.scenes), len(bpy.data.objects), len(bpy.data.cameras)) == (n_scenes, n_objects, n_cameras)


def test_silent_preview_at_another_frame_rate(render, rig, tmp_path):
    scene = bpy.context.scene
    scene.render.fps = 30
    scene.frame_start, scene.frame_end = 1, 30  # 1 s
    out = render.render_preview(bpy.context, tmp_path / "p.mp4", armature=rig, resolution=(160, 90),
                                fps=15, audio=False, report=lambda *_: None)
    streams = video.probe(out)
    assert "audio" not in streams
    assert streams["video"]["r_frame_rate"] == "15/1"
    assert streams["video"]["duration"] == pytest.approx(1.0, abs=0.1)


def test_bad_options_are_refused_before_rendering(render, rig, tmp_path):
    with pytest.raises(render.RenderError, match="even"):
        render.render_preview(bpy.context, tmp_path / "x.mp4", armature=rig, resolution=(321, 180))
    with pytest.raises(render.RenderError, match="engine"):
        render.render_preview(bpy.context, tmp_path / "x.mp4", armature=rig, engine="POVRAY")
    bpy.ops.wm.read_homefile(use_empty=True)
    with pytest.raises(render.RenderError, match="no armature"):
        render.render_preview(bpy.context, tmp_path / "x.mp4")
    assert not (tmp_path / "x.mp4").exists()
