"""A small study end to end: planned, rendered (N, M, the bundled model, mean pose, attention
checks), rated in the offline page in headless Chromium (locked sliders, real H.264 playback,
the downloaded results), and those results through the analysis."""

import json
from pathlib import Path
from urllib.parse import urlparse

import pytest
from playwright.sync_api import expect, sync_playwright

from ddcccae_core.study import rating_page, video
from ddcccae_core.research import ratings
from ddcccae_core import study as stimuli
from ddcccae_core.common.errors import GestureError
from tests.support import FIXTURES, batch, study_plan

WAV = FIXTURES / "beat_scott" / "2_scott_0_1_1.wav"
BVH = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

PLAN = study_plan(name="page-test", seed=99, segments=((5.0, 6.5), (20.0, 21.5)), attention=1)
SCORES = {"N": 81, "M": 47, "SB": 40, "MP": 12}


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    """The study planned and really rendered, as a researcher does it: `batch.py stimuli`
    (in its own process with the bpy wheel; this tier never imports bpy itself)."""
    out = tmp_path_factory.mktemp("study")
    plan = out / "plan.toml"
    plan.write_text(PLAN, encoding="utf-8")
    done = batch("stimuli", plan, "--out", out, "--jobs", "2")
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    study = stimuli.expand(stimuli.load_plan(plan))
    for job in study.jobs:  # every planned video, complete, named by its blinded id only
        assert video.is_complete(out / job["output"], duration_s=job["duration_s"], with_audio=True, fps=20)
    assert sorted(p.stem for p in (out / "videos").iterdir()) == sorted(j["id"] for j in study.jobs)
    return out, study


@pytest.fixture(scope="module")
def browser_context(tmp_path_factory):
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=CHROMIUM, headless=True,
            args=CHROMIUM_ARGS, accept_downloads=True)
        try:
            yield ctx
        finally:
            ctx.close()


def play_to_end(page, cell):
    """Play one video (4× speed keeps the test short) and wait for its 'ended' event."""
    cell.locator("video").evaluate("v => { v.playbackRate = 4; }")
    cell.locator("button.play").click()
    # Wait on the event itself (expect()'s polling back-off would add ~0.6 s per video).
    cell.locator("video").evaluate(
        "v => v.ended || new Promise(done => v.addEventListener('ended', () => done(true), {once: true}))")
    expect(cell.locator("button.play")).to_have_text("Play again")


def fill_in(page, out, study, pid, attention_offset, tmp_path, reload_after_first_page=False):
    """Rate every page as a participant would; returns the downloaded results file.
    ``reload_after_first_page``: reload the browser tab there, and resume."""
    key = study.key["stimuli"]
    page.goto("about:blank")  # a fresh load, not a same-document hash change
    page.goto(f"file://{out / 'rating_page.html'}#participant={pid}")
    expect(page.locator("#participant")).to_have_value(pid)
    page.click("#begin")
    n_pages = len(study.pages[pid])
    for index in range(n_pages):
        expect(page.locator("#page-title")).to_have_text(f"Page {index + 1} of {n_pages}")
        cells = page.locator(".cell")
        expect(cells).to_have_count(len(study.pages[pid][index]["videos"]))
        for i in range(cells.count()):
            cell = cells.nth(i)
            vid = cell.get_attribute("data-video")
            assert vid == study.pages[pid][index]["videos"][i]
            expect(cell.locator("input.score")).to_be_disabled()
            play_to_end(page, cell)
            expect(cell.locator("input.score")).to_be_enabled()
            check = key[vid]["attention_check"]
            score = check["expected"] + attention_offset if check else SCORES[key[vid]["condition"]]
            cell.locator("input.score").fill(str(score))
            if i < cells.count() - 1:
                expect(page.locator("#next")).to_be_disabled()
        expect(page.locator("#next")).to_be_enabled()
        if index < n_pages - 1:
            page.click("#next")
            if reload_after_first_page and index == 0:
                page.reload()
                expect(page.locator("#resume-note")).to_have_text(
                    f"Saved progress for {pid}: 1 of {n_pages} pages done; Start continues there.")
                page.click("#begin")
    with page.expect_download() as download:
        page.click("#next")
    path = tmp_path / f"{pid}.json"
    download.value.save_as(path)
    assert download.value.suggested_filename == f"ratings_page-test_{pid}.json"
    expect(page.locator("#done")).to_be_visible()
    return path


