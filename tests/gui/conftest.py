"""The gui tier's session set-up: the built zip, the fixtures and the scenes, copied into the root.

Everything a case's Blender reads is under ``<root>/gui`` (``/gui`` inside the root):

    /gui/data/     the extension zip, the characters, the speech (copied from the repository)
    /gui/scripts/  blender_reporter.py, blender_scenes.py, blender_dump.py
    /gui/scenes/   the cases' .blend files, made once per session (blender_scenes.py)
    /gui/home/     a user folder with the zip installed and enabled (Blender's own
                   ``blender -c extension install-file``); each case starts from a copy
    /gui/cases/    one folder per case: its Blender's HOME, console, screenshots, saved files
"""

from __future__ import annotations

import shutil

import pytest

from tests.gui import window as gw
from tests.support import FIXTURES, GENEA2020_FBX, ROOT

DATA = gw.GUI_ROOT / "gui" / "data"
SCENES = gw.GUI_ROOT / "gui" / "scenes"
HOME = gw.GUI_ROOT / "gui" / "home"
SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"  # 3.2 s: a run ends within seconds
LONG_SPEECH_MINUTES = 8  # tiles of the BEAT minute: a run the ESC and mid-run shots catch


def pytest_collection_modifyitems(config, items):
    if config.getoption("--tier") != "gui":
        return
    stamp = gw.GUI_ROOT / ".packages.sha256"
    if not stamp.exists():
        pytest.exit(f"the gui tier needs its root {gw.GUI_ROOT}: run python3 build.py setup", 2)


@pytest.fixture(scope="session")
def gui_data() -> dict:
    """The zip and the fixtures, copied into the root; the long speech tiled with sox there."""
    shutil.rmtree(gw.GUI_ROOT / "gui", ignore_errors=True)
    shutil.rmtree(gw.SHOTS, ignore_errors=True)  # this run's screenshots only
    DATA.mkdir(parents=True)
    scripts = gw.GUI_ROOT / "gui" / "scripts"
    scripts.mkdir()
    for script in ("blender_reporter.py", "blender_scenes.py", "blender_dump.py"):
        shutil.copy(gw.HERE / script, scripts / script)
    zip_path = gw.build.build_extension(DATA, quiet=True)
    for src in (GENEA2020_FBX, FIXTURES / "rigs" / "RobotExpressive.glb", SPEECH,
                FIXTURES / "speech" / "2_scott_0_2_2.wav"):
        shutil.copy(src, DATA / src.name)
    long_wav = DATA / "long_speech.wav"
    gw.run_in_root(["sox", *[gw.inside(DATA / "2_scott_0_2_2.wav")] * LONG_SPEECH_MINUTES,
                    gw.inside(long_wav)], timeout=120)
    print(f"\ngui tier: screenshots go to {gw.SHOTS}")
    return {"zip": zip_path, "speech": DATA / SPEECH.name, "long": long_wav}


@pytest.fixture(scope="session")
def installed_home(gui_data) -> gw.Path:
    """A user folder with the zip installed and enabled by Blender's own extension command."""
    HOME.mkdir(parents=True, exist_ok=True)
    gw.blender_b(["--command", "extension", "install-file", "--repo", "user_default", "--enable",
                  gw.inside(gui_data["zip"])], home=HOME)
    return HOME


@pytest.fixture(scope="session")
def scene_file(gui_data, installed_home):
    """``scene_file(kind, audio="speech"|"long")``: the path of a scene made by blender_scenes.py
    (made once per session, copied per case so a case may save over it)."""
    made = {}

    def make(kind: str, audio: str = "speech") -> gw.Path:
        key = (kind, audio)
        if key not in made:
            SCENES.mkdir(parents=True, exist_ok=True)
            out = SCENES / f"{kind}-{audio}.blend"
            gw.blender_b(["--factory-startup", "--python", "/gui/scripts/blender_scenes.py", "--",
                          kind, gw.inside(out), gw.inside(gui_data[audio])], home=installed_home)
            made[key] = out
        return made[key]
    return make


@pytest.fixture
def open_window(request, scene_file, installed_home):
    """``open_window(kind, audio=..., home=...)``: a fresh Blender window on a copy of that
    scene (the case's own file, ``win.blend``), closed and killed when the case ends."""
    opened = []

    def start(kind: str | None = None, audio: str = "speech", *, home=installed_home) -> gw.Window:
        win = gw.Window(request.node.name, home=home)
        if kind is not None:
            win.work.mkdir(parents=True, exist_ok=True)
        blend = None
        if kind is not None:
            blend = gw.GUI_ROOT / "gui" / "cases" / f"{win.case}.blend"
            shutil.copy(scene_file(kind, audio), blend)
        win.blend = blend
        opened.append(win)
        return win.__enter__()

    yield start
    for win in opened:
        win.__exit__(None, None, None)


def pytest_terminal_summary(terminalreporter, config):
    if config.getoption("--tier") == "gui":
        terminalreporter.write_line(f"gui tier: screenshots of every case in {gw.SHOTS}")
