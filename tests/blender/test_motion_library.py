"""Gestures ▸ Motion Library in Blender: libraries built from an armature's actions and from BVH
files, listed, chosen, removed, and used by Generate Gestures; bad input refused with the scene
and the library folder as they were."""

import shutil

import bpy
import numpy as np
import pytest

from tests.support import FIXTURES

SPEECH = FIXTURES / "speech" / "arctic_a0009.wav"
BEAT_BVH = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"
ARM_BONES = ("LeftArm", "LeftForeArm", "RightArm", "RightForeArm")


@pytest.fixture
def lib(extension):
    """The add-on's library modules, with an empty user library folder for each test."""
    class Lib:
        build = extension.module("addon.library_build")
        files = extension.module("addon.library_files")
        generate = extension.module("addon.generate")
        core = extension.module("ddcccae_core.matching.library")
        errors = extension.module("ddcccae_core.common.errors")
        keyframes = extension.module("addon.keyframes")
        properties = extension.module("addon.ui.properties")
        operators = extension.module("addon.ui.operators")
        retarget = extension.module("ddcccae_core.motion.retarget")
        skeleton = extension.module("ddcccae_core.motion.skeleton")
    folder = Lib.files.user_library_dir()
    shutil.rmtree(folder, ignore_errors=True)
    yield Lib
    shutil.rmtree(folder, ignore_errors=True)


def _axis_angle_quats(axis, angles):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    half = 0.5 * np.asarray(angles)
    return np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axis], axis=1)


def _key_arms(lib, rig, name, n_frames, *, start=1, bones=ARM_BONES):
    """A hand-made gesture: the arms swing up and down and the forearms bend, keyed on every
    frame from ``start`` (quaternions, through the add-on's own key writer)."""
    t = np.arange(n_frames) / 20.0
    quats = []
    for i, bone in enumerate(bones):
        angle = 0.6 * np.sin(2 * np.pi * (0.4 + 0.15 * i) * t + i)
        quats.append(_axis_angle_quats((1, 0, 0.3 * i), angle))
    quats = np.stack(quats, axis=1)
    frames = start + np.arange(n_frames, dtype=float)
    return lib.keyframes.write_rotation_keys(rig, name, list(bones), frames, quats, keep_previous="FAKE_USER")


def _state(rig):
    scene = bpy.context.scene
    ad = rig.animation_data
    pose = np.array([tuple(pb.rotation_quaternion) + tuple(pb.location) for pb in rig.pose.bones])
    return (scene.frame_current, ad.action.name if ad and ad.action else None,
            ad.use_nla if ad else None, len(bpy.data.actions), pose.round(9).tobytes())


def _world_to_model(v):
    """Blender world (Z up, the character faces -Y, its left is +X) -> model space (BVH axes:
    X left, Y up, Z forward). Written out here, independent of the add-on's conversion."""
    return np.array([v[0], v[2], -v[1]])


