"""A real Blender window for the gui tier: Xvfb + Blender 4.3 in the Debian 13 root.

The root (``build.py setup``: :data:`build.GUI_ROOT`) holds Blender, Xvfb, xdotool, ImageMagick
and tesseract. Every program runs there with ``chroot`` inside its own mount namespace
(``unshare --mount``: /proc, /dev and /sys are mounted for it and vanish with it, so nothing
is left mounted on the host). The host side (pytest on .venv) only copies files in and out:
a case's folder is ``<root>/gui/<case>`` (``/gui/<case>`` inside).

How a case drives the window, as a person does:

- :meth:`Window.shot` takes a screenshot (ImageMagick ``import -window root``) and copies it
  to :data:`SHOTS`/<case>/;
- :meth:`Window.find` reads text off a screenshot with tesseract (word boxes, TSV) and gives
  the screen position of a phrase; :meth:`Window.click`, :meth:`Window.key` and
  :meth:`Window.type` send real X events with xdotool;
- :meth:`Window.state` asks the Blender-side reporter (``blender_reporter.py``) for what a
  screenshot cannot give reliably: region geometry, running modal operators, the mode.

Every wait is bounded; a case that times out fails with the path of its last screenshot, and
Blender is killed by its process group when the case ends, hung or not.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tests.support import ROOT

sys.path.insert(0, str(ROOT))
import build  # noqa: E402  (GUI_ROOT, defined once)

GUI_ROOT: Path = build.GUI_ROOT
#: Every case's screenshots: <SHOTS>/<case>/NN-name.png (kept after the run, failing or not).
SHOTS = Path(os.environ.get("GUI_SHOTS", ROOT / "out" / "gui"))
HERE = Path(__file__).resolve().parent
DISPLAY = ":99"
SCREEN = (1280, 800)  # the virtual screen; Blender's window fills it from (0, 0)

_IN_ROOT = ('set -e; R="$1"; shift; mount -t proc proc "$R/proc"; mount --rbind /dev "$R/dev"; '
            'mount --rbind /sys "$R/sys"; exec chroot "$R" "$@"')


def in_root(args: list[str], **env: str) -> list[str]:
    """The command line running ``args`` inside the root with only ``env`` (plus PATH, LANG)."""
    base = {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "LANG": "C.UTF-8", "DISPLAY": DISPLAY}
    base.update(env)
    return ["unshare", "--mount", "--propagation", "private", "sh", "-c", _IN_ROOT, "sh",
            str(GUI_ROOT), "/usr/bin/env", "-i", *(f"{k}={v}" for k, v in base.items()), *args]


def run_in_root(args: list[str], *, timeout: float = 120, check: bool = True, **env: str):
    done = subprocess.run(in_root(args, **env), capture_output=True, text=True, timeout=timeout)
    if check and done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    return done


def inside(path: Path) -> str:
    """A host path under the root as the root's programs see it."""
    return "/" + path.relative_to(GUI_ROOT).as_posix()


@dataclass
class Word:
    text: str
    left: int
    top: int
    width: int
    height: int
    line: tuple

    @property
    def center(self) -> tuple[int, int]:
        return self.left + self.width // 2, self.top + self.height // 2


def _norm(text: str) -> str:
    return re.sub(r"[^0-9a-z%°]", "", text.lower())


class GuiTimeout(AssertionError):
    pass


