"""Bone-map editing in the UI: detect, edit a row, save as a user preset (into the extension's
user folder, never its own folder), see it next to the bundled presets, apply it elsewhere."""

from pathlib import Path

import numpy as np
import pytest

import bpy

from tests.blender.test_retarget_rigs import import_rig


@pytest.fixture
def ui(extension):
    return extension.module("addon.ui.bonemap_ui")


@pytest.fixture
def user_dir(extension):
    path = Path(bpy.utils.extension_path_user(extension.package, path="bonemaps", create=True))
    for f in path.glob("*.json"):
        f.unlink()
    yield path
    for f in path.glob("*.json"):
        f.unlink()


def rows(obj):
    return {r.joint: r.bone for r in obj.data.ddcccae_bonemap.rows}


def test_detect_fills_45_rows_and_reports_the_unmapped(ui):
    obj = import_rig("mixamo")
    assert bpy.ops.ddcccae.bonemap_detect() == {'FINISHED'}
    r = rows(obj)
    assert len(r) == 45 and r["LeftArm"] == "mixamorig:LeftArm" and r["Spine3"] == "" and r["Neck1"] == ""
    assert ui.bone_map_of(obj) == {j: b for j, b in r.items() if b}


def test_edit_save_and_reuse_a_user_preset(ui, armature, extension, user_dir):
    obj = import_rig("metarig")
    bpy.ops.ddcccae.bonemap_detect()
    pg = obj.data.ddcccae_bonemap
    row = next(r for r in pg.rows if r.joint == "Spine2")
    assert row.bone == ""
    # the user puts spine.002 on Spine2 instead of Spine1, and drops the head
    next(r for r in pg.rows if r.joint == "Spine1").bone = ""
    row.bone = "spine.002"
    next(r for r in pg.rows if r.joint == "Head").bone = ""
    pg.save_name = "My metarig"
    assert bpy.ops.ddcccae.bonemap_save_preset() == {'FINISHED'}
    saved = user_dir / "My_metarig.json"
    assert saved.is_file()
    install_dir = Path(extension.module().__file__).resolve().parent
    assert install_dir not in saved.resolve().parents and not list(install_dir.rglob("My_metarig.json"))
    # listed after the bundled presets, marked as the user's
    listed = armature.load_presets()
    assert listed[-1].name == "My metarig" and listed[-1].user
    items = ui._preset_items(pg, bpy.context)
    assert ("My metarig", "My metarig (user)") == items[-1][:2]
    # apply it on a second metarig
    bpy.ops.wm.read_homefile(use_empty=True)
    other = import_rig("metarig")
    other.data.ddcccae_bonemap.preset = "My metarig"
    assert bpy.ops.ddcccae.bonemap_apply_preset() == {'FINISHED'}
    mapping = ui.bone_map_of(other)
    assert mapping["Spine2"] == "spine.002" and "Spine1" not in mapping and "Head" not in mapping
    result = armature.solve(other, np.zeros((2, 45, 3)), mapping,
                            model_axes=np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]))
    assert "spine.006" not in result.driven_names() and "spine.002" in result.driven_names()


def test_save_refuses_bundled_names_and_missing_bones(ui, user_dir):
    obj = import_rig("mixamo")
    bpy.ops.ddcccae.bonemap_detect()
    pg = obj.data.ddcccae_bonemap
    pg.save_name = "Mixamo"
    with pytest.raises(RuntimeError, match="name of a bundled bone map"):
        bpy.ops.ddcccae.bonemap_save_preset()
    pg.save_name = "typo"
    next(r for r in pg.rows if r.joint == "LeftHand").bone = "mixamorig:LeftHandd"
    with pytest.raises(RuntimeError, match=r"does not have: LeftHand -> 'mixamorig:LeftHandd'"):
        bpy.ops.ddcccae.bonemap_save_preset()
    with pytest.raises(ui.BoneMapError, match="LeftHandd"):
        ui.bone_map_of(obj)
    assert list(user_dir.glob("*.json")) == []  # nothing written


def test_operators_need_an_armature_and_the_ui_is_registered(ui):
    bpy.ops.mesh.primitive_cube_add()
    assert not bpy.ops.ddcccae.bonemap_detect.poll()
    import_rig("mixamo")
    assert bpy.ops.ddcccae.bonemap_detect.poll()
    assert hasattr(bpy.types, "DDCCCAE_PT_bonemap") and hasattr(bpy.types, "DDCCCAE_UL_bonemap")
    assert "ddcccae_bonemap" in bpy.types.Armature.bl_rna.properties
