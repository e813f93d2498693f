"""Retargeting onto real and faithfully built rigs, judged from Blender's own posed armature.

For every rig: import it with Blender's importer (or build it from the family's bone names),
detect its bone map, solve synthetic and real (BEAT capture) motion, write each frame into
the pose bones, let Blender evaluate the pose, and compare the posed heads' directions (world
space) with the target joint directions. Also: palm normals, untouched bones, object scale
and rotation, Blender's rest matrices.
"""

import math

import numpy as np
import pytest

import addon_utils
import bpy

from tests.support import FIXTURES, GENEA2020_FBX

RIGS = FIXTURES / "rigs"
# Model space (X left, Y up, Z forward) -> Blender world (Z up, characters face -Y).
MODEL_TO_WORLD = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
FINGERS = ("Thumb", "Index", "Middle", "Ring", "Pinky")




# ---------------------------------------------------------------------------------------
# Motion

def synthetic_motion(core, n_frames=24, amplitude=35.0, seed=0):
    """Smooth random rotations on the Trinity skeleton -> (T, 45, 3) model space, cm."""
    rest = core.bvh.trinity_rest()
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n_frames)[:, None]
    ph = rng.uniform(0, 2 * np.pi, (2, rest.n_channels))
    fr = rng.uniform(0.3, 1.2, (2, rest.n_channels))
    motion = (np.sin(2 * np.pi * fr[0] * t + ph[0]) + np.sin(2 * np.pi * fr[1] * t + ph[1])) / 2 * amplitude
    motion[:, :6] = 0.0  # root stays put and upright
    moved = core.bvh.BVH(rest.names, rest.parents, rest.offsets, rest.channels, rest.end_sites,
                         rest.frame_time, motion)
    return core.bvh.upper_body_positions(moved, fps=moved.fps).astype(np.float64)


