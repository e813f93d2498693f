"""Bone-map presets: loading, matching real rigs' bone names, auto-detection, user presets."""

import json
import struct

import pytest

from ddcccae_core.motion import bonemap
from ddcccae_core.common.errors import BoneMapError
from ddcccae_core.motion.skeleton import JOINTS
from tests.support import FIXTURES

RIGS = FIXTURES / "rigs"


def gltf_node_names(path):
    """Node names straight from a .gltf (JSON) or .glb (JSON chunk) file."""
    raw = path.read_bytes()
    if raw[:4] == b"glTF":
        length, kind = struct.unpack_from("<I4s", raw, 12)
        assert kind == b"JSON"
        doc = json.loads(raw[20:20 + length])
    else:
        doc = json.loads(raw)
    joints = {j for skin in doc.get("skins", []) for j in skin["joints"]}
    return [doc["nodes"][i]["name"] for i in sorted(joints)]


def trinity_names(prefix=""):
    return [prefix + n for n in ("Hips",) + JOINTS if not (prefix and n in ("Spine3", "Neck1"))]


UE4 = ["root", "pelvis", "spine_01", "spine_02", "spine_03", "neck_01", "head"] + [
    f"{b}_{s}" for s in "lr" for b in ("clavicle", "upperarm", "lowerarm", "hand", "thigh", "calf", "foot")
] + [f"{f}_0{i}_{s}" for s in "lr" for f in ("thumb", "index", "middle", "ring", "pinky") for i in (1, 2, 3)]
UE5 = [n for n in UE4 if n != "spine_03"] + ["spine_03", "spine_04", "spine_05", "neck_02"]
VROID = ["J_Bip_C_Hips", "J_Bip_C_Spine", "J_Bip_C_Chest", "J_Bip_C_UpperChest", "J_Bip_C_Neck",
         "J_Bip_C_Head"] + [f"J_Bip_{s}_{b}" for s in "LR" for b in ("Shoulder", "UpperArm", "LowerArm", "Hand")] + [
    f"J_Bip_{s}_{f}{i}" for s in "LR" for f in ("Thumb", "Index", "Middle", "Ring", "Little") for i in (1, 2, 3)]
VRM0 = ["hips", "spine", "chest", "upperChest", "neck", "head"] + [
    f"{s}{b}" for s in ("left", "right") for b in ("Shoulder", "UpperArm", "LowerArm", "Hand")] + [
    f"{s}{f}{p}" for s in ("left", "right") for f in ("Thumb", "Index", "Middle", "Ring", "Little")
    for p in ("Proximal", "Intermediate", "Distal")]


@pytest.fixture(scope="module")
def presets():
    return bonemap.load_presets()


def test_bundled_presets_load_with_unique_names(presets):
    names = [p.name for p in presets]
    assert len(names) == len(set(names)) == 9  # bandai_namco.json: the gesture vocabulary's capture
    for p in presets:
        assert p.source.parent == bonemap.BUNDLED_DIR and not p.user and p.description
        assert list(p.joints) == [j for j in JOINTS if j in p.joints]  # skeleton order


@pytest.mark.parametrize("bones, preset, score, unmapped", [
    (trinity_names(), "Trinity / GENEA 2020", 45, ()),
    (trinity_names("mixamorig:"), "Mixamo", 43, ("Spine3", "Neck1")),
    ([n for n in trinity_names() if n not in ("Spine3", "Neck1")], "Mixamo", 43, ("Spine3", "Neck1")),
    (UE4, "Unreal mannequin", 43, ("Spine2", "Neck1")),
    (UE5, "Unreal mannequin", 45, ()),
    (VROID, "VRM humanoid", 43, ("Spine1", "Neck1")),
    (VRM0, "VRM humanoid", 43, ("Spine1", "Neck1")),
])
def test_detect_picks_the_family_and_reports_unmapped(presets, bones, preset, score, unmapped):
    best, ranking = bonemap.detect(bones, presets)
    assert (best.preset, best.score, best.unmapped) == (preset, score, unmapped)
    assert set(best.mapping.values()) <= set(bones)
    assert ranking[0] is best and len(ranking) == len(presets)


def test_detect_on_the_real_genea2023_character(presets):
    bones = gltf_node_names(RIGS / "genea2023_model" / "GENEA_Model.gltf")
    best, _ = bonemap.detect(bones, presets)
    assert best.preset == "GENEA 2023 / Talking With Hands"
    assert best.unmapped == ("Neck1",)
    assert best.mapping["LeftHand"] == "b_l_wrist" and best.mapping["RightHandPinky3"] == "b_r_pinky3"


