"""Stimulus and preview rendering: the 8-sample render of earlier versions against the new
default, in one run on this machine (ratios, since the machine is shared and noisy).

Reports (issue 18):

1. One 10 s stimulus at 640×360, 20 fps, Workbench, the GENEA 2020 character, as
   ``batch.py stimuli`` renders it, at quality high (8 samples: earlier versions), standard
   (the default) and draft: the whole run (process start to verified video), the time per
   frame inside the render (from Blender's frame-written events), and the SSIM of each video
   against the high one. Target: standard <= 0.25x high's whole run, SSIM >= 0.99.
2. ``batch.py generate --preview`` (4 s of speech, 640×360) on the GENEA FBX and on the glTF
   robot: whole run and SSIM per quality.
3. Throughput of ``--jobs 1`` and ``--jobs 2`` at the default quality, and from it the time
   a 250-video study of 10 s stimuli would take on this machine with ``--jobs 2``.
   Targets: >= 1.7x throughput; <= 60 min.

    .venv/bin/python bench/bench_stimuli.py [--seconds 10] [--videos 250] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BATCH = ROOT / "addon" / "batch.py"
FIX = ROOT / "tests" / "fixtures"
QUALITIES = ("high", "standard", "draft")
RIGS = {"GENEA 2020 (FBX)": ROOT / "examples" / "genea2020_gesturer.fbx",
        "RobotExpressive (glTF)": FIX / "rigs" / "RobotExpressive.glb"}


def plan_text(seconds: float, n_segments: int, quality: str) -> str:
    segs = "".join(textwrap.dedent(f"""
        [[segments]]
        audio = "{FIX}/beat_scott/2_scott_0_1_1.wav"
        bvh = "{FIX}/beat_scott/2_scott_0_1_1.bvh"
        start_s = {5.0 + 12.0 * i}
        end_s = {5.0 + 12.0 * i + seconds}
        """) for i in range(n_segments))
    return textwrap.dedent(f"""
        [study]
        name = "bench"
        seed = 1
        with_audio = true
        [render]
        character = "{ROOT}/examples/genea2020_gesturer.fbx"
        resolution = [640, 360]
        fps = 20
        lead_in_s = 0.0
        quality = "{quality}"
        [attention]
        per_participant = 0        # no attention-check videos: one job per segment
        [[conditions]]
        name = "N"
        kind = "natural"
        """) + segs


# One job rendered as a renderer process renders it, with a timestamp per written frame.
PER_FRAME = """
import sys, time, json
sys.argv = ["batch.py"]
sys.path.insert(0, {addon!r})
import batch
batch.load_extension()
import importlib
sr = importlib.import_module("ddcccae_gestures.addon.stimuli_render")
render = importlib.import_module("ddcccae_gestures.addon.render")
job = json.loads(open({job!r}).read())
orig = render.render_preview
stamps = []
def timed(*args, **kw):
    kw["progress"] = lambda done, total: stamps.append(time.perf_counter())
    return orig(*args, **kw)
