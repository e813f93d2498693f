"""The built zip installed as a new user installs it: Edit > Preferences > Get Extensions >
Install from Disk, the path typed into Blender's file browser; it is enabled and registered.
Then, in the same Preferences window, its checkbox in Add-ons clicked off (nothing of it stays
registered, the Gestures tab is gone), on again (registered, the tab is back), and Uninstall
from its row's menu in Get Extensions (nothing registered, its folder gone from the user's
extensions directory)."""

import time

PACKAGE = "bl_ext.user_default.ddcccae_gestures"
NAME = "D-DCCCAE Gestures"  # the manifest's name, as the Preferences lists it
#: Where Blender 4.3 installs a user extension, under the user's HOME.
INSTALLED = ".config/blender/4.3/extensions/user_default/ddcccae_gestures"


def registered(st) -> bool:
    return bool(st["ddcccae_types"]) or st["scene_has_settings"] or PACKAGE in st["addons"]


def wait_registered(win, want: bool, what: str) -> dict:
    """The reporter's state once the extension is (``want``) or is not registered at all."""
    def check():
        st = win.state()
        if want:
            whole = bool(st["ddcccae_types"]) and st["scene_has_settings"] and PACKAGE in st["addons"]
            return st if whole else None
        return st if not registered(st) else None
    return win._wait(check, 30, what, interval=0.3)


def tab_strip(win):
    """The main window's 3D View sidebar tab strip (its right 28 px), screen pixels."""
    left, top, width, height = win.region("VIEW_3D", "UI")
    return left + width - 28, top, 28, height


def open_section(win, nav, prefs, section: str, mark: str) -> None:
    """Click a Preferences section and wait until its own ``mark`` is drawn: until then the
    screen still shows the section before, whose rows (the extension's name among them) sit
    elsewhere, and a click aimed at them lands on something else."""
    win.click(win.find(section, nav, name=f"{section} section"))
    win.find(mark, prefs, name=f"{section} shown")


def test_install_disable_enable_uninstall_through_preferences(open_window, gui_data, tmp_path):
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
    win.place_window("Preferences", 100, 60)
    win.click(win.find("Get Extensions"))
    win.click(win.find("Continue Offline"))
    repos = win.find("Repositories")
    win.click((repos.left + repos.width + 38, repos.center[1]))  # the menu button at its right
    win.click(win.find("Install from Disk", name="extensions menu"))
    time.sleep(1.5)
    win.place_window("File View", 60, 40)
    directory = win.find("/gui/cases/", (300, 40, 520, 45), name="file browser")
    win.fill(directory, "/gui/data/")
    field = (600, 643)  # the file name field, the browser's bottom row
    win.find(gui_data["zip"].name.rsplit("-", 1)[-1], (300, 40, 900, 600), name="the zip listed")
    win.fill(field, gui_data["zip"].name)
    # The blue default button's white text is lost to OCR: it is the button right of Cancel.
    cancel = win.find("Cancel", (880, 620, 300, 45), name="install button")
    win.click((cancel.center[0] + 136, cancel.center[1]))
    st = win._wait(lambda: (lambda s: s if PACKAGE in s["addons"] else None)(win.state()), 60,
                   "the extension to be installed and enabled")
    assert st["ddcccae_types"] and st["scene_has_settings"], st["ddcccae_types"]
    win.shot("installed")
    assert (home / ".config").exists()

    # The Gestures tab is there in the main window's 3D View sidebar.
    win.find("Gestures", tab_strip(win), rotate=-90, name="tab")
    assert "Traceback" not in win.console, win.console[-3000:]

    # Add-ons: the extension's checkbox, left of its name, clicked off.
    prefs = win.region("PREFERENCES", "WINDOW", window=-1)
    nav = win.region("PREFERENCES", "NAVIGATION_BAR", window=-1)
    open_section(win, nav, prefs, "Add-ons", "Enabled Only")
    row = win.find(NAME, prefs, name="Add-ons list", where=lambda w: w.left < prefs[0] + 120)
    checkbox = (row.left - 16, row.center[1])
    win.click(checkbox)
    st = wait_registered(win, False, "the extension to be disabled")
    assert st["ddcccae_types"] == [] and not st["scene_has_settings"] and PACKAGE not in st["addons"], st
    win.gone("Gestures", tab_strip(win), rotate=-90, name="tab gone")
    assert (home / INSTALLED).is_dir()  # disabled, still installed

    # Clicked on again: registered again, the tab is back.
    win.click(checkbox)
    wait_registered(win, True, "the extension to be enabled again")
    win.find("Gestures", tab_strip(win), rotate=-90, name="tab back")

    # Get Extensions: Uninstall from the installed row's menu (the arrow at its right end).
    open_section(win, nav, prefs, "Get Extensions", "Installed")
    row = win.find(NAME, prefs, name="installed list", where=lambda w: w.left < prefs[0] + 120)
    win.click((prefs[0] + prefs[2] - 27, row.center[1]))
    win.click(win.find("Uninstall", prefs, name="extension menu"))
    st = wait_registered(win, False, "the extension to be uninstalled")
    assert st["ddcccae_types"] == [] and not st["scene_has_settings"] and PACKAGE not in st["addons"], st
    win._wait(lambda: not (home / INSTALLED).exists(), 30, "its folder to be removed")
    win.gone("Gestures", tab_strip(win), rotate=-90, name="tab gone again")
    win.gone(NAME, prefs, name="not listed")  # Get Extensions lists it no more
    assert "Traceback" not in win.console, win.console[-3000:]
