"""Generate Gestures clicked in the real window: on two characters, on a long strip (progress,
ESC, quitting), undone with Ctrl+Z, clicked twice, and refused with a reason in bad states."""

import re
import time
import wave

import pytest

from tests.gui import window as gw
from tests.gui.conftest import SPEECH


def panel_box(win):
    """Open the Gestures tab in the 3D View; the sidebar's box (screen pixels)."""
    return win.open_tab()


def generated_actions(state, before) -> list[str]:
    return sorted(set(state["actions"]) - set(before))


def click_generate(win, box):
    win.click(win.find("Generate Gestures", box, name="Generate button"))


def run_to_end(win, before_actions, timeout=180) -> dict:
    """Wait until Generate has made its action and no Gestures operator runs any more."""
    def done():
        st = win.state()
        return st if generated_actions(st, before_actions) and not win.running(st) else None
    return win._wait(done, timeout, "Generate Gestures to finish", interval=0.5)


def keyed(dump, armature=None) -> dict:
    arms = dump["armatures"]
    return arms[armature] if armature else next(iter(arms.values()))


@pytest.mark.parametrize("kind", ["genea", "robot"])
def test_generate_gestures_on_a_character(kind, open_window, installed_home):
    """Click the tab, click Generate Gestures: the status bar says what was keyed, the saved
    file holds the new action with keys over the strip's frames; no traceback."""
    win = open_window(kind)
    before = win.state()["actions"]
    box = panel_box(win)
    click_generate(win, box)
    # The report shows in the status bar for a few seconds once the run ends.
    report = win.find("keys", win.STATUS_BAR, timeout=120, name="status bar")
    st = run_to_end(win, before)
    win.shot("generated")
    assert "Traceback" not in win.console, win.console[-3000:]
    win.save()
    dump = gw.dump_blend(win.blend, installed_home)
    arm = keyed(dump)
    assert arm["action"] in generated_actions(st, before), (arm["action"], st["actions"])
    frames = sorted({k[0] for fc in arm["fcurves"] for k in fc["keys"]})
    rotation_curves = [fc for fc in arm["fcurves"] if "rotation" in fc["path"]]
    assert len(rotation_curves) >= 3 * 10, f"{len(rotation_curves)} rotation curves"
    # The keys span the strip: from frame 1 to 1 + its seconds x the scene's 24 fps, within
    # the 20 fps motion's step (24 / 20 frames) and Simplify's dropped end key.
    with wave.open(str(SPEECH)) as w:
        last = 1 + w.getnframes() / w.getframerate() * 24
    assert frames[0] == 1 and abs(frames[-1] - last) <= 3, (frames[0], frames[-1], last)
    assert report is not None
    # Simplify is on in the panel by default: far fewer keys than one per frame and curve.
    n_keys = sum(len(fc["keys"]) for fc in rotation_curves)
    assert n_keys < 0.5 * len(rotation_curves) * (frames[-1] - frames[0] + 1), n_keys
    assert re.search(r"Info: keyed \d+ bones, frames 1–\d+ of", win.console), win.console[-2000:]


def test_esc_mid_run_leaves_the_rig_as_before(open_window, installed_home):
    """On an 8-minute strip: the progress shows in the status bar mid-run (screenshot); ESC
    cancels; the saved file is exactly the file before the click."""
    win = open_window("genea", "long")
    before_dump = gw.dump_blend(win.blend, installed_home)
    before = win.state()["actions"]
    box = panel_box(win)
    click_generate(win, box)
    progress = win.find("Generating gestures", win.STATUS_BAR, timeout=60, name="mid-run")
    assert win.running(win.state()), "the run ended before ESC: make the long strip longer"
    win.move(500, 400)  # over the 3D View: the ESC goes to the window the pointer is in
    win.key("Escape")
    win.find("cancelled", win.STATUS_BAR, timeout=20, name="after ESC")
    st = win.wait_idle(60)
    assert generated_actions(st, before) == [], st["actions"]
    win.save()
    assert gw.dump_blend(win.blend, installed_home) == before_dump
    assert "Traceback" not in win.console, win.console[-3000:]
    assert progress is not None


def test_ctrl_z_undoes_a_finished_run_in_one_step(open_window, installed_home):
    win = open_window("genea")
    before_dump = gw.dump_blend(win.blend, installed_home)
    before = win.state()["actions"]
    box = panel_box(win)
    click_generate(win, box)
    run_to_end(win, before)
    win.move(500, 400)
    win.key("ctrl+z")
    win._wait(lambda: not generated_actions(win.state(), before), 30, "Ctrl+Z to undo the run")
    win.shot("after ctrl+z")
    win.save()
    assert gw.dump_blend(win.blend, installed_home) == before_dump
    assert "Traceback" not in win.console, win.console[-3000:]


