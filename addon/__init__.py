# SPDX-License-Identifier: GPL-3.0-or-later
"""The Blender side of D-DCCCAE Gestures: operators, panels, properties, rig I/O.

Each submodule in :data:`SUBMODULES` has ``register()``/``unregister()``; they are registered
in this order and unregistered in reverse. To add a module, import it and add it to the
tuple (properties first: panels and operators read ``Scene.ddcccae``).
"""

from .ui import bonemap_ui, library_ui, operators, panels, preferences, properties, scene_ui

SUBMODULES = (
    properties,
    preferences,
    operators,
    panels,
    library_ui,  # after panels: its panels are sub-panels of the Gestures panels
    scene_ui,  # likewise
    bonemap_ui,
)


def register() -> None:
    done = []
    try:
        for module in SUBMODULES:
            module.register()
            done.append(module)
    except Exception:
        # Leave Blender as it was, then let the error reach the user (never swallowed).
        for module in reversed(done):
            module.unregister()
        raise


def unregister() -> None:
    for module in reversed(SUBMODULES):
        module.unregister()
