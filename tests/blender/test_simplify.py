"""Generated keys and Simplify in Blender: every key the generator writes is of type GENERATED;
simplified curves, played back by Blender itself (F-curve evaluation and the posed bones),
stay within the tolerance of the dense motion at every frame in every rotation mode; forced
frames are keys; the animator's own action is left as it was; the panel and the command line
carry the option, and bad values are refused."""

import bpy
import numpy as np
import pytest
from mathutils import Quaternion

from tests.support import FIXTURES, GENEA2020_FBX, batch

SHORT = FIXTURES / "speech" / "arctic_a0009.wav"  # real speech, ~3.5 s
MINUTE = FIXTURES / "speech" / "2_scott_0_2_2.wav"  # real speech, ~1 min


@pytest.fixture
def gen(extension):
    return extension.module("addon.generate")


@pytest.fixture
def keyframes(extension):
    return extension.module("addon.keyframes")


@pytest.fixture
def keyreduce(extension):
    return extension.module("ddcccae_core.motion.keyreduce")


def curves(compat, rig) -> list:
    return compat.action_fcurves(rig.animation_data.action, compat.active_slot(rig))


def angle_deg(a, b) -> float:
    """Degrees of the rotation between two quaternions (q and -q are one rotation)."""
    return np.degrees(Quaternion(a).normalized().rotation_difference(Quaternion(b).normalized()).angle)


def test_dense_keys_are_generated_linear_and_on_every_frame(gen, compat, genea2020_rig):
    bpy.context.scene.render.fps = 24
    job = gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(SHORT),
                                options=gen.GenerateOptions(keep_previous="FAKE_USER"), report=lambda *_: None)
    _bones, frames, _quats = job.solve()
    fcs = curves(compat, genea2020_rig)
    assert len(fcs) == 45 * 4
    for fc in fcs:
        assert len(fc.keyframe_points) == len(frames)
        assert {k.type for k in fc.keyframe_points} == {'GENERATED'}
        assert {k.interpolation for k in fc.keyframe_points} == {'LINEAR'}


def test_simplified_pose_stays_within_the_tolerance_in_every_rotation_mode(gen, compat, genea2020_rig):
    """Real speech on the GENEA character, some bones in Euler and axis-angle modes: the pose
    Blender builds at every frame (frame_set, then each bone's matrix_basis) is within 1 degree
    of the dense motion, with far fewer keys, all BEZIER, AUTO_CLAMPED and GENERATED."""
    rig = genea2020_rig
    modes = {"Neck": 'ZXY', "RightForeArm": 'XYZ', "LeftArm": 'YZX', "LeftHand": 'AXIS_ANGLE'}
    for name, mode in modes.items():
        rig.pose.bones[name].rotation_mode = mode
    scene = bpy.context.scene
    scene.render.fps = 24
    reports = []
    job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SHORT), report=reports.append,
                                options=gen.GenerateOptions(keep_previous="FAKE_USER", simplify=1.0))
    bones, frames, quats = job.solve()
    fcs = curves(compat, rig)
    paths = {fc.data_path for fc in fcs}
    assert 'pose.bones["Neck"].rotation_euler' in paths and 'pose.bones["LeftHand"].rotation_axis_angle' in paths
    keys = sum(len(fc.keyframe_points) for fc in fcs)
    assert keys < 0.5 * len(frames) * len(fcs)
    assert any("simplified to" in r for r in reports)
    for fc in fcs:
        points = fc.keyframe_points
        assert {k.type for k in points} == {'GENERATED'} and {k.interpolation for k in points} == {'BEZIER'}
        assert {k.handle_left_type for k in points} == {k.handle_right_type for k in points} == {'AUTO_CLAMPED'}
        assert fc.auto_smoothing == 'NONE'
    worst = {}
    for t, frame in enumerate(frames):
        scene.frame_set(int(frame))
        for b, name in enumerate(bones):
            played = rig.pose.bones[name].matrix_basis.to_quaternion()
            worst[name] = max(worst.get(name, 0.0), angle_deg(played, quats[t, b]))
    assert max(worst.values()) <= 1.0, max(worst.items(), key=lambda kv: kv[1])
    assert all(worst[name] > 0.05 for name in modes)  # these bones were simplified, not kept dense


