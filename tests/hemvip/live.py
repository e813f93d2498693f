"""The hemvip tier's live run: HEMVIP's own code, from a local copy, plays a planned study.

Nothing of HEMVIP is in the repository (fetched code is never committed here); this harness
runs a copy the developer has: ``HEMVIP_DIR`` is a git clone of genea-workshop/hemvip with the
branches ``master``, ``genea2022`` and ``genea2023``; ``HEMVIP_PYTHON`` an interpreter with
HEMVIP's back-end dependencies (``requirements/hemvip-live.txt``). Per branch:

1. The example study (presets/stimuli/example.toml) is planned with ``[hemvip] flavour`` = the
   branch by the real ``plan`` command. Its videos are stand-ins made with ffmpeg at each job's
   planned length (the live run tests HEMVIP, not rendering); ``video-map`` writes the link
   map's template and the harness fills it as an upload script would, with one vimeo.com link
   a video; ``plan --video-urls`` writes the configs, copied to ``configs/<study>/`` of an
   export (``git archive``) of the branch.
2. HEMVIP's ``main.py`` runs on 127.0.0.1 with an in-memory MongoDB (:mod:`hemvip_server`).
3. Debian's Chromium (Playwright) opens ``/prolific/<study>?PROLIFIC_PID=...`` for each rater.
   Vimeo cannot be reached: requests to vimeo.com / player.vimeo.com are answered by a stand-in
   on localhost (:class:`VimeoStandIn`) — ``player.js`` is @vimeo/player from npm
   (``HEMVIP_VIMEO_PLAYER``), the oEmbed answer embeds the stand-in's player page, which plays
   the local MP4 its link maps to and speaks the player's postMessage protocol. Every other
   address is refused and counted (none is expected).
4. A rater plays every video of a page to its end (at ``HEMVIP_PLAYBACK_RATE``, default 4x,
   so a run takes seconds, not minutes), sets each slider through jQuery Mobile's slider (the
   value a drag sets), goes on with Next and sends the results on the finish page. The
   ``pass`` rater gives each attention check its asked score; the ``miss`` rater misses it by 40.
5. What HEMVIP posts (``/save``, ``/fail``, ``/partial`` bodies) is recorded, HEMVIP's
   ``tools/export_data.py`` exports the database, and the collections are dumped.

``python -m tests.hemvip.live --record tests/fixtures/hemvip`` records those runs as the
tier's fixtures (docs/stimuli.md, tests/fixtures/hemvip/README.md).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import http.server
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from tests.support import ROOT

BRANCHES = ("master", "genea2023", "genea2022")
EXAMPLE_PLAN = ROOT / "presets" / "stimuli" / "example.toml"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 # the stand-in plays videos on the page's own play() calls, as Vimeo's player
                 # does after a participant's click on HEMVIP's Play button
                 "--autoplay-policy=no-user-gesture-required"]
RATERS = (("pass", "5f00000000000000000000a1"), ("miss", "5f00000000000000000000b2"))
COMPLETION_CODE = "https://app.prolific.co/submissions/complete?cc=HEMVIPTIER"
VIMEO_BASE = 900000000  # the stand-in's video numbers: VIMEO_BASE + job index
VIDEO_TIMEOUT_S = 60.0
SERVER_TIMEOUT_S = 30.0


class LiveError(RuntimeError):
    """A part of the live run is missing or broken (the tier fails with this line)."""


# ----------------------------------------------------------------------------- HEMVIP copy


def branch_commits(hemvip_dir: Path, branches=BRANCHES) -> dict:
    """``{branch: commit}`` of the HEMVIP clone; LiveError if it is no git clone with them."""
    if not (hemvip_dir / ".git").exists() and not (hemvip_dir / "HEAD").exists():
        raise LiveError(f"HEMVIP_DIR={hemvip_dir}: not a git clone of genea-workshop/hemvip")
    out = {}
    for b in branches:
        # a local branch (a --mirror clone has them all), else the remote's: a plain `git clone`
        # checks out master and keeps the other branches as origin/<branch> only
        for ref in (f"refs/heads/{b}", f"refs/remotes/origin/{b}"):
            done = subprocess.run(["git", "-C", str(hemvip_dir), "rev-parse", "--verify", "-q", f"{ref}^{{commit}}"],
                                  capture_output=True, text=True)
            if done.returncode == 0:
                out[b] = done.stdout.strip()
                break
        else:
            raise LiveError(f"HEMVIP_DIR={hemvip_dir}: has no branch {b!r}, neither local nor origin/{b} "
                            f"(git -C {hemvip_dir} fetch origin {b})")
    return out


def export_branch(hemvip_dir: Path, branch: str, dest: Path, commit: str | None = None) -> Path:
    """The branch's files in ``dest`` (``git archive`` of its commit, default the one
    :func:`branch_commits` finds: the tree as committed, nothing built)."""
    dest.mkdir(parents=True)
    archive = dest.parent / f"{dest.name}.tar"
    commit = commit or branch_commits(hemvip_dir, (branch,))[branch]
    subprocess.run(["git", "-C", str(hemvip_dir), "archive", "-o", str(archive), commit], check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(dest, filter="data")
    archive.unlink()
    for need in ("main.py", "index.html", "startup.js", "tools/export_data.py"):
        if not (dest / need).is_file():
            raise LiveError(f"HEMVIP branch {branch}: no {need} (not a HEMVIP tree)")
    return dest


def config_keys(tree: Path) -> dict:
    """The configuration keys HEMVIP's front end reads (``config.X`` and ``pageConfig.X`` in its
    own scripts, not lib/external), as found in ``tree``."""
    top, page = set(), set()
    for js in [tree / "startup.js", *sorted((tree / "lib" / "webmushra").rglob("*.js"))]:
        text = js.read_text(encoding="utf-8", errors="replace")
        top |= set(re.findall(r"(?<!\w)config\.([A-Za-z]+)", text))  # config.X, this.config.X
        page |= set(re.findall(r"pageConfig\.([A-Za-z]+)", text))
    return {"config": sorted(top), "pageConfig": sorted(page)}


# ----------------------------------------------------------------------------- the study


def _python() -> str:
    return sys.executable


def plan_study(work: Path, flavour: str) -> tuple[Path, dict]:
    """Plan the example study for ``flavour``, make its stand-in videos, fill the link map and
    write the configs; returns (study folder, {vimeo number: mp4 path})."""
    text = EXAMPLE_PLAN.read_text(encoding="utf-8").replace('"../../', f'"{ROOT}/')
    plan = work / "plan.toml"
    plan.write_text(text + f'\n[hemvip]\nflavour = "{flavour}"\n', encoding="utf-8")
    study = work / "study"
    _cli("plan", plan, "--out", study)
    jobs = json.loads((study / "jobs.json").read_text())["jobs"]
    for job in jobs:
        _stand_in_video(study / job["output"], job["duration_s"], job["id"])
    _cli("video-map", study, "--out", work / "video_urls.csv")
    media, rows = {}, list(csv.DictReader((work / "video_urls.csv").open(encoding="utf-8")))
    index = {j["id"]: i for i, j in enumerate(jobs)}
    for row in rows:  # what an upload script does: one link a video
        number = VIMEO_BASE + index[row["id"]]
        row["url"] = f"https://vimeo.com/{number}"
        media[number] = study / row["file"]
    with (work / "video_urls.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=["id", "file", "url"], lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    _cli("plan", plan, "--out", study, "--video-urls", work / "video_urls.csv")
    return study, media


def _cli(*args) -> str:
    done = subprocess.run([_python(), "-m", "ddcccae_core", *map(str, args)], cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise LiveError(f"ddcccae_core {args[0]} failed: {done.stderr.strip()}")
    return done.stdout


def _stand_in_video(path: Path, duration_s: float, vid: str) -> None:
    """An H.264 MP4 of ``duration_s`` seconds (ffmpeg's test pattern, tinted by the id)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    hue = int(hashlib.sha256(vid.encode()).hexdigest()[:2], 16) * 360 // 256
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-f", "lavfi", "-i", f"testsrc2=size=320x180:rate=20:duration={duration_s}",
                    "-vf", f"hue=h={hue}", "-c:v", "libx264", "-pix_fmt", "yuv420p", "-movflags", "+faststart", str(path)],
                   check=True)


