# SPDX-License-Identifier: GPL-3.0-or-later
"""Render one stimulus job of a study plan (``ddcccae_core.study``) to its MP4.

Every job gets the same treatment, so stimuli differ only in their motion: a fresh empty
scene at the plan's frame rate, the plan's character, a camera (the plan's fixed one, or
framed on the upper body over the segment's motion: :func:`framing_box`), Workbench's default
studio light, the speech segment as a sound strip when the study carries audio, and, for
attention checks, a text overlay in front of the camera for the planned time span.

Framing: the job's ``framing`` list (``ddcccae_core.study``) names the captured motions of
its segment (natural, the mismatched donor's, the mean pose), the same for every condition
of that segment. Each is keyed on the character in turn and the camera frames the upper half
of the character's evaluated meshes with the whole path of both hands over all of them
(``render.character_box``), as GENEA's visualiser frames one camera for all systems. So
every condition of a segment gets the identical camera, and the head and hands of the
natural motion never leave the picture; generated motion is covered by the margin.

The video is written under a temporary name and renamed only once ffprobe confirms its
streams and length (:func:`ddcccae_core.study.video.is_complete`), so an interrupted study never
leaves a half-written file that looks done.
"""

from __future__ import annotations

import math
import os
import wave
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
from mathutils import Vector

from ..ddcccae_core.study import video
from ..ddcccae_core.common.errors import StudyError
from ..ddcccae_core.study import LEGACY_QUALITY, job_positions
from . import compat, generate, render, strip_audio
from ..ddcccae_core.common.limits import MODEL_FPS

FPS_MODEL = MODEL_FPS


def _import_character(path: str):
    ext = Path(path).suffix.lower()
    before = set(bpy.data.objects)
    if ext == ".fbx":
        bpy.ops.import_scene.fbx(filepath=path)
    elif ext in (".glb", ".gltf"):
        bpy.ops.import_scene.gltf(filepath=path)
    elif ext == ".blend":
        with bpy.data.libraries.load(path, link=False) as (src, dst):
            dst.objects = list(src.objects)
        for obj in dst.objects:
            bpy.context.scene.collection.objects.link(obj)
    else:
        raise StudyError(f"character {path}: use an .fbx, .glb/.gltf or .blend file")
    arms = [o for o in bpy.data.objects if o not in before and o.type == "ARMATURE"]
    if not arms:
        raise StudyError(f"character {path} holds no armature")
    return arms[0]