def _angle(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return np.degrees(np.arccos(np.clip(a @ b, -1, 1)))


def test_library_from_an_action_holds_the_armatures_motion(lib, genea2020_rig, compat):
    rig, scene = genea2020_rig, bpy.context.scene
    scene.render.fps, scene.render.fps_base = 20, 1.0
    action = _key_arms(lib, rig, "swing", 60)
    scene.frame_set(7)
    rig.pose.bones["Head"].rotation_quaternion = (0.9, 0.1, 0.0, 0.0)  # a pose not keyed
    before = _state(rig)

    progress = []
    path = lib.build.build_from_actions(bpy.context, armature=rig, actions=[action], name="swing lib",
                                        mirror=False, report=lambda *_: None, progress=progress.append)
    assert _state(rig) == before  # frame, action, NLA setting and the unkeyed pose all back
    assert path == lib.files.user_library_dir() / "swing lib.npz" and path.is_file()
    assert progress and progress == sorted(progress) and progress[-1] == 1.0

    library = lib.core.load(path)
    assert library.n_clips == 1 and library.n_frames == 60  # 20 fps scene: one sample per frame
    assert library.joint_mask.all()  # the GENEA 2020 character carries all 45 joints
    assert library.manifest["sources"][0]["name"] == f"{rig.name}: swing"
    # The library's arm directions are the posed armature's, in model space.
    joints = lib.skeleton.JOINTS
    worst = 0.0
    for k in (0, 13, 37, 59):
        scene.frame_set(1 + k)
        ev = rig.evaluated_get(bpy.context.evaluated_depsgraph_get())
        mw = np.array(rig.matrix_world)
        for a, b in (("LeftArm", "LeftForeArm"), ("LeftForeArm", "LeftHand"),
                     ("RightArm", "RightForeArm"), ("RightForeArm", "RightHand"), ("Spine", "Neck")):
            head = {n: (mw @ np.append(np.array(ev.pose.bones[n].head), 1.0))[:3] for n in (a, b)}
            want = _world_to_model(head[b] - head[a])
            got = library.positions[k, joints.index(b)] - library.positions[k, joints.index(a)]
            worst = max(worst, _angle(want, got))
    assert worst < 0.5, worst
    # Centimetres: the character's upper arm is about 25-35 cm long.
    upper = np.linalg.norm(library.positions[0, joints.index("LeftForeArm")] - library.positions[0, joints.index("LeftArm")])
    assert 15 < upper < 50, upper


def test_a_rig_without_fingers_gives_a_masked_library_resampled_to_20_fps(lib, genea2020_rig):
    rig, scene = genea2020_rig, bpy.context.scene
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    for bone in [b for b in rig.data.edit_bones if "Hand" in b.name and b.name[-1].isdigit()]:
        rig.data.edit_bones.remove(bone)
    bpy.ops.object.mode_set(mode="OBJECT")
    scene.render.fps = 30
    action = _key_arms(lib, rig, "swing", 91)  # 3 s at 30 fps
    path = lib.build.build_from_actions(bpy.context, armature=rig, actions=[action], name="no fingers",
                                        mirror=True, report=lambda *_: None)
    library = lib.core.load(path)
    assert library.n_clips == 2  # the clip and its mirror
    assert library.n_frames == 2 * 61  # 3 s at 20 fps, twice
    fingers = [j for j in lib.skeleton.JOINTS if "Hand" in j and j[-1].isdigit()]
    mask = dict(zip(lib.skeleton.JOINTS, library.joint_mask))
    assert not any(mask[j] for j in fingers) and all(mask[j] for j in lib.skeleton.JOINTS if j not in fingers)
    assert np.isfinite(library.positions).all()


def test_generate_gestures_draws_from_the_users_library(lib, genea2020_rig, compat):
    rig, scene = genea2020_rig, bpy.context.scene
    scene.render.fps = 20
    action = _key_arms(lib, rig, "swing", 120)
    lib.build.build_from_actions(bpy.context, armature=rig, actions=[action], name="mine",
                                 mirror=False, report=lambda *_: None)
    gen = lib.generate
    job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                options=gen.GenerateOptions(library="mine", keep_previous="FAKE_USER"),
                                report=lambda *_: None)
    new = rig.animation_data.action
    assert new is not action and new.name.startswith("arctic_a0009")
    assert len({fc.data_path for fc in compat.action_fcurves(new, compat.active_slot(rig))}) == 45

    # Every generated frame's arms are (blends of) poses of this library, not of the bundled one.
    arms = [lib.skeleton.JOINTS.index(j) for j in ("LeftForeArm", "LeftHand", "RightForeArm", "RightHand")]
    pos = job.positions()[:, arms].reshape(len(job.positions()), -1)
    own = lib.core.load(lib.files.user_library_path("mine")).positions[:, arms].reshape(-1, len(arms) * 3)
    bundled = lib.core.load().positions[::4, arms].reshape(-1, len(arms) * 3)

    def nearest(frames, library):
        return np.sqrt(((frames[:, None] - library[None]) ** 2).sum(-1)).min(axis=1)

    assert np.median(nearest(pos, own)) < 0.5 * np.median(nearest(pos, bundled))


