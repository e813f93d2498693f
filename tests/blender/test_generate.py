"""Generate Gestures end to end in Blender: real speech, the real GENEA 2020 character, the
bundled model, through the installed extension's operator and its plain function."""

import bpy
import numpy as np
import pytest

from tests.blender.build_options import AUDASPACE, needs_audio
from tests.support import FIXTURES, GENEA2020_FBX, batch

SPEECH = FIXTURES / "speech" / "arctic_a0009.wav"  # real speech, 16 kHz
UPPER = {"Spine", "Spine1", "Spine2", "Spine3", "Neck", "Neck1", "Head"}


@pytest.fixture
def gen(extension):
    return extension.module("addon.generate")


@pytest.fixture
def rig(genea2020_rig):
    return genea2020_rig


def _keyed_bones(compat, arm):
    action = arm.animation_data.action
    slot = compat.active_slot(arm)
    names = set()
    for fc in compat.action_fcurves(action, slot):
        names.add(fc.data_path.split('"')[1])
    return action, names, list(compat.action_fcurves(action, slot))


def _scene_state(arm):
    ad = arm.animation_data
    return (ad.action.name if ad and ad.action else None,
            len(ad.nla_tracks) if ad else 0, len(bpy.data.actions),
            [tuple(pb.rotation_quaternion) for pb in arm.pose.bones])


@needs_audio
def test_operator_keys_the_upper_body_from_the_strip(extension, compat, rig):
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24000, 1001.0  # 23.976 fps
    old = bpy.data.actions.new("hand-made")
    rig.animation_data_create()
    compat.assign_action(rig, old)
    strip = compat.new_sound_strip(scene, "hello speech", str(SPEECH), frame_start=30)
    strip.frame_offset_start = 12
    scene.sequence_editor.active_strip = strip
    legs = {pb.name: tuple(pb.rotation_quaternion) for pb in rig.pose.bones if "Leg" in pb.name or "Foot" in pb.name}

    assert bpy.ops.ddcccae.generate_gestures() == {"FINISHED"}

    action, keyed, fcurves = _keyed_bones(compat, rig)
    assert action.name.startswith("hello speech") and action is not old
    assert keyed and all(n in UPPER or n.startswith(("Left", "Right")) for n in keyed)
    assert not any("Leg" in n or "Foot" in n or n == "Hips" for n in keyed)
    assert len(keyed) == 45
    starts = np.array([fc.keyframe_points[0].co[0] for fc in fcurves])
    np.testing.assert_allclose(starts, 42.0)  # the first audible frame: 30 + 12
    audible_s = (strip.frame_final_end - strip.frame_final_start) / (24000 / 1001)
    # The panel simplifies by default (docs/blender.md, "Simplify"): keys at both ends of the
    # audible frames and far fewer than one per frame between.
    ends = np.array([fc.keyframe_points[-1].co[0] for fc in fcurves])
    assert np.abs(ends - (42.0 + audible_s * 24000 / 1001)).max() <= 5  # as the dense keys: 4 + the first
    assert max(len(fc.keyframe_points) for fc in fcurves) < 0.6 * audible_s * 24000 / 1001
    # The previous action is kept in an NLA track, nothing else was touched.
    assert any(s.action == old for t in rig.animation_data.nla_tracks for s in t.strips)
    scene.frame_set(60)
    assert {pb.name: tuple(pb.rotation_quaternion) for pb in rig.pose.bones if pb.name in legs} == legs
    moving = [np.array([pb.rotation_quaternion for pb in rig.pose.bones if pb.name in keyed])]
    scene.frame_set(80)
    moving.append(np.array([pb.rotation_quaternion for pb in rig.pose.bones if pb.name in keyed]))
    assert np.abs(moving[0] - moving[1]).max() > 1e-3  # the motion moves
    assert np.isfinite(moving).all()


def test_function_path_from_an_audio_file(gen, rig, compat):
    """The path scripts and the 4.2 wheel (no audio system) use: an audio file, no strip."""
    scene = bpy.context.scene
    scene.render.fps = 30
    job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                options=gen.GenerateOptions(bones="ARMS", keep_previous="FAKE_USER"),
                                report=lambda *_: None)
    _, keyed, fcurves = _keyed_bones(compat, rig)
    assert keyed and all(n.startswith(("Left", "Right")) for n in keyed)
    pos = job.positions()
    assert pos.shape[1:] == (45, 3) and np.isfinite(pos).all() and pos.std(axis=0).max() > 0
    assert len(fcurves[0].keyframe_points) == pytest.approx(len(pos) * 30 / 20, abs=2)


def _other_state(rig):
    """Everything but the armature's animation: objects and their transforms, the frame."""
    scene = bpy.context.scene
    return (scene.frame_current, scene.frame_start, scene.frame_end,
            sorted((o.name, tuple(round(v, 9) for v in o.matrix_world.col[3])) for o in bpy.data.objects),
            len(bpy.data.meshes), len(bpy.data.materials))


