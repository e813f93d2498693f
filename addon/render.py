# SPDX-License-Identifier: GPL-3.0-or-later
"""Render a preview / stimulus MP4 (H.264 video + AAC audio of the sound strips).

The user's scene is never changed: the render runs on a linked copy of the scene
(``Scene.copy()``: same objects and animation, its own settings, camera and sequencer
strips), which is removed afterwards together with the camera and light made for it.

Framing (:func:`character_box`): a perspective camera looks at the character from the front
(Blender's convention: Z up, characters face -Y, which Blender's FBX/glTF importers follow)
and frames the upper half of the *evaluated meshes the armature shows* (skinned through an
Armature modifier, or parented to the armature or one of its bones) over the rendered
frames, together with the whole path of the hands, so the head and every gesture stay in the
picture. The meshes are what the viewer sees: on Mixamo-style exports the armature object is
scaled 0.01 and its bones can lie far from the skin, so bones frame only a rig that deforms
no mesh.

What the preview leaves out: objects used as bone shapes (the glTF importer's
``Icosphere``) and objects hidden in the viewport are hidden from the render for its
duration (their ``hide_render`` is restored afterwards).
"""

from __future__ import annotations

import math
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..ddcccae_core.common import limits
from ..ddcccae_core.common.errors import GestureError
from . import compat

ENGINES = {"WORKBENCH": "BLENDER_WORKBENCH", "EEVEE": None, "CYCLES": "CYCLES"}


class RenderError(GestureError):
    """The preview cannot be rendered (bad options, nothing to frame, output not writable)."""


#: Bone names (lower case) that start a hand: Trinity/Mixamo ``LeftHand``, GENEA 2023
#: ``b_l_wrist``, glTF robots' ``Palm1.L``. A hand is the bone and everything below it.
_HAND_WORDS = ("hand", "wrist", "palm")
#: Vertices kept per mesh and frame for the upper-body box at most (a stride thins denser
#: meshes; each axis' extreme vertices are always kept, the hands are boxed whole): the box
#: needs the silhouette, not every vertex, and this bounds the memory on 100k-vertex scans.
_MAX_POINTS = 4000


def _bone_box(armature, frames: list[int], scene) -> tuple[Vector, Vector]:
    """World-space box of the upper half (by height) of the posed bones' heads and tails,
    over ``frames``: the framing of a rig that deforms no mesh."""
    points = []
    for frame in frames:
        scene.frame_set(frame)
        mw = armature.matrix_world
        for pb in armature.pose.bones:
            points.append(tuple(mw @ pb.head))
            points.append(tuple(mw @ pb.tail))
    pts = np.array(points, dtype=np.float64)
    if pts.size == 0:
        raise RenderError(f"armature '{armature.name}' has no bones to frame")
    return _upper_half(pts, np.zeros(len(pts), bool))


