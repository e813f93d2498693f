"""Gestures ▸ Scene in Blender: two real characters (the GENEA 2020 character imported twice),
two real recordings taking turns on two sound strips, the bundled model and library, through
the installed extension's operators (Fill, Generate All) and their modal code.

The 4.2 wheel cannot hold sound strips (``needs_audio``); the tests without strips (options
of a row, a scene from audio files cancelled or refused, the panel) run on every tier.
"""

import bpy
import numpy as np
import pytest

from tests.blender.build_options import needs_audio
from tests.support import FIXTURES, GENEA2020_FBX

FIRST = FIXTURES / "speech" / "arctic_a0007.wav"  # 4.0 s
SECOND = FIXTURES / "speech" / "arctic_a0009.wav"  # 3.1 s
FPS = 25
SECOND_START = 111  # the first voice is heard on frames 1-100: a pause, then the second


@pytest.fixture
def ui(extension):
    return extension.module("addon.ui.scene_ui")


@pytest.fixture
def scn(extension):
    return extension.module("addon.scene")


def _characters(names=("Anna", "Bob")):
    """The GENEA 2020 character imported once per name; its armatures, renamed, in order."""
    arms = []
    for i, name in enumerate(names):
        before = set(bpy.data.objects)
        bpy.ops.import_scene.fbx(filepath=str(GENEA2020_FBX))
        arm = next(o for o in set(bpy.data.objects) - before if o.type == 'ARMATURE')
        arm.name = name
        arm.location.x = 1.5 * i
        arms.append(arm)
    return arms


def _strips(compat, names=("Anna", "Bob"), channels=(1, 2)):
    """The two voices taking turns: ``names[0]`` speaks frames 1-100, ``names[1]`` from
    SECOND_START on, at 25 fps."""
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    a = compat.new_sound_strip(scene, names[0], str(FIRST), channel=channels[0], frame_start=1)
    b = compat.new_sound_strip(scene, names[1], str(SECOND), channel=channels[1], frame_start=SECOND_START)
    return a, b


def _hand_made(compat, arm):
    """A hand-made action with keys on the right arm, assigned to ``arm``."""
    action = bpy.data.actions.new(f"{arm.name} hand-made")
    arm.animation_data_create()
    compat.assign_action(arm, action)
    pb = arm.pose.bones["RightArm"]
    pb.rotation_mode = 'QUATERNION'
    for frame, angle in ((1, 0.0), (20, 0.4)):
        pb.rotation_quaternion = (np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2))
        pb.keyframe_insert("rotation_quaternion", frame=frame)
    pb.rotation_quaternion = (1, 0, 0, 0)
    return action


def _state(compat, arm):
    """Everything generation may change on ``arm``: its action, slot, every F-curve's keys,
    its NLA tracks and strips, and the pose."""
    ad = arm.animation_data
    if ad is None:
        return None
    curves = []
    if ad.action is not None:
        for fc in compat.action_fcurves(ad.action, compat.active_slot(arm)):
            co = np.zeros(2 * len(fc.keyframe_points))
            fc.keyframe_points.foreach_get("co", co)
            curves.append((fc.data_path, fc.array_index, tuple(np.round(co, 6))))
    slot = compat.active_slot(arm)
    return (ad.action.name if ad.action else None, slot.name_display if slot is not None else None,
            sorted(curves), [(t.name, [(s.name, s.action.name if s.action else None) for s in t.strips])
                             for t in ad.nla_tracks],
            [tuple(np.round(pb.rotation_quaternion, 6)) for pb in arm.pose.bones])


def _everything(compat, names):
    return ([_state(compat, bpy.data.objects[n]) for n in names],
            sorted((a.name, a.use_fake_user) for a in bpy.data.actions))


def _rows(names_and_strips):
    """Set the scene's rows by hand: [(strip name, armature)]."""
    props = bpy.context.scene.ddcccae
    props.scene_pairs.clear()
    for strip, arm in names_and_strips:
        row = props.scene_pairs.add()
        row.sound_strip, row.armature = strip, arm


