"""HEMVIP (github: genea-workshop/hemvip): the test configurations it plays and the results it saves.

HEMVIP is a webMUSHRA-based page with a FastAPI back end (``main.py``) and MongoDB. It is
used in three forms, the ``flavour`` of the ``[hemvip]`` plan table: ``master`` (the HEMVIP
release), ``genea2022`` and ``genea2023`` (the branches the GENEA challenges ran). They read
the same configuration keys but mark attention checks differently (docs/stimuli.md, "Running a
study on HEMVIP", cites the lines):

- ``master``: a check is the stimulus ``["at", url, expected_score]``; the page posts a miss
  by more than 3 to ``remoteFailService`` and the back end marks the participant FAILED on the
  second such post. The saved session says only ``"at"``: the expected score is found again
  from the page id, which carries the config's participant (:func:`page_id`), and the key.
- ``genea2022``: a check's stimulus id contains ``attn_check_<score>``; the page counts misses
  and posts to ``remoteFailService`` after the second (the back end marks FAILED at once).
- ``genea2023``: a check's stimulus id contains ``_att_<label>``, the label one of the rating
  bands (``excellent`` ... ``bad``); the page posts after the third miss; Next stays disabled
  until every video of the page has played.

All three embed every stimulus through the Vimeo player (``VideoVisualizer.js``), so every
flavour needs Vimeo links: the videos are uploaded, and a map (CSV ``id,file,url``,
:func:`read_video_map`) gives each stimulus id its link.

What HEMVIP saves (:func:`sessions_of`): the session object posted by its finish page
(``testId``, ``userId`` — both replaced by HEMVIP with the Prolific ids — ``participant`` =
the questionnaire ``{"name": [...], "response": [...]}``, ``trials`` with ``responses`` of
``{"stimulus", "score"}``, scores as strings), either one posted form field ``sessionJSON=...``
or the database export of ``tools/export_data.py`` (``output.json``: a list of those sessions
with ``_id``).

Standard library only (this module is imported by :mod:`~.stimuli`, which runs inside Blender).
"""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote_plus, urlsplit

from ..common.errors import StudyError
from ..common.files import parse_json, write_text

FLAVOURS = ("master", "genea2022", "genea2023")
DEFAULT_FLAVOUR = "master"
MAX_VIDEOS = 8  # VideoPage.js checkNumConditions: more than 8 stimuli on a page is an error
#: The top-level keys HEMVIP's front end reads from a config (``config.<key>`` in startup.js,
#: DataSender.js, VideoPage.js, PageManager.js; the same on all three branches).
CONFIG_KEYS = ("testname", "testId", "userId", "stopOnErrors", "showButtonPreviousPage", "language",
               "remoteService", "remoteFailService", "pages")
#: HEMVIP's back-end routes (main.py) that the configs point at.
SAVE_ROUTE, FAIL_ROUTE = "/save", "/fail"
PAGE_SEPARATOR = ":"  # in page ids "<participant>:<page>"; participant prefixes cannot contain it
#: genea2023's bands (VideoPage.js postCheck): label -> the scores HEMVIP accepts (open interval).
GENEA2023_BANDS = {"bad": (-1, 23), "poor": (17, 43), "fair": (37, 63), "good": (57, 83), "excellent": (77, 101)}
_BAND_OF = ("bad", "poor", "fair", "good", "excellent")  # score // 20 (100 -> excellent)
_SETTING_KEYS = {"flavour", "base_url", "video_urls"}
#: The hosts of Vimeo links (@vimeo/player's ``isVimeoUrl`` takes these and refuses the rest).
VIMEO_HOSTS = ("vimeo.com", "www.vimeo.com", "player.vimeo.com")
#: Longest link or base URL accepted (browsers and servers cut near 2,000-8,000 characters).
MAX_URL_LENGTH = 2048
#: What no link may hold: quotes, angle brackets, backslash, backtick, whitespace, control
#: characters (they end an HTML attribute or a JavaScript string, or split a header).
_UNSAFE = re.compile(r"[\"'<>\\`\s\x00-\x1f\x7f]")
_HOST_LABEL = re.compile(r"^(?!-)[a-z0-9-]{1,63}(?<!-)$")
_PATH_SEGMENT = re.compile(r"^[A-Za-z0-9._~-]+$")
#: A Vimeo video's path: vimeo.com/<number>[/<private hash>] (also under channels/, groups/,
#: showcase/, album/ ...), player.vimeo.com/video/<number>: word segments, one of them a number.
_VIMEO_SEGMENT = re.compile(r"^[A-Za-z0-9_-]+$")
_GENEA2022_CHECK = re.compile(r"^(?P<id>.+)_attn_check_(?P<score>[0-9]+)$")
_GENEA2023_CHECK = re.compile(r"^(?P<id>.+)_att_(?P<label>[a-z]+)$")


