"""HEMVIP configurations per flavour, the video link map and its template (ddcccae_core.study.hemvip).

What HEMVIP's own code does with these files is the hemvip tier's (tests/hemvip)."""

import csv
import json
import subprocess
import sys
from types import SimpleNamespace

import pytest

from ddcccae_core import study as stimuli
from ddcccae_core.study import hemvip
from ddcccae_core.common.errors import StudyError
from tests.core.bad_input_cases import plan_toml
from tests.support import ROOT


@pytest.fixture
def plan_path(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(plan_toml(participants="count = 3"))
    return path


def links(path, ids, url="https://vimeo.com/{n}"):
    with path.open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["id", "file", "url"])
        for n, vid in enumerate(ids, 900000000):
            w.writerow([vid, f"videos/{vid}.mp4", url.format(n=n)])
    return path


def with_hemvip(plan_path, table: str):
    plan_path.write_text(plan_toml(participants="count = 3") + f"\n[hemvip]\n{table}\n")
    return plan_path


@pytest.mark.parametrize("flavour", hemvip.FLAVOURS)
def test_configs_per_flavour(plan_path, tmp_path, flavour):
    study = stimuli.expand(stimuli.load_plan(plan_path))
    with_hemvip(plan_path, f'flavour = "{flavour}"\nbase_url = "https://study.example.org/"\n'
                           f'video_urls = "links.csv"')
    links(tmp_path / "links.csv", study.key["stimuli"])
    stimuli.write_study(plan_path, tmp_path / "study", report=lambda *_: None)
    urls = {r["id"]: r["url"] for r in csv.DictReader((tmp_path / "links.csv").open())}
    for pid, pages in study.pages.items():
        cfg = json.loads((tmp_path / "study" / "hemvip" / f"{pid}.json").read_text())
        assert tuple(cfg) == hemvip.CONFIG_KEYS
        assert cfg["remoteService"] == "https://study.example.org/save"
        assert cfg["remoteFailService"] == "https://study.example.org/fail"
        assert cfg["showButtonPreviousPage"] is False and cfg["stopOnErrors"] is True and cfg["language"] == "en"
        video = [p for p in cfg["pages"] if p["type"] == "video"]
        assert [p["id"] for p in video] == [f"{pid}:{p['id']}" for p in pages]
        for page, planned in zip(video, pages):
            assert [s[1] for s in page["stimuli"]] == [urls[v] for v in planned["videos"]]
            for entry, vid in zip(page["stimuli"], planned["videos"]):
                check = study.key["stimuli"][vid]["attention_check"]
                if check is None:
                    assert entry == [vid, urls[vid]]
                elif flavour == "master":
                    assert entry == ["at", urls[vid], check["expected"]]
                elif flavour == "genea2022":  # VideoPage.js: /(?<=(attn_check_))[0-9]+/
                    assert entry == [f"{vid}_attn_check_{check['expected']}", urls[vid]]
                else:  # VideoPage.js: /(?<=(_att_))[a-zA-Z]+/, one of the five bands
                    assert entry == [f"{vid}_att_{hemvip.band(check['expected'])}", urls[vid]]
                    assert hemvip.band(check["expected"]) in hemvip.GENEA2023_BANDS


def test_genea2023_bands():
    assert [hemvip.band(s) for s in (0, 19.9, 20, 39, 40, 60, 79, 80, 100)] == [
        "bad", "bad", "poor", "poor", "fair", "good", "good", "excellent", "excellent"]
    # HEMVIP accepts every score within 2 of one its band's label was chosen for (at the band
    # starts 20, 40, 60, 80 not 3 below: ratings' own rule, the key's tolerance, still applies)
    for score in range(101):
        lo, hi = hemvip.GENEA2023_BANDS[hemvip.band(score)]
        assert lo < max(score - 2, 0) and min(score + 2, 100) < hi, score
    assert hemvip.GENEA2023_BANDS[hemvip.band(60)][0] == 57  # 57 = 60 - 3 is a miss for HEMVIP


@pytest.mark.parametrize("flavour", hemvip.FLAVOURS)
def test_every_flavour_refuses_links_vimeo_cannot_play(tmp_path, flavour):
    ids = ["aaaa", "bbbb"]
    path = links(tmp_path / "m.csv", ids, url="https://cdn.example.org/{n}.mp4")
    with pytest.raises(StudyError, match=f"not a Vimeo link; HEMVIP \\({flavour}\\) plays every video through the "
                                         "Vimeo player"):
        hemvip.read_video_map(path, ids, flavour=flavour)
    for good in ("https://vimeo.com/512537769", "https://player.vimeo.com/video/512537769?badge=0",
                 "https://vimeo.com/512537769/ab12cd34ef"):
        path.write_text(f"id,url\naaaa,{good}\nbbbb,{good}\n")
        assert hemvip.read_video_map(path, ids, flavour=flavour) == {"aaaa": good, "bbbb": good}


def test_an_id_hemvip_would_take_for_a_check_is_refused():
    plan = SimpleNamespace(name="s", instructions="i", question="q", source="p.toml")
    study = SimpleNamespace(plan=plan, pages={"P01": [{"id": "page-01", "videos": ["xattnxxxxxxx", "bbbb"]}]},
                            key={"stimuli": {"xattnxxxxxxx": {"attention_check": None}, "bbbb": {"attention_check": None}}})
    urls = {"xattnxxxxxxx": "https://vimeo.com/1", "bbbb": "https://vimeo.com/2"}
    assert hemvip.config(study, "P01", urls, hemvip.Settings("master"))["pages"][1]["stimuli"][0][0] == "xattnxxxxxxx"
    with pytest.raises(StudyError, match="reads as an attention check to HEMVIP genea2022"):
        hemvip.config(study, "P01", urls, hemvip.Settings("genea2022"))


