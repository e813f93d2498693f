# SPDX-License-Identifier: GPL-3.0-or-later
"""``batch.py generate``: speech -> gesture keys on a rig -> .blend (+ MP4 preview, BVH),
every option and path checked first (:func:`options.check_generate`)."""

from __future__ import annotations

import os
import time
from pathlib import Path

from ...ddcccae_core.common import errors, limits
from .import_check import ImportCheck, import_reason, import_rig, read_file
from .options import check_generate
from .process import CONSOLE, Progress, finished, import_bpy, outputs


def sound_strip(bpy, compat, scene, audio: Path, frame: int):
    used = {s.channel for s in compat.sequencer_strips(scene)}
    channel = next(c for c in range(1, 129) if c not in used)
    return compat.new_sound_strip(scene, audio.stem, str(audio), channel=channel, frame_start=frame)


def cmd_generate(args) -> int:
    paths = check_generate(args)
    # Blender's own messages go to <out>.log beside the .blend (a temporary name until the
    # run has succeeded, like every output).
    log = paths.out.with_suffix(".log")
    paths.out.parent.mkdir(parents=True, exist_ok=True)  # every check has passed
    log_tmp = paths.out.parent / f".{log.name}.{os.getpid()}.tmp"
    CONSOLE.capture(log_tmp)
    with ImportCheck([(f"{option} {path}", path) for option, path in (("--blend", paths.blend),
                                                                        ("--rig", paths.rig_file)) if path]) as check:
        bpy = import_bpy()  # while the check reads the files
        from .. import compat, generate, render, strip_audio

        t0 = time.monotonic()
        options = generate.GenerateOptions(
            amplitude=args.amplitude, smoothing=not args.no_smoothing, bones=args.bones,
            bone_map=args.bone_map, model_dir=args.model, start_frame=args.start_frame,
            style=args.style, library=args.library, variety=args.variety, seed=args.seed,
            rest=not args.no_rest, pause_seconds=args.pause_seconds, keep_poses=args.keep_poses,
            simplify=args.simplify, cues=tuple(args.cue), vocabulary=args.vocabulary)
        options.check()  # every option's type and range, before the scene is touched
        if options.style == "matched":  # a missing or corrupt library, too (kept loaded for the run)
            generate.library_files.load_library(options.library)
        check.finish()
    if paths.blend:
        try:
            read_file(bpy, paths.blend)
        except RuntimeError as err:
            raise errors.GestureError(f"--blend {paths.blend}: Blender cannot read it: {import_reason(str(err))}") from None
    elif not bpy.data.filepath:
        # No .blend was opened: start from an empty scene, so that Blender's factory cube,
        # camera and light never reach the saved file or the preview (they hid the character).
        bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    armature = import_rig(bpy, args.rig, paths.rig_file)
    if args.fps:  # after the import: Blender's FBX importer sets the scene rate to the file's
        scene.render.fps, scene.render.fps_base = render.fps_fraction(args.fps)
    start = int(args.start_frame) if args.start_frame is not None else scene.frame_start

    generating = Progress("generating")

    def progress(fraction):
        generating.update(fraction, 1.0)

    if args.frames is not None:  # Regenerate Range: the audio's timing as the first generation had it
        from .. import regenerate

        job = regenerate.regenerate_range(bpy.context, armature=armature, frames=limits.frame_range(args.frames),
                                          audio_path=str(paths.audio), options=options,
                                          progress=progress, report=generating.note)
        job.action = job.new_action
    elif strip_audio.has_audio_support():
        strip = sound_strip(bpy, compat, scene, paths.audio, start)
        job = generate.generate_gestures(bpy.context, armature=armature, strip=strip,
                                         options=options, progress=progress, report=generating.note)
    else:
        job = generate.generate_gestures(bpy.context, armature=armature, audio_path=str(paths.audio),
                                         options=options, progress=progress, report=generating.note)
    generating.close()
    first, last = job.action.frame_range
    if last > limits.START_FRAME_MAX:  # Blender's MAXFRAME: the last key must be a frame too
        raise errors.GestureError(f"the motion ends at frame {last:.0f}, past Blender's last frame "
                                  f"{limits.START_FRAME_MAX}: choose an earlier --start-frame or a lower --fps")
    if args.frames is None:
        scene.frame_start, scene.frame_end = int(first), int(round(last))
    with outputs() as output:
        blend_tmp = output(paths.out)
        try:  # a copy: the open file keeps its name, and relative paths stay right (same folder)
            compat.save_copy(str(blend_tmp))
        except RuntimeError as err:
            raise errors.OutputError(f"cannot write {paths.out}: {str(err).strip().splitlines()[0]}") from None
        if paths.bvh:
            from ...ddcccae_core.motion import bvh_export

            bvh_export.write_positions_bvh(output(paths.bvh), job.positions())
        if paths.preview:
            rendering = Progress(f"rendering {args.resolution[0]}x{args.resolution[1]} {args.quality}",
                                  "frames")
            render.render_preview(bpy.context, output(paths.preview), armature=armature,
                                  resolution=args.resolution, engine=args.engine,
                                  quality=args.quality, report=lambda *_: None,
                                  progress=rendering.update)
            rendering.close()
    return finished([paths.out, paths.bvh, paths.preview], log_tmp, log, t0)

