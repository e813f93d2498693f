"""Directing a generated motion in the real window: a pose keyed in Pose Mode and kept by
Generate, a range regenerated over the preview range, the Scene sub-panel's Generate All on
two characters, Simplify on and off."""

import time

import pytest

from tests.gui import window as gw
from tests.gui.test_generate import click_generate, generated_actions, keyed, run_to_end

VIEW = (500, 400)  # a point over the 3D View: keys typed there go to it


def rotation_keys(arm, bone, frame) -> dict:
    """``{(path, index): [value, keyframe type]}`` of ``bone``'s rotation keys at ``frame``."""
    path = f'pose.bones["{bone}"].rotation'
    return {(fc["path"], fc["index"]): [k[1], k[3]]
            for fc in arm["fcurves"] if fc["path"].startswith(path)
            for k in fc["keys"] if k[0] == frame}


def test_key_pose_is_kept_by_generate(open_window, installed_home):
    """In Pose Mode, R X 30 Enter rotates the selected bone, Key Pose keys it; Generate (Keep
    Keyed Poses on by default) makes a motion that still has that key, the same, at its frame."""
    win = open_window("pose")
    start = gw.dump_blend(win.blend, installed_home)
    (bone,), frame = keyed(start)["selected_bones"], start["frame_current"]
    assert win.state()["mode"] == "POSE"
    box = win.open_tab()
    win.move(*VIEW)
    time.sleep(0.3)
    win.key("r", "x", "3", "0", "Return")
    time.sleep(0.5)
    win.shot("rotated")
    win.click(win.find("Key Pose", box, name="Key Pose button"))
    win.find("keyed a pose", win.STATUS_BAR, timeout=20, name="pose keyed")
    win.save()
    posed = gw.dump_blend(win.blend, installed_home)
    pose_keys = rotation_keys(keyed(posed), bone, frame)
    assert pose_keys, keyed(posed)["fcurves"]
    # R X 30: a 30° turn, so the quaternion's w is cos(15°) ≈ 0.966, not the rest pose's 1.
    w = [v for (path, i), (v, _) in pose_keys.items() if path.endswith("quaternion") and i == 0]
    assert w and abs(w[0] - 0.9659) < 0.01, pose_keys
    assert all(t == "KEYFRAME" for _, t in pose_keys.values()), pose_keys
    before = win.state()["actions"]
    click_generate(win, box)
    st = run_to_end(win, before)
    win.shot("generated")
    win.save()
    after = keyed(gw.dump_blend(win.blend, installed_home))
    assert after["action"] in generated_actions(st, before), (after["action"], st["actions"])
    assert rotation_keys(after, bone, frame) == pose_keys
    assert "Traceback" not in win.console, win.console[-3000:]


def test_regenerate_range_keeps_every_key_outside_the_preview_range(open_window, installed_home):
    """Generate, then Regenerate Range (the scene's preview range, set in the file): keys inside
    it change, every key outside it is exactly as before."""
    win = open_window("preview")
    box = win.open_tab()
    before = win.state()["actions"]
    click_generate(win, box)
    run_to_end(win, before)
    win.save()
    first_dump = gw.dump_blend(win.blend, installed_home)
    first = keyed(first_dump)
    win.move(box[0] + 150, box[1] + 200)
    time.sleep(1.0)
    win.click(win.find("Regenerate Range", box, name="Regenerate button"))
    win.find("regenerated", win.STATUS_BAR, timeout=120, name="regenerated")
    win.wait_idle(60)
    win.save()
    second = keyed(gw.dump_blend(win.blend, installed_home))
    a, b = first_dump["preview_range"]

    def split(arm):
        out, inside = {}, {}
        for fc in arm["fcurves"]:
            key = (fc["path"], fc["index"])
            out[key] = [k for k in fc["keys"] if k[0] < a or k[0] > b]
            inside[key] = [k for k in fc["keys"] if a <= k[0] <= b]
        return out, inside

    out1, in1 = split(first)
    out2, in2 = split(second)
    frames = {k[0] for keys in out1.values() for k in keys}
    assert min(frames) < a and max(frames) > b, (a, b, sorted(frames))  # keys on both sides
    assert out2 == out1  # exact: the keys outside are not rewritten
    assert in2 != in1, "Regenerate Range changed nothing inside the range"
    assert "Traceback" not in win.console, win.console[-3000:]


