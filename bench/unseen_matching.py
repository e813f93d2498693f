"""Motion statistics of the matched default on speech the model never heard, against BEAT's capture.

For each file (the shared arctic and BEAT speech in tests/fixtures/speech, the demo's LibriVox
speech): the bundled model and library, seeds 0..9; wrist-amplitude ratio, H(speed) and jerk
ratio against the natural motion of the BEAT take (2_scott_0_1_1, the library's source), for
the model-only output and the matched output (mean ± sd over the seeds). The amplitude is also
given against natural stretches *of the file's length* (the mean over every such stretch of the
take): a spread measured over 3 s is smaller than over 64 s for any motion, capture included.

    .venv/bin/python bench/unseen_matching.py
"""

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddcccae_core import audio, bvh, library, matching, metrics, runtime  # noqa: E402

FILES = sorted((ROOT / "tests" / "fixtures" / "speech").glob("*.wav")) + [ROOT / "examples" / "speech_librivox_kittens.ogg"]
SEEDS = range(10)


def stats(out, natural):
    g, n = metrics.speed_values(out).ravel(), metrics.speed_values(natural).ravel()
    edges = metrics.shared_edges(g, n)
    return np.array([metrics.wrist_amplitude(out) / metrics.wrist_amplitude(natural),
                     metrics.hellinger(metrics.histogram(g, edges), metrics.histogram(n, edges)),
                     metrics.average_jerk(out) / metrics.average_jerk(natural)])


def main() -> int:
    model, lib = runtime.load_model(), library.load()
    natural = bvh.upper_body_positions(bvh.read_bvh(ROOT / "tests" / "fixtures" / "beat_scott" / "2_scott_0_1_1.bvh"))
    print("| speech | s | system | wrist amplitude | (same-length natural) | H(speed) | jerk ratio |")
    print("|---|---|---|---|---|---|---|")
    for path in FILES:
        samples, sr = audio.load_audio(path)
        speech = model.speech_features(samples, sr)
        T = len(speech)
        same = np.mean([metrics.wrist_amplitude(natural[a:a + T]) for a in range(0, len(natural) - T + 1, 5)])
        ref = metrics.wrist_amplitude(natural)
        rows = {"model": stats(runtime.generate_from_features(model, speech), natural)[None],
                "matched": np.array([stats(matching.run(matching.make_generation(
                    model, speech, library=lib, options=matching.MatchOptions(seed=s))), natural) for s in SEEDS])}
        for name, r in rows.items():
            mean, sd = r.mean(0), r.std(0)
            cell = (lambda i: f"{mean[i]:.3f} ± {sd[i]:.3f}") if len(r) > 1 else (lambda i: f"{mean[i]:.3f}")
            print(f"| {path.name} | {T / 20:.1f} | {name} | {cell(0)} | {mean[0] * ref / same:.3f} | {cell(1)} | {cell(2)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
