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


@pytest.mark.parametrize("tolerance", ["0.001", "1e-300"])
def test_batch_with_a_tiny_simplify_tolerance_writes_the_take(tmp_path, compat, tolerance):
    """Issue 33: both were an IndexError ("boolean index did not match") in the key search,
    although in range. Now the take is written: Bézier keys on nearly every frame."""
    out = tmp_path / "o.blend"
    done = batch("generate", "--audio", str(SHORT), "--rig", str(GENEA2020_FBX), "--out", str(out),
                 "--fps", "24", "--simplify", tolerance, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    bpy.ops.wm.open_mainfile(filepath=str(out))
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    fcs = curves(compat, rig)
    assert len(fcs) == 180 and {k.interpolation for fc in fcs for k in fc.keyframe_points} == {'BEZIER'}


IMPORTED = FIXTURES / "rigs" / "RobotExpressive_imported_keys.glb"  # keys at frames 0 and 1.6


def _first_seconds(extension, source, seconds, out):
    """The first ``seconds`` of a speech file, as a 16-bit WAV at ``out`` (real speech, shorter)."""
    import wave
    samples, sr = extension.module("ddcccae_core.speech.audio").load_audio(source)
    pcm = np.clip(samples[:int(seconds * sr)] * 32767.0, -32768, 32767).astype("<i2")
    with wave.open(str(out), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes(pcm.tobytes())
    return out


def _played(compat, rig, bones, frames):
    """(T, B, 4) unit quaternions of each bone as Blender plays the action's F-curves."""
    by_path = {(fc.data_path, fc.array_index): fc for fc in curves(compat, rig)}
    out = np.empty((len(frames), len(bones), 4))
    for b, name in enumerate(bones):
        fcs = [by_path[(f'pose.bones["{name}"].rotation_quaternion', c)] for c in range(4)]
        out[:, b] = [[fc.evaluate(float(f)) for fc in fcs] for f in frames]
    return out / np.linalg.norm(out, axis=2, keepdims=True)


def test_simplified_take_on_an_imported_animation_stays_within_the_tolerance_of_dense(
        extension, gen, compat, keyreduce, tmp_path):
    """The issue's case: a glTF rig whose imported animation keys every bone at frames 0 and
    1.6 (typed KEYFRAME by the importer), poses keyed at 40 and 120 and a hold 180-204, then
    Generate with Keep Keyed Poses, dense and simplified. The fractional key is no pose
    (reported, left in the previous action) in both; at every frame of the take and every
    keyed bone the simplified take is within the tolerance of the dense one, 1e-3 to 10
    degrees. The bound is the tolerance itself: the reduction aims below it by MARGIN_DEG
    (1e-3 deg, or half of a tolerance under 2e-3 deg) for Blender's float32 keys and
    arithmetic (~1e-5 deg), and both takes are read back from float32 F-curves."""
    from mathutils import Quaternion
    scene = bpy.context.scene
    scene.render.fps = 30
    bpy.ops.import_scene.gltf(filepath=str(IMPORTED))
    rig = next(o for o in scene.objects if o.type == 'ARMATURE')
    bpy.context.view_layer.objects.active = rig
    speech = _first_seconds(extension, FIXTURES / "speech" / "espeak_pauses.wav", 8.0, tmp_path / "speech.wav")

    def key(bone, frame, q):
        pb = rig.pose.bones[bone]
        pb.rotation_quaternion = q
        pb.keyframe_insert("rotation_quaternion", frame=frame)

    key("LowerArm.L", 40, Quaternion((1, 0, 0), 1.2))
    key("UpperArm.R", 120, Quaternion((0, 0, 1), -0.8))
    key("Torso", 180, Quaternion((0, 1, 0), 0.3))
    key("Torso", 204, Quaternion((0, 1, 0), 0.3))
    imported = rig.animation_data.action

    def generate(simplify):
        compat.assign_action(rig, imported)
        reports = []
        job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(speech), report=reports.append,
                                    options=gen.GenerateOptions(keep_previous="FAKE_USER", keep_poses=True,
                                                                seed=3, simplify=simplify))
        bones, frames, _quats = job.solve()
        return bones, frames, reports

    bones, frames, reports = generate(0.0)
    assert any("fractional frames are not poses" in r and "1.6" in r for r in reports), reports
    assert any("kept 3 keyed pose(s)" in r for r in reports), reports
    driven = {f'pose.bones["{name}"].rotation_quaternion' for name in bones}
    keyed = {k.co[0] for fc in curves(compat, rig) if fc.data_path in driven for k in fc.keyframe_points
             if k.type != 'GENERATED'}
    assert keyed == {0.0, 40.0, 120.0, 180.0, 204.0}  # the poses, not the 1.6 key (bones left out of
    # the map keep their keys: they are copied as they are)
    dense = _played(compat, rig, bones, frames)
    n_dense = len(frames) * len(bones)
    results = {}
    for tolerance in (1e-3, 0.1, 1.0, 5.0, 10.0):
        b2, f2, _ = generate(tolerance)
        assert list(b2) == list(bones) and np.array_equal(f2, frames)
        played = _played(compat, rig, bones, frames)
        error = keyreduce.rotation_error_deg(played.reshape(-1, 4), dense.reshape(-1, 4), "QUATERNION")
        first = curves(compat, rig)
        share = sum(len({k.co[0] for fc in first if fc.data_path == f'pose.bones["{name}"].rotation_quaternion'
                         for k in fc.keyframe_points if frames[0] <= k.co[0] <= frames[-1]})
                    for name in bones) / n_dense
        results[tolerance] = (float(error.max()), share)
        assert error.max() <= tolerance, (tolerance, error.max())
        assert not any(abs(k.co[0] - 1.6) < 1e-3 for fc in first if fc.data_path in driven for k in fc.keyframe_points)
    print("imported-animation rig, simplified vs dense:",
          "; ".join(f"{t:g} deg: max {e:.4g} deg, {100 * s:.1f} % keys" for t, (e, s) in results.items()))
    assert results[1.0][1] < 0.5 and results[10.0][1] < results[1e-3][1]
