"""Gesture cues: the cost of a take with 5 cues against the same take without them, in one run.

60 s of real speech (BEAT speaker scott, ``tests/fixtures/speech/2_scott_0_2_2.wav``) on the
GENEA 2020 character at 30 fps, seed 1: Generate Gestures without cues and with five
(``wave@5 bow@15 guide@25 wave-left:active@35 raise-both@48``), best of REPEATS each,
alternating, timed around ``generate.generate_gestures`` (the whole path: audio, model,
search, cues, retarget, keys). Also the core alone (``matching.generate`` + ``cues.apply``
on the same audio) so the share of the cues' own blend is visible. Prints the ratios.

    .venv/bin/python bench/bench_cues.py      (or: python3 build.py bench cues)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import bpy

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
RIG = ROOT / "examples" / "genea2020_gesturer.fbx"
SPEECH = ROOT / "tests" / "fixtures" / "speech" / "2_scott_0_2_2.wav"
FPS = 30
REPEATS = 3
CUES = ("wave@5", "bow@15", "guide@25", "wave-left:active@35", "raise-both@48")


def best(fn, n=REPEATS) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    from bench_poses import import_rig, load_extension

    addon, _core = load_extension()
    gen = addon.generate
    from ddcccae_gestures.ddcccae_core import matching
    from ddcccae_gestures.ddcccae_core.matching import cues, library
    from ddcccae_gestures.ddcccae_core.matching.library import vocabulary
    from ddcccae_gestures.ddcccae_core.model import runtime

    rig = import_rig(RIG)  # an empty scene, the rig active, the scene at bench_poses.FPS (30)
    scene = bpy.context.scene

    def take(with_cues):
        opts = gen.GenerateOptions(seed=1, cues=CUES if with_cues else ())
        gen.generate_gestures(bpy.context, armature=rig, audio_path=str(SPEECH), options=opts, report=lambda *_: None)

    take(True)  # warm: model, library, vocabulary loaded once
    plain, cued = [], []
    for _ in range(REPEATS):  # alternating, so load on the machine hits both alike
        plain.append(best(lambda: take(False), 1))
        cued.append(best(lambda: take(True), 1))
    t0, t1 = min(plain), min(cued)
    print(f"Generate Gestures, 60 s at {FPS} fps on the GENEA 2020 character: without cues {t0:.2f} s, "
          f"with 5 cues {t1:.2f} s: ratio {t1 / t0:.2f}")

    model = runtime.load_model()
    samples, sr = gen.read_audio_file(SPEECH)
    lib, vocab = library.load(), vocabulary.load()
    bound = cues.capture_bound(lib)
    P = matching.generate(model, samples, sr)
    c0 = best(lambda: matching.generate(model, samples, sr))
    placed = cues.place([cues.parse(c) for c in CUES], vocab, len(P))
    c1 = best(lambda: cues.apply(P, placed, bound=bound))
    print(f"core: matched generation {c0:.3f} s, the 5 cues' blend {c1:.3f} s: ratio {(c0 + c1) / c0:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