class Window:
    """One Blender process in one fresh X server, for one case (context manager)."""

    def __init__(self, case: str, blend: Path | None = None, *, home: Path | None = None,
                 timeout: float = 60.0):
        self.case = re.sub(r"[^A-Za-z0-9_.-]", "_", case)
        self.work = GUI_ROOT / "gui" / "cases" / self.case
        self.shots = SHOTS / self.case
        self.blend = blend
        self.home_template = home
        self.timeout = timeout
        self._n = 0
        self.last_shot: Path | None = None
        self._procs: list[subprocess.Popen] = []

    # -- life --------------------------------------------------------------------------
    def __enter__(self) -> "Window":
        shutil.rmtree(self.work, ignore_errors=True)
        shutil.rmtree(self.shots, ignore_errors=True)
        (self.work / "shots").mkdir(parents=True)
        self.shots.mkdir(parents=True)
        home = self.work / "home"
        if self.home_template is not None:
            shutil.copytree(self.home_template, home, symlinks=True)
        else:
            home.mkdir()
        for stale in (GUI_ROOT / "tmp" / ".X99-lock", GUI_ROOT / "tmp" / ".X11-unix" / "X99"):
            stale.unlink(missing_ok=True)
        self.xvfb = self._spawn(["Xvfb", DISPLAY, "-screen", "0", f"{SCREEN[0]}x{SCREEN[1]}x24",
                                 "-nolisten", "tcp", "+extension", "GLX"], "xvfb.txt")
        self._wait(lambda: (GUI_ROOT / "tmp" / ".X11-unix" / "X99").exists(), 20, "Xvfb to start")
        args = ["blender", "--window-geometry", "0", "0", str(SCREEN[0]), str(SCREEN[1]),
                "--python", "/gui/scripts/blender_reporter.py"]
        if self.blend is not None:
            args.append(inside(self.blend) if self.blend.is_relative_to(GUI_ROOT) else str(self.blend))
        self.console_path = self.work / "console.txt"
        self.blender = self._spawn(args, "console.txt", HOME=inside(home), GUI_WORK=inside(self.work),
                                   LIBGL_ALWAYS_SOFTWARE="1", GALLIUM_DRIVER="llvmpipe",
                                   XDG_RUNTIME_DIR=inside(self.work))
        self.state()  # the window is up and the reporter answers
        return self

    def __exit__(self, *exc) -> None:
        with contextlib.suppress(Exception):
            self.shot("last")
        for proc in reversed(self._procs):
            self._kill(proc)
        shutil.copy(self.console_path, self.shots / "console.txt")

    def _spawn(self, args, log_name, **env) -> subprocess.Popen:
        log = open(self.work / log_name, "wb")
        proc = subprocess.Popen(in_root(args, **env), stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        log.close()
        self._procs.append(proc)
        return proc

    @staticmethod
    def _kill(proc: subprocess.Popen) -> None:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)

    def alive(self) -> bool:
        return self.blender.poll() is None

    def wait_exit(self, timeout: float) -> int:
        self._wait(lambda: not self.alive(), timeout, "Blender to quit")
        return self.blender.returncode

    @property
    def console(self) -> str:
        """Everything Blender printed (stdout and stderr), so far."""
        return self.console_path.read_text(errors="replace")

    def _wait(self, ready, timeout: float, what: str, interval: float = 0.2):
        deadline = time.monotonic() + timeout
        while True:
            value = ready()
            if value:
                return value
            if self._procs and self.blender_dead():
                raise GuiTimeout(f"Blender exited while waiting for {what}; console:\n{self.console[-3000:]}")
            if time.monotonic() > deadline:
                with contextlib.suppress(Exception):
                    self.shot("timeout")
                raise GuiTimeout(f"timed out after {timeout:.0f} s waiting for {what}; "
                                 f"last screenshot {self.last_shot}")
            time.sleep(interval)

    def blender_dead(self) -> bool:
        return hasattr(self, "blender") and self.blender.poll() is not None and not getattr(self, "_quitting", False)

    # -- reading the window ------------------------------------------------------------
    def state(self, timeout: float | None = None) -> dict:
        """The reporter's answer (``blender_reporter.state``), fresh."""
        state_file = self.work / "state.json"
        state_file.unlink(missing_ok=True)
        (self.work / "request").write_text("")
        self._wait(state_file.exists, timeout or self.timeout, "Blender's state report")
        return json.loads(state_file.read_text())

    def region(self, area_type: str, region_type: str = "UI", window: int = 0) -> tuple[int, int, int, int]:
        """``(left, top, width, height)`` of a region in screen pixels (origin top-left)."""
        win = self.state()["windows"][window]
        for area in win["areas"]:
            if area["type"] == area_type:
                for reg in area["regions"]:
                    if reg["type"] == region_type and reg["width"] > 1:
                        return (win["x"] + reg["x"], SCREEN[1] - win["y"] - reg["y"] - reg["height"],
                                reg["width"], reg["height"])
        raise AssertionError(f"no {area_type}/{region_type} region shown: {win['areas']}")

    def shot(self, name: str) -> Path:
        """A screenshot of the whole screen, also copied to SHOTS/<case>/NN-name.png."""
        self._n += 1
        file = f"{self._n:02d}-{re.sub(r'[^A-Za-z0-9_-]', '_', name)}.png"
        target = self.work / "shots" / file
        run_in_root(["import", "-window", "root", inside(target)], timeout=30)
        shutil.copy(target, self.shots / file)
        self.last_shot = self.shots / file
        return target

    def ocr(self, shot: Path, box: tuple[int, int, int, int] | None = None, *, scale: int = 3,
            rotate: int = 0, cut: bool = True) -> list[Word]:
        """Words tesseract reads in ``shot`` (inside ``box``: left, top, width, height), in
        screen pixels. Blender's dark theme draws light text (greyed text too, at about 60 %)
        on backgrounds below 35 %, so the crop is enlarged, cut at 40 % and inverted: black
        text on white, as tesseract reads best (the view's grid behind the sidebar drops out).
        White text on a blue (default, highlighted) button is lost in that cut: ``cut=False``
        only inverts and stretches the greys instead."""
        left, top, width, height = box or (0, 0, *SCREEN)
        prep = shot.with_suffix(".ocr.png")
        ops = ["-crop", f"{width}x{height}+{left}+{top}", "+repage"]
        if rotate:
            ops += ["-rotate", str(rotate)]
        ops += ["-colorspace", "Gray", "-resize", f"{scale * 100}%"]
        ops += ["-threshold", "40%", "-negate"] if cut else ["-negate", "-normalize"]
        run_in_root(["convert", inside(shot), *ops, inside(prep)], timeout=30)
        out = run_in_root(["tesseract", inside(prep), "-", "--psm", "11", "tsv"], timeout=60,
                          OMP_THREAD_LIMIT="1").stdout
        words = []
        for row in csv.DictReader(io.StringIO(out), delimiter="\t", quoting=csv.QUOTE_NONE):
            text = (row.get("text") or "").strip()
            if row.get("level") != "5" or not text:
                continue
            x, y, w, h = (int(row[k]) // scale for k in ("left", "top", "width", "height"))
            if rotate == 90:  # the crop was turned clockwise: (x', y') was (y', H - x')
                x, y, w, h = y, height - x - w, h, w
            elif rotate in (-90, 270):  # turned anticlockwise: (x', y') was (W - y', x')
                x, y, w, h = width - y - h, x, h, w
            x, y = left + x, top + y
            words.append(Word(text, x, y, w, h, (row["block_num"], row["par_num"], row["line_num"])))
        return words

    @staticmethod
    def phrase(words: list[Word], text: str, where=None) -> Word | None:
        """The box of ``text`` (one or more words, punctuation ignored) read on one line; the
        first one ``where(word)`` accepts, when given."""
        want = [_norm(t) for t in text.split() if _norm(t)]

        def same(i, read, wanted):
            # An icon or checkbox just left of the text is read as a letter or two glued on
            # to the first word ("xGenerate"); the word itself must still be there whole.
            read = _norm(read)
            return read == wanted or (i == 0 and read.endswith(wanted) and len(read) - len(wanted) <= 2)

        for i, w in enumerate(words):
            run = words[i:i + len(want)]
            if len(run) == len(want) and all(same(j, r.text, t) for j, (r, t) in enumerate(zip(run, want))) \
                    and len({r.line for r in run}) == 1:
                right = max(r.left + r.width for r in run)
                bottom = max(r.top + r.height for r in run)
                found = Word(text, run[0].left, min(r.top for r in run), right - run[0].left,
                             bottom - min(r.top for r in run), run[0].line)
                if where is None or where(found):
                    return found
        return None

    def find(self, text: str, box=None, *, timeout: float | None = None, rotate: int = 0,
             name: str = "", where=None, steady: bool = False) -> Word:
        """Wait until ``text`` can be read on the screen (in ``box``); its box. ``steady``: read
        at the same place (within 2 px) twice in a row, for a layout that moves when Blender
        redraws it in its own time (the panel's rows after a run, the run's line gone): a
        click aimed at the place read on the frame before would land on the row below."""
        found = {"n": 0, "last": None}

        def look():
            found["n"] += 1  # every other look reads the greys without the cut (blue buttons)
            words = self.ocr(self.shot(name or f"find {text}"), box, rotate=rotate, cut=found["n"] % 2 == 1)
            found["words"] = words
            hit = self.phrase(words, text, where)
            if not steady or hit is None:
                return hit
            last, found["last"] = found["last"], hit
            same = last is not None and abs(last.left - hit.left) <= 2 and abs(last.top - hit.top) <= 2
            return hit if same else None

        try:
            return self._wait(look, timeout or self.timeout, f"'{text}' on the screen", interval=0.5)
        except GuiTimeout as err:
            read = " ".join(w.text for w in found.get("words", []))
            raise GuiTimeout(f"{err}\nread instead: {read[:1500]}") from None

    def gone(self, text: str, box=None, *, timeout: float | None = None, rotate: int = 0,
             name: str = "") -> None:
        """Wait until ``text`` cannot be read in ``box``: not in two reads in a row, one with
        the cut and one without (so one read that misses a word does not count as gone)."""
        misses = {"n": 0, "look": 0}

        def absent():
            misses["look"] += 1
            words = self.ocr(self.shot(name or f"gone {text}"), box, rotate=rotate, cut=misses["look"] % 2 == 1)
            misses["n"] = 0 if self.phrase(words, text) is not None else misses["n"] + 1
            return misses["n"] >= 2

        self._wait(absent, timeout or self.timeout, f"'{text}' to go from the screen", interval=0.5)

    def text(self, box=None, name: str = "read") -> str:
        """All words read in ``box`` of a fresh screenshot, one string."""
        return " ".join(w.text for w in self.ocr(self.shot(name), box))

    # -- acting on it: real X events -------------------------------------------------
    def xdo(self, *args: str) -> None:
        run_in_root(["xdotool", *args], timeout=30)

    def move(self, x: int, y: int) -> None:
        self.xdo("mousemove", "--sync", str(x), str(y))

    def arrive(self, x: int, y: int) -> None:
        """Bring the pointer to (x, y) with a motion event there, and let Blender take it.

        Blender makes the button under the pointer active on a mouse *motion* event only; a
        press with no motion before it, over a button drawn anew since the pointer last moved
        (the list redrawn after the click before, at the same place), is not taken by the
        button: measured, it took effect some 15 s later, or not within a short wait at all.
        So the pointer always comes from a pixel beside the target, even if it is there."""
        beside = x + 3 if x + 3 < SCREEN[0] else x - 3
        self.xdo("mousemove", "--sync", str(beside), str(y), "sleep", "0.05", "mousemove", "--sync", str(x), str(y))
        time.sleep(0.2)  # Blender highlights the button under the pointer before the press

    def click(self, target, button: int = 1, *, double: bool = False) -> None:
        """Click at ``target``: a :class:`Word` (its centre), an (x, y), or a text to find first.
        The button is held 50 ms, as a hand holds it; ``double``: two clicks 80 ms apart."""
        if isinstance(target, str):
            target = self.find(target)
        x, y = target.center if isinstance(target, Word) else target
        self.arrive(x, y)
        if double:
            self.xdo("click", "--repeat", "2", "--delay", "80", str(button))
        else:
            self.xdo("mousedown", str(button), "sleep", "0.05", "mouseup", str(button))

    def fill(self, field, text: str) -> None:
        """Click a text field at ``field``, replace what it holds with ``text``, confirm with Return."""
        self.click(field)
        time.sleep(0.3)
        self.key("ctrl+a", "BackSpace")
        self.type(text)
        self.key("Return")
        time.sleep(0.5)

    def drag(self, start: tuple[int, int], end: tuple[int, int], steps: int = 12) -> None:
        """Press the left button at ``start``, move in ``steps`` to ``end``, release."""
        self.arrive(*start)
        self.xdo("mousedown", "1")
        for i in range(1, steps + 1):
            x = start[0] + (end[0] - start[0]) * i // steps
            y = start[1] + (end[1] - start[1]) * i // steps
            self.xdo("mousemove", str(x), str(y))
            time.sleep(0.03)
        self.xdo("mouseup", "1")
        time.sleep(0.3)

    def scroll(self, at: tuple[int, int], clicks: int) -> None:
        """Turn the mouse wheel over ``at``: ``clicks`` notches down (negative: up)."""
        self.arrive(*at)
        self.xdo("click", "--repeat", str(abs(clicks)), "--delay", "50", "5" if clicks > 0 else "4")
        time.sleep(0.3)

    def place_window(self, title: str, x: int, y: int, timeout: float = 20) -> None:
        """Move the newest Blender window (titled ``title``) to (x, y) of the screen, as a
        window manager would place it: without one, Blender may open it partly off-screen."""
        def placed():
            run_in_root(["xdotool", "search", "--name", title, "windowmove", "--sync", "%@", str(x), str(y)],
                        timeout=10, check=False)
            time.sleep(0.5)
            windows = self.state()["windows"]
            if len(windows) < 2:
                return False
            new = windows[-1]  # Blender's origin is the screen's bottom left
            return abs(new["x"] - x) <= 2 and abs(SCREEN[1] - new["y"] - new["height"] - y) <= 2
        self._wait(placed, timeout, f"the window '{title}' to be placed", interval=0.5)
        time.sleep(0.5)

    def key(self, *keys: str) -> None:
        """Press keys as xdotool names them: ``Escape``, ``ctrl+z``, ``Return``."""
        self.xdo("key", "--delay", "60", *keys)

    def type(self, text: str) -> None:
        self.xdo("type", "--delay", "15", text)

    def open_tab(self, tab: str = "Gestures", area: str = "VIEW_3D") -> tuple[int, int, int, int]:
        """Click the sidebar tab ``tab`` (its vertical label read off the tab strip); the sidebar's box."""
        left, top, width, height = self.region(area, "UI")
        strip = (left + width - 28, top, 28, height)
        self.click(self.find(tab, strip, rotate=-90, name=f"tab {tab}"))
        panel = (left, top, width - 28, 60)  # the tab's first panel header, at the top left
        self.find(tab, panel, name=f"tab {tab} open", where=lambda w: w.left < left + 70)
        return left, top, width, height

    STATUS_BAR = (0, SCREEN[1] - 27, SCREEN[0], 27)

    def status_bar(self, name: str = "status bar") -> str:
        """The text of the status bar (the window's bottom row: reports, progress, hints)."""
        return self.text((0, SCREEN[1] - 27, SCREEN[0], 27), name)

    def save(self, timeout: float = 60) -> dict:
        """Ctrl+S over the window (the file has its path: it saves at once); the state once saved."""
        self.key("ctrl+s")
        return self._wait(lambda: (lambda st: st if not st["is_dirty"] else None)(self.state()),
                          timeout, "the file to be saved", interval=0.3)

    @staticmethod
    def running(state: dict) -> list[str]:
        """The add-on's modal operators running in ``state`` (``ddcccae.generate_gestures``)."""
        return [op for w in state["windows"] for op in w["modal_operators"] if op.lower().startswith("ddcccae")]

    def wait_idle(self, timeout: float) -> dict:
        """Wait until no modal operator of the add-on runs; the state then."""
        def idle():
            st = self.state()
            return st if not self.running(st) else None
        return self._wait(idle, timeout, "the Gestures run to end", interval=0.3)


# -- set-up helpers, run once per session ----------------------------------------------
def blender_b(args: list[str], *, home: Path, timeout: float = 300) -> str:
    """``blender -b ARGS`` in the root with HOME ``home``; its console (fails on a non-zero exit)."""
    done = run_in_root(["blender", "-b", *args], timeout=timeout, HOME=inside(home))
    return done.stdout + done.stderr


def dump_blend(blend: Path, home: Path) -> dict:
    """What a saved .blend holds for the cases (``blender_dump.py``), read by the root's Blender."""
    out = blend.with_suffix(".dump.json")
    out.unlink(missing_ok=True)
    blender_b(["--factory-startup", inside(blend), "--python", "/gui/scripts/blender_dump.py", "--", inside(out)],
              home=home)
    return json.loads(out.read_text())
