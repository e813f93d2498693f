# SPDX-License-Identifier: GPL-3.0-or-later
"""The Gestures tab of the 3D View's and the Video Sequencer's sidebars: one panel definition
made into a class per sidebar, and labels wrapped to the sidebar's width. Blender's modules
only (no numpy), so the message shown when a requirement is missing
(``addon/ui/requirements.py``) uses it too.
"""

import textwrap

import bpy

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


#: The sidebar's default width (px at UI scale 1.0), used when the region is unknown.
SIDEBAR_WIDTH = 220
#: Pixels of a sidebar that are not a label's text: the category tabs (20), the panel's
#: margins (20), the label's text margins (12) and an icon (20); and a wide average character
#: of Blender's UI font at 11 px (measured with blf: "Generate Gestures" 97 px, 5.7 px a
#: character; lines of capitals and commas reach 6.5).
_WRAP_MARGIN, _CHAR_PX = 72, 6.5


def wrap_chars(context) -> int:
    """Characters per label line that fit the sidebar as it is now (its width and UI scale)."""
    region = getattr(context, "region", None)
    width = region.width if region is not None and region.width > 1 else SIDEBAR_WIDTH
    scale = context.preferences.system.ui_scale or 1.0  # 0 in background mode
    return max(12, int((width / scale - _WRAP_MARGIN) / _CHAR_PX))


def wrapped_label(layout, context, text: str, icon: str = 'NONE') -> None:
    """``text`` as several labels that each fit the sidebar (a label never wraps itself:
    Blender cuts it with "…")."""
    col = layout.column(align=True)
    for i, line in enumerate(textwrap.wrap(text, wrap_chars(context), break_on_hyphens=False) or [""]):
        col.label(text=line, icon=icon if i == 0 else 'BLANK1' if icon != 'NONE' else 'NONE')