def test_generate_clicked_twice_quickly_runs_once(open_window, installed_home):
    win = open_window("genea", "long")
    before = win.state()["actions"]
    box = panel_box(win)
    button = win.find("Generate Gestures", box, name="Generate button")
    win.click(button, double=True)
    st = run_to_end(win, before, timeout=300)
    assert len(generated_actions(st, before)) == 1, st["actions"]
    win.save()
    dump = gw.dump_blend(win.blend, installed_home)
    assert len(dump["actions"]) == len(before) + 1, dump["actions"]
    assert "Traceback" not in win.console, win.console[-3000:]


def test_quitting_mid_run_loses_nothing(open_window, installed_home):
    """Ctrl+Q while a run goes on: Blender asks about the unsaved file as always; "Don't Save"
    ends it; the file on disk is the one from before and the console has no traceback."""
    win = open_window("genea", "long")
    before_dump = gw.dump_blend(win.blend, installed_home)
    box = panel_box(win)
    click_generate(win, box)
    win.find("Generating gestures", win.STATUS_BAR, timeout=60, name="mid-run")
    assert win.running(win.state()), "the run ended before Ctrl+Q: make the long strip longer"
    win.move(500, 400)
    win._quitting = True
    win.key("ctrl+q")
    time.sleep(1.0)
    if win.alive():
        try:
            win.click(win.find("Don't Save", timeout=20, name="quit dialog"))
        except gw.GuiTimeout:
            if win.alive():
                raise
    assert win.wait_exit(60) == 0, win.console[-3000:]
    assert gw.dump_blend(win.blend, installed_home) == before_dump
    assert "Traceback" not in win.console, win.console[-3000:]


@pytest.mark.parametrize("kind, reason", [
    ("no_strip", "No sound strip"),
    ("muted", "is muted"),
    ("not_armature", "is a mesh"),
    ("no_map", "No bone map"),
    ("two_strips", "none active"),
])
def test_a_bad_state_says_why_and_changes_nothing(kind, reason, open_window, installed_home):
    """The panel says why Generate cannot run; clicking the greyed button changes nothing and
    puts no traceback on the console."""
    win = open_window(kind)
    before_dump = gw.dump_blend(win.blend, installed_home)
    box = panel_box(win)
    win.find(reason, box, name=f"reason {kind}")
    click_generate(win, box)
    time.sleep(1.5)
    win.shot("after the click")
    st = win.state()
    assert not win.running(st)
    assert st["actions"] == before_dump["actions"] and not st["is_dirty"], st
    assert "Traceback" not in win.console, win.console[-3000:]


@pytest.mark.parametrize("button, name", [("Export BVH", "gestures.bvh"), ("Render Preview", "preview.mp4")])
def test_output_through_its_file_browser(button, name, open_window, installed_home):
    """Generate, then Output > Export BVH / Render Preview: the file browser opens, the path is
    typed into its folder and file name fields, its confirm button writes the file there."""
    win = open_window("genea")
    before = win.state()["actions"]
    box = panel_box(win)
    click_generate(win, box)
    run_to_end(win, before)
    win.move(box[0] + 150, box[1] + 200)  # over the panel: it redraws without the run's line
    time.sleep(1.0)
    header = win.find("Output", box, where=lambda w: w.left < box[0] + 70, name="Output header",
                      steady=True)
    win.click(header)
    win.click(win.find(button, box, name="Output open", where=lambda w: w.top > header.top))
    win.place_window("File View", 60, 40)
    win.find("/gui/cases/gestures/", (460, 40, 350, 45), name="file browser")  # prefilled: the output folder
    # The browser placed at (60, 40): its folder field at the top, its file name field at the bottom.
    for field, text in (((600, 61), f"/gui/cases/{win.case}/"),
                        ((600, 643), name)):
        win.fill(field, text)
    cancel = win.find("Cancel", (880, 620, 300, 45), name="confirm button")
    win.click((cancel.center[0] + 136, cancel.center[1]))  # the blue default button right of Cancel
    out = win.work / name
    win._wait(lambda: out.exists() and out.stat().st_size > 0 and not win.running(win.state()),
              300, f"{name} to be written")
    time.sleep(1.0)
    with wave.open(str(SPEECH)) as w:
        seconds = w.getnframes() / w.getframerate()
    if name.endswith(".bvh"):
        text = out.read_text()
        assert text.startswith("HIERARCHY") and "\nMOTION\n" in text
        frames = int(re.search(r"Frames:\s*(\d+)", text).group(1))
        assert abs(frames - seconds * 20) <= 2, (frames, seconds)  # the model's 20 fps
    else:
        head = out.read_bytes()[:64]
        assert b"ftyp" in head, head  # an MP4 container
    assert "Traceback" not in win.console, win.console[-3000:]