def _write_wav(path: Path, samples: np.ndarray, sr: int) -> None:
    pcm = np.clip(np.round(samples * 32767.0), -32768, 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes(pcm.tobytes())


#: Joints whose rest heads define the fallback framing (a segment with no captured motion).
_FRAME_JOINTS = ("Spine", "Spine1", "Spine2", "Spine3", "Neck", "Neck1", "Head",
                 "LeftShoulder", "RightShoulder", "LeftArm", "RightArm")
#: Frames sampled per framing motion at most: a hand's extremes last several frames at 20 fps.
_FRAMING_SAMPLES = 80


def _rest_upper_body_box(armature, mapping: dict) -> tuple[Vector, Vector]:
    """World box of the character's rest torso and head, grown so that hands gesturing in
    front of the belly and beside the body stay in the picture: the framing of a segment
    without captured motion (model conditions only, no BVH)."""
    mw = armature.matrix_world
    bones = armature.data.bones
    pts = [mw @ bones[mapping[j]].head_local for j in _FRAME_JOINTS if j in mapping]
    if "Head" in mapping:
        pts.append(mw @ bones[mapping["Head"]].tail_local)
    if len(pts) < 2:
        raise StudyError(f"cannot frame '{armature.name}': its bone map lacks the spine and head")
    arr = np.array([tuple(p) for p in pts])
    lo, hi = arr.min(axis=0), arr.max(axis=0)
    height = hi[2] - lo[2]
    center = 0.5 * (lo + hi)
    half = np.array([0.6 * height, 0.5 * (hi[1] - lo[1]), 0.6 * height])
    box_lo, box_hi = center - half, center + half
    box_lo[2] -= 0.25 * height  # the hands gesture down to the hips
    return Vector(box_lo), Vector(box_hi)


def framing_box(job: dict, armature, target, fps: float) -> tuple[Vector, Vector]:
    """World box (metres, Z up) the camera of ``job``'s segment frames: the character's
    upper body over every motion of ``job['framing']``, keyed in turn at ``fps`` on
    ``armature`` through ``target`` (a prepared ``generate.RigTarget``). The armature's
    animation is left as it was. Falls back to the rest pose when the list is empty."""
    mapping = target.resolution.mapping
    motions = job.get("framing") or []
    if not motions:
        return _rest_upper_body_box(armature, mapping)
    hands = [mapping[j] for j in ("LeftHand", "RightHand") if j in mapping]
    anim = armature.animation_data
    before = anim.action if anim is not None else None
    fake_user = before.use_fake_user if before is not None else False
    boxes = []
    try:
        for k, motion in enumerate(motions):
            spec = {"id": f"{job['id']} framing {k + 1}", "motion": motion,
                    "duration_s": job["duration_s"], "audio": job["audio"]}
            positions = job_positions(spec, fps=FPS_MODEL)
            action = target.key(positions, start_frame=1, fps=fps, action_name=spec["id"],
                                keep_previous="FAKE_USER")
            try:
                last = int(round(job["duration_s"] * fps))
                frames = np.unique(np.linspace(1, max(1, last), num=min(_FRAMING_SAMPLES, max(1, last)))
                                   .round().astype(int)).tolist()
                boxes.append(render.character_box(bpy.context, armature, frames, hand_bones=hands,
                                                  hips_bone=mapping.get("Hips")))
            finally:
                bpy.data.actions.remove(action)
    finally:
        if before is not None:
            compat.assign_action(armature, before)
            before.use_fake_user = fake_user
    return render.union_box(boxes)


def _camera(scene, job: dict, armature, target, fps: float, aspect: float):
    cam_spec = job["render"]["camera"]
    cam = bpy.data.objects.new("Stimulus camera", bpy.data.cameras.new("Stimulus camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    if cam_spec.get("mode") == "fixed":
        cam.data.lens = cam_spec["lens_mm"]
        cam.location = cam_spec["location"]
        direction = Vector(cam_spec["look_at"]) - Vector(cam_spec["location"])
        cam.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    else:  # framed on the segment's motion: identical for every condition of the segment
        box = framing_box(job, armature, target, fps)
        render.place_camera(cam, box, aspect, margin=cam_spec.get("margin", 1.15))
    return cam


def _overlay(scene, cam, overlay: dict, fps: float):
    """Attention-check text in front of the camera, visible from start_s to end_s."""
    curve = bpy.data.curves.new("Attention", "FONT")
    curve.body = overlay["text"]
    curve.align_x, curve.align_y = "CENTER", "CENTER"
    text = bpy.data.objects.new("Attention", curve)
    scene.collection.objects.link(text)
    text.parent = cam
    dist = cam.data.clip_start * 2  # just past the near clip: in front of the character's hands
    width = 2 * dist * math.tan(cam.data.angle_x / 2)
    text.location = (0.0, -0.3 * width / 1.78, -dist)
    text.scale = (width / max(len(overlay["text"]), 1) * 1.6,) * 3
    first = 1 + int(round(overlay["start_s"] * fps))
    last = 1 + int(round(overlay["end_s"] * fps))
    for frame, hidden in ((1, True), (first, False), (last, True)):
        text.hide_render = hidden
        text.keyframe_insert("hide_render", frame=frame)


@dataclass
class Stage:
    """A job's scene, ready to render: the character keyed with the job's motion, the camera."""

    scene: object
    armature: object
    camera: object
    samples: np.ndarray | None  # the job's whole audio file, mono float32 (None if unused)
    sr: int | None
    n_frames: int  # frames 1..n_frames at fps
    fps: float


def stage_job(job: dict) -> Stage:
    """Set up ``job`` (one entry of ``jobs.json``) in a fresh empty scene: the plan's
    character with the job's motion keyed from frame 1 at the plan's rate, and the camera
    (framed on the segment, :func:`framing_box`). No overlay, no sound: :func:`render_job`
    adds those."""
    r = job["render"]
    fps = float(r["fps"])
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    samples, sr = (generate.read_audio_file(job["audio"]["path"])
                   if job["with_audio"] or job["motion"]["kind"] == "model" else (None, None))
    positions = job_positions(job, samples=samples, sr=sr, fps=FPS_MODEL)
    armature = _import_character(r["character"])
    # After the import: Blender's FBX importer sets the scene rate to the file's.
    scene.render.fps, scene.render.fps_base = render.fps_fraction(fps)
    n_frames = int(round(job["duration_s"] * fps))
    scene.frame_start, scene.frame_end = 1, max(1, n_frames)
    target = generate.RigTarget.prepare(armature, bone_map=r.get("bonemap") or "")
    width, height = r["resolution"]
    # Framed before the job's own keys go on: framing keys each of the segment's motions.
    cam = _camera(scene, job, armature, target, fps, width / height)
    target.key(positions, start_frame=1, fps=fps, action_name=job["id"])
    return Stage(scene=scene, armature=armature, camera=cam, samples=samples, sr=sr,
                 n_frames=n_frames, fps=fps)


def render_job(job: dict, out_dir, *, report=print) -> Path:
    """Render ``job`` (one entry of ``jobs.json``) to ``out_dir / job['output']``; returns it."""
    out_dir = Path(out_dir)
    final = out_dir / job["output"]
    final.parent.mkdir(parents=True, exist_ok=True)
    r = job["render"]
    stage = stage_job(job)
    scene, samples, sr, fps, n_frames = stage.scene, stage.samples, stage.sr, stage.fps, stage.n_frames
    width, height = r["resolution"]

    tmp_dir = out_dir / ".partial"
    tmp_dir.mkdir(exist_ok=True)
    wav = tmp_dir / f"{job['id']}.wav"
    with_audio = bool(job["with_audio"]) and strip_audio.has_audio_support()
    if job["with_audio"] and not with_audio:
        raise StudyError("this Blender build has no audio support, but the study carries speech")
    if with_audio:
        a = int(round(job["audio"]["start_s"] * sr))
        b = int(round(job["audio"]["end_s"] * sr))
        _write_wav(wav, samples[max(a, 0):b], sr)
        compat.new_sound_strip(scene, "speech", str(wav), frame_start=1)
    if job.get("overlay"):
        _overlay(scene, stage.camera, job["overlay"], fps)
    partial = tmp_dir / f"{job['id']}.mp4"
    partial.unlink(missing_ok=True)
    render.render_preview(bpy.context, partial, armature=stage.armature, resolution=(width, height),
                          engine=r.get("engine", "WORKBENCH"), audio=with_audio,
                          quality=r.get("quality", LEGACY_QUALITY),  # a job without one predates it
                          # The renderer's share of the cores, as its parent gave Mesa's llvmpipe.
                          threads=int(os.environ["LP_NUM_THREADS"]) if os.environ.get("LP_NUM_THREADS", "").isdigit() else None,
                          use_scene_camera=True, report=lambda *_: None)
    wav.unlink(missing_ok=True)
    if not video.is_complete(partial, duration_s=n_frames / fps, with_audio=with_audio, fps=fps):
        raise StudyError(f"job {job['id']}: the rendered video is incomplete ({video.probe(partial)})")
    os.replace(partial, final)
    report(f"{job['id']}: {final} ({n_frames} frames)")
    return final
