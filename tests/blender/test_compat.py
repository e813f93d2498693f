"""addon/compat.py on the wheel that runs it: each function does the same job on 4.2, 4.5 and 5.0."""

import json
import subprocess

import numpy as np
import pytest
import soundfile

import bpy

from tests.support import FIXTURES

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"


def test_version_facts(compat):
    version = bpy.app.version
    assert compat.SLOTTED_ACTIONS == (version >= (4, 4, 0))
    assert compat.sequencer_collection_names() == (
        ("strips", "strips_all") if version >= (4, 4, 0) else ("sequences", "sequences_all"))
    assert compat.eevee_engine_id() == ("BLENDER_EEVEE" if version >= (5, 0, 0) else "BLENDER_EEVEE_NEXT")
    scene = bpy.context.scene
    scene.render.engine = compat.eevee_engine_id()  # accepted by this Blender
    assert scene.render.engine == compat.eevee_engine_id()


def test_sequencer_strips_top_level_and_inside_metas(compat):
    scene = bpy.context.scene
    assert compat.sequencer_strips(scene) == []  # no sequence editor yet
    top_name, _ = compat.sequencer_collection_names()
    top = getattr(scene.sequence_editor_create(), top_name)
    # Effect strips take frame_end before 5.0 and length in 5.0 (the add-on makes none).
    span = {"length": 24} if bpy.app.version >= (5, 0, 0) else {"frame_end": 25}
    color = top.new_effect("Colour", 'COLOR', 1, 1, **span)
    meta = top.new_meta("Meta", 2, 1)
    inner = getattr(meta, top_name).new_effect("Inner", 'COLOR', 1, 1, **span)
    assert {s.name for s in compat.sequencer_strips(scene)} == {color.name, meta.name}
    assert {s.name for s in compat.sequencer_strips(scene, include_meta_children=True)} == \
        {color.name, meta.name, inner.name}


def test_new_sound_strip_where_blender_has_audio(compat):
    scene = bpy.context.scene
    if not bpy.app.build_options.audaspace:
        # The 4.2 wheel on PyPI is built without Audaspace: sound strips cannot exist there.
        with pytest.raises(RuntimeError, match="Audaspace"):
            compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=10)
        return
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=10)
    assert strip.type == 'SOUND' and strip.frame_start == 10
    assert [s.name for s in compat.sequencer_strips(scene)] == [strip.name]
    fps = scene.render.fps / scene.render.fps_base
    assert strip.frame_final_duration == pytest.approx(soundfile.info(str(SPEECH)).duration * fps, abs=1.0)


def test_actions_through_slots_or_legacy_fcurves(compat):
    obj = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(obj)
    action = bpy.data.actions.new("Move")
    slot = compat.assign_action(obj, action)
    assert (slot is not None) == compat.SLOTTED_ACTIONS
    assert compat.active_slot(obj) == slot
    fcurve = compat.new_fcurve(action, slot, "location", 2, "Object Transforms")
    fcurve.keyframe_points.add(2)
    fcurve.keyframe_points.foreach_set("co", np.array([1, 0.0, 11, 5.0], dtype=np.float32))
    fcurve.update()
    assert compat.action_fcurves(action, slot) == [fcurve]
    assert fcurve.group.name == "Object Transforms"
    bpy.context.scene.frame_set(11)
    assert obj.location.z == pytest.approx(5.0)

    track = compat.push_action_to_nla(obj, track_name="Base")
    assert obj.animation_data.action is None
    assert track.name == "Base" and track.strips[0].action == action
    if slot is not None:
        assert track.strips[0].action_slot == slot
    bpy.context.scene.frame_set(1)
    bpy.context.scene.frame_set(11)
    assert obj.location.z == pytest.approx(5.0)  # still playing, from the NLA
    assert compat.push_action_to_nla(obj) is None  # nothing left to push


def test_ffmpeg_output_renders_an_h264_mp4(compat, tmp_path):
    scene = bpy.context.scene
    compat.set_ffmpeg_output(scene)
    assert scene.render.image_settings.file_format == 'FFMPEG'
    assert (scene.render.ffmpeg.format, scene.render.ffmpeg.codec, scene.render.ffmpeg.audio_codec) == \
        ('MPEG4', 'H264', 'AAC')
    scene.render.engine = 'BLENDER_WORKBENCH'
    scene.render.resolution_x, scene.render.resolution_y = 64, 36
    scene.frame_start, scene.frame_end = 1, 3
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.render.filepath = str(tmp_path / "clip")
    bpy.ops.render.render(animation=True)
    video = next(tmp_path.glob("clip*.mp4"))
    probe = subprocess.run(["ffprobe", "-v", "error", "-show_streams", "-of", "json", str(video)],
                           capture_output=True, text=True, check=True)
    streams = json.loads(probe.stdout)["streams"]
    assert [s["codec_name"] for s in streams if s["codec_type"] == "video"] == ["h264"]


def test_assign_action_picks_the_slot_named_after_the_object(compat):
    obj = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(obj)
    action = bpy.data.actions.new("Shared")
    if not compat.SLOTTED_ACTIONS:
        assert compat.assign_action(obj, action) is None and obj.animation_data.action == action
        return
    action.slots.new(id_type='OBJECT', name="Other")
    own = action.slots.new(id_type='OBJECT', name="Empty")
    assert compat.assign_action(obj, action) == own
    assert obj.animation_data.action_slot == own


def _anonymous_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("RssAnon")) / 1024


def test_save_copy_writes_the_keys_without_evaluating_them(compat, extension, genea2020_rig, tmp_path):
    """A long take saved as bpy.ops saves it would first be evaluated, and the evaluated scene
    holds a copy of every key (about 60 bytes a key on 4.2, 4.5 and 5.0: 2.7 GB for 3 h).
    save_copy writes the same file without it."""
    keyframes, rig = extension.module("addon.keyframes"), genea2020_rig
    bones = [b.name for b in rig.pose.bones][:45]
    for name in bones:
        rig.pose.bones[name].rotation_mode = 'QUATERNION'
    bpy.context.view_layer.update()
    frames = 20_000
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(frames, len(bones), 4))
    quats /= np.linalg.norm(quats, axis=2, keepdims=True)
    keyframes.write_rotation_keys(rig, "long take", bones, np.arange(1.0, frames + 1), quats)
    del quats
    keys_mb = frames * len(bones) * 4 * 60 / 2 ** 20  # what an evaluated copy would take: 206 MB
    before = _anonymous_mb()
    path = tmp_path / "take.blend"
    compat.save_copy(str(path))
    grown = _anonymous_mb() - before
    assert grown < 0.25 * keys_mb, f"saving grew the process by {grown:.0f} MB ({keys_mb:.0f} MB of keys)"
    # The control: evaluating the scene, as bpy.ops does around every operator, makes the copy
    # this test would see if save_copy evaluated.
    bpy.context.view_layer.update()
    assert _anonymous_mb() - before > 0.5 * keys_mb
    assert bpy.data.filepath == ""  # a copy: the open file keeps its (lack of a) name
    name = rig.name
    bpy.ops.wm.open_mainfile(filepath=str(path))
    rig = bpy.data.objects[name]
    action = rig.animation_data.action
    assert action.name == "long take"
    curves = compat.action_fcurves(action, compat.active_slot(rig))
    assert len(curves) == 4 * len(bones)
    assert all(len(fc.keyframe_points) == frames for fc in curves)
