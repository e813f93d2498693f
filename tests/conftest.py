"""Shared test set-up: the tier option and the path of the repository's own fixtures."""

import os
import shutil
import sys
from pathlib import Path

import pytest

from tests.support import FIXTURES


def pytest_addoption(parser):
    parser.addoption("--tier", default="core", help="test tier name (set by build.py test)")


@pytest.fixture(scope="session")
def fixtures() -> Path:
    """The folder of real test data copied into the repository (see tests/fixtures/README.md)."""
    return FIXTURES


_exit_status = {"value": 0}


def pytest_sessionfinish(session, exitstatus):
    _exit_status["value"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    # Before 5.0 the bpy wheel can fail at interpreter exit after everything has passed:
    # 4.5 may deadlock in its sound system, 4.2 may crash (SIGSEGV) freeing extension and
    # add-on data. Leave straight away with pytest's own status once all is reported.
    # os._exit skips Blender's own clean-up, which removes its session folder (blender_XXXXXX in
    # the temp folder): remove it here, or every test run leaves one behind.
    bpy = sys.modules.get("bpy")
    if bpy is not None and tuple(bpy.app.version[:2]) < (5, 0):
        tempdir = Path(bpy.app.tempdir)
        if tempdir.name.startswith("blender_"):
            shutil.rmtree(tempdir, ignore_errors=True)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_exit_status["value"])
