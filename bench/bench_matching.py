"""Motion-matching benchmark: 10 minutes of speech, matched, on one core, beside the model-only path.

Each measurement runs in its own Python process (one core: OMP/BLAS threads = 1), so its
peak RSS (``ru_maxrss``) is its own; tracemalloc gives the peak of the generation call alone.

1. ``model``: the model-only path (``style="model"``), features included — the baseline.
2. ``matched``: the default matched path with the bundled library, features and model included.
3. ``big``: matched with a 60-minute library (the BEAT take tiled as clips via ``from_clips``).

Targets (issue 10): matched >= 300x real time and <= 400 MB; with the 60-minute library
<= 10 s and <= 1 GB for the 10 minutes. Printed as ratios to the model-only path of this run.

    .venv/bin/python bench/bench_matching.py
"""

import os

os.environ["OMP_NUM_THREADS"] = "1"  # one core, set before numpy loads its BLAS
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

SECONDS = 600.0
LIBRARY_MINUTES = 60.0


def measure(kind: str) -> dict:
    """One measurement in this process: best of 3 wall-clock times, tracemalloc peak, RSS peak."""
    import numpy as np

    from bench_runtime import SR, speech_10_min
    from ddcccae_core.motion import bvh
    from ddcccae_core.matching import library
    from ddcccae_core import matching
    from ddcccae_core.model import runtime

    samples = speech_10_min()
    model = runtime.load_model()
    lib, build_s = None, 0.0
    if kind == "model":
        style = "model"
    else:
        style = "matched"
        if kind == "big":
            take = bvh.upper_body_positions(bvh.read_bvh(ROOT / "tests" / "fixtures" / "beat_scott" / "2_scott_0_1_1.bvh"))
            copies = int(np.ceil(LIBRARY_MINUTES * 60 * 20 / len(take)))
            t0 = time.perf_counter()
            lib = library.from_clips([take] * copies, names=[f"copy {i}" for i in range(copies)])
            build_s = time.perf_counter() - t0
        else:
            lib = library.load()

    def run():
        return matching.generate(model, samples, SR, style=style, library=lib)

    times = []
    for _ in range(3 if kind != "big" else 2):
        t0 = time.perf_counter()
        out = run()
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    run()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert abs(out.shape[0] - SECONDS * 20) <= 2 and np.isfinite(out).all()
    return {"kind": kind, "seconds": min(times), "traced_mb": peak / 2**20,
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "library_minutes": (lib.seconds / 60 if lib is not None else 0.0), "build_s": build_s}


def main() -> int:
    if len(sys.argv) == 3 and sys.argv[1] == "--one":
        print(json.dumps(measure(sys.argv[2])))
        return 0
    res = {}
    for kind in ("model", "matched", "big"):
        done = subprocess.run([sys.executable, __file__, "--one", kind], capture_output=True, text=True, check=True)
        res[kind] = json.loads(done.stdout.strip().splitlines()[-1])
    m, x, b = res["model"], res["matched"], res["big"]
    print(f"10 min of speech, one core; features and model included in every row")
    print(f"| path | library | seconds | x real time | traced peak MB | process peak RSS MB |")
    print(f"|---|---|---|---|---|---|")
    for r, name in ((m, "model only"), (x, "matched"), (b, "matched")):
        lib = f"{r['library_minutes']:.1f} min" if r["library_minutes"] else "-"
        print(f"| {name} | {lib} | {r['seconds']:.3f} | {SECONDS / r['seconds']:.0f} | "
              f"{r['traced_mb']:.0f} | {r['rss_mb']:.0f} |")
    print(f"matched / model-only time: {x['seconds'] / m['seconds']:.2f}x (bundled library), "
          f"{b['seconds'] / m['seconds']:.2f}x (60-min library); 60-min library built by from_clips in {b['build_s']:.1f} s")
    ok_a = SECONDS / x["seconds"] >= 300 and x["rss_mb"] <= 400
    ok_b = b["seconds"] <= 10 and b["rss_mb"] <= 1024
    print("targets: matched >= 300x real time and <= 400 MB:", "met" if ok_a else "NOT met",
          "; 60-min library <= 10 s and <= 1 GB:", "met" if ok_b else "NOT met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
