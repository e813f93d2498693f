"""The built zip installed as a new user installs it: Edit > Preferences > Get Extensions >
Install from Disk, the path typed into Blender's file browser; it is enabled and registered.
(Disable, enable again and uninstall are tests/blender/test_extension.py's, on the wheel.)"""

import time

PACKAGE = "bl_ext.user_default.ddcccae_gestures"


def registered(st) -> bool:
    return bool(st["ddcccae_types"]) or st["scene_has_settings"] or PACKAGE in st["addons"]


def move_window(win, title: str, x: int, y: int) -> None:
    """Place a new Blender window on the screen (there is no window manager to do it)."""
    win.place_window(title, x, y)


def type_into(win, field, text: str) -> None:
    """Click a text field, replace what it holds with ``text``, confirm with Return."""
    win.click(field)
    time.sleep(0.3)
    win.key("ctrl+a", "BackSpace")
    win.type(text)
    win.key("Return")
    time.sleep(0.5)


def test_install_from_disk_through_preferences(open_window, gui_data, tmp_path):
    empty = tmp_path / "home"  # a user who never installed it: no preferences at all
    empty.mkdir()
    win = open_window("no_strip", home=empty)
    home = win.work / "home"
    assert not registered(win.state())
    time.sleep(2)
    win.shot("first start")
    win.move(400, 400)
    win.key("Escape")  # the first start's splash (quick setup) closes
    time.sleep(1)
    win.click(win.find("Edit", (0, 0, 300, 27)))
    win.click(win.find("Preferences", name="Edit menu"))
    time.sleep(1.5)
    move_window(win, "Preferences", 100, 60)
    win.click(win.find("Get Extensions"))
    win.click(win.find("Continue Offline"))
    repos = win.find("Repositories")
    win.click((repos.left + repos.width + 38, repos.center[1]))  # the menu button at its right
    win.click(win.find("Install from Disk", name="extensions menu"))
    time.sleep(1.5)
    move_window(win, "File View", 60, 40)
    directory = win.find("/gui/cases/", (300, 40, 520, 45), name="file browser")
    type_into(win, directory, "/gui/data/")
    field = (600, 643)  # the file name field, the browser's bottom row
    win.find(gui_data["zip"].name.rsplit("-", 1)[-1], (300, 40, 900, 600), name="the zip listed")
    type_into(win, field, gui_data["zip"].name)
    # The blue default button's white text is lost to OCR: it is the button right of Cancel.
    cancel = win.find("Cancel", (880, 620, 300, 45), name="install button")
    win.click((cancel.center[0] + 136, cancel.center[1]))
    st = win._wait(lambda: (lambda s: s if PACKAGE in s["addons"] else None)(win.state()), 60,
                   "the extension to be installed and enabled")
    assert st["ddcccae_types"] and st["scene_has_settings"], st["ddcccae_types"]
    win.shot("installed")
    assert (home / ".config").exists()

    # The Gestures tab is there in the main window's 3D View sidebar.
    left, top, width, height = win.region("VIEW_3D", "UI")
    win.find("Gestures", (left + width - 28, top, 28, height), rotate=-90, name="tab")
    assert "Traceback" not in win.console, win.console[-3000:]
