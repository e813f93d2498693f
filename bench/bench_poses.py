"""Keep Keyed Poses and Regenerate Range on real rigs, measured against the same run's baselines.

Poses (issue 25): on two rigs (the GENEA 2020 character, FBX, and the GENEA 2023 character,
a skinned glTF humanoid: the repository holds no Mixamo glTF, and its ``b_*`` names take the
same bone-map path a Mixamo rig's do), 30 s of real speech at 30 fps is generated (seed 1),
an animator's poses are keyed on top of it with Key Pose at three moments (right arm, left
arm, head) and one 1 s hold (right arm and forearm), and the take is generated again with
the same seed. Measured from Blender's evaluated pose (the keys as Blender plays them):

* every keyed bone at every pose frame and through the hold: angle to the keyed rotation;
* in every lead-in and lead-out window: each joint's speed against the library's 99th
  percentile (arm lengths per second, the evaluated motion re-proportioned to the library's
  bone lengths so each joint compares with the same joint of the capture), and the same
  windows of the take without poses;
* amplitude, H(speed) (Hellinger distance of the speed histogram to the library's) and jerk
  of the whole take, against the take without poses (target within +-15 %).

Regenerate Range: 60 s of speech on the GENEA 2020 character at 30 fps; 3 s (frames
900-989) redone with another seed, against Generate Gestures on the whole take with another
seed (best of REPEATS each, alternating; target <= 0.3x); keys outside bit-identical; the
position steps at the joins against the take's own 99th percentile frame-to-frame step.

    .venv/bin/python bench/bench_poses.py      (or: python3 build.py bench poses)
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import types
import time
import wave
from pathlib import Path

import numpy as np

import bpy
from mathutils import Quaternion

ROOT = Path(__file__).resolve().parent.parent
RIGS = {"GENEA 2020 (FBX)": ROOT / "examples" / "genea2020_gesturer.fbx",
        "GENEA 2023 (glTF)": ROOT / "tests" / "fixtures" / "rigs" / "genea2023_model" / "GENEA_Model.gltf"}
SPEECH = ROOT / "tests" / "fixtures" / "speech" / "2_scott_0_2_2.wav"
FPS = 30
REPEATS = 3
RANGE = (900, 989)  # 3 s at 30 fps
#: (seconds, joints keyed, seconds held): three moments and one hold of 1 s.
POSES = ((5.0, ("RightArm", "RightForeArm"), 0.0), (12.0, ("LeftArm", "LeftForeArm", "LeftHand"), 0.0),
         (19.0, ("Neck", "Head"), 0.0), (25.0, ("RightArm", "RightForeArm"), 1.0))


def load_extension():
    spec = importlib.util.spec_from_file_location(
        "ddcccae_gestures", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    package = importlib.util.module_from_spec(spec)
    sys.modules["ddcccae_gestures"] = package
    spec.loader.exec_module(package)
    import ddcccae_gestures.addon as addon
    from ddcccae_gestures.addon import generate, library_build, poses, regenerate  # noqa: F401
    from ddcccae_gestures.ddcccae_core.matching import library, poses as core_poses
    from ddcccae_gestures.ddcccae_core.motion import proportions, retarget, skeleton
    from ddcccae_gestures.ddcccae_core.research import metrics
    from ddcccae_gestures.ddcccae_core.study import video
    core = types.SimpleNamespace(library=library, poses=core_poses, proportions=proportions, retarget=retarget,
                                 skeleton=skeleton, metrics=metrics, video=video)
    return addon, core


def speech_of(seconds: float, folder: Path, generate) -> Path:
    samples, sr = generate.read_audio_file(SPEECH)
    out = folder / f"speech_{seconds:g}s.wav"
    with wave.open(str(out), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes(np.clip(np.round(samples[:int(seconds * sr)] * 32767), -32768, 32767).astype("<i2").tobytes())
    return out


def import_rig(path: Path):
    bpy.ops.wm.read_homefile(use_empty=True)
    if path.suffix == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
    else:
        bpy.ops.import_scene.gltf(filepath=str(path))
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    bpy.context.view_layer.objects.active = rig
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    return rig


def evaluated(addon, rig, frames) -> np.ndarray:
    """Model-space joint positions Blender evaluates from the armature's action."""
    return addon.library_build.sample_frames(bpy.context, rig, rig.animation_data.action, frames)


def whole_take(addon, rig) -> np.ndarray:
    first, last = (int(v) for v in rig.animation_data.action.frame_range)
    return evaluated(addon, rig, np.arange(first, last + 1, dtype=np.float64)), first


