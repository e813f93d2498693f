"""The offline rating page: one self-contained HTML file for a MUSHRA-style video test.

:func:`page_config` turns a study's participant pages (plain data: names and blinded ids,
from :mod:`ddcccae_core.study`, which this module never imports) into the page's
configuration; :func:`write_page` embeds it into ``data/rating_page.html`` and writes the
result. The page needs no network and no server: open it from a folder holding
``videos/<id>.mp4`` (opened as ``file://``; tested in headless Chromium).

What the participant sees: a participant selector, then one page per segment with every
video of that page side by side; under each video a 0-100 slider labelled Bad / Poor /
Fair / Good / Excellent (20-point bands, as in GENEA 2020). A slider stays locked until its
video has been **played to the end** (the ``ended`` event; there are no seek controls), so
every rating is of a whole stimulus; "Next" unlocks when every slider on the page has been
moved. Progress is kept in the browser's local storage after each page, so a reload
resumes at the next page. At the end the page downloads ``ratings_<study>_<participant>.json``:

    {"format": "ddcccae-ratings", "version": 1, "study", "participant", "started", "finished",
     "user_agent", "trials": [{"page": "page-01",
                               "stimuli": [{"video": id, "score": 0-100, "plays", "ended"}]}]}

which :mod:`ddcccae_core.research.ratings` reads. The page config carries only blinded ids: which
videos are attention checks and which condition each shows stays in the key.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..common.errors import StudyError
from ..common.files import write_text
from .. import DATA_DIR


PAGE_FORMAT = "ddcccae-rating-page"
LABELS = ("Bad", "Poor", "Fair", "Good", "Excellent")  # 20-point bands from 0 to 100, as in GENEA 2020
TEMPLATE = DATA_DIR / "rating_page.html"
_PLACEHOLDER = "__STUDY_CONFIG__"


def page_config(study: str, *, question: str, instructions: str, with_audio: bool,
                pages: dict[str, list[dict]], video_url: str = "videos/{id}.mp4") -> dict:
    """The page's configuration: participants -> pages -> ``{"id", "src"}`` videos.

    study: the study's name; pages: participant id -> ``[{"id": "page-01", "videos": [ids]}]``
    in viewing order (:attr:`stimuli.Study.pages`); video_url: formatted with ``id``.
    """
    return {
        "format": PAGE_FORMAT, "version": 1, "study": study, "question": question,
        "instructions": instructions, "with_audio": with_audio, "labels": list(LABELS),
        "participants": {
            pid: [{"id": page["id"], "videos": [{"id": v, "src": video_url.format(id=v)} for v in page["videos"]]}
                  for page in pages_]
            for pid, pages_ in pages.items()
        },
    }


def render_page(config: dict) -> str:
    """The HTML text with ``config`` embedded (``</`` escaped so no value can end the script)."""
    if not isinstance(config, dict) or config.get("format") != PAGE_FORMAT:
        raise StudyError(f"not a rating-page configuration (format {PAGE_FORMAT!r} expected)")
    if not config.get("participants"):
        raise StudyError("rating-page configuration has no participants")
    template = TEMPLATE.read_text(encoding="utf-8")
    payload = json.dumps(config, ensure_ascii=False).replace("</", "<\\/")
    return template.replace(_PLACEHOLDER, payload, 1)


def write_page(path, config: dict) -> Path:
    """Write the self-contained page to ``path`` (UTF-8); returns the path."""
    return write_text(path, render_page(config))