@dataclass(frozen=True)
class Settings:
    """The ``[hemvip]`` table of a plan."""

    flavour: str = DEFAULT_FLAVOUR
    base_url: str = ""  # where HEMVIP's main.py is served, e.g. https://study.example.org ('' = same host)
    video_urls: Path | None = None  # the id -> URL map (CSV), absolute


def check_flavour(value, where: str = "[hemvip] flavour") -> str:
    if value not in FLAVOURS:
        raise StudyError(f"{where} must be one of {', '.join(FLAVOURS)}, got {value!r}")
    return value


def check_https_url(url, where: str, *, port: bool = False, query: bool = False) -> str:
    """``url`` if it is a plain https address, parsed (:func:`urllib.parse.urlsplit`), not
    pattern-matched: the scheme ``https``; an authority that is a host name (or dotted IPv4)
    and nothing else: no user info (``vimeo.com@evil.example`` goes to evil.example), a port
    only where ``port`` allows one; a path of plain segments; a query only where ``query``
    allows one, never a fragment; no quotes, angle brackets, backslashes, spaces or control
    characters anywhere; ASCII (a host in punycode); at most :data:`MAX_URL_LENGTH`
    characters. StudyError naming ``where`` and what is wrong otherwise. The one check of every address HEMVIP is given (``plan
    --video-urls``, ``[hemvip] base_url``, the links ``video-map`` keeps)."""
    if not isinstance(url, str):
        raise StudyError(f"{where}: an address must be text, got {type(url).__name__}")
    shown = repr(url if len(url) <= 80 else url[:60] + "…")
    if len(url) > MAX_URL_LENGTH:
        raise StudyError(f"{where}: {shown} is {len(url)} characters long, more than {MAX_URL_LENGTH}")
    bad = _UNSAFE.search(url)
    if bad:
        raise StudyError(f"{where}: {shown} holds {bad.group()!r}: quotes, <, >, backslashes, backticks, spaces "
                         "and control characters are refused in an address (docs/stimuli.md)")
    if not url.isascii():
        raise StudyError(f"{where}: {shown} is not ASCII (write the host in punycode)")
    parts = urlsplit(url)
    if parts.scheme != "https":
        raise StudyError(f"{where}: {shown} is not an https:// address (http, other schemes and relative "
                         "addresses are refused: the page and its ratings travel over https only)")
    if "@" in parts.netloc:
        raise StudyError(f"{where}: {shown} has user info before an '@' in its host part: a browser would "
                         f"go to {parts.netloc.rsplit('@', 1)[1]!r}; give the host alone")
    host = parts.hostname or ""
    try:
        number = parts.port
    except ValueError:
        raise StudyError(f"{where}: {shown} has a port that is not a number from 1 to 65535") from None
    if not host or not all(_HOST_LABEL.match(label) for label in host.split(".")):
        raise StudyError(f"{where}: {shown} has no valid host name (letters, digits, '-' and '.')")
    if parts.netloc.lower() not in (host, f"{host}:{number}"):
        raise StudyError(f"{where}: {shown}: only a host{' and a port' if port else ''} may stand between "
                         "'https://' and the path")
    if number is not None and (not port or number == 0):
        raise StudyError(f"{where}: {shown} names a port" + (" (1-65535)" if port else
                         "; this address takes none (give the address without ':port')"))
    segments = parts.path.split("/")[1:] if parts.path else []
    if any(seg in (".", "..") or (seg and not _PATH_SEGMENT.match(seg)) for seg in segments):
        raise StudyError(f"{where}: {shown}: a path segment holds characters other than letters, digits and "
                         "'._~-' (or is '.' / '..')")
    if parts.fragment or url.endswith("#"):
        raise StudyError(f"{where}: {shown} has a '#' fragment")
    if (parts.query or url.endswith("?")) and not query:
        raise StudyError(f"{where}: {shown} has a '?' query; this address takes none")
    if parts.query and not all(re.fullmatch(r"[A-Za-z0-9._~-]+(=[A-Za-z0-9._~%-]*)?", kv)
                               for kv in parts.query.split("&")):
        raise StudyError(f"{where}: {shown}: the query must be name=value pairs of letters, digits and '._~-' "
                         "(%-escapes in values)")
    return url