def beat_motion(core, n_frames=30):
    capture = core.bvh.read_bvh(FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh")
    pos = core.bvh.upper_body_positions(capture, fps=15.0)
    return pos[np.linspace(0, len(pos) - 1, n_frames).astype(int)].astype(np.float64)


# ---------------------------------------------------------------------------------------
# Rigs

def only_armature():
    arms = [o for o in bpy.data.objects if o.type == 'ARMATURE']
    assert len(arms) == 1, [o.name for o in arms]
    bpy.context.view_layer.objects.active = arms[0]
    return arms[0]


def import_rig(kind):
    if kind == "genea2020":
        bpy.ops.import_scene.fbx(filepath=str(GENEA2020_FBX))
    elif kind == "genea2023":
        bpy.ops.import_scene.gltf(filepath=str(RIGS / "genea2023_model" / "GENEA_Model.gltf"))
    elif kind == "robot":
        bpy.ops.import_scene.gltf(filepath=str(RIGS / "RobotExpressive.glb"))
    elif kind == "metarig":
        addon_utils.enable("rigify", default_set=True)
        bpy.ops.object.armature_human_metarig_add()
    elif kind == "rigify_rig":
        append_rigify_rig()
    else:
        build_humanoid(kind)
    return only_armature()


_RIGIFY_BLEND = {}

_GENERATE_RIGIFY = """
import sys
import bpy
import addon_utils
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("rigify", default_set=True)
bpy.ops.object.armature_human_metarig_add()
meta = bpy.context.object
bpy.ops.pose.rigify_generate()
rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE' and o is not meta)
rig.name = "rig"
bpy.data.libraries.write(sys.argv[1], {rig}, fake_user=False)
# bpy before 5.0 can hang (4.5) or crash (4.2) in its own teardown; the file is written.
sys.stdout.flush()
import os
os._exit(0)
"""


def append_rigify_rig():
    """Rigify's generated rig (from the human metarig), appended into the current scene.

    Generated once per session in a separate Python process with the same bpy (it takes
    seconds, and generation registers the rig's own UI script, which must not outlive the
    file it belongs to in this process), saved to a temporary .blend and appended from there.
    """
    import subprocess
    import sys
    import tempfile
    from pathlib import Path
    if "path" not in _RIGIFY_BLEND:
        path = Path(tempfile.mkdtemp(prefix="rigify_")) / "rigify_rig.blend"
        done = subprocess.run([sys.executable, "-c", _GENERATE_RIGIFY, str(path)],
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0 and path.is_file(), done.stdout[-2000:] + done.stderr[-2000:]
        _RIGIFY_BLEND["path"] = path
    with bpy.data.libraries.load(str(_RIGIFY_BLEND["path"]), link=False) as (_src, dst):
        dst.objects = ["rig"]
    bpy.context.scene.collection.objects.link(dst.objects[0])


def _family(kind):
    """Bone names of a rig family: spine (bottom->top), neck, head, per-side part/finger names."""
    if kind.startswith("mixamo"):
        pre = "mixamorig:" if kind == "mixamo" else ""
        return dict(root=None, hips=pre + "Hips", spine=[pre + "Spine", pre + "Spine1", pre + "Spine2"],
                    neck=[pre + "Neck"], head=pre + "Head",
                    part=lambda p, s: pre + s + {"clav": "Shoulder", "upper": "Arm", "fore": "ForeArm",
                                                 "hand": "Hand", "thigh": "UpLeg", "shin": "Leg"}[p],
                    finger=lambda f, i, s: f"{pre}{s}Hand{f}{i}", n_finger=4, twist=None, a_pose=0.0)
    if kind == "unreal":
        return dict(root="root", hips="pelvis", spine=["spine_01", "spine_02", "spine_03"],
                    neck=["neck_01"], head="head",
                    part=lambda p, s: {"clav": "clavicle", "upper": "upperarm", "fore": "lowerarm",
                                       "hand": "hand", "thigh": "thigh", "shin": "calf"}[p] + "_" + s[0].lower(),
                    finger=lambda f, i, s: f"{f.lower()}_0{i}_{s[0].lower()}", n_finger=3,
                    twist=lambda p, s: f"{p}_twist_01_{s[0].lower()}", a_pose=45.0)
    if kind == "vrm":
        return dict(root=None, hips="J_Bip_C_Hips", spine=["J_Bip_C_Spine", "J_Bip_C_Chest", "J_Bip_C_UpperChest"],
                    neck=["J_Bip_C_Neck"], head="J_Bip_C_Head",
                    part=lambda p, s: f"J_Bip_{s[0]}_" + {"clav": "Shoulder", "upper": "UpperArm", "fore": "LowerArm",
                                                          "hand": "Hand", "thigh": "UpperLeg", "shin": "LowerLeg"}[p],
                    finger=lambda f, i, s: f"J_Bip_{s[0]}_{'Little' if f == 'Pinky' else f}{i}", n_finger=3,
                    twist=None, a_pose=0.0)
    raise KeyError(kind)


def build_humanoid(kind):
    """A Z-up, -Y-facing humanoid in metres with the family's names and plausible proportions
    (rolls vary, as in real rigs); T-pose or A-pose as the family ships."""
    fam = _family(kind)
    bpy.ops.object.armature_add(enter_editmode=True)
    obj = bpy.context.object
    obj.name = kind
    eb = obj.data.edit_bones
    for b in list(eb):
        eb.remove(b)
    rng = np.random.default_rng(len(kind))

    def bone(name, head, tail, parent=None, roll=None):
        b = eb.new(name)
        b.head, b.tail = tuple(head), tuple(tail)
        b.roll = float(rng.uniform(-math.pi, math.pi)) if roll is None else roll
        if parent:
            b.parent = eb[parent]
        return name

    root = bone(fam["root"], (0, 0, 0), (0, 0.2, 0), roll=0.0) if fam["root"] else None
    hips = bone(fam["hips"], (0, 0, 0.98), (0, 0, 1.08), root)
    zs = np.linspace(1.06, 1.40, len(fam["spine"]) + 1)
    prev = hips
    for name, z0, z1 in zip(fam["spine"], zs[:-1], zs[1:]):
        prev = bone(name, (0, 0.01, z0), (0, 0.01, z1), prev)
    chest = prev
    neck_z = np.linspace(1.45, 1.56, len(fam["neck"]) + 1)
    for name, z0, z1 in zip(fam["neck"], neck_z[:-1], neck_z[1:]):
        prev = bone(name, (0, 0.0, z0), (0, 0.0, z1), prev)
    bone(fam["head"], (0, 0.0, 1.56), (0, 0.0, 1.75), prev)
    drop = math.radians(fam["a_pose"])
    for s, sign in (("Left", 1), ("Right", -1)):
        shoulder = np.array([sign * 0.17, 0.0, 1.41])

        def arm_point(dist, side_off=0.0, fwd=0.0, up=0.0):
            # along the arm (outwards, lowered by the A-pose angle), then offsets in the hand's frame
            out = np.array([sign * math.cos(drop), 0, -math.sin(drop)])
            upv = np.array([sign * math.sin(drop), 0, math.cos(drop)])
            return shoulder + dist * out + np.array([0, -fwd, 0]) + up * upv + side_off * 0

        clav = bone(fam["part"]("clav", s), (sign * 0.03, -0.02, 1.38), shoulder, chest)
        upper = bone(fam["part"]("upper", s), shoulder, arm_point(0.28), clav)
        fore = bone(fam["part"]("fore", s), arm_point(0.28), arm_point(0.53), upper)
        hand = bone(fam["part"]("hand", s), arm_point(0.53), arm_point(0.61), fore)
        if fam["twist"]:
            bone(fam["twist"]("upperarm", s), arm_point(0.14), arm_point(0.26), upper)
            bone(fam["twist"]("lowerarm", s), arm_point(0.40), arm_point(0.51), fore)
        for f, fwd in zip(FINGERS, (0.03, 0.025, 0.005, -0.015, -0.033)):
            base = 0.565 if f == "Thumb" else 0.62 - abs(fwd) * 0.5
            seg = (0.035, 0.028, 0.022, 0.018)
            p, d = hand, base
            for i in range(1, fam["n_finger"] + 1):
                up = -0.015 if f == "Thumb" else 0.0
                fw = fwd + (0.012 * i if f == "Thumb" else 0.0)
                p = bone(fam["finger"](f, i, s), arm_point(d, fwd=fw, up=up),
                         arm_point(d + seg[i - 1], fwd=fw + (0.012 if f == "Thumb" else 0), up=up), p)
                d += seg[i - 1]
        thigh = bone(fam["part"]("thigh", s), (sign * 0.09, 0, 0.95), (sign * 0.09, -0.01, 0.5), hips)
        bone(fam["part"]("shin", s), (sign * 0.09, -0.01, 0.5), (sign * 0.09, 0.02, 0.07), thigh)
    bpy.ops.object.mode_set(mode='OBJECT')
    return obj


# ---------------------------------------------------------------------------------------
# Evaluation from the posed armature

def posed_world_heads(obj, armature_mod, result, names):
    """(T, len(names), 3) world-space pose-bone heads after Blender evaluates each frame."""
    out = np.empty((len(result.quaternions), len(names), 3))
    mw = np.array(obj.matrix_world)
    for t in range(len(result.quaternions)):
        armature_mod.apply_frame(obj, result, t)
        bpy.context.view_layer.update()
        heads = np.array([obj.pose.bones[n].head for n in names])
        out[t] = heads @ mw[:3, :3].T + mw[:3, 3]
    return out


def angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.einsum("...i,...i->...", a, b), -1, 1)))


