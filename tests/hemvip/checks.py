"""What the hemvip tier checks on one branch's record (tests/fixtures/hemvip/<branch>/, or a
live run's): the same functions for the recorded fixtures and for the live run.

A record holds what HEMVIP's own code did with the configs ``plan`` wrote: ``configs/``
(hemvip/<participant>.json), ``key.json``, ``video_urls.csv``, ``posted/`` (the bodies HEMVIP's
front end posted to /partial, /fail and /save, in order), ``output.json`` (the database export
in tools/export_data.py's form), ``db.json`` (every collection) and ``run.json`` (branch,
commit, the slider values the browser held when the rater left each page, videos played to
their end, page errors, refused requests, the config keys HEMVIP's scripts read).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ddcccae_core.research import ratings
from ddcccae_core.study import hemvip
from tests.support import ROOT

EXAMPLE_PLAN = ROOT / "presets" / "stimuli" / "example.toml"


def load(record: Path) -> dict:
    run = json.loads((record / "run.json").read_text(encoding="utf-8"))
    run["key"] = json.loads((record / "key.json").read_text(encoding="utf-8"))
    run["configs"] = {p.stem: json.loads(p.read_text(encoding="utf-8")) for p in sorted((record / "configs").glob("*.json"))}
    return run


def participants(run: dict) -> dict:
    """rater ('pass' / 'miss') -> the plan's participant whose config HEMVIP gave them."""
    out = {}
    for rater, pages in run["given"].items():
        found = {page.rsplit(hemvip.PAGE_SEPARATOR, 1)[0] for page in pages}
        assert len(found) == 1, (rater, found)
        out[rater] = found.pop()
    return out


def expected_rows(run: dict, rater: str) -> list[tuple]:
    """(participant, page, condition, score) of every rating the browser gave, checks left out."""
    key, rows = run["key"], []
    pid = participants(run)[rater]
    for page, scores in run["given"][rater].items():
        for name, value in scores.items():
            vid = hemvip.resolve_stimulus(name, page, pid, key, "given")
            if key["stimuli"][vid]["attention_check"] is None:
                rows.append((pid, page, key["stimuli"][vid]["condition"], float(value)))
    return sorted(rows)


def check_plan_writes_these_configs(record: Path, tmp: Path) -> None:
    """``plan`` today writes exactly the configs HEMVIP played (same plan, flavour and map)."""
    run = load(record)
    text = EXAMPLE_PLAN.read_text(encoding="utf-8").replace('"../../', f'"{ROOT}/')
    tmp.mkdir(parents=True, exist_ok=True)
    plan = tmp / "plan.toml"
    plan.write_text(text + f'\n[hemvip]\nflavour = "{run["branch"]}"\n', encoding="utf-8")
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "plan", str(plan), "--out", str(tmp / "study"),
                           "--video-urls", str(record / "video_urls.csv")], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert f"HEMVIP {run['branch']} configs" in done.stdout
    now = {p.stem: json.loads(p.read_text()) for p in sorted((tmp / "study" / "hemvip").glob("*.json"))}
    assert now == run["configs"]
    key = json.loads((tmp / "study" / "key.json").read_text())
    for field in ("study", "conditions", "stimuli", "pages"):  # the leakage lines name the plan's path
        assert key[field] == run["key"][field], field


