"""FGD, BC and L1div of the matched default on held-out speech (the files of bench/unseen_matching.py).

Reference and encoders as ``evaluate`` builds them on the bundled BEAT take: encoders trained
on the 39 s of training parts, the library of those parts (+ mirror; ``evaluate.training_library``,
so no reference frame is in it; bench/unseen_matching.py uses the bundled library of the whole
take instead), the reference = the 25 s validation part of the capture. The speech is not the
reference's, so FGD here compares distributions only (as GENEA does); BC uses each file's own
onsets. Rows: the model's output, the matched default (seeds), random library (seeds), library
loop; the natural row is the capture's validation part with its own speech.

    .venv/bin/python bench/field_unseen.py [--seeds 3] [--encoders DIR] [EXTRA_AUDIO ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddcccae_core import matching  # noqa: E402
from ddcccae_core.model import runtime  # noqa: E402
from ddcccae_core.research import beats, dataset, evaluate, fgd, scoring  # noqa: E402
from ddcccae_core.speech import audio, vad  # noqa: E402

BEAT = ROOT / "tests" / "fixtures" / "beat_scott"
SPEECH = ROOT / "tests" / "fixtures" / "speech"
FILES = sorted(p for p in SPEECH.glob("*.wav")) + [ROOT / "examples" / "speech_librivox_kittens.ogg"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("extra", nargs="*")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--encoders", help="folder to keep / reuse the FGD encoders in")
    args = ap.parse_args()
    takes = dataset.load_corpus(BEAT, kind="wave")
    tr, va = dataset.split_validation(takes)
    ref = scoring.prepare(tr, va, onsets=scoring.take_onsets(BEAT), settings=fgd.Settings(), encoder_seeds=3,
                          folder=args.encoders and Path(args.encoders))
    model = runtime.load_model()
    lib = evaluate.training_library(tr)
    print("| speech | s | system | windows | FGD (± encoder sd) [95 %] | FGD raw | BC | L1div (cm) |")
    print("|---|---|---|---|---|---|---|---|")
    nat = scoring.score(ref, [ref.valid], natural=True)
    print(f"| 2_scott_0_1_1 validation (its own capture) | 25.0 | natural | {nat['fgd_windows']} | {nat['fgd']:.2f} ± {nat['fgd_sd']:.2f} "
          f"[{nat['fgd_low']:.2f}, {nat['fgd_high']:.2f}] | {nat['fgd_raw']:.0f} | {nat['bc']:.3f} | "
          f"{nat['l1div']:.2f} |", flush=True)
    for path in FILES + [Path(e) for e in args.extra]:
        samples, sr = audio.load_audio(path)
        speech = model.speech_features(samples, sr)
        T = len(speech)
        voice = vad.voice_activity(samples, sr).speech
        onsets = beats.audio_onsets(samples, sr)
        systems = {
            "model": [runtime.generate_from_features(model, speech)],
            "**matched**": [matching.run(matching.make_generation(model, speech, library=lib, voice=voice,
                                                                  options=matching.MatchOptions(seed=k)))
                            for k in range(args.seeds)],
            "random library": [matching.random_selection(lib, T, seed=k) for k in range(args.seeds)],
            "library loop": [matching.library_loop(lib, T)],
        }
        for name, runs in systems.items():
            sc = fgd.score(ref.encoders, ref.valid, [[r] for r in runs])
            bc = [beats.pooled_consistency([r], [onsets], variant=ref.variant) for r in runs]
            l1 = [beats.l1_diversity(r) for r in runs]
            spread = lambda v: f" ± {np.std(v):.3f}" if len(v) > 1 else ""  # noqa: E731
            print(f"| {path.name} | {T / 20:.1f} | {name} | {sc.n_test} | {sc.fgd:.2f} ± {sc.fgd_sd:.2f} [{sc.low:.2f}, {sc.high:.2f}] "
                  f"| {sc.fgd_raw:.0f} | {np.mean(bc):.3f}{spread(bc)} | {np.mean(l1):.2f}{spread(l1)} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
