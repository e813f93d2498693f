"""Gesture cues on real rigs (the GENEA 2020 character and RobotExpressive.glb) with real
speech: the wave's frequency and amplitude, the bow's flexion and the guide's extension
measured on the rig's own keys (forward kinematics of the written rotations), every key
outside the cue windows bit for bit the keys of the same take without cues, markers as
cues, Add Cue, an action as a labelled clip, and bad cues refused with nothing changed."""

import numpy as np
import pytest

import bpy

from tests.support import FIXTURES, GENEA2020_FBX, ROOT

SPEECH = ROOT / "examples" / "speech_librivox_kittens.ogg"
ROBOT = FIXTURES / "rigs" / "RobotExpressive.glb"
CUES = ("wave@3", "bow@8", "guide@11.5")


@pytest.fixture
def gen(extension):
    return extension.module("addon.generate")


@pytest.fixture
def core(extension):
    return extension.module("ddcccae_core.matching.cues")


def import_rig(kind):
    if kind == "genea2020":
        bpy.ops.import_scene.fbx(filepath=str(GENEA2020_FBX))
    else:
        bpy.ops.import_scene.gltf(filepath=str(ROBOT))
    arm = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
    arm.animation_data_clear()  # the robot's own clips are no keyed poses of this test
    bpy.context.view_layer.objects.active = arm
    bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = 30, 1.0
    return arm


