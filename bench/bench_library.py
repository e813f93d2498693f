"""Motion-library build speed and memory: a 60-minute library from the BEAT take, tiled.

The job (issue 10): a 60-minute library builds in <= 30 s within <= 1 GB. The BEAT take
(64 s, 957 frames at 15 fps) tiled 56 times is 59.5 min of capture (3570 s, 71400 frames at
20 fps); with --mirror the library holds twice that. Built three ways, each in a fresh process
so that its peak RSS is its own:

* ``from_clips``: 56 copies of the take's 20-fps positions (what the Blender "from actions"
  builder hands over), + mirror, + save.
* ``build folder``: ``library.build`` of a folder of 56 copies of the BVH file, + mirror, + save.
* ``build tiled``: ``library.build`` of one BVH file holding the 56 copies end to end.

Times are wall clock (the target's measure) with the process's CPU time beside them: on a
shared machine the wall clock includes waiting for a core.

Baseline, in the same run: plain ``bvh.read_bvh`` + ``bvh.forward_kinematics`` of the same
56 files (the work any BVH-based builder must do), so the ratio says what the library adds.

    .venv/bin/python bench/bench_library.py          (or: python3 build.py bench library)
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, before numpy loads its BLAS

import json  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

BEAT = ROOT / "tests" / "fixtures" / "beat_scott" / "2_scott_0_1_1.bvh"
COPIES = 56
TARGET_SECONDS = 30.0
TARGET_MB = 1024.0


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def job(name: str, work: Path) -> dict:
    """One measurement, run in its own process: wall time and peak RSS of the job alone."""
    import numpy as np

    from ddcccae_core.motion import bvh
    from ddcccae_core.matching import library

    folder, tiled, out = work / "copies", work / "tiled" / "tiled.bvh", work / f"{name}.npz"
    rss0 = _peak_mb()
    t0, c0 = time.perf_counter(), time.process_time()
    if name == "parse_fk":
        frames = 0
        for path in sorted(folder.glob("*.bvh")):
            frames += len(bvh.forward_kinematics(bvh.read_bvh(path)))
        result = {"source_frames": frames}
    elif name == "from_clips":
        clip = bvh.upper_body_positions(bvh.read_bvh(BEAT))
        t0, c0 = time.perf_counter(), time.process_time()  # the library's own work, not the one parse
        lib = library.from_clips([clip] * COPIES, names=[f"copy{i}" for i in range(COPIES)], mirror=True)
        library.save(lib, out)
        result = {"frames": lib.n_frames}
    elif name in ("build_folder", "build_tiled"):
        lib = library.build([folder if name == "build_folder" else tiled], mirror=True)
        library.save(lib, out)
        result = {"frames": lib.n_frames}
    elif name == "load":
        lib = library.load(work / "from_clips.npz")
        result = {"frames": lib.n_frames, "checksum": float(np.asarray(lib.positions[::997]).sum())}
    else:
        raise SystemExit(f"unknown job {name}")
    result.update(seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0,
                  peak_mb=_peak_mb(), start_mb=rss0)
    return result


def _run(name: str, work: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--job", name, str(work)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _prepare(work: Path) -> None:
    (work / "copies").mkdir()
    for i in range(COPIES):
        shutil.copy(BEAT, work / "copies" / f"take_{i:02d}.bvh")
    text = BEAT.read_text()
    head, motion = text.split("Frames:", 1)
    rows = motion.split("\n", 2)[2].strip("\n")  # after "Frames: N" and "Frame Time: ..."
    frame_time = motion.split("\n", 2)[1]
    (work / "tiled").mkdir()
    with open(work / "tiled" / "tiled.bvh", "w") as fh:
        fh.write(head + f"Frames: {957 * COPIES}\n{frame_time}\n")
        for _ in range(COPIES):
            fh.write(rows + "\n")


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="bench_library_") as tmp:
        work = Path(tmp)
        _prepare(work)
        runs = {name: _run(name, work) for name in ("parse_fk", "from_clips", "build_folder",
                                                    "build_tiled", "load")}
    base = runs["parse_fk"]["seconds"]
    minutes = runs["from_clips"]["frames"] / 2 / 20 / 60
    print(f"library: the BEAT take tiled {COPIES}x = {minutes:.1f} min of capture "
          f"(+ mirror: {runs['from_clips']['frames']} frames at 20 fps), one core, each in its own process")
    print(f"  baseline: read_bvh + forward_kinematics of the {COPIES} files: {base:.2f} s "
          f"(CPU {runs['parse_fk']['cpu_seconds']:.2f} s), peak RSS {runs['parse_fk']['peak_mb']:.0f} MB")
    ok = True
    for name, label in (("from_clips", "from_clips (56 clips) + save"),
                        ("build_folder", "build(folder of 56 BVH) + save"),
                        ("build_tiled", "build(one tiled BVH) + save")):
        r = runs[name]
        good = r["seconds"] <= TARGET_SECONDS and r["peak_mb"] <= TARGET_MB
        ok &= good
        print(f"  {label}: {r['seconds']:.2f} s (CPU {r['cpu_seconds']:.2f} s; {r['seconds'] / base:.2f}x the baseline), "
              f"peak RSS {r['peak_mb']:.0f} MB  {'PASS' if good else 'FAIL'} "
              f"(<= {TARGET_SECONDS:.0f} s, <= {TARGET_MB:.0f} MB)")
    r = runs["load"]
    print(f"  load of the 60-min library: {r['seconds']:.3f} s, peak RSS {r['peak_mb']:.0f} MB")
    print(f"  {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--job":
        print(json.dumps(job(sys.argv[2], Path(sys.argv[3]))))
        sys.exit(0)
    sys.exit(main())