def test_without_links_no_configs_and_the_plan_says_so(plan_path, tmp_path):
    lines = []
    stimuli.write_study(plan_path, tmp_path / "study", report=lines.append)
    assert "no HEMVIP configs until the videos have links (--video-urls MAP.csv" in lines[0]
    assert not list((tmp_path / "study").glob("hemvip/*.json"))


def test_map_template_lists_the_rendered_videos_and_plan_takes_it_back(plan_path, tmp_path):
    study = tmp_path / "study"
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "plan", str(plan_path), "--out", str(study)],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    jobs = stimuli.read_jobs(study / "jobs.json")
    for job in jobs[:-1]:  # every video but one rendered
        (study / job["output"]).parent.mkdir(exist_ok=True)
        (study / job["output"]).write_bytes(b"\0")
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "video-map", str(study), "--out",
                           str(tmp_path / "map.csv")], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert f"{len(jobs) - 1} videos; 1 not rendered yet" in done.stdout
    rows = list(csv.DictReader((tmp_path / "map.csv").open()))
    assert [(r["id"], r["file"], r["url"]) for r in rows] == [(j["id"], j["output"], "") for j in jobs[:-1]]
    # an upload script fills the url column; the one video still missing has no link yet
    links(tmp_path / "map.csv", [r["id"] for r in rows])
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "plan", str(plan_path), "--out", str(study),
                           "--video-urls", str(tmp_path / "map.csv")], cwd=ROOT, capture_output=True, text=True)
    missing = jobs[-1]["id"]
    seen = {v for pages in json.loads((study / "key.json").read_text())["pages"].values() for p in pages
            for v in p["videos"]}
    if missing in seen:
        assert done.returncode == 2 and done.stderr.count("\n") == 1
        assert f"no link for stimulus {missing}" in done.stderr
    else:  # an attention check nobody sees needs no link
        assert done.returncode == 0
    links(tmp_path / "map.csv", [j["id"] for j in jobs])
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "plan", str(plan_path), "--out", str(study),
                           "--video-urls", str(tmp_path / "map.csv")], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in (study / "hemvip").iterdir()) == ["P01.json", "P02.json", "P03.json"]


def test_the_key_holds_each_participants_pages(plan_path):
    study = stimuli.expand(stimuli.load_plan(plan_path))
    assert study.key["pages"] == study.pages
    # master's "at" is found again from the page id and these pages
    pid, pages = next(iter(study.pages.items()))
    page = next(p for p in pages if any(study.key["stimuli"][v]["attention_check"] for v in p["videos"]))
    vid = hemvip.resolve_stimulus("at", hemvip.page_id(pid, page["id"]), pid, study.key, "test")
    assert study.key["stimuli"][vid]["attention_check"] and vid in page["videos"]


@pytest.mark.parametrize("url, words", [
    ('https://vimeo.com/1"><script>alert(1)</script>', "holds '\"'"),
    ("https://vimeo.com/javascript:alert(1)", "path segment"),
    ("http://vimeo.com/1", "not an https:// address"),
    ("https://vimeo.com@evil.example/1", "user info .* go to 'evil.example'"),
    ("https://vimeo.com:443/1", "names a port"),
    ("https://vimeo.com/1#t=3", "fragment"),
    ("https://evil.example/vimeo.com/1", "not a Vimeo link"),
    ("https://vimeo.com.evil.example/1", "not a Vimeo link"),
    ("https://vimeo.com./1", "no valid host name"),
    ("https://vimeo.com/", "not the address of a Vimeo video"),
    ("https://vimeo.com/%2e%2e/1", "path segment"),
    ("https://vimeo.com/1\n", "holds '\\\\n'"),
    ("https://vimeo.com/1?a=<b>", "holds '<'"),
    ("https://vimeo.com/" + "1" * 3000, "more than 2048"),
    ("https://vimeo.com/1\u00e9", "not ASCII"),
])
def test_links_are_parsed_and_refused(url, words):
    """Issue 33: one parsed check (check_https_url) for every address HEMVIP is given."""
    with pytest.raises(StudyError, match=words):
        hemvip.check_url(url, "master", "map")


@pytest.mark.parametrize("base, words", [
    ("https://vimeo.com@evil.example", "user info"), ('https://study.example.org/"', "holds '\"'"),
    ("http://study.example.org", "not an https"), ("https://study.example.org/?x=1", "query"),
    ("https://[::1]/", "no valid host"), ("https://x.org:0", "port"), ("https://x.org:99999", "port"),
    ("https://x.org:", "only a host and a port"), ("study.example.org", "not an https"), (5, "must be text"),
])
def test_base_urls_are_parsed_and_refused(base, words):
    with pytest.raises(StudyError, match=words):
        hemvip.check_base_url(base)


def test_good_base_urls_and_links_pass():
    assert hemvip.check_base_url("") == ""
    assert hemvip.check_base_url("https://study.example.org/") == "https://study.example.org"
    assert hemvip.check_base_url("https://study.example.org:8443/hemvip") == "https://study.example.org:8443/hemvip"
    assert hemvip.check_base_url("https://127.0.0.1:8000") == "https://127.0.0.1:8000"
