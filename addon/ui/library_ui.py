# SPDX-License-Identifier: GPL-3.0-or-later
"""Gestures ▸ Motion Library: build, list, choose and remove the user's motion libraries.

Operators (thin; the work is in :mod:`library_build` and :mod:`library_files`):

* ``ddcccae.library_from_files``: a library from BVH files or a folder (file browser).
* ``ddcccae.library_from_actions``: a library from actions of the armature (a dialog lists
  the actions that key its mapped bones).
* ``ddcccae.library_use``: make a library the one Generate Gestures draws from.
* ``ddcccae.library_remove``: delete one of the user's libraries (asks first).

Builds run modal in the UI: progress bar, status text, ESC cancels and writes nothing. In
background mode and from scripts (``bpy.ops.ddcccae.library_from_actions(...)``) ``execute``
runs the same work synchronously. Building writes a file only; it is not an undo step.
"""

from __future__ import annotations

from pathlib import Path

import bpy

from ...ddcccae_core.common.errors import GestureError, LibraryError
from .. import library_build, library_files
from . import operators, panels, properties


def _user_library_names() -> set[str]:
    return {e.name for e in library_files.user_libraries()}


class _Build(operators.ModalTimer):
    """What the two build operators share: name/mirror/overwrite, the modal loop."""

    bl_options = {'REGISTER'}

    _work = None

    def _start_work(self, context, work) -> set:
        self._work = work
        return self._modal_start(context)

    def _cancel_work(self) -> None:
        raise NotImplementedError

    def _finish_work(self, context) -> Path:
        raise NotImplementedError

    def modal(self, context, event):
        if event.type == 'ESC':
            self._cancel_work()
            self._stop(context)
            self.report({'WARNING'}, "Library build cancelled: nothing was written")
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return self._other_event()
        work = self._work
        try:
            finished = work.step()
            context.window_manager.progress_update(int(100 * work.progress))
            if context.workspace is not None:
                context.workspace.status_text_set(
                    f"Building motion library '{self.name}': {100 * work.progress:.0f} %  (Esc to cancel)")
            if not finished:
                return {'RUNNING_MODAL'}
            path = self._finish_work(context)
        except GestureError as err:
            self._cancel_work()
            self._stop(context)
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        except BaseException:  # a bug: still leave no timer, progress bar or played action behind
            self._cancel_work()
            self._stop(context)
            raise
        self._stop(context)
        self.report({'INFO'}, f"Built motion library '{path.stem}' ({path})")
        _after_build(context, path)
        return {'FINISHED'}

    def _other_event(self):
        return {'PASS_THROUGH'}


def _after_build(context, path: Path) -> None:
    """A new library becomes the scene's choice, as users expect after building one."""
    props = properties.settings(context.scene)
    props.library_file = ""
    props.library = path.stem


class DDCCCAE_OT_library_from_files(_Build, bpy.types.Operator):
    """Build a motion library from BVH files, or from every BVH in a folder and its sub-folders"""

    bl_idname = "ddcccae.library_from_files"
    bl_label = "Library from BVH Files"

    filepath: bpy.props.StringProperty(subtype='FILE_PATH', options={'SKIP_SAVE'})
    directory: bpy.props.StringProperty(subtype='DIR_PATH', options={'SKIP_SAVE'})
    files: bpy.props.CollectionProperty(type=bpy.types.OperatorFileListElement, options={'SKIP_SAVE'})
    filter_glob: bpy.props.StringProperty(default="*.bvh", options={'HIDDEN'})
    name: bpy.props.StringProperty(name="Name", default="My motion",
                                   description="Name of the new library (its file name)")
    mirror: bpy.props.BoolProperty(name="Mirror", default=True,
                                   description="Also add each clip mirrored left to right")
    overwrite: bpy.props.BoolProperty(name="Overwrite", default=False,
                                      description="Replace a library of the same name")
    joint_map: bpy.props.StringProperty(
        name="Joint Map", default="",
        description="Bone-map preset naming the BVH's joints (empty: detect, like the retarget presets)")

    def _sources(self) -> list[str]:
        names = [f.name for f in self.files if f.name]
        if names:
            return [str(Path(self.directory) / n) for n in names]
        if self.filepath and Path(bpy.path.abspath(self.filepath)).is_file():
            return [self.filepath]
        return [self.directory or self.filepath] if (self.directory or self.filepath) else []

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        try:
            sources = self._sources()
            if bpy.app.background or context.window is None:
                path = library_build.build_from_files(
                    sources, name=self.name, mirror=self.mirror, joint_map=self.joint_map,
                    overwrite=self.overwrite, report=lambda m: self.report({'INFO'}, m))
                _after_build(context, path)
                return {'FINISHED'}
            work = library_build.FileBuild(sources, name=self.name, mirror=self.mirror,
                                           joint_map=self.joint_map, overwrite=self.overwrite)
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        return self._start_work(context, work)

    def _cancel_work(self) -> None:
        if self._work is not None:
            self._work.cancel()

    def _finish_work(self, context) -> Path:
        return self._work.finish()


