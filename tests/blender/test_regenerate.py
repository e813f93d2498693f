"""Regenerate Range on the real GENEA 2020 character: frames A..B of a generated action are
redone with another seed, every key outside stays bit for bit, the joins continue the old
motion, the previous action is kept, one undo step takes it back, and bad ranges are
refused with nothing changed."""

import numpy as np
import pytest

import bpy
from mathutils import Quaternion

from tests.blender.build_options import AUDASPACE
from tests.support import ROOT

SPEECH = ROOT / "tests" / "fixtures" / "speech" / "arctic_a0007.wav"
A, B = 40, 80


@pytest.fixture
def gen(extension):
    return extension.module("addon.generate")


@pytest.fixture
def redo(extension):
    return extension.module("addon.regenerate")


@pytest.fixture
def rig(genea2020_rig, gen):
    scene = bpy.context.scene
    scene.render.fps = 30
    gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(SPEECH),
                          options=gen.GenerateOptions(seed=1), report=lambda *_: None)
    scene.frame_start, scene.frame_end = (int(v) for v in genea2020_rig.animation_data.action.frame_range)
    return genea2020_rig


def keys(compat, obj, action):
    """Every key of every F-curve: (data path, index) -> (co, handles, type, interpolation)."""
    out = {}
    for fc in compat.action_fcurves(action, compat.slot_for(obj, action)):
        pts = fc.keyframe_points
        n = len(pts)
        arrays = []
        for name, width, dtype in (("co", 2, np.float32), ("handle_left", 2, np.float32),
                                   ("handle_right", 2, np.float32), ("type", 1, np.int32),
                                   ("interpolation", 1, np.int32)):
            buf = np.empty(n * width, dtype)
            pts.foreach_get(name, buf)
            arrays.append(buf.reshape(n, width) if width > 1 else buf)
        out[(fc.data_path, fc.array_index)] = arrays
    return out


def outside(arrays, a=A, b=B):
    f = arrays[0][:, 0]
    sel = (f < a) | (f > b)
    return [x[sel] for x in arrays]


def rotation(obj, bone, frame):
    bpy.context.scene.frame_set(frame)
    return obj.pose.bones[bone].rotation_quaternion.copy()


def angle(a, b):
    return float(np.degrees(a.rotation_difference(b).angle))


def test_range_is_redone_and_everything_outside_stays_bit_identical(gen, redo, compat, rig):
    old = rig.animation_data.action
    before = keys(compat, rig, old)
    bones = ["RightForeArm", "LeftArm", "Spine1", "Head"]
    old_rot = {b: [rotation(rig, b, f) for f in range(A - 2, B + 3)] for b in bones}
    reports = []
    job = redo.regenerate_range(bpy.context, armature=rig, frames=(A, B), audio_path=str(SPEECH),
                                options=gen.GenerateOptions(seed=5), report=reports.append)
    new = rig.animation_data.action
    assert new is job.new_action and new is not old and new.name.startswith(old.name)
    assert any(s.action == old for t in rig.animation_data.nla_tracks for s in t.strips)  # kept, as Generate does
    assert any("regenerated frames 40–80" in r for r in reports), reports
    after = keys(compat, rig, new)
    assert after.keys() == before.keys()
    changed = 0
    for path, arrays in before.items():
        for x, y in zip(outside(arrays), outside(after[path])):
            np.testing.assert_array_equal(x, y, err_msg=str(path))  # bit for bit
        f = arrays[0][:, 0]
        inside = (f >= A) & (f <= B)
        changed += int((arrays[0][inside, 1] != after[path][0][inside, 1]).any())
    assert changed > 100  # most of the 180 channels move differently inside A..B
    # the joins: at A and B the old motion itself, one frame in almost (the fade's slope is 0)
    for b in bones:
        new_rot = [rotation(rig, b, f) for f in range(A - 2, B + 3)]
        diffs = [angle(o, n) for o, n in zip(old_rot[b], new_rot)]
        assert max(diffs[:3] + diffs[-3:]) < 1e-3, (b, diffs[:4], diffs[-4:])  # A-2..A, B..B+2
        assert diffs[3] < 1.0 and diffs[-4] < 1.0, b  # A+1, B-1
        if b in ("RightForeArm", "LeftArm"):
            assert max(diffs) > 5.0, b  # and in between, another motion
    assert job.join >= 12  # 0.4 s at 30 fps at least, when the range leaves room