def test_rating_page_in_chromium_end_to_end(study_dir, browser_context, tmp_path):
    out, study = study_dir
    page = browser_context.new_page()
    requests = []
    page.on("request", lambda req: requests.append(req.url))
    errors = []
    page.on("pageerror", lambda err: errors.append(str(err)))

    # Locked until played to the end: a half-watched video does not unlock its slider.
    page.goto(f"file://{out / 'rating_page.html'}#participant=P01")
    page.click("#begin")
    first = page.locator(".cell").first
    expect(page.locator(".cell input.score")).to_have_count(len(study.pages["P01"][0]["videos"]))
    for slider in page.locator(".cell input.score").all():
        expect(slider).to_be_disabled()
    first.locator("button.play").click()
    page.wait_for_function("() => document.querySelector('.cell video').currentTime > 0.2")
    first.locator("video").evaluate("v => v.pause()")
    expect(first.locator("input.score")).to_be_disabled()
    expect(page.locator("#next")).to_be_disabled()
    assert "Play every video to the end" in page.locator("#status").text_content()

    # Leaving mid-study asks first (the ratings are not saved yet).
    dialogs = []
    page.on("dialog", lambda d: (dialogs.append(d.type), d.accept()))
    good = fill_in(page, out, study, "P01", attention_offset=1, tmp_path=tmp_path)   # within ±3
    assert dialogs == ["beforeunload"]
    bad = fill_in(page, out, study, "P02", attention_offset=25, tmp_path=tmp_path,   # fails the check
                  reload_after_first_page=True)
    assert dialogs == ["beforeunload"] * 2  # asked before the reload; finished studies leave freely
    assert len(json.loads(bad.read_text())["trials"]) == 2  # the page before the reload is kept

    # A finished participant's file can be saved again after a reload.
    page.reload()
    expect(page.locator("#resume-note")).to_have_text("P02 has finished: Start shows the ratings file again.")
    page.click("#begin")
    expect(page.locator("#done")).to_be_visible()
    with page.expect_download() as again:
        page.click("#save-again")
    assert json.loads(Path(again.value.path()).read_text()) == json.loads(bad.read_text())
    assert errors == []
    schemes = {urlparse(u).scheme for u in requests}
    assert "file" in schemes and schemes <= {"file", "about", "blob", "data"}  # offline: no http(s)

    result = json.loads(good.read_text())
    assert result["format"] == "ddcccae-ratings" and result["participant"] == "P01"
    assert [t["page"] for t in result["trials"]] == ["page-01", "page-02"]
    for trial, planned in zip(result["trials"], study.pages["P01"]):
        assert [s["video"] for s in trial["stimuli"]] == planned["videos"]
        assert all(s["ended"] and s["plays"] >= 1 for s in trial["stimuli"])

    summary = ratings.run_ratings([good, bad], key_path=out / "key.json", out=tmp_path / "analysis",
                                  report=lambda *_: None)
    assert summary["participants_kept"] == ["P01"] and list(summary["participants_dropped"]) == ["P02"]
    table = {row["condition"]: row for row in summary["table"]}
    for cond, score in SCORES.items():
        assert table[cond]["n"] == 2 and table[cond]["median"] == score and table[cond]["mean"] == score
    assert (tmp_path / "analysis" / "boxplot.png").stat().st_size > 1000


def test_a_missing_video_is_reported_on_the_page(study_dir, browser_context):
    out, study = study_dir
    missing = out / "videos" / f"{study.pages['P02'][0]['videos'][0]}.mp4"
    hidden = missing.with_suffix(".hidden")
    missing.rename(hidden)
    try:
        page = browser_context.new_page()
        page.goto(f"file://{out / 'rating_page.html'}#participant=P02")
        if page.locator("#restart").is_visible():  # P02's finished session from the test before
            page.click("#restart")
        page.click("#begin")
        expect(page.locator(".cell .error").first).to_have_text(f"video failed to load: videos/{missing.name}")
        expect(page.locator("#status")).to_contain_text("cannot be loaded")
        expect(page.locator("#next")).to_be_disabled()
        page.close()
    finally:
        hidden.rename(missing)


def test_page_embeds_its_config_safely(tmp_path):
    config = {"format": rating_page.PAGE_FORMAT, "version": 1, "study": "x</script><b>", "question": "q",
              "instructions": "i", "with_audio": False, "labels": list(stimuli.LABELS),
              "participants": {"P1": [{"id": "page-01", "videos": [{"id": "a", "src": "videos/a.mp4"}]}]}}
    html = rating_page.render_page(config)
    assert "x</script>" not in html and "x<\\/script>" in html
    assert "__STUDY_CONFIG__" not in html and "http" not in html.split("<body>")[1]  # no remote resources
    with pytest.raises(GestureError, match="no participants"):
        rating_page.render_page(dict(config, participants={}))
    with pytest.raises(GestureError, match="not a rating-page configuration"):
        rating_page.render_page({"format": "other"})
