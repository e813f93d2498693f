# SPDX-License-Identifier: GPL-3.0-or-later
"""The "Gestures" sidebar tab in the 3D View and in the Video Sequencer.

Laid out as Blender's own panels: the main panel says what it acts on (sound strip,
armature, bone map state) and puts Generate Gestures first, large, with Regenerate Range and
Key Pose under it; the options live in sub-panels closed by default (Style, Timing, Keys,
Output, Bone Map; Motion Library and Scene are added by their modules). Every panel is
defined once and made for both sidebars by :func:`sidebar_panels`. The names are listed in
docs/blender.md, "The Gestures panel".
"""

import os

import bpy

from .. import compat
from . import preferences, properties, readiness
from .sidebar import sidebar_panels, wrapped_label  # the other panels use panels.sidebar_panels


def bone_map_summary(obj) -> str:
    """One line on the bone map Generate Gestures will use on ``obj``: the preset (or the
    edited map), its score out of 45 and the joints left unmapped."""
    res, error = readiness.bone_map(obj)
    if res is None:
        return f"Bone map: {error}"
    unmapped = (", ".join(res.unmapped[:6]) + (" …" if len(res.unmapped) > 6 else "")
                if res.unmapped else "none")
    return f"Bone map: {res.preset}, {res.score}/45 joints (unmapped: {unmapped})"


def bone_map_brief(obj) -> tuple[str, bool]:
    """``(text, ok)`` for a list row: "preset, 45/45", or "no bone map" when none maps."""
    res, _error = readiness.bone_map(obj)
    if res is None:
        return "no bone map", False
    return f"{res.preset}, {res.score}/45", True


def bone_map_status(obj) -> tuple[str, str]:
    """``(text, icon)`` of the main panel's one-line bone map state, short enough for the
    sidebar at its default width: "Map: 45/45 joints" or "No bone map" (the preset's name
    and the unmapped joints are in the Bone Map sub-panel)."""
    res, _error = readiness.bone_map(obj)
    if res is None:
        return "No bone map", 'ERROR'
    return f"Map: {res.score}/45 joints", 'GROUP_BONE'


def _armature(context):
    obj = readiness.chosen_armature(context)
    return obj if obj is not None and obj.type == 'ARMATURE' else None


def draw_gestures_panel(layout, context) -> None:
    """The Gestures panel: what it acts on (strip, armature, bone map state), then Generate
    Gestures, large, with Regenerate Range and Key Pose under it; every option is in the
    sub-panels below (:data:`SUB_PANELS`)."""
    scene = context.scene
    props = properties.settings(scene)
    layout.use_property_split = True
    layout.use_property_decorate = False
    col = layout.column()
    if scene.sequence_editor is not None:
        col.prop_search(props, "sound_strip", scene.sequence_editor,
                        compat.sequencer_collection_names()[1], text="Strip", icon='SOUND')
    else:
        col.prop(props, "sound_strip", text="Strip", icon='SOUND')
    col.prop(props, "armature", text="Armature")
    obj = _armature(context)
    if obj is not None:
        text, icon = bone_map_status(obj)
        col.label(text=text, icon=icon)
    col = layout.column(align=True)
    row = col.row(align=True)
    row.scale_y = 1.6
    row.operator("ddcccae.generate_gestures", icon='ARMATURE_DATA')
    # 60/40: "Regenerate Range" needs about 95 px, "Key Pose" 50 (docs/blender.md).
    split = col.split(factor=0.6, align=True)
    split.operator("ddcccae.regenerate_range")
    split.operator("ddcccae.key_pose")
    # Why Generate is greyed, in the panel (the button's tooltip says the same).
    problem = readiness.generate_problem(context)
    if problem:
        wrapped_label(layout, context, problem, icon='INFO')


def draw_style(layout, context) -> None:
    """Style sub-panel: how the motion is made."""
    props = properties.settings(context.scene)
    layout.use_property_split = True
    layout.use_property_decorate = False
    layout.prop(props, "style")
    sub = layout.column()
    sub.active = props.style == 'MATCHED'
    sub.prop(props, "library_choice", text="Library")
    sub.prop(props, "library_file", text="File")
    sub.prop(props, "variety")
    layout.prop(props, "amplitude")
    layout.prop(props, "smoothing")
    layout.prop(props, "seed")
    model_file = preferences.preferences(context).model_file
    text = (f"Model: {os.path.basename(os.path.dirname(bpy.path.abspath(model_file)))}" if model_file
            else "Model: bundled D-DCCCAE (BEAT, CC BY-NC 4.0)")
    wrapped_label(layout, context, text, icon='NETWORK_DRIVE')


