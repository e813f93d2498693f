"""Keep Keyed Poses on the real GENEA 2020 character: an animator keys poses on top of a
generated action, generates again, and the motion passes through them (exactly at the keys,
through a hold), leads in and out within the capture's speeds, leaves unmapped bones' keys
as they are, and says what it did not keep."""

import numpy as np
import pytest

import bpy
from mathutils import Euler, Quaternion

from tests.support import ROOT

SPEECH = ROOT / "tests" / "fixtures" / "speech" / "arctic_a0007.wav"


@pytest.fixture
def gen(extension):
    return extension.module("addon.generate")


@pytest.fixture
def rig(genea2020_rig):
    bpy.context.scene.render.fps = 30
    return genea2020_rig


def _generate(gen, rig, reports=None, **options):
    out = [] if reports is None else reports
    return gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                 options=gen.GenerateOptions(**options), report=out.append)


def _fcurves(compat, rig, bone, prop):
    path = f'pose.bones["{bone}"].{prop}'
    return sorted((fc for fc in compat.action_fcurves(rig.animation_data.action, compat.active_slot(rig))
                   if fc.data_path == path), key=lambda fc: fc.array_index)


def key_pose(compat, rig, bone, frame, rotation, keytype="KEYFRAME"):
    """What an animator does: pose the bone at a frame, key it (I), and, as Blender keeps the
    type of a key it replaces, give the key its type (Dope Sheet > Keyframe Type)."""
    pb = rig.pose.bones[bone]
    bpy.context.scene.frame_set(frame)
    prop = "rotation_quaternion" if pb.rotation_mode == 'QUATERNION' else "rotation_euler"
    setattr(pb, prop, rotation)
    pb.keyframe_insert(prop, frame=frame)
    for fc in _fcurves(compat, rig, bone, prop):
        for k in fc.keyframe_points:
            if k.co[0] == frame:
                k.type = keytype
    return tuple(getattr(pb, prop))


def angle_deg(a, b):
    return float(np.degrees(Quaternion(a).rotation_difference(Quaternion(b)).angle))


def rotation_at(rig, bone, frame):
    bpy.context.scene.frame_set(frame)
    pb = rig.pose.bones[bone]
    return pb.rotation_quaternion.copy() if pb.rotation_mode == 'QUATERNION' else pb.rotation_euler.to_quaternion()


def test_poses_and_a_hold_are_kept_exactly_with_smooth_lead_ins(gen, compat, rig):
    _generate(gen, rig, seed=1)
    first = rig.animation_data.action
    types = {k.type for fc in compat.action_fcurves(first, compat.active_slot(rig)) for k in fc.keyframe_points}
    assert types == {"GENERATED"}  # what the generator writes looks generated
    point = key_pose(compat, rig, "RightForeArm", 40, Quaternion((1, 0, 0), 1.0) @ rotation_at(rig, "RightForeArm", 40))
    hold = key_pose(compat, rig, "LeftArm", 60, Quaternion((0, 0, 1), -0.7), keytype="EXTREME")
    assert key_pose(compat, rig, "LeftArm", 75, hold, keytype="EXTREME") == hold
    keyed = {fc.array_index: [(k.co[0], k.co[1], k.type) for k in fc.keyframe_points if k.type != 'GENERATED']
             for fc in _fcurves(compat, rig, "LeftArm", "rotation_quaternion")}

    reports = []
    job = _generate(gen, rig, reports, seed=2)
    action = rig.animation_data.action
    assert action is not first
    assert any("kept 2 keyed pose(s)" in r for r in reports), reports
    # the keys themselves: the same values and types, bit for bit; everything else generated
    again = {fc.array_index: [(k.co[0], k.co[1], k.type) for k in fc.keyframe_points if k.type != 'GENERATED']
             for fc in _fcurves(compat, rig, "LeftArm", "rotation_quaternion")}
    assert again == keyed
    for bone in ("RightHand", "Head", "LeftForeArm"):  # bones without poses: generated keys only
        assert {k.type for fc in _fcurves(compat, rig, bone, "rotation_quaternion") for k in fc.keyframe_points} \
            == {"GENERATED"}, bone
    assert angle_deg(rotation_at(rig, "RightForeArm", 40), point) < 1e-3
    for f in range(60, 76):  # through the hold
        assert angle_deg(rotation_at(rig, "LeftArm", f), hold) < 0.5, f
    # the lead-in and lead-out: continuous, and no joint faster than the capture's p99
    # (or than the generated motion itself already was there)
    choice = job.poses.windows
    w_in, w_out = choice.windows[job.poses.columns["LeftArm"]]
    assert 12 <= w_in[0] <= 36 and 12 <= w_out[0] <= 36  # 0.4 .. 1.2 s at 30 fps
    lead = [f for f in range(int(60 - w_in[0]), int(75 + w_out[0]) + 1)]
    steps = [angle_deg(rotation_at(rig, "LeftArm", f), rotation_at(rig, "LeftArm", f + 1)) for f in lead[:-1]]
    assert max(steps) < 15.0  # degrees per frame: no jump into or out of the hold
    # away from the poses the bone moves with the speech
    far = [rotation_at(rig, "LeftArm", f) for f in range(100, 118)]
    assert max(angle_deg(far[0], q) for q in far) > 0.5


