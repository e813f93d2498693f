"""How much reference motion FGD needs to separate the matched system from its library controls.

On the bundled BEAT take (evaluate's split: encoders and library from the 39 s of training
parts, reference = the 25 s validation part), the systems are generated once on the whole
validation speech; then the reference and every system are cut to the first R seconds of the
validation part, R = 5, 10, 15, 20, 25, and scored against each other (3 encoder seeds).

For each R: the floor (natural training motion against the R-s reference), matched, random
library and library loop (3 seeds each of the seeded systems), their 95 % bootstrap intervals,
and the paired difference matched - control: the same bootstrap draw of reference windows for
both, its 95 % normal interval (± 1.96 bootstrap sd, as ``fgd.score``); "separated" when that interval excludes 0 (a sharper test
than two overlapping intervals, which is what the report prints). The half-width of the
difference interval is fitted as c / sqrt(R) and extrapolated to the R where it would fall
below the measured difference: an estimate of the reference needed, labelled as such.

    .venv/bin/python bench/fgd_reference.py [--seeds 3] [--encoders DIR] [--window 30]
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
from ddcccae_core.motion import skeleton  # noqa: E402
from ddcccae_core.research import dataset, evaluate, fgd  # noqa: E402

BEAT = ROOT / "tests" / "fixtures" / "beat_scott"
SIZES_S = (5, 10, 15, 20, 25)


def embed_all(encs, motions, s):
    w = fgd.windows(motions, encs[0].norm, s.window, s.scored_stride)
    return w, [e.embed(w) for e in encs]


def paired(encs, ref_z, a_z, b_z, boot=300, seed=0):
    """Bootstrap of mean FGD(a) - mean FGD(b) (a, b: lists over runs of per-encoder embeddings)."""
    rng = np.random.default_rng(seed)
    n_ref, n_a, n_b = len(ref_z[0]), len(a_z[0][0]), len(b_z[0][0])
    out = []
    for _ in range(boot):
        i, j, k = rng.integers(0, n_ref, n_ref), rng.integers(0, n_a, n_a), rng.integers(0, n_b, n_b)
        fa = np.mean([fgd.frechet(run[e][j], ref_z[e][i]) for run in a_z for e in range(len(encs))])
        fb = np.mean([fgd.frechet(run[e][k], ref_z[e][i]) for run in b_z for e in range(len(encs))])
        out.append(fa - fb)
    centre = np.mean([fgd.frechet(run[e], ref_z[e]) for run in a_z for e in range(len(encs))]) - \
        np.mean([fgd.frechet(run[e], ref_z[e]) for run in b_z for e in range(len(encs))])
    half = 1.959964 * float(np.std(out))  # the normal interval, as fgd.score's
    return centre - half, centre + half


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3, help="seeds of the matched and random-library systems")
    ap.add_argument("--encoders", help="folder to keep / reuse the FGD encoders in")
    ap.add_argument("--window", type=int, default=30, help="FGD window in frames (30, 60, 90: GENEA 2022's)")
    args = ap.parse_args()
    takes = dataset.load_corpus(BEAT, kind="wave")
    tr, va = dataset.split_validation(takes)
    train = [p.motion for p in tr]
    encs = fgd.encoders(train, fgd.Settings(window=args.window), seeds=3, folder=args.encoders and Path(args.encoders),
                        mirrored=[skeleton.mirror_positions(m).astype(np.float32) for m in train])
    s = encs[0].settings
    model = runtime.load_model()
    lib = evaluate.training_library(tr)
    part = va[0]
    systems = {
        "matched": [matching.run(matching.make_generation(model, part.speech, library=lib, voice=part.voice,
                                                          options=matching.MatchOptions(seed=k)))
                    for k in range(args.seeds)],
        "random library": [matching.random_selection(lib, part.n_frames, seed=k) for k in range(args.seeds)],
        "library loop": [matching.library_loop(lib, part.n_frames)],
    }
    print("| reference (s) | windows | floor | matched | random library | library loop | "
          "matched - random (95 %) | matched - loop (95 %) |")
    print("|---|---|---|---|---|---|---|---|")
    widths = {"random library": [], "library loop": []}
    diffs = {"random library": [], "library loop": []}
    for size in [r for r in SIZES_S if r * 20 >= 2 * args.window]:
        n = int(size * 20)
        ref = [part.motion[:n]]
        _, ref_z = embed_all(encs, ref, s)
        cells = []
        fl = fgd.score(encs, ref, [train])
        cells.append(f"{fl.fgd:.2f} [{fl.low:.2f}, {fl.high:.2f}]")
        z = {}
        for name, runs in systems.items():
            sc = fgd.score(encs, ref, [[r[:n]] for r in runs], raw=False)
            cells.append(f"{sc.fgd:.2f} [{sc.low:.2f}, {sc.high:.2f}]")
            z[name] = [embed_all(encs, [r[:n]], s)[1] for r in runs]
        for name in ("random library", "library loop"):
            lo, hi = paired(encs, ref_z, z["matched"], z[name])
            widths[name].append((hi - lo) / 2)
            diffs[name].append((lo + hi) / 2)
            cells.append(f"[{lo:.2f}, {hi:.2f}] " + ("separated" if lo > 0 or hi < 0 else "not separated"))
        print(f"| {size} | {fl.n_reference} | " + " | ".join(cells) + " |", flush=True)
    for name in ("random library", "library loop"):
        r = np.array([r for r in SIZES_S if r * 20 >= 2 * args.window], float)
        w = np.array(widths[name])
        c = float(np.sum(w / np.sqrt(r)) / np.sum(1 / r))          # least squares of w = c / sqrt(R)
        d = abs(float(np.mean(diffs[name][-2:])))                    # difference at the largest references
        needs = ", ".join(f"{delta:g}: {(c / delta) ** 2 / 60:.1f} min" for delta in (0.5, 1.0, 2.0))
        print(f"matched vs {name}: half-width ~ {c:.2f} / sqrt(R s); measured difference ~ {d:.2f} "
              f"(at the two largest R); reference needed to resolve a difference of {needs} "
              f"(extrapolated, not measured)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