def test_keyed_poses_inside_the_range_are_kept(gen, redo, compat, rig):
    pb = rig.pose.bones["RightArm"]
    bpy.context.scene.frame_set(60)
    pb.rotation_quaternion = Quaternion((0, 0, 1), 0.6)
    pb.keyframe_insert("rotation_quaternion", frame=60)
    path = 'pose.bones["RightArm"].rotation_quaternion'
    for fc in compat.action_fcurves(rig.animation_data.action, compat.active_slot(rig)):
        if fc.data_path == path:
            next(k for k in fc.keyframe_points if k.co[0] == 60).type = 'BREAKDOWN'
    keyed = pb.rotation_quaternion.copy()
    redo.regenerate_range(bpy.context, armature=rig, frames=(A, B), audio_path=str(SPEECH),
                          options=gen.GenerateOptions(seed=6), report=lambda *_: None)
    assert angle(rotation(rig, "RightArm", 60), keyed) < 1e-3
    types = [next(k.type for k in fc.keyframe_points if k.co[0] == 60)
             for fc in compat.action_fcurves(rig.animation_data.action, compat.active_slot(rig))
             if fc.data_path == path]
    assert types == ["BREAKDOWN"] * 4
    others = {k.type for fc in compat.action_fcurves(rig.animation_data.action, compat.active_slot(rig))
              if fc.data_path != path for k in fc.keyframe_points}
    assert others == {"GENERATED"}  # a redo makes no key of its own look like a pose


def test_default_range_is_the_preview_range(redo, rig):
    scene = bpy.context.scene
    action = rig.animation_data.action
    scene.frame_current = 60
    assert redo.default_range(scene, action) == (15, 105)  # 3 s around the current frame
    scene.use_preview_range = True
    scene.frame_preview_start, scene.frame_preview_end = 20, 50
    assert redo.default_range(scene, action) == (20, 50)


def test_one_undo_step_over_the_preview_range(extension, redo, gen, compat, rig):
    """The operator's own undo step (bl_options UNDO) is what Ctrl+Z undoes; the 4.2 wheel
    has no audio, so there the plain function runs and the step is pushed by hand."""
    scene = bpy.context.scene
    scene.use_preview_range = True
    scene.frame_preview_start, scene.frame_preview_end = 30, 70
    name, old = rig.name, rig.animation_data.action.name
    scene.ddcccae.seed = 9
    bpy.ops.ed.undo_push(message="before")
    if AUDASPACE:
        strip = compat.new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
        scene.sequence_editor.active_strip = strip
        bpy.ops.ed.undo_push(message="strip")
        assert bpy.ops.ddcccae.regenerate_range() == {"FINISHED"}
    else:
        bpy.ops.ed.undo_push(message="settings")
        job = redo.regenerate_range(bpy.context, armature=rig, frames=redo.default_range(scene, rig.animation_data.action),
                                    audio_path=str(SPEECH), options=gen.GenerateOptions(seed=9), report=lambda *_: None)
        assert job.frames == (30, 70)
        bpy.ops.ed.undo_push(message="Regenerate Range")
    arm = bpy.data.objects[name]
    assert arm.animation_data.action.name != old
    bpy.ops.ed.undo()
    arm = bpy.data.objects[name]
    assert arm.animation_data.action.name == old
    assert not arm.animation_data.nla_tracks
    assert sorted(a.name for a in bpy.data.actions) == [old]