render.render_preview = timed
sr.render_job(job, {out!r}, report=lambda *_: None)
print(json.dumps({{"per_frame_s": (stamps[-1] - stamps[0]) / max(1, len(stamps) - 1), "frames": len(stamps)}}))
"""


def ssim(a: Path, b: Path) -> float:
    done = subprocess.run(["ffmpeg", "-v", "info", "-nostdin", "-i", str(a), "-i", str(b),
                           "-lavfi", "[0:v][1:v]ssim", "-f", "null", "-"], capture_output=True, text=True)
    return float(done.stderr.rsplit("All:", 1)[1].split()[0])


def timed_run(cmd: list[str], env: dict | None = None) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})})
    if done.returncode != 0:
        sys.exit(f"bench_stimuli: {' '.join(cmd[1:4])} failed:\n{done.stdout[-1500:]}{done.stderr[-1500:]}")
    return time.perf_counter() - t0


def stimuli_cmd(plan: Path, out: Path, jobs: int) -> list[str]:
    return [sys.executable, str(BATCH), "stimuli", str(plan), "--out", str(out), "--jobs", str(jobs)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="stimulus length (default 10)")
    ap.add_argument("--videos", type=int, default=250, help="study size to project (default 250)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="interleaved repeats of each measurement; medians are reported (default 1)")
    args = ap.parse_args()
    n_frames = round(args.seconds * 20)
    with tempfile.TemporaryDirectory(prefix="bench_stimuli_") as tmp:
        tmp = Path(tmp)
        # 1. One stimulus per quality, interleaved so the machine's load hits each alike.
        whole = {q: [] for q in QUALITIES}
        per_frame = {q: [] for q in QUALITIES}
        videos = {}
        for k in range(args.repeats):
            for q in QUALITIES:
                plan = tmp / f"one-{q}.toml"
                plan.write_text(plan_text(args.seconds, 1, q))
                out = tmp / f"one-{q}-{k}"
                whole[q].append(timed_run(stimuli_cmd(plan, out, 1)))
                job = json.loads((out / "jobs.json").read_text())["jobs"][0]
                videos[q] = out / job["output"]
                (tmp / "job.json").write_text(json.dumps(job))
                script = PER_FRAME.format(addon=str(ROOT / "addon"), job=str(tmp / "job.json"),
                                          out=str(tmp / f"frames-{q}-{k}"))
                done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
                lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
                if done.returncode != 0 or not lines:
                    sys.exit(f"bench_stimuli: per-frame render failed:\n{done.stderr[-2000:]}")
                per_frame[q].append(json.loads(lines[-1])["per_frame_s"])
        med = {q: statistics.median(whole[q]) for q in QUALITIES}
        print(f"one {args.seconds:g} s stimulus ({n_frames} frames, 640x360, GENEA 2020 character), "
              f"batch.py stimuli --jobs 1, median of {args.repeats}:")
        print(f"  {'quality':9} {'whole run':>10} {'vs high':>8} {'ms/frame':>9} {'SSIM vs high':>13}")
        for q in QUALITIES:
            s = 1.0 if q == "high" else ssim(videos[q], videos["high"])
            print(f"  {q:9} {med[q]:9.1f}s {med[q] / med['high']:7.2f}x "
                  f"{1000 * statistics.median(per_frame[q]):8.0f} {s:13.4f}")
        print(f"  target: standard <= 0.25x high with SSIM >= 0.99")

        # 2. Previews on both rigs, whole run of batch.py generate --preview.
        print("batch.py generate --preview (arctic_a0007.wav, 4 s, 94 frames at 640x360):")
        print(f"  {'rig':24} {'quality':9} {'whole run':>10} {'vs high':>8} {'SSIM vs high':>13}")
        for name, rig in RIGS.items():
            times, outs = {q: [] for q in QUALITIES}, {}
            for k in range(args.repeats):
                for q in QUALITIES:
                    outs[q] = tmp / f"prev-{rig.stem}-{q}.mp4"
                    times[q].append(timed_run([sys.executable, str(BATCH), "generate", "--audio",
                                               str(FIX / "speech" / "arctic_a0007.wav"), "--rig", str(rig),
                                               "--out", str(tmp / f"prev-{rig.stem}-{q}.blend"),
                                               "--preview", str(outs[q]), "--quality", q]))
            m = {q: statistics.median(times[q]) for q in QUALITIES}
            for q in QUALITIES:
                s = 1.0 if q == "high" else ssim(outs[q], outs["high"])
                print(f"  {name:24} {q:9} {m[q]:9.1f}s {m[q] / m['high']:7.2f}x {s:13.4f}")

        # 3. Throughput at the default quality: 4 stimuli with one process, then with two; with
        # the default thread policy (each renderer gets cores / --jobs threads), then with one
        # thread per job in both runs (process scaling alone).
        many = tmp / "many.toml"
        many.write_text(plan_text(args.seconds, 4, "standard"))
        t2_default = None
        for label, env in (("default threads", {}), ("1 thread per job", {"LP_NUM_THREADS": "1"})):
            t1s, t2s = [], []
            for k in range(args.repeats):
                t1s.append(timed_run(stimuli_cmd(many, tmp / f"serial{k}{len(env)}", 1), env))
                t2s.append(timed_run(stimuli_cmd(many, tmp / f"parallel{k}{len(env)}", 2), env))
            t1, t2 = statistics.median(t1s), statistics.median(t2s)
            t2_default = t2 if t2_default is None else t2_default
            print(f"4 stimuli of {args.seconds:g} s at quality standard, {label}:")
            print(f"  --jobs 1 {t1:7.1f} s   --jobs 2 {t2:7.1f} s   throughput {t1 / t2:5.2f}x (target >= 1.70)")
        t2 = t2_default
        print(f"projected {args.videos} videos of {args.seconds:g} s with --jobs 2 (default threads): "
              f"{args.videos * t2 / 4 / 60:.0f} min (target <= 60); at quality high "
              f"(same scaling, from part 1): {args.videos * t2 / 4 * med['high'] / med['standard'] / 60:.0f} min")
        print(f"load average at the end: {', '.join(f'{v:.1f}' for v in os.getloadavg())} "
              f"on {os.cpu_count()} cores (other work on the machine slows the parallel runs most)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