# ----------------------------------------------------------------------------- Vimeo stand-in

PLAYER_PAGE = """<!doctype html><html><head><meta charset="utf-8"><style>body{margin:0;background:#000}
video{width:100%;height:100%}</style></head><body><video src="/media/__N__.mp4" preload="auto" playsinline></video>
<script>
// The Vimeo player's side of @vimeo/player's postMessage protocol (lib/postmessage.js): methods
// come as {method, value}; answers are {method, value}, events {event, data}.
const v = document.querySelector('video');
v.playbackRate = __RATE__;
v.defaultPlaybackRate = __RATE__;
const listening = new Set();
const send = (m) => parent.postMessage(m, '*');
const data = () => ({seconds: v.currentTime, duration: v.duration || 0,
                     percent: v.duration ? v.currentTime / v.duration : 0});
for (const ev of ['play', 'pause', 'ended', 'timeupdate']) {
  v.addEventListener(ev, () => { if (listening.has(ev)) send({event: ev, data: data()}); });
}
window.playedToEnd = false;
v.addEventListener('ended', () => { window.playedToEnd = true; });
window.addEventListener('message', (e) => {
  let m = e.data;
  if (typeof m === 'string') { try { m = JSON.parse(m); } catch (err) { return; } }
  if (!m || !m.method) return;
  const answer = (value) => send(value === undefined ? {method: m.method} : {method: m.method, value});
  switch (m.method) {
    case 'ping': return answer();
    case 'addEventListener': listening.add(m.value); return answer();
    case 'removeEventListener': listening.delete(m.value); return answer();
    case 'play': v.playbackRate = __RATE__;
      return v.play().then(() => answer(), (err) => send({event: 'error', data: {method: 'play', name: err.name, message: err.message}}));
    case 'pause': v.pause(); return answer();
    case 'getPaused': return answer(v.paused);
    case 'getEnded': return answer(v.ended);
    case 'getCurrentTime': return answer(v.currentTime);
    case 'getDuration': return answer(v.duration);
    case 'setCurrentTime': v.currentTime = m.value; return answer(m.value);
    case 'loadVideo': v.load(); return answer(m.value);
    case 'appendVideoMetadata': return answer();  // the player reports its page's URL: nothing to do
    default: send({event: 'error', data: {method: m.method, name: 'NotSupportedError', message: 'stand-in: ' + m.method}});
  }
});
send({event: 'ready'});
</script></body></html>"""