def _hand_speed(arm, frames):
    """Speed (scene units per frame) of the right and left hands' heads in world space at
    each step of ``frames``, from the evaluated armature (the keys as Blender plays them)."""
    scene = bpy.context.scene
    pos = []
    for f in frames:
        scene.frame_set(int(f))
        pos.append([np.array(arm.matrix_world @ arm.pose.bones[b].head) for b in ("RightHand", "LeftHand")])
    pos = np.array(pos)
    return np.linalg.norm(np.diff(pos, axis=0), axis=2).max(axis=1)


# --------------------------------------------------------------------------------------------
# Fill


@needs_audio
def test_fill_pairs_by_name_then_by_name_inside_the_strip_name(ui, compat):
    anna, bob = _characters(("Anna", "Bob.001"))
    _strips(compat, names=("bob", "anna_take3"))
    assert bpy.ops.ddcccae.scene_fill() == {'FINISHED'}
    rows = [(r.sound_strip, r.armature.name) for r in bpy.context.scene.ddcccae.scene_pairs]
    assert rows == [("bob", "Bob.001"), ("anna_take3", "Anna")]


@needs_audio
def test_fill_pairs_by_channel_keeps_a_rows_own_options_and_leaves_muted_strips_out(ui, compat):
    arms = _characters(("Left", "Right"))
    a, b = _strips(compat, names=("speech one", "speech two"), channels=(3, 2))
    assert bpy.ops.ddcccae.scene_fill() == {'FINISHED'}
    props = bpy.context.scene.ddcccae
    in_layer = [o.name for o in bpy.context.view_layer.objects if o.type == 'ARMATURE']
    assert sorted(in_layer) == ["Left", "Right"]
    # Channel 2 ("speech two") first, against the view layer's first armature.
    assert [(r.sound_strip, r.armature.name) for r in props.scene_pairs] == \
        [("speech two", in_layer[0]), ("speech one", in_layer[1])]

    row = props.scene_pairs[1]
    props.amplitude = 0.8
    row.use_amplitude = True  # starts from the scene's value
    assert row.amplitude == pytest.approx(0.8)
    row.amplitude = 0.3
    assert bpy.ops.ddcccae.scene_fill() == {'FINISHED'}  # refresh: the row keeps its own value
    row = next(r for r in props.scene_pairs if r.armature.name == in_layer[1])
    assert row.use_amplitude and row.amplitude == pytest.approx(0.3)

    a.mute = True
    assert bpy.ops.ddcccae.scene_fill() == {'FINISHED'}
    assert [r.sound_strip for r in props.scene_pairs] == ["speech two"]
    b.mute = True  # nothing left to pair: the rows stay as they were
    assert bpy.ops.ddcccae.scene_fill() == {'CANCELLED'}
    assert [r.sound_strip for r in props.scene_pairs] == ["speech two"]
    assert all(o.animation_data is None for o in arms)


# --------------------------------------------------------------------------------------------
# Generate All


@needs_audio
def test_generate_all_keys_each_character_from_its_strip_over_the_whole_scene(extension, ui, compat):
    anna, bob = _characters()
    strip_a, strip_b = _strips(compat)
    old = _hand_made(compat, anna)
    assert bpy.ops.ddcccae.scene_fill() == {'FINISHED'}
    rows = [(r.sound_strip, r.armature.name) for r in bpy.context.scene.ddcccae.scene_pairs]
    assert rows == [("Anna", "Anna"), ("Bob", "Bob")]

    assert bpy.ops.ddcccae.generate_scene() == {'FINISHED'}

    first, end = strip_a.frame_final_start, strip_b.frame_final_end
    for arm, strip in ((anna, strip_a), (bob, strip_b)):
        action = arm.animation_data.action
        assert action.name == strip.name
        fcurves = compat.action_fcurves(action, compat.active_slot(arm))
        assert len({fc.data_path for fc in fcurves}) == 45
        starts = [fc.keyframe_points[0].co[0] for fc in fcurves]
        ends = [fc.keyframe_points[-1].co[0] for fc in fcurves]
        # Every character covers the whole scene, also where only the other one speaks (the
        # speech features' last partial window is dropped, as in a single generation: < 4 frames).
        assert min(starts) == pytest.approx(first, abs=0.5) and end - 1 - 4 < max(ends) <= end - 1
    # The previous action is kept as the single-character path keeps it: in an NLA track.
    assert any(s.action == old for t in anna.animation_data.nla_tracks for s in t.strips)
    assert old.name in bpy.data.actions

    # Each rests while the other speaks: its hands move much less than while it speaks
    # (the first 0.6 s after each change left out: the blend into and out of rest).
    lag = int(0.6 * FPS)
    a_talks = range(int(first) + lag, int(strip_a.frame_final_end))
    b_talks = range(int(strip_b.frame_final_start) + lag, int(end))
    for arm, own, other in ((anna, a_talks, b_talks), (bob, b_talks, a_talks)):
        speaking = _hand_speed(arm, own).mean()
        listening = _hand_speed(arm, other).mean()
        assert listening > 0  # at rest, not frozen: the library's idle motion
        assert listening <= 0.3 * speaking, (arm.name, listening, speaking)  # measured 0.04-0.06
    # Export BVH has each character's motion.
    motion = extension.module("addon.ui.operators").LAST_MOTION
    assert motion["Anna"].shape[1:] == (45, 3) and len(motion["Anna"]) == len(motion["Bob"])


