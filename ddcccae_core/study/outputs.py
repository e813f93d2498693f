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
from . import rating_page
from .expand import Study, expand
from .jobs import read_jobs
from .plan import FORMAT_VERSION, HEMVIP_MAX_VIDEOS, JOBS_FORMAT, load_plan


def hemvip_config(study: Study, participant: str, *, video_url: str = "videos/{id}.mp4") -> dict:
    """One participant's HEMVIP test configuration (``configs/<test>/<participant>.json``).

    Video pages list ``[id, url]`` per stimulus; attention checks are ``["at", url,
    expected_score]`` as HEMVIP's attention-check pages expect. ``video_url`` is formatted
    with ``id`` (e.g. a CDN prefix). HEMVIP shows at most 8 videos per page.
    """
    plan, pages = study.plan, study.pages[participant]
    out_pages = [{"type": "generic", "id": "instructions", "name": f"{plan.name}: instructions",
                  "content": plan.instructions}]
    for i, page in enumerate(pages, 1):
        if len(page["videos"]) > HEMVIP_MAX_VIDEOS:
            raise StudyError(f"{plan.source}: {len(page['videos'])} videos on a page; HEMVIP shows at "
                             f"most {HEMVIP_MAX_VIDEOS}")
        stimuli = []
        for vid in page["videos"]:
            check = study.key["stimuli"][vid]["attention_check"]
            url = video_url.format(id=vid)
            stimuli.append(["at", url, check["expected"]] if check else [vid, url])
        out_pages.append({"type": "video", "id": page["id"], "name": f"Page {i} of {len(pages)}",
                          "content": "Rate the videos shown below", "question": plan.question,
                          "stimuli": stimuli})
    out_pages.append({"type": "finish", "name": "Thank you", "content": "Thank you for your participation!",
                      "showResults": False, "writeResults": True})
    return {"testname": plan.name, "testId": plan.name, "userId": participant, "stopOnErrors": True,
            "remoteService": "/save", "pages": out_pages}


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


def _write_json(path: Path, data) -> None:
    # Atomic (files.write_text): shards of one study on several machines all write the same
    # study files into one shared folder, and no reader may see half a file.
    write_text(path, json.dumps(data, indent=2, ensure_ascii=False) + "\n")


def write_study(plan_path, out_dir, *, video_url: str = "videos/{id}.mp4", report=print, warn=None,
                before_writing=None) -> Study:
    """``python -m ddcccae_core plan``: write a study's files into ``out_dir``.

    ``jobs.json`` (render list), ``key.json`` + ``key.csv`` (keep these from participants),
    ``hemvip/<participant>.json`` and ``rating_page.html`` (offline page; the renderer puts the
    videos in ``videos/`` beside it). Participants get only ``rating_page.html`` + ``videos/``.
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
    for name in ("jobs.json", "key.json", "key.csv", "rating_page.json", "rating_page.html"):
        check_output_path(out / name, what="--out", inputs=[plan_path], create_parent=True)
    check_same_quality(out, plan.render["quality"])
    if before_writing is not None:
        before_writing()
    _write_json(out / "jobs.json", {"format": JOBS_FORMAT, "version": FORMAT_VERSION, "study": plan.name,
                                    "jobs": study.jobs})
    _write_json(out / "key.json", study.key)
    write_text(out / "key.csv", key_csv(study.key))
    for pid in study.pages:
        _write_json(out / "hemvip" / f"{pid}.json", hemvip_config(study, pid, video_url=video_url))
    page_config = rating_page.page_config(plan.name, question=plan.question, instructions=plan.instructions,
                                          with_audio=plan.with_audio, pages=study.pages, video_url=video_url)
    _write_json(out / "rating_page.json", page_config)
    rating_page.write_page(out / "rating_page.html", page_config)
    n_att = sum(1 for s in study.key["stimuli"].values() if s["attention_check"])
    n_excl = sum(1 for j in study.jobs if j["motion"].get("exclude") and j["overlay"] is None)
    report(f"wrote {out}: {len(study.jobs)} jobs ({len(plan.segments)} segments × {len(plan.conditions)} "
           f"conditions + {n_att} attention checks), key, {len(study.pages)} participant pages, rating_page.html"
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