def test_euler_bone_gets_its_keyed_angles_exactly(gen, compat, rig):
    rig.pose.bones["RightHand"].rotation_mode = 'YXZ'
    _generate(gen, rig, seed=1)
    angles = key_pose(compat, rig, "RightHand", 50, Euler((0.3, -0.4, 1.1), 'YXZ'))
    _generate(gen, rig, seed=2)
    values = [next(k.co[1] for k in fc.keyframe_points if k.co[0] == 50)
              for fc in _fcurves(compat, rig, "RightHand", "rotation_euler")]
    assert values == [np.float32(a) for a in angles]
    assert angle_deg(rotation_at(rig, "RightHand", 50), Euler(angles, 'YXZ').to_quaternion()) < 1e-3


def test_poses_before_the_first_generation_and_unmapped_bones(gen, compat, rig):
    """Keys on a fresh rig are poses; keys on a leg (not in the map) are kept as they are,
    in the new action too, and reported as not driven."""
    rig.animation_data_create()
    compat.assign_action(rig, bpy.data.actions.new("blocking"))
    pose = key_pose(compat, rig, "RightArm", 30, Quaternion((0, 1, 0), 0.9))
    leg = key_pose(compat, rig, "LeftUpLeg", 30, Quaternion((1, 0, 0), 0.4))
    before = [(k.co[0], k.co[1], k.type) for fc in _fcurves(compat, rig, "LeftUpLeg", "rotation_quaternion")
              for k in fc.keyframe_points]
    reports = []
    _generate(gen, rig, reports, keep_previous="FAKE_USER")
    assert rig.animation_data.action.name != "blocking"
    assert any("not driven" in r and "LeftUpLeg" in r for r in reports), reports
    after = [(k.co[0], k.co[1], k.type) for fc in _fcurves(compat, rig, "LeftUpLeg", "rotation_quaternion")
             for k in fc.keyframe_points]
    assert after == before
    assert angle_deg(rotation_at(rig, "LeftUpLeg", 30), leg) < 1e-4
    assert angle_deg(rotation_at(rig, "RightArm", 30), pose) < 1e-3


