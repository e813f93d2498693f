"""docs/animators_fcurve.png: one bone's F-curves, dense and simplified, as Blender plays them.

Generate Gestures runs twice on the same speech and character (the first minute of the BEAT
take, the GENEA 2020 character at 24 fps): once with a key on every frame, once with
Simplify at the panel's default tolerance. For one bone (the right upper arm) over WINDOW
seconds, the top panels show its four quaternion F-curves: the dense keys (dots) and the
simplified curve evaluated by Blender (``FCurve.evaluate`` every quarter frame) through its
keys (diamonds). The bottom panel shows the angle between the two rotations at every frame,
against the tolerance.

    .venv/bin/python docs/figures/animators_fcurve.py [--out docs/animators_fcurve.png]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

import bpy

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from bench_simplify import FPS, RIG, SECONDS, curves_by_bone, speech_wav, load_extension  # noqa: E402  (the bench's run)

BONE = "RightArm"
WINDOW = (20.0, 28.0)  # seconds of the take shown


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "animators_fcurve.png"))
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    generate, _keyframes, compat, keyreduce, _rotations, properties = load_extension()
    tolerance = properties.DDCCCAE_PG_settings.__annotations__["simplify_tolerance"].keywords["default"]
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(RIG))
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = FPS, 1.0
    with tempfile.TemporaryDirectory() as tmp:
        audio = speech_wav(generate, Path(tmp))
        curves = {}
        for simplify in (0.0, tolerance):
            generate.generate_gestures(bpy.context, armature=rig, audio_path=str(audio), report=lambda *_: None,
                                       options=generate.GenerateOptions(keep_previous="FAKE_USER", simplify=simplify))
            curves[simplify] = curves_by_bone(compat, rig, rig.animation_data.action)[BONE]
    dense, simple = curves[0.0], curves[tolerance]
    first = dense[0].keyframe_points[0].co[0]
    lo, hi = first + WINDOW[0] * FPS, first + WINDOW[1] * FPS
    frames = np.arange(np.ceil(lo), np.floor(hi) + 1)
    fine = np.arange(lo, hi + 1e-9, 0.25)
    dense_values = np.array([[fc.evaluate(f) for fc in dense] for f in frames])
    simple_fine = np.array([[fc.evaluate(f) for fc in simple] for f in fine])
    simple_frames = np.array([[fc.evaluate(f) for fc in simple] for f in frames])
    error = keyreduce.rotation_error_deg(simple_frames, dense_values, "QUATERNION")
    keyed = np.array([k.co[0] for k in simple[0].keyframe_points])
    keyed = keyed[(keyed >= lo) & (keyed <= hi)]
    n_dense = sum(len(fc.keyframe_points) for fc in dense)
    n_simple = sum(len(fc.keyframe_points) for fc in simple)

    seconds = lambda f: (np.asarray(f) - first) / FPS  # noqa: E731
    fig, axes = plt.subplots(5, 1, figsize=(10, 9), sharex=True,
                             gridspec_kw={"height_ratios": [1, 1, 1, 1, 0.9]})
    names = ("W", "X", "Y", "Z")
    for c, ax in enumerate(axes[:4]):
        ax.plot(seconds(frames), dense_values[:, c], ".", ms=3, color="0.55", label="dense: a key every frame")
        ax.plot(seconds(fine), simple_fine[:, c], "-", lw=1.6, color="#d9480f",
                label=f"Simplify {tolerance:g}°, as Blender plays it")
        key_values = np.array([simple[c].evaluate(f) for f in keyed])
        ax.plot(seconds(keyed), key_values, "D", ms=5, color="#d9480f", mec="black", mew=0.6, label="its keys")
        ax.set_ylabel(f"quaternion {names[c]}")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize=8, ncol=3, frameon=False)
    axes[4].plot(seconds(frames), error, "-", color="#1864ab", lw=1.2, label="deviation from the dense motion")
    axes[4].axhline(tolerance, color="black", ls="--", lw=1, label=f"tolerance {tolerance:g}°")
    axes[4].set_ylim(0, tolerance * 1.3)
    axes[4].set_ylabel("degrees")
    axes[4].set_xlabel("seconds into the take")
    axes[4].legend(loc="upper right", fontsize=8, ncol=2)
    axes[4].grid(alpha=0.3)
    fig.suptitle(f"{BONE}, {WINDOW[1] - WINDOW[0]:g} s of a {SECONDS:g} s take at {FPS} fps: "
                 f"{len(frames)} dense keys per channel here, {len(keyed)} simplified\n"
                 f"({n_simple} of {n_dense} keys on this bone over the whole take, "
                 f"{100 * n_simple / n_dense:.0f} %)", fontsize=10)
    fig.tight_layout()
    out = Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(out)  # whole or not at all
    print(f"{out}: {BONE}, {len(keyed)} of {len(frames)} frames keyed in the window, max deviation "
          f"{error.max():.3f}°, mean {error.mean():.3f}° (tolerance {tolerance:g}°)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
