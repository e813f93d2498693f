# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators of the Gestures panel: Generate Gestures, Export BVH, Render Preview.

They are thin (docs/architecture.md): gather the scene's settings, call the plain functions in
:mod:`generate`, :mod:`render` and :mod:`ddcccae_core.motion.bvh_export`, and turn core errors
into reports. Generate Gestures runs modal with a timer in the UI (progress bar, status
text, ESC cancels and leaves the scene as it was) and synchronously in background mode
and from scripts (``bpy.ops.ddcccae.generate_gestures()`` → ``execute``).
"""

from __future__ import annotations

import os

import bpy
import numpy as np

from ...ddcccae_core.motion import bvh_export
from ...ddcccae_core.common import files
from ...ddcccae_core.common.errors import GestureError
from ...ddcccae_core.model.runtime import GenerationCancelled
from .. import compat, generate, poses, regenerate, render
from . import preferences, properties, readiness
from .readiness import chosen_armature, chosen_strip  # noqa: F401  (the panels' and operators' target)

#: Generated motion per armature (name -> (T, 45, 3) at 20 fps), for Export BVH. Kept in
#: memory only: the keys in the Action are what is saved with the .blend.
LAST_MOTION: dict[str, np.ndarray] = {}


def default_output_path(context, obj, suffix: str) -> str:
    """``<output folder>/<object name><suffix>``, the name made safe for a file name first:
    an object may be called ``/etc/x``, ``../../x`` or ``a/b``, and the file must still land
    in the output folder (:func:`bpy.path.clean_name`: every character but A-Z, a-z, 0-9
    becomes ``_``)."""
    name = bpy.path.clean_name(obj.name) or "armature"
    return os.path.join(preferences.output_directory(context), name + suffix)


def open_file_browser(operator, context, suffix: str) -> set:
    """Ask where to write, as Blender's exporters do: the file browser opens on
    ``<output folder>/<object name><suffix>`` (:func:`default_output_path`; the folder is
    made first so the browser can show it). In background mode, no browser: write there."""
    if not operator.filepath:
        operator.filepath = default_output_path(context, chosen_armature(context), suffix)
    if bpy.app.background:
        return operator.execute(context)
    try:
        os.makedirs(os.path.dirname(operator.filepath), exist_ok=True)
    except OSError:
        pass  # the browser shows where the folder would be; execute reports a real failure
    context.window_manager.fileselect_add(operator)
    return {'RUNNING_MODAL'}


def options_from_scene(context) -> generate.GenerateOptions:
    props = properties.settings(context.scene)
    model_file = preferences.preferences(context).model_file
    return generate.GenerateOptions(
        amplitude=props.amplitude, smoothing=props.smoothing,
        start_frame=float(props.start_frame) if props.use_start_frame else None,
        bones=props.bones, bone_map=getattr(props, "bone_map", "") or "",
        model_dir=os.path.dirname(bpy.path.abspath(model_file)) if model_file else "",
        keep_previous=props.keep_previous, seed=props.seed, style=props.style.lower(),
        # The library choice stays in the panel (greyed) while Model Only is chosen.
        library=properties.library_option(props) if props.style == 'MATCHED' else "",
        variety=props.variety, rest=props.rest_in_pauses, pause_seconds=props.pause_seconds,
        keep_poses=None if props.keep_poses else False,
        simplify=props.simplify_tolerance if props.simplify else 0.0,
        cue_markers=True)  # timeline markers named after a gesture are cues (addon/cues.py)


class ModalTimer:
    """A modal operator's timer, progress bar and status text: started together, removed
    together (also on an error), so nothing is left behind in the window."""

    _timer = None

    def _modal_start(self, context) -> set:
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def _stop(self, context) -> None:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)


class ModalJobOperator(ModalTimer):
    """What Generate Gestures and Generate All share: a job with ``step() -> bool``,
    ``progress`` and ``finish()``, run at once in background mode and from scripts
    (``execute``), modal with a timer in the UI (progress bar, status text, ESC cancels and
    changes nothing). A subclass gives ``_start(context)``, ``_done(job)``, ``_status(job)``,
    ``_label`` (the console's progress line) and ``_cancelled`` (the ESC report)."""

    _job = None
    _label = ""
    _cancelled = ""

    def _info(self, message):
        self.report({'INFO'}, message)

    def execute(self, context):
        try:
            job = self._start(context)
            while not job.step():
                print(f"\r{self._label}: {100 * job.progress:5.1f} %", end="", flush=True)
            print()
            job.finish()
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        self._done(job)
        return {'FINISHED'}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        if readiness.RUNNING["job"] is not None:  # poll says so too; a queued second click
            self.report({'ERROR'}, "Generate is already running: wait for it, or press Esc to cancel it")
            return {'CANCELLED'}
        try:
            self._job = self._start(context)
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        readiness.RUNNING["job"] = self._job  # a second Generate is refused until _stop
        return self._modal_start(context)

    def _stop(self, context) -> None:
        # Only a generation marks the run as going (a library build does not), and only its own.
        if readiness.RUNNING["job"] is self._job:
            readiness.RUNNING["job"] = None
        ModalTimer._stop(self, context)

    def cancel(self, context):
        """Blender ends the run itself (a file is opened, the window closes, Blender quits):
        nothing was written yet (keys are written at the end only), so nothing is lost."""
        self._stop(context)

    def modal(self, context, event):
        if event.type == 'ESC':
            self._stop(context)
            self.report({'WARNING'}, self._cancelled)
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        job = self._job
        try:
            finished = job.step()
            context.window_manager.progress_update(int(100 * job.progress))
            if context.workspace is not None:
                context.workspace.status_text_set(self._status(job))
            if not finished:
                return {'RUNNING_MODAL'}
            job.finish()
        except (GestureError, GenerationCancelled) as err:
            self._stop(context)
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        except ReferenceError:  # the armature or strip was deleted while the run went on
            self._stop(context)
            self.report({'ERROR'}, f"{self._label} stopped: the armature or sound strip was deleted "
                                   f"during the run; nothing was written")
            return {'CANCELLED'}
        self._stop(context)
        self._done(job)
        return {'FINISHED'}


class DDCCCAE_OT_generate_gestures(ModalJobOperator, bpy.types.Operator):
    """Generate upper-body gesture keys for the armature from the speech of the sound strip, in a new Action"""

    bl_idname = "ddcccae.generate_gestures"
    bl_label = "Generate Gestures"
    bl_options = {'REGISTER', 'UNDO'}
    _label = "Generate Gestures"
    _cancelled = "Generate Gestures cancelled: nothing was changed"

    @classmethod
    def poll(cls, context):
        problem = readiness.generate_problem(context)
        if problem:
            cls.poll_message_set(problem)
            return False
        return True

    def _start(self, context):
        return generate.GestureJob(context, armature=chosen_armature(context), strip=chosen_strip(context),
                                   options=options_from_scene(context), report=self._info)

    def _status(self, job) -> str:
        return f"Generating gestures from '{job.name}': {100 * job.progress:.0f} %  (Esc to cancel)"

    def _done(self, job):
        LAST_MOTION[job.armature.name] = job.positions()


class DDCCCAE_OT_regenerate_range(bpy.types.Operator):
    """Generate frames A..B of the armature's generated action again with the panel's seed, variety and style (default: the scene's preview range); every key outside stays as it is"""

    bl_idname = "ddcccae.regenerate_range"
    bl_label = "Regenerate Range"
    bl_options = {'REGISTER', 'UNDO'}

    frame_start: bpy.props.IntProperty(name="First Frame", options={'SKIP_SAVE'},
                                       description="First scene frame to regenerate (default: the preview range's)")
    frame_end: bpy.props.IntProperty(name="Last Frame", options={'SKIP_SAVE'},
                                     description="Last scene frame to regenerate (default: the preview range's)")

    @classmethod
    def poll(cls, context):
        return DDCCCAE_OT_generate_gestures.poll(context)

    def execute(self, context):
        arm = chosen_armature(context)
        try:
            action = regenerate.generated_action(arm)
            a, b = regenerate.default_range(context.scene, action)
            if self.properties.is_property_set("frame_start"):
                a = self.frame_start
            if self.properties.is_property_set("frame_end"):
                b = self.frame_end
            job = regenerate.regenerate_range(context, armature=arm, frames=(a, b), strip=chosen_strip(context),
                                              options=options_from_scene(context),
                                              report=lambda m: self.report({'INFO'}, m))
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        self.frame_start, self.frame_end = job.frames
        return {'FINISHED'}


class DDCCCAE_OT_key_pose(bpy.types.Operator):
    """Key the rotation of the selected bones at the current frame as a pose for Generate to keep (the keyframe type of the timeline, Keyframe if that is Generated; also over generated keys)"""

    bl_idname = "ddcccae.key_pose"
    bl_label = "Key Pose"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if chosen_armature(context) is None:
            cls.poll_message_set("No armature: select the character's armature")
            return False
        if not (getattr(context, "selected_pose_bones", None) or getattr(context, "active_pose_bone", None)):
            cls.poll_message_set("Select the bones of the pose in Pose Mode")
            return False
        return True

    def execute(self, context):
        arm = chosen_armature(context)
        bones = [pb.name for pb in (context.selected_pose_bones or [context.active_pose_bone])
                 if pb.id_data == arm]
        keytype = context.scene.tool_settings.keyframe_type
        try:
            n = poses.key_pose(arm, bones, context.scene.frame_current,
                               keytype if keytype != 'GENERATED' else 'KEYFRAME')
        except GestureError as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        self.report({'INFO'}, f"keyed a pose on {len(bones)} bone(s) at frame {context.scene.frame_current} ({n} keys)")
        return {'FINISHED'}


class DDCCCAE_OT_export_bvh(bpy.types.Operator):
    """Export the last generated motion of the armature as a BVH on the Trinity skeleton at 20 fps (GENEA-compatible)"""

    bl_idname = "ddcccae.export_bvh"
    bl_label = "Export BVH"

    filepath: bpy.props.StringProperty(subtype='FILE_PATH', options={'SKIP_SAVE'})
    filter_glob: bpy.props.StringProperty(default="*.bvh", options={'HIDDEN'})
    check_existing: bpy.props.BoolProperty(default=True, options={'HIDDEN'})

    @classmethod
    def poll(cls, context):
        arm = chosen_armature(context)
        if arm is None or arm.name not in LAST_MOTION:
            cls.poll_message_set("Generate gestures for this armature first")
            return False
        return True

    def invoke(self, context, _event):
        return open_file_browser(self, context, ".bvh")

    def execute(self, context):
        arm = chosen_armature(context)
        path = bpy.path.abspath(self.filepath or default_output_path(context, arm, ".bvh"))
        try:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            out = bvh_export.write_positions_bvh(path, LAST_MOTION[arm.name])  # atomic (bvh.write_bvh)
        except (GestureError, OSError) as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Wrote {out}")
        return {'FINISHED'}


class DDCCCAE_OT_render_preview(bpy.types.Operator):
    """Render a preview video of the scene (H.264 + AAC of the sound strips, Workbench) framing the armature's upper body"""

    bl_idname = "ddcccae.render_preview"
    bl_label = "Render Preview"

    filepath: bpy.props.StringProperty(subtype='FILE_PATH', options={'SKIP_SAVE'})
    filter_glob: bpy.props.StringProperty(default="*.mp4", options={'HIDDEN'})
    check_existing: bpy.props.BoolProperty(default=True, options={'HIDDEN'})
    resolution_x: bpy.props.IntProperty(name="Width", default=640, min=16, max=7680)
    resolution_y: bpy.props.IntProperty(name="Height", default=360, min=16, max=4320)
    fps: bpy.props.FloatProperty(name="Frame Rate", default=0.0, min=0.0, max=240.0,
                                 description="Frames per second of the video (0: the scene's)")
    engine: bpy.props.EnumProperty(name="Engine", default='WORKBENCH', items=(
        ('WORKBENCH', "Workbench", "Fast solid shading"),
        ('EEVEE', "EEVEE", "Real-time engine, one sample"),
        ('CYCLES', "Cycles", "Path tracing, 8 samples on the CPU")))

    @classmethod
    def poll(cls, context):
        if chosen_armature(context) is None:
            cls.poll_message_set("No armature to frame: select the character's armature")
            return False
        return True

    def invoke(self, context, _event):
        return open_file_browser(self, context, "_preview.mp4")

    def execute(self, context):
        arm = chosen_armature(context)
        path = bpy.path.abspath(self.filepath or default_output_path(context, arm, "_preview.mp4"))
        if not path.lower().endswith(".mp4"):
            path = os.path.splitext(path)[0] + ".mp4"  # the movie writer makes MP4 only
        try:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            with files.atomic_path(path) as tmp:  # an older video stays whole until this one is
                render.render_preview(context, tmp, armature=arm,
                                      resolution=(self.resolution_x, self.resolution_y),
                                      fps=self.fps or None, engine=self.engine,
                                      quality=properties.settings(context.scene).render_quality,
                                      report=lambda m: self.report({'INFO'}, m))
            out = path
        except (GestureError, OSError, RuntimeError) as err:
            self.report({'ERROR'}, str(err))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Wrote {out}")
        return {'FINISHED'}


CLASSES = (DDCCCAE_OT_generate_gestures, DDCCCAE_OT_regenerate_range, DDCCCAE_OT_key_pose, DDCCCAE_OT_export_bvh,
           DDCCCAE_OT_render_preview)
register, unregister = bpy.utils.register_classes_factory(CLASSES)
