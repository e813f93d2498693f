"""HEMVIP's recorded runs (tests/fixtures/hemvip/<branch>/, README there): what HEMVIP's own
code played, posted and exported for the configs ``plan`` writes, against today's code."""

import pytest

from tests.hemvip import checks
from tests.support import FIXTURES

RECORDS = FIXTURES / "hemvip"
#: The branches the issue asks for at least, and the one recorded besides.
REQUIRED = ("master", "genea2023")
BRANCHES = sorted(p.name for p in RECORDS.iterdir() if (p / "run.json").is_file()) if RECORDS.is_dir() else []


def test_the_required_branches_are_recorded():
    assert set(REQUIRED) <= set(BRANCHES), f"tests/fixtures/hemvip has {BRANCHES}, needs {REQUIRED}"


@pytest.fixture(params=BRANCHES)
def record(request):
    return RECORDS / request.param


def test_plan_writes_the_configs_hemvip_played(record, tmp_path):
    checks.check_plan_writes_these_configs(record, tmp_path)


def test_configs_hold_every_key_hemvip_reads(record):
    checks.check_configs_use_what_hemvip_reads(record)


def test_hemvip_played_every_video_to_its_end(record):
    checks.check_every_video_played(record)


def test_ratings_on_the_sessions_hemvip_posted(record):
    checks.check_ratings_on_posted_sessions(record)


def test_ratings_on_hemvips_export(record, tmp_path):
    checks.check_ratings_on_the_export(record, tmp_path)


def test_one_person_with_four_sessions_weighs_once(record, tmp_path):
    checks.check_one_person_weighs_once(record, tmp_path)


def test_missed_check_as_hemvip_handles_it(record):
    checks.check_failures_as_hemvip_handles_them(record)