def curves(compat, obj):
    action = obj.animation_data.action
    out = {}
    for fc in compat.action_fcurves(action, compat.slot_for(obj, action)):
        co = np.empty(len(fc.keyframe_points) * 2, np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[(fc.data_path, fc.array_index)] = co.reshape(-1, 2)
    return out


def rig_positions20(extension, job):
    """Model-space positions at 20 fps of the rig posed by the keys the job wrote."""
    poses = extension.module("ddcccae_core.matching.poses")
    bvh = extension.module("ddcccae_core.motion.bvh")
    bones, frames, quats = job._keys
    p = poses.joint_positions(job.target.rig, job.target.resolution.mapping, bones, quats)
    return bvh.resample_positions(p, job.fps, 20.0)


@pytest.mark.parametrize("kind", ["genea2020", "robot"])
def test_cues_on_a_rig_land_their_strokes_and_leave_everything_else(extension, gen, core, compat, kind):
    arm = import_rig(kind)
    notes = []
    plain = gen.generate_gestures(bpy.context, armature=arm, audio_path=str(SPEECH),
                                  options=gen.GenerateOptions(seed=3, action_name="plain"), report=notes.append)
    before = curves(compat, arm)
    job = gen.generate_gestures(bpy.context, armature=arm, audio_path=str(SPEECH),
                                options=gen.GenerateOptions(seed=3, cues=CUES, action_name="cued"),
                                report=notes.append)
    after = curves(compat, arm)
    assert [n for n in notes if n.startswith("cue ")][:3] and len(job.cues) == 3
    # keys outside the cue windows: identical (max |difference| = 0), keys inside: changed
    cue_frames = job._keys[1][job.cue_inside]  # the scene frames some cue changes
    assert 0 < len(cue_frames) < len(job._keys[1])
    worst, changed, compared = 0.0, 0, 0
    for path, co in before.items():
        np.testing.assert_array_equal(after[path][:, 0], co[:, 0])
        inside = np.isin(co[:, 0], cue_frames)
        compared += int((~inside).sum())
        worst = max(worst, float(np.abs(after[path][~inside, 1] - co[~inside, 1]).max()))
        changed += int(np.abs(after[path][inside, 1] - co[inside, 1]).max() > 1e-3) if inside.any() else 0
    print(f"[{kind}] keys outside the cue windows: {compared} compared, max |difference| {worst}; "
          f"{changed} of {len(before)} F-curves changed inside")
    assert worst == 0.0 and changed > 10, (worst, changed)
    # the gestures, measured on the rig's own keys
    P = rig_positions20(extension, job)
    by = {pc.clip["gesture"]: pc for pc in job.cues}
    wave = by["wave"]
    rows = np.arange(wave.first, wave.first + wave.length)
    rows = rows[(rows >= 0) & (rows < len(P))]
    k = rows - wave.first
    f_rig, a_rig = core.wave_measure(P[rows], "right")
    f_clip, a_clip = core.wave_measure(wave.clip["positions"][k], "right")
    print(f"[{kind}] wave: {f_rig:.3f} Hz vs clip {f_clip:.3f} Hz ({f_rig / f_clip:.3f}), "
          f"amplitude {a_rig:.3f} vs {a_clip:.3f} arm lengths ({a_rig / a_clip:.3f})")
    assert abs(f_rig / f_clip - 1) <= 0.15 and a_rig >= 0.8 * a_clip
    bow = by["bow"]
    flex = core.spine_flexion(P)
    clip_flex = core.spine_flexion(bow.clip["positions"])[bow.clip["stroke"]]
    near = flex[bow.stroke - 2:bow.stroke + 3]  # +-0.1 s at 20 fps
    deepest = bow.stroke - 20 + int(np.argmax(flex[bow.stroke - 20:bow.stroke + 21]))
    print(f"[{kind}] bow: flexion {near.max():.1f} deg vs clip {clip_flex:.1f} ({near.max() / clip_flex:.3f}), "
          f"deepest {(deepest - bow.stroke) / 20:+.2f} s from the marker")
    assert near.max() >= 0.8 * clip_flex and abs(deepest - bow.stroke) <= 2
    guide = by["guide"]
    ext = core.arm_extension(P, "right")[guide.stroke]
    ref = core.arm_extension(guide.clip["positions"], "right")[guide.clip["stroke"]]
    print(f"[{kind}] guide: extension {ext:.3f} vs clip {ref:.3f} ({ext / ref:.3f})")
    assert ext >= 0.8 * ref
    for pc in job.cues:
        print(f"[{kind}] {pc.cue}: joins {pc.lead_in / 20:g} s / {pc.lead_out / 20:g} s, speed / capture p99 "
              f"{pc.measures['join_in_speed_ratio']:.2f} / {pc.measures['join_out_speed_ratio']:.2f}")
        assert max(pc.measures.values()) <= 1.05
    assert plain.action.name == "plain" and job.action.name == "cued"


def test_markers_are_cues_and_the_others_are_listed(extension, gen, genea2020_rig):
    cues_mod = extension.module("addon.cues")
    scene = bpy.context.scene
    scene.render.fps = 30
    scene.timeline_markers.new("wave:active", frame=int(scene.frame_start + 3 * 30))
    scene.timeline_markers.new("F_01", frame=40)
    scene.timeline_markers.new("cartwheel", frame=50)
    found, ignored = cues_mod.markers(scene)
    assert found == [("wave", "active", float(scene.frame_start + 90))] and ignored == ["F_01", "cartwheel"]
    cues_mod.add_cue(scene, "bow", frame=int(scene.frame_start + 9 * 30))
    with pytest.raises(Exception, match="no style 'sleepy'"):
        cues_mod.add_cue(scene, "bow", "sleepy")
    notes = []
    job = gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(SPEECH),
                                options=gen.GenerateOptions(cue_markers=True), report=notes.append)
    assert [str(pc.cue.name) for pc in job.cues] == ["wave", "bow"]
    assert job.cues[0].clip["style"] == "active"
    # a marker named after another armature is that character's cue only (a scene of several)
    scene.timeline_markers.new("Guest: guide", frame=int(scene.frame_start + 6 * 30))
    scene.timeline_markers.new(f"{genea2020_rig.name}: raise-left", frame=int(scene.frame_start + 7 * 30))
    found, _ = cues_mod.markers(scene, armature=genea2020_rig)
    assert [f[0] for f in found] == ["wave", "raise-left", "bow"]  # in frame order
    assert [f[0] for f in cues_mod.markers(scene)[0]] == ["wave", "guide", "raise-left", "bow"]