def check_configs_use_what_hemvip_reads(record: Path) -> None:
    """Every top-level key HEMVIP's scripts read is in each config and no other; each page key
    is one HEMVIP reads; checks are in the branch's form; at most 8 videos a page; links are Vimeo."""
    run = load(record)
    read = run["config_keys"]
    flavour = run["branch"]
    assert set(read["config"]) == set(hemvip.CONFIG_KEYS), read["config"]
    for pid, cfg in run["configs"].items():
        assert set(cfg) == set(read["config"])
        assert cfg["remoteService"] == "/save" and cfg["remoteFailService"] == "/fail"
        for page in cfg["pages"]:
            assert set(page) <= set(read["pageConfig"]), set(page) - set(read["pageConfig"])
        video_pages = [p for p in cfg["pages"] if p["type"] == "video"]
        assert [p["type"] for p in cfg["pages"]] == ["generic", *["video"] * len(video_pages), "finish"]
        names = []
        for page in video_pages:
            assert page["id"].startswith(pid + hemvip.PAGE_SEPARATOR)
            assert 2 <= len(page["stimuli"]) <= hemvip.MAX_VIDEOS
            for entry in page["stimuli"]:
                assert entry[1].startswith("https://vimeo.com/")
                names.append(entry[0])
        checks = [n for n in names if n not in run["key"]["stimuli"]]
        assert len(checks) == 1, checks  # [attention] per_participant = 1
        if flavour == "master":
            assert checks == ["at"]
        elif flavour == "genea2022":
            assert "_attn_check_" in checks[0]
        else:
            assert checks[0].rsplit("_att_", 1)[1] in hemvip.GENEA2023_BANDS


def check_every_video_played(record: Path) -> None:
    """Each rater played every video of their config to its end; no page error, nothing sent
    anywhere but to HEMVIP and the Vimeo stand-in."""
    run = load(record)
    who = participants(run)
    for rater, pid in who.items():
        n = sum(len(p["stimuli"]) for p in run["configs"][pid]["pages"] if p["type"] == "video")
        assert run["played"][rater] == n
        assert set(run["given"][rater]) == {p["id"] for p in run["configs"][pid]["pages"] if p["type"] == "video"}
    assert run["page_errors"] == []
    assert run["blocked_requests"] == []


def _posted(record: Path, route: str) -> list[Path]:
    return sorted((record / "posted").glob(f"*-{route}.txt"))


def check_ratings_equal_the_browser(record: Path, results: list[Path]) -> ratings.Ratings:
    """``ratings`` on ``results``: the pass rater's ratings are exactly the scores the browser
    gave, the miss rater is dropped for the check, HEMVIP's Prolific ids are kept beside."""
    run = load(record)
    who = participants(run)
    r = ratings.collect(results, run["key"])
    assert r.participants_kept == [who["pass"]]
    assert list(r.participants_dropped) == [who["miss"]]
    assert r.participants_dropped[who["miss"]].startswith("attention check failed")
    got = sorted(zip(r.participant, r.page, r.condition, r.score))
    assert got == expected_rows(run, "pass")
    assert len(got) == sum(len(p["videos"]) for p in run["key"]["pages"][who["pass"]]) - 1  # all but the check
    assert r.hemvip_users == {who[k]: run["raters"][k] for k in ("pass", "miss")}
    return r


def check_ratings_on_posted_sessions(record: Path) -> None:
    saves = _posted(record, "save")
    assert len(saves) == 2
    check_ratings_equal_the_browser(record, saves)


def check_ratings_on_the_export(record: Path, tmp: Path) -> None:
    run = load(record)
    export = json.loads((record / "output.json").read_text())
    assert isinstance(export, list) and len(export) == 2
    assert all({"_id", "testId", "userId", "participant", "trials"} <= set(s) for s in export)
    assert {s["testId"] for s in export} == {run["key"]["study"]}
    check_ratings_equal_the_browser(record, [record / "output.json"])
    # The command a researcher runs, with sessions of another HEMVIP test in the same export.
    other = dict(export[0], testId="another-test", _id="0" * 24)
    tmp.mkdir(parents=True, exist_ok=True)
    mixed = tmp / "output.json"
    mixed.write_text(json.dumps(export + [other]))
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "ratings", str(mixed), "--key",
                           str(record / "key.json"), "--out", str(tmp / "table")], cwd=ROOT, capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stderr
    assert "ignored 1 sessions of other HEMVIP tests" in done.stdout
    assert "1 participants kept, 1 dropped" in done.stdout
    summary = json.loads((tmp / "table" / "summary.json").read_text())
    assert summary["participants_kept"] == [participants(run)["pass"]]
    assert summary["sessions_ignored"] == 1