def measures(core, pos, lib, fps) -> dict:
    m, P = core.metrics, core.poses
    x = pos / P.arm_length(pos)
    lib_x = lib.positions / P.arm_length(lib.positions)
    v = m.speed_values(x, fps)
    v_lib = m.speed_values(lib_x, 20.0)
    edges = m.shared_edges(v, v_lib)
    return {"amplitude": m.wrist_amplitude(pos), "H(speed)": m.hellinger(m.histogram(v, edges), m.histogram(v_lib, edges)),
            "jerk": m.average_jerk(x, fps)}


def bench_poses(addon, core, name, path, audio) -> bool:
    gen, keys, P = addon.generate, addon.poses, core.poses
    rig = import_rig(path)
    res = addon.armature.resolve_bone_map(rig)
    bone = res.mapping
    job0 = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(audio),
                                 options=gen.GenerateOptions(seed=1), report=lambda *_: None)
    scene = bpy.context.scene
    base, first = whole_take(addon, rig)
    # the animator's poses: each keyed bone takes the rotation it has 3 s later in the take
    # (a pose of this character, not the one generated at that moment)
    wanted = {}
    for t, joints, hold in POSES:
        f0 = first + int(round(t * FPS))
        names = [bone[j] for j in joints if j in bone]
        scene.frame_set(f0 + 3 * FPS)
        rot = {b: rig.pose.bones[b].matrix_basis.to_quaternion() for b in names}
        for f in ([f0] if hold == 0 else [f0, f0 + int(round(hold * FPS))]):
            scene.frame_set(f)
            for b in names:
                pb = rig.pose.bones[b]
                if pb.rotation_mode == 'QUATERNION':
                    pb.rotation_quaternion = rot[b]
                else:
                    pb.rotation_euler = rot[b].to_euler(pb.rotation_mode)
            keys.key_pose(rig, names, f, "EXTREME" if hold else "KEYFRAME")
        for b in names:
            for f in range(f0, f0 + int(round(hold * FPS)) + 1):
                wanted[(b, f)] = rot[b]
    job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(audio),
                                options=gen.GenerateOptions(seed=1), report=lambda *_: None)
    posed, _ = whole_take(addon, rig)
    # what the search's pull does: the matched motion (before any blend) at the keyed
    # moments, against the keyed pose, with and without the pull (arm lengths, keyed joints)
    tg = job.generation.poses
    scale = tg.scale

    def gap(result):
        return float(np.mean([np.linalg.norm(result[f][m] - p[m], axis=-1).mean()
                              for f, p, m in zip(tg.frames, tg.positions, tg.joints)]) / scale)

    pulled, free = gap(job.generation.result), gap(job0.generation.result)
    worst = 0.0
    for (b, f), q in wanted.items():
        scene.frame_set(f)
        worst = max(worst, np.degrees(q.rotation_difference(rig.pose.bones[b].matrix_basis.to_quaternion()).angle))
    lib = addon.library_files.load_library("")
    bound = P.speed_bound(lib.positions, lib.clip_starts, lib.joint_mask, keys.idle_frames(lib))
    mapped = np.array([j in bone for j in core.skeleton.JOINTS])
    # speeds in the library's proportions (a joint against the same joint of the capture)
    lengths = lib.bone_lengths if lib.bone_lengths is not None else core.proportions.bone_lengths(lib.positions)
    arm = P.arm_length(lib.positions)
    v_pose = P.joint_speeds(core.proportions.reproportion(posed, lengths), FPS, arm)
    v_base = P.joint_speeds(core.proportions.reproportion(base, lengths), FPS, arm)
    rows = np.zeros(len(posed), bool)
    choice = job.poses.windows
    frames = first + np.arange(len(posed))
    for col, spans in ((job.poses.columns[b], s) for b, s in job.poses.spans.items() if b in job.poses.columns):
        w_in, w_out = choice.windows[col]
        for sp, a, c in zip(spans, w_in, w_out):
            rows |= ((frames >= sp.first - a) & (frames < sp.first)) | ((frames > sp.last) & (frames <= sp.last + c))
    joints = mapped & np.isfinite(bound)
    r_pose = float((v_pose[rows][:, joints] / bound[joints]).max())
    r_base = float((v_base[rows][:, joints] / bound[joints]).max())
    over = int((v_pose[rows][:, joints] > bound[joints]).sum())
    m0, m1 = measures(core, base, lib, FPS), measures(core, posed, lib, FPS)
    lengths = sorted({round(x / FPS, 2) for ws in choice.windows.values() for side in ws for x in side})
    print(f"  {name}: {len(wanted)} keyed (bone, frame) pairs on {len(job.poses.spans)} bones; windows "
          f"{', '.join(f'{x:g}' for x in lengths)} s")
    print(f"    keyed bones at pose frames and through the hold: worst {worst:.4f} deg (target <= 0.5)")
    print(f"    matched motion at the {len(tg.frames)} keyed moments, before the blend: {pulled:.2f} arm lengths "
          f"from the keyed pose (the search without the poses: {free:.2f})")
    print(f"    lead-in/out windows ({int(rows.sum())} frames): fastest joint {r_pose:.2f}x the library's p99 "
          f"({over} joint-frames above it); the take without poses there: {r_base:.2f}x")
    ok = worst <= 0.5
    for k in m0:
        ratio = m1[k] / m0[k]
        ok &= abs(ratio - 1) <= 0.15
        print(f"    {k:10s} with poses {m1[k]:10.4g}   without {m0[k]:10.4g}   ratio {ratio:.3f} (target 0.85-1.15)")
    return ok and r_pose <= 1.0 + 1e-6


