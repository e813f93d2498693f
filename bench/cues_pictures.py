"""The pictures of docs/animators.md, "Gesture cues", rendered by the project itself (not a
benchmark).

On the GENEA 2020 character and the bundled LibriVox excerpt at 30 fps (seed 1), with the
extension's own preview path (``render.render_preview``, Workbench, draft quality, small),
cut into frames with ``ddcccae_core.study.video.contact_sheet``:

* ``docs/cues_<gesture>.png``: one per gesture of the bundled vocabulary (its normal style),
  the take with one cue at 5 s: the frames from 1 s before the clip starts to its end,
  every 0.25 s (the clip's stroke is on the cue);
* ``docs/cues_before_after.png``: 0.5-6.5 s every 0.5 s, the take without cues (top) and with a
  ``wave`` cue at 5 s (bottom): the same motion until the join starts (the preview camera
  frames each take on its own motion, so the raised hand makes the character smaller).

    .venv/bin/python bench/cues_pictures.py [--out docs]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import bpy

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
RIG = ROOT / "examples" / "genea2020_gesturer.fbx"
SPEECH = ROOT / "examples" / "speech_librivox_kittens.ogg"
FPS = 30
GESTURES = ("wave-right", "wave-left", "wave-both", "raise-right", "raise-left", "raise-both", "bow", "bye", "guide")


def main() -> int:
    from animators_pictures import load_extension, render_sheet, stack
    from bench_poses import import_rig

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
    out, only = Path(args.out), args.only
    addon, core = load_extension()
    gen = addon.generate
    rig = import_rig(RIG)  # an empty scene, the rig active, the scene at bench_poses.FPS (30)
    scene = bpy.context.scene
    written = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if only is None or "before_after" in only:
            gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                  options=gen.GenerateOptions(seed=1), report=print)
            scene.frame_start, scene.frame_end = 1, int(rig.animation_data.action.frame_range[1])
            render_sheet(addon, core, rig, 1 + FPS // 2, 1 + 6 * FPS + FPS // 2 + 4, 0.5, tmp / "before.png", tmp)
            gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                  options=gen.GenerateOptions(seed=1, cues=("wave@5",)), report=print)
            render_sheet(addon, core, rig, 1 + FPS // 2, 1 + 6 * FPS + FPS // 2 + 4, 0.5, tmp / "after.png", tmp)
            stack(tmp / "before.png", tmp / "after.png", out / "cues_before_after.png")
            written.append(out / "cues_before_after.png")
        for g in GESTURES:
            if only is not None and g not in only:
                continue
            job = gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH),
                                        options=gen.GenerateOptions(seed=1, cues=(f"{g}@5",)), report=print)
            pc = job.cues[0]
            first = 1 + int(round((pc.first / 20 - 1.0) * FPS))
            last = 1 + int(round((pc.first + pc.length) / 20 * FPS)) + 4
            scene.frame_start, scene.frame_end = 1, int(rig.animation_data.action.frame_range[1])
            render_sheet(addon, core, rig, max(1, first), last, 0.25, out / f"cues_{g}.png", tmp)
            written.append(out / f"cues_{g}.png")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
