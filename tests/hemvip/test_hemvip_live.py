"""The live run (collected only with HEMVIP_DIR set, tests/hemvip/conftest.py): HEMVIP's own
main.py and front end, from the local copy, play the example study in Chromium; the record
it makes passes the same checks as the recorded fixtures. Any missing part is a failure."""

import os
from pathlib import Path

import pytest

from tests.hemvip import checks, live


@pytest.fixture(scope="module")
def parts():
    hemvip_dir = Path(os.environ["HEMVIP_DIR"])
    wanted = os.environ.get("HEMVIP_BRANCHES", " ".join(live.BRANCHES)).split()
    unknown = sorted(set(wanted) - set(live.BRANCHES))
    if unknown or not wanted:
        pytest.fail(f"HEMVIP_BRANCHES: {unknown or wanted} (known: {' '.join(live.BRANCHES)})", pytrace=False)
    try:
        return dict(hemvip_dir=hemvip_dir, commits=live.branch_commits(hemvip_dir, wanted), python=live.hemvip_python(),
                    player_js=live.player_js_path(), rate_x=live.playback_rate())
    except live.LiveError as err:
        pytest.fail(str(err), pytrace=False)


@pytest.fixture(scope="module")
def records(parts, tmp_path_factory):
    out = {}
    for branch, commit in parts["commits"].items():
        work = tmp_path_factory.mktemp(f"live-{branch}")
        try:
            live.record_branch(parts["hemvip_dir"], branch, commit, work / "run", work / "record",
                                             python=parts["python"], player_js=parts["player_js"],
                                             rate_x=parts["rate_x"])
        except live.LiveError as err:
            pytest.fail(f"{branch}: {err}", pytrace=False)
        out[branch] = work / "record"
    return out


def test_live_run_of_every_branch(records, tmp_path):
    for branch, record in records.items():
        checks.check_every_video_played(record)
        checks.check_configs_use_what_hemvip_reads(record)
        checks.check_plan_writes_these_configs(record, tmp_path / branch)
        checks.check_ratings_on_posted_sessions(record)
        checks.check_ratings_on_the_export(record, tmp_path / f"{branch}-export")
        checks.check_failures_as_hemvip_handles_them(record)