def test_an_action_from_generate_gestures_becomes_a_library_with_the_same_motion(lib, genea2020_rig):
    """Generate Gestures keys the rig; sampling that action gives back the generated motion:
    the round trip positions -> rotations (retarget) -> posed bones -> positions."""
    rig, scene = genea2020_rig, bpy.context.scene
    scene.render.fps = 20
    gen = lib.generate
    job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                options=gen.GenerateOptions(start_frame=1), report=lambda *_: None)
    path = lib.build.build_from_actions(bpy.context, armature=rig, actions=[job.action], name="round trip",
                                        mirror=False, report=lambda *_: None)
    library = lib.core.load(path)
    generated = job.positions()
    assert library.n_frames == len(generated)
    joints, parents = lib.skeleton.JOINTS, lib.skeleton.PARENTS
    chain = lib.retarget.CHAIN_CHILDREN
    # The directions the retargeting reproduces exactly: each bone towards the next joint of
    # its chain (a branch off it, e.g. the thumb from the hand, follows only the twist).
    pairs = [(int(parents[j]), j) for j in range(45)
             if parents[j] >= 0 and chain[joints[parents[j]]][:1] == (joints[j],)]
    assert len(pairs) == 34  # docs/retarget.md: 34 such pairs on this character
    angles = np.array([[_angle(generated[t, b] - generated[t, a], library.positions[t, b] - library.positions[t, a])
                        for a, b in pairs] for t in range(0, len(generated), 5)])
    assert angles.max() < 0.1, angles.max()


def test_a_bvh_imported_by_blender_gives_the_library_built_from_the_file(lib):
    """The BEAT take through Blender's BVH importer (a centimetre capture read at scale 1:
    an armature about 180 units tall, keyed at the file's 15 fps) sampled from its action
    equals the library ``library.build`` makes from the file itself."""
    bpy.ops.import_anim.bvh(filepath=str(BEAT_BVH), update_scene_fps=True, update_scene_duration=True)
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    scene = bpy.context.scene
    assert scene.render.fps / scene.render.fps_base == pytest.approx(15.0)
    path = lib.build.build_from_actions(bpy.context, armature=rig, actions=[rig.animation_data.action],
                                        name="imported", mirror=False, report=lambda *_: None)
    sampled = lib.core.load(path)
    direct = lib.core.build([BEAT_BVH])
    assert abs(sampled.n_frames - direct.n_frames) <= 1
    n = min(sampled.n_frames, direct.n_frames)
    error = np.linalg.norm(sampled.positions[:n] - direct.positions[:n], axis=-1)
    assert np.median(error) < 0.05 and error.max() < 0.5, (np.median(error), error.max())  # centimetres


def test_libraries_are_listed_chosen_and_removed(lib, genea2020_rig):
    rig, scene = genea2020_rig, bpy.context.scene
    scene.render.fps = 20
    action = _key_arms(lib, rig, "swing", 40)
    for name in ("Beta", "alpha"):
        assert bpy.ops.ddcccae.library_from_actions(name=name, mirror=False,
                                                    actions=[{"name": action.name, "use": True}]) == {'FINISHED'}
    assert [e.name for e in lib.files.user_libraries()] == ["alpha", "Beta"]
    props = lib.properties.settings(scene)
    assert props.library == "alpha"  # the library just built is the scene's choice
    items = [item[0] for item in lib.properties.library_items(props, bpy.context)]
    assert items[0] == "BUNDLED" and {"alpha", "Beta"} <= set(items)

    props.library_choice = "Beta"
    assert props.library == "Beta"
    assert lib.operators.options_from_scene(bpy.context).library == "Beta"
    props.library_choice = "BUNDLED"
    assert props.library == "" and lib.operators.options_from_scene(bpy.context).library == ""
    assert bpy.ops.ddcccae.library_use(name="Beta") == {'FINISHED'} and props.library == "Beta"

    assert bpy.ops.ddcccae.library_remove(name="Beta") == {'FINISHED'}
    assert [e.name for e in lib.files.user_libraries()] == ["alpha"]
    assert props.library == ""  # back to the bundled library
    with pytest.raises(RuntimeError, match="no user library named 'Beta'"):
        bpy.ops.ddcccae.library_remove(name="Beta")
    with pytest.raises(RuntimeError, match="exists already"):
        bpy.ops.ddcccae.library_from_actions(name="alpha", actions=[{"name": action.name, "use": True}])