class _Event:
    def __init__(self, type_):
        self.type = type_


def _modal_driver(ui, job):
    """The operator's modal code on a stand-in for its instance (no event loop in background
    mode: the test sends TIMER / ESC itself)."""
    op = ui.DDCCCAE_OT_generate_scene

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


@needs_audio
def test_esc_cancels_every_character_and_a_modal_run_keys_them_all(ui, scn, compat):
    anna, bob = _characters()
    _strips(compat)
    _hand_made(compat, anna)
    assert bpy.ops.ddcccae.scene_fill() == {'FINISHED'}
    ctx = bpy.context
    before = _everything(compat, ["Anna", "Bob"])

    job = scn.SceneJob(ctx, ui.pairs_from_rows(ctx), report=lambda *_: None, chunk_frames=8)
    op = _modal_driver(ui, job)
    assert op.modal(ctx, _Event('MOUSEMOVE')) == {'PASS_THROUGH'}
    for _ in range(3):
        assert op.modal(ctx, _Event('TIMER')) == {'RUNNING_MODAL'}
    assert 0 < job.progress < 1
    assert op.modal(ctx, _Event('ESC')) == {'CANCELLED'}
    assert op.reports == [({'WARNING'}, "Generate All cancelled: no armature was changed")]
    assert _everything(compat, ["Anna", "Bob"]) == before

    job = scn.SceneJob(ctx, ui.pairs_from_rows(ctx), report=lambda *_: None, chunk_frames=64)
    op = _modal_driver(ui, job)
    job.report = op._info
    for j in job.jobs:
        j.report = op._info
    seen, result = [], {'RUNNING_MODAL'}
    while result == {'RUNNING_MODAL'}:
        result = op.modal(ctx, _Event('TIMER'))
        seen.append(job.progress)
    assert result == {'FINISHED'}
    assert len(seen) > 3 and seen == sorted(seen) and seen[-1] == 1.0  # one progress for all
    assert (anna.animation_data.action.name, bob.animation_data.action.name) == ("Anna", "Bob")
    assert op.reports[-1][0] == {'INFO'} and op.reports[-1][1].startswith("Scene: keyed 2 characters")


@needs_audio
def test_one_undo_step_restores_both_armatures_exactly(ui, compat):
    _characters()
    _strips(compat)
    for name in ("Anna", "Bob"):
        _hand_made(compat, bpy.data.objects[name])
    assert bpy.ops.ddcccae.scene_fill() == {'FINISHED'}
    bpy.ops.ed.undo_push(message="before Generate All")
    before = _everything(compat, ["Anna", "Bob"])

    # Its own undo step (bl_options UNDO), as from a button: an operator called from Python
    # pushes one only when asked to (the ``undo`` argument).
    assert bpy.ops.ddcccae.generate_scene('EXEC_DEFAULT', True) == {'FINISHED'}
    after = _everything(compat, ["Anna", "Bob"])
    assert [s[0] for s in after[0]] == ["Anna", "Bob"]

    assert bpy.ops.ed.undo() == {'FINISHED'}
    # Undo replaces the data (Python references become invalid): look everything up again.
    assert _everything(compat, ["Anna", "Bob"]) == before
    # Exactly one step: the rows (made before the push) are still there.
    assert [r.sound_strip for r in bpy.context.scene.ddcccae.scene_pairs] == ["Anna", "Bob"]


