# SPDX-License-Identifier: GPL-3.0-or-later
"""Gestures ▸ Cues: the timeline markers that are gesture cues, the ones that are not, and
Add Cue; and, in Gestures ▸ Motion Library, an action made into a labelled clip.

Operators (thin; the work is in :mod:`addon.cues`):

* ``ddcccae.add_cue``: a marker named after a gesture (and style) at the current frame,
  chosen from the vocabulary's list.
* ``ddcccae.gesture_from_action``: the armature's action as a labelled clip of the user's
  gesture vocabulary (label, style, optional stroke frame).
"""

from __future__ import annotations

import bpy

from ...ddcccae_core.common.errors import GestureError
from .. import cues
from . import operators, sidebar

_ITEMS: dict = {}  # Blender keeps no reference to dynamic enum items: they live here


def _gesture_items(self, context):
    try:
        vocab = cues.load_vocabulary("")
    except GestureError:
        return [("wave", "wave", "")]
    names = vocab.gestures()
    _ITEMS["gestures"] = [(n, n, f"{n}: styles {', '.join(vocab.styles(n))}") for n in names]
    return _ITEMS["gestures"]


def _style_items(self, context):
    try:
        styles = cues.load_vocabulary("").styles(self.gesture)
    except GestureError:
        styles = []
    _ITEMS["styles"] = [("DEFAULT", "Default", "normal, or the only style")] + [(s, s, "") for s in styles]
    return _ITEMS["styles"]


class DDCCCAE_OT_add_cue(bpy.types.Operator):
    """Put a gesture cue (a timeline marker named after the gesture) at the current frame"""

    bl_idname = "ddcccae.add_cue"
    bl_label = "Add Cue"
    bl_options = {'REGISTER', 'UNDO'}

    gesture: bpy.props.EnumProperty(name="Gesture", items=_gesture_items)
    style: bpy.props.EnumProperty(name="Style", items=_style_items)
    only: bpy.props.BoolProperty(name="This Armature Only", default=False,
                                 description="Name the marker after the armature (\"Guest: wave\"): a cue of "
                                             "this character only, in a scene of several")

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        try:
            armature = operators.chosen_armature(context) if self.only else None
            marker = cues.add_cue(context.scene, self.gesture, "" if self.style == "DEFAULT" else self.style,
                                  who=armature.name if armature is not None else "")
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        self.report({'INFO'}, f"cue '{marker.name}' at frame {marker.frame}")
        return {'FINISHED'}


class DDCCCAE_OT_gesture_from_action(bpy.types.Operator):
    """Make the armature's action a labelled clip of your gesture vocabulary (cues can then name it)"""

    bl_idname = "ddcccae.gesture_from_action"
    bl_label = "Action as Gesture"
    bl_options = {'REGISTER'}

    label: bpy.props.StringProperty(name="Label", default="my-gesture",
                                    description="lower-case words joined by '-', e.g. wave-right or shrug")
    style: bpy.props.StringProperty(name="Style", default="normal")
    use_stroke: bpy.props.BoolProperty(name="Stroke Frame", default=False,
                                       description="Set the stroke yourself (off: detected from the motion)")
    stroke_frame: bpy.props.IntProperty(name="Stroke", default=1)

    def invoke(self, context, event):
        self.stroke_frame = context.scene.frame_current
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        armature = operators.chosen_armature(context)
        action = armature.animation_data.action if armature is not None and armature.animation_data else None
        if action is None:
            self.report({'ERROR'}, "choose an armature with an action to make a gesture from")
            return {'CANCELLED'}
        try:
            cues.add_action_clip(context, armature=armature, action=action, label=self.label, style=self.style,
                                 stroke_frame=self.stroke_frame if self.use_stroke else None,
                                 report=lambda text: self.report({'INFO'}, text))
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        return {'FINISHED'}


def draw_cues_panel(layout, context) -> None:
    """The Cues panel: the cues the markers give, the markers that are not cues, Add Cue."""
    try:
        found, ignored = cues.markers(context.scene)
    except GestureError as err:
        sidebar.wrapped_label(layout, context, str(err), icon='ERROR')
        return
    col = layout.column(align=True)
    if not found:
        sidebar.wrapped_label(col, context, "No cues: add a marker named after a gesture (wave, bow, guide)")
    for name, style, frame in found:
        col.label(text=f"{frame:g}: {name}{':' + style if style else ''}", icon='MARKER_HLT')
    if ignored:
        sidebar.wrapped_label(layout, context, "Not cues: " + ", ".join(ignored), icon='INFO')
    layout.operator(DDCCCAE_OT_add_cue.bl_idname, icon='ADD')


def draw_gesture_row(layout, context) -> None:
    """Motion Library's row: the armature's action as a labelled clip."""
    layout.operator(DDCCCAE_OT_gesture_from_action.bl_idname, text="Action as Gesture…", icon='ACTION')


DDCCCAE_PT_cues_view3d, DDCCCAE_PT_cues_sequencer = sidebar.sidebar_panels(
    "cues", "Cues", draw_cues_panel,
    ("Gesture cues: timeline markers named after a gesture (wave, bow, guide, wave:active)",) * 2,
    parent="gestures", closed=True)


CLASSES = (DDCCCAE_OT_add_cue, DDCCCAE_OT_gesture_from_action, DDCCCAE_PT_cues_view3d, DDCCCAE_PT_cues_sequencer)
register, unregister = bpy.utils.register_classes_factory(CLASSES)