class DDCCCAE_PG_action_choice(bpy.types.PropertyGroup):
    """One action offered to the library builder."""

    name: bpy.props.StringProperty(name="Action")
    use: bpy.props.BoolProperty(name="Use", default=True)


class DDCCCAE_OT_library_from_actions(_Build, bpy.types.Operator):
    """Build a motion library from actions of the armature: the mapped bones' motion, sampled frame by frame"""

    bl_idname = "ddcccae.library_from_actions"
    bl_label = "Library from Actions"

    name: bpy.props.StringProperty(name="Name", default="My motion",
                                   description="Name of the new library (its file name)")
    mirror: bpy.props.BoolProperty(name="Mirror", default=True,
                                   description="Also add each clip mirrored left to right")
    overwrite: bpy.props.BoolProperty(name="Overwrite", default=False,
                                      description="Replace a library of the same name")
    actions: bpy.props.CollectionProperty(type=DDCCCAE_PG_action_choice, options={'SKIP_SAVE'})

    @classmethod
    def poll(cls, context):
        if operators.chosen_armature(context) is None:
            cls.poll_message_set("No armature: select the character's armature, or choose it in the panel")
            return False
        return True

    def invoke(self, context, event):
        arm = operators.chosen_armature(context)
        current = arm.animation_data.action if arm.animation_data else None
        bones = {b.name for b in arm.data.bones}
        self.actions.clear()
        for action in bpy.data.actions:
            if library_build.keyed_bones(arm, action) & bones:
                item = self.actions.add()
                item.name, item.use = action.name, current is None or action == current
        if not len(self.actions):
            self.report({'ERROR'}, f"no action keys a bone of '{arm.name}'")
            return {'CANCELLED'}
        return context.window_manager.invoke_props_dialog(self, width=360)

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "name")
        row = layout.row()
        row.prop(self, "mirror")
        row.prop(self, "overwrite")
        col = layout.column(heading="Actions", align=True)
        for item in self.actions:
            col.prop(item, "use", text=item.name)

    def _chosen(self, arm) -> list:
        if not len(self.actions):  # from a script without a list: the armature's own action
            current = arm.animation_data.action if arm.animation_data else None
            return [current] if current is not None else []
        missing = [c.name for c in self.actions if c.use and c.name not in bpy.data.actions]
        if missing:
            raise LibraryError(f"no action named {missing[0]!r}")
        return [bpy.data.actions[c.name] for c in self.actions if c.use]

    def execute(self, context):
        arm = operators.chosen_armature(context)
        try:
            actions = self._chosen(arm)
            if bpy.app.background or context.window is None:
                path = library_build.build_from_actions(
                    context, armature=arm, actions=actions, name=self.name, mirror=self.mirror,
                    overwrite=self.overwrite, report=lambda m: self.report({'INFO'}, m))
                _after_build(context, path)
                return {'FINISHED'}
            self._path = library_build.output_path(self.name, overwrite=self.overwrite)
            work = library_build.ActionSampler(context, arm, actions)
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        return self._start_work(context, work)

    def _cancel_work(self) -> None:
        if self._work is not None:
            self._work.abort()

    def _finish_work(self, context) -> Path:
        return library_build.finish_from_actions(self._work, self._path, mirror=self.mirror)

    def _other_event(self):
        # The armature plays the actions while they are sampled: keep the user's hands off
        # the scene until it is put back.
        return {'RUNNING_MODAL'}


