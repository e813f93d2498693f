# SPDX-License-Identifier: GPL-3.0-or-later
"""The extension's identity in Blender: its package name (the preferences' key) and its user
folder (user data that survives updating or removing the extension).

Below every other add-on module (docs/architecture.md, "The add-on's layers"): the work
modules (``armature``, ``library_files``) and ``ui.preferences`` all import it from here.
"""

from pathlib import Path

import bpy

#: The extension's own package (``bl_ext.<repo>.ddcccae_gestures``): this module is
#: ``<package>.addon.extension``.
EXTENSION_PACKAGE = __package__.rsplit(".", 1)[0]


def user_folder(name: str, create: bool = False) -> Path:
    """A sub-folder of the extension's user folder (``extension_path_user(<extension>,
    path=name)``): user data that survives updating or removing the extension (bone-map
    presets, motion libraries), never inside the extension's own folder."""
    try:
        return Path(bpy.utils.extension_path_user(EXTENSION_PACKAGE, path=name, create=create))
    except ValueError:
        # Run from a source checkout (addon/batch.py), not installed as an extension: the
        # same place Blender would use for an extension of this id in the user repository.
        folder = (Path(bpy.utils.user_resource("EXTENSIONS", path=".user")) / "user_default"
                  / EXTENSION_PACKAGE.rpartition(".")[2] / name)
        if create:
            folder.mkdir(parents=True, exist_ok=True)
        return folder
