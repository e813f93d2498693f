# SPDX-License-Identifier: GPL-3.0-or-later
"""The "Gestures" sidebar tab in the 3D View and in the Video Sequencer.

Both panels draw the same settings (:func:`properties.draw_settings`); the Generate,
Export BVH and Render Preview buttons join them with their operators.
"""

import os

import bpy

from ...ddcccae_core.common.errors import GestureError
from .. import armature
from . import operators, preferences, properties


#: Bone-map lookups per armature state (the panels redraw often and detection reads the
#: preset files); a scene shows several armatures at once, so several are kept.
_MAP_CACHE: dict[tuple, tuple] = {}
_MAP_CACHE_SIZE = 64


def _bone_map(obj) -> tuple:
    """``(resolution, None)`` or ``(None, error text)`` for the map Generate uses on ``obj``."""
    pg = getattr(obj.data, "ddcccae_bonemap", None)
    edited = tuple((r.joint, r.bone) for r in pg.rows if r.bone) if pg is not None else ()
    key = (obj.name, obj.data.name, len(obj.data.bones), edited)
    if key not in _MAP_CACHE:
        try:
            found = (armature.resolve_bone_map(obj), None)
        except GestureError as err:
            found = (None, str(err))
        if len(_MAP_CACHE) >= _MAP_CACHE_SIZE:
            _MAP_CACHE.clear()
        _MAP_CACHE[key] = found
    return _MAP_CACHE[key]


def bone_map_summary(obj) -> str:
    """One line on the bone map Generate Gestures will use on ``obj``: the preset (or the
    edited map), its score out of 45 and the joints left unmapped."""
    res, error = _bone_map(obj)
    if res is None:
        return f"Bone map: {error}"
    unmapped = (", ".join(res.unmapped[:6]) + (" …" if len(res.unmapped) > 6 else "")
                if res.unmapped else "none")
    return f"Bone map: {res.preset}, {res.score}/45 joints (unmapped: {unmapped})"


def bone_map_brief(obj) -> tuple[str, bool]:
    """``(text, ok)`` for a list row: "preset, 45/45", or "no bone map" when none maps."""
    res, _error = _bone_map(obj)
    if res is None:
        return "no bone map", False
    return f"{res.preset}, {res.score}/45", True


def _draw_bone_map(layout, context) -> None:
    obj = operators.chosen_armature(context)
    if obj is None or obj.type != 'ARMATURE':
        return
    layout.label(text=bone_map_summary(obj), icon='GROUP_BONE')


def draw_gestures_panel(layout, context) -> None:
    """The Gestures panel: the settings, the bone map, the model and the buttons."""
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


#: The two sidebars every Gestures panel is shown in: space type and class-name suffix.
SIDEBARS = (('VIEW_3D', "view3d"), ('SEQUENCE_EDITOR', "sequencer"))


def sidebar_panels(name: str, label: str, draw, tooltips: tuple[str, str], *, parent: str = "",
                   closed: bool = False) -> tuple[type, type]:
    """One panel of the Gestures tab as two panel classes, one per sidebar (:data:`SIDEBARS`):
    ``DDCCCAE_PT_<name>_view3d`` and ``DDCCCAE_PT_<name>_sequencer``, drawn by
    ``draw(layout, context)``, each a sub-panel of ``DDCCCAE_PT_<parent>_<sidebar>`` when
    ``parent`` is given, collapsed at first with ``closed``. The tooltips are the classes'
    docstrings (3D View first)."""
    out = []
    for (space, suffix), tooltip in zip(SIDEBARS, tooltips):
        attrs = {"__doc__": tooltip, "__module__": draw.__module__, "bl_space_type": space,
                 "bl_region_type": 'UI', "bl_category": "Gestures", "bl_label": label,
                 "draw": lambda self, context: draw(self.layout, context)}
        if parent:
            attrs["bl_parent_id"] = f"DDCCCAE_PT_{parent}_{suffix}"
        if closed:
            attrs["bl_options"] = {'DEFAULT_CLOSED'}
        out.append(type(f"DDCCCAE_PT_{name}_{suffix}", (bpy.types.Panel,), attrs))
    return tuple(out)


DDCCCAE_PT_gestures_view3d, DDCCCAE_PT_gestures_sequencer = sidebar_panels(
    "gestures", "Gestures", draw_gestures_panel, ("Speech-driven gesture animation for the chosen armature",
                                 "Speech-driven gesture animation from the chosen sound strip"))

CLASSES = (DDCCCAE_PT_gestures_view3d, DDCCCAE_PT_gestures_sequencer)
register, unregister = bpy.utils.register_classes_factory(CLASSES)