def test_detect_on_the_real_robot(presets):
    bones = gltf_node_names(RIGS / "RobotExpressive.glb")
    best, _ = bonemap.detect(bones, presets)
    assert best.preset == "RobotExpressive" and best.score == 28
    assert {"Spine1", "Spine2", "Neck1", "LeftHandPinky1", "RightHandIndex3"} <= set(best.unmapped)
    assert best.mapping["RightHand"] == "Palm2.R"


def test_matching_ignores_case_and_namespaces_but_never_guesses(presets):
    trinity = next(p for p in presets if p.name.startswith("Trinity"))
    res = bonemap.resolve(trinity, ["Armature|spine", "LEFTARM", "Character:RightArm"])
    assert res.mapping == {"Spine": "Armature|spine", "RightArm": "Character:RightArm",
                           "LeftArm": "LEFTARM"}
    # two bones that both match loosely: neither is picked, an exact one always is
    res = bonemap.resolve(trinity, ["a:LeftArm", "b:LeftArm"])
    assert "LeftArm" not in res.mapping
    res = bonemap.resolve(trinity, ["a:LeftArm", "LeftArm"])
    assert res.mapping["LeftArm"] == "LeftArm"


def test_alternative_spellings_in_order_and_each_bone_once():
    p = bonemap.parse_preset({"name": "t", "sides": {"s": ["L", "R"]}, "joints": {
        "Spine3": ["chest", "spine_03"], "Spine2": ["spine_02"], "{Side}Arm": ["arm.{s}", "upperarm_{s}"]}})
    assert p.joints["LeftArm"] == ("arm.L", "upperarm_L") and p.joints["RightArm"] == ("arm.R", "upperarm_R")
    res = bonemap.resolve(p, ["spine_03", "spine_02", "upperarm_L", "arm.R"])
    assert res.mapping == {"Spine2": "spine_02", "Spine3": "spine_03", "RightArm": "arm.R",
                           "LeftArm": "upperarm_L"}


