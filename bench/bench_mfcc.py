"""Speech feature extraction time per minute of speech, ours vs the reference, in one run.

* MFCC12_E_D_A: ``features.mfcc`` vs the ``opensmile`` package (``Smile.process_signal``
  with ``MFCC12_E_D_A_pyapi.conf``, 100 ms / 50 ms), on the same audio: the 64 s BEAT take
  tiled to 4 minutes, at 16 kHz and resampled to 44.1 kHz. Target: at least as fast (ratio >= 1).
* Resampling to 4 kHz for the waveform stream: ``audio.resample`` (numpy) vs
  ``scipy.signal.resample_poly`` (same filter) — information, no target.

Each timing is the median of several repeats, ours and the reference alternating.

    .venv/bin/python bench/bench_mfcc.py          (or: python3 build.py bench mfcc)
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import opensmile  # noqa: E402
import soundfile as sf  # noqa: E402
from scipy.signal import resample_poly  # noqa: E402

from ddcccae_core.speech import audio, features  # noqa: E402

SPEECH = ROOT / "tests" / "fixtures" / "beat_scott" / "2_scott_0_1_1.wav"
CONFIG = ROOT / "tests" / "fixtures" / "opensmile" / "mfcc" / "MFCC12_E_D_A_pyapi.conf"
MINUTES = 4.0
REPEATS = 5
TARGET_RATIO = 1.0


def median_seconds(ours, baseline, repeats=REPEATS):
    """Median wall time of each function; runs alternate so both see the same machine load."""
    ours(), baseline()                    # warm-up: caches, FFT plans, openSMILE start-up paths
    times = ([], [])
    for _ in range(repeats):
        for fn, out in ((ours, times[0]), (baseline, times[1])):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return statistics.median(times[0]), statistics.median(times[1])


def main() -> int:
    x16, sr = sf.read(SPEECH, dtype="float32")
    reps = int(np.ceil(MINUTES * 60 * sr / len(x16)))
    x16 = np.tile(x16, reps)[: int(MINUTES * 60 * sr)]
    x44 = resample_poly(x16.astype(np.float64), 441, 160).astype(np.float32)
    smile = opensmile.Smile(feature_set=str(CONFIG), feature_level="lld",
                            options={"frameSize": 0.1, "frameStep": 0.05, "hifreq": 8000})
    status = 0
    print(f"MFCC12_E_D_A, {MINUTES:.0f} min of speech (BEAT take tiled), median of {REPEATS}")
    print(f"{'rate':>8} {'ours s/min':>11} {'openSMILE s/min':>16} {'speed-up':>9}")
    for rate, x in ((16000, x16), (44100, x44)):
        ours, ref = (t / MINUTES for t in median_seconds(lambda: features.mfcc(x, rate),
                                                         lambda: smile.process_signal(x, rate)))
        ratio = ref / ours
        ok = ratio >= TARGET_RATIO
        status |= 0 if ok else 1
        print(f"{rate:>8} {ours:>11.4f} {ref:>16.4f} {ratio:>8.2f}x  "
              f"{'ok' if ok else 'SLOWER THAN TARGET'} (target >= {TARGET_RATIO:.1f}x)")

    print(f"\nresampling to 4 kHz, {MINUTES:.0f} min, median of {REPEATS}")
    print(f"{'rate':>8} {'numpy s/min':>12} {'scipy s/min':>12} {'ratio':>7}")
    for rate, x, up, down in ((16000, x16, 1, 4), (44100, x44, 40, 441)):
        ours, ref = (t / MINUTES for t in median_seconds(lambda: audio.resample(x, rate, 4000),
                                                         lambda: resample_poly(x, up, down)))
        print(f"{rate:>8} {ours:>12.4f} {ref:>12.4f} {ref / ours:>6.2f}x")
    return status


if __name__ == "__main__":
    sys.exit(main())
