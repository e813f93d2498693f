"""Motion statistics of the matched default on speech the model never heard, against BEAT's capture.

For each file (the speech fixtures, the demo's LibriVox speech, and "speech with pauses" made
from the fixtures: ARCTIC a0007 + 4 s of silence + a0009 + 4 s + a0007, 10 s of digital
silence, and the espeak-ng fixture with its 0.8-2.5 s pauses; more files may be given on the
command line): the bundled model and library, seeds 0..N-1, rows

* model: the model's output as it is (the paper's),
* matched: the default (rest in pauses, the activity cost),
* matched, no rest: ``rest=False, activity_weight=0`` (what matching did before it followed
  the speech),
* random library / library loop: the evaluation controls (same library, same blending),

and the columns: wrist-amplitude ratio, H(speed) and jerk ratio against the natural motion of
the BEAT take (2_scott_0_1_1, the library's source); the amplitude also against natural
stretches *of the file's length*; the speech-following measures of ``metrics.speech_following``
(wrist speed in pauses >= 1 s / elsewhere, the energy-speed envelope correlation) and the mean
wrist speed (both wrists added, cm per frame; the BEAT speaker's is 5.5 while he talks).
The natural capture's own row is printed first.

    .venv/bin/python bench/unseen_matching.py [--seeds 10] [EXTRA_AUDIO ...]
"""

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddcccae_core.speech import audio, vad
from ddcccae_core.motion import bvh
from ddcccae_core.matching import library
from ddcccae_core import matching
from ddcccae_core.research import metrics
from ddcccae_core.model import runtime  # noqa: E402

SPEECH = ROOT / "tests" / "fixtures" / "speech"
FILES = sorted(p for p in SPEECH.glob("*.wav") if p.name != "espeak_pauses.wav") + \
    [ROOT / "examples" / "speech_librivox_kittens.ogg"]
PAUSED = SPEECH / "espeak_pauses.wav"
COLUMNS = ("amplitude", "H(speed)", "jerk", "pause / speech", "energy r", "wrist speed")


def gapped() -> tuple[np.ndarray, int]:
    a7, sr = audio.load_audio(SPEECH / "arctic_a0007.wav")
    a9, _ = audio.load_audio(SPEECH / "arctic_a0009.wav")
    gap = np.zeros(4 * sr, np.float32)
    return np.concatenate([a7, gap, a9, gap, a7]), sr


def stats(out, natural, energy):
    g, n = metrics.speed_values(out).ravel(), metrics.speed_values(natural).ravel()
    edges = metrics.shared_edges(g, n)
    follow = metrics.speech_following(out, energy)
    return np.array([metrics.wrist_amplitude(out) / metrics.wrist_amplitude(natural),
                     metrics.hellinger(metrics.histogram(g, edges), metrics.histogram(n, edges)),
                     metrics.average_jerk(out) / metrics.average_jerk(natural),
                     follow["pause_ratio"], follow["energy_correlation"],
                     float(metrics.wrist_speed(out).mean())])


def cell(r: np.ndarray, i: int) -> str:
    col = r[:, i]
    if np.isnan(col).all():
        return "—"
    return f"{np.nanmean(col):.3f} ± {np.nanstd(col):.3f}" if len(r) > 1 else f"{col[0]:.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("extra", nargs="*", help="more audio files (e.g. held-out speech not in the repository)")
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    seeds = range(max(1, args.seeds))
    model, lib = runtime.load_model(), library.load()
    take = ROOT / "tests" / "fixtures" / "beat_scott" / "2_scott_0_1_1"
    natural = bvh.upper_body_positions(bvh.read_bvh(take.with_suffix(".bvh")))
    x, sr = audio.load_audio(take.with_suffix(".wav"))
    print("| speech | s | system | " + " | ".join(COLUMNS[:1]) + " | (same-length natural) | "
          + " | ".join(COLUMNS[1:]) + " |")
    print("|---" * (len(COLUMNS) + 4) + "|")
    n = min(len(natural), len(model.speech_features(x, sr)))
    r = stats(natural[:n], natural, metrics.log_energy(x, sr, n))[None]
    print(f"| {take.name} (its own capture) | {n / 20:.1f} | natural | 1.000 | — | "
          + " | ".join(cell(r, i) for i in range(1, len(COLUMNS))) + " |")
    inputs = [(p.name, *audio.load_audio(p)) for p in FILES + [Path(e) for e in args.extra]]
    inputs.append(("a0007 + 4 s + a0009 + 4 s + a0007", *gapped()))
    inputs.append(("10 s of digital silence", np.zeros(160000, np.float32), 16000))
    if PAUSED.exists():
        inputs.append((PAUSED.name, *audio.load_audio(PAUSED)))
    no_rest = matching.MatchOptions(rest=False, activity_weight=0.0)
    for name, samples, rate in inputs:
        speech = model.speech_features(samples, rate)
        T = len(speech)
        energy = metrics.log_energy(samples, rate, T)
        voice = vad.voice_activity(samples, rate).speech
        same = np.mean([metrics.wrist_amplitude(natural[a:a + T]) for a in range(0, max(1, len(natural) - T + 1), 5)])
        ref = metrics.wrist_amplitude(natural)

        def matched(options):
            return np.array([stats(matching.run(matching.make_generation(
                model, speech, library=lib, voice=voice, options=matching.MatchOptions(
                    **{**options.__dict__, "seed": s}))), natural, energy) for s in seeds])

        rows = {"model": stats(runtime.generate_from_features(model, speech), natural, energy)[None],
                "**matched**": matched(matching.MatchOptions()),
                "matched, no rest": matched(no_rest),
                "random library": np.array([stats(matching.random_selection(lib, T, seed=s), natural, energy)
                                            for s in seeds]),
                "library loop": stats(matching.library_loop(lib, T), natural, energy)[None]}
        for system, r in rows.items():
            print(f"| {name} | {T / 20:.1f} | {system} | {cell(r, 0)} | {np.nanmean(r[:, 0]) * ref / same:.3f} | "
                  + " | ".join(cell(r, i) for i in range(1, len(COLUMNS))) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