def test_bad_ranges_are_refused_and_nothing_changes(gen, redo, compat, rig):
    scene = bpy.context.scene
    err = gen.GestureError
    state = lambda: (rig.animation_data.action.name, len(bpy.data.actions),  # noqa: E731
                     len(rig.animation_data.nla_tracks))
    before = state()
    cases = {
        (80, 40): "reversed",
        (40, 41): "at least 3",
        (100, 200): "outside the action",
    }
    for frames, words in cases.items():
        with pytest.raises(err, match=words):
            redo.regenerate_range(bpy.context, armature=rig, frames=frames, audio_path=str(SPEECH),
                                  options=gen.GenerateOptions(seed=2), report=lambda *_: None)
        assert state() == before
    scene.frame_end = 60
    with pytest.raises(err, match="outside the scene"):
        redo.regenerate_range(bpy.context, armature=rig, frames=(40, 80), audio_path=str(SPEECH),
                              options=gen.GenerateOptions(seed=2), report=lambda *_: None)
    assert state() == before
    for text, words in (("", "empty"), ("a-b", "A-B"), ("9-3", "reversed")):
        with pytest.raises(err, match=words):
            redo.parse_frames(text)
    # issue 33: audio other than the take's own (the action records its audio's SHA-256)
    other = ROOT / "tests" / "fixtures" / "speech" / "arctic_a0009.wav"
    assert rig.animation_data.action.get(gen.AUDIO_PROPERTY) == gen.audio_fingerprint(*gen.read_audio_file(str(SPEECH)))
    with pytest.raises(err, match="arctic_a0009.wav' is not the audio action .* was generated from"):
        redo.regenerate_range(bpy.context, armature=rig, frames=(10, 40), audio_path=str(other),
                              options=gen.GenerateOptions(seed=2), report=lambda *_: None)
    assert state() == before
    # an armature whose action is hand-made (no generated keys)
    hand = bpy.data.actions.new("hand-made")
    compat.assign_action(rig, hand)
    with pytest.raises(err, match="Generate Gestures first"):
        redo.regenerate_range(bpy.context, armature=rig, frames=(40, 80), audio_path=str(SPEECH),
                              options=gen.GenerateOptions(seed=2), report=lambda *_: None)
    assert rig.animation_data.action == hand


BATCH = ROOT / "addon" / "batch.py"


def _batch(*args):
    import subprocess
    import sys
    return subprocess.run([sys.executable, str(BATCH), *args], capture_output=True, text=True, timeout=600)


def _dump(compat, path):
    bpy.ops.wm.open_mainfile(filepath=str(path))
    rig = bpy.data.objects["Armature"]
    return rig.animation_data.action.name, keys(compat, rig, rig.animation_data.action)


def test_batch_frames_redoes_a_range_of_a_saved_take(compat, tmp_path):
    """The guide's script: a take, then --frames on it: the keys outside bit for bit, and
    a bad range on the saved take is one line and writes nothing."""
    from tests.support import GENEA2020_FBX
    take, redo = tmp_path / "take.blend", tmp_path / "redo.blend"
    done = _batch("generate", "--audio", str(SPEECH), "--rig", str(GENEA2020_FBX), "--fps", "30",
                  "--out", str(take), "--seed", "1")
    assert done.returncode == 0, done.stderr
    done = _batch("generate", "--blend", str(take), "--rig", "Armature", "--audio", str(SPEECH),
                  "--frames", f"{A}-{B}", "--seed", "7", "--out", str(redo))
    assert done.returncode == 0, done.stderr
    name_before, before = _dump(compat, take)
    name_after, after = _dump(compat, redo)
    assert name_after != name_before
    moved = 0
    for path, arrays in before.items():
        for x, y in zip(outside(arrays), outside(after[path])):
            np.testing.assert_array_equal(x, y)
        moved += int((arrays[0][:, 1] != after[path][0][:, 1]).any())
    assert moved > 100
    for frames, words in (("90-200", "outside the action"), ("50-40", "reversed")):
        bad = tmp_path / "bad.blend"
        done = _batch("generate", "--blend", str(take), "--rig", "Armature", "--audio", str(SPEECH),
                      "--frames", frames, "--out", str(bad))
        assert done.returncode == 2 and not bad.exists(), done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and words in lines[0], lines
    # issue 33: --frames with audio other than the take's own is refused, the take untouched
    other = ROOT / "tests" / "fixtures" / "speech" / "arctic_a0009.wav"
    bad = tmp_path / "bad.blend"
    done = _batch("generate", "--blend", str(take), "--rig", "Armature", "--audio", str(other),
                  "--frames", "10-40", "--out", str(bad))
    assert done.returncode == 2 and not bad.exists(), done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "is not the audio action" in lines[0] and "Generate Gestures again" in lines[0], lines
    name_again, again = _dump(compat, take)
    assert name_again == name_before and again.keys() == before.keys()
    for path, arrays in before.items():
        for x, y in zip(arrays, again[path]):
            np.testing.assert_array_equal(x, y)


