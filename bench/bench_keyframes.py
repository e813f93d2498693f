"""Keyframe writing: addon.keyframes (keyframe_points.add + foreach_set) vs keyframe_insert.

The job: 10 minutes at 30 fps (18000 frames) x 45 bones x 4 quaternion channels
(3.24 M keys) on the GENEA 2020 character. Targets (issue 5): <= 3 s, >= 100x faster than
``PoseBone.keyframe_insert`` for the same keys.

The baseline keys one bone for the first minute (1800 frames) with ``keyframe_insert`` and
is extrapolated linearly to the full job (x10 frames, x45 bones). Blender reallocates an
F-curve's key array on every insert, so keyframe_insert's cost per key grows with the
curve's length (printed: per-key cost over the first 600 frames vs the whole minute); the
real baseline is slower than the extrapolation, so the ratio printed is a lower bound.

    .venv/bin/python bench/bench_keyframes.py          (or: python3 build.py bench keyframes)
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

import bpy

ROOT = Path(__file__).resolve().parent.parent
RIG = ROOT / "examples" / "genea2020_gesturer.fbx"
FPS = 30
FRAMES = 10 * 60 * FPS  # 18000
BASELINE_FRAMES = 1800  # keyframe_insert calls measured (one bone, one minute), then extrapolated
EARLY_FRAMES = 600
REPEATS = 3
TARGET_SECONDS = 3.0
TARGET_RATIO = 100.0


def load_keyframes_module():
    """addon.keyframes through the repository root as a package (its relative imports need one)."""
    spec = importlib.util.spec_from_file_location(
        "ddcccae_gestures", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    package = importlib.util.module_from_spec(spec)
    sys.modules["ddcccae_gestures"] = package
    spec.loader.exec_module(package)
    from ddcccae_gestures.addon import keyframes
    from ddcccae_gestures.ddcccae_core.motion.skeleton import JOINTS
    return keyframes, JOINTS


def load_rig():
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(RIG))
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    bpy.context.scene.render.fps = FPS
    return rig


def main() -> int:
    keyframes, joints = load_keyframes_module()
    rig = load_rig()
    bones = list(joints)  # the rig's bones carry the Trinity names: 45 upper-body bones
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(FRAMES, len(bones), 4))
    quats /= np.linalg.norm(quats, axis=2, keepdims=True)
    frames = np.arange(1, FRAMES + 1, dtype=np.float64)

    n_keys = FRAMES * len(bones) * 4
    runs = []
    for _ in range(REPEATS):  # best of REPEATS: the machine is shared, the minimum is the cost
        t0 = time.perf_counter()
        action = keyframes.write_rotation_keys(rig, "bench", bones, frames, quats)
        runs.append(time.perf_counter() - t0)
        assert sum(len(fc.keyframe_points) for fc in keyframes.compat.action_fcurves(
            action, keyframes.compat.active_slot(rig))) == n_keys
        rig.animation_data_clear()
        bpy.data.actions.remove(action)
    fast = min(runs)

    # Baseline: the same kind of keys, one keyframe_insert per bone and frame (4 channels each).
    rig = load_rig()
    bone = rig.pose.bones[bones[0]]
    t0 = time.perf_counter()
    for t in range(BASELINE_FRAMES):
        if t == EARLY_FRAMES:
            early = time.perf_counter() - t0
        bone.rotation_quaternion = quats[t, 0]
        bone.keyframe_insert("rotation_quaternion", frame=float(frames[t]))
    measured = time.perf_counter() - t0
    slow = measured / BASELINE_FRAMES * FRAMES * len(bones)
    ratio = slow / fast

    print(f"bench_keyframes: {FRAMES} frames x {len(bones)} bones x 4 channels = {n_keys / 1e6:.2f} M keys "
          f"(Blender {bpy.app.version_string})")
    print(f"  foreach_set:      {fast:8.2f} s  ({n_keys / fast / 1e6:.1f} M keys/s; best of "
          f"{', '.join(f'{r:.2f}' for r in runs)} s)")
    print(f"  keyframe_insert:  {measured:8.3f} s for {BASELINE_FRAMES} frames x 1 bone "
          f"-> {slow:8.1f} s extrapolated linearly (a lower bound)")
    print(f"  keyframe_insert per key: {early / EARLY_FRAMES * 1e6:.0f} us over the first {EARLY_FRAMES} "
          f"frames, {measured / BASELINE_FRAMES * 1e6:.0f} us over {BASELINE_FRAMES} (grows with length)")
    print(f"  ratio:            {ratio:8.0f}x  (targets: <= {TARGET_SECONDS:g} s, >= {TARGET_RATIO:g}x)")
    ok = fast <= TARGET_SECONDS and ratio >= TARGET_RATIO
    print(f"  {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
