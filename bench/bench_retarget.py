"""Retargeting solver speed: ddcccae_core.motion.retarget.solve, vectorised over frames, on one core.

The job: 10 minutes at 30 fps (18000 frames) of 45 joint positions onto a 45-bone rig (the
Trinity upper body, Blender axes, random rolls). Target (issue 4): <= 2 s on one core.

Baseline, in the same run: the same solver called frame by frame (a naive per-frame loop,
what a straightforward port of a per-frame retargeter does) for 300 frames, extrapolated
linearly to 18000 frames. Also timed: the same rig with every bone in an Euler rotation mode
(adds the continuous-Euler pass, which is sequential over frames).

    .venv/bin/python bench/bench_retarget.py          (or: python3 build.py bench retarget)
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, before numpy loads its BLAS

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddcccae_core.motion import bvh, retarget  # noqa: E402
from ddcccae_core.motion.skeleton import JOINTS  # noqa: E402

FPS = 30
FRAMES = 10 * 60 * FPS  # 18000
BASELINE_FRAMES = 300
TARGET_SECONDS = 2.0
BLENDER_AXES = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def rig_45(mode="QUATERNION") -> retarget.RigRest:
    """The 45 upper-body joints of the Trinity rest pose as bones (Spine is the root)."""
    rest = bvh.trinity_rest()
    heads_all = bvh.forward_kinematics(rest)[0] @ BLENDER_AXES.T * 0.01
    idx = [rest.names.index(j) for j in JOINTS]
    heads = heads_all[idx]
    parents = [JOINTS.index(rest.names[rest.parents[i]]) if rest.names[rest.parents[i]] in JOINTS else -1
               for i in idx]
    tails = heads.copy()
    for b in range(len(JOINTS)):
        kids = [c for c in range(len(JOINTS)) if parents[c] == b
                and np.linalg.norm(heads[c] - heads[b]) > 1e-6]
        if kids:
            tails[b] = heads[kids[0]]
        else:
            d = heads[b] - heads[parents[b]]
            tails[b] = heads[b] + 0.3 * d
    rolls = np.random.default_rng(0).uniform(-np.pi, np.pi, len(JOINTS))
    return retarget.RigRest.from_heads_tails(JOINTS, parents, heads, tails, rolls,
                                             rotation_modes=(mode,) * len(JOINTS))


def motion(n_frames: int) -> np.ndarray:
    """Smooth random joint rotations on the Trinity skeleton -> (T, 45, 3) positions, cm."""
    rest = bvh.trinity_rest()
    rng = np.random.default_rng(1)
    t = np.arange(n_frames)[:, None] / FPS
    ph = rng.uniform(0, 2 * np.pi, rest.n_channels)
    fr = rng.uniform(0.1, 1.0, rest.n_channels)
    m = 30 * np.sin(2 * np.pi * fr * t + ph)
    m[:, :6] = 0
    moved = bvh.BVH(rest.names, rest.parents, rest.offsets, rest.channels, rest.end_sites,
                    1.0 / FPS, m)
    return bvh.upper_body_positions(moved, fps=FPS)


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    positions = motion(FRAMES)
    bone_map = {j: j for j in JOINTS}
    rig = rig_45()
    rig_euler = rig_45("XYZ")
    retarget.solve(positions[:100], rig, bone_map)  # warm-up

    fast = best_of(lambda: retarget.solve(positions, rig, bone_map), 3)
    euler = best_of(lambda: retarget.solve(positions, rig_euler, bone_map), 2)

    def per_frame():
        for t in range(BASELINE_FRAMES):
            retarget.solve(positions[t:t + 1], rig, bone_map)

    base = best_of(per_frame, 1) * FRAMES / BASELINE_FRAMES
    print(f"retarget: {FRAMES} frames x 45 bones, one core")
    print(f"  vectorised solve (quaternion bones): {fast:.3f} s  ({FRAMES / fast:,.0f} frames/s)  "
          f"target <= {TARGET_SECONDS:.1f} s")
    print(f"  vectorised solve (Euler XYZ bones):  {euler:.3f} s")
    print(f"  baseline, per-frame loop ({BASELINE_FRAMES} frames measured, extrapolated): {base:.1f} s")
    print(f"  ratio baseline / vectorised: {base / fast:.0f}x")
    ok = fast <= TARGET_SECONDS
    print(f"  {'PASS' if ok else 'FAIL'}: {fast:.3f} s {'<=' if ok else '>'} {TARGET_SECONDS:.1f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
