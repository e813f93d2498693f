"""A render job's side: the motion a job plays (``(T, 45, 3)`` model space at 20 fps or the
scene's rate), shards of the job list, and whether a job's video is complete.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..common.files import read_json
from ..common.errors import StudyError
from .leakage import apply_exclusion
from .plan import FORMAT_VERSION, JOBS_FORMAT, MOTION_KINDS
from ..common.limits import MODEL_FPS


def job_positions(job: dict, *, samples=None, sr: int | None = None, fps: float = MODEL_FPS):
    """The upper-body motion of one job: ``(T, 45, 3)`` float32 joint positions relative to
    the Hips, BVH axes (Y up), the corpus's units, at ``fps``, ``T = round(duration_s · fps)``;
    frame 0 is the video's first frame (``audio.start_s``).

    Every condition comes out the same way (natural motion too goes through positions), so
    the renderer drives the character through the same retargeting for all of them.
    ``samples``/``sr``: the job's whole audio file, mono float32 (inside Blender, read with
    ``aud``); if omitted, model jobs read it with :func:`audio.load_audio` (needs soundfile).
    """
    from ..model import runtime
    from ..motion import bvh

    motion, n = job["motion"], int(round(job["duration_s"] * fps))
    kind = motion.get("kind")
    if kind == "bvh":
        pos = bvh.upper_body_positions(bvh.read_bvh(motion["bvh"]), fps=fps)
        out = pos[int(round(motion["start_s"] * fps)):][:n]
    elif kind == "mean_pose":
        if "model" in motion:
            mean = runtime.load_model(motion["model"]).motion_norm.mean
        else:
            mean = bvh.upper_body_positions(bvh.read_bvh(motion["bvh"]), fps=fps).mean(axis=0)
        out = np.repeat(np.asarray(mean, np.float32).reshape(1, -1, 3), n, axis=0)
    elif kind == "model":
        if samples is None:
            from ..speech.audio import load_audio

            samples, sr = load_audio(job["audio"]["path"])
        model = runtime.load_model(motion["model"])
        start, end = job["audio"]["start_s"], job["audio"]["end_s"]
        lo = max(0.0, start - motion.get("context_s", 0.0))  # context: no edge effects at the cut
        hi = min(len(samples) / sr, end + motion.get("context_s", 0.0))
        from .. import matching

        options = matching.MatchOptions(rest=bool(motion.get("rest", True)),
                                        pause_seconds=float(motion.get("pause_seconds", 0.7)))
        lib = motion.get("library") or None
        if motion.get("exclude") and motion.get("style") == "matched":
            from ..matching import library as library_module

            lib = apply_exclusion(library_module.load(lib), motion["exclude"], f"job {job.get('id')}")
        pos = matching.generate(model, np.asarray(samples[int(round(lo * sr)):int(round(hi * sr))]), sr,
                                style=motion.get("style", "model"), library=lib, options=options)
        if fps != runtime.FPS:
            pos = bvh.resample_positions(pos, runtime.FPS, fps)
        out = pos[int(round((start - lo) * fps)):][:n]
    else:
        raise StudyError(f"job {job.get('id')}: unknown motion kind {kind!r} (one of {', '.join(MOTION_KINDS)})")
    if len(out) == 0:
        raise StudyError(f"job {job.get('id')}: the motion source has no frames in the job's range")
    if len(out) < n:  # the last frame or two lost to rounding at a file's end
        out = np.concatenate([out, np.repeat(out[-1:], n - len(out), axis=0)])
    return np.ascontiguousarray(out, dtype=np.float32)


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` (1 <= I <= N, e.g. ``$SLURM_ARRAY_TASK_ID/4`` with ``--array=1-4``) -> (I, N)."""
    try:
        i, n = (int(v) for v in str(text).split("/"))
    except ValueError:
        raise StudyError(f"--shard must be I/N with integers, e.g. 2/4, got {text!r}") from None
    if n < 1 or not 1 <= i <= n:
        raise StudyError(f"--shard {text}: need 1 <= I <= N")
    return i, n


def video_complete(job: dict, out_dir, path=None) -> bool:
    """Whether ``job``'s video (``out_dir / job['output']``, or ``path``) is a whole render:
    :func:`video.is_complete` with the job's planned length (its whole frames at the plan's
    rate, seconds), streams and rate. The one check of the renderer, of resume (a video
    that passes is not rendered again) and of ``batch.py stimuli --status``."""
    from . import video  # ffprobe; here, so that planning needs no ffmpeg

    fps = job["render"]["fps"]
    return video.is_complete(Path(path) if path is not None else Path(out_dir) / job["output"],
                             duration_s=round(job["duration_s"] * fps) / fps,
                             with_audio=job["with_audio"], fps=fps)


def shard(jobs: list[dict], i: int, n: int) -> list[dict]:
    """Shard ``i`` of ``n`` (1-based): every n-th job starting at job i, so shards get similar
    mixes of segments; the union of shards 1..n is ``jobs``, each job in exactly one."""
    if n < 1 or not 1 <= i <= n:
        raise StudyError(f"shard {i}/{n}: need 1 <= i <= n")
    return jobs[i - 1::n]


def read_jobs(path) -> list[dict]:
    """The job list of a ``jobs.json`` written by :func:`write_study`."""
    path = Path(path)
    data = read_json(path, "job list", StudyError)
    if not isinstance(data, dict) or data.get("format") != JOBS_FORMAT or not isinstance(data.get("jobs"), list):
        raise StudyError(f"{path}: not a stimulus job list (format {JOBS_FORMAT!r} expected)")
    if data.get("version") != FORMAT_VERSION:
        raise StudyError(f"{path}: job list version {data.get('version')!r} is not supported")
    return data["jobs"]