class VimeoStandIn:
    """Vimeo on localhost: ``/api/player.js`` (@vimeo/player), ``/api/oembed.json``, the player
    page ``/video/<n>`` and ``/media/<n>.mp4`` (byte ranges), for the browser's requests to
    vimeo.com and player.vimeo.com that :meth:`route` forwards here."""

    def __init__(self, player_js: Path, media: dict, rate: float):
        self.player_js, self.media, self.rate = player_js, media, rate
        self.oembed_urls: list[str] = []
        handler = self._handler()
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()

    def _handler(self):
        stand_in = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def _send(self, status, body: bytes, ctype, extra=()):
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Access-Control-Allow-Origin", "*")
                for k, v in extra:
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):
                url = urlsplit(self.path)
                if url.path == "/api/player.js":
                    return self._send(200, stand_in.player_js.read_bytes(), "application/javascript")
                if url.path == "/api/oembed.json":
                    link = parse_qs(url.query).get("url", [""])[0]
                    stand_in.oembed_urls.append(link)
                    m = re.search(r"(\d+)", link)
                    if not m or int(m[1]) not in stand_in.media:
                        return self._send(404, b'{"error": "not found"}', "application/json")
                    n = int(m[1])
                    html = (f'<iframe src="https://player.vimeo.com/video/{n}?dnt=1" width="640" height="400" '
                            'frameborder="0" allow="autoplay; fullscreen"></iframe>')
                    body = json.dumps({"type": "video", "version": "1.0", "provider_name": "Vimeo", "html": html,
                                       "video_id": n, "width": 640, "height": 400}).encode()
                    return self._send(200, body, "application/json")
                m = re.fullmatch(r"/video/(\d+)", url.path)
                if m and int(m[1]) in stand_in.media:
                    page = PLAYER_PAGE.replace("__N__", m[1]).replace("__RATE__", repr(float(stand_in.rate)))
                    return self._send(200, page.encode(), "text/html")
                m = re.fullmatch(r"/media/(\d+)\.mp4", url.path)
                if m and int(m[1]) in stand_in.media:
                    data = Path(stand_in.media[int(m[1])]).read_bytes()
                    rng = re.fullmatch(r"bytes=(\d+)-(\d*)", self.headers.get("Range", ""))
                    if rng:
                        a = int(rng[1])
                        b = int(rng[2]) if rng[2] else len(data) - 1
                        return self._send(206, data[a:b + 1], "video/mp4",
                                          [("Content-Range", f"bytes {a}-{b}/{len(data)}"), ("Accept-Ranges", "bytes")])
                    return self._send(200, data, "video/mp4", [("Accept-Ranges", "bytes")])
                return self._send(404, b"not found", "text/plain")

        return Handler

    def route(self, route, blocked: list):
        """Playwright route handler: HEMVIP's own server passes, Vimeo goes to the stand-in,
        the Prolific completion page gets a stub, anything else is refused and recorded."""
        url = urlsplit(route.request.url)
        host = url.hostname or ""
        if host == "127.0.0.1":
            return route.continue_()
        if host in ("vimeo.com", "www.vimeo.com", "player.vimeo.com"):
            local = f"http://127.0.0.1:{self.port}{url.path}" + (f"?{url.query}" if url.query else "")
            resp = route.fetch(url=local, headers={k: v for k, v in route.request.headers.items()
                                                   if k.lower() in ("range", "accept")})
            return route.fulfill(response=resp)
        if host == "app.prolific.co":
            return route.fulfill(status=200, content_type="text/html", body="<p>completed</p>")
        blocked.append(route.request.url)
        return route.abort()