def evaluate(core, armature_mod, obj, bone_map, positions, model_to_world=MODEL_TO_WORLD):
    """Solve with the auto-detected preset (as a user gets it), pose frame by frame in Blender,
    measure: (pair errors (P, T), palm errors per side)."""
    result = armature_mod.solve(obj, positions)
    assert result.joint_of_bone == {b: j for j, b in bone_map.items()}
    joints = list(bone_map)
    heads = posed_world_heads(obj, armature_mod, result, [bone_map[j] for j in joints])
    h = {j: heads[:, i] for i, j in enumerate(joints)}
    target = positions @ model_to_world.T
    ji = core.skeleton.JOINT_INDEX
    errs = []
    for j in joints:
        c, _ = core.retarget.chain_target(j, bone_map)
        if c is not None:
            errs.append(angle_deg(h[c] - h[j], target[:, ji[c]] - target[:, ji[j]]))
    palms = {}
    for s in ("Left", "Right"):
        a = next((f"{s}Hand{f}1" for f in ("Index", "Middle") if f"{s}Hand{f}1" in h), None)
        b = next((f"{s}Hand{f}1" for f in ("Pinky", "Ring") if f"{s}Hand{f}1" in h), None)
        m = next((f"{s}Hand{f}1" for f in ("Middle", "Ring", "Index") if f"{s}Hand{f}1" in h), None)
        if a and b and m and f"{s}Hand" in h:
            hand = f"{s}Hand"
            got = np.cross(h[m] - h[hand], h[a] - h[b])
            want = np.cross(target[:, ji[m]] - target[:, ji[hand]], target[:, ji[a]] - target[:, ji[b]])
            palms[s] = angle_deg(got, want)
    return result, np.array(errs), palms


