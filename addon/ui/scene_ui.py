# SPDX-License-Identifier: GPL-3.0-or-later
"""Gestures ▸ Scene: several characters, each its own sound strip, generated in one go.

The rows live in ``Scene.ddcccae.scene_pairs`` (:class:`properties.DDCCCAE_PG_scene_pair`):
a sound strip (by name) -> an armature, and the options the row sets for itself (style,
library, variety, amplitude, seed; the others are the Gestures panel's). Operators (thin;
the work is in :mod:`scene`):

* ``ddcccae.scene_fill``: fill (or refresh) the rows with :func:`scene.auto_pairs` from the
  sequencer's sound strips (muted ones left out) and the view layer's armatures; a row that
  stays with its armature keeps its own options.
* ``ddcccae.scene_pair_add`` / ``ddcccae.scene_pair_remove``: edit the list by hand.
* ``ddcccae.generate_scene`` (Generate All): one :class:`scene.SceneJob` for all rows. In the
  UI it runs modal (one progress bar, status text, ESC cancels every character and changes
  nothing); in background mode and from scripts ``execute`` runs it synchronously. Every
  check of every row runs before anything is changed, so one bad row (no bone map, no or
  unreadable audio, an armature in two rows) is one error naming the row, and no armature
  changes. It is one undo step for the whole scene.
"""

from __future__ import annotations

import dataclasses

import bpy

from ...ddcccae_core.common.errors import GestureError
from .. import compat, scene
from . import operators, panels, properties, readiness


def sound_strips(context) -> list:
    """The scene's sound strips that can be heard (meta children included, muted ones not)."""
    return [s for s in compat.sequencer_strips(context.scene, include_meta_children=True)
            if s.type == 'SOUND' and not s.mute]


def view_layer_armatures(context) -> list:
    """The armature objects of the view layer, in its order."""
    return [o for o in context.view_layer.objects if o.type == 'ARMATURE']


def row_label(index: int, row) -> str:
    """How reports name a row: ``row 2 ('bob.wav' -> 'Bob')`` (1-based, as the list shows)."""
    arm = row.armature.name if row.armature is not None else "no armature"
    return f"row {index + 1} ('{row.sound_strip or 'no strip'}' -> '{arm}')"


def row_options(base, props, row):
    """``base`` (the scene's options, :func:`operators.options_from_scene`) with the row's own
    style, library, variety, amplitude and seed where the row sets them. The start frame is
    the strip's own in a scene (a shared start-frame override would put every voice at once)."""
    style = row.style if row.use_style else props.style
    source = row if row.use_library else props
    return dataclasses.replace(
        base, style=style.lower(), start_frame=None,
        library=properties.library_option(source) if style == 'MATCHED' else "",
        variety=row.variety if row.use_variety else base.variety,
        amplitude=row.amplitude if row.use_amplitude else base.amplitude,
        seed=row.seed if row.use_seed else base.seed)


def pairs_from_rows(context) -> list[scene.Pair]:
    """The rows as :class:`scene.Pair` s. GestureError naming the row for a strip name that
    is not in the sequencer or an armature no longer in the scene (deleted: the row still
    holds it); every other check is :class:`scene.SceneJob`'s."""
    props = properties.settings(context.scene)
    base = operators.options_from_scene(context)
    strips = {s.name: s for s in compat.sequencer_strips(context.scene, include_meta_children=True)}
    pairs = []
    for i, row in enumerate(props.scene_pairs):
        label = row_label(i, row)
        if row.armature is not None and context.scene.objects.get(row.armature.name) != row.armature:
            raise GestureError(f"{label}: armature '{row.armature.name}' is not in this scene")
        strip = None
        if row.sound_strip:
            strip = strips.get(row.sound_strip)
            if strip is None:
                raise GestureError(f"{label}: no strip named '{row.sound_strip}' in the Video Sequencer")
        pairs.append(scene.Pair(armature=row.armature, options=row_options(base, props, row),
                                strip=strip, label=label))
    return pairs