def test_library_from_bvh_files_through_the_operator(lib):
    result = bpy.ops.ddcccae.library_from_files(directory=str(BEAT_BVH.parent), files=[{"name": BEAT_BVH.name}],
                                                name="beat", mirror=False)
    assert result == {'FINISHED'}
    library = lib.core.load(lib.files.user_library_path("beat"))
    assert library.n_clips == 1 and library.manifest["sources"][0]["name"] == BEAT_BVH.name
    bundled = lib.core.load()  # the take, its mirror, and idle motion derived from it (+ mirror)
    ulp = np.spacing(np.abs(bundled.clip(0)))  # the shipped file was built on another machine
    assert library.positions.shape == bundled.clip(0).shape
    assert (np.abs(library.positions - bundled.clip(0)) <= ulp).all()


# --------------------------------------------------------------------------------- bad input


def test_an_action_without_keys_on_mapped_bones_is_refused(lib, genea2020_rig):
    rig = genea2020_rig
    legs = _key_arms(lib, rig, "walk", 30, bones=("LeftUpLeg", "RightUpLeg"))
    before = _state(rig)
    with pytest.raises(lib.errors.LibraryError, match="'walk' has no keys on the mapped bones"):
        lib.build.build_from_actions(bpy.context, armature=rig, actions=[legs], name="legs",
                                     report=lambda *_: None)
    assert _state(rig) == before
    assert not lib.files.user_libraries()


def test_an_armature_without_mapped_arms_is_refused(lib):
    data = bpy.data.armatures.new("spine only")
    arm = bpy.data.objects.new("spine only", data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    parent = None
    for i, name in enumerate(("Hips", "Spine", "Spine1", "Neck", "Head")):
        b = data.edit_bones.new(name)
        b.head, b.tail, b.parent = (0, 0, i * 0.2), (0, 0, i * 0.2 + 0.2), parent
        parent = b
    bpy.ops.object.mode_set(mode="OBJECT")
    action = _key_arms(lib, arm, "nod", 20, bones=("Neck",))
    with pytest.raises(lib.errors.LibraryError, match="a library needs both arms"):
        lib.build.build_from_actions(bpy.context, armature=arm, actions=[action], name="x",
                                     report=lambda *_: None)
    assert not lib.files.user_libraries()


def test_unknown_style_or_library_and_corrupt_files_change_nothing(lib, genea2020_rig):
    rig, gen = genea2020_rig, lib.generate
    rig.animation_data_create()
    before = _state(rig)

    def run(**options):
        gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                              options=gen.GenerateOptions(**options), report=lambda *_: None)

    with pytest.raises(lib.errors.GestureError, match="style must be one of matched, model"):
        run(style="fancy")
    with pytest.raises(lib.errors.LibraryError, match="no motion library 'nope'"):
        run(library="nope")
    with pytest.raises(lib.errors.GestureError, match="variety must be a number from 0 to 1"):
        run(variety=1.5)
    with pytest.raises(lib.errors.GestureError, match="seed must be an integer"):
        run(seed=-1)
    with pytest.raises(lib.errors.GestureError, match="used by style 'matched' only"):
        run(style="model", library="nope")

    folder = lib.files.user_library_dir(create=True)
    garbage = folder / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    truncated = folder / "truncated.npz"
    truncated.write_bytes(lib.core.BUNDLED_LIBRARY.read_bytes()[:5000])
    for bad in (garbage, truncated):
        content = bad.read_bytes()
        with pytest.raises(lib.errors.LibraryError, match=bad.name):
            run(library=bad.stem)
        with pytest.raises(lib.errors.LibraryError, match=bad.name):
            run(library=str(bad))
        assert bad.read_bytes() == content
    assert _state(rig) == before


