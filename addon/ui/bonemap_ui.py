# SPDX-License-Identifier: GPL-3.0-or-later
"""Bone-map editing: a list of joint -> bone pickers on each armature, presets in and out.

The map is stored on the armature data (``Armature.ddcccae_bonemap``, saved with the .blend):
45 rows, one per model joint, each naming a bone of that armature (empty = not driven).
Panel: Properties editor > Armature > "Gesture Bone Map". Operators:

* ``ddcccae.bonemap_detect``: fill the rows from the preset that maps the most bones;
  reports the preset, the score and the joints left unmapped.
* ``ddcccae.bonemap_apply_preset``: fill the rows from the chosen preset (bundled or user).
* ``ddcccae.bonemap_save_preset``: save the rows as a user preset in the extension's user
  folder (``bpy.utils.extension_path_user(<extension>, path="bonemaps")``), never in the
  extension's own folder; it then shows up next to the bundled presets.

:func:`bone_map_of` is what the Generate operator calls: the edited rows if any, else the
auto-detected map.
"""

from __future__ import annotations

import json

import bpy

from .. import armature
from ...ddcccae_core.motion import bonemap
from ...ddcccae_core.common.errors import BoneMapError, GestureError
from ...ddcccae_core.motion.skeleton import JOINTS

# Blender keeps only pointers to enum item strings returned by callbacks: hold them here.
_preset_items_cache: list[tuple[str, str, str]] = []


def _preset_items(_self, _context):
    errors: list[str] = []
    try:
        presets = armature.load_presets(errors)
    except GestureError as err:  # a broken bundled preset: show it rather than nothing
        presets, errors = [], [str(err)]
    items = [(p.name, p.name + (" (user)" if p.user else ""), p.description or p.name)
             for p in presets]
    _preset_items_cache[:] = items or [("", "(no presets)", "; ".join(errors))]
    return _preset_items_cache


class DDCCCAE_PG_bonemap_row(bpy.types.PropertyGroup):
    """One model joint and the bone that plays it."""

    joint: bpy.props.StringProperty(name="Joint", description="Joint of the 45-joint model skeleton")
    bone: bpy.props.StringProperty(name="Bone", description="Bone that follows this joint (empty: not driven)")


class DDCCCAE_PG_bonemap(bpy.types.PropertyGroup):
    """The gesture bone map of one armature."""

    rows: bpy.props.CollectionProperty(type=DDCCCAE_PG_bonemap_row)
    active_row: bpy.props.IntProperty(name="Active Joint", default=0)
    preset: bpy.props.EnumProperty(name="Preset", items=_preset_items,
                                   description="Bone-map preset (bundled, or saved by you)")
    save_name: bpy.props.StringProperty(name="Preset Name", default="My rig",
                                        description="Name of the user preset to save")
    companions: bpy.props.StringProperty(
        name="Companion Bones", default="{}", options={'HIDDEN'},
        description="JSON: mapped bone -> bones that turn with it (from the preset)")
    mapped_parents: bpy.props.BoolProperty(
        name="Control Rig Chain", default=False,
        description="The mapped controls follow each other through helper bones (Rigify's "
                    "generated rig): solve along the mapped chain instead of the bone parents")


def _ensure_rows(pg: DDCCCAE_PG_bonemap) -> None:
    if [r.joint for r in pg.rows] != list(JOINTS):
        pg.rows.clear()
        for joint in JOINTS:
            pg.rows.add().joint = joint


def set_rows(arm_data, mapping: dict[str, str]) -> None:
    """Fill the 45 rows of ``arm_data`` (a bpy Armature) from joint -> bone."""
    pg = arm_data.ddcccae_bonemap
    _ensure_rows(pg)
    for row in pg.rows:
        row.bone = mapping.get(row.joint, "")


def rows_mapping(arm_data) -> dict[str, str]:
    """The rows as joint -> bone (only joints with a bone)."""
    return {r.joint: r.bone for r in arm_data.ddcccae_bonemap.rows if r.bone}


def bone_map_of(obj) -> dict[str, str]:
    """The bone map to use on ``obj``: the edited rows when any joint has a bone (each must
    name an existing bone: BoneMapError otherwise), else the auto-detected preset's."""
    armature.check_armature(obj)
    mapping = rows_mapping(obj.data)
    if mapping:
        preset = bonemap.preset_from_mapping(f"{obj.name} (edited)", mapping)
        return bonemap.resolve(preset, armature.bone_names(obj), strict=True).mapping
    return armature.detect_bone_map(obj)[0].mapping


def solve(obj, positions):
    """Solve ``(T, 45, 3)`` model-space positions onto ``obj`` with its bone map: the edited
    rows (and their Control Rig Chain flag) when any joint has a bone, else auto-detected."""
    mapping = rows_mapping(obj.data) if obj is not None and obj.type == 'ARMATURE' else {}
    if not mapping:
        return armature.solve(obj, positions)
    pg = obj.data.ddcccae_bonemap
    mapped = set(mapping.values())
    companions = {b: tuple(c) for b, c in json.loads(pg.companions or "{}").items() if b in mapped}
    return armature.solve(obj, positions, bone_map_of(obj), mapped_parents=pg.mapped_parents,
                          companions=companions)


def _use(obj, res: bonemap.Resolution) -> None:
    set_rows(obj.data, res.mapping)
    obj.data.ddcccae_bonemap.mapped_parents = res.mapped_parents
    obj.data.ddcccae_bonemap.companions = json.dumps({b: list(c) for b, c in res.companions.items()})
    armature.prepare_rig(obj, res)


