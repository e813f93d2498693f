# SPDX-License-Identifier: GPL-3.0-or-later
"""The life of one batch run: what it made and must remove (:data:`RUN`), the user's console
apart from Blender's messages (:data:`CONSOLE`, :func:`say`), progress lines, Ctrl-C and
SIGTERM at any moment (:func:`watch_signals`), outputs moved into place all or none
(:func:`outputs`), and how to start this command again in a child process."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import sys
import threading
import time
from pathlib import Path

#: The script users run; children (renderers, the import check) are started through it too.
SCRIPT = Path(__file__).resolve().parent.parent / "batch.py"


# ----------------------------------------------------------------------------- what a run leaves behind


class _Run:
    """What this run made and must not outlive it: temporary files and folders, and the
    renderer processes it started. :meth:`cleanup` removes them (at every exit, and from the
    signal watcher when the run is interrupted). Registration and cleanup share one lock, so
    an interrupt never lands half-way through moving the finished outputs into place."""

    def __init__(self):
        self.lock = threading.RLock()
        self.files: set[Path] = set()
        self.dirs: set[Path] = set()
        self.procs: set = set()

    def add_file(self, path) -> Path:
        with self.lock:
            self.files.add(Path(path))
        return Path(path)

    def add_dir(self, path) -> Path:
        with self.lock:
            self.dirs.add(Path(path))
        return Path(path)

    def cleanup(self) -> None:
        with self.lock:
            for proc in list(self.procs):
                with contextlib.suppress(OSError):
                    proc.kill()  # a renderer has nothing worth saving: its outputs are temporary
            for proc in list(self.procs):
                with contextlib.suppress(Exception):
                    proc.wait(timeout=5)
            self.procs.clear()
            # Claim files (``.lock``) last: removing one frees the job for another run, which
            # then writes the partial files this run is still removing.
            for path in sorted(self.files, key=lambda p: p.suffix == ".lock"):
                with contextlib.suppress(OSError):
                    path.unlink(missing_ok=True)
            for path in list(self.dirs):
                shutil.rmtree(path, ignore_errors=True)
            self.files.clear()
            self.dirs.clear()


RUN = _Run()


class _Console:
    """The user's terminal, kept apart from Blender's own messages (``Video append frame``,
    the FBX importer's warnings, Mesa's ``EGL Error``), which :meth:`capture` sends to a log
    file: Blender prints them from C and from Python to file descriptors 1 and 2, so those
    are redirected and the user's messages go to duplicates of the original ones."""

    def __init__(self):
        self.log: Path | None = None

    @property
    def out(self):
        return getattr(self, "_out", sys.stdout)

    @property
    def err(self):
        return getattr(self, "_err", sys.stderr)

    def capture(self, log: Path) -> None:
        """From now on fds 1 and 2 (and sys.stdout/stderr) write to ``log``. Not with
        DDCCCAE_DEBUG set, which shows everything as it comes."""
        if os.environ.get("DDCCCAE_DEBUG") or self.log is not None:
            return
        sys.stdout.flush()
        sys.stderr.flush()
        self._out = os.fdopen(os.dup(1), "w", buffering=1, encoding="utf-8", errors="replace")
        self._err = os.fdopen(os.dup(2), "w", buffering=1, encoding="utf-8", errors="replace")
        fd = os.open(RUN.add_file(log), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        self.log = log

    def flush_log(self) -> None:
        """Write out what Blender's C code still buffers for the log (os._exit would drop it)."""
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
            import ctypes

            ctypes.CDLL(None).fflush(None)


CONSOLE = _Console()


def say(*args, err: bool = False, **kwargs) -> None:
    """print() to the user (not to Blender's log)."""
    print(*args, file=CONSOLE.err if err else CONSOLE.out, flush=True, **kwargs)


class Progress:
    """One progress line for a stage: rewritten in place on a terminal; elsewhere (a log, a
    pipe) a plain line at the first update, then at most every 10 s, and one at the end."""

    def __init__(self, stage: str, unit: str = ""):
        self.stage, self.unit = stage, unit
        self.tty = CONSOLE.out.isatty()
        self.t0 = self.last = time.monotonic()
        self.width = 0
        self.updates = 0

    def _line(self, done: float, total: float) -> str:
        if self.unit:
            text = f"{self.stage}: {done:.0f}/{total:.0f} {self.unit}"
        else:
            text = f"{self.stage}: {100 * done / max(total, 1e-9):3.0f} %"
        elapsed = time.monotonic() - self.t0
        if 0 < done < total and elapsed > 1.0:
            text += f", about {elapsed / done * (total - done):.0f} s left"
        return text

    def update(self, done: float, total: float) -> None:
        now = time.monotonic()
        if self.tty:
            text = self._line(done, total)
            say("\r" + text.ljust(self.width), end="")
            self.width = len(text)
        elif (self.updates == 0 or now - self.last >= 10.0) and done < total:
            say(self._line(done, total))
        else:
            self.updates += 1
            return
        self.updates += 1
        self.last = now

    def note(self, message: str) -> None:
        """A line of its own while the stage runs (on a terminal: over the progress line,
        which the next update writes again below it)."""
        say(("\r" + message.ljust(self.width)) if self.tty else message)
        self.width = 0

    def close(self, note: str = "") -> None:
        text = f"{self.stage}: done in {time.monotonic() - self.t0:.1f} s{note}"
        say(("\r" + text.ljust(self.width)) if self.tty else text)


def import_bpy():
    """``import bpy``, and note Blender's session temporary folder (``blender_XXXXXX``),
    which Blender removes only on its own clean exit and this script's ``os._exit`` skips.
    Blender makes it inside a folder of this run's own (TMPDIR, set before the import), so
    that an interrupt during the import, before Blender has said where it is, still removes it."""
    import tempfile

    if "bpy" not in sys.modules:
        with RUN.lock:
            own = RUN.add_dir(tempfile.mkdtemp(prefix="ddcccae-batch-"))
        os.environ["TMPDIR"] = str(own)
    import bpy

    note_blender_tempdir()
    return bpy


def note_blender_tempdir() -> None:
    """Blender's session folder (``bpy.app.tempdir``, ``blender_XXXXXX``) as something this run
    removes, once bpy is imported: ``blender -b -P batch.py`` made it before this script
    started, so a Ctrl-C before :func:`import_bpy` (while the options are checked) removes it too."""
    bpy = sys.modules.get("bpy")
    tempdir = getattr(getattr(bpy, "app", None), "tempdir", "") if bpy is not None else ""
    if tempdir and Path(tempdir).name.startswith("blender_"):
        RUN.add_dir(tempdir)


_SIGNALS = {signal.SIGINT: (130, "interrupted"), signal.SIGTERM: (143, "terminated")}


def watch_signals() -> None:
    """Make Ctrl-C (and SIGTERM, as SLURM and Flamenco send) end the run at once, even in the
    middle of a render.

    ``bpy.ops.render.render`` runs in C for the whole animation, and Python runs its signal
    handlers only between bytecodes of the main thread, so a KeyboardInterrupt would wait for
    the render to end (and can be swallowed by Blender's callbacks). Blender releases the GIL
    while it renders, though, and Python's C-level handler writes each signal to the wakeup
    fd at once: a watcher thread blocked on that fd wakes, removes what the run made
    (:class:`_Run`), prints one line and leaves with 130 (143 for SIGTERM)."""
    if threading.current_thread() is not threading.main_thread():
        return
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    for sig in _SIGNALS:
        signal.signal(sig, lambda *_: None)  # the watcher thread does the work
    signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)

    def watch():
        sig = reader.recv(1)[0]
        status, word = _SIGNALS.get(sig, (128 + sig, "interrupted"))
        with RUN.lock:  # held to the end: the main thread makes nothing new after the clean-up
            RUN.cleanup()
            with contextlib.suppress(Exception):
                say()  # ends a progress line
            say(word, err=True)
            os._exit(status)

    threading.Thread(target=watch, name="batch-signal-watch", daemon=True).start()
    watch_signals.sockets = (reader, writer)  # kept open for the life of the process


