# SPDX-License-Identifier: GPL-3.0-or-later
"""Reading rig and .blend files with Blender's importers, bounded: each file is first read
in a child process (``batch.py check-import``, :func:`cmd_check_import`) with a limited
address space and time (:class:`ImportCheck`), so a file that passes the structure checks
of ``rig_files`` but is still broken or hostile fails there in one line
(docs/limits.md, "Rig and scene files: the import check")."""

from __future__ import annotations

import os
import re
import shutil
import sys
import time
from pathlib import Path

from ...ddcccae_core.common import errors
from ...ddcccae_core.motion import rig_files
from .options import RIG_SUFFIXES
from .process import RUN, batch_command, import_bpy, signal_name

#: What Blender's importers may allocate (address space) on top of an empty Blender, while a
#: rig or --blend file is first read in a child process (docs/limits.md): this much, plus so
#: many bytes per byte it reads (``rig_files.import_size``). A hostile file that claims
#: gigabytes fails there with a MemoryError; the GENEA 2020 character (2 MB) needs about
#: 150 MB, an FBX of a million-vertex mesh (29 MB, zlib-compressed arrays) 1.7 GB (60x).
IMPORT_MEMORY = 512 * 2 ** 20
IMPORT_MEMORY_PER_BYTE = 128
#: ... and so many seconds, plus 10 s per MB it reads.
IMPORT_SECONDS = 60.0



def read_file(bpy, path: Path) -> None:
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


def import_reason(text: str, budget: int | None = None) -> str:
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
    """Child of generate and scene (:func:`check_imports`): read each file with Blender's
    importer into an empty scene, its address space limited to what it has plus
    :data:`IMPORT_MEMORY` (and :data:`IMPORT_MEMORY_PER_BYTE` per byte it reads). Before
    each file its index goes to ``--result``; a file that fails leaves ``index<TAB>reason``
    there (exit 2). The importers' own messages go to this process's stdout/stderr (the
    parent's log)."""
    import resource

    bpy = import_bpy()
    result = Path(args.result)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    for index, name in enumerate(args.files):
        path = Path(name)
        result.write_text(f"{index}\t\n", encoding="utf-8")
        bpy.ops.wm.read_homefile(use_empty=True)
        size = _vm_size()
        budget = (IMPORT_MEMORY + IMPORT_MEMORY_PER_BYTE * rig_files.import_size(path)
                  if size is not None else None)
        print(f"===== batch.py check-import: {path}"
              + (f", at most {budget / 2 ** 20:.0f} MB more memory" if budget else ""), flush=True)
        heard = sys.stderr = _Heard(sys.stderr)
        try:
            if budget is not None:
                limit = size + budget
                resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY
                                                        else min(limit, hard), hard))
            read_file(bpy, path)
            problem = None
        except MemoryError:
            problem = import_reason("MemoryError", budget)
        except RuntimeError as err:  # the importer's report (and its traceback, if it printed one)
            problem = import_reason(f"{err}\n{''.join(heard.parts)}", budget)
        finally:
            resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
            sys.stderr = heard.stream
        if problem:
            result.write_text(f"{index}\t{problem}\n", encoding="utf-8")
            return 2
    result.write_text("", encoding="utf-8")
    return 0


def check_imports(files: list[tuple[str, Path]], *, quiet: bool = False) -> None:
    """:class:`ImportCheck` of ``files``, waited for: GestureError if one fails."""
    with ImportCheck(files, quiet=quiet) as check:
        check.finish()


class ImportCheck:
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
        self.sizes = [rig_files.import_size(path) for _, path in files]
        self.seconds = IMPORT_SECONDS + sum(10.0 * size / 1e6 for size in self.sizes)
        self.deadline = time.monotonic() + self.seconds
        with RUN.lock:  # its own temp folder: Blender's session folder goes with it even when killed
            self.tmpdir = RUN.add_dir(tempfile.mkdtemp(prefix="ddcccae-import-"))
            self.result = self.tmpdir / "result.txt"
            self.proc = subprocess.Popen(
                batch_command(["check-import", "--result", str(self.result), *(str(path) for _, path in files)]),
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
            how = signal_name(status) if status < 0 else f"exit {status}"
            budget = IMPORT_MEMORY + IMPORT_MEMORY_PER_BYTE * (sizes[at] if at is not None else max(sizes))
            reason = (f"Blender's importer died reading it ({how}) with at most {budget / 2 ** 20:.0f} MB "
                      "of memory: a broken or hostile file, or one that needs more")
        raise errors.GestureError(f"{label}: Blender cannot read it: {reason.strip()}")


def import_rig(bpy, rig: str, rig_file: Path | None):
    if rig_file is not None:
        before = set(bpy.data.objects)
        try:
            read_file(bpy, rig_file)
        except RuntimeError as err:  # the importer's report, e.g. a file that is not an FBX
            raise errors.GestureError(f"--rig {rig_file}: Blender cannot read it: {import_reason(str(err))}") from None
        new = [o for o in bpy.data.objects if o not in before and o.type == "ARMATURE"]
        if not new:
            raise errors.GestureError(f"--rig {rig_file} holds no armature")
        return new[0]
    obj = bpy.data.objects.get(rig)
    if obj is None:
        raise errors.GestureError(f"--rig: no object named {rig!r} in the open file, and it is not a rig file "
                                  f"({', '.join(RIG_SUFFIXES)})")
    return obj


