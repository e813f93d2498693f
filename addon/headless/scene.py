# SPDX-License-Identifier: GPL-3.0-or-later
"""``batch.py scene``: several characters, each with its own voice, in one .blend (+ MP4),
from a scene file (docs/blender.md, "Scenes with several speakers")."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

from ...ddcccae_core.common import errors
from .generate import sound_strip
from .import_check import check_imports, import_rig
from .options import RIG_SUFFIXES, check_scene, scene_options
from .process import CONSOLE, Progress, finished, import_bpy, outputs

def _place(bpy, objects, location, rotation_deg) -> None:
    """Move the imported character: its root objects turned by ``rotation_deg`` (XYZ Euler,
    degrees, about the world origin) and moved by ``location`` (m), on top of the transform
    the importer gave them (an FBX importer's axis conversion stays)."""
    from mathutils import Euler, Matrix

    place = Matrix.Translation(location) @ Euler([math.radians(a) for a in rotation_deg], "XYZ").to_matrix().to_4x4()
    for o in [o for o in objects if o.parent is None or o.parent not in objects]:
        o.matrix_world = place @ o.matrix_world


def cmd_scene(args) -> int:
    plan, out, preview = check_scene(args)
    log = out.with_suffix(".log")  # Blender's own messages, as for generate
    out.parent.mkdir(parents=True, exist_ok=True)  # every check has passed
    log_tmp = out.parent / f".{log.name}.{os.getpid()}.tmp"
    CONSOLE.capture(log_tmp)
    check_imports([(f"{plan.path}: character {c.name!r}: {c.rig}", Path(c.rig)) for c in plan.characters
                    if Path(c.rig).suffix.lower() in RIG_SUFFIXES])
    bpy = import_bpy()
    from .. import compat, generate, render, strip_audio
    from .. import scene as scene_mod

    t0 = time.monotonic()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    pairs, armatures = [], []
    for c in plan.characters:
        before = set(bpy.data.objects)
        try:
            armature = import_rig(bpy, "", c.rig)
        except errors.GestureError as err:
            raise type(err)(f"{plan.path}: character {c.name!r}: {err}") from None
        new = [o for o in bpy.data.objects if o not in before]
        _place(bpy, new, c.location, c.rotation)
        armature.name = c.name
        armatures.append(armature)
        pairs.append((c, armature))
    if plan.fps:  # after the imports: Blender's FBX importer sets the scene rate to the file's
        scene.render.fps, scene.render.fps_base = render.fps_fraction(plan.fps)
    bpy.context.view_layer.update()
    start = scene.frame_start
    jobs = []
    for c, armature in pairs:
        options = scene_options(generate, c)
        if strip_audio.has_audio_support():
            strip = sound_strip(bpy, compat, scene, c.audio, start)
            strip.name = c.name
            jobs.append(scene_mod.Pair(armature, options, strip=strip, label=f"character {c.name!r}"))
        else:
            jobs.append(scene_mod.Pair(armature, options, audio_path=str(c.audio), label=f"character {c.name!r}"))

    generating = Progress(f"generating {len(jobs)} characters")

    def progress(fraction):
        generating.update(fraction, 1.0)

    job = scene_mod.generate_scene(bpy.context, jobs, report=generating.note, progress=progress,
                                   look_at_speaker=plan.look_at_speaker)
    generating.close()
    first = min(a.frame_range[0] for a in (j.action for j in job.jobs))
    last = max(a.frame_range[1] for a in (j.action for j in job.jobs))
    scene.frame_start, scene.frame_end = int(first), int(round(last))
    with outputs() as output:
        blend_tmp = output(out)
        try:
            compat.save_copy(str(blend_tmp))
        except RuntimeError as err:
            raise errors.OutputError(f"cannot write {out}: {str(err).strip().splitlines()[0]}") from None
        if preview:
            rendering = Progress(f"rendering {args.resolution[0]}x{args.resolution[1]} {args.quality}", "frames")
            render.render_preview(bpy.context, output(preview), armatures=armatures,
                                            resolution=args.resolution, quality=args.quality,
                                            report=lambda *_: None, progress=rendering.update)
            rendering.close()
    return finished([out, preview], log_tmp, log, t0)