def test_bad_cues_change_nothing(extension, gen, compat, genea2020_rig):
    errors = extension.module("ddcccae_core.common.errors")
    gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(SPEECH),
                          options=gen.GenerateOptions(action_name="take"), report=lambda *_: None)
    keep = genea2020_rig.animation_data.action
    n_actions = len(bpy.data.actions)
    for cues, words in ((("cartwheel@2",), "unknown gesture"), (("wave:sleepy@2",), "no style"),
                        (("wave@30",), "outside the audio"), (("wave@3", "guide@4"), "both move the right arm"),
                        (("wave@",), "not a time"), (("wave",), "GESTURE@SECONDS")):
        with pytest.raises(errors.GestureError, match=words):
            gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(SPEECH),
                                  options=gen.GenerateOptions(cues=cues), report=lambda *_: None)
        assert genea2020_rig.animation_data.action == keep and len(bpy.data.actions) == n_actions


def test_a_cue_on_a_rig_without_that_arm_mapped_is_refused(extension, gen, genea2020_rig, tmp_path):
    import json
    bonemap = extension.module("ddcccae_core.motion.bonemap")
    preset = json.loads((ROOT / "presets" / "bonemaps" / "trinity.json").read_text())
    preset["name"] = "no left arm"
    for j in ("{Side}Arm", "{Side}ForeArm", "{Side}Hand"):
        preset["joints"].pop(j, None)
    arms = {f"Right{j}": [f"Right{j}"] for j in ("Arm", "ForeArm", "Hand")}
    preset["joints"].update(arms)
    path = tmp_path / "right_only.json"
    path.write_text(json.dumps(preset))
    errors = extension.module("ddcccae_core.common.errors")
    with pytest.raises(errors.GestureError, match="left arm.*no bone for LeftArm"):
        gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(SPEECH),
                              options=gen.GenerateOptions(cues=("wave-left@3",), bone_map=str(path)),
                              report=lambda *_: None)
    del bonemap


def test_add_cue_operator_and_the_cues_panel(extension):
    scene = bpy.context.scene
    scene.frame_set(40)
    assert bpy.ops.ddcccae.add_cue(gesture="guide", style="active") == {'FINISHED'}
    assert [(m.name, m.frame) for m in scene.timeline_markers] == [("guide:active", 40)]
    scene.frame_set(90)
    assert bpy.ops.ddcccae.add_cue(gesture="bow") == {'FINISHED'}  # the default style
    assert scene.timeline_markers[-1].name == "bow"
    scene.timeline_markers.remove(scene.timeline_markers[-1])
    for suffix in ("view3d", "sequencer"):
        assert hasattr(bpy.types, f"DDCCCAE_PT_cues_{suffix}")
    ui = extension.module("addon.ui.cues_ui")
    labels = []

    class Layout:  # records what the panel draws
        def column(self, **_):
            return self

        def label(self, text="", **_):
            labels.append(text)

        def operator(self, idname, **_):
            labels.append(idname)

    scene.timeline_markers.new("F_02", frame=5)
    ui.draw_cues_panel(Layout(), bpy.context)
    assert "40: guide:active" in labels and "ddcccae.add_cue" in labels
    assert any("Not cues: F_02" in t for t in labels)


