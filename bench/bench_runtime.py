"""Runtime benchmark: 10 minutes of 16 kHz speech -> motion with the bundled model, on one core.

Measures the numpy runtime (features included) as a multiple of real time and its peak
memory, and the same model run by torch (same features, same window glue, torch networks)
in the same process as the baseline. Targets (issue 3): >= 1000x real time, <= 400 MB.
"""

import os

os.environ["OMP_NUM_THREADS"] = "1"  # one core, set before numpy/torch load their BLAS
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddcccae_core.speech import audio
from ddcccae_core.model import runtime  # noqa: E402

SECONDS = 600.0
SR = 16000


def speech_10_min() -> np.ndarray:
    """Real speech (the BEAT takes in the fixtures) repeated to 10 minutes at 16 kHz."""
    parts = []
    for path in sorted((ROOT / "tests" / "fixtures").rglob("2_scott_*.wav")):
        x, sr = audio.load_audio(path)
        parts.append(x if sr == SR else audio.resample(x, sr, SR))
    one = np.concatenate(parts)
    reps = int(np.ceil(SECONDS * SR / len(one)))
    return np.tile(one, reps)[: int(SECONDS * SR)].astype(np.float32)


def best_of(fn, n=3):
    times, out = [], None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> int:
    samples = speech_10_min()
    model = runtime.load_model(sys.argv[1] if len(sys.argv) > 1 else None)  # default: the bundled model
    print(f"model: {model.path} ({model.system}, {model.speech_kind}); "
          f"audio: {len(samples) / SR:.0f} s at {SR} Hz; OMP_NUM_THREADS=1")

    t_feat, feats = best_of(lambda: model.speech_features(samples, SR))
    t_net, _ = best_of(lambda: runtime.generate_from_features(model, feats))
    t_all, positions = best_of(lambda: runtime.generate(model, samples, SR))
    tracemalloc.start()
    runtime.generate(model, samples, SR)
    _, peak_traced = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_numpy = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MB (Linux: KiB)
    assert np.isfinite(positions).all()

    import torch  # the baseline, loaded only after the numpy measurements (memory)

    from ddcccae_core.research import export, model as torch_model

    torch.set_num_threads(1)
    net = export.torch_model_from_folder(model.path)

    def torch_run():
        f = model.speech_features(samples, SR)
        out = torch_model.predict_sequence(net, model.speech_norm.apply(f))
        return model.motion_norm.invert(out).reshape(-1, 45, 3)

    t_torch, ref = best_of(torch_run)
    parity = float(np.abs(ref - positions).max())

    print(f"numpy runtime, features included: {t_all:.3f} s = {SECONDS / t_all:.0f}x real time "
          f"(features {t_feat:.3f} s, networks + overlap-add {t_net:.3f} s)")
    print(f"torch forward, same features:     {t_torch:.3f} s = {SECONDS / t_torch:.0f}x real time")
    print(f"ratio torch / numpy: {t_torch / t_all:.2f}x (numpy faster when > 1)")
    print(f"peak memory of one generate(): {peak_traced / 2**20:.1f} MB traced by tracemalloc; "
          f"process peak RSS before torch: {rss_numpy:.0f} MB")
    print(f"max |numpy - torch| = {parity:.2e} cm over {positions.shape[0]} frames")
    ok = SECONDS / t_all >= 1000 and rss_numpy <= 400 and t_torch > t_all
    print("targets (>= 1000x real time, <= 400 MB, faster than torch):", "met" if ok else "NOT met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