def test_a_range_of_a_simplified_action_keeps_every_key_outside(gen, redo, compat, genea2020_rig):
    """Simplified curves have few Bézier keys: the range gets a key per frame, and the keys
    outside keep their values and their handles exactly (Blender recomputes auto handles
    next to new keys; they are put back)."""
    rig = genea2020_rig
    scene = bpy.context.scene
    scene.render.fps = 30
    gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                          options=gen.GenerateOptions(seed=1, simplify=1.0), report=lambda *_: None)
    scene.frame_start, scene.frame_end = (int(v) for v in rig.animation_data.action.frame_range)
    old = rig.animation_data.action
    before = keys(compat, rig, old)
    old_rot = [rotation(rig, "RightForeArm", f) for f in (A - 1, A, B, B + 1)]
    job = redo.regenerate_range(bpy.context, armature=rig, frames=(A, B), audio_path=str(SPEECH),
                                options=gen.GenerateOptions(seed=5), report=lambda *_: None)
    after = keys(compat, rig, job.new_action)
    for path, arrays in before.items():
        for x, y in zip(outside(arrays), outside(after[path])):
            np.testing.assert_array_equal(x, y, err_msg=str(path))
        f = after[path][0][:, 0]
        assert np.array_equal(f[(f >= A) & (f <= B)], np.arange(A, B + 1))  # a key per frame inside
    new_rot = [rotation(rig, "RightForeArm", f) for f in (A - 1, A, B, B + 1)]
    # the frames between the last key before A and A play a Bézier segment that now ends at a
    # new key, so they move a little (0.06° measured), well inside Simplify's 1°
    assert max(angle(a, b) for a, b in zip(old_rot, new_rot)) < 0.5


def test_a_redo_never_overwrites_the_animators_keys(gen, redo, compat, rig):
    """With Keep Keyed Poses off too, the animator's keys inside the range stay as they are."""
    pb = rig.pose.bones["LeftHand"]
    bpy.context.scene.frame_set(55)
    pb.rotation_quaternion = Quaternion((1, 0, 0), 0.7)
    pb.keyframe_insert("rotation_quaternion", frame=55)
    path = 'pose.bones["LeftHand"].rotation_quaternion'
    curves = [fc for fc in compat.action_fcurves(rig.animation_data.action, compat.active_slot(rig))
              if fc.data_path == path]
    for fc in curves:
        next(k for k in fc.keyframe_points if k.co[0] == 55).type = 'KEYFRAME'
    mine = [tuple(next(k.co for k in fc.keyframe_points if k.co[0] == 55)) for fc in curves]
    redo.regenerate_range(bpy.context, armature=rig, frames=(A, B), audio_path=str(SPEECH),
                          options=gen.GenerateOptions(seed=6, keep_poses=False), report=lambda *_: None)
    after = [(tuple(k.co), k.type) for fc in compat.action_fcurves(rig.animation_data.action, compat.active_slot(rig))
             if fc.data_path == path for k in fc.keyframe_points if k.co[0] == 55]
    assert after == [(m, "KEYFRAME") for m in mine]


def test_batch_keeps_the_poses_of_a_saved_take_unless_told_not_to(extension, compat, tmp_path):
    from tests.support import GENEA2020_FBX
    poses = extension.module("addon.poses")
    take, posed = tmp_path / "take.blend", tmp_path / "posed.blend"
    done = _batch("generate", "--audio", str(SPEECH), "--rig", str(GENEA2020_FBX), "--fps", "30",
                  "--out", str(take), "--seed", "1")
    assert done.returncode == 0, done.stderr
    bpy.ops.wm.open_mainfile(filepath=str(take))
    rig = bpy.data.objects["Armature"]
    bpy.context.scene.frame_set(60)
    rig.pose.bones["RightForeArm"].rotation_quaternion = Quaternion((1, 0, 0), 1.3)
    poses.key_pose(rig, ["RightForeArm"], 60, "KEYFRAME")
    keyed = rig.pose.bones["RightForeArm"].rotation_quaternion.copy()
    bpy.ops.wm.save_as_mainfile(filepath=str(posed), copy=True)
    for flag, kept in ((None, True), ("--no-keep-poses", False)):
        out = tmp_path / f"{kept}.blend"
        done = _batch("generate", "--blend", str(posed), "--rig", "Armature", "--audio", str(SPEECH),
                      "--seed", "2", "--out", str(out), *([flag] if flag else []))
        assert done.returncode == 0, done.stderr
        bpy.ops.wm.open_mainfile(filepath=str(out))
        assert (angle(rotation(bpy.data.objects["Armature"], "RightForeArm", 60), keyed) < 1e-3) is kept, flag