def test_an_action_becomes_a_labelled_clip_and_a_cue_can_name_it(extension, gen, genea2020_rig, tmp_path):
    cues_mod = extension.module("addon.cues")
    vocabulary = extension.module("ddcccae_core.matching.library.vocabulary")
    scene = bpy.context.scene
    scene.render.fps = 30
    # an action to learn from: a generated take of 3 s keyed on the character
    gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(ROOT / "tests" / "fixtures" / "speech" / "arctic_a0007.wav"),
                          options=gen.GenerateOptions(action_name="shrug source"), report=lambda *_: None)
    action = genea2020_rig.animation_data.action
    notes = []
    path = cues_mod.add_action_clip(bpy.context, armature=genea2020_rig, action=action, label="shrug",
                                    style="calm", stroke_frame=action.frame_range[0] + 30, report=notes.append)
    mine = vocabulary.load(path)
    clip = mine.find("shrug", "calm")
    assert clip["stroke"] == 20 and 0.3 <= len(clip["positions"]) / 20 <= 30 and notes
    assert "shrug" in cues_mod.load_vocabulary("").gestures() and "wave" in cues_mod.load_vocabulary("").gestures()
    job = gen.generate_gestures(bpy.context, armature=genea2020_rig, audio_path=str(SPEECH),
                                options=gen.GenerateOptions(cues=("shrug:calm@4",)), report=lambda *_: None)
    assert job.cues[0].clip["label"] == "shrug"
    errors = extension.module("ddcccae_core.common.errors")
    with pytest.raises(errors.GestureError, match="label"):
        cues_mod.add_action_clip(bpy.context, armature=genea2020_rig, action=action, label="Bad Label")
    path.unlink()


# --------------------------------------------------------------------------- batch.py

SHORT = ROOT / "tests" / "fixtures" / "speech" / "arctic_a0007.wav"  # 4.0 s


def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_batch_generate_with_cues_writes_the_take_and_bvh(tmp_path):
    from tests.support import batch
    out, bvh_out = tmp_path / "o.blend", tmp_path / "o.bvh"
    done = batch("generate", "--audio", str(SHORT), "--rig", str(GENEA2020_FBX), "--out", str(out),
                 "--bvh", str(bvh_out), "--cue", "wave-left@1.5", "--cue", "guide:active@2")
    assert done.returncode == 0, done.stderr[-2000:]
    assert out.exists() and bvh_out.exists()
    assert "cue wave-left@1.5" in done.stdout + done.stderr and "cue guide:active@2" in done.stdout + done.stderr


@pytest.mark.parametrize("cue_args, words", [
    (["--cue", "wave"], "--cue|GESTURE@SECONDS"),
    (["--cue", "wave@-1"], "--cue|>= 0"),
    (["--cue", "wave@nan"], "--cue|>= 0"),
    (["--cue", "cartwheel@2"], "unknown gesture 'cartwheel'"),
    (["--cue", "wave:sleepy@2"], "no style 'sleepy'"),
    (["--cue", "wave@9"], "outside the audio|0-3.95 s"),
    (["--cue", "wave@1.5", "--cue", "guide@2.5"], "both move the right arm"),
])
def test_batch_bad_cues_are_one_line_and_write_nothing(tmp_path, cue_args, words):
    from tests.support import batch
    (tmp_path / "o.blend").write_bytes(b"old take")
    before = _snapshot(tmp_path)
    done = batch("generate", "--audio", str(SHORT), "--rig", str(GENEA2020_FBX), "--out", str(tmp_path / "o.blend"),
                 *cue_args, cwd=tmp_path)
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("error:")]
    assert done.returncode == 2 and len(lines) == 1, done.stderr[-2000:]
    assert all(w.lower() in lines[0].lower() for w in words.split("|")), lines[0]
    assert "Traceback" not in done.stderr + done.stdout
    assert _snapshot(tmp_path) == before