def bench_range(addon, core, audio) -> bool:
    gen, redo = addon.generate, addon.regenerate
    rig = import_rig(RIGS["GENEA 2020 (FBX)"])
    scene = bpy.context.scene
    gen.generate_gestures(bpy.context, armature=rig, audio_path=str(audio),
                          options=gen.GenerateOptions(seed=1, keep_previous="FAKE_USER"), report=lambda *_: None)
    scene.frame_start, scene.frame_end = (int(v) for v in rig.animation_data.action.frame_range)
    take = rig.animation_data.action
    t_full, t_range = [], []
    for rep in range(REPEATS):
        addon.compat.assign_action(rig, take)
        t0 = time.perf_counter()
        gen.generate_gestures(bpy.context, armature=rig, audio_path=str(audio),
                              options=gen.GenerateOptions(seed=10 + rep, keep_previous="FAKE_USER"),
                              report=lambda *_: None)
        t_full.append(time.perf_counter() - t0)
        addon.compat.assign_action(rig, take)
        t0 = time.perf_counter()
        job = redo.regenerate_range(bpy.context, armature=rig, frames=RANGE, audio_path=str(audio),
                                    options=gen.GenerateOptions(seed=20 + rep, keep_previous="FAKE_USER"),
                                    report=lambda *_: None)
        t_range.append(time.perf_counter() - t0)
    new = job.new_action
    same = True
    slot_old, slot_new = addon.compat.slot_for(rig, take), addon.compat.slot_for(rig, new)
    old_fc = {(f.data_path, f.array_index): f for f in addon.compat.action_fcurves(take, slot_old)}
    for fc in addon.compat.action_fcurves(new, slot_new):
        a, b = addon.poses.read_points(old_fc[(fc.data_path, fc.array_index)]), addon.poses.read_points(fc)
        fa, fb = a["co"][:, 0], b["co"][:, 0]
        oa, ob = (fa < RANGE[0]) | (fa > RANGE[1]), (fb < RANGE[0]) | (fb > RANGE[1])
        same &= all(np.array_equal(a[k][oa], b[k][ob]) for k in a)
    lo, hi = RANGE[0] - 45, RANGE[1] + 45
    frames = np.arange(lo, hi + 1, dtype=np.float64)
    pos_new = evaluated(addon, rig, frames)
    addon.compat.assign_action(rig, take)
    whole, _ = whole_take(addon, rig)
    steps = np.linalg.norm(np.diff(whole, axis=0), axis=-1)           # (T-1, 45)
    p99 = np.percentile(steps, 99, axis=0)
    joins = np.linalg.norm(np.diff(pos_new, axis=0), axis=-1)
    at = [RANGE[0] - 1 - lo, RANGE[0] - lo, RANGE[1] - 1 - lo, RANGE[1] - lo]  # steps into and out of A, B
    moving = p99 > 1e-9
    ratio = float((joins[at][:, moving] / p99[moving]).max())
    best_full, best_range = min(t_full), min(t_range)
    print(f"  Regenerate Range, GENEA 2020, 60 s take at {FPS} fps, frames {RANGE[0]}-{RANGE[1]} (3 s):")
    print(f"    whole take again {best_full:.2f} s (runs {', '.join(f'{t:.2f}' for t in t_full)}), range "
          f"{best_range:.2f} s (runs {', '.join(f'{t:.2f}' for t in t_range)}): {best_range / best_full:.2f}x (target <= 0.3x)")
    print(f"    keys outside the range bit-identical: {same}; joins of {job.join:g} frames")
    print(f"    largest position step at the joins: {ratio:.2f}x the take's own p99 step (target <= 1)")
    return same and ratio <= 1.0 and best_range / best_full <= 0.3


def main() -> int:
    addon, core = load_extension()
    print(f"bench_poses: Keep Keyed Poses and Regenerate Range (Blender {bpy.app.version_string})")
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        take30 = speech_of(30.0, Path(tmp), addon.generate)
        for name, path in RIGS.items():
            ok &= bench_poses(addon, core, name, path, take30)
        ok &= bench_range(addon, core, SPEECH)
    print(f"  {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