def test_matched_style_keys_the_rig_and_changes_nothing_else(gen, rig, compat):
    """The default style (matched, bundled library) through the plain function: keys on the
    mapped bones in a new action, the previous one in the NLA, nothing else touched; the
    same seed gives the same motion, and it is not the model-only output."""
    scene = bpy.context.scene
    scene.render.fps = 20
    old = bpy.data.actions.new("hand-made")
    rig.animation_data_create()
    compat.assign_action(rig, old)
    others = _other_state(rig)
    legs = {pb.name: tuple(pb.rotation_quaternion) for pb in rig.pose.bones if "Leg" in pb.name}

    assert gen.GenerateOptions().style == "matched"
    job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                options=gen.GenerateOptions(seed=3), report=lambda *_: None)
    action, keyed, fcurves = _keyed_bones(compat, rig)
    assert action is not old and len(keyed) == 45
    assert not any("Leg" in n or "Foot" in n or n == "Hips" for n in keyed)
    assert any(s.action == old for t in rig.animation_data.nla_tracks for s in t.strips)
    assert _other_state(rig) == others
    scene.frame_set(10)
    assert {pb.name: tuple(pb.rotation_quaternion) for pb in rig.pose.bones if pb.name in legs} == legs
    matched = job.positions()
    assert len(fcurves[0].keyframe_points) == len(matched)

    again = gen.GestureJob(bpy.context, armature=rig, audio_path=str(SPEECH),
                           options=gen.GenerateOptions(seed=3), report=lambda *_: None)
    while not again.step():
        pass
    np.testing.assert_array_equal(again.positions(), matched)
    model = gen.GestureJob(bpy.context, armature=rig, audio_path=str(SPEECH),
                           options=gen.GenerateOptions(style="model"), report=lambda *_: None)
    while not model.step():
        pass
    assert model.positions().shape == matched.shape
    assert np.abs(model.positions() - matched).max() > 1.0  # centimetres: a different motion
    # Amplitude scales about the generation's mean pose (the library's for matched).
    half = gen.GestureJob(bpy.context, armature=rig, audio_path=str(SPEECH),
                          options=gen.GenerateOptions(seed=3, amplitude=0.5), report=lambda *_: None)
    while not half.step():
        pass
    mean = half.generation.mean_pose
    np.testing.assert_allclose(half.positions() - mean, 0.5 * (matched - mean), atol=1e-4)


def test_panel_settings_become_the_options(extension, rig):
    props = extension.module("addon.ui.properties").settings(bpy.context.scene)
    operators = extension.module("addon.ui.operators")
    options = operators.options_from_scene(bpy.context)
    assert (options.style, options.library, options.variety) == ("matched", "", 0.5)
    props.style, props.variety, props.seed, props.library_file = 'MODEL', 0.25, 7, "/some/lib.npz"
    options = operators.options_from_scene(bpy.context)
    assert (options.style, options.variety, options.seed, options.library) == ("model", 0.25, 7, "")
    options.check()  # a library chosen in the panel does not stop Model Only
    props.style, props.library_file = 'MATCHED', "//libs/mine.npz"
    assert operators.options_from_scene(bpy.context).library == "//libs/mine.npz"
    assert (options.rest, options.pause_seconds) == (True, pytest.approx(0.7))
    props.rest_in_pauses, props.pause_seconds = False, 2.5
    options = operators.options_from_scene(bpy.context)
    assert (options.rest, options.pause_seconds) == (False, 2.5)
    props.rest_in_pauses, props.pause_seconds = True, 0.7


def test_poll_explains_what_is_missing(extension, rig):
    assert not bpy.ops.ddcccae.generate_gestures.poll()
    bpy.ops.wm.read_homefile(use_empty=True)
    assert not bpy.ops.ddcccae.generate_gestures.poll()


@needs_audio
def test_bad_input_reports_and_changes_nothing(extension, compat, rig, tmp_path):
    scene = bpy.context.scene
    strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    scene.sequence_editor.active_strip = strip
    rig.animation_data_create()
    before = _scene_state(rig)

    strip.mute = True
    with pytest.raises(RuntimeError, match="muted"):
        bpy.ops.ddcccae.generate_gestures()
    strip.mute = False
    assert _scene_state(rig) == before

    prefs = extension.module("addon.ui.preferences").preferences()
    bad_model = tmp_path / "model.json"
    bad_model.write_text("{ not json")
    prefs.model_file = str(bad_model)
    try:
        with pytest.raises(RuntimeError, match="model.json"):
            bpy.ops.ddcccae.generate_gestures()
    finally:
        prefs.model_file = ""
    assert _scene_state(rig) == before

    bpy.ops.object.mode_set(mode="EDIT")
    with pytest.raises(RuntimeError, match="Edit Mode"):
        bpy.ops.ddcccae.generate_gestures()
    bpy.ops.object.mode_set(mode="OBJECT")
    assert _scene_state(rig) == before


class _Event:
    def __init__(self, type_):
        self.type = type_


