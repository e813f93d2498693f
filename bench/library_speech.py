"""Does comparing the input speech with the library's own speech help matching?

On the BEAT validation part (the middle 25 s of 2_scott_0_1_1), with a library of the two
training parts (+ their mirror images and idle motion derived from them, as
``evaluate.training_library``) that also stores the training parts' speech (MFCC12_E_D_A,
as ``library build --speech`` stores it): the matched default for ``speech_weight`` 0 (motion
query only), 0.25, 0.5, 0.75 and 1 (speech only), and the random-library control; seeds
0..N-1, mean ± sd. Measures against the validation part's natural motion: wrist amplitude
ratio, H(speed), jerk ratio, local CCA, and the energy-speed correlation.

    .venv/bin/python bench/library_speech.py [--seeds 10]
"""

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddcccae_core.research import dataset, metrics
from ddcccae_core.matching import library
from ddcccae_core import matching
from ddcccae_core.model import runtime  # noqa: E402

BEAT = ROOT / "tests" / "fixtures" / "beat_scott"
WEIGHTS = (0.0, 0.25, 0.5, 0.75, 1.0)


def measures(out, nat, energy):
    g, n = metrics.speed_values(out).ravel(), metrics.speed_values(nat).ravel()
    edges = metrics.shared_edges(g, n)
    return [metrics.wrist_amplitude(out) / metrics.wrist_amplitude(nat),
            metrics.hellinger(metrics.histogram(g, edges), metrics.histogram(n, edges)),
            metrics.average_jerk(out) / metrics.average_jerk(nat),
            metrics.local_cca(out.reshape(len(out), -1), nat.reshape(len(nat), -1)),
            metrics.speech_following(out, energy)["energy_correlation"]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    model = runtime.load_model()
    train, valid = dataset.split_validation(dataset.load_corpus(BEAT, kind=model.speech_kind))
    train_m, valid_m = dataset.split_validation(dataset.load_corpus(BEAT, kind="mfcc"))
    parts = [p for p in train if not p.name.endswith("~mirror")]
    mfcc = {p.name: p.speech for p in train_m}
    idle = library.derive_idle(parts[0].motion)
    lib = library.from_clips([p.motion for p in parts] + [idle],
                             names=[p.name for p in parts] + ["idle"], mirror=True,
                             idle=[False] * len(parts) + [True],
                             speech=[mfcc[p.name] for p in parts] + [None])
    rows = {}
    for w in WEIGHTS:
        runs = []
        for seed in range(args.seeds):
            for p, pm in zip(valid, valid_m):
                job = matching.make_generation(model, p.speech, library=lib, voice=p.voice, mfcc=pm.speech,
                                               options=replace(matching.MatchOptions(seed=seed), speech_weight=w))
                runs.append(measures(matching.run(job), p.motion, p.energy))
        rows[f"matched, speech_weight {w:g}"] = np.array(runs)
    rows["random library"] = np.array([measures(matching.random_selection(lib, p.n_frames, seed=s), p.motion, p.energy)
                                       for s in range(args.seeds) for p in valid])
    print("| system | wrist amplitude | H(speed) | jerk / natural | local CCA | energy-speed r |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(f"{m:.3f} ± {s:.3f}" for m, s in zip(r.mean(0), r.std(0))) + " |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
