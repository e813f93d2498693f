"""Cost of the field's measures (issue 27): FGD encoder training, and scoring 10 minutes of motion.

Targets: training the FGD encoder on the bundled take <= 60 s on 2 cores (the default: 3 seeds,
40 epochs, windows of 30 frames, one torch thread; judged on CPU time, as the wall clock of a
shared machine includes waiting for a core; both are printed); evaluating 10 min of motion
<= 10 s once it is trained (FGD with its bootstrap and raw-space value, BC with the onsets of
10 min of audio, L1div).

Baseline, in the same run: the GENEA kinematic measures ``evaluate`` already computed for the
same 10 minutes (average jerk, acceleration, speed histogram + Hellinger distance), so the
ratio says what the new measures add to an evaluation.

10 minutes = the BEAT take's positions and audio tiled 10 times (12 000 frames at 20 fps).

    .venv/bin/python bench/bench_fgd.py            (or: python3 build.py bench fgd)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddcccae_core.motion import skeleton  # noqa: E402
from ddcccae_core.research import beats, dataset, fgd, metrics  # noqa: E402
from ddcccae_core.speech import audio  # noqa: E402

BEAT = ROOT / "tests" / "fixtures" / "beat_scott"
TRAIN_TARGET_S, SCORE_TARGET_S = 60.0, 10.0


def main() -> int:
    takes = dataset.load_corpus(BEAT)
    tr, va = dataset.split_validation(takes)
    train = [p.motion for p in tr]
    mirrored = [skeleton.mirror_positions(m).astype(np.float32) for m in train]

    t0, c0 = time.perf_counter(), time.process_time()
    encs = [fgd.train_encoder(train, fgd.Settings(), seed=s, mirrored=mirrored) for s in range(3)]
    train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0

    motion = np.concatenate([takes[0].motion] * 10)  # (12750, 45, 3), 10.6 min
    samples, sr = audio.load_audio(BEAT / "2_scott_0_1_1.wav")
    long_audio = np.concatenate([samples] * 10)
    minutes = len(motion) / 20 / 60

    t0 = time.perf_counter()
    g = metrics.speed_values(motion).ravel()
    n = metrics.speed_values(va[0].motion).ravel()
    edges = metrics.shared_edges(g, n)
    metrics.hellinger(metrics.histogram(g, edges), metrics.histogram(n, edges))
    metrics.average_jerk(motion), metrics.average_acceleration(motion)
    base_s = time.perf_counter() - t0

    beats.audio_onsets(samples[: sr * 2], sr)  # librosa's first call compiles (numba): not the measure
    t0 = time.perf_counter()
    s = fgd.score(encs, [va[0].motion], [[motion]])
    fgd_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    onsets = beats.audio_onsets(long_audio, sr)
    bc = beats.pooled_consistency([motion], [onsets])
    l1 = beats.l1_diversity(motion)
    bc_s = time.perf_counter() - t0
    score_s = fgd_s + bc_s

    print(f"| measure | wall s | target | ratio to baseline |\n|---|---|---|---|")
    print(f"| baseline: GENEA jerk, acceleration, speed histogram of {minutes:.1f} min | {base_s:.3f} | — | 1 |")
    print(f"| FGD encoders: 3 seeds x 40 epochs, {len(fgd.windows(train + mirrored, encs[0].norm, 30, 3))} "
          f"training windows (CPU {train_cpu:.1f} s) | {train_s:.1f} | <= {TRAIN_TARGET_S:g} | "
          f"{train_s / base_s:.0f} |")
    print(f"| FGD + raw + bootstrap (200) of {minutes:.1f} min, {s.n_test} windows | {fgd_s:.2f} | — | "
          f"{fgd_s / base_s:.0f} |")
    print(f"| BC (onsets of {minutes:.1f} min of audio) + L1div | {bc_s:.2f} | — | {bc_s / base_s:.0f} |")
    print(f"| scoring {minutes:.1f} min once trained (FGD + BC + L1div) | {score_s:.2f} | <= {SCORE_TARGET_S:g} | "
          f"{score_s / base_s:.0f} |")
    print(f"(values: FGD {s.fgd:.2f}, BC {bc:.3f}, L1div {l1:.2f} cm)")
    # training is judged on CPU time: on the shared machine the wall clock includes waiting for a core
    # (one thread each: a 2-core machine could train two seeds at once)
    ok = train_cpu <= TRAIN_TARGET_S and score_s <= SCORE_TARGET_S
    print("targets met" if ok else "TARGET MISSED")
    return 0


if __name__ == "__main__":
    sys.exit(main())
