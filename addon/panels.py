# SPDX-License-Identifier: GPL-3.0-or-later
"""The "Gestures" sidebar tab in the 3D View and in the Video Sequencer.

Both panels draw the same settings (:func:`properties.draw_settings`); the Generate,
Export BVH and Render Preview buttons join them with their operators.
"""

import os

import bpy

from ..ddcccae_core.errors import GestureError
from . import armature, operators, preferences, properties


_SUMMARY_CACHE: dict[tuple, str] = {}


def bone_map_summary(obj) -> str:
    """One line on the bone map Generate Gestures will use on ``obj``: the preset (or the
    edited map), its score out of 45 and the joints left unmapped. Cached per armature
    state (the panel redraws often; detection reads the preset files)."""
    pg = getattr(obj.data, "ddcccae_bonemap", None)
    edited = tuple((r.joint, r.bone) for r in pg.rows if r.bone) if pg is not None else ()
    key = (obj.name, len(obj.data.bones), edited)
    if key not in _SUMMARY_CACHE:
        try:
            res = armature.resolve_bone_map(obj)
            unmapped = (", ".join(res.unmapped[:6]) + (" …" if len(res.unmapped) > 6 else "")
                        if res.unmapped else "none")
            text = f"Bone map: {res.preset}, {res.score}/45 joints (unmapped: {unmapped})"
        except GestureError as err:
            text = f"Bone map: {err}"
        _SUMMARY_CACHE.clear()
        _SUMMARY_CACHE[key] = text
    return _SUMMARY_CACHE[key]


def _draw_bone_map(layout, context) -> None:
    obj = operators.chosen_armature(context)
    if obj is None or obj.type != 'ARMATURE':
        return
    layout.label(text=bone_map_summary(obj), icon='GROUP_BONE')


class _GesturesPanel:
    bl_region_type = 'UI'
    bl_category = "Gestures"
    bl_label = "Gestures"

    def draw(self, context):
        layout = self.layout
        properties.draw_settings(layout, context.scene)
        _draw_bone_map(layout, context)
        model_file = preferences.preferences(context).model_file
        row = layout.row()
        row.label(text=f"Model: {os.path.basename(os.path.dirname(bpy.path.abspath(model_file)))}"
                  if model_file else "Model: bundled D-DCCCAE (BEAT, CC BY-NC 4.0)", icon='NETWORK_DRIVE')
        col = layout.column(align=True)
        col.scale_y = 1.3
        col.operator("ddcccae.generate_gestures", icon='ARMATURE_DATA')
        row = layout.row(align=True)
        row.operator("ddcccae.export_bvh", icon='EXPORT')
        row.operator("ddcccae.render_preview", icon='RENDER_ANIMATION')


class DDCCCAE_PT_gestures_view3d(_GesturesPanel, bpy.types.Panel):
    """Speech-driven gesture animation for the chosen armature"""
    bl_space_type = 'VIEW_3D'


class DDCCCAE_PT_gestures_sequencer(_GesturesPanel, bpy.types.Panel):
    """Speech-driven gesture animation from the chosen sound strip"""
    bl_space_type = 'SEQUENCE_EDITOR'


CLASSES = (DDCCCAE_PT_gestures_view3d, DDCCCAE_PT_gestures_sequencer)
register, unregister = bpy.utils.register_classes_factory(CLASSES)