def test_keep_poses_off_replaces_them_and_bad_input_is_reported(gen, compat, rig):
    errors_mod = gen.GestureError
    with pytest.raises(errors_mod, match="keep_poses"):
        gen.GenerateOptions(keep_poses="yes").check()
    _generate(gen, rig, seed=1)
    pose = key_pose(compat, rig, "RightForeArm", 40, Quaternion((1, 0, 0), 1.2) @ rotation_at(rig, "RightForeArm", 40))
    _generate(gen, rig, seed=2, keep_poses=False)
    assert angle_deg(rotation_at(rig, "RightForeArm", 40), pose) > 5.0

    # on an action with only generated keys: a no-op, said so
    reports = []
    _generate(gen, rig, reports, seed=2, keep_poses=True)
    assert any("nothing to keep" in r for r in reports), reports

    # a pose outside the generated frames is ignored and reported; two poses closer than
    # the rig can move at capture speed are both kept, and the report names their frames
    key_pose(compat, rig, "RightHand", 500, Quaternion((1, 0, 0), 0.5))
    key_pose(compat, rig, "LeftForeArm", 50, Quaternion((1, 0, 0), 1.5))
    key_pose(compat, rig, "LeftForeArm", 51, Quaternion((1, 0, 0), -1.5))
    reports = []
    _generate(gen, rig, reports, seed=3)
    assert any("outside the generated frames" in r and "RightHand at 500" in r for r in reports), reports
    assert any("closer than the rig can move" in r and "'LeftForeArm' at frames 50 and 51" in r
               for r in reports), reports
    assert angle_deg(rotation_at(rig, "LeftForeArm", 50), Quaternion((1, 0, 0), 1.5)) < 1e-3
    assert angle_deg(rotation_at(rig, "LeftForeArm", 51), Quaternion((1, 0, 0), -1.5)) < 1e-3


def test_key_pose_keys_over_generated_keys(gen, compat, rig):
    """Blender keeps the type of a key it replaces: I over a generated action leaves a
    GENERATED key; Key Pose makes it a pose (the timeline's keyframe type)."""
    _generate(gen, rig, seed=1)
    bpy.context.scene.frame_set(40)
    pb = rig.pose.bones["RightHand"]
    pb.rotation_quaternion = Quaternion((0, 1, 0), 0.8)
    keyed = pb.rotation_quaternion.copy()

    def types():
        return [next(k.type for k in fc.keyframe_points if k.co[0] == 40)
                for fc in _fcurves(compat, rig, "RightHand", "rotation_quaternion")]

    pb.keyframe_insert("rotation_quaternion", frame=40)
    assert types() == ["GENERATED"] * 4
    bpy.context.scene.tool_settings.keyframe_type = 'EXTREME'
    with bpy.context.temp_override(active_object=rig, selected_pose_bones=[pb], active_pose_bone=pb):
        assert bpy.ops.ddcccae.key_pose() == {"FINISHED"}
    assert types() == ["EXTREME"] * 4
    _generate(gen, rig, seed=2)
    assert angle_deg(rotation_at(rig, "RightHand", 40), keyed) < 1e-3


def test_poses_land_exactly_in_a_simplified_action(gen, compat, rig):
    """With Simplify the generator writes few keys: a key still lands on every pose and at
    both ends of a hold, with the animator's values, and the hold holds between them."""
    job = _generate(gen, rig, seed=1)
    dense = len(job.positions()) * 30 // 20
    point = key_pose(compat, rig, "RightForeArm", 40, Quaternion((1, 0, 0), 1.0) @ rotation_at(rig, "RightForeArm", 40))
    hold = key_pose(compat, rig, "LeftArm", 60, Quaternion((0, 0, 1), -0.7), keytype="EXTREME")
    key_pose(compat, rig, "LeftArm", 75, hold, keytype="EXTREME")
    _generate(gen, rig, seed=2, simplify=1.0)
    keys = [len(fc.keyframe_points) for fc in _fcurves(compat, rig, "RightHand", "rotation_quaternion")]
    assert max(keys) < dense // 2  # simplified
    assert angle_deg(rotation_at(rig, "RightForeArm", 40), point) < 1e-3
    for f in range(60, 76):
        assert angle_deg(rotation_at(rig, "LeftArm", f), hold) < 0.5, f
    types = {(k.co[0], k.type) for fc in _fcurves(compat, rig, "LeftArm", "rotation_quaternion")
             for k in fc.keyframe_points if k.type != 'GENERATED'}
    assert types == {(60.0, "EXTREME"), (75.0, "EXTREME")}


