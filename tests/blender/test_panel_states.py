"""Bad states of the Gestures panel: each greys Generate Gestures with one clear reason (the
button's tooltip, poll_message_set) that the panel also prints under the button; nothing is
changed. Generate clicked while a run goes on is refused; a run ended by Blender (a file
opened, Blender quitting) has written nothing."""

import shutil
import types

import bpy
import pytest

from tests.blender.build_options import needs_audio
from tests.blender.test_panels import Layout, cut_texts
from tests.support import FIXTURES

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"


@pytest.fixture
def ui(extension):
    return types.SimpleNamespace(panels=extension.module("addon.ui.panels"),
                                 readiness=extension.module("addon.ui.readiness"),
                                 operators=extension.module("addon.ui.operators"))


def refused(ui, expected: str) -> str:
    """Generate's poll is False; its reason contains ``expected``, shows in the panel, uncut."""
    assert not bpy.ops.ddcccae.generate_gestures.poll()
    assert not bpy.ops.ddcccae.regenerate_range.poll()
    reason = ui.readiness.generate_problem(bpy.context)
    assert reason is not None and expected in reason, reason
    with pytest.raises(RuntimeError, match="poll"):
        bpy.ops.ddcccae.generate_gestures()
    log = []
    ui.panels.DDCCCAE_PT_gestures_view3d.draw(type("P", (), {"layout": Layout(log)})(), bpy.context)
    shown = " ".join(x for k, x in log if k == "label")
    assert "".join(reason.split()) in "".join(shown.split())  # wrapped over several lines
    assert cut_texts(ui.panels.DDCCCAE_PT_gestures_view3d) == []
    return reason


def test_no_strip(ui, genea2020_rig):
    refused(ui, "No sound strip: add one in the Video Sequencer")


def test_active_object_not_an_armature(ui, genea2020_rig):
    mesh = bpy.data.objects.new("Cube", bpy.data.meshes.new("Cube"))
    bpy.context.scene.collection.objects.link(mesh)
    bpy.context.view_layer.objects.active = mesh
    _with_strip_if_possible()
    assert "'Cube' is a mesh, not an armature" in ui.readiness.armature_problem(bpy.context)
    # The panel's Armature field chooses the rig whatever is active.
    bpy.context.scene.ddcccae.armature = genea2020_rig
    assert ui.readiness.armature_problem(bpy.context) is None


def test_rig_with_no_mappable_bones(ui):
    data = bpy.data.armatures.new("odd")
    arm = bpy.data.objects.new("odd", data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    b = data.edit_bones.new("thing")
    b.head, b.tail = (0, 0, 0), (0, 0, 1)
    bpy.ops.object.mode_set(mode="OBJECT")
    assert ui.readiness.armature_problem(bpy.context).startswith("No bone map for 'odd': ")


def test_a_second_generate_while_one_runs_is_refused(ui, genea2020_rig):
    ui.readiness.RUNNING["job"] = object()
    try:
        refused(ui, "Generate is running")
        assert not bpy.ops.ddcccae.generate_scene.poll()
    finally:
        ui.readiness.RUNNING["job"] = None
    # The modal run frees the slot however it ends: Esc, an error, the end, or Blender
    # ending it (cancel: a file opened, the window closed, Blender quitting).
    fake = type("Run", (ui.operators.ModalJobOperator,), {})()
    fake._job = ui.readiness.RUNNING["job"] = object()
    fake.cancel(bpy.context)
    assert ui.readiness.RUNNING["job"] is None
    # Only the run that marked the slot frees it (a library build's end leaves a Generate marked).
    other = object()
    ui.readiness.RUNNING["job"] = other
    try:
        fake.cancel(bpy.context)
        assert ui.readiness.RUNNING["job"] is other
    finally:
        ui.readiness.RUNNING["job"] = None


def _with_strip_if_possible():
    from tests.blender.build_options import AUDASPACE

    if AUDASPACE:
        scene = bpy.context.scene
        editor = scene.sequence_editor or scene.sequence_editor_create()
        strips = editor.strips if hasattr(editor, "strips") else editor.sequences
        strips.new_sound("speech", str(SPEECH), 1, 1)


@needs_audio
def test_muted_missing_two_and_named_strips(ui, compat, genea2020_rig, tmp_path):
    scene = bpy.context.scene
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    scene.sequence_editor.active_strip = strip
    assert ui.readiness.generate_problem(bpy.context) is None and bpy.ops.ddcccae.generate_gestures.poll()
    strip.mute = True
    refused(ui, "Sound strip 'speech' is muted: unmute it")
    strip.mute = False
    scene.sequence_editor.channels[strip.channel].mute = True  # a muted channel plays nothing either
    refused(ui, "Channel 1 of sound strip 'speech' is muted")
    scene.sequence_editor.channels[strip.channel].mute = False

    compat.new_sound_strip(scene, "other", str(SPEECH), channel=2, frame_start=1)
    scene.sequence_editor.active_strip = None
    refused(ui, "2 sound strips and none active")
    scene.ddcccae.sound_strip = "gone"
    refused(ui, "No sound strip named 'gone'")
    scene.ddcccae.sound_strip = "other"
    assert ui.readiness.generate_problem(bpy.context) is None

    lost = tmp_path / "lost.wav"
    shutil.copy(SPEECH, lost)
    missing = compat.new_sound_strip(scene, "lost", str(lost), channel=3, frame_start=1)
    lost.unlink()
    scene.sequence_editor.active_strip = missing
    refused(ui, "The file of sound strip 'lost' is missing: lost.wav")
    missing.sound.filepath = str(SPEECH)
    missing.sound.pack()  # a packed sound needs no file
    missing.sound.filepath = str(lost)
    assert ui.readiness.generate_problem(bpy.context) is None


@needs_audio
def test_a_run_ended_before_its_end_writes_nothing(extension, compat, genea2020_rig):
    gen = extension.module("addon.generate")
    scene = bpy.context.scene
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    actions = set(bpy.data.actions)
    job = gen.GestureJob(bpy.context, armature=genea2020_rig, strip=strip,
                         options=gen.GenerateOptions(), report=lambda *_: None, chunk_frames=16)
    assert not job.step()  # mid-run: Blender quits or opens a file here
    del job
    assert set(bpy.data.actions) == actions and genea2020_rig.animation_data is None