class DDCCCAE_OT_library_use(bpy.types.Operator):
    """Make this the library Generate Gestures draws its motion from"""

    bl_idname = "ddcccae.library_use"
    bl_label = "Use Library"
    bl_options = {'REGISTER', 'UNDO'}

    name: bpy.props.StringProperty(name="Library", description="Library name (empty: the bundled one)")

    def execute(self, context):
        if self.name and self.name not in _user_library_names():
            self.report({'ERROR'}, f"no user library named {self.name!r}")
            return {'CANCELLED'}
        props = properties.settings(context.scene)
        props.library, props.library_file = self.name, ""
        return {'FINISHED'}


class DDCCCAE_OT_library_remove(bpy.types.Operator):
    """Delete this motion library from your library folder"""

    bl_idname = "ddcccae.library_remove"
    bl_label = "Remove Library"
    bl_options = {'REGISTER'}

    name: bpy.props.StringProperty(name="Library")

    def invoke(self, context, event):
        return context.window_manager.invoke_confirm(self, event)

    def execute(self, context):
        try:
            path = library_files.remove_user_library(self.name)
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        for scene in bpy.data.scenes:
            props = properties.settings(scene)
            if props.library == path.stem:
                props.library = ""  # back to the bundled library
        self.report({'INFO'}, f"Removed motion library '{path.stem}' ({path})")
        return {'FINISHED'}


def draw_library_panel(layout, context) -> None:
    """The Motion Library panel's content (shared by the 3D View and Sequencer)."""
    props = properties.settings(context.scene)
    col = layout.column(align=True)
    chosen = "" if props.library_file else props.library
    row = col.row(align=True)
    row.operator(DDCCCAE_OT_library_use.bl_idname, text="Bundled (BEAT)",
                 icon='CHECKBOX_HLT' if not chosen and not props.library_file else 'CHECKBOX_DEHLT',
                 emboss=False).name = ""
    for entry in library_files.user_libraries():
        row = col.row(align=True)
        row.operator(DDCCCAE_OT_library_use.bl_idname, text=entry.name,
                     icon='CHECKBOX_HLT' if entry.name == chosen else 'CHECKBOX_DEHLT',
                     emboss=False).name = entry.name
        row.operator(DDCCCAE_OT_library_remove.bl_idname, text="", icon='X').name = entry.name
    if props.library_file:
        col.label(text=f"Using the file {Path(props.library_file).name}", icon='FILE')
    panels.wrapped_label(layout, context, f"Folder: {library_files.user_library_dir()}", icon='FILE_FOLDER')
    box = layout.column(heading="New")
    box.prop(props, "library_new_name")
    box.prop(props, "library_mirror")
    row = box.column(align=True)  # one under the other: "From Actions…" needs the width
    op = row.operator(DDCCCAE_OT_library_from_files.bl_idname, text="From BVH…", icon='FILEBROWSER')
    op.name, op.mirror = props.library_new_name, props.library_mirror
    op = row.operator(DDCCCAE_OT_library_from_actions.bl_idname, text="From Actions…", icon='ACTION')
    op.name, op.mirror = props.library_new_name, props.library_mirror


DDCCCAE_PT_library_view3d, DDCCCAE_PT_library_sequencer = panels.sidebar_panels(
    "library", "Motion Library", draw_library_panel,
    ("The motion libraries the Matched style draws from: yours and the bundled one",) * 2, parent="gestures", closed=True)


CLASSES = (DDCCCAE_OT_library_from_files, DDCCCAE_PG_action_choice, DDCCCAE_OT_library_from_actions,
           DDCCCAE_OT_library_use, DDCCCAE_OT_library_remove, DDCCCAE_PT_library_view3d,
           DDCCCAE_PT_library_sequencer)
register, unregister = bpy.utils.register_classes_factory(CLASSES)
