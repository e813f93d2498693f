# SPDX-License-Identifier: GPL-3.0-or-later
"""D-DCCCAE Gestures: speech-driven upper-body gesture animation (Blender extension root).

Kept tiny and lazy: Blender imports this file to list the extension, so nothing heavy is
imported until the extension is enabled. Enabling checks the requirements first
(``addon/ui/requirements.py``): a Blender without numpy gets a Gestures tab that says what to
install, not a traceback.
"""


def register():
    from .addon.ui import requirements

    missing = requirements.missing_requirements()
    if missing:
        requirements.register(missing)
        return
    from . import addon
    addon.register()


def unregister():
    from .addon.ui import requirements

    if requirements.MISSING:
        requirements.unregister()
        return
    from . import addon
    addon.unregister()
