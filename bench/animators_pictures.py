"""The pictures of docs/animators.md, rendered by the project itself (not a benchmark).

The guide's workflow on the GENEA 2020 character and the bundled LibriVox excerpt at 30 fps:
Generate Gestures (seed 1); Key Pose on the right arm pointing forward at 5 s; Generate
again (the pose is kept); Regenerate Range over 8-11 s with seed 7. Each stage is rendered
with the extension's own preview path (``render.render_preview``, Workbench, draft quality,
small) and cut into frames with ``ddcccae_core.study.video.contact_sheet``:

* ``docs/animators_pose.png``: 4.5-5.5 s, every 0.25 s (5 frames), before keying (top) and after
  generating again with the pose kept (bottom; the middle column is the keyed frame);
* ``docs/animators_range.png``: 7.5-11.5 s, every 0.5 s, before (top) and after (bottom)
  Regenerate Range over 8-11 s.

    .venv/bin/python bench/animators_pictures.py [--out docs]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

import bpy

ROOT = Path(__file__).resolve().parent.parent
RIG = ROOT / "examples" / "genea2020_gesturer.fbx"
SPEECH = ROOT / "examples" / "speech_librivox_kittens.ogg"
FPS = 30
POSE_FRAME = 1 + 5 * FPS
RANGE = (1 + 8 * FPS, 1 + 11 * FPS)


def load_extension():
    """The repository as the extension package (bench_poses.load_extension) with the render
    and video modules the pictures need."""
    from bench_poses import load_extension as load
    addon, core = load()
    from ddcccae_gestures.addon import render  # noqa: F401
    return addon, core


def pointing_pose(core, rig_rest, bone_map, mean_pose):
    """Local rotations of the right arm and forearm pointing forward and a little up, solved
    by the retargeting from a model-space pose (the library's mean pose with that arm moved)."""
    J = core.skeleton.JOINT_INDEX
    pos = mean_pose.astype(np.float64).copy()
    shoulder = pos[J["RightArm"]]
    upper = np.linalg.norm(pos[J["RightForeArm"]] - shoulder)
    fore = np.linalg.norm(pos[J["RightHand"]] - pos[J["RightForeArm"]])
    direction = np.array([-0.15, 0.35, 1.0])  # model space: X left, Y up, Z forward
    direction /= np.linalg.norm(direction)
    elbow = shoulder + upper * direction
    hand = elbow + fore * direction
    shift = hand - pos[J["RightHand"]]
    pos[J["RightForeArm"]] = elbow
    for j in core.skeleton.JOINTS:  # the hand and fingers move with the wrist
        if j.startswith("RightHand"):
            pos[J[j]] += shift
    result = core.retarget.solve(pos[None], rig_rest, bone_map)
    names = [bone_map[j] for j in ("RightArm", "RightForeArm")]
    return {n: result.quaternions[0, result.names.index(n)] for n in names}


def render_sheet(addon, core, rig, first, last, every_s, png: Path, tmp: Path) -> Path:
    scene = bpy.context.scene
    mp4 = tmp / f"{png.stem}.mp4"
    addon.render.render_preview(bpy.context, mp4, armature=rig, resolution=(320, 240), frame_start=first,
                                frame_end=last, audio=False, quality="draft", report=lambda *_: None)
    scene.frame_start, scene.frame_end = 1, int(rig.animation_data.action.frame_range[1])
    return core.video.contact_sheet(mp4, png, every_s=every_s, columns=9, tile_width=200)


def stack(top: Path, bottom: Path, out: Path) -> None:
    from PIL import Image
    a, b = Image.open(top), Image.open(bottom)
    sheet = Image.new("RGB", (max(a.width, b.width), a.height + b.height + 6), "white")
    sheet.paste(a, (0, 0))
    sheet.paste(b, (0, a.height + 6))
    tmp = out.with_suffix(".tmp.png")
    sheet.save(tmp, optimize=True)
    tmp.replace(out)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "docs"))
    out = Path(ap.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]).out)
    addon, core = load_extension()
    gen, poses, redo = addon.generate, addon.poses, addon.regenerate
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(RIG))
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    bpy.context.view_layer.objects.active = rig
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    opts = gen.GenerateOptions(seed=1)
    gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH), options=opts, report=print)
    scene.frame_start, scene.frame_end = 1, int(rig.animation_data.action.frame_range[1])
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        half, step = int(0.5 * FPS), 0.25
        render_sheet(addon, core, rig, POSE_FRAME - half, POSE_FRAME + half + 4, step, tmp / "pose_before.png", tmp)
        # Key Pose: the right arm points forward at 5 s
        target = gen.RigTarget.prepare(rig)
        lib = addon.library_files.load_library("")
        pose = pointing_pose(core, target.rig, target.resolution.mapping, lib.positions.mean(axis=0))
        scene.frame_set(POSE_FRAME)
        for name, q in pose.items():
            rig.pose.bones[name].rotation_quaternion = q
        poses.key_pose(rig, list(pose), POSE_FRAME, "KEYFRAME")
        gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH), options=opts, report=print)
        render_sheet(addon, core, rig, POSE_FRAME - half, POSE_FRAME + half + 4, step, tmp / "pose_after.png", tmp)
        stack(tmp / "pose_before.png", tmp / "pose_after.png", out / "animators_pose.png")
        # Regenerate Range over 8-11 s with another seed
        lo, hi = RANGE[0] - int(0.5 * FPS), RANGE[1] + int(0.5 * FPS)
        render_sheet(addon, core, rig, lo, hi, 0.5, tmp / "range_before.png", tmp)
        redo.regenerate_range(bpy.context, armature=rig, frames=RANGE, audio_path=str(SPEECH),
                              options=gen.GenerateOptions(seed=7), report=print)
        render_sheet(addon, core, rig, lo, hi, 0.5, tmp / "range_after.png", tmp)
        stack(tmp / "range_before.png", tmp / "range_after.png", out / "animators_range.png")
    print(f"wrote {out / 'animators_pose.png'} and {out / 'animators_range.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