def _as_participant(session: dict, pid: str, *, pages: int | None = None) -> dict:
    """A copy of a saved session as if HEMVIP had served participant ``pid``'s config (its
    page ids), keeping the first ``pages`` video pages (None: all): a reload, a second go."""
    trials = [dict(t, id=f"{pid}{hemvip.PAGE_SEPARATOR}{t['id'].rsplit(hemvip.PAGE_SEPARATOR, 1)[1]}")
              for t in session["trials"]]
    return dict(session, _id=pid.lower() + "0" * 21, trials=trials[:pages] if pages else trials)


def check_one_person_weighs_once(record: Path, tmp: Path) -> None:
    """Issue 33: the "pass" rater's export session four times under their one HEMVIP userId, as
    a person who reloads and takes the test again leaves it (HEMVIP hands each visit another
    config): first an incomplete session (P03's config, one page), then the real one, then two
    complete ones as P03 and P04. ``ratings`` keeps the first complete session (the real one),
    drops the other three and prints each; trials of other page types are counted with why."""
    run = load(record)
    export = json.loads((record / "output.json").read_text())
    who = participants(run)
    first = next(s for s in export if s["userId"] == run["raters"]["pass"])
    second = next(s for s in export if s["userId"] != run["raters"]["pass"])
    others = sorted(set(json.loads((record / "key.json").read_text())["pages"]) - set(who.values()))[:2]
    real = dict(first, trials=first["trials"] + [
        dict(first["trials"][0], type=["video"]),  # a broken page type: skipped, counted
        {"id": "pc-1", "type": "videopc", "responses": []}])  # HEMVIP's pairwise page: not ratings
    sessions = [_as_participant(first, others[0], pages=1), real, _as_participant(first, others[0]),
                _as_participant(first, others[1]), second]
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / "output.json"
    path.write_text(json.dumps(sessions))
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "ratings", str(path), "--key",
                           str(record / "key.json"), "--out", str(tmp / "table")], cwd=ROOT, capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stderr
    assert "3 duplicate sessions dropped (one HEMVIP userId, one participant)" in done.stdout, done.stdout
    dropped = [line for line in done.stdout.splitlines() if line.startswith("dropped session ")]
    assert [line.split()[2] for line in dropped] == ["1", "3", "4"], dropped
    assert all(f"session 2 of {path}, kept as their first complete session" in line for line in dropped)
    assert "2 trials skipped: 1 because type [\"video\"] is not a page type (a list); " \
           "1 because type 'videopc' is no rating page" in done.stdout, done.stdout
    assert "1 participants kept, 1 dropped" in done.stdout  # the real one kept; "miss" failed its check
    summary = json.loads((tmp / "table" / "summary.json").read_text())
    assert summary["participants_kept"] == [who["pass"]] and len(summary["sessions_dropped"]) == 3
    assert summary["trials_skipped"] == {'type ["video"] is not a page type (a list)': 1,
                                         "type 'videopc' is no rating page": 1}
    print(done.stdout)


def check_failures_as_hemvip_handles_them(record: Path) -> None:
    """master posts every missed check to remoteFailService (main.py marks FAILED on the second);
    genea2022 and genea2023 count misses and post only past 1 and 2 of them, so one miss posts
    nothing. Nobody was marked FAILED, both sessions were saved."""
    run = load(record)
    fails = _posted(record, "fail")
    db = json.loads((record / "db.json").read_text())
    if run["branch"] == "master":
        assert [p.name.split("-")[1] for p in fails] == ["miss"]
        assert len(db.get("fail_responses", [])) == 1
    else:
        assert fails == [] and not db.get("fail_responses")
    assert sorted(s["status"] for s in db["status"]) == ["DONE", "DONE"]
    assert len(db["responses"]) == 2
