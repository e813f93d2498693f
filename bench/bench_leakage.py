"""Leakage in the example study: how much the matched condition replays the rated capture, and
what excluding it costs (docs/stimuli.md, "Leakage").

Targets (issue 17), on ``presets/stimuli/example.toml``:

- SM condition, both segments: frames whose nearest natural frame lies within ±10 frames of
  the same moment (``metrics.same_moment_fraction``) <= 3 %;
- the exclusion costs <= 10 % more planning and rendering time.

Measured in this run, on this machine, as ratios of the fastest of ``--repeats`` alternating
runs: planning (``load_plan`` + ``expand``) with
the leakage check against the same code with the check replaced by a no-op, and each SM
job's motion (``stimuli.job_positions``, the only part of rendering the exclusion touches:
the frames, retargeting and encoding are the same) with and without its ``motion.exclude``.
The study's whole rendering adds Blender's frames for every job (``bench_stimuli.py``: about
1 s per second of video at 640×360); with ``--blender-s`` that per-job time enters the study
ratio.

    .venv/bin/python bench/bench_leakage.py [--repeats 5] [--blender-s 12]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ddcccae_core.motion import bvh
from ddcccae_core.research import metrics
from ddcccae_core import study as stimuli  # noqa: E402

EXAMPLE = ROOT / "presets" / "stimuli" / "example.toml"


def _pair_times(a, b, repeats: int) -> tuple[float, float]:
    """Fastest of ``repeats`` runs of each of two functions, run alternately: on a machine
    shared with other work the fastest run is the one least disturbed, and alternating
    gives both the same disturbance."""
    ta, tb = [], []
    for _ in range(repeats):
        for fn, times in ((a, ta), (b, tb)):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return min(ta), min(tb)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--blender-s", type=float, default=0.0,
                    help="Blender's time per job beyond its motion (frames, import, encoding), "
                         "seconds; 0 = leave it out of the study ratio")
    args = ap.parse_args(argv)

    def plan():
        return stimuli.expand(stimuli.load_plan(EXAMPLE))

    study = plan()
    check = stimuli.leakage

    def plan_without_check():
        stimuli.leakage = lambda p: ({}, [])  # the plan as it was before the check
        try:
            plan()
        finally:
            stimuli.leakage = check

    with_check, without_check = _pair_times(plan, plan_without_check, args.repeats)

    natural = bvh.upper_body_positions(bvh.read_bvh(study.plan.segments[0].bvh), fps=20)
    print(f"{'segment':>8} {'same moment, whole library':>27} {'excluded':>9} "
          f"{'motion s, whole':>16} {'excluded':>9}")
    motion_in, motion_ex = 0.0, 0.0
    model_jobs = [j for j in study.jobs if j["motion"]["kind"] == "model"]
    for job in model_jobs:
        whole = dict(job, motion={k: v for k, v in job["motion"].items() if k != "exclude"})
        if "exclude" in job["motion"]:
            t_ex, t_in = _pair_times(lambda: stimuli.job_positions(job), lambda: stimuli.job_positions(whole),
                                     args.repeats)
        else:  # nothing excluded (style "model"): the same time either way
            t_ex = t_in = _pair_times(lambda: stimuli.job_positions(job), lambda: None, args.repeats)[0]
        motion_ex += t_ex
        motion_in += t_in
        if "exclude" not in job["motion"] or job["overlay"] is not None:
            continue
        first = round(job["audio"]["start_s"] * 20)
        seg = study.key["stimuli"][job["id"]]["segment"]
        before = metrics.same_moment_fraction(stimuli.job_positions(whole), natural, first)
        after = metrics.same_moment_fraction(stimuli.job_positions(job), natural, first)
        print(f"{seg:>8} {100 * before:>26.1f}% {100 * after:>8.1f}% {t_in:>16.3f} {t_ex:>9.3f}")
    n_jobs = len(study.jobs)
    blender = args.blender_s * n_jobs
    print(f"planning: {without_check:.3f} s without the check, {with_check:.3f} s with it "
          f"(ratio {with_check / without_check:.2f}, +{with_check - without_check:.3f} s)")
    print(f"model jobs' motion ({len(model_jobs)} jobs, attention checks included): {motion_in:.3f} s "
          f"searching the whole library, {motion_ex:.3f} s with the exclusion "
          f"(ratio {motion_ex / motion_in:.2f})")
    total_in = without_check + motion_in + blender
    total_ex = with_check + motion_ex + blender
    print(f"study, planning + model motion{f' + {args.blender_s:g} s of Blender per job × {n_jobs}' if blender else ''}: "
          f"{total_in:.3f} s -> {total_ex:.3f} s (ratio {total_ex / total_in:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
