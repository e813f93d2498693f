# SPDX-License-Identifier: GPL-3.0-or-later
"""Add-on preferences: the default model file and the output folder."""

import os
import tempfile

import bpy

from ..extension import EXTENSION_PACKAGE


class DDCCCAE_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = EXTENSION_PACKAGE

    model_file: bpy.props.StringProperty(
        name="Model File", subtype='FILE_PATH',
        description="model.json of a D-DCCCAE model to use instead of the bundled one "
                    "(its weights.npz lies beside it)",
    )
    output_dir: bpy.props.StringProperty(
        name="Output Folder", subtype='DIR_PATH',
        description="Where BVH exports and preview videos go (empty: a 'gestures' folder "
                    "next to the .blend file, or the system temporary folder if unsaved)",
    )

    def draw(self, _context):
        layout = self.layout
        layout.prop(self, "model_file")
        layout.prop(self, "output_dir")


def preferences(context=None) -> DDCCCAE_AP_preferences:
    """The extension's preferences (``context`` defaults to ``bpy.context``)."""
    context = context or bpy.context
    return context.preferences.addons[EXTENSION_PACKAGE].preferences


def output_directory(context=None) -> str:
    """Absolute output folder: the preference if set (preferences are not per .blend, so it is
    an absolute path), else ``<blend folder>/gestures``, else ``<temp>/ddcccae_gestures`` for
    an unsaved file. The folder is not created here."""
    chosen = preferences(context).output_dir
    if chosen:
        return os.path.normpath(os.path.expanduser(chosen))
    if bpy.data.filepath:
        return os.path.join(os.path.dirname(bpy.data.filepath), "gestures")
    return os.path.join(tempfile.gettempdir(), "ddcccae_gestures")


def register() -> None:
    bpy.utils.register_class(DDCCCAE_AP_preferences)


def unregister() -> None:
    bpy.utils.unregister_class(DDCCCAE_AP_preferences)