# (rig, expected preset, median bound, p95 bound, palm normals checked)
CASES = [
    ("genea2020", "Trinity / GENEA 2020", 1.0, 3.0, True),
    ("metarig", "Rigify metarig", 1.0, 3.0, True),
    ("rigify_rig", "Rigify generated rig (FK)", 1.0, 3.0, True),
    ("genea2023", "GENEA 2023 / Talking With Hands", 3.0, 6.0, True),
    ("mixamo", "Mixamo", 3.0, 6.0, True),
    ("mixamo_unprefixed", "Mixamo", 3.0, 6.0, True),
    ("unreal", "Unreal mannequin", 3.0, 6.0, True),
    ("vrm", "VRM humanoid", 3.0, 6.0, True),
    # stylised: three sibling palm bones; Palm1/Palm3 turn with the mapped Palm2 (companions)
    ("robot", "RobotExpressive", 3.0, 6.0, True),
]


@pytest.mark.parametrize("kind, preset, med, p95, palms", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("motion", ["synthetic", "beat"])
def test_posed_rig_follows_the_target_directions(core, armature, kind, preset, med, p95, palms, motion):
    obj = import_rig(kind)
    best, _ = armature.detect_bone_map(obj)
    assert best.preset == preset
    before = {pb.name: np.array(pb.matrix_basis) for pb in obj.pose.bones}
    positions = synthetic_motion(core) if motion == "synthetic" else beat_motion(core)
    result, errs, palm = evaluate(core, armature, obj, best.mapping, positions)
    assert errs.shape[0] >= 10
    report = f"{kind}/{motion}: median {np.median(errs):.4f} deg, p95 {np.percentile(errs, 95):.4f} deg"
    print(report)
    assert np.median(errs) <= med and np.percentile(errs, 95) <= p95, report
    if palms:
        assert set(palm) == {"Left", "Right"}
        for side, e in palm.items():
            assert np.median(e) <= 10.0, f"{kind} {side} palm normal median {np.median(e):.2f} deg"
    # every bone outside the map (hips, legs, twist and end bones) is exactly as it was
    driven = set(result.driven_names())
    assert driven == set(best.mapping.values()) | {c for cs in best.companions.values() for c in cs}
    if kind == "robot":
        assert best.companions == {"Palm2.L": ("Palm1.L", "Palm3.L"), "Palm2.R": ("Palm1.R", "Palm3.R")}
    for pb in obj.pose.bones:
        if pb.name not in driven:
            assert np.array_equal(np.array(pb.matrix_basis), before[pb.name]), pb.name


def test_object_scale_and_rotation_do_not_change_the_solve(core, armature):
    obj = import_rig("metarig")
    best, _ = armature.detect_bone_map(obj)
    positions = synthetic_motion(core, n_frames=8)
    plain = armature.solve(obj, positions, best.mapping)
    obj.rotation_euler = (0.0, 0.0, math.pi / 2)
    obj.scale = (0.01, 0.01, 0.01)
    bpy.context.view_layer.update()
    turned = armature.solve(obj, positions, best.mapping)
    np.testing.assert_allclose(turned.quaternions, plain.quaternions, atol=1e-12)
    # the character turns with its object: directions hold in the object's frame
    rot = np.array(obj.matrix_world)[:3, :3] / 0.01
    _, errs, _ = evaluate(core, armature, obj, best.mapping, positions, model_to_world=rot @ MODEL_TO_WORLD)
    assert np.percentile(errs, 95) < 1e-3


def test_fbx_rig_reads_as_y_up_armature_in_an_object_scaled_0_01(core, armature):
    obj = import_rig("genea2020")
    mw = np.array(obj.matrix_world)
    assert np.isclose(np.linalg.norm(mw[:3, 0]), 0.01)  # the case the solver must handle
    res = armature.solve(obj, synthetic_motion(core, 3), armature.detect_bone_map(obj)[0].mapping)
    np.testing.assert_allclose(res.model_axes, np.eye(3), atol=1e-12)  # armature data is Y-up
    assert res.unmapped_joints == ()


def test_rest_matrix_equals_blenders_bone_matrix_local(core):
    obj = import_rig("metarig")
    bpy.ops.object.mode_set(mode='EDIT')
    data = [(b.name, tuple(b.head), tuple(b.tail), b.roll) for b in obj.data.edit_bones]
    bpy.ops.object.mode_set(mode='OBJECT')
    worst = 0.0
    for name, head, tail, roll in data:
        m = core.rotations.rest_matrix(head, tail, roll)
        worst = max(worst, np.abs(m - np.array(obj.data.bones[name].matrix_local)).max())
    assert len(data) > 100 and worst < 1e-4  # float32 in Blender; a wrong roll convention is off by O(1)


def test_euler_mode_bones_get_euler_values_blender_agrees_with(core, armature):
    obj = import_rig("metarig")
    assert obj.pose.bones["shoulder.L"].rotation_mode == 'YXZ'  # as the metarig ships
    best, _ = armature.detect_bone_map(obj)
    result = armature.solve(obj, synthetic_motion(core, 6), best.mapping)
    pb = obj.pose.bones["shoulder.L"]
    for t in range(6):
        armature.apply_frame(obj, result, t)
        q = pb.rotation_euler.to_quaternion()
        want = result.quaternions[t, result.names.index("shoulder.L")]
        assert abs(abs(np.dot(np.array(q), want)) - 1.0) < 1e-6


def test_rigify_deform_bones_follow_the_fk_controls(core, armature):
    """On the generated rig the mesh follows DEF bones, which follow the controls through
    constraints: the arm's DEF chain must point where the target joints do."""
    obj = import_rig("rigify_rig")
    positions = synthetic_motion(core, n_frames=6)
    result = armature.solve(obj, positions)
    assert obj.pose.bones["upper_arm_parent.L"]["IK_FK"] == 1.0  # switched to FK by the preset
    mw = np.array(obj.matrix_world)[:3, :3]
    ji = core.skeleton.JOINT_INDEX
    pairs = [("DEF-upper_arm.L", "DEF-forearm.L", "LeftArm", "LeftForeArm"),
             ("DEF-forearm.R", "DEF-hand.R", "RightForeArm", "RightHand"),
             ("DEF-f_index.01.L", "DEF-f_index.02.L", "LeftHandIndex1", "LeftHandIndex2")]
    for t in range(len(positions)):
        armature.apply_frame(obj, result, t)
        bpy.context.view_layer.update()
        for a, b, ja, jb in pairs:
            got = mw @ (np.array(obj.pose.bones[b].head) - np.array(obj.pose.bones[a].head))
            want = MODEL_TO_WORLD @ (positions[t, ji[jb]] - positions[t, ji[ja]])
            assert angle_deg(got, want) < 0.05, (t, a, b)