def test_a_minute_of_speech_meets_the_targets_as_blender_plays_it(gen, compat, keyreduce, genea2020_rig):
    """The issue's targets at 1 degree on a minute of real speech at 24 fps: at most 25 % of the
    dense keys, at every frame and keyed bone at most 1 degree and on average at most 0.3 degrees
    from the dense motion, evaluated by Blender (FCurve.evaluate)."""
    rig = genea2020_rig
    bpy.context.scene.render.fps = 24
    job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(MINUTE), report=lambda *_: None,
                                options=gen.GenerateOptions(keep_previous="FAKE_USER", simplify=1.0))
    bones, frames, quats = job.solve()
    assert len(frames) > 55 * 24
    by_path = {(fc.data_path, fc.array_index): fc for fc in curves(compat, rig)}
    errors, keys = [], 0
    for b, name in enumerate(bones):
        fcs = [by_path[(f'pose.bones["{name}"].rotation_quaternion', c)] for c in range(4)]
        keys += sum(len(fc.keyframe_points) for fc in fcs)
        played = np.array([[fc.evaluate(f) for fc in fcs] for f in frames])
        errors.append(keyreduce.rotation_error_deg(played, quats[:, b], "QUATERNION"))
        # the keys of one bone sit on the same frames on every channel
        keyed = [tuple(k.co[0] for k in fc.keyframe_points) for fc in fcs]
        assert len(set(keyed)) == 1
    errors = np.concatenate(errors)
    assert keys <= 0.25 * len(frames) * len(bones) * 4
    assert errors.max() <= 1.0 and errors.mean() <= 0.3


def test_keep_frames_are_keys_on_the_named_bones(keyframes, compat, genea2020_rig):
    rig = genea2020_rig
    frames = np.arange(1.0, 121.0)
    angle = 0.4 * np.sin(frames / 9.0)
    quats = np.zeros((120, 2, 4))
    quats[..., 0] = np.cos(angle / 2)[:, None]
    quats[:, 0, 1] = quats[:, 1, 3] = np.sin(angle / 2)
    keyframes.write_rotation_keys(rig, "take", ["RightArm", "LeftArm"], frames, quats, simplify=2.0,
                                  keep_frames={"RightArm": [50.0, 51.0]})
    keyed = {fc.data_path.split('"')[1]: {k.co[0] for k in fc.keyframe_points} for fc in curves(compat, rig)}
    assert {50.0, 51.0} <= keyed["RightArm"] and len(keyed["RightArm"]) < 60
    bpy.context.scene.frame_set(50)
    assert angle_deg(rig.pose.bones["RightArm"].rotation_quaternion, quats[49, 0]) < 1e-4  # exactly there


def test_the_animators_action_is_left_as_it_was(gen, compat, genea2020_rig):
    rig = genea2020_rig
    head = rig.pose.bones["Head"]
    for frame, angle, kind in ((1, 0.0, 'KEYFRAME'), (11, 0.6, 'EXTREME'), (21, 0.2, 'BREAKDOWN')):
        head.rotation_quaternion = Quaternion((1, 0, 0), angle)
        head.keyframe_insert("rotation_quaternion", frame=frame)
    mine = rig.animation_data.action
    for fc in curves(compat, rig):
        for key, kind in zip(fc.keyframe_points, ('KEYFRAME', 'EXTREME', 'BREAKDOWN')):
            key.type = kind
    before = [[(tuple(k.co), tuple(k.handle_left), tuple(k.handle_right), k.type, k.interpolation)
               for k in fc.keyframe_points] for fc in curves(compat, rig)]
    bpy.context.scene.render.fps = 24
    gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SHORT), report=lambda *_: None,
                          options=gen.GenerateOptions(simplify=1.0))
    assert rig.animation_data.action is not mine
    slot = rig.animation_data.nla_tracks[0].strips[0].action_slot if compat.SLOTTED_ACTIONS else None
    after = [[(tuple(k.co), tuple(k.handle_left), tuple(k.handle_right), k.type, k.interpolation)
              for k in fc.keyframe_points] for fc in compat.action_fcurves(mine, slot)]
    assert after == before