def test_scene_generate_all_keys_both_characters(open_window, installed_home):
    """Scene sub-panel on two characters (Alice, Bob, each with a strip of the same name): Fill
    pairs them (the status bar says so), Generate All gives each armature a new action with keys."""
    win = open_window("dialogue")
    start = gw.dump_blend(win.blend, installed_home)
    assert sorted(start["armatures"]) == ["Alice", "Bob"]
    box = win.open_tab()
    before = win.state()["actions"]
    header = win.find("Scene", box, where=lambda w: w.left < box[0] + 70, name="Scene header")
    win.click(header)
    win.click(win.find("Fill", box, name="Scene open", where=lambda w: w.top > header.top))
    win.find("2 pairs", win.STATUS_BAR, timeout=20, name="filled")
    win.scroll((box[0] + 150, box[1] + box[3] // 2), 15)  # Generate All is below the rows' options
    win.click(win.find("Generate All", box, name="Generate All"))

    def done():
        st = win.state()
        return st if len(generated_actions(st, before)) == 2 and not win.running(st) else None
    st = win._wait(done, 240, "Generate All to finish", interval=0.5)
    win.shot("generated")
    win.save()
    dump = gw.dump_blend(win.blend, installed_home)
    made = generated_actions(st, before)
    actions = {name: arm["action"] for name, arm in dump["armatures"].items()}
    assert sorted(actions.values()) == made, (actions, made)
    for name, arm in dump["armatures"].items():
        rotation_curves = [fc for fc in arm["fcurves"] if "rotation" in fc["path"] and fc["keys"]]
        assert len(rotation_curves) >= 3 * 10, (name, len(rotation_curves))
    assert "Traceback" not in win.console, win.console[-3000:]


@pytest.mark.parametrize("simplify", [True, False])
def test_simplify_on_and_off(simplify, open_window, installed_home):
    """Keys > Simplify (on by default): on, fewer keys than one per frame on every rotation
    curve; clicked off, a LINEAR key on every frame of the motion."""
    win = open_window("genea")
    box = win.open_tab()
    before = win.state()["actions"]
    header = win.find("Keys", box, where=lambda w: w.left < box[0] + 70, name="Keys header")
    win.click(header)
    tolerance = win.find("Tolerance", box, name="Keys open", where=lambda w: w.top > header.top)
    if not simplify:
        # The Simplify checkbox, one row above Tolerance, at the start of the value column
        # (its label is read "Simplity" at this size, so the row below is the landmark).
        win.click((tolerance.left + tolerance.width + 20, tolerance.center[1] - 22))
        time.sleep(0.5)
        win.shot("simplify off")
    click_generate(win, box)
    st = run_to_end(win, before)
    win.save()
    arm = keyed(gw.dump_blend(win.blend, installed_home))
    assert arm["action"] in generated_actions(st, before)
    curves = [fc for fc in arm["fcurves"] if "rotation" in fc["path"]]
    assert len(curves) >= 3 * 10, len(curves)
    frames = sorted({k[0] for fc in curves for k in fc["keys"]})
    span = frames[-1] - frames[0] + 1
    for fc in curves:
        if simplify:
            assert len(fc["keys"]) < span, (fc["path"], len(fc["keys"]), span)
        else:
            assert [k[0] for k in fc["keys"]] == frames and len(frames) == span, (fc["path"], len(fc["keys"]))
            assert {k[2] for k in fc["keys"]} == {"LINEAR"}, fc["path"]
    assert "Traceback" not in win.console, win.console[-3000:]


def test_motion_library_from_the_rigs_actions(open_window, installed_home):
    """Generate, then Motion Library > From Actions…: the dialog lists the rig's action, OK
    builds the library in the user folder (a .npz numpy reads without pickles) and the
    sub-panel lists it by name."""
    import numpy as np

    win = open_window("genea")
    box = win.open_tab()
    before = win.state()["actions"]
    click_generate(win, box)
    st = run_to_end(win, before)
    (action,) = generated_actions(st, before)
    win.move(box[0] + 150, box[1] + 200)  # over the panel: it redraws without the run's line
    time.sleep(1.0)
    header = win.find("Motion Library", box, where=lambda w: w.left < box[0] + 70, name="Library header",
                      steady=True)
    win.click(header)
    win.click(win.find("From Actions", box, name="Library open", where=lambda w: w.top > header.top))
    title = win.find("Library from Actions", name="dialog")
    win.find(action, name="dialog actions", where=lambda w: w.top > title.top)  # the rig's action, listed
    win.find("Cancel", name="dialog buttons", where=lambda w: w.top > title.top)
    win.move(title.center[0], title.center[1] + 40)  # over the dialog: Enter confirms it (its OK)
    win.key("Return")
    home = win.work / "home"

    def built():
        found = list(home.rglob("My motion.npz"))
        return found if found and not win.running(win.state()) else None
    (library,) = win._wait(built, 180, "the library to be written", interval=0.5)
    with np.load(library, allow_pickle=False) as data:
        assert data.files and all(data[k].size for k in data.files), data.files
    win.move(box[0] + 150, box[1] + 300)
    win.find("My motion", box, name="listed")
    assert "Traceback" not in win.console, win.console[-3000:]