def check_base_url(value, where: str = "[hemvip] base_url") -> str:
    """The address HEMVIP's back end is served at ('' = the page's own host): an https address
    with a host, optionally a port and a path (:func:`check_https_url`); the configs post the
    ratings to ``<base_url>/save``."""
    if isinstance(value, str) and value == "":
        return value
    return check_https_url(value, where, port=True).rstrip("/")


def parse_settings(table, *, base: Path, source: str) -> Settings:
    """Check a plan's ``[hemvip]`` table (``{}`` if absent); ``video_urls`` resolves against ``base``."""
    if not isinstance(table, dict):
        raise StudyError(f"{source}: [hemvip]: expected a table, got {type(table).__name__}")
    unknown = sorted(set(table) - _SETTING_KEYS)
    if unknown:
        raise StudyError(f"{source}: [hemvip]: unknown key {unknown[0]!r} (known: {', '.join(sorted(_SETTING_KEYS))})")
    flavour = check_flavour(table.get("flavour", DEFAULT_FLAVOUR), f"{source}: [hemvip] flavour")
    base_url = check_base_url(table.get("base_url", ""), f"{source}: [hemvip] base_url")
    urls = table.get("video_urls")
    if urls is not None and (not isinstance(urls, str) or not urls):
        raise StudyError(f"{source}: [hemvip] video_urls must be the path of a CSV map (id,file,url), got {urls!r}")
    return Settings(flavour=flavour, base_url=base_url, video_urls=(base / urls).resolve() if urls else None)


# ----------------------------------------------------------------------------- attention checks