class _Event:
    def __init__(self, type_):
        self.type = type_


def _modal_driver(extension, op_name, work, **attrs):
    """The build operator's modal code on a stand-in for its instance (no event loop in
    background mode, so the test sends TIMER and ESC itself)."""
    op = getattr(extension.module("addon.ui.library_ui"), op_name)

    class Driver:
        _timer = None
        _work = work
        name = "cancelled"
        mirror = False
        _stop, _cancel_work, _finish_work, modal = op._stop, op._cancel_work, op._finish_work, op.modal
        _other_event = op._other_event

        def __init__(self):
            self.reports = []
            for k, v in attrs.items():
                setattr(self, k, v)

        def report(self, kind, message):
            self.reports.append((set(kind), message))

    return Driver()


def test_esc_during_a_build_from_actions_writes_nothing_and_restores_the_scene(lib, extension, genea2020_rig):
    rig, ctx = genea2020_rig, bpy.context
    ctx.scene.render.fps = 20
    action = _key_arms(lib, rig, "swing", 50)
    other = bpy.data.actions.new("hand-made")
    extension.module("addon.compat").assign_action(rig, other)
    ctx.scene.frame_set(3)
    before = _state(rig)
    path = lib.build.output_path("cancelled")
    sampler = lib.build.ActionSampler(ctx, rig, [action], frames_per_step=4)
    op = _modal_driver(extension, "DDCCCAE_OT_library_from_actions", sampler, _path=path)
    assert op.modal(ctx, _Event('TIMER')) == {'RUNNING_MODAL'}
    assert 0 < sampler.progress < 1
    assert rig.animation_data.action == action  # being sampled
    assert op.modal(ctx, _Event('MOUSEMOVE')) == {'RUNNING_MODAL'}  # hands off while it plays
    assert op.modal(ctx, _Event('ESC')) == {'CANCELLED'}
    assert op.reports == [({'WARNING'}, "Library build cancelled: nothing was written")]
    assert _state(rig) == before
    assert not path.exists() and not list(path.parent.iterdir())

    # The same build run to the end writes the library.
    sampler = lib.build.ActionSampler(ctx, rig, [action], frames_per_step=4)
    op = _modal_driver(extension, "DDCCCAE_OT_library_from_actions", sampler, _path=path)
    result, steps = {'RUNNING_MODAL'}, 0
    while result == {'RUNNING_MODAL'}:
        result = op.modal(ctx, _Event('TIMER'))
        steps += 1
    assert result == {'FINISHED'} and steps == 13 and path.is_file()  # 50 frames, 4 per step
    assert _state(rig) == before


def test_esc_during_a_build_from_bvh_files_writes_nothing(lib, extension):
    ctx = bpy.context
    work = lib.build.FileBuild([BEAT_BVH], name="cancelled")
    op = _modal_driver(extension, "DDCCCAE_OT_library_from_files", work)
    assert op.modal(ctx, _Event('ESC')) == {'CANCELLED'}
    assert work.result is None and not list(lib.files.user_library_dir().iterdir())


def test_a_cancelled_synchronous_build_writes_nothing(lib, genea2020_rig):
    rig = genea2020_rig
    action = _key_arms(lib, rig, "swing", 40)
    before = _state(rig)
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 1

    with pytest.raises(lib.core.LibraryCancelled):
        lib.build.build_from_actions(bpy.context, armature=rig, actions=[action], name="x",
                                     report=lambda *_: None, cancel=cancel)
    assert _state(rig) == before and not lib.files.user_libraries()