# ----------------------------------------------------------------------------- HEMVIP's server


class HemvipServer:
    """HEMVIP's main.py (:mod:`hemvip_server`) in a child process on 127.0.0.1."""

    def __init__(self, python: str, tree: Path, test_id: str, port: int):
        self.port = port
        self.proc = subprocess.Popen(
            [python, str(Path(__file__).with_name("hemvip_server.py")), str(tree), str(port), test_id, COMPLETION_CODE],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tree)
        line = self._line(SERVER_TIMEOUT_S)
        if line != "ready":
            err = self.proc.stderr.read() if self.proc.poll() is not None else ""
            raise LiveError(f"HEMVIP's main.py did not start ({line or 'no answer'}): {err.strip()[-400:]}")

    def _line(self, timeout: float) -> str:
        box = []
        t = threading.Thread(target=lambda: box.append(self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout)
        return box[0].strip() if box else ""

    def command(self, cmd: str) -> str:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return self._line(SERVER_TIMEOUT_S)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
                self.proc.wait(15)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(5)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- a rater


def _score(rater: str, name: str) -> int:
    return 5 + int(hashlib.sha256(f"{rater}|{name}".encode()).hexdigest()[:8], 16) % 91


@dataclass
class Run:
    """What one branch's live run recorded."""

    branch: str
    commit: str
    posts: list = field(default_factory=list)  # {"rater", "route", "body"} of /save, /fail, /partial
    given: dict = field(default_factory=dict)  # rater -> {page id: {stimulus name: slider value}}
    played: dict = field(default_factory=dict)  # rater -> number of videos played to their end
    page_errors: list = field(default_factory=list)
    blocked: list = field(default_factory=list)
    export_status: str = ""
    seconds: float = 0.0


def rate(context, base: str, test_id: str, rater: str, prolific_id: str, key: dict, run: Run) -> None:
    """One rater through HEMVIP: instructions -> every video page -> finish -> send."""
    page = context.new_page()
    page.on("pageerror", lambda err: run.page_errors.append(f"{rater}: {err}"))

    def on_request(req):
        path = urlsplit(req.url).path
        if req.method == "POST" and path in ("/save", "/fail", "/partial"):
            run.posts.append({"rater": rater, "route": path, "body": req.post_data or ""})

    page.on("request", on_request)
    page.goto(f"{base}/prolific/{test_id}?PROLIFIC_PID={prolific_id}&STUDY_ID=hemvip-tier&SESSION_ID={rater}")
    page.wait_for_function("typeof pageManager !== 'undefined' && pageManager !== null && pageManager.getCurrentPage()")
    given, played = {}, 0
    checks = {vid: s["attention_check"]["expected"] for vid, s in key["stimuli"].items() if s["attention_check"]}
    while True:
        kind = page.evaluate("pageManager.getCurrentPage().constructor.name")
        if kind == "FinishPage":
            break
        if kind == "VideoPage":
            pid = page.evaluate("pageManager.getCurrentPage().pageConfig.id")
            names = page.evaluate("$('.scales').map(function (i, e) { return e.name; }).get()")
            scores = {}
            for i, name in enumerate(names):
                page.click(f"#buttonConditions{i}")
                frame = page.locator(f"#vimeo_video_player_{i} iframe").element_handle(timeout=VIDEO_TIMEOUT_S * 1000) \
                    .content_frame()
                frame.wait_for_function("window.playedToEnd === true", timeout=VIDEO_TIMEOUT_S * 1000)
                played += 1
                shots = os.environ.get("HEMVIP_SCREENSHOTS")
                if shots and i == 0 and not given:  # to look at: the first video page, its first video played
                    Path(shots).mkdir(parents=True, exist_ok=True)
                    page.screenshot(path=str(Path(shots) / f"{run.branch}-{rater}.png"))
                expected = _expected(name, pid, checks, key)
                if expected is None:
                    value = _score(rater, name)
                elif rater == "pass":
                    value = int(expected)
                else:
                    value = int(expected) + 40 if expected < 50 else int(expected) - 40
                page.evaluate("([i, v]) => $('.scales').eq(i).val(v).slider('refresh')", [i, value])
                scores[name] = page.evaluate("(i) => $('.scales').eq(i).val()", i)
            given[pid] = scores
        before = page.evaluate("pageManager.getPageIndex()")
        page.locator("#__button_next:not([disabled])").click(timeout=VIDEO_TIMEOUT_S * 1000)
        page.wait_for_function("(n) => pageManager.getPageIndex() !== n", arg=before, timeout=VIDEO_TIMEOUT_S * 1000)
    page.locator("#send_results:not([disabled])").click()
    page.wait_for_url(re.compile(r"^https://app\.prolific\.co/"), timeout=30_000)
    page.close()
    run.given[rater] = given
    run.played[rater] = played


def _expected(name: str, page_id: str, checks: dict, key: dict):
    """The score a check asks for (the rater reads it on the video), None for no check."""
    for vid, expected in checks.items():
        if name.startswith(vid + "_"):
            return expected
    if name == "at":
        pid, short = page_id.rsplit(":", 1)
        return next(checks[v] for p in key["pages"][pid] if p["id"] == short for v in p["videos"] if v in checks)
    return None


def run_branch(hemvip_dir: Path, branch: str, commit: str, work: Path, *, python: str, player_js: Path,
               rate_x: float = 4.0) -> tuple[Run, Path]:
    """One branch end to end; returns the record and the study folder. ``work`` gets
    ``posts/``, ``output.json`` (HEMVIP's export) and ``db.json`` (every collection)."""
    from playwright.sync_api import sync_playwright

    t0 = time.monotonic()
    run = Run(branch=branch, commit=commit)
    tree = export_branch(hemvip_dir, branch, work / "hemvip", commit)
    study, media = plan_study(work, branch)
    key = json.loads((study / "key.json").read_text())
    test_id = key["study"]
    shutil.copytree(study / "hemvip", tree / "configs" / test_id)
    server = HemvipServer(python, tree, test_id, _free_port())
    try:
        with VimeoStandIn(player_js, media, rate_x) as vimeo, sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            try:
                for rater, prolific_id in RATERS:
                    context = browser.new_context(viewport={"width": 1400, "height": 1000})
                    context.route("**/*", lambda route: vimeo.route(route, run.blocked))
                    try:
                        rate(context, f"http://127.0.0.1:{server.port}", test_id, rater, prolific_id, key, run)
                    finally:
                        context.close()
            finally:
                browser.close()
        run.export_status = server.command(f"export {work}")
        if server.command(f"export-as-json {work / 'export.json'}") != "exported":
            raise LiveError("the harness could not export HEMVIP's responses")
        if server.command(f"dump {work / 'db.json'}") != "dumped":
            raise LiveError("the harness could not dump HEMVIP's database")
    finally:
        server.close()
    run.seconds = time.monotonic() - t0
    return run, study


def player_js_path() -> Path:
    """@vimeo/player's dist/player.js (``HEMVIP_VIMEO_PLAYER``: the file, the package folder
    ``node_modules/@vimeo/player``, or the folder where ``npm install @vimeo/player`` ran)."""
    where = os.environ.get("HEMVIP_VIMEO_PLAYER", "")
    if not where:
        raise LiveError("HEMVIP_VIMEO_PLAYER is not set: `npm install @vimeo/player` in a folder outside the "
                        "repository and point it at that folder")
    p = Path(where)
    candidates = [p / "dist" / "player.js", p / "node_modules" / "@vimeo" / "player" / "dist" / "player.js"] \
        if p.is_dir() else [p]
    found = next((c for c in candidates if c.is_file()), None)
    if found is None:
        raise LiveError(f"HEMVIP_VIMEO_PLAYER={where}: no @vimeo/player dist/player.js there (nor in "
                        "node_modules/@vimeo/player below it)")
    return found


def hemvip_python() -> str:
    """The interpreter with HEMVIP's back-end dependencies (``HEMVIP_PYTHON``), checked."""
    python = os.environ.get("HEMVIP_PYTHON", "")
    if not python:
        raise LiveError("HEMVIP_PYTHON is not set: a Python with requirements/hemvip-live.txt installed "
                        "(e.g. a throwaway venv outside the repository)")
    done = subprocess.run([python, "-c", "import fastapi, uvicorn, mongomock, pymongo, multipart"],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise LiveError(f"HEMVIP_PYTHON={python} lacks HEMVIP's dependencies (requirements/hemvip-live.txt): "
                        f"{done.stderr.strip().splitlines()[-1] if done.stderr.strip() else done.returncode}")
    return python


# ----------------------------------------------------------------------------- recording


def record_branch(hemvip_dir: Path, branch: str, commit: str, work: Path, dest: Path, *, python: str,
                  player_js: Path, rate_x: float = 4.0) -> dict:
    """Run ``branch`` live in ``work`` and write its record into ``dest`` (the layout of
    tests/fixtures/hemvip/<branch>/, README there); returns run.json's content."""
    run, study = run_branch(hemvip_dir, branch, commit, work, python=python, player_js=player_js, rate_x=rate_x)
    if dest.exists():
        shutil.rmtree(dest)
    (dest / "posted").mkdir(parents=True)
    for i, post in enumerate(run.posts, 1):
        (dest / "posted" / f"{i:02d}-{post['rater']}{post['route'].replace('/', '-')}.txt").write_text(
            post["body"], encoding="utf-8")
    shutil.copy(work / "export.json", dest / "output.json")
    shutil.copy(work / "db.json", dest / "db.json")
    shutil.copy(study / "key.json", dest / "key.json")
    shutil.copytree(study / "hemvip", dest / "configs")
    shutil.copy(work / "video_urls.csv", dest / "video_urls.csv")
    meta = {"branch": branch, "commit": commit, "raters": dict(RATERS), "given": run.given,
            "played": run.played, "page_errors": run.page_errors, "blocked_requests": run.blocked,
            "export_data_py": run.export_status, "playback_rate": rate_x, "seconds": round(run.seconds, 1),
            "config_keys": config_keys(work / "hemvip")}
    (dest / "run.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return meta


def record(out: Path, hemvip_dir: Path, branches, work: Path) -> None:
    """Run ``branches`` live and write the tier's fixtures into ``out`` (one folder a branch)."""
    python, player_js = hemvip_python(), player_js_path()
    commits = branch_commits(hemvip_dir, branches)
    rate_x = playback_rate()
    for branch in branches:
        meta = record_branch(hemvip_dir, branch, commits[branch], work / branch, out / branch, python=python,
                             player_js=player_js, rate_x=rate_x)
        print(f"{branch} {commits[branch][:12]}: {meta['played']} videos played to their end, "
              f"export_data.py: {meta['export_data_py']}, {meta['seconds']:.1f} s", flush=True)


def playback_rate() -> float:
    """``HEMVIP_PLAYBACK_RATE`` (default 4): how fast the stand-in player plays the videos."""
    text = os.environ.get("HEMVIP_PLAYBACK_RATE", "4")
    try:
        rate_x = float(text)
    except ValueError:
        rate_x = float("nan")
    if not 0.25 <= rate_x <= 16:  # Chromium's own limits of playbackRate are 0.0625..16
        raise LiveError(f"HEMVIP_PLAYBACK_RATE={text!r}: must be a number from 0.25 to 16")
    return rate_x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", required=True, type=Path, help="fixture folder to write (tests/fixtures/hemvip)")
    ap.add_argument("--work", type=Path, required=True, help="scratch folder (outside the repository)")
    ap.add_argument("--branch", action="append", choices=BRANCHES)
    args = ap.parse_args(argv)
    hemvip_dir = os.environ.get("HEMVIP_DIR")
    if not hemvip_dir:
        raise SystemExit("error: HEMVIP_DIR is not set (a git clone of genea-workshop/hemvip)")
    record(args.record, Path(hemvip_dir), args.branch or list(BRANCHES), args.work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