def _upper_half(pts: np.ndarray, keep: np.ndarray, hips_z: float | None = None) -> tuple[Vector, Vector]:
    """Box of the points from the hips up plus the points flagged ``keep`` (the hands,
    wherever they go). The hips are at ``hips_z`` (world Z, up) when that lies within the
    points' height range or a little below it (an upper-body-only character, whose hips
    joint sits under its lowest mesh), else half-way up, where they sit on a standing
    character (and where they are taken to be when the bones lie far from the meshes)."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    cut = 0.5 * (lo[2] + hi[2])
    if hips_z is not None and lo[2] - 0.25 * (hi[2] - lo[2]) <= hips_z <= hi[2]:
        cut = min(cut, max(hips_z, lo[2]))
    upper = pts[(pts[:, 2] >= cut - 0.05 * (hi[2] - lo[2])) | keep]
    return Vector(upper.min(axis=0)), Vector(upper.max(axis=0))


def _hips_bone(armature, hips_bone):
    """The pose bone where the upper body starts: ``hips_bone`` if given, else the
    topmost one named like the hips or pelvis, else None (a root bone often sits on the
    floor, so it is no guess for the hips)."""
    bones = armature.pose.bones
    if hips_bone and hips_bone in bones:
        return bones[hips_bone]
    named = [b for b in bones if any(w in b.name.lower() for w in ("hips", "pelvis"))]
    return min(named, key=lambda b: len(b.parent_recursive)) if named else None


def hidden_objects(scene, view_layer=None) -> set:
    """Objects of ``scene`` that no preview should show: bone shapes of any armature in it
    (the glTF importer's ``Icosphere``) and objects hidden in the viewport."""
    hidden = set()
    for obj in scene.objects:
        if obj.type == "ARMATURE" and obj.pose is not None:
            hidden.update(pb.custom_shape for pb in obj.pose.bones if pb.custom_shape is not None)
        if obj.hide_viewport or (view_layer is not None and obj.name in view_layer.objects
                                 and obj.hide_get(view_layer=view_layer)):
            hidden.add(obj)
    return hidden


def character_meshes(armature, scene, view_layer=None) -> list:
    """The visible mesh objects that show ``armature``'s character: deformed by it through an
    Armature modifier, or parented (at any depth) to it or to one of its bones."""
    hidden = hidden_objects(scene, view_layer)
    found = []
    for obj in scene.objects:
        if obj.type != "MESH" or obj in hidden:
            continue
        deformed = any(m.type == "ARMATURE" and m.object == armature and m.show_render for m in obj.modifiers)
        parent = obj.parent
        while parent is not None and parent != armature:
            parent = parent.parent
        if deformed or parent == armature:
            found.append(obj)
    return found


def _hand_bones(armature, hand_bones) -> set[str]:
    """Names of the hand bones and all their descendants."""
    bones = armature.data.bones
    if hand_bones:
        roots = [bones[n] for n in hand_bones if n in bones]
    else:
        roots = [b for b in bones if any(w in b.name.lower() for w in _HAND_WORDS)]
    return {b.name for r in roots for b in (r, *r.children_recursive)}


def _hand_mask(obj, armature, hands: set[str]) -> np.ndarray | None:
    """Per vertex of ``obj``'s own mesh: True where the vertex moves with a hand (its
    strongest vertex group is a hand bone, or the whole object hangs from a hand bone)."""
    n = len(obj.data.vertices)
    link = obj  # rigid parts hang from a bone directly or through other parts
    while link.parent is not None and link.parent != armature:
        link = link.parent
    if link.parent == armature and link.parent_type == "BONE" and link.parent_bone in hands:
        return np.ones(n, bool)
    hand_groups = {g.index for g in obj.vertex_groups if g.name in hands}
    if not hand_groups:
        return None
    mask = np.zeros(n, bool)
    for v in obj.data.vertices:
        if v.groups:
            mask[v.index] = max(v.groups, key=lambda g: g.weight).group in hand_groups
    return mask


def _vertex_array(mesh) -> np.ndarray:
    """``mesh``'s vertex positions, ``(N, 3)`` float64, in its object's space."""
    co = np.empty(len(mesh.vertices) * 3, np.float64)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def _evaluated_points(obj, depsgraph, rigid: dict) -> np.ndarray:
    """World-space vertex positions of ``obj`` as evaluated (after its modifiers): ``(N, 3)``.
    ``rigid`` caches the local positions of meshes that nothing deforms (no modifiers, no
    shape keys: parts hanging from bones), which then only move with their object."""
    ev = obj.evaluated_get(depsgraph)
    co = rigid.get(obj.name)
    if co is None:
        mesh = ev.to_mesh()
        try:
            co = _vertex_array(mesh)
        finally:
            ev.to_mesh_clear()
        if not obj.modifiers and obj.data.shape_keys is None:
            rigid[obj.name] = co
    mw = np.array(ev.matrix_world, np.float64)
    return co @ mw[:3, :3].T + mw[:3, 3]


def character_box(context, armature, frames: list[int], *, scene=None, hand_bones=None,
                  hips_bone=None) -> tuple[Vector, Vector]:
    """World-space box (min, max corners, metres, Z up) to frame ``armature``'s character on
    over ``frames`` of ``scene`` (default ``context.scene``, which must be the active scene
    so that frame changes evaluate it): the upper half of its evaluated meshes
    (:func:`character_meshes`) with the whole path of the hands over those frames, or of its
    posed bones when it deforms no mesh. ``hand_bones``: the rig's hand bone names (default:
    bones named like a hand, wrist or palm); ``hips_bone``: where the upper body starts
    (default: a bone named like the hips or pelvis, else half-way up the meshes). The current frame is
    restored.
    """
    scene = scene or context.scene
    view_layer = context.view_layer
    meshes = character_meshes(armature, scene, view_layer)
    frame_before = scene.frame_current
    try:
        if not meshes:
            return _bone_box(armature, frames, scene)
        hands = _hand_bones(armature, hand_bones)
        masks = {obj.name: _hand_mask(obj, armature, hands) for obj in meshes}
        hips = _hips_bone(armature, hips_bone)
        points, keep, hips_z, rigid = [], [], [], {}
        # Meshes that only move with their object and are small enough to keep whole (the
        # stride below would keep every vertex): transformed together, one array per frame.
        whole = [o for o in meshes if not o.modifiers and o.data.shape_keys is None
                 and 0 < len(o.data.vertices) and len(o.data.vertices) // _MAX_POINTS <= 1]
        if whole:
            local = [_vertex_array(o.data) for o in whole]
            owner = np.repeat(np.arange(len(whole)), [len(co) for co in local])
            local = np.concatenate(local)
            whole_keep = np.concatenate([np.zeros(len(o.data.vertices), bool) if masks[o.name] is None
                                         else masks[o.name] for o in whole])
        kept = set(whole)
        others = [o for o in meshes if o not in kept]
        for frame in frames:
            scene.frame_set(frame)
            depsgraph = context.evaluated_depsgraph_get()
            if hips is not None:
                hips_z.append((armature.matrix_world @ hips.head).z)
            if whole:
                mw = np.array([o.evaluated_get(depsgraph).matrix_world for o in whole], np.float64)
                points.append(np.einsum("vij,vj->vi", mw[owner, :3, :3], local) + mw[owner, :3, 3])
                keep.append(whole_keep)
            for obj in others:
                pts = _evaluated_points(obj, depsgraph, rigid)
                if len(pts) == 0:
                    continue
                mask = masks[obj.name]
                if mask is None or len(mask) != len(pts):  # a modifier changed the topology
                    mask = np.zeros(len(pts), bool)
                # A sample of the body with each axis' extreme vertices (the silhouette), and
                # the box of every hand vertex: the hands are what must not leave the frame.
                sample = np.unique(np.concatenate([np.arange(0, len(pts), max(1, len(pts) // _MAX_POINTS)),
                                                   pts.argmin(axis=0), pts.argmax(axis=0)]))
                hand = pts[mask]
                hand = np.stack([hand.min(axis=0), hand.max(axis=0)]) if len(hand) else hand
                points += [pts[sample], hand]
                keep += [mask[sample], np.ones(len(hand), bool)]
        pts = np.concatenate(points)
        if len(pts) == 0:
            return _bone_box(armature, frames, scene)
        return _upper_half(pts, np.concatenate(keep), min(hips_z) if hips_z else None)
    finally:
        scene.frame_set(frame_before)


def union_box(boxes) -> tuple[Vector, Vector]:
    """The box holding every ``(min, max)`` box of ``boxes``."""
    boxes = list(boxes)
    lo = np.min([tuple(b[0]) for b in boxes], axis=0)
    hi = np.max([tuple(b[1]) for b in boxes], axis=0)
    return Vector(lo), Vector(hi)


def place_camera(cam_obj, box: tuple[Vector, Vector], aspect: float, margin: float = 1.15):
    """Aim a perspective camera from the front (characters face -Y in Blender, Z up) so the
    box fills the frame with ``margin``."""
    lo, hi = box
    center = (lo + hi) / 2
    size = hi - lo
    cam = cam_obj.data
    cam.sensor_fit = "HORIZONTAL"
    fov_x = cam.angle_x
    fov_y = 2 * math.atan(math.tan(fov_x / 2) / aspect)
    width, height, depth = max(size.x, 1e-6), max(size.z, 1e-6), size.y
    dist = margin * max((width / 2) / math.tan(fov_x / 2), (height / 2) / math.tan(fov_y / 2))
    location = Vector((center.x, lo.y - dist, center.z))
    # Camera looks along its local -Z with local +Y up: here -Z = world +Y, +Y = world +Z.
    cam_obj.matrix_world = Matrix.Translation(location) @ Matrix.Rotation(math.pi / 2, 4, "X")
    cam.clip_start = max(dist * 0.01, 1e-3)
    cam.clip_end = 10 * (dist + depth)


def render_preview(context, filepath, *, armature=None, resolution=(640, 360), fps=None,
                   engine="WORKBENCH", frame_start=None, frame_end=None, audio=True,
                   use_scene_camera=False, quality=limits.DEFAULT_QUALITY, report=print, progress=None,
                   threads=None, armatures=None):
    """Render ``context.scene`` to ``filepath`` (MP4, H.264, + AAC of the sound strips if
    ``audio`` and the Blender build has audio support).

    resolution: (width, height) pixels, both even. fps: output frame rate (default: the
    scene's; a different rate keeps the animation's timing via frame remapping).
    engine: 'WORKBENCH' (default), 'EEVEE' or 'CYCLES'. frame_start/frame_end: default the
    scene range. quality: Workbench's anti-aliasing, 'draft' (none), 'standard' (the
    compositor's SMAA on a render without any, the default), 'high' (8 samples, Blender's
    own default, which earlier versions used) or a sample count of
    :data:`limits.RENDER_SAMPLES` as a string (see :func:`limits.check_quality`).
    progress: called as ``progress(done, total)`` (frames) after each frame is written.
    threads: CPU threads for Blender's own share of the render (the compositor's SMAA);
    None: one per core. Parallel renderers give each its share of the cores.
    armatures: several characters to frame together (a scene with several speakers: the
    box holding every character's). Returns the written path. Raises RenderError on bad
    options.
    """
    scene = context.scene
    width, height = (int(v) for v in resolution)
    if width < 16 or height < 16 or width % 2 or height % 2:
        raise RenderError(f"resolution must be even and at least 16×16 pixels, got {width}×{height}")
    if engine not in ENGINES:
        raise RenderError(f"unknown render engine {engine!r}; choose one of {', '.join(ENGINES)}")
    try:
        render_aa, smaa = limits.render_settings(quality)
    except GestureError as err:
        raise RenderError(str(err).replace("--quality", "quality", 1)) from None
    if armatures:
        armature = armatures[0]
    if armature is None:
        armature = context.active_object if context.active_object and context.active_object.type == "ARMATURE" else None
    if armature is None and not (use_scene_camera and scene.camera):
        raise RenderError("no armature to frame: select one, or use the scene camera")
    out = Path(bpy.path.abspath(str(filepath)))
    if out.suffix.lower() != ".mp4":
        out = out.with_suffix(".mp4")
    out.parent.mkdir(parents=True, exist_ok=True)

    scene_fps = scene.render.fps / scene.render.fps_base
    f0 = scene.frame_start if frame_start is None else int(frame_start)
    f1 = scene.frame_end if frame_end is None else int(frame_end)
    if f1 < f0:
        raise RenderError(f"frame range is empty: {f0}–{f1}")

    frame_before = scene.frame_current
    box = None
    if not (use_scene_camera and scene.camera):  # framed on the user's scene, the active one
        frames = np.linspace(f0, f1, num=min(24, f1 - f0 + 1)).round().astype(int).tolist()
        box = union_box(character_box(context, a, frames, scene=scene) for a in (armatures or [armature]))
    hidden = {obj: obj.hide_render for obj in hidden_objects(scene, context.view_layer)}
    copy = scene.copy()
    copy.name = f"{scene.name} (preview)"
    made = []
    world = group = None
    try:
        for obj in hidden:
            obj.hide_render = True
        r = copy.render
        r.engine = ENGINES[engine] or compat.eevee_engine_id()
        if engine == "EEVEE" and hasattr(copy, "eevee"):
            copy.eevee.taa_render_samples = 1
        if engine == "CYCLES":
            copy.cycles.samples = 8
            copy.cycles.device = "CPU"
        r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
        r.use_stamp = False
        # Workbench's anti-aliasing is most of a frame's cost (8 samples: ~6x the frame
        # without any); measured choices in docs/blender.md, "Render quality".
        copy.display.render_aa = render_aa
        if threads:
            r.threads_mode, r.threads = "FIXED", max(1, min(1024, int(threads)))
        if smaa and engine == "WORKBENCH":
            group = compat.antialias_compositor(copy)
        copy.frame_start, copy.frame_end = f0, f1
        if fps is not None and abs(float(fps) - scene_fps) > 1e-6:
            _retime(copy, scene_fps, float(fps))
        compat.set_ffmpeg_output(copy, audio_codec="AAC" if audio else "NONE")
        r.filepath = str(out)
        if not (use_scene_camera and scene.camera):
            cam = bpy.data.objects.new("DDCCCAE preview camera", bpy.data.cameras.new("DDCCCAE preview camera"))
            made.append(cam)
            copy.collection.objects.link(cam)
            copy.camera = cam
            place_camera(cam, box, width / height)
        if copy.world is None:  # an empty scene has no world: a black background, no ambient light
            world = bpy.data.worlds.new("DDCCCAE preview world")
            world.color = (0.05, 0.05, 0.05)  # linear: a dark grey behind the light-grey character
            copy.world = world
        if engine != "WORKBENCH":
            sun = bpy.data.objects.new("DDCCCAE preview light", bpy.data.lights.new("DDCCCAE preview light", "SUN"))
            made.append(sun)
            copy.collection.objects.link(sun)
            sun.rotation_euler = (math.radians(50), 0, math.radians(30))
        report(f"rendering {copy.frame_end - copy.frame_start + 1} frames at {width}×{height} to {out}")
        total = copy.frame_end - copy.frame_start + 1
        done = [0]

        def frame_written(*_):
            done[0] += 1
            progress(min(done[0], total), total)

        if progress is not None:
            bpy.app.handlers.render_write.append(frame_written)
        try:
            bpy.ops.render.render(animation=True, scene=copy.name)
        finally:
            if frame_written in bpy.app.handlers.render_write:
                bpy.app.handlers.render_write.remove(frame_written)
    finally:
        for obj, flag in hidden.items():
            obj.hide_render = flag
        bpy.data.scenes.remove(copy)
        if group is not None:
            bpy.data.node_groups.remove(group)
        if world is not None:
            bpy.data.worlds.remove(world)
        for obj in made:
            data, kind = obj.data, obj.type
            bpy.data.objects.remove(obj)
            if data is not None and data.users == 0:
                (bpy.data.cameras if kind == "CAMERA" else bpy.data.lights).remove(data)
        scene.frame_set(frame_before)
    if not out.exists() or out.stat().st_size == 0:
        raise RenderError(f"Blender did not write {out}")
    return str(out)


def _retime(copy, old_fps: float, new_fps: float) -> None:
    """Run the copy at ``new_fps`` with the same timing of animation and sound."""
    num, den = fps_fraction(new_fps)
    copy.render.fps, copy.render.fps_base = num, den
    # frame_map scales animation time; strips are moved by hand (the sequencer is not remapped).
    ratio = new_fps / old_fps
    copy.render.frame_map_old = 100
    copy.render.frame_map_new = max(1, min(900, round(100 * ratio)))
    copy.frame_start = round(copy.frame_start * ratio)
    copy.frame_end = round(copy.frame_end * ratio)
    for strip in compat.sequencer_strips(copy):
        strip.frame_start = strip.frame_start * ratio


def fps_fraction(fps: float) -> tuple[int, float]:
    """(fps, fps_base) as Blender stores NTSC-style rates: 23.976 -> (24, 1.001)."""
    rounded = round(fps)
    if abs(fps - rounded) < 1e-6:
        return int(rounded), 1.0
    ntsc = round(fps * 1.001)
    if abs(ntsc / 1.001 - fps) < 1e-3:
        return int(ntsc), 1.001
    return int(math.ceil(fps)), math.ceil(fps) / fps