def test_a_scene_listener_can_wave(tmp_path):
    """Dialogue: the guest waves while the host speaks (its own track is silent there)."""
    from tests.support import batch
    scene = tmp_path / "dialogue.toml"
    text = (ROOT / "examples" / "dialogue.toml").read_text()
    text = text.replace('rig = "genea2020_gesturer.fbx"', f'rig = "{GENEA2020_FBX}"')
    for name in ("dialogue_host.ogg", "dialogue_guest.ogg"):
        text = text.replace(f'audio = "{name}"', f'audio = "{ROOT / "examples" / name}"')
    text = text.replace('rotation = [0.0, 0.0, -60.0]', 'rotation = [0.0, 0.0, -60.0]\ncues = ["wave@1.0"]')
    scene.write_text(text)
    out = tmp_path / "d.blend"
    done = batch("scene", str(scene), "--out", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "cue wave@1" in done.stdout + done.stderr
    bad = scene.read_text().replace('cues = ["wave@1.0"]', 'cues = ["wave@1.0", "moonwalk@2"]')
    scene.write_text(bad)
    done = batch("scene", str(scene), "--out", str(tmp_path / "bad.blend"))
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("error:")]
    assert done.returncode == 2 and len(lines) == 1 and "moonwalk" in lines[0], done.stderr[-2000:]
    assert not (tmp_path / "bad.blend").exists()


# --------------------------------------------------------------------------- with the other tools

def test_a_keyed_pose_inside_a_cue_wins_and_is_reported(extension, gen, genea2020_rig):
    from mathutils import Quaternion
    pose_keys = extension.module("addon.poses")
    scene = bpy.context.scene
    scene.render.fps = 30
    rig = genea2020_rig
    gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                          options=gen.GenerateOptions(seed=2), report=lambda *_: None)
    frame = int(scene.frame_start + 3 * 30)  # inside a wave cue at 3 s
    bone = gen.RigTarget.prepare(rig).resolution.mapping["RightForeArm"]
    scene.frame_set(frame)
    q = Quaternion((0.9, 0.3, 0.2, 0.1)).normalized()
    rig.pose.bones[bone].rotation_quaternion = q
    pose_keys.key_pose(rig, [bone], frame)
    notes = []
    gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                          options=gen.GenerateOptions(seed=2, cues=("wave@3",)), report=notes.append)
    assert any("keyed poses inside its frames win" in n and bone in n for n in notes), notes
    scene.frame_set(frame)
    got = rig.pose.bones[bone].rotation_quaternion
    assert abs(abs(got.dot(q)) - 1.0) < 1e-5  # float32 keys of a unit quaternion


def test_cues_with_simplify_regenerate_range_and_bvh(extension, gen, compat, genea2020_rig, tmp_path):
    redo = extension.module("addon.regenerate")
    bvh = extension.module("ddcccae_core.motion.bvh")
    scene = bpy.context.scene
    scene.render.fps = 30
    rig = genea2020_rig
    job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                options=gen.GenerateOptions(seed=4, cues=("bow@6",), simplify=1.0),
                                report=lambda *_: None)
    # Simplify: fewer keys, and the bow is still there as Blender plays the curves
    dense = len(job._keys[1])
    curves = compat.action_fcurves(rig.animation_data.action, compat.slot_for(rig, rig.animation_data.action))
    assert max(len(fc.keyframe_points) for fc in curves) < dense
    # BVH export: the motion with the cue (20 fps, Trinity skeleton)
    out = tmp_path / "take.bvh"
    extension.module("ddcccae_core.motion.bvh_export").write_positions_bvh(out, job.positions())
    assert bvh.read_bvh(out).n_frames == len(job.positions())
    # Regenerate Range over the cue: the redo keeps the cue inside its range
    scene.frame_start, scene.frame_end = (int(v) for v in rig.animation_data.action.frame_range)
    a = int(scene.frame_start + 4 * 30)
    b = int(scene.frame_start + 8 * 30)
    notes = []
    r = redo.regenerate_range(bpy.context, armature=rig, frames=(a, b), audio_path=str(SPEECH),
                              options=gen.GenerateOptions(seed=9, cues=("bow@6",)), report=notes.append)
    assert r.new_action is not None and [pc.cue.name for pc in r.job.cues] == ["bow"]
    assert any(n.startswith("cue bow@6:") for n in notes), notes
