"""The hemvip tier: HEMVIP's own code against the configs ``plan`` writes.

Always: the recorded runs in tests/fixtures/hemvip/ (test_hemvip_recorded.py). With
``HEMVIP_DIR`` set (a git clone of genea-workshop/hemvip; ``HEMVIP_PYTHON`` and
``HEMVIP_VIMEO_PLAYER`` too, see tests/hemvip/live.py): the live run as well
(test_hemvip_live.py), which fails with one line naming what is missing or broken.
The live run cannot run in CI: HEMVIP's code may not be committed here, and CI has no
network to fetch it (docs/stimuli.md, "Running a study on HEMVIP").
"""

import os

LIVE = bool(os.environ.get("HEMVIP_DIR"))
collect_ignore = [] if LIVE else ["test_hemvip_live.py"]


def pytest_collection_finish(session):
    # (a header hook would not be called: this conftest is read only once collection starts)
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line(f"hemvip live run: HEMVIP_DIR={os.environ['HEMVIP_DIR']}" if LIVE else
                            "hemvip live run: off (HEMVIP_DIR is not set); the recorded runs in "
                            "tests/fixtures/hemvip are tested")