def band(score: float) -> str:
    """genea2023's label for an expected score: the 20-point band it lies in (100: excellent)."""
    return _BAND_OF[min(int(score) // 20, 4)]


def check_name(flavour: str, vid: str, expected: float) -> str:
    """The stimulus name a check gets in ``flavour``'s config (and so in its saved sessions)."""
    if flavour == "master":
        return "at"
    if flavour == "genea2022":
        return f"{vid}_attn_check_{int(round(expected))}"
    return f"{vid}_att_{band(expected)}"


def parse_check_name(flavour: str, name: str) -> str | None:
    """The blinded id inside a check's stimulus name (``None`` for master's ``"at"`` and for
    names that are no check in ``flavour``)."""
    pattern = {"genea2022": _GENEA2022_CHECK, "genea2023": _GENEA2023_CHECK}.get(flavour)
    m = pattern.match(name) if pattern else None
    return m["id"] if m else None


def _marks_check(flavour: str, vid: str) -> bool:
    """Whether HEMVIP would take a plain stimulus id for a check (genea2022 searches any id for
    'attn', genea2023 for '_att_'; master compares with 'at')."""
    return {"master": vid == "at", "genea2022": "attn" in vid, "genea2023": "_att_" in vid}[flavour]


# ----------------------------------------------------------------------------- links


def check_url(url: str, flavour: str, where: str) -> str:
    """A stimulus's link: an https Vimeo video address (:func:`check_https_url`: no port, a
    query allowed as Vimeo's embed options, hosts :data:`VIMEO_HOSTS`) whose path is word
    segments with the video's number among them. HEMVIP hands it to ``new Vimeo.Player(el,
    {url})`` (VideoVisualizer.js), which asks Vimeo's oEmbed for the player to embed."""
    check_https_url(url, where, query=True)
    host = urlsplit(url).hostname
    segments = [seg for seg in urlsplit(url).path.split("/") if seg]
    if host not in VIMEO_HOSTS:
        raise StudyError(f"{where}: {url!r} is not a Vimeo link; HEMVIP ({flavour}) plays every video through "
                         "the Vimeo player (VideoVisualizer.js), which refuses other addresses: upload the videos "
                         "to Vimeo and map each id to its vimeo.com link")
    if not segments or not all(_VIMEO_SEGMENT.match(seg) for seg in segments) \
            or not any(seg.isdigit() for seg in segments):
        raise StudyError(f"{where}: {url!r} is not the address of a Vimeo video (vimeo.com/<number>, "
                         "player.vimeo.com/video/<number>)")
    return url


def _map_rows(path: Path, what: str = "video link map") -> tuple[list, list]:
    """(header, [(line, row dict)]) of a link map CSV; StudyError naming the file (and line)
    for a file that cannot be read or parsed (a field over :data:`MAX_URL_LENGTH` x 4 too)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise StudyError(f"{path}: no such {what} (CSV id,file,url)") from None
    except IsADirectoryError:
        raise StudyError(f"{path} is a folder; expected a {what} (CSV id,file,url)") from None
    except (OSError, UnicodeDecodeError) as err:
        raise StudyError(f"{path}: cannot read the {what} ({err})") from None
    reader = csv.DictReader(io.StringIO(text))
    limit = csv.field_size_limit()
    csv.field_size_limit(4 * MAX_URL_LENGTH)  # an id, a file name or a link: far below it
    try:
        header = reader.fieldnames
        rows = [(reader.line_num, row) for row in reader]
    except csv.Error as err:
        raise StudyError(f"{path}: after line {reader.line_num}: not a {what} row ({err}; a field holds at most "
                         f"{4 * MAX_URL_LENGTH} characters)") from None
    finally:
        csv.field_size_limit(limit)
    if not header or not {"id", "url"} <= set(header):
        raise StudyError(f"{path}: a {what} needs the columns id and url (header id,file,url), got {header!r}")
    return header, rows


def _map_urls(path: Path, ids, flavour: str) -> dict:
    """``{id: url}`` of every row of a link map (url '' where none is filled in), each link
    checked (:func:`check_url`), each id one of ``ids`` and listed once."""
    _header, rows = _map_rows(path)
    known, urls = set(ids), {}
    for n, row in rows:
        vid, url = (row.get("id") or "").strip(), (row.get("url") or "").strip()
        where = f"{path}: line {n}"
        if vid not in known:
            raise StudyError(f"{where}: id {vid!r} is not a stimulus of this study (a map of another study?)")
        if vid in urls:
            raise StudyError(f"{where}: id {vid!r} is listed twice")
        urls[vid] = check_url(url, flavour, f"{where}, id {vid}") if url else ""
    return urls


def read_video_map(path, ids, *, flavour: str, required=None) -> dict:
    """``{stimulus id: URL}`` from a CSV with columns ``id`` and ``url`` (``file`` optional, as
    :func:`map_template` writes). ``ids``: the study's stimulus ids; every id of ``required``
    (default all of them: those the participants see) must have one Vimeo link. An id the
    study does not have, an id listed twice or a link :func:`check_url` refuses is an error
    naming the row."""
    path = Path(path)
    ids = list(ids)
    urls = _map_urls(path, ids, flavour)
    missing = [v for v in dict.fromkeys(ids if required is None else required) if not urls.get(v)]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise StudyError(f"{path}: no link for stimulus {missing[0]}{more}; every video the participants see "
                         "needs its URL")
    return urls


def map_template(jobs: list[dict], out_dir, urls: dict | None = None) -> tuple[str, int]:
    """The CSV ``id,file,url`` of every job whose video exists in ``out_dir`` (url: the link in
    ``urls`` if one is filled in there, else empty), and the number of jobs whose video does
    not (yet)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "file", "url"])
    missing = 0
    urls = urls or {}
    for job in jobs:
        if (Path(out_dir) / job["output"]).is_file() or urls.get(job["id"]):
            w.writerow([job["id"], job["output"], urls.get(job["id"], "")])
        else:
            missing += 1
    return buf.getvalue(), missing


