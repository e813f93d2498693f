# SPDX-License-Identifier: GPL-3.0-or-later
"""Batch command line: the same work as the Gestures panel, without a user interface.

Inside Blender::

    blender -b [scene.blend] -P addon/batch.py -- generate --audio speech.wav --rig RIG --out out.blend \\
        [--preview out.mp4] [--bvh out.bvh]

With the ``bpy`` wheel from PyPI::

    .venv/bin/python addon/batch.py generate --audio speech.wav --rig RIG --out out.blend ...

Several characters, each with its own voice (docs/blender.md, "Scenes with several speakers")::

    .venv/bin/python addon/batch.py scene SCENE.toml --out scene.blend [--preview scene.mp4]

Stimuli for a perceptual test (docs/stimuli.md)::

    .venv/bin/python addon/batch.py stimuli PLAN.toml --out DIR [--jobs N] [--shard I/N]

On a SLURM cluster: write (and with --submit, submit) an array job of N tasks, one shard
each; --status lists the videos still missing (docs/stimuli.md, "On a cluster")::

    .venv/bin/python addon/batch.py stimuli PLAN.toml --out DIR --slurm N [--partition P] \\
        [--time HH:MM:SS] [--cpus-per-task C] [--mem M] [--blender PATH] [--submit]
    .venv/bin/python addon/batch.py stimuli PLAN.toml --out DIR --status

``--rig`` is the name of an armature object in the open .blend, or an FBX / glTF / GLB /
BVH file to import. Without a .blend (``--blend`` or ``blender -b scene.blend``) the run
starts from an empty scene: the saved file holds only the rig, its keys and the speech.
``--audio`` becomes a sound strip of the scene (so the saved .blend and the preview carry
the speech) where the Blender build has audio support; the PyPI 4.2 wheel has none, and
there the file is read directly.

Every option and output path is checked before any work starts; outputs are written to
temporary files beside their destinations and moved into place together only when all of
them are complete, so a failed or interrupted run leaves what was there as it was. Exit
status: 0 done; 2 a mistake in the input (one line ``error: <reason>`` on stderr); 1 the work
itself failed (a stimulus that would not render; the same one line); 130 interrupted
(Ctrl-C, one line ``interrupted``; 143 for SIGTERM, ``terminated``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import math
import os
import re
import shutil
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "ddcccae_gestures"

def load_extension():
    """The repository as the extension package (relative imports need a package)."""
    if PACKAGE in sys.modules:
        return sys.modules[PACKAGE]
    spec = importlib.util.spec_from_file_location(PACKAGE, ROOT / "__init__.py",
                                                  submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[PACKAGE] = module
    spec.loader.exec_module(module)
    return module


def _core(name: str):
    """A module of the extension's copy of ddcccae_core (no bpy)."""
    from importlib import import_module

    load_extension()
    return import_module(f"{PACKAGE}.ddcccae_core.{name}")


def _addon(name: str):
    from importlib import import_module

    load_extension()
    return import_module(f"{PACKAGE}.addon.{name}")


# ----------------------------------------------------------------------------- limits
# The allowed range of every number the batch command takes (docs/blender.md, "Batch").
# The frame rate and picture size bounds are the project's (ddcccae_core/common/limits.py); the
# frame bound is Blender's own (a scene frame lies in 0..MAXFRAME = 1048574).
_LIMITS = _core("common.limits")
FPS_RANGE = (_LIMITS.FPS_MIN, _LIMITS.FPS_MAX)  # frames per second
AMPLITUDE_RANGE = (0.0, 10.0)  # motion scale around the mean pose
FRAME_RANGE = (0, 1_048_574)  # a scene frame; the last keyed one must fit too
START_FRAME_RANGE = (_LIMITS.START_FRAME_MIN, _LIMITS.START_FRAME_MAX)  # negative frames are Blender's too
RESOLUTION_RANGE = (16, _LIMITS.MAX_RESOLUTION)  # preview width and height, pixels, even
JOBS_RANGE = (1, 64)  # renderer processes at once (each a Blender of ~0.3-1 GB)
#: A stimulus job whose renderer process dies (a signal, or an exit without an ``error:``
#: line) is started again at most this many times.
RETRIES = 2
RIG_SUFFIXES = (".fbx", ".glb", ".gltf", ".bvh")
#: What Blender's importers may allocate (address space) on top of an empty Blender, while a
#: rig or --blend file is first read in a child process (docs/limits.md): this much, plus so
#: many bytes per byte it reads (``rig_files.import_size``). A hostile file that claims
#: gigabytes fails there with a MemoryError; the GENEA 2020 character (2 MB) needs about
#: 150 MB, an FBX of a million-vertex mesh (29 MB, zlib-compressed arrays) 1.7 GB (60x).
IMPORT_MEMORY = 512 * 2 ** 20
IMPORT_MEMORY_PER_BYTE = 128
#: ... and so many seconds, plus 10 s per MB it reads.
IMPORT_SECONDS = 60.0


def _argv() -> list[str]:
    argv = sys.argv
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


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


class _Progress:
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


def _import_bpy():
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

    tempdir = getattr(bpy.app, "tempdir", "")
    if tempdir and Path(tempdir).name.startswith("blender_"):
        RUN.add_dir(tempdir)
    return bpy


_SIGNALS = {signal.SIGINT: (130, "interrupted"), signal.SIGTERM: (143, "terminated")}


def _watch_signals() -> None:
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
    _watch_signals.sockets = (reader, writer)  # kept open for the life of the process


@contextlib.contextmanager
def _outputs():
    """Collect atomic outputs: ``add(path)`` gives the temporary path to write ``path``
    through (:func:`ddcccae_core.common.files.atomic_path`); all of them are moved into place
    together when the block ends normally, none when it raises."""
    files = _core("common.files")
    with contextlib.ExitStack() as stack:
        def add(path) -> Path:
            tmp = stack.enter_context(files.atomic_path(path))
            RUN.add_file(tmp)
            RUN.add_file(f"{tmp}@")  # Blender saves a .blend as "<name>@", then renames it
            return tmp

        yield add
        with RUN.lock:  # an interrupt waits for the moves, so they happen all or none
            stack.close()


# ----------------------------------------------------------------------------- the parser


class UsageError(Exception):
    """A command line argparse refuses (exit 2, one line)."""