def draw_timing(layout, context) -> None:
    """Timing sub-panel: rest in pauses and where the keys start."""
    props = properties.settings(context.scene)
    layout.use_property_split = True
    layout.use_property_decorate = False
    col = layout.column(heading="Rest")
    col.prop(props, "rest_in_pauses", text="In Pauses")
    row = layout.row()
    row.active = props.rest_in_pauses
    row.prop(props, "pause_seconds")
    row = layout.row(heading="Start")
    row.prop(props, "use_start_frame", text="")
    sub = row.row()
    sub.active = props.use_start_frame
    sub.prop(props, "start_frame", text="")


def draw_keys(layout, context) -> None:
    """Keys sub-panel: which bones, Simplify, keyed poses, the previous action."""
    props = properties.settings(context.scene)
    layout.use_property_split = True
    layout.use_property_decorate = False
    layout.prop(props, "bones")
    layout.prop(props, "simplify")
    row = layout.row()
    row.active = props.simplify
    row.prop(props, "simplify_tolerance")
    col = layout.column(heading="Keep")
    col.prop(props, "keep_poses", text="Keyed Poses")
    layout.prop(props, "keep_previous", text="Previous")


def draw_output(layout, context) -> None:
    """Output sub-panel: the BVH file and the preview video."""
    props = properties.settings(context.scene)
    layout.use_property_split = True
    layout.use_property_decorate = False
    layout.prop(props, "render_quality")
    col = layout.column(align=True)
    col.operator("ddcccae.export_bvh", icon='EXPORT')
    col.operator("ddcccae.render_preview", icon='RENDER_ANIMATION')


def draw_bone_map(layout, context) -> None:
    """Bone Map sub-panel: the map Generate uses on the armature, in full."""
    obj = _armature(context)
    if obj is None:
        layout.label(text="No armature chosen", icon='INFO')
        return
    res, error = readiness.bone_map(obj)
    if res is None:
        wrapped_label(layout, context, error, icon='ERROR')
        return
    wrapped_label(layout, context, res.preset, icon='GROUP_BONE')
    layout.label(text=f"{res.score}/45 joints mapped")
    if res.unmapped:
        wrapped_label(layout, context, "Unmapped: " + ", ".join(res.unmapped))
    wrapped_label(layout, context, "Edit: Properties > Armature > Gesture Bone Map", icon='INFO')


DDCCCAE_PT_gestures_view3d, DDCCCAE_PT_gestures_sequencer = sidebar_panels(
    "gestures", "Gestures", draw_gestures_panel, ("Speech-driven gesture animation for the chosen armature",
                                 "Speech-driven gesture animation from the chosen sound strip"))

#: The main panel's sub-panels: (name, label, draw, tooltip), all closed at first, in this
#: order (Motion Library and Scene follow, from their modules).
SUB_PANELS = (
    ("style", "Style", draw_style, "How the gestures are made: style, library, variety, amplitude, seed"),
    ("timing", "Timing", draw_timing, "Rest in pauses and the first keyed frame"),
    ("keys", "Keys", draw_keys, "Which bones get keys, Simplify, keyed poses and the previous action"),
    ("output", "Output", draw_output, "Export BVH and Render Preview"),
    ("bonemap", "Bone Map", draw_bone_map, "The bone map Generate Gestures uses on the armature"),
)

SUB_PANEL_CLASSES = tuple(cls for name, label, draw, tip in SUB_PANELS
                          for cls in sidebar_panels(name, label, draw, (tip, tip), parent="gestures",
                                                    closed=True))
# Module attributes by class name (DDCCCAE_PT_style_view3d, …), as the other panels have.
globals().update({cls.__name__: cls for cls in SUB_PANEL_CLASSES})

CLASSES = (DDCCCAE_PT_gestures_view3d, DDCCCAE_PT_gestures_sequencer, *SUB_PANEL_CLASSES)
register, unregister = bpy.utils.register_classes_factory(CLASSES)