@contextlib.contextmanager
def outputs():
    """Collect atomic outputs: ``add(path)`` gives the temporary path to write ``path``
    through (:func:`ddcccae_core.common.files.atomic_path`); all of them are moved into place
    together when the block ends normally, none when it raises."""
    from ...ddcccae_core.common import files

    with contextlib.ExitStack() as stack:
        def add(path) -> Path:
            tmp = stack.enter_context(files.atomic_path(path))
            RUN.add_file(tmp)
            RUN.add_file(f"{tmp}@")  # Blender saves a .blend as "<name>@", then renames it
            return tmp

        yield add
        with RUN.lock:  # an interrupt waits for the moves, so they happen all or none
            stack.close()


def finished(written, log_tmp: Path, log: Path, t0: float) -> int:
    """The end of a good run: say what was written, move Blender's log into place, exit 0."""
    for path in written:
        if path:
            say(f"wrote {path}")
    if CONSOLE.log is not None:
        CONSOLE.flush_log()
        with RUN.lock:
            os.replace(log_tmp, log)
            RUN.files.discard(log_tmp)
        say(f"Blender's messages: {log}")
    say(f"done in {time.monotonic() - t0:.1f} s")
    return 0


def batch_command(args: list[str]) -> list[str]:
    """How to start this script again with ``args``: inside a Blender executable, Blender
    itself; else this Python (with the bpy wheel)."""
    script = str(SCRIPT)
    binary = getattr(sys.modules["bpy"].app, "binary_path", "") if "bpy" in sys.modules else ""
    if binary:
        return [binary, "-b", "--factory-startup", "-P", script, "--", *args]
    return [sys.executable, script, *args]


def signal_name(returncode: int) -> str:
    try:
        return signal.Signals(-returncode).name
    except ValueError:
        return f"signal {-returncode}"