class StimuliFailed(Exception):
    """Some stimuli did not render although the study was fine (exit 1)."""


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        # a negative number is a value (--start-frame -2e6, --amplitude -1e30), refused by its range
        self._negative_number_matcher = _LIMITS.NEGATIVE_NUMBER

    def error(self, message):  # argparse prints the usage and exits; one line is the rule here
        raise UsageError(f"{self.prog}: {message}")


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 640x360, not {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="batch.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="speech -> gesture keys on a rig -> .blend (+ MP4, BVH)")
    g.add_argument("--audio", required=True, help="speech audio file (any format Blender plays)")
    g.add_argument("--rig", required=True, help="armature object name, or an FBX/glTF/GLB/BVH file")
    g.add_argument("--out", required=True, help="the .blend to write")
    g.add_argument("--preview", help="also render a preview MP4 here")
    g.add_argument("--bvh", help="also export the motion as a Trinity-skeleton BVH at 20 fps here")
    g.add_argument("--blend", help="open this .blend first (same as passing it to blender)")
    g.add_argument("--model", default="", help="model folder (default: the bundled model)")
    g.add_argument("--bone-map", default="", help="bone map preset name or .json file (default: auto-detect)")
    g.add_argument("--fps", type=float, help="scene frame rate, %g to %g (default: the scene's)" % FPS_RANGE)
    g.add_argument("--start-frame", type=float,
                   help="first keyed frame, %d to %d (default: the scene start)" % START_FRAME_RANGE)
    g.add_argument("--amplitude", type=float, default=1.0,
                   help="motion scale around the mean pose, %g to %g (default 1)" % AMPLITUDE_RANGE)
    g.add_argument("--no-smoothing", action="store_true", help="skip the post-filter")
    g.add_argument("--bones", choices=["ALL", "ARMS", "NO_HEAD"], default="ALL")
    g.add_argument("--style", default="matched",
                   help="matched (default: motion matching on a library) or model (the model's output as it is)")
    g.add_argument("--library", default="",
                   help="motion library for --style matched: a .npz or the name of one of your libraries "
                        "(default: the bundled one)")
    g.add_argument("--variety", type=float, default=0.5, help="0..1: long continuous clips (0) to frequent cuts (1)")
    g.add_argument("--seed", type=int, default=0, help="seed of the library search (same seed, same motion)")
    g.add_argument("--no-rest", action="store_true",
                   help="keep gesturing through pauses (default: rest in pauses, --style matched)")
    g.add_argument("--pause-seconds", type=float, default=0.7,
                   help="the shortest pause in which the hands settle, 0.3 to 10 s (default 0.7)")
    g.add_argument("--resolution", type=_resolution, default=(640, 360),
                   help="preview size, e.g. 640x360 (even, %d to %d each)" % RESOLUTION_RANGE)
    g.add_argument("--engine", choices=["WORKBENCH", "EEVEE", "CYCLES"], default="WORKBENCH")
    g.add_argument("--quality", type=_LIMITS.check_quality, default=_LIMITS.DEFAULT_QUALITY,
                   help="preview anti-aliasing: draft (none), standard (SMAA after an unsampled render, "
                        "default), high (8 samples, the look of earlier versions) or a sample count of %s"
                        % ", ".join(map(str, _LIMITS.RENDER_SAMPLES)))
    sc = sub.add_parser("scene", help="several characters, each its own voice -> one .blend (+ MP4)")
    sc.add_argument("scene", help="scene file (TOML; see examples/dialogue.toml, docs/blender.md)")
    sc.add_argument("--out", required=True, help="the .blend to write")
    sc.add_argument("--preview", help="also render a preview MP4 of every character here")
    sc.add_argument("--resolution", type=_resolution, default=(640, 360),
                    help="preview size, e.g. 640x360 (even, %d to %d each)" % RESOLUTION_RANGE)
    sc.add_argument("--quality", type=_LIMITS.check_quality, default=_LIMITS.DEFAULT_QUALITY,
                    help="preview anti-aliasing: draft, standard (default) or high, as for generate")
    st = sub.add_parser("stimuli", help="render every stimulus of a study plan (MUSHRA-style test)")
    st.add_argument("plan", help="study plan TOML (see presets/stimuli/example.toml)")
    st.add_argument("--out", required=True, help="study folder: jobs, key, pages and videos/")
    st.add_argument("--jobs", type=int, default=1,
                    help="renderer processes in parallel, %d to %d (default 1)" % JOBS_RANGE)
    st.add_argument("--shard", help="render only shard I of N, e.g. 2/4 (SLURM: $SLURM_ARRAY_TASK_ID/N)")
    _SLURM = _core("study.slurm")
    st.add_argument("--slurm", type=_LIMITS.option("--slurm", 1, _LIMITS.MAX_SLURM_TASKS, integer=True),
                    metavar="N", help="render nothing here: write DIR/slurm/render.sbatch, a SLURM array of N "
                                      "tasks (1 to %d, at most the study's jobs), task I rendering shard I/N"
                                      % _LIMITS.MAX_SLURM_TASKS)
    st.add_argument("--partition", type=_SLURM.parse_partition, help="--slurm: the partition(s) to run on")
    st.add_argument("--time", type=_SLURM.parse_time,
                    help="--slurm: time limit per task, MINUTES, HH:MM:SS or D-HH:MM:SS (1 minute to 365 days)")
    st.add_argument("--cpus-per-task", type=_SLURM.parse_cpus, default=None,
                    help="--slurm: CPUs per task, 1 to %d (default 1); the renderer's threads"
                         % _LIMITS.MAX_CPUS_PER_TASK)
    st.add_argument("--mem", type=_SLURM.parse_mem, help="--slurm: memory per task, e.g. 4G (1M to 16T)")
    st.add_argument("--blender", help="--slurm: the Blender executable the tasks run "
                                      "(default: the Blender or Python running this command)")
    st.add_argument("--submit", action="store_true", help="--slurm: also submit the array with sbatch")
    st.add_argument("--status", action="store_true",
                    help="render nothing: list the study's videos that are not complete (exit 1 if any)")
    rj = sub.add_parser("render-job", help=argparse.SUPPRESS)
    rj.add_argument("--out", required=True)
    rj.add_argument("--job", required=True, help="the job as a JSON file")
    ci = sub.add_parser("check-import", help=argparse.SUPPRESS)
    ci.add_argument("--result", required=True)
    ci.add_argument("files", nargs="+")
    return parser


# ----------------------------------------------------------------------------- checks before any work


def _fmt(value) -> str:
    return str(int(value)) if math.isfinite(value) and float(value).is_integer() and abs(value) < 1e15 else f"{value:g}"


def _in_range(value, what: str, lo, hi, unit: str = "") -> None:
    if value is None:
        return
    if not (math.isfinite(value) and lo <= value <= hi):
        raise _core("common.errors").GestureError(f"{what} must be from {_fmt(lo)} to {_fmt(hi)}{unit}, got {_fmt(value)}")


def _input_file(path, what: str, suffixes=None) -> Path:
    errors = _core("common.errors")
    path = Path(path).absolute()
    if path.is_dir():
        raise errors.GestureError(f"{what} {path} is a directory, not a file")
    if not path.exists():
        raise errors.GestureError(f"{what} {path}: file not found")
    if not path.is_file():
        raise errors.GestureError(f"{what} {path} is not a regular file")
    if suffixes and path.suffix.lower() not in suffixes:
        raise errors.GestureError(f"{what} {path}: the file name must end in {' or '.join(suffixes)}")
    if not os.access(path, os.R_OK):
        raise errors.GestureError(f"{what} {path} is not readable")
    return path


def _output_file(path, what: str, suffix: str, inputs: list) -> tuple[Path, str, bool]:
    """Check an output path; (absolute path, what, whether its folder has to be made). A missing
    folder is made only after every check has passed (so a refused run creates nothing)."""
    files, errors = _core("common.files"), _core("common.errors")
    path = Path(path).absolute()
    if path.suffix.lower() != suffix:
        raise errors.OutputError(f"{what} {path}: the file name must end in {suffix}")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if folder == path.parent:
        files.check_output_path(path, what=what, suffixes=(suffix,), inputs=inputs)
        return path, what, False
    if not folder.is_dir():
        raise errors.OutputError(f"{what} {path}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise errors.OutputError(f"{what} {path}: cannot make its folder in {folder} (not writable)")
    return path, what, True


@dataclass(frozen=True)
class GeneratePaths:
    """generate's files, checked: inputs that exist, outputs that can be written."""

    audio: Path
    rig_file: Path | None
    blend: Path | None
    out: Path
    preview: Path | None
    bvh: Path | None


def check_generate(args) -> GeneratePaths:
    """Every option and path of ``generate``, before anything is read or written. Raises
    GestureError (OutputError for outputs) with one line naming the option."""
    errors = _core("common.errors")
    _in_range(args.fps, "--fps", *FPS_RANGE, " frames per second")
    _in_range(args.start_frame, "--start-frame", *START_FRAME_RANGE)
    _in_range(args.amplitude, "--amplitude", *AMPLITUDE_RANGE)
    width, height = args.resolution
    lo, hi = RESOLUTION_RANGE
    if not (lo <= width <= hi and lo <= height <= hi) or width % 2 or height % 2:
        raise errors.GestureError(f"--resolution must be even and from {lo} to {hi} pixels each, "
                                  f"got {width}x{height}")
    audio = _input_file(args.audio, "--audio")
    if audio.stat().st_size == 0:
        raise errors.GestureError(f"--audio {audio}: the file is empty")
    blend = _input_file(args.blend, "--blend", (".blend",)) if args.blend else None
    rig_files = _core("motion.rig_files")
    if blend:
        try:
            rig_files.check_blend(blend)
        except rig_files.RigFileError as err:
            raise errors.GestureError(f"--blend {err}") from None
    rig_file = None
    if Path(args.rig).suffix.lower() in RIG_SUFFIXES:
        rig_file = _input_file(args.rig, "--rig", RIG_SUFFIXES)
        try:  # a broken or hostile file never reaches Blender's importer (an FBX of random bytes
            rig_files.check_rig_file(rig_file)  # made it allocate 8 GB)
        except rig_files.RigFileError as err:
            raise errors.GestureError(f"--rig {err}") from None
    elif not args.rig.strip():
        raise errors.GestureError("--rig: give an armature object name or a rig file")
    inputs = [audio, blend, rig_file]
    if args.bone_map.lower().endswith(".json"):
        inputs.append(_input_file(args.bone_map, "--bone-map"))
    if args.library.lower().endswith(".npz"):
        inputs.append(_input_file(args.library, "--library"))
    if args.model:
        model = Path(args.model).absolute()
        if not model.is_dir():
            raise errors.GestureError(f"--model {model}: not a model folder"
                                      + ("" if model.exists() else " (it does not exist)"))
        inputs += list(model.iterdir())
    out = _output_file(args.out, "--out", ".blend", inputs)
    preview = _output_file(args.preview, "--preview", ".mp4", inputs) if args.preview else None
    bvh = _output_file(args.bvh, "--bvh", ".bvh", inputs) if args.bvh else None
    for checked in (out, preview, bvh):  # everything passed: only now make missing folders
        if checked and checked[2]:
            _core("common.files").check_output_path(checked[0], what=checked[1], inputs=inputs, create_parent=True)
    return GeneratePaths(audio=audio, rig_file=rig_file, blend=blend, out=out[0],
                         preview=preview[0] if preview else None, bvh=bvh[0] if bvh else None)


# ----------------------------------------------------------------------------- generate


def _read_file(bpy, path: Path) -> None:
    """Blender's importer for a rig file (by its suffix), or open a .blend."""
    ext = path.suffix.lower()
    if ext == ".blend":
        bpy.ops.wm.open_mainfile(filepath=str(path))
    elif ext == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
    elif ext in (".glb", ".gltf"):
        bpy.ops.import_scene.gltf(filepath=str(path))
    else:
        bpy.ops.import_anim.bvh(filepath=str(path))


_EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|error|Exception)(: .*)?$")


def _import_reason(text: str, budget: int | None = None) -> str:
    """What an importer's failure says, in a few words: its exception's last line (a report
    such as ``Error: Couldn't open file 'x' ()`` says less than the traceback beside it)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if any("MemoryError" in ln or "Unable to allocate" in ln for ln in lines):
        more = f"more than {budget / 2 ** 20:.0f} MB" if budget else "too much"
        return f"it asks for {more} of memory: a broken or hostile file"
    found = [ln for ln in lines if _EXCEPTION_LINE.match(ln)]
    if found:
        return found[-1][:300]
    return (lines[0].removeprefix("Error: ") if lines else "import failed")[:300]


class _Heard:
    """sys.stderr, and a copy of what is written to it (an importer's printed traceback)."""

    def __init__(self, stream):
        self.stream, self.parts = stream, []

    def write(self, text):
        self.parts.append(text)
        return self.stream.write(text)

    def __getattr__(self, name):
        return getattr(self.stream, name)


def _vm_size() -> int | None:
    """This process's address space, bytes (None where /proc does not tell)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            return next(int(ln.split()[1]) * 1024 for ln in f if ln.startswith("VmSize:"))
    except (OSError, StopIteration, ValueError):
        return None


def cmd_check_import(args) -> int:
    """Child of generate and scene (:func:`_check_imports`): read each file with Blender's
    importer into an empty scene, its address space limited to what it has plus
    :data:`IMPORT_MEMORY` (and :data:`IMPORT_MEMORY_PER_BYTE` per byte it reads). Before
    each file its index goes to ``--result``; a file that fails leaves ``index<TAB>reason``
    there (exit 2). The importers' own messages go to this process's stdout/stderr (the
    parent's log)."""
    import resource

    bpy = _import_bpy()
    result = Path(args.result)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    for index, name in enumerate(args.files):
        path = Path(name)
        result.write_text(f"{index}\t\n", encoding="utf-8")
        bpy.ops.wm.read_homefile(use_empty=True)
        size = _vm_size()
        budget = (IMPORT_MEMORY + IMPORT_MEMORY_PER_BYTE * _core("motion.rig_files").import_size(path)
                  if size is not None else None)
        print(f"===== batch.py check-import: {path}"
              + (f", at most {budget / 2 ** 20:.0f} MB more memory" if budget else ""), flush=True)
        heard = sys.stderr = _Heard(sys.stderr)
        try:
            if budget is not None:
                limit = size + budget
                resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY
                                                        else min(limit, hard), hard))
            _read_file(bpy, path)
            problem = None
        except MemoryError:
            problem = _import_reason("MemoryError", budget)
        except RuntimeError as err:  # the importer's report (and its traceback, if it printed one)
            problem = _import_reason(f"{err}\n{''.join(heard.parts)}", budget)
        finally:
            resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
            sys.stderr = heard.stream
        if problem:
            result.write_text(f"{index}\t{problem}\n", encoding="utf-8")
            return 2
    result.write_text("", encoding="utf-8")
    return 0


def _check_imports(files: list[tuple[str, Path]], *, quiet: bool = False) -> None:
    """:class:`_ImportCheck` of ``files``, waited for: GestureError if one fails."""
    with _ImportCheck(files, quiet=quiet) as check:
        check.finish()


class _ImportCheck:
    """Read every ``(label, path)`` file in a child process (:func:`cmd_check_import`) with a
    bounded address space and time, before this process reads any of them: a file that passes
    rig_files' structure checks but is still broken or hostile (nested records that claim
    gigabytes, a cut file) fails there. The child starts when this is made, so this process
    can import bpy and check its other options meanwhile (on a 2-core machine the check then
    costs about nothing); :meth:`finish` waits for it and raises GestureError
    ``<label>: <reason>`` for a failure (a crash of the importer too). Leaving the ``with``
    block kills a child still running. The importer's messages go to the run's log.
    quiet: for a run whose console is not captured yet (stimuli): the importer's messages
    are dropped (shown with DDCCCAE_DEBUG set); the reason still comes through."""

    def __init__(self, files: list[tuple[str, Path]], *, quiet: bool = False):
        import subprocess
        import tempfile

        self.files, self.proc = files, None
        if not files:
            return
        self.sizes = [_core("motion.rig_files").import_size(path) for _, path in files]
        self.seconds = IMPORT_SECONDS + sum(10.0 * size / 1e6 for size in self.sizes)
        self.deadline = time.monotonic() + self.seconds
        with RUN.lock:  # its own temp folder: Blender's session folder goes with it even when killed
            self.tmpdir = RUN.add_dir(tempfile.mkdtemp(prefix="ddcccae-import-"))
            self.result = self.tmpdir / "result.txt"
            self.proc = subprocess.Popen(
                _batch_command(["check-import", "--result", str(self.result), *(str(path) for _, path in files)]),
                stdin=subprocess.DEVNULL, env=dict(os.environ, TMPDIR=str(self.tmpdir)),
                **({"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
                   if quiet and not os.environ.get("DDCCCAE_DEBUG") else {}))
            RUN.procs.add(self.proc)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._end()

    def _end(self):
        """Kill the child if it runs, remove its folder; its result as (index, reason)."""
        if self.proc is None:
            return "", ""
        with RUN.lock:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            RUN.procs.discard(self.proc)
            index, _, reason = (self.result.read_text(encoding="utf-8") if self.result.exists() else "").partition("\t")
            shutil.rmtree(self.tmpdir, ignore_errors=True)
            RUN.dirs.discard(self.tmpdir)
        self.proc = None
        return index, reason

    def finish(self) -> None:
        import subprocess

        if self.proc is None:
            return
        try:
            status = self.proc.wait(timeout=max(0.0, self.deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            status = None
        index, reason = self._end()
        if status == 0:
            return
        files, sizes = self.files, self.sizes
        at = int(index) if index.strip().isdigit() else None
        label = files[at][0] if at is not None else " / ".join(label for label, _ in files)
        if status is None:
            reason = f"Blender's importer did not finish reading it in {self.seconds:.0f} s"
        elif not reason.strip():  # a crash, e.g. an allocation in Blender's C code that the limit refused
            how = _signal_name(status) if status < 0 else f"exit {status}"
            budget = IMPORT_MEMORY + IMPORT_MEMORY_PER_BYTE * (sizes[at] if at is not None else max(sizes))
            reason = (f"Blender's importer died reading it ({how}) with at most {budget / 2 ** 20:.0f} MB "
                      "of memory: a broken or hostile file, or one that needs more")
        raise _core("common.errors").GestureError(f"{label}: Blender cannot read it: {reason.strip()}")


def _import_rig(bpy, rig: str, rig_file: Path | None):
    errors = _core("common.errors")
    if rig_file is not None:
        before = set(bpy.data.objects)
        try:
            _read_file(bpy, rig_file)
        except RuntimeError as err:  # the importer's report, e.g. a file that is not an FBX
            raise errors.GestureError(f"--rig {rig_file}: Blender cannot read it: {_import_reason(str(err))}") from None
        new = [o for o in bpy.data.objects if o not in before and o.type == "ARMATURE"]
        if not new:
            raise errors.GestureError(f"--rig {rig_file} holds no armature")
        return new[0]
    obj = bpy.data.objects.get(rig)
    if obj is None:
        raise errors.GestureError(f"--rig: no object named {rig!r} in the open file, and it is not a rig file "
                                  f"({', '.join(RIG_SUFFIXES)})")
    return obj


def _sound_strip(bpy, compat, scene, audio: Path, frame: int):
    used = {s.channel for s in compat.sequencer_strips(scene)}
    channel = next(c for c in range(1, 129) if c not in used)
    return compat.new_sound_strip(scene, audio.stem, str(audio), channel=channel, frame_start=frame)


def _done(outputs, log_tmp: Path, log: Path, t0: float) -> int:
    """The end of a good run: say what was written, move Blender's log into place, exit 0."""
    for path in outputs:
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


def cmd_generate(args) -> int:
    paths = check_generate(args)
    # Blender's own messages go to <out>.log beside the .blend (a temporary name until the
    # run has succeeded, like every output).
    log = paths.out.with_suffix(".log")
    paths.out.parent.mkdir(parents=True, exist_ok=True)  # every check has passed
    log_tmp = paths.out.parent / f".{log.name}.{os.getpid()}.tmp"
    CONSOLE.capture(log_tmp)
    with _ImportCheck([(f"{option} {path}", path) for option, path in (("--blend", paths.blend),
                                                                        ("--rig", paths.rig_file)) if path]) as check:
        bpy = _import_bpy()  # while the check reads the files
        generate, compat, strip_audio = _addon("generate"), _addon("compat"), _addon("strip_audio")
        errors = _core("common.errors")
        t0 = time.monotonic()
        options = generate.GenerateOptions(
            amplitude=args.amplitude, smoothing=not args.no_smoothing, bones=args.bones,
            bone_map=args.bone_map, model_dir=args.model, start_frame=args.start_frame,
            style=args.style, library=args.library, variety=args.variety, seed=args.seed,
            rest=not args.no_rest, pause_seconds=args.pause_seconds)
        options.check()  # every option's type and range, before the scene is touched
        if options.style == "matched":  # a missing or corrupt library, too (kept loaded for the run)
            generate.library_files.load_library(options.library)
        check.finish()
    if paths.blend:
        try:
            _read_file(bpy, paths.blend)
        except RuntimeError as err:
            raise errors.GestureError(f"--blend {paths.blend}: Blender cannot read it: {_import_reason(str(err))}") from None
    elif not bpy.data.filepath:
        # No .blend was opened: start from an empty scene, so that Blender's factory cube,
        # camera and light never reach the saved file or the preview (they hid the character).
        bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    armature = _import_rig(bpy, args.rig, paths.rig_file)
    if args.fps:  # after the import: Blender's FBX importer sets the scene rate to the file's
        scene.render.fps, scene.render.fps_base = _addon("render").fps_fraction(args.fps)
    start = int(args.start_frame) if args.start_frame is not None else scene.frame_start

    generating = _Progress("generating")

    def progress(fraction):
        generating.update(fraction, 1.0)

    if strip_audio.has_audio_support():
        strip = _sound_strip(bpy, compat, scene, paths.audio, start)
        job = generate.generate_gestures(bpy.context, armature=armature, strip=strip,
                                         options=options, progress=progress, report=generating.note)
    else:
        job = generate.generate_gestures(bpy.context, armature=armature, audio_path=str(paths.audio),
                                         options=options, progress=progress, report=generating.note)
    generating.close()
    first, last = job.action.frame_range
    if last > FRAME_RANGE[1]:
        raise errors.GestureError(f"the motion ends at frame {last:.0f}, past Blender's last frame "
                                  f"{FRAME_RANGE[1]}: choose an earlier --start-frame or a lower --fps")
    scene.frame_start, scene.frame_end = int(first), int(round(last))
    with _outputs() as output:
        blend_tmp = output(paths.out)
        try:  # a copy: the open file keeps its name, and relative paths stay right (same folder)
            compat.save_copy(str(blend_tmp))
        except RuntimeError as err:
            raise errors.OutputError(f"cannot write {paths.out}: {str(err).strip().splitlines()[0]}") from None
        if paths.bvh:
            _core("motion.bvh_export").write_positions_bvh(output(paths.bvh), job.positions(), fps=20.0)
        if paths.preview:
            rendering = _Progress(f"rendering {args.resolution[0]}x{args.resolution[1]} {args.quality}",
                                  "frames")
            _addon("render").render_preview(bpy.context, output(paths.preview), armature=armature,
                                            resolution=args.resolution, engine=args.engine,
                                            quality=args.quality, report=lambda *_: None,
                                            progress=rendering.update)
            rendering.close()
    return _done([paths.out, paths.bvh, paths.preview], log_tmp, log, t0)


# ----------------------------------------------------------------------------- scene


def check_scene(args):
    """scene's file, characters and outputs before anything is read or written:
    (scenes.Scene, out, preview or None). GestureError with one line naming the entry."""
    errors = _core("common.errors")
    width, height = args.resolution
    lo, hi = RESOLUTION_RANGE
    if not (lo <= width <= hi and lo <= height <= hi) or width % 2 or height % 2:
        raise errors.GestureError(f"--resolution must be even and from {lo} to {hi} pixels each, "
                                  f"got {width}x{height}")
    plan = _core("scenes").load_scene(_input_file(args.scene, "scene", (".toml",)))
    _import_bpy()  # (the options' checks need bpy) with Blender's temp folder in the run's own
    generate = _addon("generate")
    for c in plan.characters:  # the options as batch.py generate checks them, named per character
        try:
            _scene_options(generate, c).check()
            if c.style == "matched":
                generate.library_files.load_library(c.library)
        except errors.GestureError as err:
            raise type(err)(f"{plan.path}: character {c.name!r}: {err}") from None
    inputs = plan.inputs()
    out = _output_file(args.out, "--out", ".blend", inputs)
    preview = _output_file(args.preview, "--preview", ".mp4", inputs) if args.preview else None
    for checked in (out, preview):
        if checked and checked[2]:
            _core("common.files").check_output_path(checked[0], what=checked[1], inputs=inputs, create_parent=True)
    return plan, out[0], preview[0] if preview else None


def _scene_options(generate, c):
    return generate.GenerateOptions(amplitude=c.amplitude, style=c.style, library=c.library,
                                    variety=c.variety, seed=c.seed, rest=c.rest,
                                    pause_seconds=c.pause_seconds, bone_map=c.bone_map,
                                    action_name=c.name)  # named after the character, strip or not


def _place(bpy, objects, location, rotation_deg) -> None:
    """Move the imported character: its root objects turned by ``rotation_deg`` (XYZ Euler,
    degrees, about the world origin) and moved by ``location`` (m), on top of the transform
    the importer gave them (an FBX importer's axis conversion stays)."""
    from mathutils import Euler, Matrix

    place = Matrix.Translation(location) @ Euler([math.radians(a) for a in rotation_deg], "XYZ").to_matrix().to_4x4()
    for o in [o for o in objects if o.parent is None or o.parent not in objects]:
        o.matrix_world = place @ o.matrix_world


def cmd_scene(args) -> int:
    plan, out, preview = check_scene(args)
    log = out.with_suffix(".log")  # Blender's own messages, as for generate
    out.parent.mkdir(parents=True, exist_ok=True)  # every check has passed
    log_tmp = out.parent / f".{log.name}.{os.getpid()}.tmp"
    CONSOLE.capture(log_tmp)
    _check_imports([(f"{plan.path}: character {c.name!r}: {c.rig}", Path(c.rig)) for c in plan.characters
                    if Path(c.rig).suffix.lower() in RIG_SUFFIXES])
    bpy = _import_bpy()
    generate, compat, strip_audio, scene_mod = (_addon("generate"), _addon("compat"),
                                                _addon("strip_audio"), _addon("scene"))
    t0 = time.monotonic()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    pairs, armatures = [], []
    for c in plan.characters:
        before = set(bpy.data.objects)
        try:
            armature = _import_rig(bpy, "", c.rig)
        except _core("common.errors").GestureError as err:
            raise type(err)(f"{plan.path}: character {c.name!r}: {err}") from None
        new = [o for o in bpy.data.objects if o not in before]
        _place(bpy, new, c.location, c.rotation)
        armature.name = c.name
        armatures.append(armature)
        pairs.append((c, armature))
    if plan.fps:  # after the imports: Blender's FBX importer sets the scene rate to the file's
        scene.render.fps, scene.render.fps_base = _addon("render").fps_fraction(plan.fps)
    bpy.context.view_layer.update()
    start = scene.frame_start
    jobs = []
    for c, armature in pairs:
        options = _scene_options(generate, c)
        if strip_audio.has_audio_support():
            strip = _sound_strip(bpy, compat, scene, c.audio, start)
            strip.name = c.name
            jobs.append(scene_mod.Pair(armature, options, strip=strip, label=f"character {c.name!r}"))
        else:
            jobs.append(scene_mod.Pair(armature, options, audio_path=str(c.audio), label=f"character {c.name!r}"))

    generating = _Progress(f"generating {len(jobs)} characters")

    def progress(fraction):
        generating.update(fraction, 1.0)

    job = scene_mod.generate_scene(bpy.context, jobs, report=generating.note, progress=progress,
                                   look_at_speaker=plan.look_at_speaker)
    generating.close()
    first = min(a.frame_range[0] for a in (j.action for j in job.jobs))
    last = max(a.frame_range[1] for a in (j.action for j in job.jobs))
    scene.frame_start, scene.frame_end = int(first), int(round(last))
    with _outputs() as output:
        blend_tmp = output(out)
        try:
            compat.save_copy(str(blend_tmp))
        except RuntimeError as err:
            raise _core("common.errors").OutputError(f"cannot write {out}: {str(err).strip().splitlines()[0]}") from None
        if preview:
            rendering = _Progress(f"rendering {args.resolution[0]}x{args.resolution[1]} {args.quality}", "frames")
            _addon("render").render_preview(bpy.context, output(preview), armatures=armatures,
                                            resolution=args.resolution, quality=args.quality,
                                            report=lambda *_: None, progress=rendering.update)
            rendering.close()
    return _done([out, preview], log_tmp, log, t0)


# ----------------------------------------------------------------------------- stimuli


def _batch_command(args: list[str]) -> list[str]:
    """How to start this script again with ``args``: inside a Blender executable, Blender
    itself; else this Python (with the bpy wheel)."""
    script = str(Path(__file__).resolve())
    binary = getattr(sys.modules["bpy"].app, "binary_path", "") if "bpy" in sys.modules else ""
    if binary:
        return [binary, "-b", "--factory-startup", "-P", script, "--", *args]
    return [sys.executable, script, *args]


def _worker_command(out: Path, job_file: Path) -> list[str]:
    """How to start one more renderer like this one: Blender itself, or this Python with bpy."""
    return _batch_command(["render-job", "--out", str(out), "--job", str(job_file)])


_SLURM_ONLY = ("partition", "time", "cpus_per_task", "mem", "blender", "submit")


def check_stimuli(args) -> tuple[Path, Path, int, int]:
    """stimuli's options and paths before anything is written: (plan, out, shard i, n)."""
    errors, study = _core("common.errors"), _core("study")
    if not JOBS_RANGE[0] <= args.jobs <= JOBS_RANGE[1]:
        raise errors.GestureError(f"--jobs must be from {JOBS_RANGE[0]} to {JOBS_RANGE[1]} renderer "
                                  f"processes, got {args.jobs}")
    if args.slurm is None:
        for name in _SLURM_ONLY:
            if getattr(args, name) not in (None, False):
                raise errors.GestureError(f"--{name.replace('_', '-')} needs --slurm N")
    elif args.shard is not None:
        raise errors.GestureError("--shard and --slurm: each task of the array renders its own shard")
    if args.status and args.submit:
        raise errors.GestureError("--status and --submit: --status only reports, run it on its own")
    i, n = study.parse_shard(args.shard) if args.shard is not None else (1, 1)
    plan = _input_file(args.plan, "plan", (".toml",))
    out = Path(args.out).absolute()
    if out.exists() and not out.is_dir():
        raise errors.OutputError(f"--out {out} is a file, not a folder")
    folder = out
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise errors.OutputError(f"--out {out}: {folder} is not a writable folder")
    return plan, out, i, n


def _task_command(args, plan: Path, out: Path) -> list[str]:
    """What each task of a SLURM array runs, before its ``--shard I/N``: ``--blender``, or
    the Blender executable running this command, or this same Python (the bpy wheel)."""
    script = str(Path(__file__).resolve())
    tail = ["stimuli", str(plan), "--out", str(out), "--jobs", str(args.jobs)]
    bpy = sys.modules.get("bpy")
    blender = args.blender or (getattr(bpy.app, "binary_path", "") if bpy is not None else "")
    if blender:
        return [str(Path(blender).absolute()), "-b", "--factory-startup", "-P", script, "--", *tail]
    return [sys.executable, script, *tail]


def _stimuli_slurm(args, plan: Path, out: Path) -> int:
    """``--slurm N``: check every option and path, then write the study files and
    ``out/slurm/render.sbatch``; with ``--submit`` submit it (``sbatch --parsable``) and print
    the job id, else print the command that submits it. Renders nothing."""
    import subprocess

    errors, files, slurm, study = _core("common.errors"), _core("common.files"), _core("study.slurm"), _core("study")
    if args.blender is not None:
        blender = Path(args.blender)
        if not blender.is_file() or not os.access(blender, os.X_OK):
            raise errors.GestureError(f"--blender {blender}: " + ("not an executable file" if blender.exists()
                                                                   else "not found"))
    sbatch = shutil.which("sbatch") if args.submit else None
    if args.submit and sbatch is None:
        raise errors.GestureError("--submit: sbatch is not on the PATH (run this where SLURM's commands are, "
                                  "or leave out --submit and submit DIR/slurm/render.sbatch there)")
    slurm.check_script_path(out, "--out")
    study_plan = study.load_plan(plan)
    n_jobs = len(study.expand(study_plan).jobs)
    tasks = slurm.check_tasks(args.slurm, n_jobs)
    files.check_output_dir(out)
    path = out / "slurm" / slurm.SCRIPT
    files.check_output_path(path, what="--out", create_parent=True)
    text = slurm.script(_task_command(args, plan, out), out=out, tasks=tasks,
                        name=f"stimuli-{study_plan.name}", cpus=args.cpus_per_task or 1,
                        partition=args.partition, time=args.time, mem=args.mem)
    study.write_study(plan, out)
    files.write_text(path, text)
    path.chmod(0o755)
    say(f"stimuli: wrote {path}: {tasks} tasks of about {n_jobs / tasks:.1f} videos each, "
        f"{args.cpus_per_task or 1} CPU(s) a task; the tasks log to {path.parent}")
    if not args.submit:
        say(f"submit it with: sbatch {path}")
        return 0
    done = subprocess.run([sbatch, "--parsable", str(path)], capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        lines = (done.stderr.strip() or done.stdout.strip() or f"exit {done.returncode}").splitlines()
        raise StimuliFailed(f"sbatch refused {path}: {lines[-1]}")
    job_id = done.stdout.strip().split(";")[0]
    say(f"submitted array job {job_id} ({tasks} tasks); watch it with: squeue -j {job_id}; "
        f"when it ends: batch.py stimuli {plan} --out {out} --status")
    print(job_id, flush=True)
    return 0


def _stimuli_status(plan: Path, out: Path, tasks: int | None) -> int:
    """``--status``: every video of the study checked as the renderer checks it
    (:func:`stimuli.video_complete`); the missing ones listed with the shard of ``tasks``
    (``--slurm N``, else the N of ``out/slurm/render.sbatch``) that renders them. Writes
    nothing; 0 when all are complete, 1 otherwise."""
    errors, slurm, study = _core("common.errors"), _core("study.slurm"), _core("study")
    if not (out / "jobs.json").is_file():
        raise errors.GestureError(f"--out {out}: no study there yet (no jobs.json)")
    jobs = study.expand(study.load_plan(plan)).jobs
    tasks = tasks or slurm.tasks_of_script(out)
    missing = [(k, job) for k, job in enumerate(jobs) if not study.video_complete(job, out)]
    say(f"stimuli: {out}: {len(jobs) - len(missing)}/{len(jobs)} videos complete and verified"
        + (f", {len(missing)} missing" if missing else ""))
    for k, job in missing:
        where = f", shard {slurm.shard_of(k, tasks)}/{tasks}" if tasks else ""
        say(f"missing: {job['id']} ({job['output']}{where})")
    if missing and tasks:
        shards = sorted({slurm.shard_of(k, tasks) for k, _ in missing})
        say(f"render them: sbatch --array={','.join(map(str, shards))} {out / 'slurm' / slurm.SCRIPT} "
            "(or submit the whole array again: complete videos are skipped)")
    return 1 if missing else 0


def _signal_name(returncode: int) -> str:
    try:
        return signal.Signals(-returncode).name
    except ValueError:
        return f"signal {-returncode}"


def _stderr_tail(stderr: str, n: int = 30) -> list[str]:
    """The part of a dead renderer's stderr that says where it died: from the C library's
    message (``free(): ...``) or faulthandler's ``Fatal Python error`` on, else its last lines."""
    lines = [ln for ln in stderr.strip().splitlines()
             if not ln.startswith(("EGL Error", "Extension modules:"))]  # noise of every run
    start = next((i for i, ln in enumerate(lines) if ln.startswith("Fatal Python error")), None)
    if start is not None and start > 0 and not lines[start - 1].startswith(("Fatal", "  File")):
        start -= 1  # the line before it is the C library's own message
    return lines[start:start + n] if start is not None else lines[-n:]


@dataclass
class _Attempt:
    proc: object
    job: dict
    number: int  # 1 = first try
    started: float
    tmpdir: Path
    partial: tuple[Path, ...]
    claim: object  # files.Claim, held while the renderer runs


def cmd_stimuli(args) -> int:
    """:func:`_stimuli`, and the study's ``.partial`` folder removed when it is left empty
    (a failed or refused run leaves no empty folder; a folder with another renderer's files
    in it, a shard running beside this one, stays)."""
    try:
        return _stimuli(args)
    finally:
        with contextlib.suppress(OSError):
            (Path(args.out).absolute() / ".partial").rmdir()


def _stimuli(args) -> int:
    """Render every job of a study plan (or of one shard), ``--jobs`` at a time.

    A job whose renderer process dies (a signal, or an exit without an ``error:`` line) is
    started again, at most :data:`RETRIES` times, each death logged with its signal and the
    end of its stderr; a renderer that died after its video was complete and verified counts
    as done. An interrupt kills the renderers and removes their partial files; the next run
    resumes with the jobs whose videos are not complete."""
    import json
    import subprocess
    import tempfile

    plan, out, i, n = check_stimuli(args)
    if args.status:
        return _stimuli_status(plan, out, args.slurm)
    if args.slurm is not None:
        return _stimuli_slurm(args, plan, out)
    study, files = _core("study"), _core("common.files")
    # The character is read once in the bounded import check first, as generate's --rig: a
    # file that passes its structure checks but is still hostile fails here in one line,
    # before any file is written, instead of in every renderer.
    character = Path(study.load_plan(plan).render["character"])
    with _ImportCheck([(f"{plan}: [render] character {character}", character)], quiet=True) as check:
        planned = study.write_study(plan, out, before_writing=check.finish)  # planned while it reads
    jobs = study.shard(planned.jobs, i, n)
    # No bpy here: only the renderers need Blender (its import would delay the first one).

    def complete(job, path=None) -> bool:
        return study.video_complete(job, out, path)

    pending = [j for j in jobs if not complete(j)]
    total = len(jobs)
    quality = jobs[0]["render"]["quality"] if jobs else "-"
    env = dict(os.environ)
    # Share the cores between the renderers instead of oversubscribing them: Mesa's software
    # OpenGL (llvmpipe, what Workbench uses without a GPU) starts a thread per core in every
    # process. The cores are the CPUs SLURM gave this task (SLURM_CPUS_PER_TASK), else the
    # machine's. A rate set by the user wins.
    slurm_cpus = os.environ.get("SLURM_CPUS_PER_TASK", "")
    cores = int(slurm_cpus) if slurm_cpus.isdigit() and int(slurm_cpus) > 0 else (os.cpu_count() or 1)
    env.setdefault("LP_NUM_THREADS", str(max(1, cores // args.jobs)))
    say(f"stimuli: shard {i}/{n}: {total} jobs, {total - len(pending)} already complete, "
        f"{len(pending)} to render with {args.jobs} process(es) of {env['LP_NUM_THREADS']} thread(s) "
        f"at quality {quality}")
    log = out / ("blender.log" if n == 1 else f"blender-shard{i}of{n}.log")
    with open(log, "a", encoding="utf-8") as f:  # appended: a resumed study keeps the earlier runs' messages
        f.write(f"===== batch.py stimuli {plan} (shard {i}/{n}), {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    progress = _Progress(f"stimuli, shard {i}/{n}", "videos rendered")
    already = total - len(pending)
    env["PYTHONFAULTHANDLER"] = "1"  # a renderer that crashes names the Python line it was on
    running: list[_Attempt] = []
    failed: list[str] = []
    finished = total - len(pending)
    t0 = time.monotonic()
    durations: list[float] = []
    queue = [(job, 1) for job in pending]
    # Jobs another process holds the claim of (a second run of the same shard, as SLURM's
    # --requeue can start): tried again every second, after this run's own jobs.
    busy: list[tuple[dict, int]] = []
    retry_at = 0.0
    told: set[str] = set()
    started: list[float] = []

    def claim_path(job) -> Path:
        return out / ".partial" / f"{job['id']}.lock"

    def start(job, number, claim):
        with RUN.lock:  # nothing is made between an interrupt's clean-up and the exit
            # Its own temporary folder: Blender's session folder (and a crash log) land there
            # and go with it even when the renderer is killed.
            tmpdir = RUN.add_dir(tempfile.mkdtemp(prefix=f"ddcccae-render-{job['id']}-"))
            partial = tuple(RUN.add_file(out / ".partial" / f"{job['id']}{ext}") for ext in (".mp4", ".wav"))
            # The job as a file, not on a pipe: a renderer that dies before reading it (killed,
            # out of memory) is then a failed attempt, not a broken pipe in this process.
            job_file = tmpdir / "job.json"
            job_file.write_text(json.dumps(job), encoding="utf-8")
            # Its output into a file, not a pipe: Blender prints a line per frame, and a pipe
            # nobody reads until the exit fills up (64 KiB) and stalls a long render.
            with open(tmpdir / "output.log", "w+b") as output:
                # The renderer holds the job's claim too: if this process is killed
                # (SIGKILL, a node failure) the claim lasts until the renderer has gone.
                proc = subprocess.Popen(_worker_command(out, job_file), stdin=subprocess.DEVNULL,
                                        stdout=output, stderr=subprocess.STDOUT,
                                        text=True, env=dict(env, TMPDIR=str(tmpdir)),
                                        pass_fds=() if claim.fd is None else (claim.fd,))
            RUN.procs.add(proc)
        if not started and os.environ.get("SLURM_JOB_ID"):  # in the task's log: the scheduler's overhead
            started.append(now := time.time())
            say(f"slurm: first renderer started {time.strftime('%Y-%m-%dT%H:%M:%S', time.gmtime(now))}"
                f".{int(now % 1 * 1000):03d}Z")
        running.append(_Attempt(proc, job, number, time.monotonic(), tmpdir, partial, claim))

    def forget(attempt):
        with RUN.lock:
            RUN.procs.discard(attempt.proc)
            shutil.rmtree(attempt.tmpdir, ignore_errors=True)
            RUN.dirs.discard(attempt.tmpdir)
            for path in attempt.partial:
                path.unlink(missing_ok=True)
                RUN.files.discard(path)
            # Last: once released, another run may take the job and write these partial paths.
            attempt.claim.release()
            RUN.files.discard(attempt.claim.path)

    while queue or running or busy:
        if not queue and busy and time.monotonic() >= retry_at:
            queue, busy = busy, []
        while queue and len(running) < args.jobs:
            job, number = queue.pop(0)
            # Claimed before it starts, so that two runs of one shard never render one video
            # at once (both would write DIR/.partial/<id>.mp4).
            with RUN.lock:  # an interrupt removes the claim's file with the run's other files
                claim = files.Claim.take(claim_path(job))
                if claim is not None:
                    RUN.add_file(claim.path)
            if claim is None:
                if job["id"] not in told:
                    told.add(job["id"])
                    progress.note(f"{job['id']}: another process is rendering it; waiting for that one")
                busy.append((job, number))
                retry_at = time.monotonic() + 1.0
                continue
            if complete(job):  # the other process finished it meanwhile
                with RUN.lock:
                    claim.release()
                    RUN.files.discard(claim.path)
                finished += 1
                say(("\n" if progress.tty else "")
                    + f"[{finished}/{total}] {job['id']} done by another process")
                continue
            start(job, number, claim)
        time.sleep(0.05)  # a renderer's end is seen within 50 ms (a few polls cost nothing)
        for attempt in list(running):
            proc, job = attempt.proc, attempt.job
            if proc.poll() is None:
                continue
            running.remove(attempt)
            stderr = (attempt.tmpdir / "output.log").read_text(encoding="utf-8", errors="replace")
            with open(log, "a", encoding="utf-8") as f:  # Blender's messages, job by job
                f.write(f"===== {job['id']} (attempt {attempt.number}, exit {proc.returncode})\n{stderr}\n")
            took = time.monotonic() - attempt.started
            error_line = next((ln for ln in reversed(stderr.splitlines()) if ln.startswith("error:")), None)
            status, note = "done", ""
            if proc.returncode != 0 and complete(job, attempt.partial[0]) and not complete(job):
                os.replace(attempt.partial[0], out / job["output"])  # died after a verified render
            if proc.returncode == 0 and complete(job):
                pass
            elif complete(job):
                note = (f" (its renderer then died with {_signal_name(proc.returncode)}"
                        if proc.returncode < 0 else f" (its renderer then exited {proc.returncode}") \
                    + "; the video is complete and verified, so it counts)"
            elif error_line is None and attempt.number <= RETRIES:
                how = _signal_name(proc.returncode) if proc.returncode < 0 else f"exit {proc.returncode}"
                tail = "\n".join(f"    | {ln}" for ln in _stderr_tail(stderr))
                say(("\n" if progress.tty else "")
                    + f"[{finished}/{total}] {job['id']}: renderer died ({how}) after {took:.1f} s; "
                      f"retrying ({attempt.number + 1} of {RETRIES + 1}); from its stderr:\n{tail}")
                forget(attempt)
                queue.insert(0, (job, attempt.number + 1))
                continue
            else:
                how = _signal_name(proc.returncode) if proc.returncode < 0 else f"exit {proc.returncode}"
                reason = error_line or (f"renderer died ({how}) {attempt.number} times; last stderr: "
                                        + (stderr.strip().splitlines() or ["(none)"])[-1])
                failed.append(f"{job['id']}: {reason}")
                status = "FAILED"
            forget(attempt)
            finished += 1
            durations.append(took)
            left = len(queue) + len(running) + len(busy)
            eta = (sum(durations) / len(durations)) * left / args.jobs
            if progress.tty and not note and status == "done":  # in place: frames done, time left
                progress.update(finished - already, len(pending))
            else:
                say(("\n" if progress.tty else "")
                    + f"[{finished}/{total}] {job['id']} {status} in {took:.1f} s{note}; about {eta:.0f} s left")
    if progress.tty:
        say()
    say(f"stimuli: {total - len(failed)}/{total} complete in {time.monotonic() - t0:.1f} s -> {out / 'videos'}")
    say(f"Blender's messages: {log}")
    if failed:
        for line in failed:
            say(f"failed: {line}", err=True)
        raise StimuliFailed(f"{len(failed)} of {total} stimuli failed")
    return 0


def cmd_render_job(args) -> int:
    """Worker: render the one job of the JSON file ``--job`` (started by ``stimuli``)."""
    import json

    _import_bpy()
    job = json.loads(Path(args.job).read_text(encoding="utf-8"))
    out = Path(args.out)
    for ext in (".mp4", ".wav"):  # an interrupted render leaves neither behind
        RUN.add_file(out / ".partial" / f"{job['id']}{ext}")
    _addon("stimuli_render").render_job(job, out)
    return 0


# ----------------------------------------------------------------------------- main

COMMANDS = {"generate": cmd_generate, "scene": cmd_scene, "stimuli": cmd_stimuli, "render-job": cmd_render_job,
            "check-import": cmd_check_import}


def _one_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status (see the module's docstring)."""
    try:
        _watch_signals()
        args = build_parser().parse_args(_argv() if argv is None else argv)
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:  # only before the watcher runs, or when main() is called in a thread
        say("interrupted", err=True)
        return 130
    except Exception as err:
        if os.environ.get("DDCCCAE_DEBUG"):
            raise
        say(f"error: {_one_line(err)}", err=True)
        return 2 if isinstance(err, (UsageError, _core("common.errors").GestureError)) else 1
    finally:
        RUN.cleanup()


if __name__ == "__main__":
    status = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if "bpy" in sys.modules:
        os._exit(status)  # also inside `blender -b -P`, where sys.exit would not end Blender
    sys.exit(status)