def fill_rows(context) -> tuple[int, list[str], list[str]]:
    """Fill ``scene_pairs`` from :func:`scene.auto_pairs`; a row whose armature is paired again
    keeps its own options. Returns (rows, strips left without an armature, armatures left
    without a strip). When nothing pairs, the rows stay as they were."""
    props = properties.settings(context.scene)
    strips, arms = sound_strips(context), view_layer_armatures(context)
    pairs = scene.auto_pairs(strips, arms)
    if not pairs:
        return 0, [s.name for s in strips], [a.name for a in arms]
    kept = {}
    for row in props.scene_pairs:
        if row.armature is not None:
            kept[row.armature.name] = {k: getattr(row, k) for k in _OWN_OPTIONS}
    props.scene_pairs.clear()
    for strip, arm in pairs:
        row = props.scene_pairs.add()
        row.sound_strip, row.armature = strip.name, arm
        for k, v in kept.get(arm.name, {}).items():
            setattr(row, k, v)
    props.scene_pair_index = min(props.scene_pair_index, len(pairs) - 1)
    paired_strips = {s.name for s, _ in pairs}
    paired_arms = {a.name for _, a in pairs}
    return (len(pairs), [s.name for s in strips if s.name not in paired_strips],
            [a.name for a in arms if a.name not in paired_arms])


# Toggles first, values after: switching a toggle on copies the scene's values into the
# row (properties._override_toggled), which must not overwrite the kept ones.
_OWN_OPTIONS = (*properties.PAIR_OVERRIDES, "style", "library", "library_file", "variety",
                "amplitude", "seed")


class DDCCCAE_OT_scene_fill(bpy.types.Operator):
    """Fill the scene's rows: each sound strip with the armature of the same name, else the one its name contains, else in channel order"""

    bl_idname = "ddcccae.scene_fill"
    bl_label = "Fill"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        n, strips_left, arms_left = fill_rows(context)
        if n == 0:
            self.report({'WARNING'}, "Scene: nothing to pair (rows unchanged): it needs sound strips "
                                     "(not muted) in the Video Sequencer and armatures in the view layer")
            return {'CANCELLED'}
        rest = ""
        if strips_left:
            rest += f"; strips without an armature: {', '.join(strips_left)}"
        if arms_left:
            rest += f"; armatures without a strip: {', '.join(arms_left)}"
        self.report({'INFO'}, f"Scene: {n} pair{'s' if n != 1 else ''}{rest}")
        return {'FINISHED'}


class DDCCCAE_OT_scene_pair_add(bpy.types.Operator):
    """Add a row to the scene (a sound strip and the armature it drives)"""

    bl_idname = "ddcccae.scene_pair_add"
    bl_label = "Add Pair"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        props = properties.settings(context.scene)
        props.scene_pairs.add()
        props.scene_pair_index = len(props.scene_pairs) - 1
        return {'FINISHED'}


class DDCCCAE_OT_scene_pair_remove(bpy.types.Operator):
    """Remove the active row from the scene (the strip and the armature stay)"""

    bl_idname = "ddcccae.scene_pair_remove"
    bl_label = "Remove Pair"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        props = properties.settings(context.scene)
        return 0 <= props.scene_pair_index < len(props.scene_pairs)

    def execute(self, context):
        props = properties.settings(context.scene)
        props.scene_pairs.remove(props.scene_pair_index)
        props.scene_pair_index = max(0, min(props.scene_pair_index, len(props.scene_pairs) - 1))
        return {'FINISHED'}


class DDCCCAE_OT_generate_scene(operators.ModalJobOperator, bpy.types.Operator):
    """Generate gestures for every row of the scene, each armature from its own sound strip, in new actions named after the strips (one undo step)"""

    bl_idname = "ddcccae.generate_scene"
    bl_label = "Generate All"
    bl_options = {'REGISTER', 'UNDO'}
    _label = "Generate All"
    _cancelled = "Generate All cancelled: no armature was changed"

    @classmethod
    def poll(cls, context):
        if readiness.RUNNING["job"] is not None:
            cls.poll_message_set("Generate is running: wait for it, or press Esc to cancel it")
            return False
        if not properties.settings(context.scene).scene_pairs:
            cls.poll_message_set("No pairs: press Fill, or add a row per character")
            return False
        return True

    def _start(self, context) -> scene.SceneJob:
        return scene.SceneJob(context, pairs_from_rows(context), report=self._info,
                              look_at_speaker=bool(properties.settings(context.scene).scene_look_at_speaker))

    def _status(self, job) -> str:
        current = next((j for j in job.jobs if j.generation.result is None), job.jobs[-1])
        return (f"Generating the scene ({len(job.jobs)} characters), '{current.armature.name}' "
                f"from '{current.name}': {100 * job.progress:.0f} %  (Esc to cancel)")

    def _done(self, job):
        for character in job.jobs:
            operators.LAST_MOTION[character.armature.name] = character.positions()
        first, end = job.span
        self.report({'INFO'}, f"Scene: keyed {len(job.jobs)} characters over frames {first:g}–{end:g}: "
                    + ", ".join(f"'{j.armature.name}' <- '{j.action.name}'" for j in job.jobs))