def test_generate_all_keeps_each_characters_poses(extension, compat):
    """A scene (Generate All's SceneJob): each character keeps the poses keyed on it,
    also the listener looking at the speaker (the head's own pose wins at its frame)."""
    from tests.support import GENEA2020_FBX
    scn, gen = extension.module("addon.scene"), extension.module("addon.generate")
    bpy.context.scene.render.fps = 30
    arms = []
    for i, name in enumerate(("Anna", "Bob")):
        before = set(bpy.data.objects)
        bpy.ops.import_scene.fbx(filepath=str(GENEA2020_FBX))
        arm = next(o for o in set(bpy.data.objects) - before if o.type == 'ARMATURE')
        arm.name, arm.location.x = name, 1.5 * i
        arm.animation_data_create()
        compat.assign_action(arm, bpy.data.actions.new(f"{name} blocking"))
        arms.append(arm)
    anna, bob = arms
    hold = key_pose(compat, anna, "RightArm", 20, Quaternion((0, 1, 0), 0.9))
    key_pose(compat, anna, "RightArm", 35, hold)
    head = key_pose(compat, bob, "Head", 50, Quaternion((0, 1, 0), 0.5))
    other = ROOT / "tests" / "fixtures" / "speech" / "arctic_a0009.wav"
    pairs = [scn.Pair(armature=anna, options=gen.GenerateOptions(seed=1), audio_path=str(SPEECH)),
             scn.Pair(armature=bob, options=gen.GenerateOptions(seed=2), audio_path=str(other))]
    reports = []
    scn.generate_scene(bpy.context, pairs, report=reports.append, look_at_speaker=True)
    assert all(a.animation_data.action.name != f"{a.name} blocking" for a in arms)
    for f in range(20, 36):
        assert angle_deg(rotation_at(anna, "RightArm", f), hold) < 0.5, f
    assert angle_deg(rotation_at(bob, "Head", 50), head) < 1e-3
    assert sum("kept 1 keyed pose(s)" in r for r in reports) == 2, reports


def test_euler_pose_a_turn_away_does_not_spin_the_curve(gen, compat, rig):
    """Euler angles 360° apart are one rotation, but Blender interpolates the numbers: the
    generated keys around a pose keyed a whole turn away are turned with it."""
    rig.pose.bones["RightHand"].rotation_mode = 'XYZ'
    _generate(gen, rig, seed=1)
    bpy.context.scene.frame_set(50)
    e = rig.pose.bones["RightHand"].rotation_euler.copy()
    angles = key_pose(compat, rig, "RightHand", 50, Euler((e.x + 2 * np.pi, e.y, e.z), 'XYZ'))
    _generate(gen, rig, seed=2)
    values = [next(k.co[1] for k in fc.keyframe_points if k.co[0] == 50)
              for fc in _fcurves(compat, rig, "RightHand", "rotation_euler")]
    assert values == [np.float32(a) for a in angles]  # the animator's key, as keyed
    scene = bpy.context.scene

    def at(frame, sub=0.0):
        scene.frame_set(frame, subframe=sub)
        return rig.pose.bones["RightHand"].rotation_euler.to_quaternion()

    for f in (48, 49, 50, 51):  # between keys too: no turn through 360°
        assert angle_deg(at(f), at(f, 0.5)) < 10.0, f


def test_keys_only_on_unmapped_bones_are_carried_into_the_new_action(gen, compat, rig):
    rig.animation_data_create()
    compat.assign_action(rig, bpy.data.actions.new("legs"))
    leg = key_pose(compat, rig, "RightUpLeg", 12, Quaternion((1, 0, 0), -0.3))
    reports = []
    _generate(gen, rig, reports, keep_previous="FAKE_USER")
    assert rig.animation_data.action.name != "legs"
    assert any("not driven" in r and "RightUpLeg" in r for r in reports), reports
    assert not any("kept" in r and "keyed pose" in r for r in reports), reports
    assert angle_deg(rotation_at(rig, "RightUpLeg", 12), leg) < 1e-4