@needs_audio
def test_a_strip_whose_file_is_missing_changes_no_armature_and_names_the_row(ui, compat, tmp_path):
    _characters()
    copy = tmp_path / "bob.wav"
    copy.write_bytes(SECOND.read_bytes())
    scene = bpy.context.scene
    scene.render.fps = FPS
    compat.new_sound_strip(scene, "Anna", str(FIRST), channel=1, frame_start=1)
    compat.new_sound_strip(scene, "Bob", str(copy), channel=2, frame_start=SECOND_START)
    copy.unlink()
    _hand_made(compat, bpy.data.objects["Anna"])
    assert bpy.ops.ddcccae.scene_fill() == {'FINISHED'}
    before = _everything(compat, ["Anna", "Bob"])
    with pytest.raises(RuntimeError, match=r"row 2 \('Bob' -> 'Bob'\): the file of sound .* is missing"):
        bpy.ops.ddcccae.generate_scene()
    assert _everything(compat, ["Anna", "Bob"]) == before


@needs_audio
def test_an_armature_without_a_bone_map_or_in_two_rows_or_a_strip_without_sound_is_refused(ui, compat):
    anna, bob = _characters()
    strip_a, strip_b = _strips(compat)
    data = bpy.data.armatures.new("odd")
    odd = bpy.data.objects.new("odd", data)
    bpy.context.scene.collection.objects.link(odd)
    bpy.context.view_layer.objects.active = odd
    bpy.ops.object.mode_set(mode="EDIT")
    bone = data.edit_bones.new("thing")
    bone.head, bone.tail = (0, 0, 0), (0, 0, 1)
    bpy.ops.object.mode_set(mode="OBJECT")
    _hand_made(compat, anna)
    names = ["Anna", "Bob", "odd"]
    before = _everything(compat, names)

    _rows([("Anna", anna), ("Bob", odd)])
    with pytest.raises(RuntimeError, match=r"row 2 \('Bob' -> 'odd'\): .*(no|none).*"):
        bpy.ops.ddcccae.generate_scene()
    assert _everything(compat, names) == before

    _rows([("Anna", anna), ("Bob", anna)])
    with pytest.raises(RuntimeError, match=r"row 2 \('Bob' -> 'Anna'\): armature 'Anna' is also in row 1"):
        bpy.ops.ddcccae.generate_scene()
    assert _everything(compat, names) == before

    _rows([("Anna", anna), ("no such strip", bob)])
    with pytest.raises(RuntimeError, match=r"row 2 .*no strip named 'no such strip'"):
        bpy.ops.ddcccae.generate_scene()
    _rows([("Anna", anna), ("", bob)])
    with pytest.raises(RuntimeError, match=r"row 2 .*no sound strip"):
        bpy.ops.ddcccae.generate_scene()

    bpy.data.sounds.remove(strip_b.sound)  # the strip stays, without its sound
    _rows([("Anna", anna), ("Bob", bob)])
    with pytest.raises(RuntimeError, match=r"row 2 \('Bob' -> 'Bob'\): sound strip 'Bob' has no sound"):
        bpy.ops.ddcccae.generate_scene()
    assert _everything(compat, names) == before


# --------------------------------------------------------------------------------------------
# Without sound strips (every tier, the 4.2 wheel included)


def test_rows_take_the_scenes_settings_unless_they_set_their_own(extension, ui):
    anna, bob = _characters()
    props = bpy.context.scene.ddcccae
    props.style, props.variety, props.amplitude, props.seed = 'MODEL', 0.2, 0.9, 5
    props.use_start_frame = True  # a scene keeps every voice at its strip
    _rows([("", anna), ("", bob)])
    row = props.scene_pairs[1]
    row.use_style = True
    row.style = 'MATCHED'
    row.use_library = True
    row.library_file = "//mine.npz"
    row.use_variety, row.use_amplitude, row.use_seed = True, True, True
    assert (row.variety, row.amplitude, row.seed) == (pytest.approx(0.2), pytest.approx(0.9), 5)
    row.variety, row.amplitude, row.seed = 0.7, 1.4, 11
    base = extension.module("addon.ui.operators").options_from_scene(bpy.context)
    a, b = (ui.row_options(base, props, r) for r in props.scene_pairs)
    assert (a.style, a.library, a.variety, a.amplitude, a.seed, a.start_frame) == \
        ("model", "", pytest.approx(0.2), pytest.approx(0.9), 5, None)
    assert (b.style, b.library, b.variety, b.amplitude, b.seed, b.start_frame) == \
        ("matched", "//mine.npz", pytest.approx(0.7), pytest.approx(1.4), 11, None)
    assert a.rest and b.rest  # rest in pauses: the panel's default
    a.check(), b.check()
    props.use_start_frame = False


