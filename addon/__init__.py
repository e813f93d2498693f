# SPDX-License-Identifier: GPL-3.0-or-later
"""The Blender side of D-DCCCAE Gestures: operators, panels, properties, rig I/O.

Each submodule in :data:`SUBMODULES` has ``register()``/``unregister()``; they are registered
in this order and unregistered in reverse. To add a module, import it in :func:`_submodules` and add it
to the tuple (properties first: panels and operators read ``Scene.ddcccae``).
"""


def _submodules() -> tuple:
    # Imported on first use, not with this package: the batch command (addon/headless)
    # lives in it and answers a refused command line before bpy is imported.
    from .ui import bonemap_ui, cues_ui, library_ui, operators, panels, preferences, properties, scene_ui

    return (
        properties,
        preferences,
        operators,
        panels,
        library_ui,  # after panels: its panels are sub-panels of the Gestures panels
        scene_ui,  # likewise
        cues_ui,  # likewise
        bonemap_ui,
    )


def __getattr__(name: str):
    if name == "SUBMODULES":
        return _submodules()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def register() -> None:
    done = []
    try:
        for module in _submodules():
            module.register()
            done.append(module)
    except Exception:
        # Leave Blender as it was, then let the error reach the user (never swallowed).
        for module in reversed(done):
            module.unregister()
        raise


def unregister() -> None:
    for module in reversed(_submodules()):
        module.unregister()