def _unmapped_text(res: bonemap.Resolution) -> str:
    if not res.unmapped:
        return "all joints mapped"
    shown = ", ".join(res.unmapped[:8]) + (" …" if len(res.unmapped) > 8 else "")
    return f"unmapped: {shown}"


class _ArmatureOperator:
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        obj = context.object
        if obj is None or obj.type != 'ARMATURE':
            cls.poll_message_set("Select an armature")
            return False
        if obj.library is not None or obj.data.library is not None:
            cls.poll_message_set("The armature is linked from a library: make a library override")
            return False
        return True


class DDCCCAE_OT_bonemap_detect(_ArmatureOperator, bpy.types.Operator):
    """Fill the bone map from the preset that matches the most bones of this armature"""

    bl_idname = "ddcccae.bonemap_detect"
    bl_label = "Detect Bone Map"

    def execute(self, context):
        obj = context.object
        try:
            best, _ = armature.detect_bone_map(obj)
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        _use(obj, best)
        self.report({'INFO'}, f"{best.preset}: {best.score} of {len(JOINTS)} joints; {_unmapped_text(best)}")
        return {'FINISHED'}


class DDCCCAE_OT_bonemap_apply_preset(_ArmatureOperator, bpy.types.Operator):
    """Fill the bone map from the chosen preset"""

    bl_idname = "ddcccae.bonemap_apply_preset"
    bl_label = "Apply Preset"

    def execute(self, context):
        obj = context.object
        name = obj.data.ddcccae_bonemap.preset
        try:
            preset = next((p for p in armature.load_presets([]) if p.name == name), None)
            if preset is None:
                raise BoneMapError(f"no bone-map preset named {name!r}")
            res = bonemap.resolve(preset, armature.bone_names(obj))
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        if res.score == 0:
            self.report({'ERROR'}, f"preset {name!r} matches none of the bones of {obj.name!r}")
            return {'CANCELLED'}
        _use(obj, res)
        self.report({'INFO'}, f"{name}: {res.score} of {len(JOINTS)} joints; {_unmapped_text(res)}")
        return {'FINISHED'}


class DDCCCAE_OT_bonemap_save_preset(_ArmatureOperator, bpy.types.Operator):
    """Save this bone map as your own preset (in the extension's user folder)"""

    bl_idname = "ddcccae.bonemap_save_preset"
    bl_label = "Save Preset"
    bl_options = {'REGISTER'}

    overwrite: bpy.props.BoolProperty(name="Overwrite", default=False,
                                      description="Replace a user preset of the same name")

    def execute(self, context):
        obj = context.object
        pg = obj.data.ddcccae_bonemap
        try:
            mapping = rows_mapping(obj.data)
            if not mapping:
                raise BoneMapError("the bone map is empty: Detect or Apply a preset first")
            preset = bonemap.preset_from_mapping(pg.save_name, mapping, f"saved from {obj.name}",
                                                 mapped_parents=pg.mapped_parents)
            bonemap.resolve(preset, armature.bone_names(obj), strict=True)  # every bone exists
            path = bonemap.save_user_preset(armature.user_bonemap_dir(create=True), preset,
                                            overwrite=self.overwrite)
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        self.report({'INFO'}, f"saved bone map {preset.name!r} ({len(mapping)} joints) to {path}")
        return {'FINISHED'}


class DDCCCAE_UL_bonemap(bpy.types.UIList):
    """Joint -> bone rows"""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        split = row.split(factor=0.4)
        split.label(text=item.joint, icon='BONE_DATA' if item.bone else 'BLANK1')
        split.prop_search(item, "bone", item.id_data, "bones", text="")


class DDCCCAE_PT_bonemap(bpy.types.Panel):
    """Which bone follows which joint of the gesture model"""

    bl_label = "Gesture Bone Map"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "data"
    bl_options = {'DEFAULT_CLOSED'}

    @classmethod
    def poll(cls, context):
        return context.armature is not None

    def draw(self, context):
        layout = self.layout
        pg = context.armature.ddcccae_bonemap
        row = layout.row(align=True)
        row.operator(DDCCCAE_OT_bonemap_detect.bl_idname, icon='VIEWZOOM')
        row = layout.row(align=True)
        row.prop(pg, "preset", text="")
        row.operator(DDCCCAE_OT_bonemap_apply_preset.bl_idname, text="Apply")
        if pg.rows:
            layout.template_list("DDCCCAE_UL_bonemap", "", pg, "rows", pg, "active_row", rows=8)
        else:
            layout.label(text="No map yet: Detect or Apply a preset", icon='INFO')
        layout.prop(pg, "mapped_parents")
        row = layout.row(align=True)
        row.prop(pg, "save_name", text="")
        row.operator(DDCCCAE_OT_bonemap_save_preset.bl_idname, icon='FILE_TICK')


CLASSES = (DDCCCAE_PG_bonemap_row, DDCCCAE_PG_bonemap, DDCCCAE_OT_bonemap_detect,
           DDCCCAE_OT_bonemap_apply_preset, DDCCCAE_OT_bonemap_save_preset, DDCCCAE_UL_bonemap,
           DDCCCAE_PT_bonemap)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Armature.ddcccae_bonemap = bpy.props.PointerProperty(type=DDCCCAE_PG_bonemap)


def unregister() -> None:
    del bpy.types.Armature.ddcccae_bonemap
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