@pytest.mark.parametrize("data, message", [
    ({"name": "x", "joints": {"Pelvis": ["hip"]}}, "unknown joint 'Pelvis'"),
    ({"name": "x", "sides": {"s": ["L", "R"]}, "joints": {"{Side}Arm": ["a.{s}"], "LeftArm": ["b"]}},
     "joint 'LeftArm' is listed twice"),
    ({"name": "x", "joints": {"Spine": ["torso"], "Spine1": ["torso"]}},
     "bone name 'torso' is given for two joints: Spine and Spine1"),
    ({"name": "x", "joints": {"{Side}Arm": ["arm.{s}"]}}, r"uses \{s\}, which \"sides\" does not define"),
    ({"name": "x", "sides": {"s": ["L", "R"]}, "joints": {"Head": ["head.{s}"]}}, "on the midline"),
    ({"name": "", "joints": {"Head": ["h"]}}, "non-empty \"name\""),
    ({"name": "x", "joints": {}}, "has no \"joints\""),
    ({"name": "x", "joints": {"Head": [3]}}, "expected a bone name"),
    ({"name": "x", "format": 7, "joints": {"Head": "h"}}, "unsupported bone map format 7"),
    ({"name": "x", "sides": {"s": ["L"]}, "joints": {"Head": "h"}}, r"\[left, right\]"),
])
def test_bad_presets_get_one_clear_error_naming_the_file(tmp_path, data, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(BoneMapError, match=message) as err:
        bonemap.load_preset(path)
    assert str(path) in str(err.value)


def test_unreadable_preset_files(tmp_path):
    with pytest.raises(BoneMapError, match="not found"):
        bonemap.load_preset(tmp_path / "nope.json")
    bad = tmp_path / "broken.json"
    bad.write_text('{"name": "x",\n "joints": {')
    with pytest.raises(BoneMapError, match=r"broken.json: not valid JSON \(line 2"):
        bonemap.load_preset(bad)


def test_strict_resolution_names_missing_bones_and_detect_without_match(presets):
    p = bonemap.preset_from_mapping("mine", {"LeftArm": "arm_L", "Head": "skull"})
    with pytest.raises(BoneMapError, match=r"does not have: Head -> 'skull'"):
        bonemap.resolve(p, ["arm_L", "root"], strict=True)
    assert bonemap.resolve(p, ["arm_L", "skull"], strict=True).score == 2
    with pytest.raises(BoneMapError, match=r"no bone map preset matches this armature \(3 bones: 'Bone'"):
        bonemap.detect(["Bone", "Bone.001", "Bone.002"], presets)


def test_user_presets_are_saved_atomically_and_listed_after_the_bundled(tmp_path):
    user = tmp_path / "extensions" / "user_default" / "ddcccae" / "bonemaps"
    p = bonemap.preset_from_mapping("My robot / v2", {"Spine": "torso", "LeftArm": "arm.L"}, "test")
    path = bonemap.save_user_preset(user, p)
    assert path.parent == user and path.name == "My_robot_v2.json"
    assert [x.name for x in user.iterdir()] == ["My_robot_v2.json"]  # no temporary file left
    listed = bonemap.load_presets(user)
    assert listed[-1].name == "My robot / v2" and listed[-1].user and listed[-1].exact
    assert listed[-1].joints == {"Spine": ("torso",), "LeftArm": ("arm.L",)}
    assert [x.name for x in listed[:-1]] == [x.name for x in bonemap.load_presets()]
    with pytest.raises(BoneMapError, match="exists"):
        bonemap.save_user_preset(user, p)
    bonemap.save_user_preset(user, p, overwrite=True)
    with pytest.raises(BoneMapError, match="name of a bundled bone map"):
        bonemap.save_user_preset(user, bonemap.preset_from_mapping("mixamo", {"Spine": "s"}))
    with pytest.raises(BoneMapError, match="not into the bundled presets"):
        bonemap.save_user_preset(bonemap.BUNDLED_DIR, bonemap.preset_from_mapping("x", {"Spine": "s"}))
    assert sorted(x.name for x in bonemap.BUNDLED_DIR.glob("*.json")) == sorted(
        x.source.name for x in bonemap.load_presets())


def test_duplicate_preset_names_and_broken_user_files(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"name": "Mixamo", "joints": {"Head": "h"}}))
    with pytest.raises(BoneMapError, match=r"two bone maps are named 'Mixamo': .*mixamo.json and .*a.json"):
        bonemap.load_presets(tmp_path)
    (tmp_path / "b.json").write_text("{")
    (tmp_path / "c.json").write_text(json.dumps({"name": "fine", "joints": {"Head": "h"}}))
    errors = []
    listed = bonemap.load_presets(tmp_path, errors=errors)
    assert listed[-1].name == "fine" and len(errors) == 2
    assert "b.json: not valid JSON" in errors[0] and "two bone maps are named 'Mixamo'" in errors[1]


def test_control_rig_fields_parse_and_resolve(presets):
    rigify = next(p for p in presets if p.name == "Rigify generated rig (FK)")
    assert rigify.mapped_parents
    assert rigify.pose_properties["upper_arm_parent.L"] == {"IK_FK": 1.0, "FK_limb_follow": 0.0}
    assert rigify.pose_properties["torso"] == {"neck_follow": 1.0, "head_follow": 1.0}
    bones = ["torso", "upper_arm_parent.L", "spine_fk.002", "spine_fk.003", "upper_arm_fk.L"]
    res = bonemap.resolve(rigify, bones)
    assert res.mapped_parents and set(res.pose_properties) == {"torso", "upper_arm_parent.L"}
    robot = next(p for p in presets if p.name == "RobotExpressive")
    assert robot.companions["LeftHand"] == ("Palm1.L", "Palm3.L")
    res = bonemap.resolve(robot, ["Palm2.L", "Palm1.L", "Palm2.R"])
    assert res.companions == {"Palm2.L": ("Palm1.L",)}  # only bones that exist, only for mapped joints


@pytest.mark.parametrize("extra, message", [
    ({"companions": {"LeftHand": ["palm.L"]}}, "companions given for joints the map does not list: LeftHand"),
    ({"companions": {"Head": ["head"]}}, r"bone name 'head' is given for two joints: Head and Head \(companion\)"),
    ({"pose_properties": {"torso": {"follow": "yes"}}}, r"pose_properties of 'torso': expected \{property: number\}"),
    ({"pose_properties": {"arm.{x}": {"a": 1}}}, r"uses \{x\}, which \"sides\" does not define"),
    ({"pose_properties": [1]}, "must map bone names"),
])
def test_bad_control_rig_fields(extra, message):
    with pytest.raises(BoneMapError, match=message):
        bonemap.parse_preset({"name": "x", "joints": {"Head": ["head"]}, **extra}, "rig.json")
