"""A dialogue scene against one character: 10 minutes of two-speaker dialogue, both characters.

The example's two tracks (examples/dialogue_host.ogg, dialogue_guest.ogg, 19.5 s, taking
turns) tiled to 10 minutes each; the GENEA 2020 character twice. Baseline: Generate
Gestures of the host's 10 minutes on one character (``generate.generate_gestures``: audio,
model, matching, retargeting, keys). Measured: the whole Generate All of both characters
(``scene.generate_scene``), in the same process, alternating, best of 2 each. Target
(issue 16): at most 2.2x the single-character time.

    .venv/bin/python bench/bench_scene.py         (or: python3 build.py bench scene)
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
import soundfile

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "addon"))
import batch  # noqa: E402  (the repository as the extension package)

RIG = ROOT / "examples" / "genea2020_gesturer.fbx"
MINUTES = 10.0
TARGET = 2.2


def tiled(src: Path, folder: Path) -> Path:
    x, sr = soundfile.read(str(src), dtype="float32")
    n = int(MINUTES * 60 * sr)
    out = folder / f"{src.stem}_10min.wav"
    soundfile.write(str(out), np.resize(x, n), sr)
    return out


def character(name):
    before = set(bpy.data.objects)
    bpy.ops.import_scene.fbx(filepath=str(RIG))
    arm = next(o for o in bpy.data.objects if o not in before and o.type == "ARMATURE")
    arm.name = name
    return arm


def main() -> int:
    batch.load_extension()
    from ddcccae_gestures.addon import generate, scene

    quiet = lambda *a, **k: None  # noqa: E731
    with tempfile.TemporaryDirectory() as tmp:
        host = tiled(ROOT / "examples" / "dialogue_host.ogg", Path(tmp))
        guest = tiled(ROOT / "examples" / "dialogue_guest.ogg", Path(tmp))
        single, both = [], []
        for _ in range(2):
            bpy.ops.wm.read_homefile(use_empty=True)
            a = character("Host")
            t0 = time.perf_counter()
            generate.generate_gestures(bpy.context, armature=a, audio_path=str(host), report=quiet)
            single.append(time.perf_counter() - t0)
            bpy.ops.wm.read_homefile(use_empty=True)
            a, b = character("Host"), character("Guest")
            pairs = [scene.Pair(a, generate.GenerateOptions(), audio_path=str(host)),
                     scene.Pair(b, generate.GenerateOptions(), audio_path=str(guest))]
            t0 = time.perf_counter()
            scene.generate_scene(bpy.context, pairs, report=quiet)
            both.append(time.perf_counter() - t0)
    s, d = min(single), min(both)
    print(f"{MINUTES:g} min of speech, scene rate {bpy.context.scene.render.fps} fps")
    print("| job | seconds (best of 2) | runs |")
    print("|---|---|---|")
    print(f"| one character (baseline) | {s:.2f} | {', '.join(f'{t:.2f}' for t in single)} |")
    print(f"| dialogue, both characters | {d:.2f} | {', '.join(f'{t:.2f}' for t in both)} |")
    print(f"dialogue / one character: {d / s:.2f}x (target <= {TARGET}x): {'met' if d / s <= TARGET else 'NOT met'}")
    return 0


if __name__ == "__main__":
    status = main()
    sys.stdout.flush()
    import os
    os._exit(status)
