"""MUSHRA-style perceptual studies: a plan (TOML) -> render jobs, blinded key, participant pages.

A study compares gesture conditions on the same speech. The plan file (see
``presets/stimuli/example.toml`` and ``docs/stimuli.md``) names the speech segments, the
conditions, the character and render settings, the participants and a seed. From it:

- :func:`plan_jobs` makes one render job per (segment, condition), plus the attention-check
  stimuli. Jobs are plain JSON-able dicts (the data contract with ``addon/batch.py
  stimuli``, documented in :data:`JOB_FIELDS`); they say *what* to render (audio range,
  motion source, overlay text, render settings, output name) and never which condition a
  video shows.
- :func:`study_key` is the key (video id -> segment, condition, attention check), written
  to a separate file that participants never see.
- the expansion (``expand.py``) gives every participant their pages (one page per segment with
  all its conditions, page and video order randomised per participant, attention checks
  inserted); :func:`hemvip_config` turns them into HEMVIP's per-participant JSON.
- :func:`shard` splits the job list for parallel machines (the union of all shards is the
  plan, each job in exactly one shard).

Everything is deterministic given the plan and its seed: video ids are HMAC-SHA256 of the
stimulus's content keyed with the seed (stable when other segments or conditions are
added), and every random choice draws from a ``random.Random`` seeded the same way. Keep the
seed private: with it, ids can be recomputed from the plan.

Times are seconds on the audio file's timeline; a segment's video shows
``[start_s - lead_in_s, end_s]`` of both speech and motion, so the character is already
moving when the rated speech starts. This module runs inside Blender (the batch renderer
expands plans there): numpy and the standard library only (numpy for :func:`job_positions`); ``soundfile`` is imported lazily
and a RIFF/WAV header reader is the fallback.
"""

from __future__ import annotations

from .expand import Study, expand, plan_jobs, study_key
from .ids import blinded_id, rng
from .jobs import job_positions, parse_shard, read_jobs, shard, video_complete
from .leakage import apply_exclusion, leakage, library_overlap
from .outputs import (
    LEGACY_QUALITY,
    check_same_quality,
    check_video_url,
    hemvip_config,
    key_csv,
    write_study,
)
from .plan import (
    ENGINES,
    FORMAT_VERSION,
    HEMVIP_MAX_VIDEOS,
    JOB_FIELDS,
    JOBS_FORMAT,
    KEY_FORMAT,
    KINDS,
    LABELS,
    Condition,
    Plan,
    Segment,
    load_plan,
    parse_plan,
)

__all__ = ["Condition", "ENGINES", "FORMAT_VERSION", "HEMVIP_MAX_VIDEOS", "JOB_FIELDS", "JOBS_FORMAT", "KEY_FORMAT", "KINDS", "LABELS", "LEGACY_QUALITY", "Plan", "Segment", "Study", "apply_exclusion", "blinded_id", "check_same_quality", "check_video_url", "expand", "hemvip_config", "job_positions", "key_csv", "leakage", "library_overlap", "load_plan", "parse_plan", "parse_shard", "plan_jobs", "read_jobs", "rng", "shard", "study_key", "video_complete", "write_study"]