def write_map_template(jobs: list[dict], study_dir, out, *, flavour: str = DEFAULT_FLAVOUR, report=print) -> Path:
    """``python -m ddcccae_core video-map STUDY --out MAP.csv``: the link map's template for the
    videos of ``jobs`` (the study's job list) that ``stimuli`` rendered into ``STUDY/videos``;
    fill in ``url`` after uploading. ``out`` must be checked by the caller.

    Over an existing map the links filled in there are kept (merged: a row per rendered video,
    or per video that has a link, the link as it was), so running it again after more
    videos are rendered loses no typed link. An existing file that is not a link map of this
    study (another CSV, a map of another study, a link :func:`check_url` refuses) is refused
    and left as it is."""
    study_dir, out = Path(study_dir), Path(out)
    kept = {}
    if out.exists():
        kept = _map_urls(out, [j["id"] for j in jobs], flavour)
    text, missing = map_template(jobs, study_dir, kept)
    if missing == len(jobs):
        raise StudyError(f"{study_dir}: none of its {len(jobs)} videos is rendered yet (batch.py stimuli)")
    write_text(out, text)
    filled = sum(1 for u in kept.values() if u)
    report(f"wrote {out}: {len(jobs) - missing} videos" + (f"; {missing} not rendered yet" if missing else "")
           + (f"; kept the {filled} links filled in before" if filled else "")
           + "; fill in the url column, then: plan PLAN --out STUDY --video-urls " + str(out))
    return out


# ----------------------------------------------------------------------------- configs


def page_id(participant: str, page: str) -> str:
    """A video page's id in the config: ``"<participant>:<page>"``. HEMVIP replaces the config's
    ``userId`` with the Prolific id but saves each trial's page id as given, so the page ids are
    what ties a saved session back to the participant of the plan."""
    return f"{participant}{PAGE_SEPARATOR}{page}"


def config(study, participant: str, urls: dict, settings: Settings) -> dict:
    """One participant's HEMVIP configuration (``configs/<test>/<participant>.json``).

    ``urls``: stimulus id -> Vimeo link (:func:`read_video_map`). Pages: instructions
    (``generic``), one ``video`` page per planned page (at most :data:`MAX_VIDEOS`), ``finish``.
    """
    plan, flavour = study.plan, settings.flavour
    out_pages = [{"type": "generic", "id": "instructions", "name": f"{plan.name}: instructions",
                  "content": plan.instructions}]
    pages = study.pages[participant]
    for i, page in enumerate(pages, 1):
        if len(page["videos"]) > MAX_VIDEOS:
            raise StudyError(f"{plan.source}: {len(page['videos'])} videos on a page; HEMVIP shows at "
                             f"most {MAX_VIDEOS}")
        stimuli = []
        for vid in page["videos"]:
            check = study.key["stimuli"][vid]["attention_check"]
            if check:
                name = check_name(flavour, vid, check["expected"])
                stimuli.append([name, urls[vid], check["expected"]] if flavour == "master" else [name, urls[vid]])
            elif _marks_check(flavour, vid):
                raise StudyError(f"stimulus id {vid} reads as an attention check to HEMVIP {flavour}; "
                                 "change [study] seed")
            else:
                stimuli.append([vid, urls[vid]])
        out_pages.append({"type": "video", "id": page_id(participant, page["id"]), "name": f"Page {i} of {len(pages)}",
                          "content": "Rate the videos shown below", "question": plan.question,
                          "stimuli": stimuli})
    # No 'writeResults': doc/experimenter.md lists it, but no branch's code reads it (the finish
    # page always sends the results to remoteService).
    out_pages.append({"type": "finish", "name": "Thank you", "content": "Thank you for your participation!",
                      "showResults": False})
    return {"testname": plan.name, "testId": plan.name, "userId": participant, "stopOnErrors": True,
            "showButtonPreviousPage": False, "language": "en",
            "remoteService": settings.base_url + SAVE_ROUTE, "remoteFailService": settings.base_url + FAIL_ROUTE,
            "pages": out_pages}


