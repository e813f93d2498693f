"""Runs inside the real Blender window (``blender --python``): reports state, changes nothing.

Every 0.2 s it looks for ``$GUI_WORK/request``; when there, it writes ``$GUI_WORK/state.json``
(temporary file, then renamed) and deletes the request. The state is what the tests cannot
read from a screenshot reliably: the window's areas and regions (pixels, origin bottom-left
as Blender gives them), the modal operators running, the mode, the active object, the
registered Gestures classes and the add-ons enabled. Clicks and keys come from outside
(xdotool), never from here.
"""

import json
import os
import sys

import bpy

WORK = os.environ["GUI_WORK"]
REQUEST = os.path.join(WORK, "request")
STATE = os.path.join(WORK, "state.json")


def _regions(area):
    return [{"type": r.type, "x": r.x, "y": r.y, "width": r.width, "height": r.height}
            for r in area.regions]


def _windows(wm):
    out = []
    for window in wm.windows:
        areas = []
        for area in window.screen.areas:
            space = area.spaces.active
            areas.append({"type": area.type, "ui_type": getattr(area, "ui_type", ""),
                          "x": area.x, "y": area.y, "width": area.width, "height": area.height,
                          "show_region_ui": bool(getattr(space, "show_region_ui", False)),
                          "regions": _regions(area)})
        out.append({"x": window.x, "y": window.y, "width": window.width, "height": window.height,
                    "screen": window.screen.name, "areas": areas,
                    "modal_operators": [op.bl_idname for op in getattr(window, "modal_operators", ())]})
    return out


def state() -> dict:
    context = bpy.context
    wm = context.window_manager
    obj = context.view_layer.objects.active if context.view_layer else None
    return {
        "windows": _windows(wm),
        "mode": context.mode,
        "active_object": obj.name if obj else None,
        "active_type": obj.type if obj else None,
        "filepath": bpy.data.filepath,
        "is_dirty": bpy.data.is_dirty,
        "addons": sorted(a.module for a in context.preferences.addons),
        "ddcccae_types": sorted(n for n in dir(bpy.types) if n.startswith("DDCCCAE_")),
        "scene_has_settings": hasattr(bpy.types.Scene, "ddcccae"),
        "ui_scale": context.preferences.view.ui_scale,
        "frame_current": context.scene.frame_current,
        "actions": sorted(a.name for a in bpy.data.actions),
    }


def _poll():
    try:
        if os.path.exists(REQUEST):
            text = json.dumps(state(), indent=1)
            with open(STATE + ".tmp", "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(STATE + ".tmp", STATE)
            os.remove(REQUEST)
    except Exception as err:  # a report must never stop the window; say why on the console
        print(f"gui reporter: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
    return 0.2


bpy.app.timers.register(_poll, first_interval=0.5, persistent=True)