def _modal_driver(extension, job):
    """The operator's modal code on a stand-in for its instance: Blender's event loop does
    not run in background mode, so the test sends the TIMER / ESC events itself. The jobs
    run in 8-frame chunks (``chunk_frames=8``), so 3 s of speech takes several steps."""
    op = extension.module("addon.ui.operators").DDCCCAE_OT_generate_gestures

    class Driver:
        _timer = None
        _job = job
        _stop, _done, _info, modal = op._stop, op._done, op._info, op.modal
        _status, _cancelled = op._status, op._cancelled

        def __init__(self):
            self.reports = []

        def report(self, kind, message):
            self.reports.append((set(kind), message))

    return Driver()


def test_modal_run_steps_on_timer_events_and_esc_changes_nothing(extension, compat, gen, rig):
    ctx = bpy.context
    ctx.scene.render.fps = 25
    old = bpy.data.actions.new("hand-made")
    rig.animation_data_create()
    compat.assign_action(rig, old)
    before = _scene_state(rig)
    last_motion = extension.module("addon.ui.operators").LAST_MOTION
    previous_motion = last_motion.get(rig.name)
    options = gen.GenerateOptions(keep_previous="NLA")

    job = gen.GestureJob(ctx, armature=rig, audio_path=str(SPEECH), options=options, report=lambda *_: None,
                         chunk_frames=8)
    op = _modal_driver(extension, job)
    assert op.modal(ctx, _Event('MOUSEMOVE')) == {'PASS_THROUGH'}
    assert op.modal(ctx, _Event('TIMER')) == {'RUNNING_MODAL'}
    assert 0 < job.progress < 1
    assert op.modal(ctx, _Event('ESC')) == {'CANCELLED'}
    assert op.reports == [({'WARNING'}, "Generate Gestures cancelled: nothing was changed")]
    assert _scene_state(rig) == before
    assert last_motion.get(rig.name) is previous_motion

    job = gen.GestureJob(ctx, armature=rig, audio_path=str(SPEECH), options=options, report=lambda *_: None,
                         chunk_frames=8)
    op = _modal_driver(extension, job)
    job.report = op._info
    seen, result = [], {'RUNNING_MODAL'}
    while result == {'RUNNING_MODAL'}:
        result = op.modal(ctx, _Event('TIMER'))
        seen.append(job.progress)
    assert result == {'FINISHED'} and len(seen) > 3 and seen == sorted(seen) and seen[-1] == 1.0
    action, keyed, _ = _keyed_bones(compat, rig)
    assert action is not old and len(keyed) == 45
    assert any(s.action == old for t in rig.animation_data.nla_tracks for s in t.strips)
    assert op.reports[-1][0] == {'INFO'} and op.reports[-1][1].startswith("keyed 45 bones")
    np.testing.assert_array_equal(last_motion[rig.name], job.positions())


def test_no_bone_mapped_is_refused(gen):
    arm_data = bpy.data.armatures.new("odd")
    arm = bpy.data.objects.new("odd", arm_data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for i in range(3):
        b = arm_data.edit_bones.new(f"thing{i}")
        b.head, b.tail = (0, 0, i), (0, 0, i + 1)
    bpy.ops.object.mode_set(mode="OBJECT")
    with pytest.raises(gen.BoneMapError):
        gen.generate_gestures(bpy.context, armature=arm, audio_path=str(SPEECH), report=lambda *_: None)
    assert arm.animation_data is None


def test_one_undo_step_removes_the_generation(extension, compat, rig):
    scene = bpy.context.scene
    old = bpy.data.actions.new("hand-made")
    rig.animation_data_create()
    compat.assign_action(rig, old)
    name = rig.name
    bpy.ops.ed.undo_push(message="before")
    # The operator's own undo step (bl_options UNDO) is what Ctrl+Z undoes; a script has no
    # sound strip on the 4.2 wheel, so use the plain function there and push the step by hand.
    if AUDASPACE:
        strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
        scene.sequence_editor.active_strip = strip
        bpy.ops.ed.undo_push(message="strip")
        assert bpy.ops.ddcccae.generate_gestures() == {"FINISHED"}
    else:
        gen = extension.module("addon.generate")
        gen.generate_gestures(bpy.context, armature=bpy.data.objects[name], audio_path=str(SPEECH),
                              report=lambda *_: None)
        bpy.ops.ed.undo_push(message="Generate Gestures")
    arm = bpy.data.objects[name]
    assert arm.animation_data.action.name != "hand-made"
    bpy.ops.ed.undo()
    arm = bpy.data.objects[name]  # undo replaces the data: fetch it again
    assert arm.animation_data.action.name == "hand-made"
    assert not arm.animation_data.nla_tracks
    assert [a.name for a in bpy.data.actions] == ["hand-made"]


def test_batch_failure_is_one_line(tmp_path):
    done = batch("generate", "--audio", tmp_path / "missing.wav", "--rig", GENEA2020_FBX,
                 "--out", tmp_path / "o.blend", timeout=300)
    assert done.returncode == 2  # a mistake in the input
    lines = done.stderr.strip().splitlines()
    assert lines[-1].startswith("error:") and "missing.wav" in lines[-1]
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "o.blend").exists()