# ----------------------------------------------------------------------------- results


def is_session(s) -> bool:
    """Whether ``s`` is a session as HEMVIP saves it (trials with ``responses``)."""
    return (isinstance(s, dict) and isinstance(s.get("trials"), list)
            and any(isinstance(t, dict) and "responses" in t for t in s["trials"]))


def parse_posted(text: str, source="the posted session"):
    """The session of a posted form body ``sessionJSON=<json>`` (DataSender.js sends the JSON
    without URL-encoding it; a body that was encoded is decoded), read within
    :func:`~..common.files.parse_json`'s bounds, else ``None`` (not a posted body). StudyError
    naming ``source`` for a body whose JSON is broken or out of bounds."""
    if not text.startswith("sessionJSON="):
        return None
    body = text[len("sessionJSON="):]
    try:
        return parse_json(body, source, StudyError)
    except StudyError as err:
        decoded = unquote_plus(body)
        if decoded == body:
            raise
        try:
            return parse_json(decoded, source, StudyError)
        except StudyError:
            raise err from None


def sessions_of(data, path, test_id: str | None) -> tuple[list, int]:
    """(sessions, ignored): the sessions in ``data`` (one session, a list of them, or HEMVIP's
    export), without those whose ``testId`` is not ``test_id`` (counted in ``ignored``)."""
    sessions = data if isinstance(data, list) else [data]
    if isinstance(data, list) and not data:
        raise StudyError(f"{path}: an empty list: no sessions (an export of a test nobody has taken yet?)")
    kept, ignored = [], 0
    for s in sessions:
        if test_id is not None and isinstance(s, dict) and "testId" in s and s["testId"] != test_id:
            ignored += 1
            continue
        kept.append(s)
    if not kept:
        raise StudyError(f"{path}: no sessions of test {test_id!r} ({ignored} of other tests ignored; "
                         "--test-id names HEMVIP's test, the folder under configs/)")
    return kept, ignored


def participant_of(session: dict, path, si: int) -> str | None:
    """The plan's participant of a HEMVIP session, from its video pages' ids (:func:`page_id`);
    ``None`` if they carry none (a config not written by :func:`config`)."""
    found = set()
    for t in session["trials"]:
        if isinstance(t, dict) and t.get("type") == "video" and isinstance(t.get("id"), str) \
                and PAGE_SEPARATOR in t["id"]:
            found.add(t["id"].rsplit(PAGE_SEPARATOR, 1)[0])
    if len(found) > 1:
        raise StudyError(f"{path}: session {si} has pages of participants {', '.join(sorted(found))}: "
                         "not one participant's config")
    return found.pop() if found else None


def resolve_stimulus(name: str, page: str, pid: str, key: dict, where: str) -> str:
    """The blinded id a saved stimulus name stands for: itself, the id inside a genea2022/2023
    check name, or (master's ``"at"``) the check on that page of the participant in the key."""
    stimuli = key["stimuli"]
    if name in stimuli:
        return name
    for flavour in ("genea2022", "genea2023"):
        vid = parse_check_name(flavour, name)
        if vid in stimuli and stimuli[vid].get("attention_check") and check_name(
                flavour, vid, stimuli[vid]["attention_check"]["expected"]) == name:
            return vid
    if name == "at":
        pages = (key.get("pages") or {}).get(pid)
        if pages is None:
            raise StudyError(f"{where}: HEMVIP's attention check 'at' of a participant the key has no pages for "
                             "(sessions of another study, or a key written before page ids carried the participant)")
        short = page.rsplit(PAGE_SEPARATOR, 1)[-1]
        checks = [v for p in pages if p["id"] == short for v in p["videos"]
                  if stimuli.get(v, {}).get("attention_check")]
        if len(checks) != 1:
            raise StudyError(f"{where}: page {page!r} of participant {pid} has {len(checks)} attention checks "
                             "in the key, so its 'at' cannot be told apart")
        return checks[0]
    raise StudyError(f"{where}: not in the key (results of another study?)")