class DDCCCAE_UL_scene_pairs(bpy.types.UIList):
    """Sound strip -> armature, and the bone map the armature gets"""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        editor = context.scene.sequence_editor
        split = layout.split(factor=0.36, align=True)
        if editor is not None:
            split.prop_search(item, "sound_strip", editor, compat.sequencer_collection_names()[1],
                              text="", icon='SOUND')
        else:
            split.prop(item, "sound_strip", text="", icon='SOUND')
        split = split.split(factor=0.5, align=True)
        split.prop(item, "armature", text="", icon='ARMATURE_DATA')
        if item.armature is not None:
            text, ok = panels.bone_map_brief(item.armature)
            split.label(text=text, icon='GROUP_BONE' if ok else 'ERROR')
        else:
            split.label(text="")


def _own_or_scene(layout, row, props, toggle: str, names: tuple[str, ...]) -> None:
    """The row's own value (editable) when its toggle is on, else the scene's (greyed): what
    Generate All will use is what is shown. The toggle sits before the first value, as the
    main panel's start-frame override does."""
    own = getattr(row, toggle)
    source = row if own else props
    for k, name in enumerate(names):
        if k == 0:
            line = layout.row(heading=source.bl_rna.properties[name].name)
            line.prop(row, toggle, text="")
            sub = line.row()
            sub.enabled = own
            sub.prop(source, name, text="")
        else:
            sub = layout.row()
            sub.enabled = own
            sub.prop(source, name)


def draw_scene_panel(layout, context) -> None:
    """The Scene panel's content (shared by the 3D View and Sequencer)."""
    props = properties.settings(context.scene)
    layout.use_property_decorate = False
    row = layout.row()
    row.template_list("DDCCCAE_UL_scene_pairs", "", props, "scene_pairs", props, "scene_pair_index", rows=3)
    col = row.column(align=True)
    col.operator(DDCCCAE_OT_scene_pair_add.bl_idname, text="", icon='ADD')
    col.operator(DDCCCAE_OT_scene_pair_remove.bl_idname, text="", icon='REMOVE')
    layout.operator(DDCCCAE_OT_scene_fill.bl_idname, icon='FILE_REFRESH')
    if 0 <= props.scene_pair_index < len(props.scene_pairs):
        pair = props.scene_pairs[props.scene_pair_index]
        box = layout.column()
        box.use_property_split = True
        editor = context.scene.sequence_editor
        if editor is not None:
            box.prop_search(pair, "sound_strip", editor, compat.sequencer_collection_names()[1],
                            text="Strip", icon='SOUND')
        else:
            box.prop(pair, "sound_strip", text="Strip", icon='SOUND')
        box.prop(pair, "armature", icon='ARMATURE_DATA')
        if pair.armature is not None:
            panels.wrapped_label(box, context, panels.bone_map_summary(pair.armature), icon='GROUP_BONE')
        style = pair.style if pair.use_style else props.style
        _own_or_scene(box, pair, props, "use_style", ("style",))
        lib = box.column()
        lib.active = style == 'MATCHED'
        _own_or_scene(lib, pair, props, "use_library", ("library_choice", "library_file"))
        _own_or_scene(lib, pair, props, "use_variety", ("variety",))
        _own_or_scene(box, pair, props, "use_amplitude", ("amplitude",))
        _own_or_scene(box, pair, props, "use_seed", ("seed",))
    if not props.rest_in_pauses:
        layout.label(text="Rest in Pauses is off: listeners keep gesturing", icon='INFO')
    layout.prop(props, "scene_look_at_speaker")
    col = layout.column(align=True)
    col.scale_y = 1.3
    col.operator(DDCCCAE_OT_generate_scene.bl_idname, icon='COMMUNITY')


DDCCCAE_PT_scene_view3d, DDCCCAE_PT_scene_sequencer = panels.sidebar_panels(
    "scene", "Scene", draw_scene_panel,
    ("Several characters, each with its own sound strip, generated in one go",) * 2, parent="gestures", closed=True)


CLASSES = (DDCCCAE_OT_scene_fill, DDCCCAE_OT_scene_pair_add, DDCCCAE_OT_scene_pair_remove,
           DDCCCAE_OT_generate_scene, DDCCCAE_UL_scene_pairs, DDCCCAE_PT_scene_view3d,
           DDCCCAE_PT_scene_sequencer)
register, unregister = bpy.utils.register_classes_factory(CLASSES)
