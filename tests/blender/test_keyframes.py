"""Keyframe writing on the real GENEA 2020 character: the keys land on the right bones at the
right frames with the right values, the previous action survives, nothing else changes,
one undo step restores the scene, and bad input changes nothing."""

import numpy as np
import pytest

import bpy
from mathutils import Quaternion

from tests.support import GENEA2020_FBX

RIG = GENEA2020_FBX
KEYED = ["Spine1", "Neck", "RightArm", "RightForeArm", "LeftHand"]
UNKEYED = ["Head", "LeftArm", "RightHand", "Hips", "LeftUpLeg"]


@pytest.fixture
def keyframes(extension):
    return extension.module("addon.keyframes")


@pytest.fixture
def errors(extension):
    return extension.module("ddcccae_core.common.errors")


@pytest.fixture
def rig():
    bpy.ops.import_scene.fbx(filepath=str(RIG))
    obj = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    bpy.context.view_layer.objects.active = obj
    return obj


def random_quaternions(shape, seed=0):
    """Unit quaternions (w, x, y, z) within ~60 degrees of the rest pose."""
    rng = np.random.default_rng(seed)
    q = np.concatenate([np.ones(shape + (1,)), rng.uniform(-0.5, 0.5, shape + (3,))], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def fcurves_of(compat, obj):
    anim = obj.animation_data
    return compat.action_fcurves(anim.action, compat.active_slot(obj))


def pose_snapshot(obj, names):
    return {n: (tuple(obj.pose.bones[n].rotation_quaternion), tuple(obj.pose.bones[n].location),
                tuple(obj.pose.bones[n].scale)) for n in names}


def same_rotation(a, b, atol=1e-5):
    """Quaternions q and -q are the same rotation."""
    return abs(abs(float(np.dot(a, b))) - 1.0) < atol


def test_keys_land_on_the_right_bones_frames_and_values(keyframes, compat, rig):
    frames = np.arange(10, 40, dtype=np.float64)  # 30 keys starting at frame 10
    quats = random_quaternions((len(frames), len(KEYED)))
    action = keyframes.write_rotation_keys(rig, "arctic_a0007", KEYED, frames, quats)

    assert rig.animation_data.action == action and action.name == "arctic_a0007"
    curves = fcurves_of(compat, rig)
    expected = {f'pose.bones["{n}"].rotation_quaternion' for n in KEYED}
    assert {fc.data_path for fc in curves} == expected
    assert len(curves) == 4 * len(KEYED)
    for fc in curves:
        assert fc.group.name == fc.data_path.split('"')[1]  # one F-curve group per bone
        co = np.empty(2 * len(frames), dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        assert np.array_equal(co[0::2], frames.astype(np.float32))
        assert {k.interpolation for k in fc.keyframe_points} == {'LINEAR'}

    scene = bpy.context.scene
    for t in (0, 7, 29):
        scene.frame_set(int(frames[t]))
        for b, name in enumerate(KEYED):
            assert same_rotation(rig.pose.bones[name].rotation_quaternion, quats[t, b]), (name, t)
    # Between keys: linear interpolation of the (sign-continuous) components.
    scene.frame_set(20, subframe=0.5)
    mid = 0.5 * (quats[10, 2] + quats[11, 2] * np.sign(np.dot(quats[10, 2], quats[11, 2])))
    assert same_rotation(np.array(rig.pose.bones["RightArm"].rotation_quaternion) /
                         np.linalg.norm(rig.pose.bones["RightArm"].rotation_quaternion),
                         mid / np.linalg.norm(mid), atol=1e-4)


def test_slot_on_4_4_and_legacy_fcurves_before(keyframes, compat, rig):
    action = keyframes.write_rotation_keys(rig, "take", KEYED[:1], [1.0, 2.0], random_quaternions((2, 1)))
    if bpy.app.version >= (4, 4, 0):
        assert compat.SLOTTED_ACTIONS
        assert len(action.slots) == 1 and rig.animation_data.action_slot == action.slots[0]
        assert action.slots[0].target_id_type == 'OBJECT'
        assert len(action.layers) == 1 and len(action.layers[0].strips) == 1
    else:
        assert not compat.SLOTTED_ACTIONS
        assert len(action.fcurves) == 4 and action.id_root == 'OBJECT'


def test_only_the_given_bones_change(keyframes, rig):
    others = [b.name for b in rig.pose.bones if b.name not in KEYED]
    before = pose_snapshot(rig, others)
    keyframes.write_rotation_keys(rig, "take", KEYED, np.arange(1, 21.0), random_quaternions((20, len(KEYED))))
    for frame in (1, 10, 20, 30):
        bpy.context.scene.frame_set(frame)
        assert pose_snapshot(rig, others) == before


def keyframe_previous_action(rig, name="Previous"):
    """A previous action made the way a user makes one: keyframe_insert on two bones."""
    head = rig.pose.bones["Head"]
    for frame, angle in ((1, 0.0), (11, 0.6)):
        head.rotation_quaternion = Quaternion((1, 0, 0), angle)
        head.keyframe_insert("rotation_quaternion", frame=frame)
        rig.pose.bones["RightArm"].rotation_quaternion = Quaternion((0, 0, 1), angle)
        rig.pose.bones["RightArm"].keyframe_insert("rotation_quaternion", frame=frame)
    rig.animation_data.action.name = name
    return rig.animation_data.action


def test_previous_action_is_pushed_to_an_nla_track(keyframes, compat, rig):
    previous = keyframe_previous_action(rig)
    previous_slot = compat.active_slot(rig)
    quats = random_quaternions((11, len(KEYED)), seed=3)
    action = keyframes.write_rotation_keys(rig, "take", KEYED, np.arange(1, 12.0), quats)

    anim = rig.animation_data
    assert anim.action == action
    assert len(anim.nla_tracks) == 1
    strip = anim.nla_tracks[0].strips[0]
    assert strip.action == previous and strip.frame_start == 1.0
    if previous_slot is not None:
        assert strip.action_slot == previous_slot
    bpy.context.scene.frame_set(11)
    # Head is keyed only by the previous action: it still plays from the NLA track.
    assert same_rotation(rig.pose.bones["Head"].rotation_quaternion, Quaternion((1, 0, 0), 0.6))
    # RightArm is keyed by both: the new action wins.
    assert same_rotation(rig.pose.bones["RightArm"].rotation_quaternion, quats[10, KEYED.index("RightArm")])


def test_previous_action_kept_with_a_fake_user_survives_saving(keyframes, rig, tmp_path):
    previous = keyframe_previous_action(rig, name="Keep me")
    keyframes.write_rotation_keys(rig, "take", KEYED, [1.0, 5.0], random_quaternions((2, len(KEYED))),
                                  keep_previous="FAKE_USER")
    assert previous.use_fake_user and len(rig.animation_data.nla_tracks) == 0
    assert rig.animation_data.action.name == "take"
    path = tmp_path / "kept.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert "Keep me" in bpy.data.actions and bpy.data.actions["Keep me"].use_fake_user


def test_euler_and_axis_angle_bones_get_their_own_channels(keyframes, compat, rig):
    rig.pose.bones["Neck"].rotation_mode = 'ZXY'
    rig.pose.bones["LeftHand"].rotation_mode = 'AXIS_ANGLE'
    frames = np.arange(1, 31.0)
    quats = random_quaternions((30, len(KEYED)), seed=5)
    keyframes.write_rotation_keys(rig, "take", KEYED, frames, quats)
    paths = {fc.data_path for fc in fcurves_of(compat, rig)}
    assert 'pose.bones["Neck"].rotation_euler' in paths
    assert 'pose.bones["LeftHand"].rotation_axis_angle' in paths
    for t in (0, 13, 29):
        bpy.context.scene.frame_set(int(frames[t]))
        for b, name in enumerate(KEYED):
            got = rig.pose.bones[name].matrix_basis.to_3x3()
            want = Quaternion(quats[t, b]).to_matrix()
            assert np.allclose(np.array(got), np.array(want), atol=1e-5), (name, t)


def channel_values(compat, obj, data_path, n_channels):
    """(T, C) values keyed on ``data_path``, read back from the F-curves."""
    curves = {fc.array_index: fc for fc in fcurves_of(compat, obj) if fc.data_path == data_path}
    assert sorted(curves) == list(range(n_channels))
    out = []
    for index in range(n_channels):
        co = np.empty(2 * len(curves[index].keyframe_points), dtype=np.float32)
        curves[index].keyframe_points.foreach_get("co", co)
        out.append(co[1::2])
    return np.stack(out, axis=1)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_keys_stay_continuous_through_gimbal_lock(keyframes, compat, rig, order):
    """A half turn about the order's middle axis passes its +-90 degree gimbal lock: the keyed
    Euler curves must not jump, and every frame must still be the given rotation."""
    rig.pose.bones["RightArm"].rotation_mode = order
    middle = {"X": (1, 0, 0), "Y": (0, 1, 0), "Z": (0, 0, 1)}[order[1]]
    wobble = Quaternion((0.3, 0.5, 0.8), 0.4)
    quats = np.array([tuple(Quaternion(middle, a) @ wobble) for a in np.linspace(0, np.pi, 61)])
    frames = np.arange(1, 62.0)
    keyframes.write_rotation_keys(rig, "take", ["RightArm"], frames, quats[:, None])
    eulers = channel_values(compat, rig, 'pose.bones["RightArm"].rotation_euler', 3)
    # Near the lock the outer angles legitimately turn fast (measured up to 0.6 rad a frame);
    # a switch of solution or a 2*pi wrap would jump by about pi or more.
    assert np.abs(np.diff(eulers, axis=0)).max() < 1.0
    for t in range(0, 61, 6):
        bpy.context.scene.frame_set(int(frames[t]))
        got = np.array(rig.pose.bones["RightArm"].matrix_basis.to_3x3())
        assert np.allclose(got, np.array(Quaternion(quats[t]).to_matrix()), atol=1e-5), t


def test_quaternion_keys_take_the_short_way(keyframes, compat, rig):
    """q and -q are the same rotation; keys must not flip sign between frames, or the
    interpolated pose in between spins the long way round."""
    quats = random_quaternions((40, 1), seed=2)
    flipped = quats * np.where(np.arange(40) % 3 == 0, -1.0, 1.0)[:, None, None]
    keyframes.write_rotation_keys(rig, "take", ["LeftArm"], np.arange(1, 41.0), flipped)
    keyed = channel_values(compat, rig, 'pose.bones["LeftArm"].rotation_quaternion', 4)
    assert (np.einsum("ij,ij->i", keyed[1:], keyed[:-1]) > 0).all()
    assert np.allclose(np.abs(np.einsum("ij,ij->i", keyed, quats[:, 0])), 1.0, atol=1e-6)


def test_one_undo_step_restores_everything(keyframes, rig):
    previous = keyframe_previous_action(rig)
    bpy.ops.ed.undo_push(message="before generating")
    keyframes.write_rotation_keys(rig, "take", KEYED, np.arange(1, 11.0), random_quaternions((10, len(KEYED))))
    bpy.ops.ed.undo_push(message="Generate Gestures")
    assert "take" in bpy.data.actions
    del previous  # undo replaces the data: Python references to IDs become invalid
    assert bpy.ops.ed.undo() == {'FINISHED'}
    rig = bpy.data.objects["Armature"]
    assert "take" not in bpy.data.actions
    assert rig.animation_data.action.name == "Previous"
    assert len(rig.animation_data.nla_tracks) == 0


def bad_calls(rig):
    ok = dict(obj=rig, action_name="take", bone_names=KEYED, frames=np.arange(1, 6.0),
              rotations=random_quaternions((5, len(KEYED))))
    nan = ok["rotations"].copy()
    nan[3, 2, 1] = np.nan
    return [
        ("BoneMapError", "NoSuchBone", dict(ok, bone_names=KEYED[:-1] + ["NoSuchBone"])),
        ("BoneMapError", "twice", dict(ok, bone_names=KEYED[:-1] + [KEYED[0]])),
        ("GestureError", "(T=5, B=5, 4)", dict(ok, rotations=ok["rotations"][:, :3])),
        ("GestureError", "RightArm", dict(ok, rotations=nan)),
        ("GestureError", "follows", dict(ok, frames=np.array([1, 2, 2, 3, 4.0]))),
        ("GestureError", "rotation mode is QUATERNION", dict(ok, rotations=np.zeros((5, len(KEYED), 3)))),
        ("GestureError", "keep_previous", dict(ok, keep_previous="DELETE")),
    ]


def test_bad_input_raises_one_clear_error_and_changes_nothing(keyframes, errors, rig):
    previous = keyframe_previous_action(rig)
    n_actions = len(bpy.data.actions)
    for error_name, message, kwargs in bad_calls(rig):
        with pytest.raises(getattr(errors, error_name), match=message.replace("(", r"\(").replace(")", r"\)")):
            keyframes.write_rotation_keys(**kwargs)
        assert len(bpy.data.actions) == n_actions
        assert rig.animation_data.action == previous and len(rig.animation_data.nla_tracks) == 0


def test_armature_in_edit_mode_is_refused(keyframes, errors, rig):
    bpy.ops.object.mode_set(mode='EDIT')
    try:
        with pytest.raises(errors.BoneMapError, match="(?i)edit mode"):
            keyframes.write_rotation_keys(rig, "take", KEYED, [1.0], random_quaternions((1, len(KEYED))))
    finally:
        bpy.ops.object.mode_set(mode='OBJECT')
    assert rig.animation_data is None


def test_progress_is_reported_per_bone(keyframes, rig):
    seen = []
    keyframes.write_rotation_keys(rig, "take", KEYED, [1.0, 2.0], random_quaternions((2, len(KEYED))),
                                  progress=seen.append)
    assert seen == pytest.approx([(i + 1) / len(KEYED) for i in range(len(KEYED))])


def test_linked_armature_is_refused(keyframes, errors, rig, tmp_path):
    library = tmp_path / "rig_library.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(library))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(library), link=True) as (source, target):
        target.objects = ["Armature"]
    linked = target.objects[0]
    bpy.context.scene.collection.objects.link(linked)
    assert linked.library is not None
    with pytest.raises(errors.BoneMapError, match="linked from .*rig_library.blend"):
        keyframes.write_rotation_keys(linked, "take", KEYED, [1.0], random_quaternions((1, len(KEYED))))
    assert len(bpy.data.actions) == 0