def test_generate_all_needs_rows(ui):
    assert not bpy.ops.ddcccae.generate_scene.poll()
    bpy.context.scene.ddcccae.scene_pairs.add()
    assert bpy.ops.ddcccae.generate_scene.poll()
    with pytest.raises(RuntimeError, match=r"row 1 \('no strip' -> 'no armature'\): no armature"):
        bpy.ops.ddcccae.generate_scene()
    gone = bpy.data.objects.new("gone", bpy.data.armatures.new("gone"))  # never in the scene
    bpy.context.scene.ddcccae.scene_pairs[0].armature = gone
    with pytest.raises(RuntimeError, match=r"row 1 \('no strip' -> 'gone'\): armature 'gone' is not in this scene"):
        bpy.ops.ddcccae.generate_scene()


def test_a_scene_from_files_not_finished_or_refused_changes_nothing(scn, compat, extension):
    """The SceneJob the operator runs, on audio files (no strips): stepped and dropped (what
    ESC does), and one pair without a bone map; neither armature changes."""
    anna, bob = _characters()
    _hand_made(compat, anna)
    gen = extension.module("addon.generate")
    ctx = bpy.context
    ctx.scene.render.fps = FPS
    before = _everything(compat, ["Anna", "Bob"])
    pairs = [scn.Pair(armature=anna, options=gen.GenerateOptions(), audio_path=str(FIRST)),
             scn.Pair(armature=bob, options=gen.GenerateOptions(), audio_path=str(SECOND))]
    job = scn.SceneJob(ctx, pairs, report=lambda *_: None, chunk_frames=8)
    for _ in range(4):
        job.step()
    assert 0 < job.progress < 1
    del job
    assert _everything(compat, ["Anna", "Bob"]) == before

    data = bpy.data.armatures.new("odd")
    odd = bpy.data.objects.new("odd", data)
    ctx.scene.collection.objects.link(odd)
    ctx.view_layer.objects.active = odd
    bpy.ops.object.mode_set(mode="EDIT")
    data.edit_bones.new("thing").tail = (0, 0, 1)
    bpy.ops.object.mode_set(mode="OBJECT")
    pairs[1] = scn.Pair(armature=odd, options=gen.GenerateOptions(), audio_path=str(SECOND))
    with pytest.raises(gen.BoneMapError, match=r"pair 2 \(.*arctic_a0009.wav' -> 'odd'\)"):
        scn.SceneJob(ctx, pairs, report=lambda *_: None)
    assert _everything(compat, ["Anna", "Bob"]) == before and odd.animation_data is None


def test_a_failure_while_keying_one_character_keys_neither(scn, compat, extension):
    """Every character is retargeted and its keys checked before any is written: a bone of
    the second renamed after the checks (its keys would fail) leaves both as they were."""
    anna, bob = _characters()
    _hand_made(compat, anna)
    gen = extension.module("addon.generate")
    ctx = bpy.context
    ctx.scene.render.fps = FPS
    pairs = [scn.Pair(armature=anna, options=gen.GenerateOptions(), audio_path=str(FIRST)),
             scn.Pair(armature=bob, options=gen.GenerateOptions(), audio_path=str(SECOND))]
    job = scn.SceneJob(ctx, pairs, report=lambda *_: None)
    while not job.step():
        pass
    bob.data.bones["RightHand"].name = "RightHand renamed"
    before = _everything(compat, ["Anna", "Bob"])
    with pytest.raises(gen.BoneMapError, match=r"pair 2 \(.*-> 'Bob'\): armature 'Bob' has no bone.*RightHand"):
        job.finish()
    assert _everything(compat, ["Anna", "Bob"]) == before
