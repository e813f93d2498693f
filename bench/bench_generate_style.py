"""Generate Gestures end to end in Blender, matched vs model-only, in the same run.

The job: 10 minutes of real speech (the BEAT take's audio, tiled) onto the GENEA 2020
character at 30 fps: audio read, speech features, the model, the library search and blend
('matched', bundled library) or nothing more ('model'), retargeting, and 18000 frames x 45
bones of keys. ``generate.generate_gestures`` is timed as a script calls it. Target (issue
10): matched <= 1.5x the model-only time. The two styles alternate, best of REPEATS each
(the machine is shared; the minimum is the cost).

    .venv/bin/python bench/bench_generate_style.py      (or: python3 build.py bench generate_style)
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import time
import wave
from pathlib import Path

import numpy as np

import bpy

ROOT = Path(__file__).resolve().parent.parent
RIG = ROOT / "examples" / "genea2020_gesturer.fbx"
SPEECH = ROOT / "tests" / "fixtures" / "beat_scott" / "2_scott_0_1_1.wav"
SECONDS = 600.0
FPS = 30
REPEATS = 3
TARGET_RATIO = 1.5


def load_extension():
    """The repository as the extension package (its relative imports need one)."""
    spec = importlib.util.spec_from_file_location(
        "ddcccae_gestures", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    package = importlib.util.module_from_spec(spec)
    sys.modules["ddcccae_gestures"] = package
    spec.loader.exec_module(package)
    from ddcccae_gestures.addon import generate
    return generate


def tiled_speech(generate, folder: Path) -> Path:
    """SECONDS of speech: the BEAT take repeated, as 16-bit PCM WAV."""
    samples, sr = generate.read_audio_file(SPEECH)
    n = int(SECONDS * sr)
    tiled = np.tile(samples, n // len(samples) + 1)[:n]
    out = folder / "speech_10min.wav"
    with wave.open(str(out), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes(np.clip(np.round(tiled * 32767), -32768, 32767).astype("<i2").tobytes())
    return out


def main() -> int:
    generate = load_extension()
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(RIG))
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    with tempfile.TemporaryDirectory() as tmp:
        audio = tiled_speech(generate, Path(tmp))
        times: dict[str, list[float]] = {"model": [], "matched": []}
        keys = {}
        for _ in range(REPEATS):
            for style in ("model", "matched"):
                t0 = time.perf_counter()
                job = generate.generate_gestures(
                    bpy.context, armature=rig, audio_path=str(audio),
                    options=generate.GenerateOptions(style=style, keep_previous="FAKE_USER"),
                    report=lambda *_: None)
                times[style].append(time.perf_counter() - t0)
                keys[style] = len(job.positions())
                action = rig.animation_data.action
                rig.animation_data_clear()
                bpy.data.actions.remove(action)
    best = {k: min(v) for k, v in times.items()}
    ratio = best["matched"] / best["model"]
    print(f"bench_generate_style: Generate Gestures, {SECONDS / 60:g} min of speech -> "
          f"{keys['model']} model frames, {int(SECONDS * FPS)} keyed frames x 45 bones at {FPS} fps "
          f"(Blender {bpy.app.version_string})")
    for style in ("model", "matched"):
        print(f"  {style:8s} {best[style]:7.2f} s  ({SECONDS / best[style]:5.0f}x real time; runs "
              f"{', '.join(f'{t:.2f}' for t in times[style])} s)")
    print(f"  ratio matched / model: {ratio:.2f}x  (target <= {TARGET_RATIO:g}x)")
    ok = ratio <= TARGET_RATIO and keys["model"] == keys["matched"]
    print(f"  {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