def test_panel_simplify_becomes_the_option(extension, genea2020_rig):
    operators = extension.module("addon.ui.operators")
    props = bpy.context.scene.ddcccae
    # The panel simplifies at 1° unless told not to (docs/blender.md, "Simplify"); the
    # functions' own default (batch.py, scripts) stays dense.
    assert (props.simplify, props.simplify_tolerance) == (True, 1.0)
    assert operators.options_from_scene(bpy.context).simplify == 1.0
    assert extension.module("addon.generate").GenerateOptions().simplify == 0.0
    props.simplify = False
    assert operators.options_from_scene(bpy.context).simplify == 0.0
    props.simplify, props.simplify_tolerance = True, 2.5
    assert operators.options_from_scene(bpy.context).simplify == 2.5
    # Generate All: every row of the scene takes the panel's Simplify
    ui = extension.module("addon.ui.scene_ui")
    row = props.scene_pairs.add()
    assert ui.row_options(operators.options_from_scene(bpy.context), props, row).simplify == 2.5


@pytest.mark.parametrize("value", [-1.0, float("nan"), 45.5, "1"])
def test_bad_simplify_is_refused_before_anything_changes(extension, gen, value, genea2020_rig):
    errors = extension.module("ddcccae_core.common.errors")
    before = len(bpy.data.actions)
    with pytest.raises(errors.GestureError, match="simplify"):
        gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(SHORT),
                              options=gen.GenerateOptions(simplify=value), report=lambda *_: None)
    assert len(bpy.data.actions) == before and genea2020_rig.animation_data is None


def test_bad_simplify_arguments_to_the_writer_change_nothing(extension, keyframes, genea2020_rig):
    errors = extension.module("ddcccae_core.common.errors")
    frames = np.arange(1.0, 11.0)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (10, 1, 1))
    for kwargs, words in (({"interpolation": "LINEAR"}, "BEZIER"), ({"keep_frames": {"NoBone": [2.0]}}, "no keys"),
                          ({"keep_frames": [2.5]}, "frame 2.5"), ({"keep_frames": {"RightArm": [11.0]}}, "frame 11"),
                          ({"simplify": 46.0}, "simplify")):
        with pytest.raises(errors.GestureError, match=words):
            keyframes.write_rotation_keys(genea2020_rig, "take", ["RightArm"], frames, quats,
                                          **{"simplify": 1.0, **kwargs})
    assert genea2020_rig.animation_data is None and "take" not in bpy.data.actions


@pytest.mark.parametrize("command", ["generate", "scene"])
def test_batch_with_simplify_writes_fewer_generated_keys(tmp_path, compat, command):
    """batch.py generate --simplify 1.5, and a scene file whose character asks for simplify = 1.5."""
    out = tmp_path / "o.blend"
    if command == "generate":
        args = ["generate", "--audio", str(SHORT), "--rig", str(GENEA2020_FBX), "--out", str(out),
                "--fps", "24", "--simplify", "1.5"]
    else:
        (tmp_path / "s.toml").write_text(f"[scene]\nfps = 24\n\n[[characters]]\nrig = '{GENEA2020_FBX}'\n"
                                         f"audio = '{SHORT}'\nsimplify = 1.5\n", encoding="utf-8")
        args = ["scene", str(tmp_path / "s.toml"), "--out", str(out)]
    done = batch(*args, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    bpy.ops.wm.open_mainfile(filepath=str(out))
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    fcs = curves(compat, rig)
    frames = rig.animation_data.action.frame_range
    n_frames = int(frames[1] - frames[0]) + 1
    assert len(fcs) == 180
    assert sum(len(fc.keyframe_points) for fc in fcs) < 0.5 * n_frames * len(fcs)
    assert {k.type for fc in fcs for k in fc.keyframe_points} == {'GENERATED'}
    assert {k.interpolation for fc in fcs for k in fc.keyframe_points} == {'BEZIER'}
