"""The Gestures panel as drawn in the real window: whole labels at the default sidebar width,
both sidebars, a very narrow sidebar."""

import time

from tests.gui.window import Word

#: Every button and sub-panel header the panel shows, as it must read in full at the default
#: sidebar width and UI scale 1.0: sub-panel label -> the buttons inside it ("" = the main panel).
LABELS = {
    "": ["Generate Gestures", "Regenerate Range", "Key Pose"],
    "Style": [],
    "Timing": [],
    "Keys": ["Tolerance", "Keyed Poses"],  # (tesseract reads the checkbox's "Simplify" as
                                           # "Simplity" at this size; a cut would still show "…")
    "Output": ["Export BVH", "Render Preview"],
    "Bone Map": [],
    "Motion Library": ["Bundled (BEAT)", "From BVH", "From Actions", "Action as Gesture"],
    "Scene": ["Fill", "Generate All"],
    "Cues": ["No cues", "Add Cue"],  # (the scene has no markers: the line saying how to add one)
}
#: Texts that end with an ellipsis by design (a button that opens a file browser or dialog).
ELLIPSIS_BY_DESIGN = {"BVH…", "Actions…", "Gesture…", "BVH...", "Actions...", "Gesture..."}


def cut_words(words: list[Word]) -> list[str]:
    """Words Blender shortened to fit (it draws "…" where it cuts), as tesseract reads them."""
    return [w.text for w in words
            if ("…" in w.text or "..." in w.text) and w.text not in ELLIPSIS_BY_DESIGN]


def header_of(box):
    """A sub-panel header's label sits at the sidebar's left, after its arrow (property labels
    are right-aligned in the split layout)."""
    return lambda w: w.left < box[0] + 70


def check_labels(win, box, labels, name, timeout: float = 8.0) -> list[str]:
    """What is wrong with ``labels`` in ``box``: not read whole, or cut. Read again until all
    are right or ``timeout`` s have passed (the window redraws after a click in its own time)."""
    deadline = time.monotonic() + timeout
    cut = True
    while True:  # each read alternates the cut with the plain greys (window.Window.ocr)
        words = win.ocr(win.shot(name), box, cut=cut)
        cut = not cut
        problems = [f"{name}: '{label}' not read whole" for label in labels if win.phrase(words, label) is None]
        problems += [f"{name}: cut text {t!r}" for t in cut_words(words)]
        if not problems or time.monotonic() > deadline:
            return problems
        time.sleep(0.3)


def test_every_label_whole_at_the_default_width(open_window):
    """OCR of the sidebar at its default width, UI scale 1.0: every button's full label, no text
    cut with "…", in the main panel and in each sub-panel opened by a click on its header."""
    win = open_window("genea")
    st = win.state()
    assert st["ui_scale"] == 1.0
    box = win.open_tab()
    time.sleep(0.3)
    problems = check_labels(win, box, LABELS[""], "main panel")
    for header, labels in LABELS.items():
        if not header:
            continue
        try:
            found = win.find(header, box, where=header_of(box), timeout=8, name=f"header {header}")
        except AssertionError:
            problems.append(f"no sub-panel '{header}'")
            continue
        win.click(found)
        time.sleep(0.4)
        problems += check_labels(win, box, [header, *labels], f"open {header}")
        win.click(found)  # closed again, so the next header stays in view
        time.sleep(0.3)
    assert not problems, "\n".join(problems) + f"\nscreenshots: {win.shots}"
    assert "Traceback" not in win.console


def test_panel_in_the_sequencer_sidebar(open_window):
    """The same panel in the Video Sequencer's sidebar: its tab, Generate Gestures whole."""
    win = open_window("sequencer")
    box = win.open_tab(area="SEQUENCE_EDITOR")
    words = win.ocr(win.shot("sequencer panel"), box)
    missing = [label for label in LABELS[""] if win.phrase(words, label) is None]
    assert not missing, f"not read in the Sequencer's sidebar: {missing}; {win.last_shot}"
    assert "Traceback" not in win.console


def test_a_very_narrow_sidebar(open_window):
    """The sidebar's edge dragged in to a very narrow width: the panel still draws (no
    traceback) and widening it again shows every label whole."""
    win = open_window("genea")
    box = win.open_tab()
    left, top, width, height = box
    y = top + 60  # beside the Strip row: the overlapping region takes events only where it draws
    edge = 10  # the panels' left edge: the region overlaps the view, its resize handle is there
    win.drag((left + edge, y), (left + width - 50, y))
    narrow = win.region("VIEW_3D", "UI")
    win.shot("narrow")
    assert narrow[2] < width / 3, f"the sidebar was not made narrow: {narrow} (was {box})"
    assert "Traceback" not in win.console, win.console[-3000:]
    win.drag((narrow[0] + edge, y), (left + edge, y))
    wide = win.region("VIEW_3D", "UI")
    assert abs(wide[2] - width) <= 20, f"not widened again: {wide} (was {box})"
    problems = check_labels(win, wide, LABELS[""], "wide again")
    assert not problems, problems
    assert "Traceback" not in win.console, win.console[-3000:]
