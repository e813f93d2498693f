"""The study folder written: ``jobs.json``, the key (JSON and CSV, kept apart from what
participants see), HEMVIP's per-participant configurations and the rating page. Every
file is checked before any is written and written atomically.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from ..common.errors import StudyError
from ..common.files import check_output_dir, check_output_path, write_text
from . import hemvip, rating_page
from .expand import Study, expand
from .jobs import read_jobs
from .plan import FORMAT_VERSION, JOBS_FORMAT, load_plan


def hemvip_config(study: Study, participant: str, urls: dict, settings: hemvip.Settings | None = None) -> dict:
    """One participant's HEMVIP test configuration: :func:`hemvip.config` (``urls``: id -> Vimeo
    link; ``settings``: the plan's ``[hemvip]`` table unless given)."""
    return hemvip.config(study, participant, urls, settings or study.plan.hemvip)


def check_video_url(video_url: str) -> None:
    """A page video URL template must contain ``{id}`` and nothing else to fill in."""
    try:
        ok = "{id}" in video_url and video_url.format(id="x") != video_url.format(id="y")
    except (KeyError, IndexError, ValueError):
        ok = False
    if not ok:
        raise StudyError(f"video URL {video_url!r} must contain {{id}} and no other {{...}} fields, "
                         "e.g. videos/{id}.mp4")


def key_csv(key: dict) -> str:
    """The key as CSV: ``id, segment, audio, start_s, end_s, condition, attention_expected``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "segment", "audio", "start_s", "end_s", "condition", "attention_expected"])
    for vid, s in key["stimuli"].items():
        check = s["attention_check"]
        w.writerow([vid, s["segment"], s["audio"], f"{s['start_s']:g}", f"{s['end_s']:g}", s["condition"],
                    "" if check is None else check["expected"]])
    return buf.getvalue()


#: The files ``plan`` writes into a study folder (besides ``hemvip/*.json``), and the folders
#: the study's own files live in: no other command writes over them.
STUDY_FILES = ("jobs.json", "key.json", "key.csv", "rating_page.json", "rating_page.html")
STUDY_FOLDERS = ("hemvip", "videos", "slurm", ".partial")


def check_not_a_study_file(path, study_dir, what: str = "--out") -> None:
    """StudyError when ``path`` is one of the study folder's own files (:data:`STUDY_FILES`, or
    anything in its :data:`STUDY_FOLDERS`): ``video-map STUDY --out STUDY/key.csv`` would
    overwrite the key with a link template."""
    path, study_dir = Path(path).resolve(), Path(study_dir).resolve()
    try:
        rel = path.relative_to(study_dir)
    except ValueError:
        return
    if rel.parts and (str(rel) in STUDY_FILES or rel.parts[0] in STUDY_FOLDERS):
        raise StudyError(f"{what} {path}: that is the study's own {rel} (written by plan or stimuli); "
                         "give the link map another name, e.g. STUDY/video_urls.csv")


def _write_json(path: Path, data) -> None:
    # Atomic (files.write_text): shards of one study on several machines all write the same
    # study files into one shared folder, and no reader may see half a file.
    write_text(path, json.dumps(data, indent=2, ensure_ascii=False) + "\n")


def write_study(plan_path, out_dir, *, video_url: str = "videos/{id}.mp4", video_urls=None, report=print,
                warn=None, before_writing=None) -> Study:
    """``python -m ddcccae_core plan``: write a study's files into ``out_dir``.

    ``jobs.json`` (render list), ``key.json`` + ``key.csv`` (keep these from participants),
    ``hemvip/<participant>.json`` and ``rating_page.html`` (offline page; the renderer puts the
    videos in ``videos/`` beside it). Participants get only ``rating_page.html`` + ``videos/``.
    The HEMVIP configs are written once the videos have links: ``video_urls`` (a CSV map, see
    :func:`hemvip.read_video_map`; default the plan's ``[hemvip] video_urls``).
    warn(line): each leakage warning (default: printed to stderr), before anything is written.
    before_writing(): called once the study is planned and its paths checked, before the first
    file is written; what it raises stops the run with nothing written (batch.py's import check).
    """
    check_video_url(video_url)
    plan = load_plan(plan_path)
    study = expand(plan)
    for line in study.warnings:
        (warn or _stderr)(line)
    out = check_output_dir(out_dir)
    check_output_dir(out / "hemvip", what="--out")
    map_path = video_urls or plan.hemvip.video_urls
    seen = [v for pages in study.pages.values() for page in pages for v in page["videos"]]
    urls = hemvip.read_video_map(map_path, study.key["stimuli"], flavour=plan.hemvip.flavour,
                                 required=seen) if map_path else None
    configs = {pid: hemvip_config(study, pid, urls) for pid in study.pages} if urls else {}
    for name in STUDY_FILES:
        check_output_path(out / name, what="--out", inputs=[plan_path], create_parent=True)
    check_same_quality(out, plan.render["quality"])
    if before_writing is not None:
        before_writing()
    _write_json(out / "jobs.json", {"format": JOBS_FORMAT, "version": FORMAT_VERSION, "study": plan.name,
                                    "jobs": study.jobs})
    _write_json(out / "key.json", study.key)
    for pid, cfg in configs.items():
        _write_json(out / "hemvip" / f"{pid}.json", cfg)
    write_text(out / "key.csv", key_csv(study.key))
    page_config = rating_page.page_config(plan.name, question=plan.question, instructions=plan.instructions,
                                          with_audio=plan.with_audio, pages=study.pages, video_url=video_url)
    _write_json(out / "rating_page.json", page_config)
    rating_page.write_page(out / "rating_page.html", page_config)
    n_att = sum(1 for s in study.key["stimuli"].values() if s["attention_check"])
    n_excl = sum(1 for j in study.jobs if j["motion"].get("exclude") and j["overlay"] is None)
    report(f"wrote {out}: {len(study.jobs)} jobs ({len(plan.segments)} segments × {len(plan.conditions)} "
           f"conditions + {n_att} attention checks), key, {len(study.pages)} participant pages, rating_page.html"
           + (f", HEMVIP {plan.hemvip.flavour} configs" if configs else
              "; no HEMVIP configs until the videos have links (--video-urls MAP.csv, docs/stimuli.md)")
           + (f"; {n_excl} matched stimuli search their library without the segment's own capture "
              "(key: leakage)" if n_excl else ""))
    return study


def _stderr(line: str) -> None:
    import sys

    print(line, file=sys.stderr)


#: The quality of a study whose jobs.json predates the setting: Blender's default 8 samples.
LEGACY_QUALITY = "high"


def check_same_quality(out_dir, quality: str) -> None:
    """Refuse to (re)write a study folder whose ``jobs.json`` records another render quality
    than ``quality``: every stimulus of one study must look alike, and a resumed or sharded
    run renders only the videos still missing. StudyError naming both; nothing if the folder
    holds no readable job list yet."""
    path = Path(out_dir) / "jobs.json"
    if not path.is_file():
        return
    try:
        jobs = read_jobs(path)
    except StudyError:
        return  # not a job list of ours: write_study's own checks and overwrite apply
    before = {str(j.get("render", {}).get("quality", LEGACY_QUALITY)) for j in jobs if isinstance(j, dict)}
    if before and before != {quality}:
        old = ", ".join(sorted(before))
        raise StudyError(f"{path}: this study was started with render quality {old!r}, the plan now says "
                         f"{quality!r}; set [render] quality = \"{old}\" to resume it, or use a new --out folder")
