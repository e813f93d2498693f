# SPDX-License-Identifier: GPL-3.0-or-later
"""What Generate Gestures acts on, and what stops it: one function the operators' ``poll``
and the panel share, so the greyed button's tooltip and the line under it say the same.

:func:`chosen_strip` and :func:`chosen_armature` pick the target; :func:`generate_problem`
returns the first reason Generate cannot run now (no strip, two strips and none active, a
muted strip, a missing file, no armature, an active object that is not one, a rig with no
bone map, a run already going), or None.
"""

from __future__ import annotations

import os

import bpy

from ...ddcccae_core.common.errors import GestureError
from .. import armature, compat, strip_audio
from . import properties

#: The job a modal Generate Gestures or Generate All is running (None: none). One at a time:
#: a second click while one runs is refused (both write Actions of the scene).
RUNNING: dict[str, object] = {"job": None}


def chosen_strip(context):
    """The sound strip to use: the active strip if it is a sound strip, else the one named
    in the panel; None if neither."""
    scene = context.scene
    editor = scene.sequence_editor
    if editor is None:
        return None
    active = editor.active_strip
    if active is not None and active.type == 'SOUND':
        return active
    name = properties.settings(scene).sound_strip
    if name:
        return next((s for s in compat.sequencer_strips(scene, include_meta_children=True)
                     if s.name == name), None)
    return None


def chosen_armature(context):
    """The armature to key: the active object if it is an armature, else the panel's."""
    obj = context.active_object
    if obj is not None and obj.type == 'ARMATURE':
        return obj
    return properties.settings(context.scene).armature


#: Bone-map lookups per armature state (the panels redraw often and detection reads the
#: preset files); a scene shows several armatures at once, so several are kept.
_MAP_CACHE: dict[tuple, tuple] = {}
_MAP_CACHE_SIZE = 64


def bone_map(obj) -> tuple:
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


def strip_problem(context) -> str | None:
    """Why no sound strip can be read now, or None."""
    scene = context.scene
    strip = chosen_strip(context)
    if strip is None:
        sounds = [s for s in compat.sequencer_strips(scene, include_meta_children=True) if s.type == 'SOUND']
        name = properties.settings(scene).sound_strip
        if name and not any(s.name == name for s in sounds):
            return f"No sound strip named '{name}': choose one in Strip"
        if len(sounds) > 1:
            return (f"{len(sounds)} sound strips and none active: click one in the Sequencer, "
                    f"or choose it in Strip")
        return "No sound strip: add one in the Video Sequencer (Add > Sound), or choose it in Strip"
    if strip.mute:
        return f"Sound strip '{strip.name}' is muted: unmute it in the Sequencer"
    if strip_audio.mute_reason(scene, strip):
        return f"Channel {strip.channel} of sound strip '{strip.name}' is muted: unmute it"
    sound = strip.sound
    if sound is None:
        return f"Sound strip '{strip.name}' has no sound"
    if sound.packed_file is None:
        path = bpy.path.abspath(sound.filepath, library=sound.library)
        if not os.path.isfile(path):
            return (f"The file of sound strip '{strip.name}' is missing: "
                    f"{os.path.basename(path) or '(no path)'}")
    return None


def armature_problem(context) -> str | None:
    """Why there is no armature to key now, or None."""
    obj = chosen_armature(context)
    if obj is None:
        active = context.active_object
        if active is not None:
            return (f"'{active.name}' is a {active.type.lower()}, not an armature: select the "
                    f"character's armature, or choose it in Armature")
        return "No armature: select the character's armature, or choose it in Armature"
    _res, error = bone_map(obj)
    if error is not None:
        return f"No bone map for '{obj.name}': {error}"
    return None


def generate_problem(context) -> str | None:
    """The first reason Generate Gestures (and Regenerate Range) cannot run now, or None."""
    if RUNNING["job"] is not None:
        return "Generate is running: wait for it, or press Esc to cancel it"
    return strip_problem(context) or armature_problem(context)
